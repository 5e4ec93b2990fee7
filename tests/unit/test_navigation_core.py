"""Navigation core: pose from the nav buffer, soundings, quality checks and counters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.navigation.core import BEAM_REASONS, NavigationCore
from tests.reference.beam_oracle import soundings_from_ranges, soundings_from_ranges_batch

GOOD = np.array([23.0, 23.5, 24.0, 23.2])
ALL = np.ones(4, dtype=bool)


def nav_line(core: NavigationCore, n: int = 11, dt: float = 0.1, heading: float = 0.3,
             t0: float = 0.0) -> None:
    """Navs every dt from t0: moving north at 1.6 m/s, slight pitch and roll."""
    for k in range(n):
        core.on_nav(t0 + k * dt, 1.6 * k * dt, 5.0, 2.0, heading, 0.02, -0.03, 1.6)


def beam_counts(core: NavigationCore) -> dict[str, int]:
    return {k: core.counters[k] for k in BEAM_REASONS}


# ----------------------------------------------------------------------------- pose
def test_exact_pose_and_soundings_match_geometry() -> None:
    core = NavigationCore()
    nav_line(core)
    res = core.on_dvl(0.5, GOOD, ALL)
    assert res is not None
    pts, dep, beams = res
    exp_p, exp_d = soundings_from_ranges(0.8, 5.0, 2.0, 0.3, 0.02, -0.03, GOOD)
    np.testing.assert_allclose(pts, exp_p, rtol=0, atol=1e-12)
    np.testing.assert_allclose(dep, exp_d, rtol=0, atol=1e-12)
    assert beams.dtype == np.uint8 and beams.tolist() == [0, 1, 2, 3]
    assert core.counters["soundings"] == 4


def test_pose_interpolation_linear_and_heading_wrap() -> None:
    core = NavigationCore()
    core.on_nav(10.0, 0.0, 0.0, 2.0, math.radians(350), 0.0, 0.1, 1.6)
    core.on_nav(10.2, 2.0, -1.0, 3.0, math.radians(10), 0.04, 0.3, 1.6)
    n, e, d, h, p, r = core.pose_at(10.05)
    assert (n, e, d) == pytest.approx((0.5, -0.25, 2.25), abs=1e-12)
    assert math.degrees(h) % 360 == pytest.approx(355.0, abs=1e-9)  # the short way round
    assert (p, r) == pytest.approx((0.01, 0.15), abs=1e-12)
    # a ping between the two navs uses the interpolated pose
    res = core.on_dvl(10.1, GOOD, ALL)
    exp_p, exp_d = soundings_from_ranges(1.0, -0.5, 2.5, 0.0, 0.02, 0.2, GOOD)
    np.testing.assert_allclose(res[0], exp_p, atol=1e-9)
    np.testing.assert_allclose(res[1], exp_d, atol=1e-9)


def test_no_pose_cases_are_counted() -> None:
    core = NavigationCore(max_nav_gap_s=1.0, max_wait_s=0.0)
    assert core.on_dvl(1.0, GOOD, ALL) is None  # no nav at all
    core.on_nav(10.0, 0, 0, 2, 0, 0, 0, 1.6)
    core.on_nav(12.0, 3, 0, 2, 0, 0, 0, 1.6)  # a 2 s gap
    assert core.on_dvl(9.0, GOOD, ALL) is None  # before the buffer
    assert core.on_dvl(11.0, GOOD, ALL) is None  # across the gap
    assert core.on_dvl(12.5, GOOD, ALL) is None  # after the latest nav, no waiting
    assert core.counters["no_pose"] == 4 and core.counters["pings"] == 4
    assert core.counters["soundings"] == 0
    assert core.on_dvl(12.0, GOOD, ALL) is not None  # exact match still works


def test_ping_waits_for_the_next_nav() -> None:
    core = NavigationCore(max_wait_s=0.5)
    nav_line(core, n=3)  # navs at 0, 0.1, 0.2
    assert core.on_dvl(0.25, GOOD, ALL, tag="p25") is None
    assert core.counters["pending"] == 1 and core.counters["no_pose"] == 0
    released = core.on_nav(0.3, 0.48, 5.0, 2.0, 0.3, 0.02, -0.03, 1.6)
    assert len(released) == 1
    t, tag, res = released[0]
    assert t == 0.25 and tag == "p25"
    exp_p, _ = soundings_from_ranges(0.4, 5.0, 2.0, 0.3, 0.02, -0.03, GOOD)
    np.testing.assert_allclose(res[0], exp_p, atol=1e-9)
    # a waiting ping whose nav never comes expires on a much later ping
    assert core.on_dvl(0.35, GOOD, ALL) is None
    assert core.on_dvl(5.0, GOOD, ALL) is None
    assert core.counters["no_pose"] == 2


def test_nav_rejected_and_out_of_order() -> None:
    core = NavigationCore()
    core.on_nav(0.0, 0, 0, 2, 0, 0, 0, 1.6)
    core.on_nav(0.2, 2, 0, 2, 0, 0, 0, 1.6)
    core.on_nav(0.1, 1, 0, 2, 0, 0, 0, 1.6)  # late arrival is inserted in order
    core.on_nav(0.3, np.nan, 0, 2, 0, 0, 0, 1.6)
    assert core.counters["nav_rejected"] == 1 and core.counters["nav_out_of_order"] == 1
    assert core.pose_at(0.1)[0] == 1.0
    assert core.pose_at(0.15)[0] == pytest.approx(1.5)


def test_nav_buffer_is_pruned() -> None:
    core = NavigationCore(nav_buffer_s=5.0)
    for k in range(1000):
        core.on_nav(k * 0.1, k * 0.16, 0, 2, 0, 0, 0, 1.6)
    assert len(core._nav_t) < 200
    assert core.pose_at(99.9) is not None and core.pose_at(50.0) is None


# ----------------------------------------------------------------------------- checks
def test_counters_per_reason() -> None:
    core = NavigationCore(min_range=0.5, max_range=80.0, stuck_pings=0)  # stuck test off
    nav_line(core, n=30)
    # invalid flag (one beam), NaN, inf, too short, too long
    core.on_dvl(0.0, GOOD, np.array([1, 1, 0, 1], dtype=bool))
    core.on_dvl(0.1, [np.nan, 23.5, 24.0, 23.2], ALL)
    core.on_dvl(0.2, [np.inf, 23.5, 24.0, 23.2], ALL)
    core.on_dvl(0.3, [0.2, 23.5, 24.0, 23.2], ALL)
    core.on_dvl(0.4, [90.0, 23.5, 24.0, 23.2], ALL)
    assert beam_counts(core) == {"invalid_flag": 1, "non_finite": 2, "out_of_range": 2,
                                 "stuck": 0, "bad_depth": 0, "disagreement": 0, "jump": 0}
    # a beam that disagrees wildly with the other three
    res = core.on_dvl(0.5, [23.0, 23.5, 60.0, 23.2], ALL)
    assert res[2].tolist() == [0, 1, 3]
    assert core.counters["disagreement"] == 1
    # stuck: beam 0 repeats the exact same range; flagged from the 4th ping on
    core2 = NavigationCore(stuck_pings=4)
    nav_line(core2, n=30)
    kept0 = []
    for k in range(8):
        r = np.array([23.0, 23.5 + 0.01 * k, 24.0 - 0.01 * k, 23.2 + 0.02 * k])
        res = core2.on_dvl(0.1 * k, r, ALL)
        kept0.append(0 in res[2].tolist())
    assert kept0 == [True, True, True, False, False, False, False, False]
    assert core2.counters["stuck"] == 5
    # the run resets when the value changes
    res = core2.on_dvl(0.9, [23.1, 23.5, 24.0, 23.2], ALL)
    assert 0 in res[2].tolist()


def test_bad_depth_and_all_rejected_returns_empty() -> None:
    core = NavigationCore()
    core.on_nav(0.0, 0, 0, 2.0, 0.0, 0.0, math.radians(150), 1.6)  # nearly inverted
    res = core.on_dvl(0.0, [10.0, 10.0, 10.0, 10.0], ALL)
    assert res is not None and res[0].shape == (0, 2) and res[1].shape == (0,)
    assert core.counters["bad_depth"] == 4
    res = core.on_dvl(0.0, GOOD, np.zeros(4, dtype=bool))
    assert res[0].shape == (0, 2) and core.counters["invalid_flag"] == 4


def test_two_beams_are_not_tested_for_disagreement() -> None:
    core = NavigationCore()
    nav_line(core)
    res = core.on_dvl(0.5, [23.0, 70.0, np.nan, np.nan], np.array([1, 1, 0, 0], dtype=bool))
    assert res[2].tolist() == [0, 1] and core.counters["disagreement"] == 0


def test_geometry_override_per_ping() -> None:
    core = NavigationCore()
    nav_line(core)
    res = core.on_dvl(0.5, GOOD, ALL, janus_deg=20.0, azimuths_deg=(0, 90, 180, 270))
    exp_p, exp_d = soundings_from_ranges(0.8, 5.0, 2.0, 0.3, 0.02, -0.03, GOOD, 20.0,
                                         (0, 90, 180, 270))
    np.testing.assert_allclose(res[0], exp_p, atol=1e-12)
    np.testing.assert_allclose(res[1], exp_d, atol=1e-12)


# ----------------------------------------------------------------------------- batch
def process_batch(self: NavigationCore, t, ranges, valid):
    """An oracle for `on_dvl` (vectorised, independent): m pings already covered by the
    nav buffer, in time order; updates the core's stuck-beam runs and counters as on_dvl
    would. Returns points (k, 2), depths (k,), beams (k,) and the ping row of each."""
    tt = np.atleast_1d(np.asarray(t, dtype=float))
    rr = np.asarray(ranges, dtype=float).reshape(tt.shape[0], self.nb)
    vv = np.asarray(valid).astype(bool).reshape(tt.shape[0], self.nb)
    m, nb = rr.shape
    c = self.counters
    c["pings"] += m
    if m == 0:
        e2, e1, eb = (np.empty((0, 2)), np.empty(0), np.empty(0, dtype=np.uint8))
        return e2, e1, eb, np.empty(0, dtype=np.intp)
    pose, has = _poses(self, tt)
    c["no_pose"] += int(m - has.sum())

    ok = np.broadcast_to(has[:, None], (m, nb)).copy()
    flag_bad = ok & ~vv
    c["invalid_flag"] += int(flag_bad.sum())
    ok &= vv
    fin = np.isfinite(rr)
    c["non_finite"] += int((ok & ~fin).sum())
    ok &= fin
    # stuck run lengths over the eligible (flag valid, finite) samples of each beam
    stuck = np.zeros((m, nb), dtype=bool)
    for i in range(nb):
        rows = np.flatnonzero(ok[:, i])
        if rows.size == 0:
            continue
        vals = rr[rows, i]
        same = np.empty(rows.size, dtype=bool)
        same[0] = vals[0] == self._stuck_last[i]
        same[1:] = vals[1:] == vals[:-1]
        pos = np.arange(rows.size)
        start = np.maximum.accumulate(np.where(~same, pos, -1))
        run = np.where(start < 0, self._stuck_run[i] + pos + 1, pos - start + 1)
        self._stuck_last[i] = float(vals[-1])
        self._stuck_run[i] = int(run[-1])
        if self.stuck_pings > 0:
            stuck[rows, i] = run >= self.stuck_pings
    rng_ok = (rr >= self.min_range) & (rr <= self.max_range)
    c["out_of_range"] += int((ok & ~rng_ok).sum())
    ok &= rng_ok
    c["stuck"] += int((ok & stuck).sum())
    ok &= ~stuck

    safe_r = np.where(ok, rr, 0.0)
    pts, dep = soundings_from_ranges_batch(pose[:, 0], pose[:, 1], pose[:, 2], pose[:, 3],
                                           pose[:, 4], pose[:, 5], safe_r, self.janus_deg,
                                           self.azimuths_deg)
    pts = pts.reshape(m, nb, 2)
    dep = dep.reshape(m, nb)
    dep_ok = dep > 0
    c["bad_depth"] += int((ok & ~dep_ok).sum())
    ok &= dep_ok
    cnt = ok.sum(axis=1)
    multi = cnt >= 3
    if np.any(multi):
        dm = np.where(ok, dep, np.nan)[multi]
        med = np.nanmedian(dm, axis=1)
        tol = np.maximum(self.disagreement_floor_m, self.max_beam_disagreement * np.abs(med))
        bad = ok[multi] & (np.abs(dm - med[:, None]) > tol[:, None])
        c["disagreement"] += int(bad.sum())
        okm = ok[multi] & ~bad
        ok[multi] = okm
    rows, beams = np.nonzero(ok)
    c["soundings"] += int(rows.size)
    return (pts[rows, beams], dep[rows, beams], beams.astype(np.uint8),
            rows.astype(np.intp))

def _poses(self: NavigationCore, t):
    """Poses (m, 6) at times t (m,) and whether each is available."""
    m = t.shape[0]
    out = np.zeros((m, 6))
    if not self._nav_t:
        return out, np.zeros(m, dtype=bool)
    ts = np.asarray(self._nav_t)
    nav = np.asarray(self._nav)
    i = np.searchsorted(ts, t, side="left")
    nt = ts.shape[0]
    ic = np.minimum(i, nt - 1)
    exact = (i < nt) & (ts[ic] == t)
    inner = (i > 0) & (i < nt) & ~exact
    i0 = np.maximum(ic - 1, 0)
    gap = ts[ic] - ts[i0]
    inner &= gap <= self.max_nav_gap_s
    has = exact | inner
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(inner, (t - ts[i0]) / np.where(gap > 0, gap, 1.0), 0.0)
    a = nav[i0]
    b = nav[ic]
    interp = a[:, :6] + w[:, None] * (b[:, :6] - a[:, :6])
    dh = (b[:, 3] - a[:, 3] + np.pi) % (2 * np.pi) - np.pi
    interp[:, 3] = a[:, 3] + w * dh
    out = np.where(exact[:, None], b[:, :6], interp)
    return out, has


def test_process_batch_equals_per_ping() -> None:
    rng = np.random.default_rng(9)
    m = 400
    t = np.arange(m) * 0.1 + 0.05
    ranges = 23.0 + rng.normal(0, 0.3, (m, 4))
    valid = rng.random((m, 4)) > 0.05
    ranges[rng.random((m, 4)) < 0.03] = np.nan
    ranges[rng.random((m, 4)) < 0.02] = 200.0
    ranges[rng.random((m, 4)) < 0.02] = 70.0  # disagreement
    ranges[100:120, 2] = 22.5  # stuck
    ranges[300:310, :] = 0.1  # too short
    a = NavigationCore(stuck_pings=5, nav_buffer_s=100.0)
    b = NavigationCore(stuck_pings=5, nav_buffer_s=100.0)
    for core in (a, b):
        for k in range(m + 1):
            h = 0.3 + 0.01 * k
            core.on_nav(k * 0.1, 0.16 * k, 0.1 * math.sin(k / 10), 2.0, h, 0.02, -0.03, 1.6)
    pts, dep, beams, ping = process_batch(a, t, ranges, valid)
    rp, rd, rb, rk = [], [], [], []
    for k in range(m):
        res = b.on_dvl(t[k], ranges[k], valid[k])
        rp.append(res[0])
        rd.append(res[1])
        rb.append(res[2])
        rk.append(np.full(res[2].shape, k))
    np.testing.assert_allclose(pts, np.concatenate(rp), rtol=0, atol=1e-9)
    np.testing.assert_allclose(dep, np.concatenate(rd), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(beams, np.concatenate(rb))
    np.testing.assert_array_equal(ping, np.concatenate(rk))
    assert a.counters == b.counters
    for reason in ("invalid_flag", "non_finite", "out_of_range", "stuck", "disagreement"):
        assert a.counters[reason] > 0, reason


def test_process_batch_without_pose() -> None:
    core = NavigationCore()
    nav_line(core, n=5)
    pts, dep, beams, ping = process_batch(core, [0.1, 5.0], np.tile(GOOD, (2, 1)),
                                               np.ones((2, 4), dtype=bool))
    assert ping.tolist() == [0, 0, 0, 0] and core.counters["no_pose"] == 1
