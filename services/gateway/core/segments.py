"""The gateway's segment bookkeeping (pure): what to send to the vehicle, and when.

The rules are proto/LINK.md "Segments", "Link seq" and "Contingency" and docs/design.md §6:
planner segments in strictly increasing planner `seq`; planner segment p is link seq
`p * STRIDE`, its i-th contingency step `p * STRIDE + i` (`proto.frames.link_seq`); a segment
is sent once per connection until acknowledged, never stale, never once the vehicle holds it;
a planner segment or a plan step the vehicle would reject, or without a 64-bit link seq, is
refused on arrival (`check_segment`, `check_plan`).
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from domain.area import Area
from proto.frames import LINK_SEQ_STRIDE, link_seq, segment_problem, split_link_seq
from proto.messages import Epoch, Segment
from proto.schema import INT_MAX

#: contingency segments are valid for this multiple of their driving time, plus a margin
VALID_FACTOR = 3.0
VALID_MARGIN_S = 60.0
#: the first state of a plan's path must be within this of its segment's end (m)
PLAN_MATCH_M = 1.0


def check_segment(seg: Segment, area: Area) -> tuple[str, str] | None:
    """(reason code, text) when a planner segment must not go to the vehicle, else None:
    its link seq does not fit a 64-bit integer, or the vehicle would reject it."""
    if link_seq(seg.seq + 1) - 1 > INT_MAX:
        return "seq_range", (f"seq {seg.seq} has no link seq (the largest planner seq is "
                             f"{(INT_MAX + 1) // LINK_SEQ_STRIDE - 1})")
    return segment_problem(seg.start, seg.end, area.segment_inside)


def check_plan(ep: Epoch, area: Area) -> tuple[str, str] | None:
    """(reason code, text) when a plan (an epoch's root, path and terminal) holds a step the
    vehicle would reject (so it cannot be the contingency), else None."""
    states = np.vstack([np.asarray(ep.root, float).reshape(1, 3), _plan_states(ep)])
    for i in range(1, len(states)):
        bad = segment_problem(states[i - 1][1:], states[i][1:], area.segment_inside)
        if bad is not None:
            return bad[0], f"step {i}: {bad[1]}"
    return None


def _plan_states(ep: Epoch) -> np.ndarray:
    """(m, 3) the plan's states after its root: the path, then the terminal."""
    parts = [np.asarray(ep.path, float).reshape(-1, 3)]
    if ep.terminal is not None:
        parts.append(np.asarray(ep.terminal, float).reshape(-1, 3))
    return np.vstack(parts)


@dataclass
class LinkSegment:
    """One segment as it exists on the link."""

    link_seq: int
    seg: Segment                    # the frame's content: seq = link_seq
    planner_seq: int | None         # None for a contingency step
    index: int = 0                  # 0: the planner's segment; i ≥ 1: contingency step i
    acked: bool = False
    reached: bool = False

    @property
    def step(self) -> int:
        return int(self.seg.step)

    @property
    def contingency(self) -> bool:
        return self.planner_seq is None


@dataclass
class SegmentBook:
    max_epochs: int = 32
    last_taken: int = 0                 # highest planner seq taken
    last_acked: int = 0                 # highest link seq the vehicle holds
    pending: dict[int, LinkSegment] = field(default_factory=dict)    # to send / unacked
    by_link: dict[int, LinkSegment] = field(default_factory=dict)
    epochs: dict[int, Epoch] = field(default_factory=dict)            # by planner seq
    counters: Counter[str] = field(default_factory=Counter)
    cont_step: int | None = None        # last step sent as contingency since a planner seg
    cont_end: tuple[float, float] = (0.0, 0.0)      # ... and where it ends
    _sent: set[int] = field(default_factory=set)      # sent on the current connection
    _open: list[int] = field(default_factory=list)    # acked, not reached (sorted)
    _failed: set[int] = field(default_factory=set)    # contingency link seqs that failed

    # -- from the planner -------------------------------------------------------------
    def take(self, seg: Segment) -> tuple[str, LinkSegment | None]:
        """A segment from the planner. Returns (outcome, its link segment):
        "queued" (to be sent), "duplicate" (seq not above the last taken, counted by the
        caller; the link segment of that seq if known), "held" (the vehicle already holds
        it or a later one: a gateway restart), "superseded" (the contingency has already
        sent its step, or the segment does not take over at its end: not the next step, or
        not from where that step ends; the planner re-plans from there, docs/design.md §6)."""
        if seg.seq <= self.last_taken:
            return "duplicate", self.by_link.get(link_seq(seg.seq))
        self.last_taken = seg.seq
        link = link_seq(seg.seq)
        ls = LinkSegment(link, dataclasses.replace(seg, seq=link, contingency=False), seg.seq)
        self.by_link[link] = ls
        if link <= self.last_acked:
            ls.acked = True
            self.counters["segment_held"] += 1
            return "held", ls
        if self.cont_step is not None and (seg.step != self.cont_step + 1 or math.dist(
                seg.start, self.cont_end) > PLAN_MATCH_M):
            self.counters["segment_superseded"] += 1
            return "superseded", ls
        self.cont_step = None
        self.pending[link] = ls
        return "queued", ls

    def epoch(self, ep: Epoch) -> None:
        """The plan of one epoch: its path and terminal are the contingency after segment
        `ep.segment`."""
        self.epochs[ep.segment] = ep
        while len(self.epochs) > self.max_epochs:
            del self.epochs[min(self.epochs)]

    # -- to the vehicle -----------------------------------------------------------------
    def link_up(self) -> None:
        """A new connection: everything unacknowledged is sent again."""
        self._sent.clear()

    def to_send(self, vehicle_t: float) -> tuple[list[LinkSegment], list[LinkSegment]]:
        """(segments to send now, in link order; segments that went stale and were
        dropped, never to be sent). Each segment is sent once per connection."""
        out, stale = [], []
        for link in sorted(self.pending):
            ls = self.pending[link]
            if ls.seg.valid_until < vehicle_t:
                self.counters["segment_stale"] += 1
                del self.pending[link]
                stale.append(ls)
                if ls.contingency:
                    self._failed.add(link)
                continue
            if link not in self._sent:
                out.append(ls)
        return out, stale

    def mark_sent(self, link: int) -> None:
        self._sent.add(link)
        self.counters["segments_sent"] += 1

    # -- from the vehicle -----------------------------------------------------------------
    def _hold(self, ls: LinkSegment) -> None:
        if not ls.acked:
            ls.acked = True
            bisect.insort(self._open, ls.link_seq)

    def acked(self, link: int) -> tuple[LinkSegment | None, bool]:
        """The vehicle accepted `link`. Returns (its segment or None if unknown, whether
        this is the first acknowledgement). Pending segments below it can no longer be
        accepted (the vehicle only takes increasing seqs) and are dropped."""
        self.last_acked = max(self.last_acked, link)
        ls = self.by_link.get(link)
        for s in [s for s in self.pending if s < link]:
            self.counters["segment_skipped"] += 1
            del self.pending[s]
        if ls is None:
            self.counters["ack_unknown"] += 1
            return None, False
        self.pending.pop(link, None)
        first = not ls.acked
        self._hold(ls)
        return ls, first

    def vehicle_hello(self, last_seq: int) -> list[LinkSegment]:
        """After (re)connecting: the vehicle already holds everything up to `last_seq`.
        Returns the pending segments this acknowledges."""
        self.last_acked = max(self.last_acked, last_seq)
        held = []
        for s in sorted(s for s in self.pending if s <= last_seq):
            ls = self.pending.pop(s)
            self._hold(ls)
            held.append(ls)
        return held

    def rejected(self, link: int) -> LinkSegment | None:
        ls = self.by_link.get(link)
        self.pending.pop(link, None)
        if ls is not None and ls.contingency:
            self._failed.add(link)
        return ls

    def reached(self, link: int) -> LinkSegment | None:
        """The vehicle reached the end of `link` (and so of every segment before it)."""
        i = bisect.bisect_right(self._open, link)
        for s in self._open[:i]:
            self.by_link[s].reached = True
        del self._open[:i]
        ls = self.by_link.get(link)
        if ls is not None:
            ls.reached = True
        return ls

    def active(self) -> LinkSegment | None:
        """The segment the vehicle is driving: the first accepted one not yet reached."""
        return self.by_link[self._open[0]] if self._open else None

    def origin(self, link: int) -> tuple[int | None, int | None]:
        """(planner seq or None for a contingency step, step or None) of a link seq, also
        for one this gateway never sent (after a restart)."""
        ls = self.by_link.get(link)
        if ls is not None:
            return ls.planner_seq, ls.step
        p, i = split_link_seq(link)
        return (p if i == 0 and p > 0 else None), None

    # -- contingency --------------------------------------------------------------------
    def last(self) -> LinkSegment | None:
        """The last segment the vehicle holds (the end of what it will drive)."""
        return self.by_link.get(self.last_acked)

    def contingency_due(self, pos: tuple[float, float] | None, lead_s: float) -> bool:
        """True when nothing is pending and the vehicle has reached the end of its last
        segment, or (lead_s > 0) is within lead_s seconds of it on that segment."""
        if self.pending:
            return False
        last = self.last()
        if last is None or last.seg.final:
            return False
        if last.reached:
            return True
        if lead_s <= 0 or pos is None or self.active() is not last:
            return False
        a, b = np.asarray(last.seg.start, float), np.asarray(last.seg.end, float)
        d = b - a
        length = float(np.hypot(*d))
        if length <= 0:
            return True
        remaining = float(np.dot(b - np.asarray(pos, float), d / length))
        return remaining <= lead_s * float(last.seg.speed)

    def next_contingency(self, vehicle_t: float) -> LinkSegment | None:
        """The next step of the last plan after the last segment, queued to be sent; None
        when there is none (no plan for it, the plan is exhausted, the mission is over, or
        that step already failed)."""
        last = self.last()
        if last is None or last.seg.final:
            return None
        p, i = split_link_seq(last.link_seq)
        i += 1
        link = link_seq(p, i)
        if i >= LINK_SEQ_STRIDE or link in self._failed or link in self.by_link:
            return None
        ep = self.epochs.get(p)
        if ep is None:
            self.counters["contingency_no_plan"] += 1
            return None
        states = _plan_states(ep)
        if len(states) <= i:
            self.counters["contingency_exhausted"] += 1
            return None
        base = self.by_link.get(link_seq(p))
        if base is not None and math.dist(states[0][1:], base.seg.end) > PLAN_MATCH_M:
            self.counters["contingency_plan_mismatch"] += 1
            return None
        step = int(ep.step) + i
        steps = int(ep.mission_steps or 0)
        if steps and step >= steps:
            return None
        start, end = tuple(map(float, states[i - 1][1:])), tuple(map(float, states[i][1:]))
        speed = float(last.seg.speed)
        seg = Segment(seq=link, step=step, t=float(vehicle_t), start=start, end=end,
                      heading=float(states[i][0]), speed=speed, depth=float(last.seg.depth),
                      valid_until=float(vehicle_t) + VALID_FACTOR * math.dist(start, end) / speed
                      + VALID_MARGIN_S,
                      final=bool(steps and step == steps - 1), contingency=True)
        ls = LinkSegment(link, seg, None, i)
        self.by_link[link] = ls
        self.pending[link] = ls
        self.cont_step, self.cont_end = step, end
        self.counters["contingency_segments"] += 1
        return ls
