"""Stamps that can jump (docs/design.md §4.1 "Time that can jump"): a plausibility window
for one stream's stamps (vehicle times, or sequence numbers), a re-synchronisation rule for
a stream whose clock really moved, and the gateway's vehicle → mission time base.

`StreamClock` accepts a stamp after the last accepted one by at most `ahead`, plus `rate` ×
the receiver's clock seconds since then (`rate`: the mission clock's factor; None in
lockstep, where vehicle time has no bound in wall time), or by at most `ahead` after `ref`,
the receiver's own estimate of the stream's time (e.g. the DVL's against the nav's). A stamp
outside is held, not dropped: `agree` consecutive held stamps, each plausible after the one
before, say the stream's clock moved (re-synchronise: all of them are accepted, in order);
a plausible stamp while some are held says they were outliers (dropped, with the reason). A
stamp not after the last accepted is a duplicate if the stream had it or it is less than
`ahead` before the last (time going back a little: dropped until the stream passes its
last again), else held like a far one (a clock that went back). Pure: the receiver's clock
`now` (s) is an argument.
"""

from __future__ import annotations

import collections
import dataclasses
from dataclasses import dataclass, field
from typing import Any

OK, DUPLICATE, HELD, RESYNC = "ok", "duplicate", "held", "resync"
#: recent accepted stamps remembered to tell a duplicate from a clock that went back
RECENT = 4096


@dataclass
class Offered:
    """What one offer gives: `accepted` (stamp, item) in order, `dropped` (stamp, item, why)
    outliers, `verdict` of the offered stamp, `moved` the stream's jump on a re-sync."""

    verdict: str
    accepted: list[tuple[float, Any]] = field(default_factory=list)
    dropped: list[tuple[float, Any, str]] = field(default_factory=list)
    moved: float = 0.0


class StreamClock:
    """The plausibility window of one stream (see the module). `last` the last accepted
    stamp (None: none yet); counters `held`, `dropped`, `resyncs`."""

    def __init__(self, ahead: float, rate: float | None = None, agree: int = 3) -> None:
        self.ahead, self.rate, self.agree = float(ahead), rate, int(agree)
        self.last: float | None = None
        self._last_now = 0.0
        self._step = 0.0                      # the last forward step accepted
        self._recent: collections.deque[float] = collections.deque(maxlen=RECENT)
        self._seen: collections.Counter[float] = collections.Counter()
        self.pending: list[tuple[float, float, Any]] = []    # held (stamp, now, item)
        self.counters = collections.Counter({"held": 0, "dropped": 0, "resyncs": 0})

    def _plausible(self, stamp: float, after: float, after_now: float, now: float,
                   equal: bool = False) -> bool:
        slack = self.ahead + (self.rate or 0.0) * max(0.0, now - after_now)
        return (after <= stamp if equal else after < stamp) and stamp <= after + slack

    def offer(self, stamp: float, now: float, item: Any = None,
              ref: float | None = None) -> Offered:
        stamp = float(stamp)
        if self.last is None or self._plausible(stamp, self.last, self._last_now, now) or (
                ref is not None and self.last < stamp <= ref + self.ahead):
            out = Offered(OK)
            last = self.last
            for s, n, it in self.pending:    # held ones `ref` now explains go first
                if ref is not None and last is not None and (
                        last < s <= min(stamp, ref + self.ahead)):
                    self._accept(s, n, it, out)
                    last = s
                else:
                    out.dropped.append((s, it, f"{s - (self.last or 0.0):+.3f} from the "
                                        f"stream's last {self.last:.3f}: an outlier"))
            self.counters["dropped"] += len(out.dropped)
            self.pending = []
            self._accept(stamp, now, item, out)
            return out
        if stamp <= self.last and (self._seen[stamp] or stamp >= self.last - self.ahead):
            return Offered(DUPLICATE)    # a repeat, or time going back less than `ahead`
        p = self.pending
        if p and not self._plausible(stamp, p[-1][0], p[-1][1], now, equal=True):
            out = Offered(HELD, dropped=[(s, it, f"{s - self.last:+.3f} from the stream's last "
                                          f"{self.last:.3f}: an outlier") for s, _, it in p])
            self.counters["dropped"] += len(p)
            p.clear()
        else:
            out = Offered(HELD)
        p.append((stamp, now, item))
        self.counters["held"] += 1
        if len(p) < self.agree:
            return out
        out.verdict, out.moved = RESYNC, p[0][0] - self.last - self._step
        self.counters["resyncs"] += 1
        held, self.pending = p[:], []
        for s, n, it in held:
            self._accept(s, n, it, out)
        return out

    def _accept(self, stamp: float, now: float, item: Any, out: Offered) -> None:
        if self.last is not None and stamp > self.last and out.verdict != RESYNC:
            self._step = stamp - self.last
        if len(self._recent) == self._recent.maxlen:
            old = self._recent[0]
            self._seen[old] -= 1
            if not self._seen[old]:
                del self._seen[old]
        self._recent.append(stamp)
        self._seen[stamp] += 1
        self.last, self._last_now = stamp, now
        out.accepted.append((stamp, item))


class Persistent:
    """Drops at the receiver's clock: persistent (a degraded service, docs/design.md §6)
    once `n` of them fall within `window_s`."""

    def __init__(self, n: int = 10, window_s: float = 60.0) -> None:
        self._at: collections.deque[float] = collections.deque(maxlen=n)
        self.window_s = window_s

    def add(self, now: float, n: int = 1) -> None:
        self._at.extend([now] * n)

    def why(self, now: float, what: str) -> str | None:
        d = self._at
        if len(d) == d.maxlen and now - d[0] < self.window_s:
            return f"input rejected persistently: {len(d)} {what} dropped in {now - d[0]:.0f} s"
        return None


def _shift(m: Any, by: float, names: tuple[str, ...]) -> Any:
    """A copy of message `m` with its time fields in `names` (those set) moved by `by` s."""
    moved = {n: getattr(m, n) + by for n in names if getattr(m, n, None) is not None}
    return dataclasses.replace(m, **moved) if moved else m


class TimeBase:
    """The gateway's vehicle → mission time: mission t = vehicle t + `offset`, the offset
    moved at each re-sync of the vehicle's clock so that mission time runs on without a
    jump (the stream's clock: nav and DVL frames, in link order). Other frames are mapped
    with the offset in force; while clock frames are held they wait behind them. No frame is
    dropped here (the link's sequence numbers must stay whole): an outlier is handed on with
    the offset in force, reported in `dropped`, for the bus's windows to drop."""

    def __init__(self, ahead: float, rate: float | None = None, agree: int = 3) -> None:
        self.clock = StreamClock(ahead, rate, agree)
        self.offset = 0.0
        self._queue: list[Any] = []     # frames from the first held clock frame on, in order

    def inbound(self, m: Any, now: float, is_clock: bool) -> Offered:
        """A frame from the vehicle: `accepted` (vehicle t, frame in mission time) to hand
        on, in link order; `dropped` the clock frames among them that were outliers."""
        got = self.clock.offer(m.t, now, m) if is_clock else Offered(DUPLICATE)
        if got.verdict == DUPLICATE:     # not a clock sample: passes, behind any held one
            if self.clock.pending:
                self._queue.append(m)
                return got
            return Offered(got.verdict, [(getattr(m, "t", None), self._map(m))])
        if got.verdict == RESYNC:
            self.offset -= got.moved
        queue = self._queue
        if got.verdict == HELD and not got.dropped and queue:   # still waiting
            self._queue = [*queue, m]
            return got
        release, self._queue = ((queue, [m]) if got.verdict == HELD else ([*queue, m], []))
        got.accepted = [(getattr(x, "t", None), self._map(x)) for x in release]
        return got

    def _map(self, m: Any) -> Any:
        return _shift(m, self.offset, ("t",))

    def outbound(self, m: Any) -> Any:
        """A frame to the vehicle with its times (t, valid_until) in the vehicle's clock."""
        return _shift(m, -self.offset, ("t", "valid_until"))
