"""The simulated vehicle computer: the vehicle side of the TCP link (proto/LINK.md) around
the pure vehicle model (`sim.model`).

Threads: an acceptor/reader (one gateway at a time), a writer draining one ordered outbox,
and the physics loop that advances the vehicle clock (the three clocks: docs/design.md §4.1;
hold and loiter: LINK.md). Data frames are kept until the gateway's `data_ack` in two
ordered queues, `unsent` and `inflight` (written on the current connection); a new
connection puts the in-flight frames back at the front of `unsent`. The fault switch
`link_drops` and the heartbeat gauges: LINK.md "Test switches of the sim".
"""

from __future__ import annotations

import collections
import logging
import os
import socket
import ssl
import threading
import time
from typing import Any

import numpy as np

from common import security
from domain.area import Area
from proto import frames as fr
from proto.schema import Message

log = logging.getLogger("isobath.sim")

LOCKSTEP_UNSENT_HIGH = 400      # lockstep: pause the clock while more frames wait to be written
LOCKSTEP_UNACKED_HIGH = 1000    # ... or while more are unacknowledged (the gateway's pace)
WRITE_BATCH = 256 * 1024


class SimVehicleServer:
    """Owns the model; `run_physics` is the clock. Thread-safe through one lock."""

    def __init__(self, model: Any, area: Area, *, vehicle: str, clock_factor: float | None,
                 dvl_rate: float, host: str, port: int,
                 link_drops: list[tuple[float, float]] | None = None,
                 tls: ssl.SSLContext | None = None) -> None:
        """`tls`: accept only a gateway with the mission CA's gateway certificate."""
        self.model = model
        self.tls = tls
        self.area = area
        self.vehicle = vehicle
        self.factor = clock_factor
        self.dt = 1.0 / dvl_rate
        self.host, self.port = host, port
        self.counters: collections.Counter[str] = collections.Counter()
        self._lock = threading.Condition()
        # the id of this run's lseq space: a restarted vehicle starts a new one
        self.boot = int.from_bytes(os.urandom(4), "big") & 0x7FFFFFFF
        self._prio: collections.deque[bytes] = collections.deque()   # hello, heartbeats
        self._unsent: collections.deque[tuple[int, bytes]] = collections.deque()
        self._inflight: collections.deque[tuple[int, bytes]] = collections.deque()
        self._next_lseq = 1
        self._acked = 0
        self._acks: bool | None = None   # the gateway acknowledges data (from its hello)
        self._queue: collections.deque[fr.SegmentFrame] = collections.deque()
        self._active: fr.SegmentFrame | None = None
        self._last_accepted = 0
        self._conn: socket.socket | None = None
        self._last_rx = 0.0
        self._closing = threading.Event()
        self._threads: list[threading.Thread] = []
        self._silence_reported = False
        self._hold_phase: str | None = None
        self._hold_started_t = 0.0
        self._link_drops = sorted(link_drops or [])
        self._refuse_until = 0.0
        self.listen_sock: socket.socket | None = None
        # measurements only (LINK.md): None until the first segment, False after the final
        self._in_mission: bool | None = None
        self._since: dict[str, float] = {}      # start of each gauge's running interval
        self._max = dict.fromkeys(("idle_max_wall_ms", "idle_max_vehicle_ms",
                                   "clock_stop_max_ms", "gateway_silent_max_ms"), 0.0)

    @property
    def retained(self) -> int:
        """Data frames held until acknowledged."""
        return len(self._unsent) + len(self._inflight)

    def gauges(self) -> dict[str, int]:
        with self._lock:
            g = {"lseq": self._next_lseq - 1, "lseq_acked": self._acked,
                 "retained": self.retained, "pings": int(getattr(self.model, "pings", 0))}
            g.update({k: int(round(v)) for k, v in self._maxima().items()})
            return g

    # -- measurements (no effect on behaviour; caller holds the lock) -----------------------
    def _now(self, gauge: str) -> float:
        """The gauge's clock: vehicle time for idle_max_vehicle_ms, else the wall clock."""
        return float(self.model.t) if gauge == "idle_max_vehicle_ms" else time.monotonic()

    def _stop(self, gauge: str) -> None:
        """End the gauge's running interval (counted only during the mission)."""
        since = self._since.pop(gauge, None)
        if since is not None and self._in_mission:
            self._max[gauge] = max(self._max[gauge], 1000.0 * (self._now(gauge) - since))

    def _maxima(self) -> dict[str, float]:
        """The longest intervals so far, the ones still running included."""
        m = dict(self._max)
        if self._in_mission:
            for k, since in self._since.items():
                m[k] = max(m[k], 1000.0 * (self._now(k) - since))
        return m

    def _measure_heard(self) -> None:
        self._stop("gateway_silent_max_ms")
        self._since["gateway_silent_max_ms"] = time.monotonic()

    def _measure_clock(self, running: bool) -> None:
        """Lockstep: the clock advances (running) or stands still this loop."""
        if running:
            self._stop("clock_stop_max_ms")
        else:
            self._since.setdefault("clock_stop_max_ms", time.monotonic())

    def _measure_segment_start(self) -> None:
        self._stop("idle_max_wall_ms")
        self._stop("idle_max_vehicle_ms")
        if self._in_mission is None:     # the first segment: the mission begins
            self._in_mission = True
            self._since.pop("clock_stop_max_ms", None)   # waiting at the start is not a stop

    def _measure_segment_end(self, final: bool) -> None:
        if final and self._in_mission:
            self._in_mission = False     # the mission is over: nothing more is measured
        self._since["idle_max_wall_ms"] = time.monotonic()
        self._since["idle_max_vehicle_ms"] = float(self.model.t)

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
        log.info("vehicle link listening on %s:%d (boot %d, %s)", self.host, self.port,
                 self.boot, "TLS" if self.tls else "plain TCP")

    def close(self) -> None:
        self._closing.set()
        with self._lock:
            self._lock.notify_all()
        if self._conn is not None:
            fr.hang_up(self._conn)
        for t in self._threads:
            t.join(timeout=1.0)
        if self.listen_sock:
            self.listen_sock.close()

    # -- link -------------------------------------------------------------------------------
    def _push(self, frame: Message) -> None:
        """Queue a frame (caller holds the lock). Data frames get the next lseq and are kept
        until acknowledged; others (heartbeats) go out on the current connection only."""
        if frame.FRAME_TYPE in fr.DATA_FRAMES:
            frame.lseq = self._next_lseq  # type: ignore[attr-defined]
            self._next_lseq += 1
            if self.retained >= fr.RETAIN_MAX:
                (self._inflight or self._unsent).popleft()
                self.counters["retained_dropped"] += 1
            self._unsent.append((frame.lseq, fr.encode_frame(frame)))  # type: ignore[attr-defined]
        else:
            self._prio.append(fr.encode_frame(frame))
        self._lock.notify_all()

    def _ack(self, lseq: int) -> None:
        """The gateway holds every data frame up to `lseq` (caller holds the lock)."""
        lseq = min(lseq, self._next_lseq - 1)
        if lseq <= self._acked:
            return
        self._acked = lseq
        for q in (self._inflight, self._unsent):
            while q and q[0][0] <= lseq:
                q.popleft()
        self._lock.notify_all()

    def _accept_loop(self) -> None:
        assert self.listen_sock is not None
        while not self._closing.is_set():
            try:
                conn, addr = self.listen_sock.accept()
            except (TimeoutError, OSError):
                continue
            if time.monotonic() < self._refuse_until:
                self.counters["connects_refused"] += 1
                conn.close()
                continue
            if self.tls is not None:
                try:
                    conn.settimeout(5.0)
                    conn = security.link_wrap(self.tls, conn, "vehicle")
                except OSError as e:   # no link: nothing it sent is read
                    self.counters["link_refused"] += 1
                    log.warning("vehicle link: refused %s:%d (not an authenticated "
                                "gateway): %s", *addr[:2], e)
                    continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._conn = conn
                self._last_rx = time.monotonic()
                self.counters["connects"] += 1
                # what was written on the old connection and not acknowledged goes again
                if self._inflight:
                    self.counters["frames_resent"] += len(self._inflight)
                    self._unsent.extendleft(reversed(self._inflight))
                    self._inflight.clear()
                self._acks = None      # until this gateway's hello says
                first = self._unsent[0][0] if self._unsent else self._next_lseq
                hello = fr.Hello(role="vehicle", vehicle=self.vehicle,
                                 protocol=fr.PROTOCOL_VERSION, last_seq=self._last_accepted,
                                 clock="lockstep" if self.factor is None else f"x{self.factor}",
                                 t=self.model.t, boot=self.boot, lseq=first)
                self._prio.clear()
                self._prio.append(fr.encode_frame(hello))
                self._lock.notify_all()
            log.info("gateway connected from %s", addr)
            self._read(conn)

    def _read(self, conn: socket.socket) -> None:
        def on_frames(items: list[Any]) -> bool:
            with self._lock:
                if self._conn is not conn:
                    return False
                self._measure_heard()
                self._last_rx = time.monotonic()
                self._silence_reported = False
                for item in items:
                    self._on_frame(item)
                return True
        fr.read_frames(conn, self._closing, on_frames)
        with self._lock:
            if self._conn is conn:
                self._conn = None
        conn.close()
        log.info("gateway disconnected")

    def _writer(self) -> None:
        while not self._closing.is_set():
            with self._lock:
                while not self._closing.is_set() and (
                        self._conn is None or not (self._prio or self._unsent)):
                    self._lock.wait(0.2)
                if self._closing.is_set():
                    return
                conn = self._conn
                batch = list(self._prio)
                self._prio.clear()
                size = sum(len(b) for b in batch)
                while self._unsent and size < WRITE_BATCH:
                    item = self._unsent.popleft()
                    self._inflight.append(item)
                    batch.append(item[1])
                    size += len(item[1])
                self._lock.notify_all()
            try:
                assert conn is not None
                conn.settimeout(5.0)
                conn.sendall(b"".join(batch))
            except OSError:
                # nothing is lost: the in-flight frames go again on the next connection
                with self._lock:
                    if self._conn is conn:
                        self._conn = None
                time.sleep(0.05)
                continue
            with self._lock:
                if self._acks is False:   # a gateway that does not acknowledge data
                    self._inflight.clear()

    def _drop_link(self, refuse_s: float) -> None:
        """Fault switch: reset the connection (its socket buffers are lost) and refuse new
        ones for `refuse_s` wall seconds (caller holds the lock)."""
        conn, self._conn = self._conn, None
        self._refuse_until = time.monotonic() + refuse_s
        self.counters["link_drops"] += 1
        log.warning("fault: dropping the link for %.1f s at vehicle time %.1f", refuse_s,
                    self.model.t)
        if conn is not None:
            fr.hang_up(conn, reset=True)

    def _on_frame(self, item: Any) -> None:
        if isinstance(item, Exception):
            self.counters["frames_rejected"] += 1
            self._push(fr.Error(code="bad_frame", message=str(item), t=self.model.t))
            return
        if isinstance(item, fr.SegmentFrame):
            self._on_segment(item)
        elif isinstance(item, fr.DataAck):
            if item.boot is None or item.boot == self.boot:
                self._ack(item.lseq)
        elif isinstance(item, fr.Hello):
            if item.protocol != fr.PROTOCOL_VERSION:
                self._push(fr.Error(code="protocol", message=f"protocol {item.protocol} "
                                    f"not supported", t=self.model.t))
            self._acks = item.lseq is not None
            if item.lseq is not None and item.boot == self.boot:
                self._ack(item.lseq)
            if not self._acks:
                self._inflight.clear()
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
        bad = (("stale", f"stale: valid until {seg.valid_until:.2f} s, vehicle time {t:.2f}")
               if seg.valid_until < t
               else fr.segment_problem(seg.start, seg.end, self.area.segment_inside))
        if bad:
            self.counters["segment_rejected"] += 1
            self._push(fr.Error(code="segment_rejected", message=bad[1], seq=seg.seq, t=t))
            return
        self._last_accepted = seg.seq
        self._queue.append(seg)
        self.counters["segment_accepted"] += 1
        self._push(fr.SegmentAck(seq=seg.seq, t=t))
        self._lock.notify_all()

    # -- the clock ------------------------------------------------------------------------
    def run_physics(self) -> None:
        started = False
        wall0 = time.monotonic()
        t0 = self.model.physics_t     # (the vehicle's clock may jump: sim/model.py)
        while not self._closing.is_set():
            with self._lock:
                if self.factor is None:
                    ready = self._lockstep_ready()
                    self._measure_clock(ready)
                    if not ready:
                        self._report_silence()
                        self._lock.wait(0.05)
                        continue
                else:
                    if self._active is None and not self._queue and not started:
                        # the mission has not begun: the vehicle waits at its start (the
                        # clock starts with the first segment)
                        self._lock.wait(0.05)
                        wall0, t0 = time.monotonic(), self.model.physics_t
                        continue
                    started = True
                    self._realtime_supervise()
                self._advance()
                if self._link_drops and self.model.physics_t >= self._link_drops[0][0]:
                    self._drop_link(self._link_drops.pop(0)[1])
            if self.factor is not None:
                delay = wall0 + (self.model.physics_t - t0) / self.factor - time.monotonic()
                if delay > 0:
                    self._closing.wait(delay)

    def _silent(self) -> bool:
        return self._conn is None or time.monotonic() - self._last_rx > fr.LINK_TIMEOUT_S

    def _lockstep_ready(self) -> bool:
        """Lockstep: advance only with a segment to drive, a gateway that is heard and a
        drained link (written and, with a gateway that acknowledges, acknowledged)."""
        if self._silent() or len(self._unsent) > LOCKSTEP_UNSENT_HIGH:
            return False
        if self._acks is not False and self.retained > LOCKSTEP_UNACKED_HIGH:
            return False
        if self._active is None and self._queue:
            self._start_next()
        return self._active is not None

    def _report_silence(self) -> None:
        """Lockstep: the clock stops while the gateway is silent; say so once (a `hold`
        frame, delivered when the link is back)."""
        if (self._silence_reported or not self.counters["connects"] or not self._silent()
                or self._closing.is_set()):
            return
        self._silence_reported = True
        self.counters["holds"] += 1
        self._push(fr.Hold(t=self.model.t, phase="hold",
                           reason="gateway silent: lockstep clock stopped"))

    def _start_next(self) -> None:
        seg = self._active = self._queue.popleft()
        self.model.set_segment(np.asarray(seg.start), np.asarray(seg.end), seg.speed, seg.depth)
        self._measure_segment_start()
        self._hold_phase = None

    def _realtime_supervise(self) -> None:
        silent = self._silent()
        if self._active is None and self._queue and not silent:
            self._start_next()
        if self._active is None:
            # nothing to drive (no segment, or the gateway is silent): hold, then loiter.
            # An active segment is finished first: it was checked to stay in the area.
            if self._hold_phase is None:
                self._hold_phase = "hold"
                self._hold_started_t = self.model.t
                self.model.hold()
                self.counters["holds"] += 1
                self._push(fr.Hold(t=self.model.t, phase="hold",
                                   reason="gateway silent" if silent else "no segment"))
            elif (self._hold_phase == "hold"
                  and self.model.t - self._hold_started_t > fr.HOLD_TIME_S):
                self._hold_phase = "loiter"
                self.counters["loiters"] += 1
                self.model.loiter(fr.LOITER_RADIUS_M)
                self._push(fr.Hold(t=self.model.t, phase="loiter", reason="hold time over"))

    def _advance(self) -> None:
        """One DVL period: physics, nav, ping, and arrival (caller holds the lock)."""
        events = self.model.step(self.dt)
        for kind, fields in self.model.outputs():
            if kind == "nav":
                self._push(fr.NavFrame(**fields))
            else:
                self.counters["dvl_pings"] += 1
                self._push(fr.DvlFrame(**fields))
        nav = self.model.nav()
        if "reached" in events and self._active is not None:
            seg, self._active = self._active, None
            self._measure_segment_end(bool(seg.final))
            self._push(fr.SegmentReached(seq=seg.seq, t=self.model.t, north=nav["north"],
                                         east=nav["east"]))
            if self.factor is not None and self._queue:
                self._start_next()

