"""The MAVLink link: latency from a ping's last DISTANCE_SENSOR datagram entering the gateway
to its soundings batch on the bus.

    python -m bench.bench_mavlink [--seconds S] [--rate HZ]

Real processes (a router, navigation, the gateway with `[vehicle] link = "mavlink"` on
udpin:127.0.0.1:PORT); this bench is the autopilot: HEARTBEAT at 1 Hz and, per ping,
ATTITUDE, LOCAL_POSITION_NED and 4 DISTANCE_SENSOR (pymavlink, one datagram each), noting when
the ping's last beam is written; a zenoh subscriber notes when that ping's batch (by its
time) arrives. p50/p99 at 10 Hz. Target: p99 <= 20 ms.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from domain import config as mcfg
from isobath import procs
from proto import keys

TARGET_P99_MS = 20.0


def quat(janus_deg: float, az_deg: float) -> list[float]:
    a, b = math.radians(az_deg) / 2, math.radians(janus_deg - 90.0) / 2
    return [math.cos(a) * math.cos(b), -math.sin(a) * math.sin(b),
            math.cos(a) * math.sin(b), math.sin(a) * math.cos(b)]


BEAMS = [quat(30.0, az) for az in (45.0, 135.0, 225.0, 315.0)]


def ping(m: mav.MAVLink, ms: int) -> None:
    t, h = ms / 1000.0, 0.4
    m.attitude_send(ms, -0.02, 0.01, h, 0, 0, 0)
    m.local_position_ned_send(ms, 1.6 * t * math.cos(h), 1.6 * t * math.sin(h), 2.0,
                              1.6 * math.cos(h), 1.6 * math.sin(h), 0.0)
    for i, q in enumerate(BEAMS):
        m.distance_sensor_send(ms, 10, 8000, 2300 + i, 0, i, 100, 255, 0, 0, q, 100)


def run(seconds: float, rate: float) -> bool:
    tmp = Path(tempfile.mkdtemp(prefix="bench-mavlink-"))
    port = procs.free_port()
    cfg = mcfg.load(procs.REPO / "configs" / "claytor.toml",
                    {"vehicle": {"link": "mavlink", "mavlink": f"udpin:127.0.0.1:{port}"},
                     "sim": {"clock": "realtime"}})
    cfg_path = tmp / "mission.toml"
    cfg_path.write_text(mcfg.dumps(cfg))
    vehicle = cfg.mission.vehicle
    router = f"tcp/127.0.0.1:{procs.free_port()}"
    ps = procs.ProcessSet(tmp / "logs")
    arrivals: dict[int, float] = {}

    def on_sound(s: zenoh.Sample) -> None:
        t = msgpack.unpackb(s.payload.to_bytes())["t"]
        arrivals.setdefault(round(t * 1000), time.perf_counter())

    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}")
    out = mav.MAVLink(conn, srcSystem=1, srcComponent=1)    # MAVLink 2, common dialect
    ok = True
    with zenoh.open(procs.client_config(router)) as session:
        live = procs.Liveliness(session, vehicle)
        sub = session.declare_subscriber(keys.soundings(vehicle), on_sound)
        try:
            ps.start("router", "common.router", ["--config", str(cfg_path), "--listen", router])
            live.wait("router", 30, ps)
            ps.start("navigation", "services.navigation", procs.service_args(cfg_path, router))
            live.wait("navigation", 30, ps)
            ps.start("gateway", "services.gateway",
                     procs.service_args(cfg_path, router, ["--no-contingency"]))
            live.wait("gateway", 30, ps)
            ms, dt_ms = 1000, round(1000 / rate)
            n_warm, n = int(3 * rate), int(seconds * rate)
            sent: dict[int, float] = {}
            start = time.perf_counter()
            for i in range(n_warm + n):
                delay = start + i / rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                if i % int(rate) == 0:
                    out.heartbeat_send(mav.MAV_TYPE_SUBMARINE,
                                            mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                            mav.MAV_MODE_FLAG_SAFETY_ARMED, 3,
                                            mav.MAV_STATE_ACTIVE)
                ping(out, ms)
                if i >= n_warm:
                    sent[ms] = time.perf_counter()
                ms += dt_ms
            end = time.monotonic() + 2.0
            while time.monotonic() < end and any(k not in arrivals for k in sent):
                time.sleep(0.02)
            lat = np.array([(arrivals[k] - s) * 1e3 for k, s in sent.items() if k in arrivals])
            lost = len(sent) - lat.size
            print(f"latency, a ping's last DISTANCE_SENSOR datagram sent to the gateway -> its "
                  f"soundings batch received on auv/V/soundings (router, gateway, navigation "
                  f"as processes; {seconds:.0f} s at {rate:g} Hz)")
            if lat.size == 0:
                print("  nothing arrived")
                return False
            p50, p99 = np.percentile(lat, 50), np.percentile(lat, 99)
            print(f"  {rate:5.0f} Hz: {lat.size:5d} pings  p50 {p50:6.2f} ms  p90 "
                  f"{np.percentile(lat, 90):6.2f} ms  p99 {p99:6.2f} ms  max {lat.max():7.2f} ms"
                  f"  lost {lost}")
            ok = p99 <= TARGET_P99_MS and lost == 0
            print(f"target p99 <= {TARGET_P99_MS:.0f} ms: {'met' if ok else 'NOT met'}")
        finally:
            sub.undeclare()
            live.undeclare()
            ps.stop_all(["gateway", "navigation", "router"])
            conn.close()
    return ok


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_mavlink", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=30.0, help="measured seconds (30)")
    p.add_argument("--rate", type=float, default=10.0, help="pings per second (10)")
    a = p.parse_args(argv)
    return 0 if run(a.seconds, a.rate) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
