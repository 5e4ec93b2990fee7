"""Every bus message of docs/design.md §3.2 (the records' fields: §3.3), defined once.

Units: metres, seconds (vehicle time `t`), radians, m/s; positions are (north, east) in the
mission's NED frame, depth is positive down; arrays travel as §3.1 array maps (`proto.arrays`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from proto.arrays import ArrayError, decode_array, encode_array
from proto.schema import Field, Message, ProtoError

_f = Field

# Plausibility bounds (validation only: docs/design.md §3.1)
#: vehicle time `t` (s): from the vehicle's zero to ~317 years (a UNIX-time clock fits)
MAX_TIME = 1e10
#: |north|, |east| (m) in the mission's local NED frame (the Earth's size, ~1e7 m)
MAX_COORD = 1e7
#: |heading| (rad): within two turns, whatever the wrapping convention ([0, 2π), [-π, π])
MAX_HEADING = 4 * np.pi
#: |azimuth| (deg) of a DVL beam
MAX_AZIMUTH_DEG = 360.0
#: soundings in one batch (one DVL ping: at most one per beam, beam ids are |u1)
MAX_BEAMS = 256
_T = dict(lo=0.0, hi=MAX_TIME)
_XY = dict(lo=-MAX_COORD, hi=MAX_COORD)
_H = dict(lo=-MAX_HEADING, hi=MAX_HEADING)


class Nav(Message):
    """auv/V/nav — the vehicle's navigation solution (from the gateway)."""

    NAME = "nav"
    FIELDS = (
        _f("t", "float", **_T), _f("north", "float", **_XY), _f("east", "float", **_XY),
        _f("depth", "float", lo=-10.0, hi=11000.0), _f("heading", "float", **_H),
        _f("pitch", "float", lo=-np.pi, hi=np.pi), _f("roll", "float", lo=-np.pi, hi=np.pi),
        _f("speed", "float", lo=-20.0, hi=20.0),
    )


class Dvl(Message):
    """auv/V/dvl — DVL ping number `ping`: `ranges` (nb,) slant ranges (m, NaN where invalid),
    `valid` (nb,) 0/1, the beams' tilt from the vertical axis `janus_deg` and their azimuths
    from the bow, clockwise, `azimuths_deg` (nb,): nb = 4 for a 4-beam DVL, 1 for a
    single-beam sounder (its axis tilted `janus_deg` towards its azimuth; 0: straight down),
    1 ≤ nb ≤ MAX_BEAMS."""

    NAME = "dvl"
    FIELDS = (
        _f("t", "float", **_T), _f("ping", "int", lo=0),
        _f("ranges", "array", ndim=1, dtype="<f8", allow_nan=True),
        _f("valid", "array", ndim=1, dtype="|u1"),
        _f("janus_deg", "float", lo=0.0, hi=89.0),
        _f("azimuths_deg", "floats", lo=-MAX_AZIMUTH_DEG, hi=MAX_AZIMUTH_DEG),
    )

    def validate(self) -> None:
        n = (self.ranges.shape[0], self.valid.shape[0], len(self.azimuths_deg))
        if len(set(n)) != 1 or not 1 <= n[0] <= MAX_BEAMS:
            raise ProtoError(f"dvl: ranges, valid and azimuths_deg must have the same length "
                             f"(1 to {MAX_BEAMS} beams), got {n}")


class Soundings(Message):
    """auv/V/soundings — the lake-bed points of DVL ping `ping` (-1: reserved for an empty
    batch that only advances the clock): points (n, 2), depths (n,), beams (n,) index 0..3."""

    NAME = "soundings"
    FIELDS = (
        _f("t", "float", **_T), _f("ping", "int", lo=-1),
        _f("points", "array", ndim=2, cols=2, dtype="<f8", **_XY),
        _f("depths", "array", ndim=1, dtype="<f8"),
        _f("beams", "array", ndim=1, dtype="|u1"),
    )

    def validate(self) -> None:
        n = self.points.shape[0]
        if self.depths.shape[0] != n or self.beams.shape[0] != n:
            raise ProtoError(f"soundings: points, depths and beams lengths differ "
                             f"({n}, {self.depths.shape[0]}, {self.beams.shape[0]})")
        if n > MAX_BEAMS:
            raise ProtoError(f"soundings: {n} soundings from one ping; a ping has at most "
                             f"{MAX_BEAMS} beams")


class HistoryRequest(Message):
    """Query payload of auv/V/soundings/history: batches with vehicle time t > `after`."""

    NAME = "history_request"
    FIELDS = (_f("after", "float", allow_nan=False),)


class History(Message):
    """Reply of auv/V/soundings/history: the Soundings payloads, in order; `complete`: the
    ring still held everything after `after`."""

    NAME = "history"
    FIELDS = (_f("batches", "blobs"), _f("complete", "bool"))


class LogRecentRequest(Message):
    """Query of auv/V/log/recent: the payloads on `keys` with t >= `since` (s; -inf: all the
    logger holds) and the latest on each of `last`. Every field is optional: an empty query
    payload is this message with its defaults (it asks for nothing)."""

    NAME = "log_recent_request"
    FIELDS = (
        _f("keys", "strs", required=False, default=()),
        _f("since", "float", required=False, default=-math.inf, allow_inf=True),
        _f("last", "strs", required=False, default=()),
    )


class LogRecent(Message):
    """Reply of auv/V/log/recent: `items` (key, payload) in recording order, `last` key → the
    latest payload, `complete` False when the logger forgot part of what was asked (older than
    its ring) or cannot hold a key. Payloads are raw messages, validated before they were kept."""

    NAME = "log_recent"
    FIELDS = (_f("items", "keyed_blobs"), _f("last", "blob_map"), _f("complete", "bool"))


class RecordsRequest(Message):
    """Query of auv/V/plan/records, no parameters yet (an empty query payload is this)."""

    NAME = "records_request"
    FIELDS = ()


class Records(Message):
    """Reply of auv/V/plan/records: the payloads the planner published so far, `epochs` (by
    segment seq), `bounds` (by step) and `segments` (by seq)."""

    NAME = "records"
    FIELDS = (_f("epochs", "blobs"), _f("bounds", "blobs"), _f("segments", "blobs"))


class Sample(Message):
    """auv/V/map/samples — one retained sample, in order, gap-free `seq` from 1."""

    NAME = "sample"
    FIELDS = (
        _f("seq", "int", lo=1), _f("t", "float", **_T), _f("north", "float", **_XY),
        _f("east", "float", **_XY), _f("depth", "float", lo=0.0, hi=11000.0),
    )


class Watermark(Message):
    """auv/V/map/watermark — latest vehicle time fully ingested, last seq, soundings so far."""

    NAME = "watermark"
    FIELDS = (_f("t", "float", **_T), _f("seq", "int", lo=0),
              _f("soundings", "int", required=False, default=0, lo=0))


class PredictRequest(Message):
    """Query payload of auv/V/map/predict: points (n, 2) north/east."""

    NAME = "predict_request"
    FIELDS = (_f("points", "array", ndim=2, cols=2, dtype="<f8", **_XY),)


class PredictReply(Message):
    """Reply of auv/V/map/predict: mean, std (n,) of the depth, based on samples to `seq`."""

    NAME = "predict_reply"
    FIELDS = (_f("mean", "array", ndim=1, dtype="<f8"), _f("std", "array", ndim=1, dtype="<f8"),
              _f("seq", "int", lo=0))


class SnapshotRequest(Message):
    """Query payload of auv/V/map/snapshot (optional): samples with seq > `after` only."""

    NAME = "snapshot_request"
    FIELDS = (_f("after", "int", required=False, default=0, lo=0),)


class Snapshot(Message):
    """Reply of auv/V/map/snapshot: the retained samples, points (k, 2), depths, vehicle
    times and seqs (k,); `seq` is the last seq held."""

    NAME = "snapshot"
    FIELDS = (
        _f("points", "array", ndim=2, cols=2, dtype="<f8"),
        _f("depths", "array", ndim=1, dtype="<f8"),
        _f("seq", "int", lo=0),
        _f("times", "array", ndim=1, dtype="<f8", required=False),
        _f("seqs", "array", ndim=1, dtype="<i8", required=False),
        _f("models", "blobs", required=False),
    )


class MapModel(Message):
    """auv/V/map/model — the map's model fitted ([gp] adapt "ml", `domain.model_fit`) on the
    samples of seq 1..`valid_from_seq`: the GP's hyper-parameters (m) and the prior mean
    mean_b0 + mean_b1 p(x) (p the [prior] line's profile); a planner uses it for data that
    reaches that seq. `t`: the vehicle time of the batch that completed those samples."""

    NAME = "map_model"
    FIELDS = (
        _f("valid_from_seq", "int", lo=1), _f("t", "float", **_T),
        _f("sigma_f", "float", lo=1e-6), _f("length_scale", "float", lo=1e-6),
        _f("sigma_n", "float", lo=1e-6), _f("local_radius", "float", lo=0.0),
        _f("mean_b0", "float"), _f("mean_b1", "float"), _f("log_likelihood", "float"),
        _f("n_fit", "int", lo=1),
    )


class Grid(Message):
    """auv/V/map/grid — posterior mean, std (len(north), len(east)); NaN outside the area."""

    NAME = "grid"
    FIELDS = (
        _f("t", "float"), _f("seq", "int", lo=0),
        _f("north", "array", ndim=1, dtype="<f8"), _f("east", "array", ndim=1, dtype="<f8"),
        _f("mean", "array", ndim=2, dtype="<f8", allow_nan=True),
        _f("std", "array", ndim=2, dtype="<f8", allow_nan=True),
    )


class Isobath(Message):
    """auv/V/map/isobath — the estimated isobath as polylines (a list of (m, 2) arrays)."""

    NAME = "isobath"
    FIELDS = (_f("t", "float"), _f("seq", "int", lo=0), _f("level", "float"),
              _f("lines", "any"))

    def validate(self) -> None:
        if not isinstance(self.lines, list):
            raise ProtoError("isobath.lines: expected a list of arrays")
        try:
            self.lines = [
                line if isinstance(line, np.ndarray) else decode_array(line, name="line", ndim=2)
                for line in self.lines
            ]
        except ArrayError as e:
            raise ProtoError(str(e)) from None

    def to_map(self) -> dict[str, Any]:
        m = Message.to_map(self)
        m["lines"] = [encode_array(line, "<f8") for line in self.lines]
        return m


class Segment(Message):
    """auv/V/plan/segment and the TCP `segment` frame: the line s_k → s_k+1 of step `step`
    (docs/design.md §3.3)."""

    NAME = "segment"
    FIELDS = (
        _f("seq", "int", lo=1), _f("step", "int", lo=0), _f("t", "float", **_T),
        _f("start", "floats", length=2, **_XY), _f("end", "floats", length=2, **_XY),
        _f("heading", "float", **_H), _f("speed", "float", lo=0.05, hi=10.0),
        _f("depth", "float", lo=0.0, hi=500.0), _f("valid_until", "float", hi=MAX_TIME),
        _f("final", "bool", required=False, default=False),
        _f("contingency", "bool", required=False, default=False),
    )


class Epoch(Message):
    """auv/V/plan/epoch — one record per planning step (docs/design.md §3.3): states
    [heading_rad, north, east], the `root`, (n, 3) `path` and (m, 3) `terminal`; the fallback
    statement's terms `fallback_*` (optional, docs/guarantee.md §6)."""

    NAME = "epoch"
    FIELDS = (
        _f("step", "int", lo=0), _f("t", "float", **_T),
        _f("root", "floats", length=3, **_XY),
        _f("planner", "str"), _f("horizon", "int", lo=0), _f("chosen_value", "float"),
        _f("remainder_value", "float", required=False),
        _f("lawnmower_value", "float"), _f("iterations", "int", lo=0),
        _f("plan_time_s", "float", lo=0.0),
        _f("path", "array", ndim=2, cols=3, dtype="<f8", **_XY),
        _f("segment", "int", lo=1),
        _f("terminal", "array", ndim=2, cols=3, dtype="<f8", required=False, **_XY),
        _f("mission_steps", "int", required=False, default=0, lo=0),
        _f("model_seq", "int", required=False, lo=0),
        _f("fallback_expected", "float", required=False),
        _f("fallback_sd", "float", required=False, lo=0.0),
        _f("fallback_bound", "float", required=False),
    )


class Bound(Message):
    """auv/V/plan/bound — per executed step k (docs/design.md §3.3). Of the per-step
    condition (optional, docs/guarantee.md), `remainder_next` is absent when epoch k+1 has no
    remainder_value, and `condition_margin` with it. `announced_bound` / `announced_sd`: the
    bound announced after step k (optional, docs/guarantee.md §6)."""

    NAME = "bound"
    FIELDS = (
        _f("step", "int", lo=0), _f("t", "float", **_T), _f("realized_reward", "float"),
        _f("cumulative_reward", "float"), _f("bound_to_go", "float"),
        _f("certified_bound", "float"),
        _f("chosen_value", "float", required=False),
        _f("remainder_next", "float", required=False),
        _f("condition_margin", "float", required=False),
        _f("announced_bound", "float", required=False),
        _f("announced_sd", "float", required=False, lo=0.0),
    )


EVENT_KINDS = (
    "link_up", "link_down", "segment_sent", "segment_accepted", "segment_reached",
    "segment_rejected", "hold", "loiter", "contingency", "mission_complete", "error",
    "clock", "degraded",    # a stamp dropped or a clock re-synced; a service degraded (§6)
)


class VehicleEvent(Message):
    """auv/V/vehicle/event — what the vehicle did with our segments, and link state."""

    NAME = "vehicle_event"
    FIELDS = (
        _f("t", "float", **_T), _f("kind", "str", choices=EVENT_KINDS),
        _f("seq", "int", required=False, lo=0), _f("step", "int", required=False, lo=0),
        _f("north", "float", required=False, **_XY), _f("east", "float", required=False, **_XY),
        _f("detail", "str", required=False, default=""),
    )


class Heartbeat(Message):
    """auv/V/health/<service>/heartbeat — from the work loop: `wall` clock (s since epoch),
    `loops` so far, named `counters` (rejections by reason, callback errors, ...)."""

    NAME = "heartbeat"
    FIELDS = (
        _f("service", "str"), _f("pid", "int"), _f("wall", "float"), _f("loops", "int"),
        _f("counters", "map", required=False, default=None),
        _f("t", "float", required=False),
    )
