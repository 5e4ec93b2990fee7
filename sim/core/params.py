"""Parameters of the simulated vehicle, its navigation errors and its DVL."""

from __future__ import annotations

from dataclasses import dataclass, field

from domain.config import SimTable, VehicleTable

#: the pitch disturbance's amplitude per the roll's ([sim] attitude_deg sets both)
PITCH_PER_ROLL = 0.7


@dataclass(frozen=True)
class SimParams:
    """Everything the simulated vehicle needs; defaults are a small AUV (the VT 690) on a
    calm lake. Units in the names; angles in degrees here, radians on the bus. The keys
    the mission file sets (`sim.model.sim_params`) take their defaults from it. A beam's
    range noise σ = range_noise_abs_m + range_noise_frac · r; the navigation errors:
    docs/design.md §4.2.
    """

    # kinematics
    speed: float = VehicleTable.speed    # commanded speed (m/s)
    depth: float = VehicleTable.depth    # commanded depth (m)
    turn_rate_deg_s: float = 9.0         # yaw-rate limit (turn radius ≈ 10 m at 1.6 m/s)
    yaw_gain: float = 1.0                # commanded yaw rate per heading error (1/s)
    yaw_time_constant_s: float = 1.0     # yaw-rate response
    speed_time_constant_s: float = 3.0
    depth_time_constant_s: float = 5.0
    lookahead_m: float = 12.0            # line-of-sight lookahead Δ
    ilos_gain: float = 0.2               # integral LOS gain σ (rejects steady cross currents)
    accept_radius_m: float = 3.0         # "reached" within this distance of the end
    max_step_s: float = 0.05             # internal integration step
    current_north_m_s: float = 0.0       # steady water current
    current_east_m_s: float = 0.0
    # attitude disturbance (waves at 2 m depth) and roll in turns
    roll_amplitude_deg: float = SimTable.attitude_deg
    roll_period_s: float = 6.0
    pitch_amplitude_deg: float = PITCH_PER_ROLL * SimTable.attitude_deg
    pitch_period_s: float = 8.0
    turn_roll_gain: float = 0.2          # roll (deg) per yaw rate (deg/s)
    # sensors
    nav_rate: float = SimTable.dvl_rate  # Hz
    dvl_rate: float = SimTable.dvl_rate  # Hz
    janus_deg: float = SimTable.janus_deg
    azimuths_deg: tuple[float, ...] = field(default=SimTable.azimuths_deg)
    beam_width_deg: float = 0.0          # a beam's cone (full angle); 0: a narrow beam
    min_range: float = 0.5               # m, no bottom lock closer than this
    max_range: float = SimTable.max_range                  # m
    range_noise_abs_m: float = SimTable.range_noise
    range_noise_frac: float = 0.005
    dropout_prob: float = SimTable.dropout_prob            # per beam per ping
    # navigation errors
    nav_drift_m_per_sqrt_s: float = SimTable.nav_drift
    heading_noise_deg: float = SimTable.heading_noise_deg
    attitude_noise_deg: float = 0.05
    depth_noise_m: float = 0.02
    speed_noise_m_s: float = 0.01
    seed: int = SimTable.seed
