"""Soundings batches in DVL-ping order, exactly once; gaps filled from navigation's history
(the rules: docs/design.md §4.3). A batch not after the last (its ping, or its time by less
than AHEAD_S) is a duplicate; one far from the stream (its ping far ahead, its time far
before or after the last: §4.1) is held until AGREE in a row agree (the stream
moved: they are followed) or one within reach comes (they were outliers: dropped and noted,
their pings still free). Pure: the current time (s, any monotonic
clock) is an argument wherever it matters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from common.timebase import Persistent
from proto.messages import Soundings

GAP_WAIT_S = 0.3
HISTORY_RETRY_S = 1.0
#: held: pings this far ahead, times more than AHEAD_S + PING_PERIOD_S per ping after the last
AHEAD_S, PING_PERIOD_S, AHEAD_PINGS, AGREE = 10.0, 2.0, 1000, 3
#: degraded: a gap open this long (s) (or outliers: `Persistent`)
GAP_DEGRADED_S = 30.0


@dataclass(frozen=True)
class Duplicate:
    """A dropped batch and the last batch released (ping, t) when it was dropped."""

    batch: Soundings
    last_ping: int
    last_t: float


@dataclass(frozen=True)
class Released:
    """A batch to process, and the progress once it is: the latest batch time released and
    the soundings released, this batch included (what its watermark says)."""

    batch: Soundings
    vehicle_time: float
    soundings: int


@dataclass
class Sequenced:
    """What one offer or history answer gives: batches to process now, in this order, and the
    batches dropped; ``gap_opened`` when a batch began waiting for a missing ping."""

    ready: list[Released] = field(default_factory=list)
    duplicates: list[Duplicate] = field(default_factory=list)
    gap_opened: bool = False
    #: (batch, why) dropped as implausible; the batch-time jumps followed (s)
    outliers: list[tuple[Soundings, str]] = field(default_factory=list)
    resyncs: list[float] = field(default_factory=list)


class BatchSequencer:
    """Releases soundings batches in ping order, once each, and tracks what was released.

    ``last_ping``/``last_t``: the last batch released (None/-inf: none yet), e.g. from the
    journal after a restart, which starts in catch-up: live batches wait until navigation's
    history has answered. ``soundings`` counts the soundings of the released batches;
    ``vehicle_time`` is the latest batch time released (None before the first).
    """

    def __init__(self, last_ping: int | None = None, last_t: float = -math.inf,
                 soundings: int = 0, rate: float | None = None) -> None:
        self.last_ping = last_ping
        self.last_t = float(last_t)
        self.soundings = int(soundings)
        self.vehicle_time: float | None = self.last_t if math.isfinite(self.last_t) else None
        self.catching_up = math.isfinite(self.last_t)   # restarted: catch up before going live
        self.waiting: dict[int, Soundings] = {}         # by ping: batches ahead of a gap
        self.gap_since: float | None = None
        self.asked_at: float | None = None               # a history request is pending
        self.rate = rate                                 # the mission clock's factor
        self._released_at = 0.0                          # `now` of the last release
        self.far: list[Soundings] = []                   # held far from the stream, in a row
        self._drops = Persistent()

    def offer(self, s: Soundings, now: float) -> Sequenced:
        """One live batch, received at time ``now``."""
        return self._offer(s, now, False, Sequenced())

    def _offer(self, s: Soundings, now: float, authoritative: bool, out: Sequenced,
               checked: bool = False) -> Sequenced:
        if self.last_ping is not None and (s.ping <= self.last_ping or (
                self.last_t - AHEAD_S <= s.t <= self.last_t)):
            out.duplicates.append(Duplicate(s, self.last_ping, self.last_t))
            return out
        if not (authoritative or checked) and self._far_ahead(s, now, out):
            return out
        if not authoritative and self.catching_up:
            self.waiting[s.ping] = s          # live batches wait for the history answer
            return out
        if self.last_ping is None or s.ping == self.last_ping + 1 or authoritative:
            self._release(s, now, out)
            while self.last_ping is not None and self.last_ping + 1 in self.waiting:
                self._release(self.waiting.pop(self.last_ping + 1), now, out)
            if not self.waiting:
                self.gap_since = None
            return out
        self.waiting[s.ping] = s
        if self.gap_since is None:
            self.gap_since = now
            out.gap_opened = True
        return out

    def _far_ahead(self, s: Soundings, now: float, out: Sequenced) -> bool:
        """Whether `s` is held (module docstring): AGREE in a row, each just after the one
        before, are followed (they go on as usual); one within reach drops those held."""
        f, last = self.far, self.last_ping
        slack = AHEAD_S + PING_PERIOD_S * (s.ping - (last or 0)) + (self.rate or 0.0) * max(
            0.0, now - self._released_at)
        near = last is None or (s.ping <= last + AHEAD_PINGS
                                and self.last_t < s.t <= self.last_t + slack)
        if near or (f and not (f[-1].ping < s.ping and f[-1].t < s.t <= f[-1].t + AHEAD_S)):
            self._drop([(b, f"ping {b.ping} t={b.t:.3f} far from the stream's last (ping "
                         f"{last} t={self.last_t:.3f}): an outlier") for b in f], now, out)
            f.clear()
            if near:
                return False
        f.append(s)
        if len(f) < AGREE:
            return True
        out.resyncs.append(f[0].t - self.last_t)
        held, self.far = f[:], []
        for b in held:      # the stream moved: on as usual (a ping ahead opens a gap)
            self._offer(b, now, False, out, checked=True)
        return True

    def _drop(self, dropped: list[tuple[Soundings, str]], now: float, out: Sequenced) -> None:
        self._drops.add(now, len(dropped))
        out.outliers += dropped

    def degraded(self, now: float) -> str | None:
        """Why the map's input is not advancing (docs/design.md §6), or None."""
        if self.gap_since is not None and now - self.gap_since > GAP_DEGRADED_S:
            return (f"soundings after ping {self.last_ping} missing for "
                    f"{now - self.gap_since:.0f} s (navigation's history does not fill them)")
        return self._drops.why(now, "implausible soundings batches")

    def history_due(self, now: float) -> float | None:
        """The time after which to ask navigation's history now (then asked again only after
        HISTORY_RETRY_S, or once answered), or None: no catch-up pending, the gap is younger
        than GAP_WAIT_S, or a request is still pending."""
        if not (self.catching_up or (self.gap_since is not None
                                     and now - self.gap_since > GAP_WAIT_S)):
            return None
        if not math.isfinite(self.last_t):
            return None
        if self.asked_at is not None and now - self.asked_at < HISTORY_RETRY_S:
            return None
        self.asked_at = now
        return self.last_t

    def on_history(self, batches: list[Soundings] | None, now: float) -> Sequenced:
        """Navigation's answer: its batches after the time asked, in order (None: the answer
        was unreadable; only the request is cleared, so it is asked again). The batches that
        waited follow; the gap and the catch-up end."""
        self.asked_at = None
        out = Sequenced()
        if batches is None:
            return out
        for b in batches:
            self._offer(b, now, True, out)
        while self.waiting:   # (releasing one may release the next ones too)
            self._offer(self.waiting.pop(min(self.waiting)), now, True, out)
        self.gap_since = None
        self.catching_up = False
        return out

    def _release(self, s: Soundings, now: float, out: Sequenced) -> None:
        self.last_t = s.t
        self.last_ping = s.ping
        self._released_at = now
        self.soundings += len(s.depths)
        if self.vehicle_time is None or s.t > self.vehicle_time:
            self.vehicle_time = s.t
        out.ready.append(Released(s, self.vehicle_time, self.soundings))
