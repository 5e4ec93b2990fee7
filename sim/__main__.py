"""python -m sim — the simulated vehicle computer: listens on TCP as the vehicle would."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from common import bus, security
from domain.area import Area
from domain.config import ConfigError, MissionConfig
from sim.model import SimModel
from sim.server import SimVehicleServer
from sim.terrain import Terrain, TerrainError

EPILOG = bus.help_epilog(
    subscribes=["TCP: the gateway's frames (proto/LINK.md): hello, heartbeat, segment, "
                "data_ack"],
    publishes=["TCP: hello, heartbeat, nav and dvl at [sim] dvl_rate, segment_ack, "
               "segment_reached, hold, error (data frames numbered by lseq, kept until "
               "data_ack)",
               "auv/V/health/sim (+ /heartbeat) on zenoh, for supervision only"],
    serves=["the vehicle link on --listen-tcp HOST:PORT (default 127.0.0.1:5760)"],
    config_keys=["[sim] terrain, clock, dvl_rate, janus_deg, azimuths_deg, max_range, seed, "
                 "range_noise, nav_drift, heading_noise_deg, attitude_deg, dropout_prob",
                 "[vehicle] start, speed, depth; tls, pki (the link: mutual TLS, the "
                 "vehicle certificate; env ISOBATH_VEHICLE_TLS)",
                 "[area] polygon (the vehicle's geofence)",
                 "[sensor] kind, beam_width_deg, tilt_deg, tilt_azimuth_deg (the sounder)",
                 "heartbeat counters: pings (DVL pings produced), lseq, lseq_acked, retained, "
                 "retained_dropped, frames_resent, connects, holds, loiters, link_drops, "
                 "link_refused (not an authenticated gateway); "
                 "measured from the first segment to the final one (longest, ms): "
                 "idle_max_wall_ms, idle_max_vehicle_ms (no segment to drive), "
                 "clock_stop_max_ms (lockstep clock standing still), gateway_silent_max_ms"],
)


class SimNode:
    def __init__(self, cfg: MissionConfig, listen: str, dvl_fault: str | None,
                 nav_jump: tuple[float, float, float] | None = None,
                 link_drops: list[tuple[float, float]] | None = None,
                 timed: list[tuple[float, str, Any]] | None = None) -> None:
        if not cfg.sim.terrain:
            raise ConfigError("[sim] terrain: none given (give --terrain or [sim] terrain)")
        try:
            self.terrain = Terrain.load(cfg.sim.terrain)
        except TerrainError as e:
            raise ConfigError(f"[sim] terrain: {e}") from None
        self.model = SimModel(cfg, self.terrain)
        if dvl_fault:
            self.model.set_dvl_fault(dvl_fault)
        if nav_jump:
            self.model.set_nav_jump(*nav_jump)
        for when, what, arg in timed or []:
            self.model.at(when, what, arg)
        host, _, port = listen.rpartition(":")
        self.server = SimVehicleServer(
            self.model, Area(cfg.area.polygon), vehicle=cfg.mission.vehicle,
            clock_factor=cfg.sim.clock_factor, dvl_rate=cfg.sim.dvl_rate,
            host=host or "127.0.0.1", port=int(port), link_drops=link_drops,
            tls=security.link_context(cfg.vehicle, "vehicle"))

    @property
    def counters(self) -> dict[str, int]:
        """Event counters plus the link gauges (proto/LINK.md "Test switches of the sim")."""
        return {**self.server.counters, **self.server.gauges()}

    @property
    def vehicle_time(self) -> float:
        return self.model.t

    def start(self, rt: bus.Runtime) -> None:
        self.server.start()

    def tick(self) -> None:
        pass

    def close(self) -> None:
        self.server.close()


def main(argv: list[str] | None = None) -> int:
    p = bus.parser("python -m sim", __doc__.split("—")[1].strip(), EPILOG)
    bus.add_common_args(p)
    p.add_argument("--listen-tcp", default=os.environ.get("ISOBATH_SIM_LISTEN",
                                                          "127.0.0.1:5760"),
                   help="HOST:PORT the vehicle link listens on")
    p.add_argument("--terrain", help="terrain .npz (overrides [sim] terrain)")
    p.add_argument("--clock", help="lockstep | realtime | xFACTOR (overrides [sim] clock)")
    p.add_argument("--dvl-fault", choices=("off", "stuck", "garbage", "delayed"),
                   help="start with a DVL fault (for tests)")
    p.add_argument("--nav-jump", type=_nav_jump, metavar="T:DN,DE",
                   help="fault: from vehicle time T s the reported position jumps by DN, DE m")
    p.add_argument("--link-drop", type=_link_drop, action="append", metavar="T:S",
                   help="fault: at vehicle time T s reset the link (what its socket held is "
                        "lost) and refuse connections for S wall seconds (repeatable)")
    p.add_argument("--clock-jump", type=_timed("clock", float), action="append", default=[],
                   metavar="T:S", help="fault: at vehicle time T s the vehicle's clock jumps "
                   "by S s (e.g. 120:3600, 300:-600; repeatable; T in the unjumped clock)")
    p.add_argument("--dvl-fault-at", type=_timed("dvl", str), action="append", default=[],
                   metavar="T:FAULT", help="fault: from vehicle time T s the DVL fault FAULT "
                   "(off, stuck, garbage, delayed; repeatable)")
    args = p.parse_args(argv)
    over = {k: v for k, v in (("terrain", args.terrain and str(Path(args.terrain).resolve())),
                              ("clock", args.clock)) if v}
    return bus.serve("sim", args, lambda cfg: SimNode(cfg, args.listen_tcp, args.dvl_fault,
                                                      args.nav_jump, args.link_drop,
                                                      args.clock_jump + args.dvl_fault_at),
                     overrides={"sim": over, **security.link_overrides()})


def _timed(what: str, kind: Any) -> Any:
    """The parser of a timed fault T:ARG (sim/model.py SimModel.at)."""
    def parse(text: str) -> tuple[float, str, Any]:
        try:
            t, arg = text.split(":")
            if what == "dvl" and arg not in ("off", "stuck", "garbage", "delayed"):
                raise ValueError
            return float(t), what, kind(arg)
        except ValueError:
            arg = "S" if what == "clock" else "FAULT"
            raise argparse.ArgumentTypeError(f"expected T:{arg}, got {text!r}") from None
    return parse


def _nav_jump(text: str) -> tuple[float, float, float]:
    try:
        t, _, rest = text.partition(":")
        dn, de = rest.split(",")
        return float(t), float(dn), float(de)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected T:DN,DE, got {text!r}") from None


def _link_drop(text: str) -> tuple[float, float]:
    try:
        t, s = text.split(":")
        if float(s) < 0:
            raise ValueError
        return float(t), float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected T:SECONDS, got {text!r}") from None


if __name__ == "__main__":
    sys.exit(main())
