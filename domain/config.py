"""The mission file (TOML) as one frozen, typed configuration, validated whole before any
process starts (docs/design.md §2, §3.5: the keys, defaults and checks).

`load(path, overrides)` and `validate(raw, base_dir)` give a `MissionConfig` (one frozen
dataclass per table, holding the only defaults; arrays are tuples) or raise `ConfigError`,
one line naming the table and key (`[gp] sigma_n: must be > 0, got 0`). `cfg.replace(...)`
validates again; `cfg.as_dict()` (lists for arrays) is what summaries and `dumps(cfg)` write;
`gp_model(cfg)` is the one place the GP model is built. Transitional: `cfg["gp"]["sigma_f"]`
(read-only) for code not yet reading attributes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import operator
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, get_type_hints

from proto.keys import DEFAULT_VEHICLE

#: the default DVL: janus angle (deg from vertical) and beam azimuths (deg from the bow)
DEFAULT_JANUS_DEG = 30.0
DEFAULT_AZIMUTHS_DEG: tuple[float, float, float, float] = (45.0, 135.0, 225.0, 315.0)

if TYPE_CHECKING:
    from domain.gp import GPParams, PriorLine

PLANNER_KINDS = ("mcts-tr", "mcts", "lawnmower", "exhaustive", "survey")


class ConfigError(ValueError):
    """The mission file is invalid; the message (one line) names the table and key."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).splitlines()))


# ------------------------------------------------------------------------- key checks
#: a check turns the file's value into the typed one or raises ConfigError; `where` is
#: "[table] key"
Check = Callable[[str, Any], Any]


#: a number's bounds (`number(gt=0)`): keyword → (test, how the error says it)
BOUNDS = {"gt": (operator.gt, ">"), "ge": (operator.ge, ">="), "lt": (operator.lt, "<"),
          "le": (operator.le, "<=")}


def number(kind: type = float, **bounds: float) -> Check:
    """A finite number (`kind` int: an integer, never a float) → kind, within `bounds`."""
    types, what = ((int, float), "a finite number") if kind is float else (int, "an integer")

    def check(where: str, x: Any) -> Any:
        if isinstance(x, bool) or not isinstance(x, types) or (
                isinstance(x, float) and not math.isfinite(x)):
            raise ConfigError(f"{where}: expected {what}, got {x!r}")
        for name, bound in bounds.items():
            test, sign = BOUNDS[name]
            if not test(x, bound):
                raise ConfigError(f"{where}: must be {sign} {bound:g}, got {x!r}")
        return kind(x)
    return check


def text(where: str, x: Any) -> str:
    if not isinstance(x, str):
        raise ConfigError(f"{where}: expected a string, got {x!r}")
    return x


def listof(item: Check, what: str, *, n: int | None = None, min_n: int = 1) -> Check:
    """A list of `what` (exactly n items, or at least min_n), each checked by `item` → a
    tuple."""
    def check(where: str, x: Any) -> tuple[Any, ...]:
        if not isinstance(x, (list, tuple)) or len(x) < min_n or (n is not None and len(x) != n):
            raise ConfigError(f"{where}: expected {what}, got {x!r}")
        return tuple(item(where, v) for v in x)
    return check


#: a (north, east) point, metres
POINT = listof(number(), "a [north, east] pair", n=2)
POSITIVE, NONNEG = number(gt=0), number(ge=0)


def latlon(where: str, x: Any) -> tuple[float, float]:
    """A [lat, lon] pair, degrees WGS84."""
    lat, lon = listof(number(), "a [lat, lon] pair in degrees", n=2)(where, x)
    if abs(lat) > 90 or abs(lon) > 180:
        raise ConfigError(f"{where}: [lat, lon] must be within ±90 and ±180 degrees, got {x!r}")
    return lat, lon


def flag(where: str, x: Any) -> bool:
    if not isinstance(x, bool):
        raise ConfigError(f"{where}: expected true or false, got {x!r}")
    return x


def choice(where: str, x: Any, choices: tuple[str, ...]) -> str:
    if x not in choices:
        raise ConfigError(f"{where}: {x!r} is not one of {list(choices)}")
    return str(x)


def optional(check: Check) -> Check:
    """`check`, or an empty list for "not given" (→ ())."""
    return lambda where, x: () if isinstance(x, (list, tuple)) and not x else check(where, x)


def vehicle_id(where: str, x: Any) -> str:
    v = str(x)
    if isinstance(x, (bool, float, list, dict)) or not v or any(c in v for c in "/*$?# "):
        raise ConfigError(f"{where}: {v!r} is not a valid id")
    return v


def planner_kind(where: str, x: Any) -> str:
    if x not in PLANNER_KINDS:
        raise ConfigError(f"{where}: {x!r} is not one of {list(PLANNER_KINDS)}")
    return str(x)


def clock_name(where: str, x: Any) -> str:
    if not isinstance(x, str) or not (x in ("lockstep", "realtime") or _factor(x) is not None):
        raise ConfigError(f"{where}: {x!r} must be lockstep, realtime or xFACTOR (e.g. x10)")
    return x


def _factor(name: str) -> float | None:
    try:
        f = float(name[1:]) if name.startswith("x") else math.nan
    except ValueError:
        return None
    return f if math.isfinite(f) and f > 0 else None


def key(default: Any, check: Check, required: str = "") -> Any:
    """A table field: its default (or `required`: the hint of a key with none) and check."""
    md = {"check": check, "required": required}
    return field(metadata=md) if required else field(default=default, metadata=md)


# ----------------------------------------------------------------------------- tables
class _Table:
    """Transitional, read-only item access (cfg["gp"]["sigma_f"]) for code not yet reading
    attributes."""

    def __getitem__(self, name: str) -> Any:
        return getattr(self, name)


@dataclass(frozen=True)
class MissionTable(_Table):
    vehicle: str = key(DEFAULT_VEHICLE, vehicle_id)
    steps: int = key(100, number(int, ge=1))
    level: float = key(15.0, POSITIVE)
    name: str = key("mission", text)
    #: WGS84 [lat, lon] of the local frame's (0, 0) (domain.geodesy); () = local metres only
    origin: tuple[float, ...] = key((), optional(latlon))


@dataclass(frozen=True)
class AreaTable(_Table):
    #: the operational area's vertices, (north, east) metres
    polygon: tuple[tuple[float, float], ...] = key(
        None, listof(POINT, "at least 3 [north, east] vertices", min_n=3),
        "required (a list of [north, east] vertices)")
    #: or the vertices as [lat, lon], or a GeoJSON / KML / .plan file (domain.geodesy)
    polygon_latlon: tuple[tuple[float, float], ...] = key(
        (), optional(listof(latlon, "at least 3 [lat, lon] vertices", min_n=3)))
    file: str = key("", text)


@dataclass(frozen=True)
class PriorTable(_Table):
    """The prior mean (`domain.gp.PriorLine` evaluates it): depth_max · (1 − (d/width)²)⁺, d the
    distance to the segment `line` = ((n0, e0), (n1, e1)) (beyond an end, to that end), m."""
    line: tuple[tuple[float, float], tuple[float, float]] = key(
        None, listof(POINT, "2 points [[n, e], [n, e]]", n=2), "required ([[n, e], [n, e]])")
    depth_max: float = key(25.0, POSITIVE)
    width: float = key(300.0, POSITIVE)
    #: or the line as [lat, lon] points, or a GeoJSON / KML LineString file
    line_latlon: tuple[tuple[float, float], ...] = key(
        (), optional(listof(latlon, "2 points [[lat, lon], [lat, lon]]", n=2)))
    file: str = key("", text)


def adapt_mode(where: str, x: Any) -> str:
    if x not in ("off", "ml"):
        raise ConfigError(f"{where}: {x!r} is not one of ['off', 'ml']")
    return str(x)


@dataclass(frozen=True)
class GPTable(_Table):
    """GP hyper-parameters (`domain.gp.GPParams`), metres: sigma_f the prior standard deviation
    of the depth, length_scale the kernel length, sigma_n the sounding noise standard deviation,
    retain_distance the minimum spacing of retained samples, local_radius the neighbourhood
    radius of a local prediction. adapt "ml": mapping re-fits sigma_f, length_scale, sigma_n
    and the prior mean's b0 + b1 p(x) by maximum likelihood (`domain.model_fit`) on the first
    j·adapt_every retained samples, j = 1, 2, ..., once there are adapt_min_samples."""
    sigma_f: float = key(5.0, POSITIVE)
    length_scale: float = key(40.0, POSITIVE)
    sigma_n: float = key(2.5, POSITIVE)
    retain_distance: float = key(6.0, POSITIVE)
    local_radius: float = key(40.0, POSITIVE)
    adapt: str = key("off", adapt_mode)
    adapt_every: int = key(100, number(int, ge=1))
    adapt_min_samples: int = key(100, number(int, ge=10))


@dataclass(frozen=True)
class ObjectiveTable(_Table):
    beta: float = key(2.0, NONNEG)
    #: the probability of the announced bound under the GP model (docs/guarantee.md §6)
    confidence: float = key(0.99, number(gt=0.5, lt=1))


@dataclass(frozen=True)
class PlannerTable(_Table):
    kind: str = key("mcts-tr", planner_kind)
    horizon: int = key(5, number(int, ge=1))
    step: float = key(30.0, POSITIVE)
    actions_deg: tuple[float, ...] = key((-90.0, -45.0, -15.0, 0.0, 15.0, 45.0, 90.0),
                                         listof(number(), "a non-empty list of degrees"))
    seed: int = key(0, number(int, ge=0))
    budget: int = key(2000, number(int, ge=1))
    deadline_s: float = key(5.0, POSITIVE)
    exploration: float = key(0.7, NONNEG)
    sample_delay_s: float = key(3.0, NONNEG)


@dataclass(frozen=True)
class VehicleTable(_Table):
    #: (north m, east m, heading degrees clockwise from north)
    start: tuple[float, float, float] = key(
        None, listof(number(), "[north, east, heading_deg]", n=3),
        "required ([north, east, heading_deg])")
    speed: float = key(1.6, POSITIVE)
    depth: float = key(2.0, NONNEG)
    #: the TCP link to the vehicle computer: mutual TLS with the mission's CA, `pki` holding
    #: ca.pem and gateway.pem/.key or vehicle.pem/.key (docs/security.md); false: plain TCP
    tls: bool = key(False, flag)
    pki: str = key("/etc/isobath/pki", text)
    #: "tcp" (proto/LINK.md) or "mavlink" (docs/mavlink.md): the autopilot at `mavlink`
    #: (pymavlink connection string, e.g. udpin:0.0.0.0:14550 or /dev/ttyUSB0,115200),
    #: MAVLink system id `mavlink_system`
    link: str = key("tcp", lambda w, x: choice(w, x, ("tcp", "mavlink")))
    mavlink: str = key("udpin:127.0.0.1:14550", text)
    mavlink_system: int = key(1, number(int, ge=1, le=255))


@dataclass(frozen=True)
class SimTable(_Table):
    terrain: str = key("", text)
    clock: str = key("lockstep", clock_name)
    dvl_rate: float = key(10.0, POSITIVE)
    janus_deg: float = key(DEFAULT_JANUS_DEG, number(gt=0, lt=90))
    azimuths_deg: tuple[float, ...] = key(DEFAULT_AZIMUTHS_DEG,
                                          listof(number(), "4 beam azimuths in degrees", n=4))
    seed: int = key(0, number(int, ge=0))
    max_range: float = key(80.0, POSITIVE)
    range_noise: float = key(0.05, NONNEG)
    nav_drift: float = key(0.02, NONNEG)
    heading_noise_deg: float = key(0.1, NONNEG)
    attitude_deg: float = key(1.0, NONNEG)
    dropout_prob: float = key(0.01, number(ge=0, le=1))

    @property
    def clock_factor(self) -> float | None:
        """None for lockstep, 1.0 for realtime, FACTOR for xFACTOR."""
        return None if self.lockstep else 1.0 if self.clock == "realtime" else _factor(self.clock)

    @property
    def lockstep(self) -> bool:
        return self.clock == "lockstep"


SENSOR_KINDS = ("dvl4", "single-beam")


def sensor_kind(where: str, x: Any) -> str:
    if x not in SENSOR_KINDS:
        raise ConfigError(f"{where}: {x!r} is not one of {list(SENSOR_KINDS)}")
    return str(x)


@dataclass(frozen=True)
class SensorTable(_Table):
    """The depth sounder (docs/design.md §4.2): "dvl4", the 4 beams of [sim] janus_deg and
    azimuths_deg; or "single-beam", one range along an axis tilted tilt_deg from the vertical
    towards tilt_azimuth_deg (from the bow, clockwise), its cone beam_width_deg wide (full
    angle: Ping2 25-30). Range limits: [sim] max_range."""
    kind: str = key("dvl4", sensor_kind)
    beam_width_deg: float = key(25.0, number(ge=0, le=60))
    tilt_deg: float = key(0.0, number(ge=0, le=45))
    tilt_azimuth_deg: float = key(0.0, number(ge=-360, le=360))

    def beams(self, sim: SimTable) -> tuple[float, tuple[float, ...], float]:
        """(janus_deg, azimuths_deg, beam_width_deg) of the beams: [sim]'s four narrow
        beams, or the one tilted cone."""
        if self.kind == "dvl4":
            return sim.janus_deg, sim.azimuths_deg, 0.0
        return self.tilt_deg, (self.tilt_azimuth_deg,), self.beam_width_deg


@dataclass(frozen=True)
class MappingTable(_Table):
    journal: str = key("", text)
    grid_spacing: float = key(10.0, POSITIVE)
    grid_period_s: float = key(10.0, POSITIVE)


@dataclass(frozen=True)
class LoggerTable(_Table):
    chunk_size: int = key(32768, number(int, ge=1024))
    fsync_period_s: float = key(0.5, POSITIVE)
    max_bytes: int = key(512 * 1024 * 1024, number(int, ge=1 << 16))


@dataclass(frozen=True)
class MissionConfig(_Table):
    """A whole validated mission file (see the module docstring)."""
    mission: MissionTable
    area: AreaTable
    prior: PriorTable
    gp: GPTable
    objective: ObjectiveTable
    planner: PlannerTable
    vehicle: VehicleTable
    sim: SimTable
    sensor: SensorTable
    mapping: MappingTable
    logger: LoggerTable

    def as_dict(self) -> dict[str, dict[str, Any]]:
        return {t.name: {f.name: _plain(getattr(getattr(self, t.name), f.name))
                         for f in fields(getattr(self, t.name))} for t in fields(self)}

    def replace(self, **tables: dict[str, Any]) -> MissionConfig:
        """A copy with some keys changed ({table: {key: value}}), validated again."""
        raw = self.as_dict()
        for name, vals in tables.items():
            raw.setdefault(name, {}).update(vals)
        return validate(raw)


#: table name → its dataclass, in the file's order
TABLES: dict[str, type] = get_type_hints(MissionConfig)
#: the keys that give geometry in latitude/longitude: turned into local metres, consumed
GEODETIC_KEYS = (("area", "polygon_latlon"), ("area", "file"), ("prior", "line_latlon"),
                 ("prior", "file"))


def _plain(v: Any) -> Any:
    return [_plain(x) for x in v] if isinstance(v, tuple) else v


# ------------------------------------------------------------------------- validation
def validate(raw: Any, *, base_dir: Path | None = None) -> MissionConfig:
    """The typed, validated mission from a parsed mission file (defaults filled in)."""
    if not isinstance(raw, dict):
        raise ConfigError("mission file: top level must be a table")
    for tbl, vals in raw.items():
        if tbl not in TABLES:
            raise ConfigError(f"[{tbl}]: unknown table (expected one of {sorted(TABLES)})")
        if not isinstance(vals, dict):
            raise ConfigError(f"[{tbl}]: must be a table")
        names = [f.name for f in fields(TABLES[tbl])]
        for k in vals:
            if k not in names:
                raise ConfigError(f"[{tbl}] {k}: unknown key (expected one of {sorted(names)})")
    if any(raw.get(t, {}).get(k) for t, k in GEODETIC_KEYS):
        from domain.geodesy import localize  # pyproj, only for a mission given in lat/lon
        raw = localize(raw, base_dir)
    tables = {}
    for tbl, cls in TABLES.items():
        vals, kw = raw.get(tbl, {}), {}
        for f in fields(cls):
            where = f"[{tbl}] {f.name}"
            if f.name in vals:
                kw[f.name] = f.metadata["check"](where, vals[f.name])
            elif f.metadata["required"]:
                raise ConfigError(f"{where}: {f.metadata['required']}")
        tables[tbl] = cls(**kw)
    cfg = MissionConfig(**tables)
    terrain = cfg.sim.terrain
    if terrain and base_dir is not None and not Path(terrain).is_absolute():
        cfg = dataclasses.replace(cfg, sim=dataclasses.replace(
            cfg.sim, terrain=str((base_dir / terrain).resolve())))
    check_geometry(cfg)
    return cfg


def check_geometry(cfg: MissionConfig) -> None:
    """The checks that relate keys: the area, the start in it, the prior and the level."""
    from domain.area import Area  # compiled (numba): imported only where a mission is checked,
    #                                so the runtime (common.bus) and the healthcheck stay light
    try:
        area = Area(cfg.area.polygon)
    except ValueError as e:
        raise ConfigError(f"[area] polygon: {str(e).removeprefix('polygon: ')}") from None
    n, e, _ = cfg.vehicle.start
    if not bool(area.contains((n, e))):
        raise ConfigError(f"[vehicle] start: ({n:g}, {e:g}) is outside [area] polygon")
    a, b = cfg.prior.line
    if a == b:
        raise ConfigError(f"[prior] line: its two points must differ, got {_plain(a)} twice")
    if cfg.mission.level > cfg.prior.depth_max:
        raise ConfigError(f"[mission] level: {cfg.mission.level:g} m is never reached by the "
                          f"prior (must be <= [prior] depth_max = {cfg.prior.depth_max:g})")


def load(path: str | Path, overrides: dict[str, dict[str, Any]] | None = None
         ) -> MissionConfig:
    """Read and validate a mission file; `overrides` ({table: {key: value}}) win over it."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"mission file {p} does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"mission file {p}: cannot be read ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"mission file {p}: not valid TOML ({e})") from None
    for tbl, vals in (overrides or {}).items():
        if isinstance(raw.setdefault(tbl, {}), dict):
            raw[tbl].update(vals)
    return validate(raw, base_dir=p.parent.resolve())


def gp_model(cfg: MissionConfig) -> tuple[GPParams, PriorLine]:
    """The GP hyper-parameters and prior mean of the mission: [gp] and [prior]."""
    from domain.gp import GPParams, PriorLine  # the maths, only where a GP is built
    return GPParams(**dataclasses.asdict(cfg.gp)), PriorLine(**dataclasses.asdict(cfg.prior))


# ---------------------------------------------------------------------------- writing
def dumps(cfg: MissionConfig) -> str:
    """A validated config as TOML (the mission folder's mission.toml). Every value is a
    number, a string or a list of them, which JSON writes as TOML reads them."""
    lines = []
    for tbl, vals in cfg.as_dict().items():
        lines.append(f"[{tbl}]")
        lines.extend(f"{k} = {json.dumps(v, ensure_ascii=False)}" for k, v in vals.items())
        lines.append("")
    return "\n".join(lines)
