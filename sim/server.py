"""The simulated vehicle computer: the vehicle side of the TCP link (proto/LINK.md) around
the pure vehicle model in `sim.core`.

Threads: an acceptor/reader (one gateway at a time), a writer draining one ordered outbox,
and the physics loop that advances the vehicle clock:
- lockstep: as fast as the link drains the outbox; the clock stops at a waypoint until the
  next segment arrives, and while no gateway is connected;
- realtime / xFACTOR: vehicle time follows the wall clock (times FACTOR). With no segment
  to drive the vehicle holds its heading, then loiters; it does the same when the gateway
  has been silent for LINK_TIMEOUT_S.
Frames that cannot be sent while the link is down stay in the outbox (bounded) and go out
after the gateway reconnects.
"""

from __future__ import annotations

import collections
import logging
import math
import socket
import threading
import time
from typing import Any

import numpy as np

from common.area import Area
from proto import frames as fr
from proto.schema import Message

log = logging.getLogger("isobath.sim")

OUTBOX_MAX = 500_000
LOCKSTEP_OUTBOX_HIGH = 400


class SimVehicleServer:
    """Owns the model; `run_physics` is the clock. Thread-safe through one lock."""

    def __init__(self, model: Any, area: Area, *, vehicle: str, clock_factor: float | None,
                 dvl_rate: float, host: str, port: int) -> None:
        self.model = model
        self.area = area
        self.vehicle = vehicle
        self.factor = clock_factor
        self.dt = 1.0 / dvl_rate
        self.host, self.port = host, port
        self.counters: collections.Counter[str] = collections.Counter()
        self._lock = threading.Condition()
        self._outbox: collections.deque[bytes] = collections.deque()
        self._queue: collections.deque[fr.SegmentFrame] = collections.deque()
        self._active: fr.SegmentFrame | None = None
        self._last_accepted = 0
        self._conn: socket.socket | None = None
        self._last_rx = 0.0
        self._closing = threading.Event()
        self._threads: list[threading.Thread] = []
        self._silent_since: float | None = None
        self._hold_phase: str | None = None
        self._hold_started_t = 0.0
        self.listen_sock: socket.socket | None = None

    @property
    def vehicle_time(self) -> float:
        return float(self.model.t)

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> None:
        ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        ls.bind((self.host, self.port))
        ls.listen(1)
        ls.settimeout(0.2)
        self.listen_sock = ls
        self.port = ls.getsockname()[1]
        for target, name in ((self._accept_loop, "accept"), (self._writer, "writer"),
                             (self.run_physics, "physics")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        log.info("vehicle link listening on %s:%d", self.host, self.port)

    def close(self) -> None:
        self._closing.set()
        with self._lock:
            self._lock.notify_all()
        c = self._conn
        if c is not None:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for t in self._threads:
            t.join(timeout=1.0)
        if self.listen_sock:
            self.listen_sock.close()

    # -- link -------------------------------------------------------------------------------
    def _push(self, frame: Message) -> None:
        """Append a frame to the ordered outbox (caller holds the lock)."""
        if len(self._outbox) >= OUTBOX_MAX:
            self._outbox.popleft()
            self.counters["outbox_dropped"] += 1
        self._outbox.append(fr.encode_frame(frame))
        self._lock.notify_all()

    def _accept_loop(self) -> None:
        assert self.listen_sock is not None
        while not self._closing.is_set():
            try:
                conn, addr = self.listen_sock.accept()
            except (TimeoutError, OSError):
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                old = self._conn
                self._conn = conn
                self._last_rx = time.monotonic()
                self._silent_since = None
                self.counters["connects"] += 1
                hello = fr.Hello(role="vehicle", vehicle=self.vehicle,
                                 protocol=fr.PROTOCOL_VERSION, last_seq=self._last_accepted,
                                 clock="lockstep" if self.factor is None else f"x{self.factor}",
                                 t=self.model.t)
                self._outbox.appendleft(fr.encode_frame(hello))
                self._lock.notify_all()
            if old is not None:
                try:
                    old.close()
                except OSError:
                    pass
            log.info("gateway connected from %s", addr)
            self._read(conn)

    def _read(self, conn: socket.socket) -> None:
        decoder = fr.FrameDecoder()
        conn.settimeout(0.2)
        while not self._closing.is_set():
            try:
                data = conn.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            for item in decoder.feed(data):
                with self._lock:
                    self._last_rx = time.monotonic()
                    self._on_frame(item)
        with self._lock:
            if self._conn is conn:
                self._conn = None
                self._silent_since = time.monotonic()
        log.info("gateway disconnected")

    def _writer(self) -> None:
        while not self._closing.is_set():
            with self._lock:
                while not self._closing.is_set() and (not self._outbox or self._conn is None):
                    self._lock.wait(0.2)
                if self._closing.is_set():
                    return
                conn = self._conn
                batch = []
                size = 0
                while self._outbox and size < 256 * 1024:
                    b = self._outbox.popleft()
                    batch.append(b)
                    size += len(b)
                self._lock.notify_all()
            data = b"".join(batch)
            try:
                assert conn is not None
                conn.settimeout(5.0)
                conn.sendall(data)
            except OSError:
                # put the batch back in order: nothing is lost, it goes out after reconnect
                with self._lock:
                    self._outbox.extendleft(reversed(batch))
                    if self._conn is conn:
                        self._conn = None
                        self._silent_since = time.monotonic()
                time.sleep(0.05)

    def _on_frame(self, item: Any) -> None:
        if isinstance(item, Exception):
            self.counters["frames_rejected"] += 1
            self._push(fr.Error(code="bad_frame", message=str(item), t=self.model.t))
            return
        if isinstance(item, fr.SegmentFrame):
            self._on_segment(item)
        elif isinstance(item, fr.Hello):
            if item.protocol != fr.PROTOCOL_VERSION:
                self._push(fr.Error(code="protocol", message=f"protocol {item.protocol} "
                                    f"not supported", t=self.model.t))
        elif isinstance(item, fr.HeartbeatFrame):
            self._push(fr.HeartbeatFrame(count=item.count, t=self.model.t))
        # other frame types from the gateway are ignored

    def _on_segment(self, seg: fr.SegmentFrame) -> None:
        t = self.model.t
        if seg.seq <= self._last_accepted:
            # already accepted (a re-send after reconnect): acknowledge again, never run twice
            self.counters["segment_duplicate"] += 1
            self._push(fr.SegmentAck(seq=seg.seq, t=t))
            return
        reason = self._check_segment(seg)
        if reason:
            self.counters["segment_rejected"] += 1
            self._push(fr.Error(code="segment_rejected", message=reason, seq=seg.seq, t=t))
            return
        self._last_accepted = seg.seq
        self._queue.append(seg)
        self.counters["segment_accepted"] += 1
        self._push(fr.SegmentAck(seq=seg.seq, t=t))
        self._lock.notify_all()

    def _check_segment(self, seg: fr.SegmentFrame) -> str:
        if seg.valid_until < self.model.t:
            return f"stale: valid until {seg.valid_until:.2f} s, vehicle time {self.model.t:.2f}"
        a, b = np.asarray(seg.start), np.asarray(seg.end)
        length = float(np.hypot(*(b - a)))
        if not (0.5 <= length <= 2000.0):
            return f"length {length:.1f} m outside 0.5..2000 m"
        if not self.area.segment_inside(a, b):
            return "segment leaves the operational area"
        return ""

    # -- the clock ------------------------------------------------------------------------
    def run_physics(self) -> None:
        wall0 = time.monotonic()
        t0 = self.model.t
        while not self._closing.is_set():
            with self._lock:
                if self.factor is None:
                    if not self._lockstep_ready():
                        self._lock.wait(0.05)
                        continue
                else:
                    self._realtime_supervise()
                self._advance()
            if self.factor is not None:
                target = wall0 + (self.model.t - t0) / self.factor
                delay = target - time.monotonic()
                if delay > 0:
                    self._closing.wait(delay)

    def _lockstep_ready(self) -> bool:
        """Lockstep: advance only with a segment to drive, a gateway and a drained link."""
        if self._conn is None or len(self._outbox) > LOCKSTEP_OUTBOX_HIGH:
            return False
        if self._active is None:
            if not self._queue:
                return False
            self._start_next()
        return True

    def _start_next(self) -> None:
        seg = self._queue.popleft()
        self._active = seg
        self.model.set_segment(np.asarray(seg.start), np.asarray(seg.end), seg.speed, seg.depth)
        if self._hold_phase is not None:
            self._hold_phase = None

    def _realtime_supervise(self) -> None:
        now = time.monotonic()
        silent = self._conn is None or now - self._last_rx > fr.LINK_TIMEOUT_S
        if self._active is None and self._queue and not silent:
            self._start_next()
        if self._active is None:
            # nothing to drive (no segment, or the gateway is silent): hold, then loiter.
            # An active segment is finished first: it was checked to stay in the area.
            if self._hold_phase is None:
                self._hold_phase = "hold"
                self._hold_started_t = self.model.t
                self.model.hold()
                self._push(fr.Hold(t=self.model.t, phase="hold",
                                   reason="gateway silent" if silent else "no segment"))
            elif (self._hold_phase == "hold"
                  and self.model.t - self._hold_started_t > fr.HOLD_TIME_S):
                self._hold_phase = "loiter"
                self.model.loiter(fr.LOITER_RADIUS_M)
                self._push(fr.Hold(t=self.model.t, phase="loiter", reason="hold time over"))

    def _advance(self) -> None:
        """One DVL period: physics, nav, ping, and arrival (caller holds the lock)."""
        events = self.model.step(self.dt)
        nav = self.model.nav()
        self._push(fr.NavFrame(**nav))
        ping = self.model.ping()
        if ping is not None:
            self._push(fr.DvlFrame(**ping))
        if "reached" in events and self._active is not None:
            seg = self._active
            self._active = None
            self._push(fr.SegmentReached(seq=seg.seq, t=self.model.t, north=nav["north"],
                                         east=nav["east"]))
            if self.factor is not None and self._queue:
                self._start_next()


def wrap_heading(h: float) -> float:
    return math.atan2(math.sin(h), math.cos(h))
