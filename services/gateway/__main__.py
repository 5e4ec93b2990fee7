"""python -m services.gateway — bridges the vehicle's TCP link and the zenoh bus."""

from __future__ import annotations

import os
import sys

from common import bus, security
from domain.area import Area
from services.gateway.core.session import CONTINGENCY_AFTER_S, CONTINGENCY_LEAD_S
from services.gateway.mavlink import mavlink_node
from services.gateway.node import GatewayNode

EPILOG = bus.help_epilog(
    subscribes=["auv/V/plan/segment  (Segment; sent to the vehicle, acknowledged, never twice, "
                "never stale)",
                "auv/V/plan/epoch  (Epoch; its path and terminal are the contingency)"],
    publishes=["auv/V/nav  (Nav, BLOCK)", "auv/V/dvl  (Dvl, BLOCK; each ping once)",
               "auv/V/vehicle/event  (VehicleEvent: link_up/down, segment accepted/reached/"
               "rejected with the planner's seq and step, contingency, hold, loiter, "
               "mission_complete)", "auv/V/health/gateway (+ /heartbeat)"],
    serves=["TCP client of the vehicle link (proto/LINK.md) at --vehicle HOST:PORT"],
    config_keys=["[mission] vehicle", "[sim] clock (until the vehicle's hello says)",
                 "[vehicle] tls, pki (the link: mutual TLS, the gateway certificate; env "
                 "ISOBATH_VEHICLE_TLS)",
                 "[vehicle] link = \"mavlink\": the autopilot at [vehicle] mavlink, system "
                 "mavlink_system; [mission] origin (docs/mavlink.md)"],
)


def main(argv: list[str] | None = None) -> int:
    p = bus.parser("python -m services.gateway", __doc__.split("—")[1].strip(), EPILOG)
    bus.add_common_args(p)
    p.add_argument("--vehicle", default=os.environ.get("ISOBATH_VEHICLE_LINK", "127.0.0.1:5760"),
                   help="HOST:PORT of the vehicle computer's link (default 127.0.0.1:5760)")
    p.add_argument("--no-contingency", action="store_true",
                   help="never send contingency segments (the vehicle holds instead)")
    p.add_argument("--contingency-lead", type=float, default=CONTINGENCY_LEAD_S, metavar="S",
                   help="realtime/xFACTOR: send the contingency S vehicle seconds before the "
                        f"end of the last segment (default {CONTINGENCY_LEAD_S})")
    p.add_argument("--contingency-after", type=float, default=CONTINGENCY_AFTER_S, metavar="S",
                   help="lockstep: send the contingency after S wall seconds at the end of "
                        f"the last segment (default {CONTINGENCY_AFTER_S})")
    args = p.parse_args(argv)
    host, _, port = args.vehicle.rpartition(":")
    return bus.serve("gateway", args, lambda cfg: mavlink_node(cfg, args)
                     if cfg.vehicle.link == "mavlink" else GatewayNode(
        cfg.mission.vehicle, Area(cfg.area.polygon), cfg.sim.clock, host or "127.0.0.1",
        int(port), security.link_context(cfg.vehicle, "gateway"),
        contingency=not args.no_contingency, contingency_lead_s=args.contingency_lead,
        contingency_after_s=args.contingency_after), overrides=security.link_overrides())


if __name__ == "__main__":
    sys.exit(main())
