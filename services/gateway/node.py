"""Gateway node: the TCP link to the vehicle computer ⇄ the zenoh bus.

An I/O thread connects (and reconnects with back-off) to the vehicle, parses frames with the
resynchronising `FrameDecoder` and hands each frame to the loop thread; everything else
(bookkeeping, publishing, writing frames) happens in the loop thread.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from typing import Any

from common.bus import Runtime
from proto import frames as fr
from proto import keys
from proto import messages as msg
from services.gateway.core.segments import SegmentBook

log = logging.getLogger("isobath.gateway")


class GatewayNode:
    def __init__(self, cfg: dict[str, Any], host: str, port: int) -> None:
        self.cfg = cfg
        self.vehicle = cfg["mission"]["vehicle"]
        self.host, self.port = host, port
        self.book = SegmentBook()
        self.counters: dict[str, int] = {}
        self.vehicle_time: float | None = None
        self._sock: socket.socket | None = None
        self._wlock = threading.Lock()
        self._hb_count = 0
        self._last_rx = 0.0
        self._last_tx = 0.0
        self._connected = False
        self._sent_on_link: set[int] = set()
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()

    def _count(self, k: str, n: int = 1) -> None:
        self.counters[k] = self.counters.get(k, 0) + n

    # -- wiring ---------------------------------------------------------------------------
    def start(self, rt: Runtime) -> None:
        self.rt = rt
        v = self.vehicle
        self.pub_nav = rt.publisher(keys.nav(v))
        self.pub_dvl = rt.publisher(keys.dvl(v))
        self.pub_event = rt.publisher(keys.vehicle_event(v))
        rt.subscribe(keys.plan_segment(v), self.on_segment)
        self._thread = threading.Thread(target=self._io, name="vehicle-link", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._closing.set()
        s = self._sock
        if s is not None:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread:
            self._thread.join(timeout=1.0)

    # -- the I/O thread ---------------------------------------------------------------------
    def _io(self) -> None:
        backoff = 0.05
        while not self._closing.is_set():
            try:
                s = socket.create_connection((self.host, self.port), timeout=2.0)
            except OSError:
                self._closing.wait(backoff)
                backoff = min(backoff * 2, 2.0)
                continue
            backoff = 0.05
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            s.settimeout(0.2)
            decoder = fr.FrameDecoder()
            self.rt.call_soon(self._on_connected, s)
            try:
                while not self._closing.is_set():
                    try:
                        data = s.recv(65536)
                    except TimeoutError:
                        continue
                    if not data:
                        break
                    for item in decoder.feed(data):
                        self.rt.call_soon(self._on_frame, item)
            except OSError:
                pass
            finally:
                self.rt.call_soon(self._on_disconnected, s)
                try:
                    s.close()
                except OSError:
                    pass

    # -- loop-thread handlers ---------------------------------------------------------------
    def _send(self, frame: Any) -> bool:
        s = self._sock
        if s is None:
            return False
        try:
            data = fr.encode_frame(frame)
            with self._wlock:
                s.settimeout(2.0)
                s.sendall(data)
            self._last_tx = time.monotonic()
            return True
        except OSError as e:
            self._count("send_errors")
            log.warning("send failed: %s", e)
            return False

    def _on_connected(self, s: socket.socket) -> None:
        self._sock = s
        self._connected = True
        self._sent_on_link = set()
        self._last_rx = time.monotonic()
        self._count("connects")
        self._send(fr.Hello(role="gateway", vehicle=self.vehicle,
                            protocol=fr.PROTOCOL_VERSION, last_seq=self.book.last_acked))
        self._event("link_up", detail=f"{self.host}:{self.port}")

    def _on_disconnected(self, s: socket.socket) -> None:
        if self._sock is s:
            self._sock = None
            self._connected = False
            self._event("link_down")

    def _on_frame(self, item: Any) -> None:
        if isinstance(item, Exception):
            self._count("frames_rejected")
            log.warning("bad frame from vehicle: %s", item)
            return
        self._last_rx = time.monotonic()
        self._count(f"rx.{item.FRAME_TYPE}")
        if isinstance(item, fr.NavFrame):
            self.vehicle_time = item.t
            self.pub_nav.put(msg.Nav(**{f.name: getattr(item, f.name)
                                         for f in msg.Nav.FIELDS}).encode())
        elif isinstance(item, fr.DvlFrame):
            self.pub_dvl.put(msg.Dvl(**{f.name: getattr(item, f.name)
                                         for f in msg.Dvl.FIELDS}).encode())
        elif isinstance(item, fr.Hello):
            if item.protocol != fr.PROTOCOL_VERSION:
                log.error("vehicle speaks protocol %d, we speak %d", item.protocol,
                          fr.PROTOCOL_VERSION)
            self.book.vehicle_hello(item.last_seq)
            if item.t is not None:
                self.vehicle_time = item.t
            self._flush_segments()
        elif isinstance(item, fr.SegmentAck):
            if self.book.acked(item.seq):
                seg = self.book.by_seq[item.seq]
                self._event("segment_accepted", seq=item.seq, step=seg.step, t=item.t)
        elif isinstance(item, fr.SegmentReached):
            seg = self.book.by_seq.get(item.seq)
            step = seg.step if seg else None
            self._event("segment_reached", seq=item.seq, step=step, t=item.t,
                        north=item.north, east=item.east)
            if seg is not None and seg.final:
                self._event("mission_complete", seq=item.seq, step=step, t=item.t)
        elif isinstance(item, fr.Hold):
            self._event("hold" if item.phase == "hold" else "loiter", t=item.t,
                        detail=item.reason)
        elif isinstance(item, fr.Error):
            if item.seq is not None:
                self.book.rejected(item.seq)
                self._event("segment_rejected", seq=item.seq, t=item.t,
                            detail=f"{item.code}: {item.message}")
            else:
                self._event("error", t=item.t, detail=f"{item.code}: {item.message}")

    def on_segment(self, key: str, payload: bytes) -> None:
        seg = self.rt.decode(msg.Segment, payload, key)
        if seg is None:
            return
        if not self.book.take(seg):
            log.warning("segment seq %d refused: not above %d", seg.seq, self.book.last_taken)
            return
        self._flush_segments()

    def _flush_segments(self) -> None:
        if not self._connected:
            return
        t = self.vehicle_time if self.vehicle_time is not None else float("-inf")
        for seg in self.book.to_send(t):
            if seg.seq in self._sent_on_link:
                continue
            frame = fr.SegmentFrame(**{f.name: getattr(seg, f.name)
                                       for f in msg.Segment.FIELDS})
            if self._send(frame):
                self._sent_on_link.add(seg.seq)
                self._count("segments_sent")

    def _event(self, kind: str, *, t: float | None = None, **kw: Any) -> None:
        tt = t if t is not None else (self.vehicle_time or 0.0)
        self.pub_event.put(msg.VehicleEvent(t=tt, kind=kind, **kw).encode())

    def tick(self) -> None:
        now = time.monotonic()
        if self._connected:
            if now - self._last_tx >= fr.HEARTBEAT_PERIOD_S:
                self._hb_count += 1
                self._send(fr.HeartbeatFrame(count=self._hb_count, t=self.vehicle_time))
            if now - self._last_rx > fr.LINK_TIMEOUT_S:
                log.warning("vehicle silent for %.1f s: dropping the link", now - self._last_rx)
                self._count("link_timeouts")
                s = self._sock
                if s is not None:
                    try:
                        s.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass
