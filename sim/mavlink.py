"""python -m sim.mavlink — the simulated vehicle as a MAVLink autopilot, its MAVLink side an
independent implementation: MAVSDK's server plugins (the `mavsdk` package's C++ library)
around the same vehicle model as `python -m sim` (`sim.model.SimModel`).

MissionRawServer takes the gateway's mission uploads (each a segment: start waypoint, speed,
end waypoint) and reports progress (MISSION_CURRENT, MISSION_ITEM_REACHED); MAVSDK sends the
autopilot's HEARTBEAT (armed, through ActionServer). The telemetry goes through
MavlinkDirectServer, because TelemetryServer stamps its messages with MAVSDK's own wall clock
(time_boot_ms), not the vehicle's (the lockstep clock stops at waypoints), and its
publish_distance_sensor has no beam id or orientation: ATTITUDE, LOCAL_POSITION_NED,
DISTANCE_SENSOR (one per beam, MAV_SENSOR_ROTATION_CUSTOM with the beam's quaternion),
SYSTEM_TIME (1 Hz). Frames and units: docs/mavlink.md.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action_server import ActionServer
from mavsdk.plugins.mavlink_direct_server import MavlinkDirectServer, MavlinkMessage
from mavsdk.plugins.mission_raw_server import MissionRawServer, MissionRawServerResult
from scipy.spatial.transform import Rotation

from common import bus
from proto import frames as fr
from sim.__main__ import SimNode

log = logging.getLogger("isobath.sim")

#: lockstep: at most this many DVL periods a wall second (UDP has no flow control)
LOCKSTEP_RATE = 100.0
SYSTEM_ID = 1
SIM_UTC0_US = 1_700_000_000_000_000   # the vehicle's UTC clock at vehicle time 0 (µs)
NAV_WAYPOINT, CHANGE_SPEED, LOCAL_NED = 16, 178, 1


def beam_quaternion(janus_deg: float, azimuth_deg: float) -> list[float]:
    """[w, x, y, z] rotating the body's forward axis onto a beam tilted janus_deg from
    straight down towards azimuth_deg (from the bow, clockwise)."""
    x, y, z, w = Rotation.from_euler("ZY", [azimuth_deg, janus_deg - 90.0],
                                     degrees=True).as_quat()
    return [float(w), float(x), float(y), float(z)]


def telemetry(kind: str, f: dict[str, Any], boot_ms: int, max_range: float
              ) -> list[tuple[str, dict[str, Any]]]:
    """One model output ("nav" or "dvl", the link frame's fields) as MAVLink messages."""
    if kind == "nav":
        h, v = f["heading"], f["speed"]
        return [("ATTITUDE", {"time_boot_ms": boot_ms, "roll": f["roll"], "pitch": f["pitch"],
                              "yaw": math.remainder(h, 2 * math.pi), "rollspeed": 0.0,
                              "pitchspeed": 0.0, "yawspeed": 0.0}),
                ("LOCAL_POSITION_NED", {"time_boot_ms": boot_ms, "x": f["north"],
                                        "y": f["east"], "z": f["depth"], "vx": v * math.cos(h),
                                        "vy": v * math.sin(h), "vz": 0.0})]
    out = []
    for i, (r, ok, az) in enumerate(zip(f["ranges"], f["valid"], f["azimuths_deg"],
                                        strict=True)):
        good = bool(ok) and np.isfinite(r)
        out.append(("DISTANCE_SENSOR", {
            "time_boot_ms": boot_ms, "min_distance": 10, "max_distance": round(max_range * 100),
            "current_distance": round(float(r) * 100) if good else 65535, "type": 0, "id": i,
            "orientation": 100, "covariance": 255,
            "quaternion": beam_quaternion(f["janus_deg"], az),
            "signal_quality": 100 if good else 1}))
    return out


def mission_segment(items: list[Any]) -> tuple[float, ...] | None:
    """(start n, e, end n, e, speed, depth) of an uploaded mission, None if not one."""
    wps = [i for i in items if i.command == NAV_WAYPOINT and i.frame == LOCAL_NED]
    speed = [i.param2 for i in items if i.command == CHANGE_SPEED]
    if len(wps) != 2 or len(speed) != 1:
        return None
    a, b = wps
    return (a.x / 1e4, a.y / 1e4, b.x / 1e4, b.y / 1e4, float(speed[0]), float(b.z))


class MavlinkVehicle:
    """The MAVSDK autopilot and the physics loop; `reboots` [(vehicle t, wall s)]: restart
    the MAVSDK side at t, silent for s (the model keeps its segment: ArduPilot keeps its
    mission in storage)."""

    def __init__(self, model: Any, *, clock_factor: float | None, dvl_rate: float, url: str,
                 max_range: float, reboots: list[tuple[float, float]] | None = None,
                 lockstep_rate: float = LOCKSTEP_RATE) -> None:
        self.model, self.factor, self.dt, self.url = model, clock_factor, 1.0 / dvl_rate, url
        self.max_range, self.lockstep_rate = max_range, lockstep_rate
        self.counters: collections.Counter[str] = collections.Counter()
        self._lock = threading.RLock()
        self._closing = threading.Event()
        self._reboots = sorted(reboots or [])
        self._pending: tuple[float, ...] | None = None
        self._last: tuple[float, ...] | None = None
        self._active = False
        self._server_mission = False
        self._heard = -math.inf
        self._hold_t: float | None = None
        self._sys_t = -math.inf
        self._sdk: Mavsdk | None = None
        self._thread: threading.Thread | None = None

    def gauges(self) -> dict[str, int]:
        return {"pings": int(self.model.pings)}

    # -- the MAVSDK side ----------------------------------------------------------------
    def _boot(self) -> None:
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
        sdk.add_any_connection(self.url)
        sc = sdk.server_component()
        self._mission, self._direct = MissionRawServer(sc), MavlinkDirectServer(sc)
        self._action = ActionServer(sc)
        self._action.set_armed_state(True)
        self._mission.subscribe_incoming_mission(self._on_mission)
        self._direct.subscribe_message("HEARTBEAT", self._on_heartbeat)
        with self._lock:
            self._sdk, self._boot_t, self._server_mission = sdk, self.model.t, False
            self._sys_t = -math.inf
        self.counters["boots"] += 1
        log.info("MAVSDK autopilot up on %s", self.url)

    def _shutdown(self) -> None:
        with self._lock:
            sdk, self._sdk = self._sdk, None
        if sdk is not None:
            sdk.destroy()

    def _on_heartbeat(self, m: Any, *_: Any) -> None:
        with self._lock:
            self._heard = time.monotonic()

    def _on_mission(self, result: Any, plan: Any, *_: Any) -> None:
        seg = mission_segment(list(plan.mission_items))
        with self._lock:
            if result != MissionRawServerResult.SUCCESS:    # e.g. an upload started again
                self.counters[f"mission_{result.name.lower()}"] += 1
            elif seg is None:
                self.counters["mission_unusable"] += 1
            elif seg == self._last:     # a re-upload of the mission it holds: never twice
                self.counters["mission_duplicate"] += 1
            else:
                self._pending, self._last = seg, seg
                self._server_mission = True
                self.counters["missions"] += 1

    def _send(self, name: str, fields: dict[str, Any]) -> None:
        if self._sdk is not None:
            self._direct.send_message(MavlinkMessage(name, SYSTEM_ID, 1, 0, 0,
                                                     json.dumps(fields)))

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> None:
        self._boot()
        self._thread = threading.Thread(target=self._run, name="physics", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._closing.set()
        if self._thread:
            self._thread.join(timeout=2.0)
        self._shutdown()

    # -- the clock ------------------------------------------------------------------------
    def _run(self) -> None:
        wall0, t0, started = time.monotonic(), self.model.t, False
        while not self._closing.is_set():
            if self._reboots and self.model.t >= self._reboots[0][0]:
                self._reboot(self._reboots.pop(0)[1])
                wall0, t0 = time.monotonic(), self.model.t
            with self._lock:
                heard = self._sdk is not None and time.monotonic() - self._heard < \
                    fr.LINK_TIMEOUT_S
                if not self._active and self._pending is not None and heard:
                    self._start()
                if self.factor is None:
                    run = heard and self._active
                else:
                    started = started or self._active
                    run = started
                    if started and not self._active:
                        self._idle()
                if run:
                    self._advance()
            if not run:
                self._closing.wait(0.02)
                wall0, t0 = (time.monotonic(), self.model.t) if not started else (wall0, t0)
                continue
            if self.factor is None:
                self._closing.wait(1.0 / self.lockstep_rate)
            else:
                delay = wall0 + (self.model.t - t0) / self.factor - time.monotonic()
                self._closing.wait(max(delay, 1.0 / (self.lockstep_rate * 3)))

    def _reboot(self, silent_s: float) -> None:
        log.warning("fault: MAVSDK side rebooting at vehicle time %.1f for %.1f s",
                    self.model.t, silent_s)
        self.counters["reboots"] += 1
        self._shutdown()
        self._closing.wait(silent_s)
        if not self._closing.is_set():
            self._boot()

    def _start(self) -> None:
        assert self._pending is not None
        n0, e0, n1, e1, speed, depth = self._pending
        self._pending, self._active, self._hold_t = None, True, None
        self.model.set_segment(np.array([n0, e0]), np.array([n1, e1]), speed, depth)
        if self._server_mission:
            self._mission.set_current_item_complete()    # at the start waypoint
            self._mission.set_current_item_complete()    # the speed is set

    def _idle(self) -> None:
        """Realtime: nothing to drive: hold the last heading, then loiter (as `python -m
        sim`)."""
        if self._hold_t is None:
            self._hold_t = self.model.t
            self.model.hold()
        elif self.model.t - self._hold_t > fr.HOLD_TIME_S and self._hold_t >= 0:
            self.model.loiter(fr.LOITER_RADIUS_M)
            self._hold_t = -math.inf

    def _advance(self) -> None:
        events = self.model.step(self.dt)
        boot_ms = round((self.model.t - self._boot_t) * 1000)
        if self.model.t - self._sys_t >= 1.0:
            self._sys_t = self.model.t
            self._send("SYSTEM_TIME", {"time_unix_usec": SIM_UTC0_US + round(self.model.t * 1e6),
                                       "time_boot_ms": boot_ms})
        for kind, fields in self.model.outputs():
            t_ms = round((fields["t"] - self._boot_t) * 1000)
            for name, f in telemetry(kind, fields, t_ms, self.max_range):
                self._send(name, f)
        if "reached" in events and self._active:
            self._active = False
            self.counters["reached"] += 1
            if self._server_mission and self._sdk is not None:
                self._mission.set_current_item_complete()
            else:   # rebooted: the new MAVSDK instance does not hold the mission
                self._send("MISSION_ITEM_REACHED", {"seq": 2})


class MavlinkSimNode(SimNode):
    def __init__(self, cfg: Any, url: str, reboots: list[tuple[float, float]] | None,
                 lockstep_rate: float) -> None:
        super().__init__(cfg, "127.0.0.1:0", None)
        self.server = MavlinkVehicle(  # type: ignore[assignment]
            self.model, clock_factor=cfg.sim.clock_factor, dvl_rate=cfg.sim.dvl_rate, url=url,
            max_range=cfg.sim.max_range, reboots=reboots, lockstep_rate=lockstep_rate)


def _reboot(text: str) -> tuple[float, float]:
    try:
        t, s = (float(x) for x in text.split(":"))
        if s < 0:
            raise ValueError
        return t, s
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected T:SECONDS, got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    p = bus.parser("python -m sim.mavlink", __doc__.split("—")[1].split("\n\n")[0].strip(),
                   bus.help_epilog(
        subscribes=["MAVLink: HEARTBEAT, the mission protocol (MISSION_COUNT, "
                    "MISSION_ITEM_INT), COMMAND_LONG"],
        publishes=["MAVLink: HEARTBEAT, ATTITUDE, LOCAL_POSITION_NED, DISTANCE_SENSOR per "
                   "beam, SYSTEM_TIME, MISSION_REQUEST_INT/ACK/CURRENT/ITEM_REACHED",
                   "auv/V/health/sim (+ /heartbeat) on zenoh, for supervision only"],
        serves=["a MAVLink autopilot (system 1) on --mavlink URL"],
        config_keys=["[sim] terrain, clock, dvl_rate, max_range, and the sensor keys of "
                     "python -m sim", "[vehicle] start, speed, depth"]))
    bus.add_common_args(p)
    p.add_argument("--mavlink", default=os.environ.get("ISOBATH_SIM_MAVLINK",
                                                       "udpout://127.0.0.1:14550"),
                   help="MAVSDK connection URL (default udpout://127.0.0.1:14550: sends to "
                        "a gateway listening there)")
    p.add_argument("--terrain", help="terrain .npz (overrides [sim] terrain)")
    p.add_argument("--clock", help="lockstep | realtime | xFACTOR (overrides [sim] clock)")
    p.add_argument("--lockstep-rate", type=float, default=LOCKSTEP_RATE, metavar="HZ",
                   help=f"lockstep: at most HZ DVL periods a wall second (default "
                        f"{LOCKSTEP_RATE:g})")
    p.add_argument("--mavlink-reboot", type=_reboot, action="append", metavar="T:S",
                   help="fault: at vehicle time T s restart the MAVSDK side, silent for S "
                        "wall seconds (repeatable)")
    args = p.parse_args(argv)
    over = {k: v for k, v in (("terrain", args.terrain and str(Path(args.terrain).resolve())),
                              ("clock", args.clock)) if v}
    return bus.serve("sim", args, lambda cfg: MavlinkSimNode(
        cfg, args.mavlink, args.mavlink_reboot, args.lockstep_rate), overrides={"sim": over})


if __name__ == "__main__":
    sys.exit(main())
