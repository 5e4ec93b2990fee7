"""The vehicle link's frames (DESIGN §3.4; the protocol is written down in `proto/LINK.md`).

A frame on the wire is a 4-byte big-endian length followed by one msgpack map with a
`type` key. `nav`, `dvl` and `segment` frames carry exactly the fields of the bus messages
of the same name (`proto.messages`), plus `type`.
"""

from __future__ import annotations

import struct
from typing import Any

from proto import messages as m
from proto.schema import Field, Message, ProtoError, message, unpack

PROTOCOL_VERSION = 1
MAX_FRAME = 16 * 1024          # bytes of msgpack body; larger frames are rejected
HEARTBEAT_PERIOD_S = 0.5       # each side sends a heartbeat at least this often
LINK_TIMEOUT_S = 3.0           # silence after which a side declares the link down
HOLD_TIME_S = 60.0             # vehicle: keep the last heading this long, then loiter
LOITER_RADIUS_M = 20.0
HEADER = struct.Struct(">I")

_f = Field


@message
class Hello(Message):
    """First frame each side sends. `last_seq`: (vehicle) the last segment seq it accepted,
    (gateway) the last seq it has acknowledged; `clock`: the vehicle's clock mode."""

    NAME = "hello"
    FRAME_TYPE = "hello"
    FIELDS = (
        _f("role", "str", choices=("vehicle", "gateway")), _f("vehicle", "str"),
        _f("protocol", "int", lo=1), _f("last_seq", "int", lo=0),
        _f("clock", "str", required=False, default="realtime"),
        _f("t", "float", required=False),
    )


@message
class HeartbeatFrame(Message):
    NAME = "heartbeat"
    FRAME_TYPE = "heartbeat"
    FIELDS = (_f("count", "int", lo=0), _f("t", "float", required=False))


@message
class NavFrame(m.Nav):
    NAME = "nav"
    FRAME_TYPE = "nav"
    FIELDS = m.Nav.FIELDS


@message
class DvlFrame(m.Dvl):
    NAME = "dvl"
    FRAME_TYPE = "dvl"
    FIELDS = m.Dvl.FIELDS


@message
class SegmentFrame(m.Segment):
    NAME = "segment"
    FRAME_TYPE = "segment"
    FIELDS = m.Segment.FIELDS


@message
class SegmentAck(Message):
    """Vehicle → gateway: segment `seq` accepted (queued or started)."""

    NAME = "segment_ack"
    FRAME_TYPE = "segment_ack"
    FIELDS = (_f("seq", "int", lo=1), _f("t", "float"))


@message
class SegmentReached(Message):
    """Vehicle → gateway: the end of segment `seq` was reached at vehicle time t."""

    NAME = "segment_reached"
    FRAME_TYPE = "segment_reached"
    FIELDS = (_f("seq", "int", lo=1), _f("t", "float"), _f("north", "float"),
              _f("east", "float"))


@message
class Hold(Message):
    """Vehicle → gateway: the vehicle is holding (`phase` "hold": keeping its last heading)
    or loitering (`phase` "loiter": circling at LOITER_RADIUS_M)."""

    NAME = "hold"
    FRAME_TYPE = "hold"
    FIELDS = (_f("t", "float"), _f("phase", "str", choices=("hold", "loiter")),
              _f("reason", "str"))


@message
class Error(Message):
    """Either direction: something was refused. `seq` names the segment for a rejection."""

    NAME = "error"
    FRAME_TYPE = "error"
    FIELDS = (_f("code", "str"), _f("message", "str"), _f("seq", "int", required=False),
              _f("t", "float", required=False))


FRAME_TYPES: dict[str, type[Message]] = {
    c.FRAME_TYPE: c for c in (Hello, HeartbeatFrame, NavFrame, DvlFrame, SegmentFrame,
                             SegmentAck, SegmentReached, Hold, Error)  # type: ignore[misc]
}


def encode_frame(msg: Message) -> bytes:
    """Length-prefix one frame."""
    body = msg.encode()
    if len(body) > MAX_FRAME:
        raise ProtoError(f"{msg.NAME}: frame of {len(body)} bytes exceeds {MAX_FRAME}")
    return HEADER.pack(len(body)) + body


def decode_frame_body(body: bytes) -> Message:
    """Decode one frame body (without the length prefix) into its typed frame."""
    obj: Any = unpack(body, "frame")
    if not isinstance(obj, dict):
        raise ProtoError("frame: body is not a map")
    kind = obj.get("type")
    cls = FRAME_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ProtoError(f"frame: unknown type {kind!r} (expected one of {sorted(FRAME_TYPES)})")
    return cls.from_map(obj)


class FrameDecoder:
    """Incremental parser: feed bytes in any fragmentation, get frames and errors out.

    A bad length (0 or above MAX_FRAME) or an undecodable body is reported as an error;
    after a bad length the parser resynchronises by skipping one byte at a time until a
    plausible header followed by a decodable frame is found. Memory is bounded by
    MAX_FRAME + the header.
    """

    def __init__(self, max_frame: int = MAX_FRAME) -> None:
        self.max_frame = max_frame
        self._buf = bytearray()
        self.frames = 0
        self.errors = 0
        self._resyncing = False

    def feed(self, data: bytes) -> list[Message | ProtoError]:
        """Parse what is complete; return frames and errors in stream order."""
        self._buf += data
        out: list[Message | ProtoError] = []
        buf = self._buf
        while len(buf) >= 4:
            (n,) = HEADER.unpack_from(buf, 0)
            plausible = 0 < n <= self.max_frame and (len(buf) < 5 or buf[4] in _MAP_MARKERS)
            if not plausible:
                self._bad(out, ProtoError(f"frame: bad header (length {n}, max {self.max_frame})"))
                del buf[:1]
                continue
            if len(buf) < 4 + n:
                break
            try:
                frame = decode_frame_body(bytes(buf[4:4 + n]))
            except ProtoError as e:
                self._bad(out, e)
                del buf[:1]
                continue
            self._resyncing = False
            self.frames += 1
            out.append(frame)
            del buf[:4 + n]
        return out

    def _bad(self, out: list[Message | ProtoError], err: ProtoError) -> None:
        # one error per run of garbage; the parser then resynchronises byte by byte
        if not self._resyncing:
            self.errors += 1
            out.append(err)
            self._resyncing = True

    @property
    def buffered(self) -> int:
        return len(self._buf)


# first byte of a msgpack map: fixmap, map16, map32
_MAP_MARKERS = frozenset(range(0x80, 0x90)) | {0xDE, 0xDF}
