"""The gateway's MAVLink link (pure, time passed in; docs/mavlink.md): MAVLink bytes from an
ArduSub-class autopilot → the TCP link's frames → `core.session.LinkSession`, which publishes
the same bus messages, keeps the segment book and runs the contingency exactly as for the TCP
link; the segments it sends go to the vehicle as missions through the MAVLink mission protocol
(MISSION_COUNT / MISSION_REQUEST_INT / MISSION_ITEM_INT / MISSION_ACK).

- `Decoder`: bytes → pymavlink messages; CRC errors and garbage are counted and dropped
  (pymavlink's robust parser holds at most one partial frame).
- `VehicleClock`: time_boot_ms (+ SYSTEM_TIME) → vehicle time, continuous across reboots.
- `MavlinkSession`: per-stream order (older or repeated times dropped), Nav from ATTITUDE +
  LOCAL_POSITION_NED (or GLOBAL_POSITION_INT with a mission origin), one Dvl ping from the
  DISTANCE_SENSOR beams of one time, the mission upload (one segment at a time, uploaded once
  the vehicle has reached the previous one; retried on silence; never after `valid_until`),
  HEARTBEAT (liveness: silent 3 s = link down; arming and mode watched).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav
from scipy.spatial.transform import Rotation

from domain.area import Area
from proto import frames as fr
from proto.schema import Message, ProtoError
from services.gateway.core.session import LinkSession, Tally

log = logging.getLogger("isobath.gateway")

#: the gateway's own MAVLink ids: an onboard computer of a ground-control system id
GATEWAY_SYSTEM, GATEWAY_COMPONENT = 255, mav.MAV_COMP_ID_ONBOARD_COMPUTER
#: a mission upload step with no answer for this long (wall s) is sent again
UPLOAD_RETRY_S = 1.0
#: time_boot_ms this far below the last one is a reboot (smaller steps back: out of order)
REBOOT_BACK_S = 1.0
#: MISSION_ITEM_INT x, y in a local frame: metres × 1e4 (MAVLink MISSION_ITEM_INT)
LOCAL_SCALE = 1e4
ITEMS_PER_SEGMENT = 3       # start waypoint, speed, end waypoint
DISTANCE_INVALID = 1        # DISTANCE_SENSOR.signal_quality: 1 = invalid signal
#: until a ping has been seen whole (the next time's first beam ends it), no count is known
BEAMS_UNKNOWN = 1 << 30


class Decoder:
    """pymavlink's MAVLink 2 parser, robust: bad frames come back as counted drops."""

    def __init__(self, tally: Tally) -> None:
        self.tally = tally
        self.mav = mav.MAVLink(None, srcSystem=GATEWAY_SYSTEM, srcComponent=GATEWAY_COMPONENT)
        self.mav.robust_parsing = True

    def feed(self, data: bytes) -> list[Any]:
        try:
            got = self.mav.parse_buffer(data) or []
        except Exception as e:      # pymavlink raises on some malformed frames
            self.tally.reject("mavlink.bad_frame", "bad MAVLink frame", e)
            self.mav.buf, self.mav.buf_index = bytearray(), 0
            return []
        out = []
        for m in got:
            kind = m.get_type()
            if kind == "BAD_DATA":
                kind = "bad_crc" if "CRC" in str(getattr(m, "reason", "")) else "garbage"
                self.tally.reject(f"mavlink.{kind}", "bad MAVLink input", m.reason)
            elif kind.startswith("UNKNOWN_"):   # an id outside the dialect: no CRC check
                self.tally.reject("mavlink.unknown", "unknown MAVLink message", kind)
            else:
                out.append(m)
        return out

    def pack(self, m: Any) -> bytes:
        """One outgoing message's bytes (next sequence number)."""
        data = bytes(m.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return data


@dataclass
class VehicleClock:
    """Vehicle time (s) from time_boot_ms: t = boot_s + offset. A reboot (time_boot_ms jumps
    back) keeps the clock continuous: with SYSTEM_TIME seen, the new offset is the UTC clock's
    (data waits for it); without, the new boot starts at the last time."""

    offset: float = 0.0
    last_boot_ms: int = -1
    last_t: float = 0.0
    anchor0: int | None = None      # UTC - boot (µs) of the first boot
    synced: bool = True             # the offset of this boot is known
    reboots: int = 0

    def time(self, boot_ms: int) -> float | None:
        """The vehicle time of a message stamped boot_ms, or None (unknown: after a reboot,
        until the vehicle's SYSTEM_TIME)."""
        self._rebooted(boot_ms)
        if not self.synced:
            return None
        self.last_boot_ms = max(self.last_boot_ms, boot_ms)
        t = boot_ms / 1000.0 + self.offset
        self.last_t = max(self.last_t, t)
        return t

    def _rebooted(self, boot_ms: int) -> None:
        if self.last_boot_ms >= 0 and boot_ms < self.last_boot_ms - 1000 * REBOOT_BACK_S:
            self.reboots += 1
            self.synced = self.anchor0 is None
            self.offset = self.last_t - boot_ms / 1000.0
            self.last_boot_ms = boot_ms

    def system_time(self, unix_us: int, boot_ms: int) -> None:
        self._rebooted(boot_ms)
        if unix_us <= 0:
            return
        anchor = unix_us - 1000 * boot_ms           # µs, exact
        if self.anchor0 is None:
            self.anchor0 = anchor - round(self.offset * 1e6)
        elif not self.synced:
            self.offset, self.synced = (anchor - self.anchor0) / 1e6, True


def beam_angles(q: Any) -> tuple[float, float]:
    """(tilt from straight down, azimuth from the bow clockwise), degrees, of a beam whose
    DISTANCE_SENSOR quaternion q = [w, x, y, z] rotates the body's forward axis (FRD) onto it
    (MAV_SENSOR_ROTATION_CUSTOM)."""
    w, x, y, z = (float(v) for v in q)
    d = Rotation.from_quat([x, y, z, w]).apply([1.0, 0.0, 0.0])
    return (math.degrees(math.acos(max(-1.0, min(1.0, d[2])))),
            math.degrees(math.atan2(d[1], d[0])))


#: MAV_SENSOR_ORIENTATION of the fixed directions → (tilt, azimuth) degrees
FIXED_BEAMS = {mav.MAV_SENSOR_ROTATION_PITCH_270: (0.0, 0.0)}


@dataclass
class _Upload:
    link_seq: int
    items: list[Any]
    valid_until: float
    sent_at: float = -math.inf
    asked: int = -1                 # the last item the vehicle asked for


@dataclass
class MavlinkSession:
    """`system`: the vehicle's MAVLink system id (others are dropped); `local`: turns
    GLOBAL_POSITION_INT lat, lon into (north, east), None without a mission origin (then
    LOCAL_POSITION_NED is the position). `write(bytes)` sends to the vehicle."""

    vehicle: str
    area: Area
    clock: str
    peer: str
    write: Callable[[bytes], None]
    publish: Callable[[Message], None]
    tally: Tally
    system: int = 1
    local: Callable[[float, float], tuple[float, float]] | None = None
    contingency: dict[str, Any] = field(default_factory=dict)
    vclock: VehicleClock = field(default_factory=VehicleClock)

    def __post_init__(self) -> None:
        self.link = LinkSession(self.vehicle, self.area, self.clock, self.peer,
                                send=self._from_link, publish=self.publish, tally=self.tally,
                                **self.contingency)
        self.decoder = Decoder(self.tally)
        self._last: dict[str, float] = {}           # newest time per stream
        self._att: tuple[float, Any] | None = None
        self._pos: tuple[float, tuple[float, float, float, float]] | None = None
        self._beams: dict[int, Any] = {}
        self._beams_t: float | None = None
        self._nbeams = BEAMS_UNKNOWN    # beams a ping has (learnt: the first ping's)
        self._ping = 0
        self._lseq = 0
        self._queue: list[fr.SegmentFrame] = []
        self._upload: _Upload | None = None
        self._current: int | None = None            # link seq of the mission the vehicle holds
        self._reached: set[int] = set()
        self._hb_tx = -math.inf
        self._mode: tuple[bool, int] | None = None
        self._now = 0.0

    @property
    def counters(self) -> dict[str, int]:
        return {**self.link.counters, "vehicle_reboots": self.vclock.reboots,
                "pings_sent": self._ping}

    @property
    def vehicle_time(self) -> float | None:
        return self.link.vehicle_time

    # -- time ---------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        if now - self._hb_tx >= fr.HEARTBEAT_PERIOD_S:
            self._hb_tx = now
            self._send(mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                mav.MAV_STATE_ACTIVE, 3))
        if self.link.tick(now):         # silent for LINK_TIMEOUT_S: the link is down
            self.link.on_disconnect()
            self._queue.clear()
            if self._upload is not None:
                self._upload.sent_at = -math.inf     # start again when the vehicle is back
        self._drive(now)

    # -- from the vehicle ---------------------------------------------------------------
    def on_bytes(self, data: bytes, now: float) -> None:
        for m in self.decoder.feed(data):
            self.on_message(m, now)

    def on_message(self, m: Any, now: float) -> None:
        kind, self._now = m.get_type(), now
        if m.get_srcSystem() != self.system:
            self.tally.reject("mavlink.wrong_system", f"{kind} from system "
                              f"{m.get_srcSystem()}, expected {self.system}")
            return
        if not self.link.connected:
            self.link.on_connect(now)
        if not self.link.up:            # the vehicle is heard: the link is up
            self.link.on_frame(fr.Hello(role="vehicle", vehicle=self.vehicle, protocol=1,
                                        last_seq=self.link.book.last_acked,
                                        clock=self.clock, t=self.link.vehicle_time), now)
        if kind == "HEARTBEAT":         # liveness (data frames are too)
            self.link.on_frame(fr.HeartbeatFrame(count=0), now)
        handler = _HANDLERS.get(kind)
        if handler is None:
            self.tally.count(f"mavlink.rx_other.{kind}")
            return
        handler(self, m, now)
        self._drive(now)

    def _heartbeat(self, m: Any, now: float) -> None:
        if m.type in (mav.MAV_TYPE_GCS, mav.MAV_TYPE_ONBOARD_CONTROLLER):
            return                      # another controller, not the vehicle
        mode = (bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED), int(m.custom_mode))
        if mode != self._mode:
            self.tally.count("mavlink.mode_changes")
            if self._mode is not None and self._mode[0] and not mode[0]:
                self.link._event("error", detail="vehicle disarmed (HEARTBEAT)")
            log.info("vehicle armed=%s custom_mode=%d", *mode)
            self._mode = mode

    def _fresh(self, stream: str, boot_ms: int) -> float | None:
        """The vehicle time of a message of `stream`, or None when it is not newer than the
        last one of that stream (a duplicate or out of order: counted, dropped)."""
        t = self.vclock.time(int(boot_ms))
        if t is None:
            self.tally.count("mavlink.no_time")
            return None
        if t <= self._last.get(stream, -math.inf):
            self.tally.count(f"mavlink.stale.{stream}")
            return None
        self._last[stream] = t
        return t

    def _system_time(self, m: Any, now: float) -> None:
        self.vclock.system_time(int(m.time_unix_usec), int(m.time_boot_ms))

    def _attitude(self, m: Any, now: float) -> None:
        if (t := self._fresh("attitude", m.time_boot_ms)) is not None:
            self._att = (t, m)
            self._nav()

    def _local_position(self, m: Any, now: float) -> None:
        if self.local is None and (t := self._fresh("position", m.time_boot_ms)) is not None:
            self._pos = (t, (m.x, m.y, m.z, math.hypot(m.vx, m.vy)))
            self._nav()

    def _global_position(self, m: Any, now: float) -> None:
        if self.local is not None and (t := self._fresh("position", m.time_boot_ms)) is not None:
            n, e = self.local(m.lat / 1e7, m.lon / 1e7)
            self._pos = (t, (n, e, -m.relative_alt / 1000.0, math.hypot(m.vx, m.vy) / 100.0))
            self._nav()

    def _nav(self) -> None:
        """Attitude and position of one time → one nav frame (before that time's ping)."""
        if self._att is None or self._pos is None or self._att[0] != self._pos[0]:
            return
        (t, a), (_, (n, e, d, speed)) = self._att, self._pos
        self._att = self._pos = None
        self._data(fr.NavFrame(t=t, north=float(n), east=float(e), depth=float(d),
                               heading=float(a.yaw), pitch=float(a.pitch), roll=float(a.roll),
                               speed=float(speed)))

    def _distance(self, m: Any, now: float) -> None:
        t = self.vclock.time(int(m.time_boot_ms))
        if t is None:
            self.tally.count("mavlink.no_time")
            return
        if self._beams_t is not None and t != self._beams_t:
            self._ping_out()            # a beam of a later time: the earlier ping is whole
        if t <= self._last.get("dvl", -math.inf) or m.id in self._beams:
            self.tally.count("mavlink.stale.dvl")
            return
        self._beams_t = t
        self._beams[int(m.id)] = m
        if len(self._beams) >= self._nbeams:    # as many beams as the fullest ping so far
            self._ping_out()

    def _ping_out(self) -> None:
        t, beams = self._beams_t, [self._beams[i] for i in sorted(self._beams)]
        self._beams, self._beams_t = {}, None
        if t is None or not beams:
            return
        self._nbeams = len(beams) if self._nbeams == BEAMS_UNKNOWN else max(self._nbeams,
                                                                            len(beams))
        self._last["dvl"] = t
        angles = [FIXED_BEAMS.get(b.orientation) or beam_angles(b.quaternion) for b in beams]
        ok = [b.signal_quality != DISTANCE_INVALID
              and b.min_distance <= b.current_distance <= b.max_distance for b in beams]
        ranges = np.array([b.current_distance / 100.0 if v else np.nan
                           for b, v in zip(beams, ok, strict=True)], np.float64)
        self._data(fr.DvlFrame(t=t, ping=self._ping, ranges=ranges,
                               valid=np.array(ok, np.uint8),
                               janus_deg=float(np.mean([a[0] for a in angles])),
                               azimuths_deg=tuple(a[1] for a in angles)))
        self._ping += 1

    def _data(self, frame: Message) -> None:
        """A data frame for the link session, checked as the TCP link checks it."""
        try:
            frame = type(frame).from_map(frame.to_map())
        except ProtoError as e:
            self.tally.reject(f"rejected.{frame.NAME}", f"bad {frame.NAME} from MAVLink", e)
            return
        self._lseq += 1
        frame.lseq = self._lseq                                  # type: ignore[attr-defined]
        self.link.on_frame(frame, self._now)

    # -- the mission protocol -----------------------------------------------------------
    def _from_link(self, frame: Message) -> bool:
        """What the link session sends: a segment is queued for upload (heartbeats, hello
        and data acks have MAVLink counterparts of their own or none)."""
        if isinstance(frame, fr.SegmentFrame) and frame.seq not in (
                [s.seq for s in self._queue] + [self._upload.link_seq if self._upload else 0]):
            self._queue.append(frame)
        return True

    def _drive(self, now: float) -> None:
        """Start the next upload once the vehicle has reached its mission; retry a silent
        one."""
        if not self.link.up:
            return
        up = self._upload
        if up is None and self._queue and self._current in self._reached | {None}:
            seg = self._queue.pop(0)
            up = self._upload = _Upload(seg.seq, self._items(seg), seg.valid_until)
        if up is not None and now - up.sent_at >= UPLOAD_RETRY_S:
            t = self.link.vehicle_time if self.link.vehicle_time is not None else -math.inf
            if up.valid_until < t or up.link_seq not in self.link.book.pending:
                # never upload (or go on uploading) a stale segment; reported once
                self._upload = None
                if up.link_seq in self.link.book.pending:
                    self._refuse(up.link_seq, f"stale: valid until {up.valid_until:.2f} s, "
                                 f"vehicle time {t:.2f} s (not uploaded)", now)
                return
            if up.sent_at > -math.inf:
                self.tally.count("mavlink.upload_retries")
            up.sent_at = now
            self._send(mav.MAVLink_mission_count_message(
                self.system, 1, len(up.items), mav.MAV_MISSION_TYPE_MISSION))

    def _items(self, seg: fr.SegmentFrame) -> list[Any]:
        def wp(i: int, p: Any) -> Any:
            return mav.MAVLink_mission_item_int_message(
                self.system, 1, i, mav.MAV_FRAME_LOCAL_NED, mav.MAV_CMD_NAV_WAYPOINT,
                int(i == 0), 1, 0, 0, 0, math.degrees(seg.heading),
                round(p[0] * LOCAL_SCALE), round(p[1] * LOCAL_SCALE), seg.depth)
        speed = mav.MAVLink_mission_item_int_message(
            self.system, 1, 1, mav.MAV_FRAME_MISSION, mav.MAV_CMD_DO_CHANGE_SPEED, 0, 1,
            1, seg.speed, -1, 0, 0, 0, 0)     # ground speed, m/s
        return [wp(0, seg.start), speed, wp(2, seg.end)]

    def _request(self, m: Any, now: float) -> None:
        up = self._upload
        if up is None or not 0 <= m.seq < len(up.items):
            self.tally.count("mavlink.request_unexpected")
            return
        up.asked, up.sent_at = m.seq, now
        self._send(up.items[m.seq])

    def _ack(self, m: Any, now: float) -> None:
        up = self._upload
        if up is None:
            self.tally.count("mavlink.ack_unexpected")
            return
        self._upload = None
        t = self.link.vehicle_time or 0.0
        if m.type != mav.MAV_MISSION_ACCEPTED:
            self._refuse(up.link_seq, f"MISSION_ACK type {m.type}", now)
            return
        self._current = up.link_seq
        self.link.on_frame(fr.SegmentAck(seq=up.link_seq, t=t, lseq=self._next()), now)
        self._send(mav.MAVLink_command_long_message(
            self.system, 1, mav.MAV_CMD_MISSION_START, 0, 0, ITEMS_PER_SEGMENT - 1,
            0, 0, 0, 0, 0))

    def _item_reached(self, m: Any, now: float) -> None:
        cur = self._current
        if m.seq != ITEMS_PER_SEGMENT - 1 or cur is None or cur in self._reached:
            self.tally.count("mavlink.reached_ignored")
            return
        self._reached.add(cur)
        pos = self.link.position or (0.0, 0.0)
        self.link.on_frame(fr.SegmentReached(seq=cur, t=self.link.vehicle_time or 0.0,
                                             north=pos[0], east=pos[1], lseq=self._next()),
                           now)

    def _refuse(self, link_seq: int, why: str, now: float) -> None:
        self.link.on_frame(fr.Error(code="segment_rejected", message=why, seq=link_seq,
                                    t=self.link.vehicle_time, lseq=self._next()), now)

    def _next(self) -> int:
        self._lseq += 1
        return self._lseq

    def _send(self, m: Any) -> None:
        self.write(self.decoder.pack(m))


_HANDLERS: dict[str, Callable[[MavlinkSession, Any, float], None]] = {
    "HEARTBEAT": MavlinkSession._heartbeat,
    "SYSTEM_TIME": MavlinkSession._system_time,
    "ATTITUDE": MavlinkSession._attitude,
    "LOCAL_POSITION_NED": MavlinkSession._local_position,
    "GLOBAL_POSITION_INT": MavlinkSession._global_position,
    "DISTANCE_SENSOR": MavlinkSession._distance,
    "MISSION_REQUEST_INT": MavlinkSession._request,
    "MISSION_REQUEST": MavlinkSession._request,
    "MISSION_ACK": MavlinkSession._ack,
    "MISSION_ITEM_REACHED": MavlinkSession._item_reached,
    "MISSION_CURRENT": lambda s, m, now: None,
    "COMMAND_ACK": lambda s, m, now: s.tally.count(f"mavlink.command_ack.{m.result}"),
}
