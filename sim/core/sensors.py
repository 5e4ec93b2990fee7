"""Simulated navigation solution (DVL-aided INS) and the sounder's ranges: a 4-beam DVL, or
a single wide beam. Pure: the true state, terrain and `np.random.Generator` are arguments;
every call draws a fixed number of random numbers (docs/design.md §4.2).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from domain.geometry import beam_directions_ned
from sim.core.params import SimParams
from sim.core.vehicle import Pose, VehicleState
from sim.terrain import Terrain

DVL_FAULTS = (None, "off", "stuck", "garbage", "delayed")
#: a wide beam's range is the shortest of its axis and two rings of CONE_RING rays, at ½
#: and 1 × its half-angle, each ping's rings turned by a random angle
CONE_RING = 6


@dataclass(frozen=True)
class NavSolution(Pose):
    """What the vehicle reports as its navigation solution (docs/design.md §3.2 auv/V/nav): a
    `Pose` with navigation errors, the fields of the nav frame."""


class NavModel:
    """True state → reported navigation solution: a position error that is a random walk
    from zero (nav_drift_m_per_sqrt_s·√dt per step on each axis), white noise on the rest."""

    def __init__(self, params: SimParams) -> None:
        self.p = params
        self.err = np.zeros(2)  # current position error (north, east), m
        self._t_last: float | None = None

    def report(self, state: VehicleState, rng: np.random.Generator) -> NavSolution:
        p = self.p
        z = rng.standard_normal(7)
        if self._t_last is not None:
            dt = max(state.t - self._t_last, 0.0)
            self.err += p.nav_drift_m_per_sqrt_s * math.sqrt(dt) * z[:2]
        self._t_last = state.t
        return NavSolution(
            t=state.t,
            north=state.north + float(self.err[0]),
            east=state.east + float(self.err[1]),
            depth=state.depth + p.depth_noise_m * float(z[2]),
            heading=(state.heading + math.radians(p.heading_noise_deg) * float(z[3]))
            % (2.0 * math.pi),
            pitch=state.pitch + math.radians(p.attitude_noise_deg) * float(z[4]),
            roll=state.roll + math.radians(p.attitude_noise_deg) * float(z[5]),
            speed=state.speed + p.speed_noise_m_s * float(z[6]),
        )


def cone_rays(axis: np.ndarray, half_angle: float, turn: np.ndarray) -> np.ndarray:
    """The rays of wide beams: axis (k, 3) unit NED vectors (not along north), half_angle
    rad, turn (k,) in [0, 1) (the rings' rotation, in ray spacings). Returns (k, 1 + 2
    CONE_RING, 3) unit vectors: the axis, then the rings at half_angle / 2 and half_angle."""
    e1 = np.cross(axis, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(axis, e1)
    phi = 2.0 * np.pi * (np.arange(CONE_RING) + turn[:, None]) / CONE_RING       # (k, ring)
    rays = [axis[:, None, :]]
    for th in (0.5 * half_angle, half_angle):
        side = np.cos(phi)[..., None] * e1[:, None] + np.sin(phi)[..., None] * e2[:, None]
        rays.append(math.cos(th) * axis[:, None, :] + math.sin(th) * side)
    return np.concatenate(rays, axis=1)


class DVL:
    """The sounder: a 4-beam DVL (or any beams of janus_deg and azimuths_deg) ranging to the
    lake bed from the true pose, with range noise and without bottom lock (NaN, False)
    beyond max_range, closer than min_range, over dry land or off the grid, or at random
    (dropout_prob per beam): docs/design.md §4.2. With beam_width_deg > 0 each beam is a
    cone that returns its shortest range (the first echo): the minimum over `cone_rays`
    that hit the bed.

    Fault switches (set `fault`): None (healthy); "off" (no bottom lock: all invalid);
    "stuck" (repeats the last output, flagged valid, exactly); "garbage" (uniform random
    ranges in [0, 1.5·max_range] flagged valid, some NaN/inf); "delayed" (outputs the ping
    of `delay_pings` pings ago as if it were current).
    """

    def __init__(self, params: SimParams, delay_pings: int = 5) -> None:
        self.p = params
        self.fault: str | None = None
        self.delay_pings = int(delay_pings)
        self._history: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=256)
        self._last_out: tuple[np.ndarray, np.ndarray] | None = None

    def set_fault(self, fault: str | None) -> None:
        if fault not in DVL_FAULTS:
            raise ValueError(f"unknown DVL fault {fault!r}; one of {DVL_FAULTS}")
        self.fault = fault

    def _draws(self, rng: np.random.Generator, m: int) -> np.ndarray:
        """Per-ping random numbers, drawn ping by ping in a fixed order (range noise,
        dropout, fault values, and a wide beam's ring turn), so batched and single pings give
        identical streams: (3 or 4, m, nb)."""
        nb = len(self.p.azimuths_deg)
        out = np.empty((4 if self.p.beam_width_deg > 0 else 3, m, nb))
        for k in range(m):
            out[0, k], out[1:, k] = rng.standard_normal(nb), rng.random((len(out) - 1, nb))
        return out

    def _measure_many(self, states: Sequence[VehicleState], terrain: Terrain,
                      z: np.ndarray, u: np.ndarray, turn: np.ndarray | None
                      ) -> tuple[np.ndarray, np.ndarray]:
        p = self.p
        m = len(states)
        nb = len(p.azimuths_deg)
        pose = np.array([[s.north, s.east, s.depth, s.heading, s.pitch, s.roll]
                         for s in states], dtype=float).reshape(m, 6)
        dirs = beam_directions_ned(pose[:, 3], pose[:, 4], pose[:, 5], p.janus_deg,
                                   p.azimuths_deg).reshape(m * nb, 3)
        if turn is not None:
            dirs = cone_rays(dirs, math.radians(p.beam_width_deg) / 2, turn.reshape(-1))
        rays = dirs.size // (3 * m * nb)
        origins = np.repeat(pose[:, :3], nb * rays, axis=0)
        r, hit = terrain.cast_beams(origins, dirs.reshape(-1, 3), p.max_range)
        with np.errstate(all="ignore"):     # a beam none of whose rays hit stays NaN
            r = np.fmin.reduce(r.reshape(m, nb, rays), axis=2)
        hit = hit.reshape(m, nb, rays).any(axis=2)
        sigma = p.range_noise_abs_m + p.range_noise_frac * np.where(hit, r, 0.0)
        r = r + sigma * z
        valid = hit & (r >= p.min_range) & (r <= p.max_range) & ~(u < p.dropout_prob)
        return np.where(valid, r, np.nan), valid

    def ping_many(self, states: Sequence[VehicleState], terrain: Terrain,
                  rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
        """Pings at several true states in time order, each ranges (nb,) metres (NaN where
        invalid) and valid (nb,) bool; cast in one batch (much faster than one call per
        ping, and identical to it, random stream included)."""
        m = len(states)
        if m == 0:
            return []
        z, u, g, *turn = self._draws(rng, m)
        ranges, valid = self._measure_many(states, terrain, z, u, turn[0] if turn else None)
        return [self._output(ranges[k], valid[k], g[k]) for k in range(m)]

    def _output(self, ranges: np.ndarray, valid: np.ndarray, g: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        p = self.p
        nb = ranges.shape[0]
        self._history.append((ranges.copy(), valid.copy()))
        if self.fault == "off":
            out = (np.full(nb, np.nan), np.zeros(nb, dtype=bool))
        elif self.fault == "stuck" and self._last_out is not None:
            out = (self._last_out[0].copy(), self._last_out[1].copy())
        elif self.fault == "garbage":
            gr = g * 1.5 * p.max_range
            gr[g < 0.05] = np.nan
            gr[g > 0.97] = np.inf
            out = (gr, np.ones(nb, dtype=bool))
        elif self.fault == "delayed":
            k = min(self.delay_pings, len(self._history) - 1)
            old = self._history[-1 - k]
            out = (old[0].copy(), old[1].copy())
        else:
            out = (ranges.copy(), valid.copy())
        self._last_out = out
        return out
