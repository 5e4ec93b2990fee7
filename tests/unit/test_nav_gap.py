"""A live navigation whose loop stood still (a SIGSTOP past the zenoh lease: what the bus sent
meanwhile is lost) catches up from the logger again: the decision (`CatchUp.turn`, time passed
in) and the fill (the replay into the live stream gives each missed ping's batch once, the
same as an uninterrupted stream's)."""

from __future__ import annotations

import numpy as np
import pytest

from proto import messages as msg
from services.navigation.core import MAX_WAIT_S, CatchUp, NavigationCore, SoundingsStream
from services.navigation.core.stream import FROZEN_S, REPLAY, REPLAY_MARGIN_S

RATE = 10.0     # the x10 clock: vehicle s per wall s


def inputs(n: int) -> list[msg.Nav | msg.Dvl]:
    """The vehicle's nav and DVL at 10 Hz, ping k at t = 0.1 k + 0.05 (varied ranges)."""
    out: list[msg.Nav | msg.Dvl] = []
    for k in range(n):
        t = round(0.1 * k, 3)
        out.append(msg.Nav(t=t, north=1.6 * t, east=5.0, depth=2.0, heading=0.3, pitch=0.0,
                           roll=0.0, speed=1.6))
        r = 20.0 + 3.0 * np.sin(0.05 * k) + np.array([0.0, 0.5, 1.0, 0.2])
        out.append(msg.Dvl(t=t + 0.05, ping=k, ranges=r, valid=np.ones(4, np.uint8),
                           janus_deg=30.0, azimuths_deg=(45.0, 135.0, 225.0, 315.0)))
    return out


def stream() -> SoundingsStream:
    return SoundingsStream(NavigationCore(max_wait_s=MAX_WAIT_S), rate=RATE)


def feed(s: SoundingsStream, ms: list[msg.Nav | msg.Dvl], now: float | None = None) -> list:
    """The (ping, depths) of the batches published; `now` None: the wall time of each."""
    got = []
    for m in ms:
        out = s.offer(m, m.t / RATE if now is None else now)
        got += [] if not isinstance(out, list) else [
            (b.ping, tuple(b.depths)) for b in map(msg.Soundings.decode, out)]
    return got


def test_a_loop_that_stood_still_past_the_lease_catches_up_again() -> None:
    c = CatchUp(0.0)
    assert c.turn(5.0) is None      # starting: already catching up
    c.logger_alive = True
    assert c.step(5.0) == REPLAY and c.finish(5.2) == [] and not c.active
    assert c.turn(5.2 + FROZEN_S) is None and c.turn(5.2 + FROZEN_S + 0.9) is None
    assert c.turn(10.0) == pytest.approx(10.0 - (6.1 + FROZEN_S)) and c.active
    assert c.hold("live") and c.step(10.0) == REPLAY       # replays at once (logger up)
    assert c.turn(20.0) is None     # standing still while catching up: no second start
    assert c.finish(20.5) == ["live"] and c.turn(21.0) is None     # the replay's own time


def test_the_replay_into_the_live_stream_fills_the_gap_once() -> None:
    ms = inputs(1200)
    want = feed(stream(), ms)      # the last ping waits for a newer nav
    assert len(want) == 1199 and all(len(d) == 4 for _, d in want)
    # frozen 3 s of wall time from ping 500: pings 500..799 never reached navigation
    s = stream()
    got = feed(s, ms[:1000])
    t_last = s.vehicle_time
    live = ms[1600:]
    # the logger's record from REPLAY_MARGIN_S before the last nav, up to a little after
    # the freeze (what it held when asked); then the live input, partly in the replay too
    record = [m for m in ms[:1700] if m.t >= t_last - REPLAY_MARGIN_S]
    wall = ms[1600].t / RATE
    with s.replaying(None):
        got += feed(s, record, wall)
    assert s.republished == 350
    got += feed(s, live)
    assert got == want      # each ping's batch once, in order, as without the freeze
    # without the replay (the defect), the frozen pings have no batch
    lost = stream()
    assert len(feed(lost, ms[:1000] + live)) == 1199 - 300
