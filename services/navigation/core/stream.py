"""Navigation's streams: nav and DVL messages, each once, into soundings batches; the recent
batches a restarted mapping asks for; the catch-up of a starting navigation from the logger
(docs/design.md §6). Nav and DVL stamps, and ping numbers, pass a `common.timebase`
plausibility window (§4.1): a repeat of a recent stamp is a duplicate (a replay, or frames a
restarted gateway hands on again) and is dropped; a stamp far from its stream is held until
it proves an outlier (dropped, noted) or the stream's clock moved (re-synced, none lost).

Pure: the current time (s, any monotonic clock) is an argument wherever it matters.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, NamedTuple

from common.timebase import DUPLICATE, RESYNC, Persistent, StreamClock
from proto import messages as msg
from services.navigation.core.nav_core import MAX_WAIT_S, NavigationCore, no_soundings

__all__ = ["CatchUp", "Duplicate", "SoundingsStream"]

#: recent batches kept for a restarted mapping service to catch up (~55 min at 10 Hz)
HISTORY_BATCHES = 32768
REPLAY_MARGIN_S = 60.0
REPLAY_RETRY_S = 0.5
REPLAY_GIVE_UP_S = 10.0
#: no logger token visible this long after start: there is none, go live without a replay
LOGGER_WAIT_S = 2.0
#: a loop that stood still longer (a SIGSTOP, a stall) may have lost input: half the zenoh
#: lease (2 s), past which the bus drops a silent session and what was sent meanwhile
FROZEN_S = 1.0
#: a stamp more than this (vehicle s, or pings) past its stream's last is held (§4.1)
AHEAD_S, AHEAD_PINGS = 10.0, 1000
#: degraded: moving this long (vehicle s) without a sounding (or outliers: `Persistent`)
NO_SOUNDINGS_S = 30.0
MOVING_M_S = 0.1

class Duplicate(NamedTuple):
    """A dropped input: its counter, what it was and why (`Runtime.reject`'s arguments)."""

    key: str
    what: str
    why: str


class SoundingsStream:
    """Nav and DVL messages → the encoded soundings batches to publish, one per ping.

    `history` holds (t, payload) of the recent batches; it is complete after `history_from`.
    `published` counts the soundings published, `republished` the batches a replay published.
    """

    def __init__(self, core: NavigationCore, history_batches: int = HISTORY_BATCHES,
                 rate: float | None = None) -> None:
        """`rate`: the mission clock's factor (None: lockstep), for the time windows."""
        self.core = core
        self.clocks = {"nav": StreamClock(AHEAD_S, rate), "dvl": StreamClock(AHEAD_S, rate),
                       "ping": StreamClock(AHEAD_PINGS)}
        #: dropped outliers and re-syncs, (counter, what, why), for the node to report
        self.notices: list[Duplicate] = []
        self._drops = Persistent()
        self._quiet_since: float | None = None     # moving without soundings since (vehicle t)
        self._last_sounding: float | None = None
        self.history: collections.deque[tuple[float, bytes]] = collections.deque(
            maxlen=history_batches)
        self.history_from = -math.inf
        self.last_nav_t = -math.inf
        self.last_ping: int | None = None
        self.vehicle_time: float | None = None
        self.published = 0
        self.republished = 0
        self._publish_after = -math.inf    # replay: batches up to this were published
        self._replaying = False

    def offer(self, m: msg.Nav | msg.Dvl, now: float = 0.0) -> list[bytes] | Duplicate:
        """One nav or DVL message received at `now` (the receiver's clock, s): the batches it
        (and any held message it releases) gives, or why it is dropped as a duplicate."""
        name = "nav" if isinstance(m, msg.Nav) else "dvl"
        last_nav, last_ping = self.last_nav_t, self.last_ping
        got = self._pass(name, m.t, m, now)
        out: list[bytes] = []
        for x in got or []:
            if name == "nav":
                out += self._nav(x)
            elif (pinged := self._pass("ping", x.ping, x, now)) is None:
                got = None
            else:
                out += [b for p in pinged for b in self._dvl(p)]
        if got is not None or out:
            return out
        if isinstance(m, msg.Nav):
            return Duplicate("nav_duplicates", f"dropped nav t={m.t:.3f}", "not after the "
                             f"last nav t={last_nav:.3f} (a duplicate, or time going backwards)")
        return Duplicate("dvl_duplicates", f"dropped dvl ping {m.ping} (t={m.t:.3f})",
                         f"not after the last ping {last_ping} (a duplicate)")

    def _pass(self, name: str, stamp: float, m: Any, now: float) -> list[Any] | None:
        """Stream `name`'s window: the messages to process now; None: a duplicate."""
        c = self.clocks[name]
        ref = self.last_nav_t if name == "dvl" and math.isfinite(self.last_nav_t) else None
        got = c.offer(stamp, now, m, ref)
        if got.verdict == DUPLICATE:     # a ping's time may repeat: its seq decides
            return [m] if name == "dvl" else None
        for st, _, why in got.dropped:
            self._drops.add(now)
            self.notices.append(Duplicate(f"clock.{name}_outliers", f"dropped {name} "
                                          f"{st:.3f}", why))
        if got.verdict == RESYNC:
            self.notices.append(Duplicate(f"clock.{name}_resyncs", f"{name} clock moved "
                                          f"{got.moved:+.3f}", f"{c.agree} consecutive stamps "
                                          "agree on it: re-synchronised, none dropped"))
        return [it for _, it in got.accepted]

    def _nav(self, m: msg.Nav) -> list[bytes]:
        self.last_nav_t = self.vehicle_time = m.t
        moving = abs(m.speed) > MOVING_M_S
        self._quiet_since = (self._quiet_since if self._quiet_since is not None else m.t) \
            if moving else None
        # pings that waited for this nav
        return self._batches(self.core.on_nav(m.t, m.north, m.east, m.depth, m.heading,
                                              m.pitch, m.roll, m.speed))

    def _dvl(self, m: msg.Dvl) -> list[bytes]:
        self.last_ping = m.ping
        # pings that waited too long for their nav are published (empty), never dropped
        out = self._batches(self.core.expire_pending(m.t))
        pending = self.core.counters["pending"]
        got = self.core.on_dvl(m.t, m.ranges, m.valid.astype(bool), tag=m.ping,
                               janus_deg=m.janus_deg, azimuths_deg=m.azimuths_deg)
        if got is None and self.core.counters["pending"] > pending:
            return out    # waits for a newer nav, which releases it
        return out + self._batches([(m.t, m.ping, got)])

    def degraded(self, now: float) -> str | None:
        """Why this stream's work is not advancing (docs/design.md §6), or None."""
        if (self._quiet_since is not None and self.vehicle_time is not None
                and self.vehicle_time - self._quiet_since > NO_SOUNDINGS_S):
            last = "none yet" if self._last_sounding is None else \
                f"the last at t={self._last_sounding:.1f}"
            return (f"no DVL soundings for {self.vehicle_time - self._quiet_since:.0f} s of "
                    f"vehicle time while the vehicle moves ({last})")
        return self._drops.why(now, "implausible nav/DVL stamps")

    def _batches(self, released: list[tuple[float, Any, Any]]) -> list[bytes]:
        """Encode (t, ping, soundings or None: no pose, an empty batch keeps the time)."""
        out = []
        for t, ping, got in released:
            pts, dep, beams = no_soundings() if got is None else got
            payload = msg.Soundings(t=t, ping=ping, points=pts, depths=dep, beams=beams).encode()
            self.history.append((t, payload))
            if t <= self._publish_after:
                continue      # a replayed batch that was published before the restart
            self.republished += self._replaying
            self.published += len(dep)
            if len(dep):
                self._last_sounding, self._quiet_since = t, None
            out.append(payload)
        return out

    @contextmanager
    def replaying(self, last_t: float | None) -> Iterator[None]:
        """Offers inside are a replay from REPLAY_MARGIN_S before `last_t`, the last batch
        published before the restart (None: none was): batches up to it are not published
        again, and the history is complete only from 2 MAX_WAIT_S after the replay's start
        (older batches may lack the nav before them)."""
        if last_t is not None:
            self.history_from = last_t - REPLAY_MARGIN_S + 2 * MAX_WAIT_S
        self._publish_after, self._replaying = (-math.inf if last_t is None else last_t), True
        try:
            yield
        finally:
            self._publish_after, self._replaying = -math.inf, False

    def history_after(self, after: float) -> msg.History:
        """The batches after vehicle time `after`, and whether the ring still holds all."""
        h = self.history
        complete = after >= self.history_from and (
            not h or h[0][0] <= after or len(h) < (h.maxlen or 0))
        return msg.History(batches=[b for t, b in h if t > after], complete=complete)


WAIT, REPLAY, NO_LOGGER = "wait", "replay", "no_logger"


class CatchUp:
    """When a starting navigation replays from the logger, and the live input it holds
    until then (`hold`, given back by `finish`).

    `step(now)`: REPLAY once the logger's token is visible (a query sent before the session
    has discovered the logger reaches nobody), again at most every REPLAY_RETRY_S while it
    does not answer; NO_LOGGER when no token showed up within LOGGER_WAIT_S of `start`; WAIT
    otherwise. `gave_up(now)`: an unanswered replay is not tried again REPLAY_GIVE_UP_S
    after `start`. `turn(now)`, at each turn of the node's loop: a live navigation whose
    loop stood still past FROZEN_S catches up again (what it already processed is dropped
    as a duplicate by the stream).
    """

    def __init__(self, start: float) -> None:
        self.start = start
        self.active = True
        self.logger_alive = False
        self.held: list[Any] = []
        self._tried: float | None = None
        self._turn = start

    def turn(self, now: float) -> float | None:
        """The loop came round at `now`: how long it stood still if that starts a catch-up."""
        gap, self._turn = now - self._turn, now
        if self.active or gap <= FROZEN_S:
            return None
        self.active, self.start, self._tried = True, now, None
        return gap

    def hold(self, item: Any) -> bool:
        """Keep a live input while catching up (True), or not: live, process it now."""
        if self.active:
            self.held.append(item)
        return self.active

    def step(self, now: float) -> str:
        if not self.logger_alive:
            return NO_LOGGER if now - self.start > LOGGER_WAIT_S else WAIT
        if self._tried is not None and now - self._tried < REPLAY_RETRY_S:
            return WAIT
        self._tried = now
        return REPLAY

    def gave_up(self, now: float) -> bool:
        return now - self.start > REPLAY_GIVE_UP_S

    def finish(self, now: float = -math.inf) -> list[Any]:
        """Live from `now` on: the inputs held meanwhile, in arrival order."""
        self.active, self._turn = False, max(self._turn, now)
        held, self.held = self.held, []
        return held
