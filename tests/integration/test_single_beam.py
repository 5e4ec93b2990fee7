"""A single-beam mission end to end (issue 14's acceptance): `isobath mission` with
configs/claytor-single-beam.toml ([sensor] kind "single-beam"), 30 lockstep steps of the
default planner, every service a process. It completes with the guarantee's records, every
ping on the bus carries one beam and gives at most one sounding, and the retained soundings
lie on the true bed: RMS error < 1 m against the sim's terrain, sampled at the retained
points by `sim.terrain`'s bilinear interpolation (not the ray caster that made the ranges)."""

from __future__ import annotations

import json
import subprocess
import sys

import msgpack
import numpy as np
import pytest

from domain import config as mcfg
from proto import messages as msg
from services.logger.core.recorder import read_log
from sim.terrain import Terrain

from .conftest import REPO

pytestmark = pytest.mark.integration
STEPS = 30


def test_a_single_beam_mission_maps_the_true_bed(tmp_path) -> None:
    out = tmp_path / "mission"
    r = subprocess.run([sys.executable, "-m", "isobath", "mission", "--config",
                        str(REPO / "configs" / "claytor-single-beam.toml"), "--steps",
                        str(STEPS), "--seed", "3", "--out", str(out), "--timeout", "600"],
                       cwd=REPO, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-4000:]
    s = json.loads((out / "summary.json").read_text())
    assert len(s["cumulative_reward"]) == STEPS and s["segments"] == STEPS
    assert s["hypotheses_held"] and s["guarantee"]["complete"]
    assert len(s["guarantee"]["announced"]) == 4
    assert all(c["exit"] == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    assert mcfg.load(out / "mission.toml").sensor.kind == "single-beam"

    pings = soundings = 0
    for key, payload, _, _ in read_log(out):
        if key.endswith("/dvl"):
            d = msg.Dvl.decode(payload)
            assert d.ranges.shape == (1,) and d.janus_deg == 0.0
            pings += 1
        elif key.endswith("/soundings"):
            b = msgpack.unpackb(payload)
            n = msg.Soundings.decode(payload).depths.shape[0]
            assert n <= 1 and (n == 0 or b["beams"]["data"] == b"\x00")
            soundings += n
    assert pings > 0 and soundings == s["soundings"]["published"] > 0.9 * pings

    data = np.load(out / "samples.npz")
    pts, dep = data["points"], data["depths"]
    assert len(dep) == s["samples"]
    # about one retained sounding per 6 m of track: the fallback footprint's 5 a 30 m step
    # (a 4-beam DVL's zig-zag would be 9)
    assert 4.0 <= len(dep) / STEPS <= 6.0, len(dep)
    true = Terrain.load(REPO / "configs" / "claytor_terrain.npz").depth_at(pts)
    err = dep - true
    assert np.isfinite(err).all()
    rms = float(np.sqrt(np.mean(err ** 2)))
    print(f"single-beam: {len(dep)} samples, RMS error {rms:.3f} m, mean {err.mean():.3f} m, "
          f"max |error| {np.abs(err).max():.3f} m")
    assert rms < 1.0
