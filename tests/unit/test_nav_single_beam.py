"""Single-beam soundings in navigation (docs/design.md §4.2): one sounding a ping at the
tilted axis's hit point (against the elementary-rotation oracle), the checks a lone beam gets
(range limits, stuck, the jump test against the recent soundings, in place of the beam
disagreement test), the dvl message of any beam count, and the fallback footprint a single
beam retains (against a greedy retention of dense on-track soundings)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from domain import config
from domain.fallback import footprint, statement
from domain.gp import LocalGP
from proto import messages as m
from proto.schema import ProtoError
from services.navigation.core import BEAM_REASONS, NavigationCore, SoundingsStream
from services.planner.core.receding_horizon import RecedingHorizon, prefix_set
from tests.reference.beam_oracle import soundings_from_ranges
from tests.unit.test_receding_horizon import MISSION, Vehicle

ONE = np.ones(1, dtype=bool)


def nav_line(core: NavigationCore, n: int = 60, dt: float = 0.1) -> None:
    """Navs every dt: heading 0.3 rad at 1.6 m/s, a slight pitch and roll."""
    for k in range(n):
        core.on_nav(k * dt, 1.6 * k * dt, 5.0, 2.0, 0.3, 0.02, -0.03, 1.6)


def ping(core: NavigationCore, t: float, r: float, valid: bool = True, janus: float = 0.0,
         az: float = 0.0):
    return core.on_dvl(t, [r], [valid], janus_deg=janus, azimuths_deg=(az,))


def reasons(core: NavigationCore) -> dict[str, int]:
    return {k: v for k, v in core.counters.items() if k in BEAM_REASONS and v}


@pytest.mark.parametrize("janus,az", [(0.0, 0.0), (12.0, 90.0), (30.0, -135.0)])
def test_one_sounding_at_the_tilted_axis_hit(janus, az) -> None:
    core = NavigationCore()          # the mission's 4-beam [sim] geometry: the ping's wins
    nav_line(core, 11)
    pts, dep, beams = ping(core, 0.5, 17.0, janus=janus, az=az)
    want_p, want_d = soundings_from_ranges(0.8, 5.0, 2.0, 0.3, 0.02, -0.03, [17.0], janus,
                                           (az,))
    np.testing.assert_allclose(pts, want_p, atol=1e-12)
    np.testing.assert_allclose(dep, want_d, atol=1e-12)
    assert beams.tolist() == [0] and core.counters["soundings"] == 1


def test_range_limits_flags_and_stuck() -> None:
    core = NavigationCore(min_range=0.5, max_range=80.0, stuck_pings=4)
    nav_line(core)
    for t, r, ok in ((0.1, 0.3, True), (0.2, 95.0, True), (0.3, np.nan, True),
                     (0.4, 17.0, False)):
        assert ping(core, t, r, ok)[1].size == 0
    assert reasons(core) == {"out_of_range": 2, "non_finite": 1, "invalid_flag": 1}
    kept = [ping(core, 1.0 + 0.1 * k, 17.25)[1].size for k in range(6)]
    assert kept == [1, 1, 1, 0, 0, 0] and core.counters["stuck"] == 3


def test_the_jump_test_rejects_a_spike_and_follows_a_real_step() -> None:
    core = NavigationCore(jump_window_s=2.0, jump_min=3)
    nav_line(core)
    depth = lambda res: float(res[1][0]) if res[1].size else None  # noqa: E731
    # the first soundings have no reference: accepted
    got = [depth(ping(core, 0.1 * k, 17.0 + 0.01 * k)) for k in range(5)]
    assert all(d is not None for d in got)
    # a spike off the recent median by more than max(3 m, 50 %): rejected, and not kept as
    # a reference
    assert depth(ping(core, 0.6, 5.0)) is None and core.counters["jump"] == 1
    assert depth(ping(core, 0.7, 17.1)) is not None
    # within the tolerance (3 m): accepted
    assert depth(ping(core, 0.8, 19.5)) is not None
    # a real step to 40 m: rejected until the recent soundings are older than 2 s ...
    step = [depth(ping(core, 0.9 + 0.1 * k, 40.0 + 0.01 * k)) for k in range(25)]
    assert step[0] is None and core.counters["jump"] > 1
    # ... then accepted (a reference of fewer than 3 soundings tests nothing), for good once
    # the last sounding before the step (t = 0.8 s) has left the window (t > 2.8 s)
    first = next(i for i, d in enumerate(step) if d is not None)
    assert 0.9 + 0.1 * first <= 2.8 + 1e-9 and all(d is not None for d in step[21:])


def test_a_four_beam_ping_never_gets_the_jump_test() -> None:
    core = NavigationCore()
    nav_line(core)
    for k in range(5):
        ping(core, 0.1 * k, 17.0)
    # beams at 60 m with two missing: no disagreement test (fewer than 3), no jump test
    res = core.on_dvl(0.6, [23.0, 60.0, np.nan, np.nan], [1, 1, 0, 0])
    assert res[2].tolist() == [0, 1] and core.counters["jump"] == 0


def test_beam_counts_may_change_between_pings() -> None:
    core = NavigationCore(stuck_pings=3)
    nav_line(core)
    assert ping(core, 0.1, 17.0)[1].size == 1
    res = core.on_dvl(0.2, [23.0, 23.5, 24.0, 23.2], np.ones(4, bool), janus_deg=30.0,
                      azimuths_deg=(45.0, 135.0, 225.0, 315.0))
    assert res[2].tolist() == [0, 1, 2, 3]
    six = core.on_dvl(0.3, np.full(6, 20.0) + np.arange(6) * 0.1, np.ones(6, bool),
                      janus_deg=20.0, azimuths_deg=tuple(range(0, 360, 60)))
    assert six[2].tolist() == list(range(6))
    # a ping whose arrays do not have the geometry's length: counted, no soundings
    bad = core.on_dvl(0.4, [17.0, 18.0], [1, 1], janus_deg=0.0, azimuths_deg=(0.0,))
    assert bad[1].size == 0 and core.counters["non_finite"] == 1


def test_the_dvl_message_carries_one_to_256_beams() -> None:
    one = m.Dvl(t=1.0, ping=3, ranges=np.array([17.5]), valid=np.array([1], np.uint8),
                janus_deg=0.0, azimuths_deg=(0.0,))
    back = m.Dvl.decode(one.encode())
    assert back.ranges.tolist() == [17.5] and back.azimuths_deg == (0.0,)
    stream = SoundingsStream(NavigationCore())
    stream.offer(m.Nav(t=1.0, north=0.0, east=0.0, depth=2.0, heading=0.0, pitch=0.0,
                       roll=0.0, speed=1.6))
    (payload,) = stream.offer(back)
    snd = m.Soundings.decode(payload)
    assert snd.ping == 3 and snd.depths.tolist() == [pytest.approx(19.5)]
    for n_r, n_v, n_a in ((1, 1, 2), (2, 1, 2), (0, 0, 0), (257, 257, 257)):
        bad = m.Dvl(t=1.0, ping=3, ranges=np.ones(n_r), valid=np.ones(n_v, np.uint8),
                    janus_deg=0.0, azimuths_deg=(0.0,) * n_a)
        with pytest.raises(ProtoError, match="same length"):
            m.Dvl.decode(bad.encode())


def greedy_retained(points: np.ndarray, spacing: float) -> int:
    """The retention rule written plainly: keep a point at least `spacing` from every kept
    one, in order."""
    kept: list[np.ndarray] = []
    for p in points:
        if all(math.dist(p, q) >= spacing for q in kept):
            kept.append(p)
    return len(kept)


@pytest.mark.parametrize("turn", [0.0, 45.0, 90.0])
def test_a_single_beam_footprint_is_what_on_track_soundings_retain(turn) -> None:
    c, s_ = math.cos(math.radians(turn)), math.sin(math.radians(turn))
    path = np.cumsum([[0.0, 0.0], [0.0, 30.0], [30.0 * s_, 30.0 * c], [0.0, 30.0]], axis=0)
    fp, before, after = footprint(path, 6.0, on_track=True)
    # soundings every 0.16 m along the track (1.6 m/s at 10 Hz), from the first segment's
    # start on, retained by the plain rule
    dense = np.concatenate([a + (b - a) * np.linspace(0, 1, 188)[1:, None]
                            for a, b in zip(path[:-1], path[1:], strict=True)])
    assert len(fp) == greedy_retained(dense, 6.0) == 15
    assert np.diff(np.r_[before, len(fp)]).tolist() == [5, 5, 5]
    u = np.diff(path, axis=0)[0] / 30.0
    off = fp[:5] - path[0]
    assert np.allclose(u[0] * off[:, 1] - u[1] * off[:, 0], 0.0)        # on the track
    # the default (a 4-beam DVL's zig-zag, ±3 m) fantasizes 9 a step
    assert np.diff(footprint(np.array([[0.0, 0.0], [0.0, 30.0], [0.0, 60.0]]), 6.0)[1]
                   ).tolist() == [9]


def test_the_planner_states_its_fallback_on_a_single_beam_footprint() -> None:
    cfg = config.load(MISSION, {"mission": {"steps": 4}, "planner": {"kind": "lawnmower"},
                                "sensor": {"kind": "single-beam"}})
    rh, car = RecedingHorizon(cfg), Vehicle(cfg)
    car.run(rh, 4)
    lead = cfg.planner.sample_delay_s * cfg.vehicle.speed
    for k, ep in enumerate(rh.epochs):
        data = prefix_set(car.samples, rh.arrivals[k - 1] if k else -1.0, rh.retain)
        pts = np.vstack([[ep["root"][1:]], np.vstack([ep["path"], ep["terminal"]])[:, 1:]])
        gp = LocalGP(rh.params, rh.prior, data)
        mine, dvl = (statement(gp, rh.level, rh.beta, pts, lead, on_track=o) for o in (True,
                                                                                   False))
        assert ep["fallback_expected"] == pytest.approx(mine.expected, abs=1e-9)
        assert ep["fallback_sd"] == pytest.approx(mine.sd, abs=1e-9)
        assert abs(mine.expected - dvl.expected) > 1e-6     # the footprint matters
