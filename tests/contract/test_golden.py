"""Golden vectors: every message and frame decodes with plain msgpack and with our code,
and our encoder still produces exactly the committed bytes."""

from __future__ import annotations

import struct

import msgpack
import numpy as np
import pytest

from proto import frames as fr
from proto import messages as m
from proto.golden import GOLDEN_DIR, examples
from proto.schema import ProtoError

EX = examples()
BUS = {
    "bus.nav": m.Nav, "bus.history_request": m.HistoryRequest, "bus.history": m.History,
    "bus.dvl": m.Dvl, "bus.soundings": m.Soundings, "bus.sample": m.Sample,
    "bus.watermark": m.Watermark, "bus.predict_request": m.PredictRequest,
    "bus.predict_reply": m.PredictReply, "bus.snapshot_request": m.SnapshotRequest,
    "bus.snapshot": m.Snapshot, "bus.grid": m.Grid, "bus.isobath": m.Isobath,
    "bus.segment": m.Segment, "bus.epoch": m.Epoch, "bus.bound": m.Bound,
    "bus.vehicle_event": m.VehicleEvent, "bus.heartbeat": m.Heartbeat,
    "bus.log_recent_request": m.LogRecentRequest, "bus.log_recent": m.LogRecent,
    "bus.records_request": m.RecordsRequest, "bus.records": m.Records,
    "bus.bound_condition": m.Bound, "bus.map_model": m.MapModel,
    "bus.bound_announced": m.Bound, "bus.epoch_fallback": m.Epoch,
    "bus.snapshot_models": m.Snapshot, "bus.dvl_single_beam": m.Dvl,
}


def _file(name: str) -> bytes:
    return (GOLDEN_DIR / f"{name}.msgpack").read_bytes()


def test_every_example_has_a_vector_and_every_message_an_example():
    assert {p.stem for p in GOLDEN_DIR.glob("*.msgpack")} == set(EX)
    assert set(BUS) == {k for k in EX if k.startswith("bus.")}
    assert {f"frame.{t}" for t in fr.FRAME_TYPES} == {k for k in EX if k.startswith("frame.")}


@pytest.mark.parametrize("name", sorted(EX))
def test_encoder_reproduces_the_committed_bytes(name):
    msg = EX[name]
    data = fr.encode_frame(msg) if name.startswith("frame.") else msg.encode()
    assert data == _file(name)


@pytest.mark.parametrize("name", sorted(BUS))
def test_bus_vectors_decode_with_plain_msgpack(name):
    obj = msgpack.unpackb(_file(name), raw=False)
    assert isinstance(obj, dict) and obj["v"] == 1
    cls = BUS[name]
    for f in cls.FIELDS:
        if f.required:
            assert f.name in obj, f"{name} lacks {f.name}"
        if f.kind == "array" and f.name in obj:
            a = obj[f.name]
            arr = np.frombuffer(a["data"], dtype=a["dtype"]).reshape(a["shape"])
            ours = getattr(cls.decode(_file(name)), f.name)
            np.testing.assert_array_equal(arr, ours)


@pytest.mark.parametrize("name", sorted(k for k in EX if k.startswith("frame.")))
def test_frame_vectors_decode_with_plain_msgpack_and_ours(name):
    data = _file(name)
    (n,) = struct.unpack(">I", data[:4])
    assert n == len(data) - 4
    obj = msgpack.unpackb(data[4:], raw=False)
    assert obj["type"] == name.split(".", 1)[1]
    frames = fr.FrameDecoder().feed(data)
    assert len(frames) == 1 and type(frames[0]) is type(EX[name])


def test_hand_built_message_with_plain_msgpack_is_accepted():
    pts = np.array([[1.0, 2.0], [3.0, 4.0]])
    payload = msgpack.packb({
        "v": 1, "t": 5.0, "ping": 9,
        "points": {"dtype": "<f8", "shape": [2, 2], "data": pts.tobytes()},
        "depths": {"dtype": "<f8", "shape": [2], "data": np.array([10.0, 11.0]).tobytes()},
        "beams": {"dtype": "|u1", "shape": [2], "data": bytes([0, 3])},
        "extra_field_from_a_newer_minor": "ignored",
    }, use_bin_type=True)
    s = m.Soundings.decode(payload)
    np.testing.assert_array_equal(s.points, pts)
    assert list(s.beams) == [0, 3]


@pytest.mark.parametrize("payload, needle", [
    (b"\xc1", "not valid msgpack"),
    (msgpack.packb([1, 2]), "not a map"),
    (msgpack.packb({"t": 1.0}), "schema version"),
    (msgpack.packb({"v": 99, "t": 1.0}), "version 99 not supported"),
    (msgpack.packb({"v": 1, "t": "x", "seq": 1, "north": 0, "east": 0, "depth": 1}), "sample.t"),
    (msgpack.packb({"v": 1, "t": float("nan"), "seq": 1, "north": 0, "east": 0, "depth": 1}),
     "finite"),
    (msgpack.packb({"v": 1, "t": 1.0, "seq": 0, "north": 0, "east": 0, "depth": 1}), "minimum"),
    (msgpack.packb({"v": 1, "t": 1.0, "north": 0, "east": 0, "depth": 1}), "'seq'"),
])
def test_malformed_messages_are_rejected_with_a_clear_error(payload, needle):
    with pytest.raises(ProtoError, match=needle):
        m.Sample.decode(payload)


def test_array_shape_and_size_are_checked():
    bad = msgpack.packb({"v": 1, "points": {"dtype": "<f8", "shape": [2, 2], "data": b"\0" * 8}},
                        use_bin_type=True)
    with pytest.raises(ProtoError, match="do not fit"):
        m.PredictRequest.decode(bad)
    wrong_cols = msgpack.packb({"v": 1, "points": {"dtype": "<f8", "shape": [1, 3],
                                                   "data": b"\0" * 24}}, use_bin_type=True)
    with pytest.raises(ProtoError, match=r"\(n, 2\)"):
        m.PredictRequest.decode(wrong_cols)
    odd = msgpack.packb({"v": 1, "points": {"dtype": "object", "shape": [1, 2], "data": b""}},
                        use_bin_type=True)
    with pytest.raises(ProtoError, match="dtype"):
        m.PredictRequest.decode(odd)


def test_log_recent_vectors_read_with_plain_msgpack():
    req = msgpack.unpackb(_file("bus.log_recent_request"), raw=False)
    assert req == {"v": 1, "keys": ["auv/690/nav", "auv/690/dvl"], "since": 12.0,
                   "last": ["auv/690/soundings"]}
    rep = msgpack.unpackb(_file("bus.log_recent"), raw=False)
    assert set(rep) == {"v", "items", "last", "complete"} and rep["complete"] is True
    assert [k for k, _ in rep["items"]] == ["auv/690/nav", "auv/690/dvl"]
    assert m.Nav.decode(rep["items"][0][1]).t == 12.3
    assert m.Soundings.decode(rep["last"]["auv/690/soundings"]).ping == 123
    ours = m.LogRecent.decode(_file("bus.log_recent"))
    assert ours.items == [(k, p) for k, p in rep["items"]] and ours.last == rep["last"]


def test_records_vectors_read_with_plain_msgpack():
    assert msgpack.unpackb(_file("bus.records_request"), raw=False) == {"v": 1}
    rep = msgpack.unpackb(_file("bus.records"), raw=False)
    assert set(rep) == {"v", "epochs", "bounds", "segments"}
    assert [m.Epoch.decode(p).step for p in rep["epochs"]] == [6]
    assert [m.Bound.decode(p).step for p in rep["bounds"]] == [6]
    assert [m.Segment.decode(p).seq for p in rep["segments"]] == [7]
    ours = m.Records.decode(_file("bus.records"))
    assert (ours.epochs, ours.bounds, ours.segments) == (rep["epochs"], rep["bounds"],
                                                         rep["segments"])


@pytest.mark.parametrize("raw, want", [
    # what the untyped client of services/logger/node.py sent (every key, since -inf)
    ({"v": 1, "keys": ["auv/690/nav"], "since": float("-inf"), "last": []},
     (["auv/690/nav"], float("-inf"), [])),
    ({"v": 1, "since": None}, ((), float("-inf"), ())),
    ({"v": 1, "since": 3}, ((), 3.0, ())),
    ({"v": 1, "last": ["auv/690/soundings"], "x": 1}, ((), float("-inf"),
                                                       ["auv/690/soundings"])),
])
def test_log_recent_request_reads_what_older_clients_send(raw, want):
    r = m.LogRecentRequest.decode(msgpack.packb(raw))
    assert (r.keys, r.since, r.last) == want


@pytest.mark.parametrize("cls, raw, needle", [
    (m.LogRecentRequest, {"keys": []}, "schema version"),
    (m.LogRecentRequest, {"v": 1, "since": float("nan")}, r"log_recent_request\.since"),
    (m.LogRecentRequest, {"v": 1, "since": "x"}, r"log_recent_request\.since"),
    (m.LogRecentRequest, {"v": 1, "keys": "auv/690/nav"}, r"log_recent_request\.keys"),
    (m.LogRecentRequest, {"v": 1, "last": [1, 2]}, r"log_recent_request\.last\[0\]"),
    (m.LogRecent, {"v": 1, "items": [["k", "text"]], "last": {}, "complete": True},
     r"log_recent\.items\[0\]"),
    (m.LogRecent, {"v": 1, "items": [["k"]], "last": {}, "complete": True},
     r"log_recent\.items\[0\]: expected a \[key, payload\] pair"),
    (m.LogRecent, {"v": 1, "items": [], "last": {"k": 1}, "complete": True},
     r"log_recent\.last\['k'\]"),
    (m.LogRecent, {"v": 1, "items": [], "last": [], "complete": True}, r"log_recent\.last"),
    (m.LogRecent, {"v": 1, "items": [], "last": {}}, "'complete'"),
    (m.RecordsRequest, {"x": 1}, "schema version"),
    (m.RecordsRequest, {"v": 9}, "version 9 not supported"),
    (m.Records, {"v": 1, "epochs": [], "bounds": []}, "'segments'"),
    (m.Records, {"v": 1, "epochs": [1], "bounds": [], "segments": []}, r"records\.epochs\[0\]"),
    (m.Records, {"v": 1, "epochs": b"", "bounds": [], "segments": []}, r"records\.epochs"),
])
def test_query_messages_reject_with_field_named_errors(cls, raw, needle):
    with pytest.raises(ProtoError, match=needle):
        cls.decode(msgpack.packb(raw, use_bin_type=True))
