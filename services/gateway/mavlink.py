"""Gateway node for `[vehicle] link = "mavlink"`: the MAVLink endpoint (`[vehicle] mavlink`,
pymavlink's connection strings: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, or a serial
device /dev/ttyUSB0[,BAUD]) ⇄ the zenoh bus, the wiring only. An I/O thread (re)opens the
endpoint with back-off and hands the bytes it reads to the loop thread, where
`core.mavlink.MavlinkSession` decides what to write and to publish (docs/mavlink.md).
"""

from __future__ import annotations

import functools
import select
import socket
import threading
import time
from typing import Any

from pymavlink import mavutil

from domain.area import Area
from services.gateway.core.mavlink import MavlinkSession
from services.gateway.node import RETRY_FIRST_S, RETRY_LAST_S, GatewayNode

#: UDP receive buffer (bytes): a lockstep vehicle sends in bursts
RCVBUF = 4 << 20


class MavlinkGatewayNode(GatewayNode):
    def __init__(self, vehicle: str, area: Area, clock: str, endpoint: str, system: int,
                 local: Any = None, **contingency: Any) -> None:
        self.vehicle, self.endpoint = vehicle, endpoint
        self._mav = functools.partial(
            MavlinkSession, vehicle, area, clock, endpoint, system=system, local=local,
            contingency=contingency)
        self._session = self._make
        self._conn: Any = None
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()

    def _make(self, send: Any, tally: Any, publish: Any) -> Any:
        """For `GatewayNode.start`: the MAVLink session; its LinkSession is `self.link`."""
        self.mav = self._mav(write=self._write, tally=tally, publish=publish)
        return self.mav.link

    @property
    def counters(self) -> dict[str, int]:
        return self.mav.counters

    def close(self) -> None:
        self._closing.set()
        if self._thread:
            self._thread.join(timeout=1.0)

    def tick(self) -> None:
        self.mav.tick(time.monotonic())

    # -- the I/O thread -------------------------------------------------------------------
    def _io(self) -> None:
        backoff = RETRY_FIRST_S
        while not self._closing.is_set():
            try:
                conn = mavutil.mavlink_connection(self.endpoint, autoreconnect=False)
            except (OSError, ValueError) as e:
                self.rt.reject("open_errors", f"cannot open {self.endpoint}", e)
                self._closing.wait(backoff)
                backoff = min(backoff * 2, RETRY_LAST_S)
                continue
            backoff = RETRY_FIRST_S
            port = getattr(conn, "port", None)
            if isinstance(port, socket.socket) and port.type == socket.SOCK_DGRAM:
                port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
            self._conn = conn
            try:
                self._read(conn)
            except OSError as e:
                self.rt.reject("read_errors", f"{self.endpoint} failed", e)
            finally:
                self._conn = None
                conn.close()

    def _read(self, conn: Any) -> None:
        while not self._closing.is_set():
            ready, _, _ = select.select([conn.fd], [], [], 0.2)
            if ready:
                data = conn.recv(65536)
                if data:
                    self.rt.call_soon(self.mav.on_bytes, bytes(data), time.monotonic())

    def _write(self, data: bytes) -> None:
        conn = self._conn
        if conn is None:
            return
        try:
            conn.write(data)
        except OSError as e:
            self.rt.reject("send_errors", "send failed", e)


def mavlink_node(cfg: Any, args: Any) -> MavlinkGatewayNode:
    """The node of a mission with `[vehicle] link = "mavlink"` (`args`: the gateway's
    contingency flags)."""
    local = None
    if cfg.mission.origin:
        from domain.geodesy import LocalFrame
        frame = LocalFrame(*cfg.mission.origin)

        def local(lat: float, lon: float) -> tuple[float, float]:
            n, e = frame.to_local(lat, lon)
            return float(n), float(e)
    return MavlinkGatewayNode(cfg.mission.vehicle, Area(cfg.area.polygon), cfg.sim.clock,
                              cfg.vehicle.mavlink, cfg.vehicle.mavlink_system, local,
                              contingency=not args.no_contingency,
                              contingency_lead_s=args.contingency_lead,
                              contingency_after_s=args.contingency_after)
