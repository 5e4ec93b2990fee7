"""The gateway's segment bookkeeping (pure): what to send to the vehicle, and when.

Rules (DESIGN §6, proto/LINK.md):
- sequence numbers strictly increase; a segment whose seq is not above the last one taken
  is refused (a replay or a duplicate);
- a segment is never sent stale: not after its `valid_until` vehicle time;
- a segment is sent until acknowledged (again after a reconnect), and never again once
  acknowledged.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from proto.messages import Segment


@dataclass
class SegmentBook:
    last_taken: int = 0                 # highest seq accepted from the planner
    last_acked: int = 0                 # highest seq the vehicle acknowledged
    pending: dict[int, Segment] = field(default_factory=dict)   # taken, not yet acked
    by_seq: dict[int, Segment] = field(default_factory=dict)    # every segment taken
    counters: dict[str, int] = field(default_factory=dict)

    def _count(self, k: str) -> None:
        self.counters[k] = self.counters.get(k, 0) + 1

    def take(self, seg: Segment) -> bool:
        """A segment from the planner. False (counted) if its seq does not increase."""
        if seg.seq <= self.last_taken:
            self._count("segment_not_increasing")
            return False
        self.last_taken = seg.seq
        self.pending[seg.seq] = seg
        self.by_seq[seg.seq] = seg
        return True

    def to_send(self, vehicle_t: float) -> list[Segment]:
        """Pending segments still valid at vehicle time `vehicle_t`, in seq order; stale
        ones are dropped (counted) and never sent."""
        out = []
        for seq in sorted(self.pending):
            seg = self.pending[seq]
            if seg.valid_until < vehicle_t:
                self._count("segment_stale")
                del self.pending[seq]
                continue
            out.append(seg)
        return out

    def acked(self, seq: int) -> bool:
        """The vehicle acknowledged `seq`. Acks of older segments acknowledge those too."""
        if seq not in self.by_seq:
            self._count("ack_unknown")
            return False
        self.last_acked = max(self.last_acked, seq)
        for s in [s for s in self.pending if s <= seq]:
            del self.pending[s]
        return True

    def vehicle_hello(self, last_seq: int) -> None:
        """After (re)connecting: the vehicle already holds everything up to `last_seq`."""
        if last_seq > 0:
            self.acked(last_seq) if last_seq in self.by_seq else None
            self.last_acked = max(self.last_acked, last_seq)
            for s in [s for s in self.pending if s <= last_seq]:
                del self.pending[s]

    def rejected(self, seq: int) -> None:
        self.pending.pop(seq, None)
