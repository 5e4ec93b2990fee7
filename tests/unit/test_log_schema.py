"""The log's self-description: the JSON Schema of every message (`proto.schema.json_schema`,
checked with the `jsonschema` package against our own decoder), the recorder's schemas and
metadata records (read back with the `mcap` reader), and the report's use of them."""

from __future__ import annotations

import base64
import functools
import json
import math
import tomllib
from contextlib import closing
from pathlib import Path
from typing import Any

import jsonschema
import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from domain import config as mcfg
from isobath.fromlog import recorded_mission, recorded_terrain
from proto import messages as m
from proto.golden import examples
from proto.schema import Message, ProtoError, json_schema
from services.logger.core.recorder import (
    McapRecorder,
    file_sha256,
    message_of,
    mission_metadata,
    read_log,
    read_metadata,
)

REPO = Path(__file__).resolve().parents[2]
EX = examples()


def as_json(x: Any) -> Any:
    """A decoded msgpack value as JSON sees it: a bin is its base64 text (the schemas'
    contract, docs/design.md §3.5)."""
    if isinstance(x, bytes):
        return base64.b64encode(x).decode()
    if isinstance(x, dict):
        return {k: as_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [as_json(v) for v in x]
    return x


@functools.cache
def validator(cls: type[Message]) -> jsonschema.Draft202012Validator:
    s = json_schema(cls)
    jsonschema.Draft202012Validator.check_schema(s)
    return jsonschema.Draft202012Validator(s)


def valid(cls: type[Message], wire: dict[str, Any]) -> bool:
    return validator(cls).is_valid(as_json(wire))


def decodes(cls: type[Message], wire: dict[str, Any]) -> bool:
    try:
        cls.decode(msgpack.packb(wire, use_bin_type=True))
    except ProtoError:
        return False
    return True


@pytest.mark.parametrize("name", sorted(EX))
def test_every_example_validates_against_its_schema(name: str) -> None:
    ex = EX[name]
    wire = msgpack.unpackb(ex.encode(), raw=False)
    assert valid(type(ex), wire), list(validator(type(ex)).iter_errors(as_json(wire)))


@pytest.mark.parametrize("name", sorted(EX))
def test_schema_and_decoder_agree_on_broken_payloads(name: str) -> None:
    """Every field removed (required: both reject; optional: both accept), given a value of
    the wrong type, set to nil; and the version out of range."""
    cls = type(EX[name])
    wire = msgpack.unpackb(EX[name].encode(), raw=False)
    cases = [({**wire, "v": cls.VERSION + 1}, False), ({**wire, "v": "1"}, False)]
    for f in cls.FIELDS:
        if f.name not in wire:
            continue
        rest = {k: v for k, v in wire.items() if k != f.name}
        cases += [(rest, not f.required), ({**wire, f.name: None}, not f.required)]
        if f.kind != "any":
            cases.append(({**wire, f.name: 7 if f.kind == "str" else "seven"}, False))
        if f.kind in ("float", "int"):
            cases.append(({**wire, f.name: True}, False))
        if f.kind in ("float", "int") and f.hi is not None:
            cases.append(({**wire, f.name: f.hi * 2 + 1}, False))
        if f.kind == "array":
            cases += [({**wire, f.name: {**wire[f.name], "dtype": "<c16"}}, False),
                      ({**wire, f.name: {k: v for k, v in wire[f.name].items()
                                         if k != "data"}}, False)]
        if f.kind == "str" and f.choices:
            cases.append(({**wire, f.name: "no such kind"}, False))
    for case, ok in cases:
        assert decodes(cls, case) is ok, case
        assert valid(cls, case) is ok, case
    assert valid(cls, {**wire, "a_future_field": [1, "x"]})      # forward compatible


def test_the_schema_is_no_stricter_than_the_decoder_on_nan_and_arrays() -> None:
    """What JSON Schema cannot see (NaN, the bytes in a bin) is the decoder's alone."""
    wire = msgpack.unpackb(EX["bus.nav"].encode(), raw=False)
    assert valid(m.Nav, {**wire, "north": math.nan}) and not decodes(m.Nav, {**wire,
                                                                           "north": math.nan})
    d = msgpack.unpackb(EX["bus.dvl"].encode(), raw=False)
    assert not valid(m.Dvl, {**d, "ranges": {**d["ranges"], "shape": [4, 1]}})
    assert not decodes(m.Dvl, {**d, "ranges": {**d["ranges"], "shape": [4, 1]}})
    g = msgpack.unpackb(EX["bus.soundings"].encode(), raw=False)
    assert not valid(m.Soundings, {**g, "points": {**g["points"], "shape": [2, 3]}})


def test_message_of_every_key_a_service_publishes() -> None:
    v = "auv/7"
    assert message_of(f"{v}/nav") is m.Nav and message_of(f"{v}/map/grid") is m.Grid
    assert message_of(f"{v}/plan/bound") is m.Bound and message_of(f"{v}/map/model") is m.MapModel
    assert message_of(f"{v}/vehicle/event") is m.VehicleEvent
    assert message_of(f"{v}/health/mapping/heartbeat") is m.Heartbeat
    for k in (f"{v}/health/mapping", f"{v}/map", "nav", "x/7/nav", f"{v}/nav/x"):
        assert message_of(k) is None, k


def _mission(tmp_path: Path) -> mcfg.MissionConfig:
    terrain = tmp_path / "t.npz"
    np.savez(terrain, depth=np.full((3, 3), 20.0), north=np.arange(3.0), east=np.arange(3.0))
    return mcfg.load(REPO / "configs" / "claytor.toml").replace(sim={"terrain": str(terrain)})


def test_recorder_declares_schemas_and_metadata_in_every_file(tmp_path: Path) -> None:
    cfg = _mission(tmp_path)
    meta = mission_metadata(cfg)
    assert meta["isobath.terrain"]["sha256"] == file_sha256(cfg.sim.terrain)
    rec = McapRecorder(tmp_path / "log", chunk_size=2048, max_bytes=12_000, metadata=meta)
    sent = [("auv/690/nav", EX["bus.nav"]), ("auv/690/dvl", EX["bus.dvl"]),
            ("auv/690/health/planner/heartbeat", EX["bus.heartbeat"]),
            ("auv/690/health/mapping/heartbeat", EX["bus.heartbeat"]),
            ("auv/690/plan/epoch", EX["bus.epoch"]), ("auv/690/map/grid", EX["bus.grid"])]
    for i in range(300):
        key, ex = sent[i % len(sent)]
        rec.write(key, ex.encode(), i, None, i * 0.01)
    rec.write("auv/690/not_a_key", b"\x80", 301, None, 3.0)
    rec.close()
    assert len(rec.paths) >= 3
    for path in rec.paths:
        with open(path, "rb") as f:
            reader = make_reader(f)
            assert {k: dict(v.metadata) for k, v in
                    ((r.name, r) for r in reader.iter_metadata())} == meta
            s = reader.get_summary()
            assert s is not None
            for c in s.channels.values():
                assert c.message_encoding == "msgpack"
                cls = message_of(c.topic)
                if cls is None:
                    assert c.schema_id == 0
                    continue
                sch = s.schemas[c.schema_id]
                assert (sch.name, sch.encoding) == (f"isobath.{cls.NAME}", "jsonschema")
                assert json.loads(sch.data) == json_schema(cls)
            beats = {c.schema_id for c in s.channels.values() if c.topic.endswith("heartbeat")}
            assert len(beats) <= 1                     # one schema per message in a file
            checks = {i: jsonschema.Draft202012Validator(json.loads(sc.data))
                      for i, sc in s.schemas.items()}
            for schema, _, msg in reader.iter_messages():
                if schema is not None:
                    checks[schema.id].validate(as_json(msgpack.unpackb(msg.data, raw=False)))
        assert read_metadata(path) == meta
    assert read_metadata(tmp_path / "log") == meta
    assert mcfg.validate(tomllib.loads(
        meta["isobath.mission"]["mission.toml"])) == cfg


def _old_log(path: Path) -> None:
    """A log as the logger wrote it before schemas and metadata: schema-less channels."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="isobath-logger")
        ch = w.register_channel(topic="auv/690/nav", message_encoding="msgpack", schema_id=0)
        w.add_message(channel_id=ch, log_time=5, data=EX["bus.nav"].encode(), publish_time=5)
        w.finish()


def test_old_logs_still_read_and_carry_no_mission(tmp_path: Path) -> None:
    _old_log(tmp_path / "log.mcap")
    assert list(read_log(tmp_path)) == [("auv/690/nav", EX["bus.nav"].encode(), 5, 5)]
    assert read_metadata(tmp_path) == {} and read_metadata(tmp_path / "none") == {}
    with pytest.raises(mcfg.ConfigError, match="carries no mission .* give --config"):
        recorded_mission(tmp_path / "log.mcap", None, tmp_path)
    (tmp_path / "mission.toml").write_text(mcfg.dumps(_mission(tmp_path)))
    assert recorded_mission(tmp_path, None, tmp_path) == mcfg.load(tmp_path / "mission.toml")


def test_the_report_takes_the_logs_mission_and_checks_its_terrain(tmp_path: Path) -> None:
    cfg = _mission(tmp_path)
    folder = tmp_path / "only_log"
    with closing(McapRecorder(folder, metadata=mission_metadata(cfg))) as rec:
        rec.write("auv/690/nav", EX["bus.nav"].encode(), 1, None, 0.0)
    assert recorded_mission(folder, None, folder) == cfg
    assert recorded_terrain(folder, cfg, None) == (Path(cfg.sim.terrain), None)
    other = tmp_path / "other.npz"
    np.savez(other, depth=np.full((3, 3), 21.0), north=np.arange(3.0), east=np.arange(3.0))
    path, why = recorded_terrain(folder, cfg, str(other))
    assert path == other and why is not None and "not the one the mission ran on" in why
    assert "not found" in str(recorded_terrain(folder, cfg, str(tmp_path / "no.npz"))[1])
