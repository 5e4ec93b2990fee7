"""python -m services.gateway — bridges the vehicle's TCP link and the zenoh bus."""

from __future__ import annotations

import os
import sys

from common import bus
from services.gateway.node import GatewayNode

EPILOG = bus.help_epilog(
    subscribes=["auv/V/plan/segment  (Segment; sent to the vehicle, acknowledged, never twice)"],
    publishes=["auv/V/nav  (Nav, BLOCK)", "auv/V/dvl  (Dvl, BLOCK)",
               "auv/V/vehicle/event  (VehicleEvent: link, segment accepted/reached/rejected, "
               "hold, mission_complete)", "auv/V/health/gateway (+ /heartbeat)"],
    serves=["TCP client of the vehicle link (proto/LINK.md) at --vehicle HOST:PORT"],
    config_keys=["[mission] vehicle"],
)


def main(argv: list[str] | None = None) -> int:
    p = bus.parser("python -m services.gateway", __doc__.split("—")[1].strip(), EPILOG)
    bus.add_common_args(p)
    p.add_argument("--vehicle", default=os.environ.get("ISOBATH_VEHICLE_LINK", "127.0.0.1:5760"),
                   help="HOST:PORT of the vehicle computer's link (default 127.0.0.1:5760)")
    args = p.parse_args(argv)
    host, _, port = args.vehicle.rpartition(":")
    return bus.serve("gateway", args, lambda cfg: GatewayNode(cfg, host or "127.0.0.1",
                                                              int(port)))


if __name__ == "__main__":
    sys.exit(main())
