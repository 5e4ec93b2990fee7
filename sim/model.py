"""The sim server's view of the vehicle: `sim.core.SimCore` stepped one DVL period at a
time, with outputs shaped as the link's nav and dvl frames."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from domain.config import MissionConfig
from sim.core import DvlPing, NavSolution, SimCore, SimParams, VehicleEvent
from sim.core.params import PITCH_PER_ROLL
from sim.terrain import Terrain


def sim_params(cfg: MissionConfig) -> SimParams:
    """SimParams from the mission file's [vehicle], [sim] and [sensor] tables."""
    s, v = cfg.sim, cfg.vehicle
    janus, azimuths, width = cfg.sensor.beams(s)
    return SimParams(speed=v.speed, depth=v.depth, nav_rate=s.dvl_rate, dvl_rate=s.dvl_rate,
                     janus_deg=janus, azimuths_deg=azimuths, beam_width_deg=width,
                     max_range=s.max_range,
                     range_noise_abs_m=s.range_noise, nav_drift_m_per_sqrt_s=s.nav_drift,
                     heading_noise_deg=s.heading_noise_deg, roll_amplitude_deg=s.attitude_deg,
                     pitch_amplitude_deg=PITCH_PER_ROLL * s.attitude_deg,
                     dropout_prob=s.dropout_prob, seed=s.seed)


class SimModel:
    """Pure: time advances only through `step(dt)`, which keeps every nav solution and DVL
    ping of the period in order (`outputs()`), so none is lost when a period holds two sensor
    ticks. Fault switches for tests: `set_dvl_fault`, `set_nav_jump` (a bad position fix)."""

    def __init__(self, cfg: MissionConfig, terrain: Terrain) -> None:
        self.params = sim_params(cfg)
        n, e, hdeg = cfg.vehicle.start
        self.core = SimCore(self.params, terrain, (n, e, math.radians(hdeg)), speed=0.0)
        self.core.vehicle.hold()
        self.core.vehicle.set_speed(0.0)
        self._nav: NavSolution | None = None
        self._outputs: list[NavSolution | DvlPing] = []
        self.janus = float(self.params.janus_deg)
        self.azimuths = tuple(float(a) for a in self.params.azimuths_deg)
        self._jump: tuple[float, float, float] | None = None
        #: the vehicle's clock minus physics time (a clock jump moves it); timed faults
        self.clock_offset = 0.0
        self._timed: list[tuple[float, str, Any]] = []

    @property
    def t(self) -> float:
        """The vehicle's clock, as it stamps what it reports (physics time + clock_offset)."""
        return float(self.core.t) + self.clock_offset

    @property
    def physics_t(self) -> float:
        return float(self.core.t)

    def at(self, when: float, what: str, arg: Any) -> None:
        """From physics time `when` on: "clock" jumps the vehicle's clock by `arg` s, "dvl"
        sets DVL fault `arg` (test switches, like set_dvl_fault)."""
        self._timed = sorted([*self._timed, (float(when), what, arg)], key=lambda x: x[0])

    def set_segment(self, start: np.ndarray, end: np.ndarray, speed: float,
                    depth: float) -> None:
        self.core.vehicle.set_segment(start, end, speed)
        self.core.vehicle.set_depth(depth)

    def hold(self) -> None:
        self.core.vehicle.hold()

    def loiter(self, radius: float) -> None:
        self.core.vehicle.loiter(radius=radius)

    def step(self, dt: float) -> list[str]:
        """Advance one period; its navs and pings are kept for outputs() (and the last of
        each for nav()/ping())."""
        items = self.core.advance(dt)
        while self._timed and self._timed[0][0] <= self.core.t:
            _, what, arg = self._timed.pop(0)
            if what == "clock":
                self.clock_offset += float(arg)
            else:
                self.set_dvl_fault(arg)
        self._outputs = [x for x in items if not isinstance(x, VehicleEvent)]
        self._nav = next((x for x in reversed(self._outputs) if isinstance(x, NavSolution)),
                         self._nav)
        return [x.name for x in items if isinstance(x, VehicleEvent)]

    def outputs(self) -> list[tuple[str, dict[str, Any]]]:
        """("nav" | "dvl", frame fields) of the last period, in time order."""
        return [("nav", self._nav_dict(x)) if isinstance(x, NavSolution)
                else ("dvl", self._ping_dict(x)) for x in self._outputs]

    def _nav_dict(self, nav: NavSolution) -> dict[str, float]:
        d = dataclasses.asdict(nav)
        j = self._jump
        if j is not None and d["t"] >= j[0]:
            d["north"] += j[1]
            d["east"] += j[2]
        d["t"] += self.clock_offset
        return d

    def _ping_dict(self, p: DvlPing) -> dict[str, Any]:
        return {"t": p.t + self.clock_offset, "ping": int(p.ping),
                "ranges": np.asarray(p.ranges, np.float64),
                "valid": np.asarray(p.valid, np.uint8), "janus_deg": self.janus,
                "azimuths_deg": self.azimuths}

    def nav(self) -> dict[str, float]:
        if self._nav is None:
            self._nav = self.core.nav.report(self.core.vehicle.state, self.core.rng_nav)
        return self._nav_dict(self._nav)

    def ping(self) -> dict[str, Any] | None:
        return next((self._ping_dict(x) for x in reversed(self._outputs)
                     if isinstance(x, DvlPing)), None)

    @property
    def pings(self) -> int:
        """DVL pings produced so far (ping ids are 0 .. pings-1)."""
        return int(self.core.ping_count)

    def set_dvl_fault(self, fault: str | None) -> None:
        self.core.dvl.set_fault(fault)

    def set_nav_jump(self, at: float, north: float, east: float) -> None:
        """From vehicle time `at` on, report the position offset by (north, east) m."""
        self._jump = (float(at), float(north), float(east))
