"""The simulated single-beam sounder ([sensor] kind "single-beam", docs/design.md §4.2): one
range a ping along the tilted axis, a wide beam's shortest range within its cone, checked
against trigonometry and a dense brute-force search of the cone; its fixed random draws;
and the mission file → SimParams → the link's dvl message."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from domain import config as mcfg
from domain.geometry import rotation_body_to_ned
from proto import messages as m
from sim.core import DVL, SimParams
from sim.core.sensors import CONE_RING, cone_rays
from sim.core.vehicle import VehicleState
from sim.model import SimModel, sim_params
from sim.terrain import Terrain

from ..integration.conftest import REPO

QUIET = replace(SimParams(), range_noise_abs_m=0.0, range_noise_frac=0.0, dropout_prob=0.0)
SINGLE = replace(QUIET, janus_deg=0.0, azimuths_deg=(0.0,), beam_width_deg=25.0)


def plane(d0: float = 20.0, slope_deg: float = 0.0) -> Terrain:
    """A plane bed, depth d0 at the origin, deepening northward at slope_deg (bilinear
    interpolation is exact on a plane)."""
    ax = np.arange(-400.0, 401.0, 20.0)
    gn, _ = np.meshgrid(ax, ax, indexing="ij")
    return Terrain(ax, ax, d0 + math.tan(math.radians(slope_deg)) * gn)


def state(pitch: float = 0.0, roll: float = 0.0, heading: float = 0.0) -> VehicleState:
    return VehicleState(0.0, 0.0, 0.0, 2.0, heading, pitch, roll, 1.6)


def one(p: SimParams, terrain: Terrain, st: VehicleState, seed: int = 0
        ) -> tuple[float, bool]:
    (r, v), = DVL(p).ping_many([st], terrain, np.random.default_rng(seed))
    assert r.shape == v.shape == (1,)
    return float(r[0]), bool(v[0])


def dense_min(terrain: Terrain, st: VehicleState, half_deg: float, n: int = 4000) -> float:
    """The shortest range within the cone about the body's vertical axis: n rays spread
    uniformly over the cone's solid angle (Fibonacci spiral), the oracle."""
    k = np.arange(n) + 0.5
    cos_t = 1.0 - k / n * (1.0 - math.cos(math.radians(half_deg)))
    phi = math.pi * (1.0 + 5.0 ** 0.5) * k
    sin_t = np.sqrt(1.0 - cos_t ** 2)
    body = np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=1)
    dirs = body @ rotation_body_to_ned(st.heading, st.pitch, st.roll).T
    r, hit = terrain.cast_beams(np.array([st.north, st.east, st.depth]), dirs, 200.0)
    return float(np.min(r[hit]))


def test_cone_rays_are_unit_vectors_at_the_axis_and_both_rings() -> None:
    axis = np.array([[0.0, 0.0, 1.0], [0.2, -0.1, 0.97]])
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    rays = cone_rays(axis, math.radians(12.5), np.array([0.0, 0.37]))
    assert rays.shape == (2, 1 + 2 * CONE_RING, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=2), 1.0, atol=1e-12)
    ang = np.degrees(np.arccos(np.clip(np.einsum("kj,krj->kr", axis, rays), -1, 1)))
    want = [0.0] + [6.25] * CONE_RING + [12.5] * CONE_RING
    np.testing.assert_allclose(ang, [want, want], atol=1e-6)
    # a ring's rays are evenly spread around the axis: their sum points along it
    ring = rays[:, 1 + CONE_RING:].sum(axis=1)
    np.testing.assert_allclose(np.cross(ring, axis), 0.0, atol=1e-12)


def test_level_vehicle_over_a_flat_bed_ranges_the_vertical_distance() -> None:
    r, ok = one(SINGLE, plane(20.0), state())
    assert ok and r == pytest.approx(18.0, abs=1e-9)


def test_a_narrow_beam_follows_the_attitude() -> None:
    narrow = replace(SINGLE, beam_width_deg=0.0)
    for pitch, roll in ((0.17, 0.0), (0.0, -0.12), (0.1, 0.08)):
        r, ok = one(narrow, plane(20.0), state(pitch, roll))
        # the body's z axis leans by acos(cos p cos r) from the vertical
        assert ok and r == pytest.approx(18.0 / (math.cos(pitch) * math.cos(roll)), rel=1e-9)


def test_a_mounting_tilt_is_the_axis_of_the_beam() -> None:
    tilted = replace(SINGLE, janus_deg=20.0, azimuths_deg=(90.0,), beam_width_deg=0.0)
    r, ok = one(tilted, plane(20.0), state())
    assert ok and r == pytest.approx(18.0 / math.cos(math.radians(20.0)), rel=1e-9)


@pytest.mark.parametrize("pitch_deg,slope_deg", [(10.0, 0.0), (0.0, 8.0), (6.0, -9.0),
                                                 (11.0, 5.0)])
def test_a_wide_beam_returns_about_the_shortest_range_in_its_cone(pitch_deg, slope_deg):
    ter, st = plane(20.0, slope_deg), state(math.radians(pitch_deg))
    exact = dense_min(ter, st, 12.5)
    narrow, _ = one(replace(SINGLE, beam_width_deg=0.0), ter, st)
    for seed in range(20):
        r, ok = one(SINGLE, ter, st, seed)
        # never shorter than the true first echo (but for the oracle's own ray spacing),
        # within 1.2 % of it (the rays' spacing; the range noise is 0.8 % here)
        assert ok and exact * (1 - 1e-4) <= r <= exact * 1.012, (seed, r, exact)
    if pitch_deg + slope_deg < 12.5 and slope_deg > -12.5 + pitch_deg:
        # the perpendicular to the plane is inside the cone: the first echo is its distance,
        # well short of the axis's range
        assert exact == pytest.approx(18.0 * math.cos(math.radians(slope_deg)), rel=1e-4)
        assert narrow > exact * 1.008


def test_range_noise_and_limits() -> None:
    p = replace(SINGLE, range_noise_abs_m=0.05, range_noise_frac=0.005)
    dvl, rng = DVL(p), np.random.default_rng(3)
    out = dvl.ping_many([state()] * 4000, plane(20.0), rng)
    r = np.array([x[0][0] for x in out])
    assert r.mean() == pytest.approx(18.0, abs=0.005)
    assert r.std() == pytest.approx(0.05 + 0.005 * 18.0, rel=0.05)
    assert not one(replace(SINGLE, max_range=15.0), plane(20.0), state())[1]      # too deep
    dry = Terrain(np.array([-100.0, 100.0]), np.array([-100.0, 100.0]), np.full((2, 2), np.nan))
    r, ok = one(SINGLE, dry, state())
    assert not ok and math.isnan(r)


def test_fixed_draws_batching_and_faults() -> None:
    states = [replace(state(0.05 * math.sin(k), 0.03), t=0.1 * k, north=1.6 * k * 0.1)
              for k in range(50)]
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    batched = DVL(SINGLE).ping_many(states, plane(20.0, 3.0), a)
    single, d = [], DVL(SINGLE)
    for s in states:
        single += d.ping_many([s], plane(20.0, 3.0), b)
    assert all(np.array_equal(x[0], y[0]) for x, y in zip(batched, single, strict=True))
    # 4 numbers a ping (noise, dropout, fault value, the rings' turn) whatever the data
    c = np.random.default_rng(9)
    DVL(SINGLE).ping_many(states, Terrain(np.array([0.0, 1.0]), np.array([0.0, 1.0]),
                                          np.full((2, 2), np.nan)), c)
    ref = np.random.default_rng(9)
    ref.random(4 * len(states))
    assert a.random() == b.random() == c.random() == ref.random()
    off = DVL(SINGLE)
    off.set_fault("off")
    (r, v), = off.ping_many([state()], plane(20.0), np.random.default_rng(0))
    assert r.shape == (1,) and not v[0]


def test_the_mission_file_gives_the_sounder_and_its_link_message() -> None:
    cfg = mcfg.load(REPO / "configs" / "claytor-single-beam.toml",
                    {"sensor": {"tilt_deg": 5.0, "tilt_azimuth_deg": 90.0}})
    p = sim_params(cfg)
    assert (p.janus_deg, p.azimuths_deg, p.beam_width_deg) == (5.0, (90.0,), 25.0)
    dvl4 = sim_params(mcfg.load(REPO / "configs" / "claytor.toml"))
    assert (dvl4.janus_deg, dvl4.azimuths_deg, dvl4.beam_width_deg) == (
        30.0, (45.0, 135.0, 225.0, 315.0), 0.0)
    model = SimModel(cfg, Terrain.load(cfg.sim.terrain))
    model.step(0.1)
    fields = model.ping()
    assert fields is not None
    d = m.Dvl.decode(m.Dvl(**fields).encode())
    assert d.ranges.shape == (1,) and d.janus_deg == 5.0 and d.azimuths_deg == (90.0,)


@pytest.mark.parametrize("line,error", [
    ('kind = "multibeam"', "[sensor] kind: 'multibeam' is not one of ['dvl4', 'single-beam']"),
    ("beam_width_deg = 90.0", "[sensor] beam_width_deg: must be <= 60, got 90.0"),
    ("tilt_deg = -5", "[sensor] tilt_deg: must be >= 0, got -5"),
    ("rays = 3", "[sensor] rays: unknown key (expected one of ['beam_width_deg', 'kind', "
                 "'tilt_azimuth_deg', 'tilt_deg'])")])
def test_a_bad_sensor_table_stops_the_mission_in_one_line(tmp_path, line, error) -> None:
    text = (REPO / "configs" / "claytor-single-beam.toml").read_text()
    path = tmp_path / "bad.toml"
    terrain = REPO / "configs" / "claytor_terrain.npz"
    path.write_text(text[:text.index("[sensor]")].replace(
        'terrain = "claytor_terrain.npz"', f'terrain = "{terrain}"') + f"[sensor]\n{line}\n")
    r = subprocess.run([sys.executable, "-m", "isobath", "mission", "--config", str(path),
                        "--out", str(tmp_path / "m")], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and r.stderr.strip() == f"error: {error}", r.stderr
    assert not (tmp_path / "m" / "logs").exists()
