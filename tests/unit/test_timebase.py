"""common.timebase: the plausibility window, outliers, re-sync after a real clock move, and
the gateway's vehicle → mission time base (docs/design.md §4.1)."""

from __future__ import annotations

import dataclasses

import pytest

from common.timebase import DUPLICATE, HELD, OK, RESYNC, Persistent, StreamClock, TimeBase


def feed(c: StreamClock, stamps: list[float], now: float = 0.0) -> list[float]:
    """The stamps accepted, in order (receiver clock frozen at `now`)."""
    out: list[float] = []
    for s in stamps:
        out += [x for x, _ in c.offer(s, now, s).accepted]
    return out


def ticks(t0: float, n: int, dt: float = 0.1) -> list[float]:
    return [round(t0 + k * dt, 6) for k in range(n)]


def test_one_far_future_stamp_is_dropped_and_the_stream_goes_on() -> None:
    c = StreamClock(ahead=5.0)
    feed(c, ticks(0.0, 10))
    got = c.offer(3600.9, 0.0, "bad")
    assert got.verdict == HELD and not got.accepted
    nxt = c.offer(1.0, 0.0, "good")
    assert nxt.verdict == OK and [s for s, _ in nxt.accepted] == [1.0]
    assert [(s, it) for s, it, _ in nxt.dropped] == [(3600.9, "bad")]
    assert "outlier" in nxt.dropped[0][2]
    assert feed(c, ticks(1.1, 5)) == ticks(1.1, 5)
    assert c.counters == {"held": 1, "dropped": 1, "resyncs": 0}


@pytest.mark.parametrize("jump", [3600.0, -600.0, 30.0, -30.0])
def test_a_real_clock_move_resyncs_after_agree_stamps_and_loses_none(jump: float) -> None:
    c = StreamClock(ahead=5.0, agree=3)
    before = ticks(1000.0, 20)
    after = ticks(before[-1] + 0.1 + jump, 20)
    verdicts = [c.offer(s, 0.0, s).verdict for s in before]
    assert set(verdicts) == {OK}
    got = [c.offer(s, 0.0, s) for s in after]
    assert [g.verdict for g in got[:3]] == [HELD, HELD, RESYNC]
    assert [s for g in got for s, _ in g.accepted] == after      # none lost, in order
    assert got[2].moved == pytest.approx(jump)
    assert c.counters["resyncs"] == 1 and c.counters["dropped"] == 0


def test_time_going_back_less_than_ahead_is_a_duplicate_until_it_passes_the_last() -> None:
    c = StreamClock(ahead=5.0)
    feed(c, ticks(0.0, 100))                          # last 9.9
    verdicts = [c.offer(s, 0.0).verdict for s in (7.05, 9.85, 9.9)]
    assert verdicts == [DUPLICATE] * 3 and c.counters["held"] == 0
    assert c.offer(10.0, 0.0).verdict == OK


def test_small_forward_steps_within_ahead_pass_without_a_resync() -> None:
    c = StreamClock(ahead=5.0)
    assert feed(c, [0.0, 0.1, 4.9, 5.0]) == [0.0, 0.1, 4.9, 5.0]
    assert c.counters["held"] == 0


def test_a_repeated_stamp_is_a_duplicate_not_a_backward_jump() -> None:
    c = StreamClock(ahead=5.0)
    feed(c, ticks(0.0, 100))
    for s in ticks(5.0, 50):             # a replay of the stream's own recent past
        assert c.offer(s, 0.0).verdict == DUPLICATE
    assert c.counters["resyncs"] == 0 and c.last == pytest.approx(9.9)


def test_the_receiver_clock_widens_the_window_by_rate() -> None:
    # realtime: a 120 s outage (no messages) is plausible after 120 s of receiver time
    c = StreamClock(ahead=5.0, rate=1.0)
    c.offer(10.0, now=100.0)
    assert c.offer(130.0, now=220.0).verdict == OK
    # ... but not after 2 s of receiver time; lockstep (rate None) has only `ahead`
    assert c.offer(400.0, now=222.0).verdict == HELD
    lock = StreamClock(ahead=5.0, rate=None)
    lock.offer(10.0, now=0.0)
    assert lock.offer(130.0, now=1e6).verdict == HELD


def test_outliers_that_disagree_never_resync() -> None:
    c = StreamClock(ahead=5.0, agree=3)
    feed(c, ticks(0.0, 10))
    for bad in (5000.0, 100.0, 9000.0, 50.0, 7000.0):   # garbage: never 3 that agree
        assert c.offer(bad, 0.0).verdict == HELD
    assert c.counters["resyncs"] == 0 and c.last == pytest.approx(0.9)
    assert c.offer(1.0, 0.0).verdict == OK


def test_sequence_numbers_far_ahead_are_held() -> None:
    c = StreamClock(ahead=1000)
    feed(c, list(range(100)))
    assert c.offer(10**9, 0.0).verdict == HELD
    assert c.offer(100, 0.0).verdict == OK and c.last == 100


@dataclasses.dataclass
class F:
    t: float
    clock: bool = True
    valid_until: float | None = None


def run_base(tb: TimeBase, frames: list[F]) -> list[F]:
    out = []
    for f in frames:
        out += [x for _, x in tb.inbound(f, 0.0, f.clock).accepted]
    return out


@pytest.mark.parametrize("jump", [3600.0, -600.0])
def test_time_base_keeps_mission_time_continuous_across_a_vehicle_clock_jump(jump: float) -> None:
    tb = TimeBase(ahead=5.0)
    before = [F(t) for t in ticks(100.0, 30)]
    event = F(before[-1].t + jump + 0.15, clock=False)     # between two held clock frames
    after = [F(t) for t in ticks(before[-1].t + 0.1 + jump, 30)]
    frames = [*before, after[0], event, *after[1:]]
    out = run_base(tb, frames)
    assert len(out) == len(frames)                           # none lost
    ts = [f.t for f in out if f.clock]
    assert ts == pytest.approx(ticks(100.0, 60))             # mission time runs on
    assert out[31].clock is False and out[31].t == pytest.approx(103.05)   # in link order
    assert tb.offset == pytest.approx(-jump)
    seg = tb.outbound(F(t=106.0, valid_until=110.0))         # back in the vehicle's clock
    assert seg.t == pytest.approx(106.0 + jump) and seg.valid_until == pytest.approx(110.0 + jump)


def test_time_base_reports_an_outlier_frame_and_hands_all_on_in_order() -> None:
    tb = TimeBase(ahead=5.0)
    frames = [*(F(t) for t in ticks(0.0, 10)), F(3600.0), F(0.95, clock=False), F(1.0)]
    got = [tb.inbound(f, 0.0, f.clock) for f in frames]
    out = [x for g in got for _, x in g.accepted]
    assert [f.t for f in out] == [*ticks(0.0, 10), 3600.0, 0.95, 1.0]
    assert [it.t for _, it, _ in got[-1].dropped] == [3600.0] and tb.offset == 0.0


def test_time_base_resyncs_a_link_whose_nav_and_dvl_frames_share_stamps() -> None:
    tb = TimeBase(ahead=5.0)
    stamps = [*ticks(10.0, 20), *ticks(10.0 + 2.0 + 3600.0, 20)]
    frames = [F(t) for t in stamps for _ in (0, 1)]        # a nav and a ping per tick
    out = run_base(tb, frames)
    assert len(out) == len(frames) and tb.clock.counters["resyncs"] == 1
    assert [f.t for f in out[::2]] == pytest.approx(ticks(10.0, 40))


def test_persistent_drops_within_the_window_only() -> None:
    p = Persistent(n=3, window_s=10.0)
    p.add(0.0)
    p.add(4.0, 1)
    assert p.why(4.0, "stamps") is None                 # 2 of 3
    p.add(9.0)
    assert p.why(9.0, "stamps") == "input rejected persistently: 3 stamps dropped in 9 s"
    assert p.why(10.5, "stamps") is None                # the oldest left the window
    p.add(30.0, 3)
    assert p.why(30.0, "x") == "input rejected persistently: 3 x dropped in 0 s"
