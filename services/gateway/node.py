"""Gateway node: the TCP link to the vehicle computer ⇄ the zenoh bus, the wiring only. An
I/O thread (re)connects to the vehicle with back-off and hands the frames it reads to the loop
thread, where `core.session.LinkSession` decides what to write to the socket and to the bus.
"""

from __future__ import annotations

import functools
import socket
import ssl
import threading
import time
from typing import Any

from common import security
from common.bus import Runtime
from common.timebase import RESYNC, TimeBase
from domain.area import Area
from proto import frames as fr
from proto import keys
from proto import messages as msg
from proto.schema import Message, ProtoError
from services.gateway.core.session import LinkSession

#: reconnect back-off (s): doubled after each failed attempt, from the first to the last
RETRY_FIRST_S, RETRY_LAST_S = 0.05, 2.0
#: a nav/DVL stamp more than this (vehicle s) after the link's last is held (common.timebase)
CLOCK_AHEAD_S = 10.0


class GatewayNode:
    def __init__(self, vehicle: str, area: Area, clock: str, host: str, port: int,
                 tls: ssl.SSLContext | None = None, **contingency: Any) -> None:
        """`tls`: the link is TLS, the vehicle must present the mission CA's vehicle
        certificate; `contingency`: LinkSession's contingency settings."""
        self.vehicle, self.host, self.port, self.tls = vehicle, host, port, tls
        self._session = functools.partial(LinkSession, vehicle, area, clock, f"{host}:{port}",
                                          **contingency)
        self._sock: socket.socket | None = None
        # vehicle → mission time: the bus never sees the vehicle's clock jump (§4.1)
        self.time = TimeBase(CLOCK_AHEAD_S, None if clock == "lockstep" else
                             1.0 if clock == "realtime" else float(clock[1:]))
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()

    @property
    def counters(self) -> dict[str, int]:
        return self.link.counters

    @property
    def vehicle_time(self) -> float | None:
        return self.link.vehicle_time

    def start(self, rt: Runtime) -> None:
        self.rt = rt
        v = self.vehicle
        pubs = {msg.Nav: rt.publisher(keys.nav(v)), msg.Dvl: rt.publisher(keys.dvl(v)),
                msg.VehicleEvent: rt.publisher(keys.vehicle_event(v))}
        self.link = self._session(send=self._send, tally=rt,
                                  publish=lambda m: pubs[type(m)].put(m.encode()))
        # one subscriber: an epoch (the contingency) arrives before the segment after it
        rt.subscribe_ordered(keys.plan_streams(v), {
            keys.plan_epoch(v): self._decoded(msg.Epoch, self.link.on_epoch),
            keys.plan_segment(v): self._decoded(msg.Segment, self.link.on_segment)})
        self._thread = threading.Thread(target=self._io, name="vehicle-link", daemon=True)
        self._thread.start()

    def _decoded(self, cls: type[Any], take: Any) -> Any:
        def handler(key: str, payload: bytes) -> None:
            m = self.rt.decode(cls, payload, key)
            if m is not None:
                take(m)
        return handler

    def close(self) -> None:
        self._closing.set()
        if self._sock is not None:
            fr.hang_up(self._sock)
        if self._thread:
            self._thread.join(timeout=1.0)

    def tick(self) -> None:
        if self.link.tick(time.monotonic()) and self._sock is not None:
            fr.hang_up(self._sock)

    # -- the I/O thread -------------------------------------------------------------------
    def _io(self) -> None:
        backoff = RETRY_FIRST_S
        while not self._closing.is_set():
            try:
                s = socket.create_connection((self.host, self.port), 2.0)
                got = self._connection(s if self.tls is None
                                       else security.link_wrap(self.tls, s, "gateway"))
            except ssl.SSLError as e:
                self.rt.call_soon(self.rt.reject, "link_refused", "vehicle link TLS", e)
                got = False
            except OSError:
                got = False
            # a connection that closed before saying anything counts as a failed attempt
            if got:
                backoff = RETRY_FIRST_S
            else:
                self._closing.wait(backoff)
                backoff = min(backoff * 2, RETRY_LAST_S)

    def _connection(self, s: socket.socket) -> bool:
        """Read one connection to its end; whether anything arrived."""
        try:
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.rt.call_soon(self._on_connected, s)
            return fr.read_frames(s, self._closing, lambda items: self.rt.call_soon(
                self._on_frames, items) if items else None)
        finally:
            self.rt.call_soon(self._on_disconnected, s)
            s.close()

    # -- the loop thread ------------------------------------------------------------------
    def _on_connected(self, s: socket.socket) -> None:
        self._sock = s
        self.link.on_connect(time.monotonic())

    def _on_disconnected(self, s: socket.socket) -> None:
        if self._sock is s:
            self._sock = None
            self.link.on_disconnect()

    def _on_frames(self, items: list[Message | ProtoError]) -> None:
        for item in items:
            now = time.monotonic()
            if isinstance(item, Exception):
                self.link.on_frame(item, now)
                continue
            got = self.time.inbound(item, now, isinstance(item, (fr.NavFrame, fr.DvlFrame)))
            for t, _, why in got.dropped:
                self.rt.reject("clock.vehicle_outliers", f"vehicle stamp t={t:.3f}", why)
            if got.verdict == RESYNC:
                self.rt.reject("clock.vehicle_resyncs", f"vehicle clock moved {got.moved:+.3f}"
                               " s", f"mission time runs on (offset {self.time.offset:+.3f} s)",
                               event="clock")
            for _, x in got.accepted:
                self.link.on_frame(x, now)

    def _send(self, frame: Message) -> bool:
        if self._sock is None:
            return False
        try:
            data = fr.encode_frame(self.time.outbound(frame))
            self._sock.settimeout(2.0)
            self._sock.sendall(data)
            return True
        except OSError as e:
            self.rt.reject("send_errors", "send failed", e)
            return False
