"""Every key expression of DESIGN §3.2, built in one place. Nothing else writes a key."""

from __future__ import annotations

DEFAULT_VEHICLE = "690"
SERVICES = ("gateway", "navigation", "mapping", "planner", "logger", "sim", "router", "mission")


def _check(vehicle: str) -> str:
    v = str(vehicle)
    if not v or any(c in v for c in "/*$?#"):
        raise ValueError(f"vehicle id {v!r} is not a valid key chunk")
    return v


def root(vehicle: str = DEFAULT_VEHICLE) -> str:
    return f"auv/{_check(vehicle)}"


def all_keys(vehicle: str | None = None) -> str:
    """`auv/**` (every vehicle) or `auv/V/**`."""
    return "auv/**" if vehicle is None else f"{root(vehicle)}/**"


def nav(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/nav"


def dvl(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/dvl"


def soundings(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/soundings"


def soundings_history(v: str = DEFAULT_VEHICLE) -> str:
    """Queryable of navigation: recent soundings batches, for a restarted mapping service."""
    return f"{root(v)}/soundings/history"


def log_recent(v: str = DEFAULT_VEHICLE) -> str:
    """Queryable of the logger: the recent past of some keys, for a restarted service."""
    return f"{root(v)}/log/recent"


def plan_records(v: str = DEFAULT_VEHICLE) -> str:
    """Queryable of the planner: its epochs, bounds and segments so far."""
    return f"{root(v)}/plan/records"


def map_samples(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/map/samples"


def map_watermark(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/map/watermark"


def map_predict(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/map/predict"


def map_snapshot(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/map/snapshot"


def map_grid(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/map/grid"


def map_isobath(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/map/isobath"


def plan_segment(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/plan/segment"


def plan_epoch(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/plan/epoch"


def plan_bound(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/plan/bound"


def vehicle_event(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/vehicle/event"


def vehicle_streams(v: str = DEFAULT_VEHICLE) -> str:
    """`auv/V/*`: covers nav, dvl and soundings with one subscriber (kept in order)."""
    return f"{root(v)}/*"


def map_streams(v: str = DEFAULT_VEHICLE) -> str:
    """`auv/V/map/*`: covers samples and watermark with one subscriber (kept in order)."""
    return f"{root(v)}/map/*"


def plan_streams(v: str = DEFAULT_VEHICLE) -> str:
    """`auv/V/plan/*`: covers epoch and segment with one subscriber (kept in order)."""
    return f"{root(v)}/plan/*"


def health(service: str, v: str = DEFAULT_VEHICLE) -> str:
    """Liveliness token key of a service."""
    return f"{root(v)}/health/{service}"


def heartbeat(service: str, v: str = DEFAULT_VEHICLE) -> str:
    """Heartbeat publication key of a service (under its health key)."""
    return f"{health(service, v)}/heartbeat"


def health_all(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/health/*"


def heartbeat_all(v: str = DEFAULT_VEHICLE) -> str:
    return f"{root(v)}/health/*/heartbeat"


def service_of_health_key(key: str) -> str:
    """`auv/V/health/<service>[/heartbeat]` → `<service>`."""
    parts = str(key).split("/")
    return parts[3] if len(parts) >= 4 and parts[2] == "health" else ""
