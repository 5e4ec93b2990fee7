"""The sim cores bundled: vehicle + navigation model + DVL on one vehicle clock (the sensor
schedule and the random streams: docs/design.md §4.2). Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.core.params import SimParams
from sim.core.sensors import DVL, NavModel
from sim.core.vehicle import Vehicle, VehicleState
from sim.terrain import Terrain


@dataclass(frozen=True)
class DvlPing:
    """One sounder output: t s, ping counter, ranges (nb,) m (NaN invalid), valid (nb,) bool
    (nb = 4 for the DVL, 1 for a single beam)."""

    t: float
    ping: int
    ranges: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class VehicleEvent:
    t: float
    name: str


class SimCore:
    """Vehicle, NavModel and DVL driven together on vehicle time.

    start: (north m, east m, heading rad); the vehicle starts at the commanded depth and,
    unless `speed` is given, already under way at params.speed. The random streams of the
    vehicle, the navigation errors and the DVL are independent children of params.seed.
    """

    def __init__(self, params: SimParams, terrain: Terrain,
                 start: tuple[float, float, float], speed: float | None = None) -> None:
        self.p = params
        self.terrain = terrain
        vs, ns, ds = np.random.SeedSequence(params.seed).spawn(3)
        self.rng_nav = np.random.default_rng(ns)
        self.rng_dvl = np.random.default_rng(ds)
        self.vehicle = Vehicle(params, start[0], start[1], start[2], np.random.default_rng(vs),
                               speed=params.speed if speed is None else speed)
        self.nav = NavModel(params)
        self.dvl = DVL(params)
        self._k_nav = 0
        self._k_dvl = 0
        self.ping_count = 0

    @property
    def t(self) -> float:
        return self.vehicle.t

    def _tick(self, k: int, rate: float) -> float:
        return k / rate if rate > 0 else math.inf

    def advance(self, duration: float) -> list[Any]:
        """Advance by `duration` s; returns NavSolution (at nav_rate), DvlPing (at dvl_rate)
        and VehicleEvent items due in that interval, in time order.

        The DVL pings of the interval are cast in one batch at the end (the vehicle's motion
        does not depend on them), identical to pinging one at a time.
        """
        out: list[Any] = []
        ping_slots: list[int] = []
        ping_states: list[VehicleState] = []
        t_end = self.vehicle.t + float(duration)
        while True:
            # skip ticks already in the past (e.g. after a restart at an odd time)
            while self._tick(self._k_nav, self.p.nav_rate) < self.vehicle.t - 1e-9:
                self._k_nav += 1
            while self._tick(self._k_dvl, self.p.dvl_rate) < self.vehicle.t - 1e-9:
                self._k_dvl += 1
            tn = self._tick(self._k_nav, self.p.nav_rate)
            td = self._tick(self._k_dvl, self.p.dvl_rate)
            t_next = min(tn, td)
            # a tick within round-off of the end belongs to this interval, at its exact time
            due = t_next <= t_end + 1e-9
            target = t_next if due else t_end
            moves = target > self.vehicle.t + (0.0 if due else 1e-9)
            events = self.vehicle.step_to(target) if moves else []
            out.extend(VehicleEvent(self.vehicle.t, name) for name in events)
            if not due:
                break
            st = self.vehicle.state
            if tn <= t_next:
                out.append(self.nav.report(st, self.rng_nav))
                self._k_nav += 1
            if td <= t_next:
                ping_slots.append(len(out))
                ping_states.append(st)
                out.append(None)
                self._k_dvl += 1
            if t_next >= t_end:
                break
        if ping_states:
            results = self.dvl.ping_many(ping_states, self.terrain, self.rng_dvl)
            for slot, st, (ranges, valid) in zip(ping_slots, ping_states, results, strict=True):
                out[slot] = DvlPing(st.t, self.ping_count, ranges, valid)
                self.ping_count += 1
        return out
