"""The typed mission configuration: every key missing / of the wrong type / out of range /
unknown gives one ConfigError line naming its table and key; the whole-mission checks (the
area, the start in it, the prior, the level); the defaults agree with the model dataclasses;
and a bad file stops `isobath mission` and a service with exit 2 before anything starts."""

from __future__ import annotations

import copy
import dataclasses
import math
import subprocess
import sys
import tomllib

import pytest

from domain import config as mcfg
from domain.config import TABLES, ConfigError, MissionConfig, gp_model
from domain.gp import GPParams, PriorLine
from sim.core.params import SimParams
from sim.model import sim_params

from ..integration.conftest import REPO

MISSION = REPO / "configs" / "claytor.toml"
RAW = tomllib.loads(MISSION.read_text())
KEYS = [(t, f.name) for t, cls in TABLES.items() for f in dataclasses.fields(cls)]

#: a value out of range (or otherwise invalid with the right type) for every key that has a
#: range; the keys that take any string are listed in ANY_STRING
OUT_OF_RANGE = {
    ("mission", "vehicle"): "a/b", ("mission", "steps"): 0, ("mission", "level"): 0.0,
    ("area", "polygon"): [[0.0, 0.0], [1.0, 1.0]],
    ("prior", "line"): [[0.0, 0.0]], ("prior", "depth_max"): 0.0, ("prior", "width"): -1.0,
    ("gp", "sigma_f"): 0.0, ("gp", "length_scale"): -40.0, ("gp", "sigma_n"): 0.0,
    ("gp", "retain_distance"): 0.0, ("gp", "local_radius"): -1.0,
    ("gp", "adapt"): "fast", ("gp", "adapt_every"): 0, ("gp", "adapt_min_samples"): 5,
    ("objective", "beta"): -0.5, ("objective", "confidence"): 1.0,
    ("planner", "kind"): "fastest", ("planner", "horizon"): 0, ("planner", "step"): 0.0,
    ("planner", "actions_deg"): [], ("planner", "seed"): -1, ("planner", "budget"): 0,
    ("planner", "deadline_s"): 0.0, ("planner", "exploration"): -0.1,
    ("planner", "sample_delay_s"): -3.0,
    ("vehicle", "start"): [1.0, 2.0], ("vehicle", "speed"): 0.0, ("vehicle", "depth"): -2.0,
    ("vehicle", "tls"): "yes", ("vehicle", "link"): "serial", ("vehicle", "mavlink_system"): 0,
    ("sim", "clock"): "x0", ("sim", "dvl_rate"): 0.0, ("sim", "janus_deg"): 90.0,
    ("sim", "azimuths_deg"): [45.0, 135.0, 225.0], ("sim", "seed"): -1,
    ("sim", "max_range"): 0.0, ("sim", "range_noise"): -0.05, ("sim", "nav_drift"): -1.0,
    ("sim", "heading_noise_deg"): -0.1, ("sim", "attitude_deg"): -1.0,
    ("sim", "dropout_prob"): 1.5,
    ("mapping", "grid_spacing"): 0.0, ("mapping", "grid_period_s"): -10.0,
    ("logger", "chunk_size"): 1000, ("logger", "fsync_period_s"): 0.0,
    ("logger", "max_bytes"): 1000,
    ("mission", "origin"): [91.0, 0.0], ("area", "polygon_latlon"): [[0.0, 0.0], [1.0, 1.0]],
    ("area", "file"): "no-such-area.plan", ("prior", "line_latlon"): [[0.0, 0.0]],
    ("prior", "file"): "no-such-line.geojson",
    ("sensor", "kind"): "multibeam", ("sensor", "beam_width_deg"): 61.0,
    ("sensor", "tilt_deg"): -1.0, ("sensor", "tilt_azimuth_deg"): 400.0,
}
ANY_STRING = {("mission", "name"), ("sim", "terrain"), ("mapping", "journal"),
              ("vehicle", "pki"), ("vehicle", "mavlink")}
REQUIRED = {("area", "polygon"), ("prior", "line"), ("vehicle", "start")}


def raw(**tables: dict) -> dict:
    r = copy.deepcopy(RAW)
    for t, vals in tables.items():
        r.setdefault(t, {}).update(vals)
    return r


def error(r: dict) -> str:
    with pytest.raises(ConfigError) as e:
        mcfg.validate(r, base_dir=MISSION.parent)
    text = str(e.value)
    assert "\n" not in text, text
    return text


def wrong_type(tbl: str, k: str) -> object:
    """A value of the wrong type for the key (by its field's annotation)."""
    ann = next(f.type for f in dataclasses.fields(TABLES[tbl]) if f.name == k)
    return {"float": "deep", "int": 2.5, "str": [1]}.get(str(ann), "not a list")


def test_the_sweep_covers_every_key():
    assert set(OUT_OF_RANGE) | ANY_STRING == set(KEYS)


@pytest.mark.parametrize("tbl,k", KEYS)
def test_wrong_type(tbl, k):
    assert error(raw(**{tbl: {k: wrong_type(tbl, k)}})).startswith(f"[{tbl}] {k}: ")


@pytest.mark.parametrize("tbl,k", sorted(OUT_OF_RANGE))
def test_out_of_range(tbl, k):
    assert error(raw(**{tbl: {k: OUT_OF_RANGE[tbl, k]}})).startswith(f"[{tbl}] {k}: ")


@pytest.mark.parametrize("tbl,k", [(t, k) for t, k in KEYS
                                   if wrong_type(t, k) == "deep"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, True])
def test_numbers_are_finite_and_not_booleans(tbl, k, bad):
    assert error(raw(**{tbl: {k: bad}})).startswith(f"[{tbl}] {k}: expected a finite number")


@pytest.mark.parametrize("tbl,k", KEYS)
def test_missing_key_is_required_or_defaulted(tbl, k):
    r = raw()
    r.get(tbl, {}).pop(k, None)
    if (tbl, k) in REQUIRED:
        assert error(r).startswith(f"[{tbl}] {k}: required")
    else:
        default = next(f.default for f in dataclasses.fields(TABLES[tbl]) if f.name == k)
        assert getattr(getattr(mcfg.validate(r), tbl), k) == default


@pytest.mark.parametrize("tbl", sorted(TABLES))
def test_unknown_key_names_table_and_key(tbl):
    assert error(raw(**{tbl: {"colour": 1}})).startswith(f"[{tbl}] colour: unknown key")


def test_unknown_table_and_non_table():
    assert error(raw(vehicles={"speed": 1.0})).startswith("[vehicles]: unknown table")
    r = raw()
    r["gp"] = 5
    assert error(r) == "[gp]: must be a table"


def test_bow_tie_area_is_rejected():
    bow_tie = [[-300.0, -400.0], [300.0, 400.0], [300.0, -400.0], [-300.0, 400.0]]
    assert error(raw(area={"polygon": bow_tie})).startswith("[area] polygon: ")


def test_start_outside_the_area_is_rejected():
    assert error(raw(vehicle={"start": [900.0, 10.0, 0.0]})) == \
        "[vehicle] start: (900, 10) is outside [area] polygon"


def test_prior_line_points_must_differ_and_level_be_reachable():
    assert error(raw(prior={"line": [[1.0, 2.0], [1.0, 2.0]]})).startswith("[prior] line: ")
    assert error(raw(mission={"level": 25.5})).startswith("[mission] level: ")
    assert error(raw(mission={"level": 40.5}, prior={"depth_max": 40.0})).startswith(
        "[mission] level: ")
    assert mcfg.validate(raw(mission={"level": 40.0}, prior={"depth_max": 40.0}))  # flat prior
    assert mcfg.validate(raw(mission={"level": 30.0}, prior={"depth_max": 40.0}))


def test_a_valid_mission_is_typed_frozen_and_round_trips():
    cfg = mcfg.load(MISSION)
    assert isinstance(cfg, MissionConfig) and cfg.planner.actions_deg[0] == -90.0
    assert cfg.vehicle.start == (-6.0, -364.0, 110.0) and cfg.sim.lockstep
    assert cfg.sim.terrain == str(MISSION.parent / "claytor_terrain.npz")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.gp.sigma_n = 1.0        # type: ignore[misc]
    assert mcfg.validate(cfg.as_dict()) == cfg
    assert mcfg.validate(tomllib.loads(mcfg.dumps(cfg))) == cfg
    assert cfg.as_dict()["area"]["polygon"] == RAW["area"]["polygon"]     # lists again


def test_overrides_and_replace_are_validated():
    cfg = mcfg.load(MISSION, {"planner": {"kind": "lawnmower"}, "sim": {"clock": "x10"}})
    assert cfg.planner.kind == "lawnmower" and cfg.sim.clock_factor == 10.0
    assert cfg.replace(sim={"clock": "realtime"}).sim.clock_factor == 1.0
    with pytest.raises(ConfigError, match=r"^\[gp\] sigma_n: must be > 0"):
        cfg.replace(gp={"sigma_n": 0.0})
    with pytest.raises(ConfigError, match=r"^\[planner\] seed: must be >= 0"):
        mcfg.load(MISSION, {"planner": {"seed": -1}})


def test_file_errors_are_one_line(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        mcfg.load(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[mission]\nsteps = = 3\n")
    with pytest.raises(ConfigError, match="not valid TOML") as e:
        mcfg.load(bad)
    assert "\n" not in str(e.value)


def test_model_defaults_agree_with_the_config():
    cfg = mcfg.load(MISSION)
    params, prior = gp_model(cfg)
    assert params == GPParams(**dataclasses.asdict(mcfg.GPTable()))
    assert GPParams() == GPParams(**dataclasses.asdict(mcfg.GPTable()))
    default_prior = PriorLine(line=prior.line)
    assert (default_prior.depth_max, default_prior.width) == (
        mcfg.PriorTable.depth_max, mcfg.PriorTable.width)
    defaults = mcfg.validate({"area": RAW["area"], "prior": RAW["prior"],
                              "vehicle": {"start": RAW["vehicle"]["start"]}})
    assert sim_params(defaults) == SimParams()


# ------------------------------------------------------------------ before any process
def bad_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(mcfg.dumps(mcfg.load(MISSION)).replace(
        "start = [-6.0, -364.0, 110.0]", "start = [900.0, 10.0, 0.0]"))
    return path


def one_line_exit_2(cmd: list[str]) -> str:
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    return r.stderr.strip()


def test_isobath_mission_with_a_bad_file_starts_nothing(tmp_path):
    out = tmp_path / "mission"
    line = one_line_exit_2([sys.executable, "-m", "isobath", "mission", "--config",
                            str(bad_file(tmp_path)), "--out", str(out)])
    assert line == "error: [vehicle] start: (900, 10) is outside [area] polygon"
    assert not (out / "logs").exists() or not any((out / "logs").iterdir())


def test_isobath_mission_with_a_bow_tie_area(tmp_path):
    path = tmp_path / "bow.toml"
    path.write_text(MISSION.read_text().replace(
        "[[-42.0, -441.0], [428.0, -270.0], [161.0, 463.0], [-309.0, 292.0]]",
        "[[-42.0, -441.0], [161.0, 463.0], [428.0, -270.0], [-309.0, 292.0]]"))
    out = tmp_path / "mission"
    line = one_line_exit_2([sys.executable, "-m", "isobath", "mission", "--config", str(path),
                            "--out", str(out), "--steps", "2"])
    assert line.startswith("error: [area] polygon: ")
    assert not (out / "logs").exists()


@pytest.mark.parametrize("module", ["services.mapping", "sim"])
def test_a_service_with_a_bad_file_exits_2_in_one_line(tmp_path, module):
    line = one_line_exit_2([sys.executable, "-m", module, "--config", str(bad_file(tmp_path)),
                            "--connect", "tcp/127.0.0.1:9"])
    assert line == "error: [vehicle] start: (900, 10) is outside [area] polygon"
