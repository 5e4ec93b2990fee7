"""The sim server's view of the vehicle: `sim.core.SimCore` stepped one DVL period at a
time, with outputs shaped as the link's nav and dvl frames."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sim.core import DvlPing, NavSolution, SimCore, SimParams
from sim.terrain import Terrain


def sim_params(cfg: dict[str, Any]) -> SimParams:
    """SimParams from the mission file's [vehicle] and [sim] tables."""
    s, v = cfg["sim"], cfg["vehicle"]
    return SimParams(speed=v["speed"], depth=v["depth"], nav_rate=s["dvl_rate"],
                     dvl_rate=s["dvl_rate"], janus_deg=s["janus_deg"],
                     azimuths_deg=tuple(s["azimuths_deg"]), max_range=s["max_range"],
                     range_noise_abs_m=s["range_noise"], nav_drift_m_per_sqrt_s=s["nav_drift"],
                     heading_noise_deg=s["heading_noise_deg"],
                     roll_amplitude_deg=s["attitude_deg"],
                     pitch_amplitude_deg=0.7 * s["attitude_deg"],
                     dropout_prob=s["dropout_prob"], seed=s["seed"])


class SimModel:
    """Pure: time advances only through `step(dt)`."""

    def __init__(self, cfg: dict[str, Any], terrain: Terrain) -> None:
        self.params = sim_params(cfg)
        n, e, hdeg = cfg["vehicle"]["start"]
        self.core = SimCore(self.params, terrain, (n, e, math.radians(hdeg)), speed=0.0)
        self.core.vehicle.hold()
        self.core.vehicle.set_speed(0.0)
        self._nav: NavSolution | None = None
        self._ping: DvlPing | None = None
        self.janus = float(self.params.janus_deg)
        self.azimuths = tuple(float(a) for a in self.params.azimuths_deg)

    @property
    def t(self) -> float:
        return float(self.core.t)

    def set_segment(self, start: np.ndarray, end: np.ndarray, speed: float,
                    depth: float) -> None:
        self.core.vehicle.set_segment(start, end, speed)
        self.core.vehicle.set_depth(depth)

    def hold(self) -> None:
        self.core.vehicle.hold()

    def loiter(self, radius: float) -> None:
        self.core.vehicle.loiter(radius=radius)

    def step(self, dt: float) -> list[str]:
        """Advance one period; the nav and ping at its end are kept for nav()/ping()."""
        events: list[str] = []
        self._ping = None
        for item in self.core.advance(dt):
            if isinstance(item, NavSolution):
                self._nav = item
            elif isinstance(item, DvlPing):
                self._ping = item
            else:
                events.append(item.name)
        return events

    def nav(self) -> dict[str, float]:
        if self._nav is None:
            self._nav = self.core.nav.report(self.core.state, self.core.rng_nav)
        return self._nav.as_dict()

    def ping(self) -> dict[str, Any] | None:
        p = self._ping
        if p is None:
            return None
        return {"t": p.t, "ping": int(p.ping), "ranges": np.asarray(p.ranges, np.float64),
                "valid": np.asarray(p.valid, np.uint8), "janus_deg": self.janus,
                "azimuths_deg": self.azimuths}

    def set_dvl_fault(self, fault: str | None) -> None:
        self.core.dvl.set_fault(fault)
