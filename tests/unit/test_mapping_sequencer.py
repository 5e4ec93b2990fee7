"""Unit tests of mapping's batch sequencing (services.mapping.core.sequencer), its journal and
the node's wiring of both, without processes: reordering by ping, duplicates, the gap timer
and history fill, gap-free sample seqs, and a journal replay giving the same samples."""

from __future__ import annotations

import struct
import zlib
from collections import Counter
from typing import Any

import msgpack
import numpy as np
import pytest

from common import records
from common.bus import Runtime
from domain import config
from proto import keys
from proto import messages as msg
from services.mapping import journal as batch_journal
from services.mapping.core import BatchSequencer, GridSchedule, MappingCore, Sample, make_core
from services.mapping.core.sequencer import GAP_WAIT_S, HISTORY_RETRY_S
from services.mapping.node import MappingNode
from tests.unit.test_mapping_core import AREA, PARAMS, PRIOR, samples_of


def batch(ping: int, t: float | None = None, n: int = 0, seed: int = 0) -> msg.Soundings:
    rng = np.random.default_rng([ping, seed])
    return msg.Soundings(t=float(ping) if t is None else t, ping=ping,
                         points=rng.uniform(0.0, 300.0, (n, 2)),
                         depths=rng.uniform(5.0, 25.0, n), beams=np.zeros(n, np.uint8))


def pings(out: Any) -> list[int]:
    return [r.batch.ping for r in out.ready]


def test_in_order_batches_are_released_at_once() -> None:
    seq = BatchSequencer()
    assert not seq.catching_up and seq.history_due(0.0) is None
    got = [pings(seq.offer(batch(p, n=3), 0.0)) for p in (1, 2, 3)]
    assert got == [[1], [2], [3]]
    assert (seq.last_ping, seq.last_t, seq.soundings, seq.vehicle_time) == (3, 3.0, 9, 3.0)


def test_out_of_order_pings_are_reordered() -> None:
    seq = BatchSequencer()
    seq.offer(batch(1), 0.0)
    a = seq.offer(batch(4, n=2), 0.1)
    assert a.ready == [] and a.gap_opened and seq.gap_since == 0.1
    b = seq.offer(batch(3, n=1), 0.2)
    assert b.ready == [] and not b.gap_opened        # one gap, counted once
    c = seq.offer(batch(2, n=4), 0.25)
    assert pings(c) == [2, 3, 4] and seq.gap_since is None and not seq.waiting
    # each released batch carries its own watermark: time and soundings up to it
    assert [(r.vehicle_time, r.soundings) for r in c.ready] == [(2.0, 4), (3.0, 5), (4.0, 7)]
    assert seq.history_due(10.0) is None


def test_duplicates_and_time_going_backwards_are_dropped() -> None:
    seq = BatchSequencer()
    for p in (1, 2):
        seq.offer(batch(p), 0.0)
    for s in (batch(2), batch(1), batch(3, t=2.0), batch(3, t=0.5)):
        out = seq.offer(s, 0.0)
        assert out.ready == [] and [d.batch for d in out.duplicates] == [s]
        assert (out.duplicates[0].last_ping, out.duplicates[0].last_t) == (2, 2.0)
    assert pings(seq.offer(batch(3), 0.0)) == [3]
    # a batch waiting ahead of a gap that arrives twice is released once
    seq.offer(batch(5), 0.0)
    seq.offer(batch(5), 0.0)
    assert pings(seq.offer(batch(4), 0.0)) == [4, 5]


def test_a_gap_times_out_and_is_filled_from_history() -> None:
    seq = BatchSequencer()
    seq.offer(batch(1, t=1.5), 100.0)
    seq.offer(batch(3), 100.0)
    seq.offer(batch(4), 100.1)
    assert seq.history_due(100.0 + GAP_WAIT_S - 0.01) is None     # may still fill by itself
    assert seq.history_due(100.0 + GAP_WAIT_S + 0.01) == 1.5       # ask after batch 1
    assert seq.history_due(100.5) is None                          # the request is pending
    assert seq.history_due(100.31 + HISTORY_RETRY_S) == 1.5        # unanswered: ask again
    # the answer: batches 2..4; 2 releases the waiting 3 and 4, so history's copies of
    # them are duplicates
    out = seq.on_history([batch(2), batch(3), batch(4)], 101.5)
    assert pings(out) == [2, 3, 4] and [d.batch.ping for d in out.duplicates] == [3, 4]
    assert seq.gap_since is None and seq.asked_at is None and not seq.waiting
    assert seq.history_due(200.0) is None
    assert pings(seq.offer(batch(5), 200.0)) == [5]


def test_history_that_lost_a_batch_releases_across_the_gap() -> None:
    seq = BatchSequencer()
    seq.offer(batch(1), 0.0)
    seq.offer(batch(4), 0.0)
    seq.offer(batch(5), 0.0)
    assert seq.history_due(1.0) == 1.0
    out = seq.on_history([batch(3)], 1.0)    # navigation no longer holds batch 2
    assert pings(out) == [3, 4, 5] and not seq.waiting and seq.gap_since is None


def test_history_short_of_the_waiting_batches_releases_them_all() -> None:
    seq = BatchSequencer()
    seq.offer(batch(1), 0.0)
    for p in (5, 6, 8):
        seq.offer(batch(p), 0.0)
    out = seq.on_history([batch(2), batch(3)], 1.0)
    assert pings(out) == [2, 3, 5, 6, 8] and not seq.waiting


def test_unreadable_history_is_asked_again_at_once() -> None:
    seq = BatchSequencer(last_ping=7, last_t=7.0, soundings=40)
    assert seq.history_due(0.0) == 7.0
    assert seq.on_history(None, 0.1).ready == [] and seq.catching_up
    assert seq.history_due(0.2) == 7.0


def test_restart_catches_up_before_going_live() -> None:
    seq = BatchSequencer(last_ping=7, last_t=7.0, soundings=40)
    assert seq.catching_up and seq.vehicle_time == 7.0
    assert seq.history_due(0.0) == 7.0
    # live batches wait for the history, even the next ping; stale ones are dropped
    assert seq.offer(batch(8), 0.1).ready == []
    assert seq.offer(batch(9), 0.1).ready == []
    assert len(seq.offer(batch(7), 0.1).duplicates) == 1
    out = seq.on_history([batch(8, n=2)], 0.2)
    assert pings(out) == [8, 9] and not seq.catching_up and out.ready[-1].soundings == 42
    assert seq.history_due(10.0) is None


def _core() -> MappingCore:
    return MappingCore(PARAMS, PRIOR, AREA, margin=200.0)


def _arrivals(n: int, rng: np.random.Generator) -> list[msg.Soundings]:
    """Batches 1..n, the first first, then shuffled locally, some sent twice: what a live
    bus may deliver."""
    order = [batch(p, n=4, seed=1) for p in range(1, n + 1)]
    out = [order[0]]
    for i in range(1, n, 4):
        chunk = order[i:i + 4]
        rng.shuffle(chunk)
        out += chunk
        if rng.random() < 0.5:
            out.append(chunk[0])
    return out


def _ingest(core: MappingCore, seq: BatchSequencer, s: msg.Soundings, now: float,
            journal: records.Journal | None = None) -> list[Sample]:
    """The node's processing, without the bus."""
    out = []
    for r in seq.offer(s, now).ready:
        b = r.batch
        new = core.ingest(b.t, b.points, b.depths) if len(b.depths) else []
        if journal is not None:
            batch_journal.append(journal, b, new)
        out += new
    return out


def test_sample_seqs_are_gap_free_and_equal_the_in_order_run(tmp_path) -> None:
    rng = np.random.default_rng(3)
    core, seq = _core(), BatchSequencer()
    got = []
    for k, s in enumerate(_arrivals(60, rng)):
        got += _ingest(core, seq, s, 0.01 * k)
    assert [x.seq for x in got] == list(range(1, len(got) + 1)) and len(got) > 100
    ref = _core()
    want = [x for p in range(1, 61) for x in ref.ingest(p, batch(p, n=4, seed=1).points,
                                                        batch(p, n=4, seed=1).depths)]
    assert got == want
    assert seq.soundings == 240 and seq.last_ping == 60


def test_journal_replay_reproduces_the_samples(tmp_path) -> None:
    rng = np.random.default_rng(5)
    path = tmp_path / "mapping.journal"
    core, seq = _core(), BatchSequencer()
    with records.Journal(path) as j:
        arrivals = _arrivals(40, rng)
        for k, s in enumerate(arrivals[:30]):
            _ingest(core, seq, s, 0.01 * k, j)
    with records.Journal(path) as j:
        r = batch_journal.resume(j.replay())
    assert r.samples == samples_of(core)
    assert (r.last_ping, r.last_t, r.soundings) == (seq.last_ping, seq.last_t, seq.soundings)
    again = _core()
    again.restore(r.samples)
    for key in ("points", "depths", "times", "seqs"):
        np.testing.assert_array_equal(again.snapshot()[key], core.snapshot()[key])
    # restarted, it catches up from navigation's history (every batch after the last one
    # journaled), then goes on exactly as the one that kept running
    seq2 = BatchSequencer(r.last_ping, r.last_t, r.soundings)
    seen = max(s.ping for s in arrivals[:30])
    history = [batch(p, n=4, seed=1) for p in range(r.last_ping + 1, seen + 1)]
    restarted = [x for rel in seq2.on_history(history, 1.0).ready
                 for x in again.ingest(rel.batch.t, rel.batch.points, rel.batch.depths)]
    kept_running = []
    for s in arrivals[30:]:
        restarted += _ingest(again, seq2, s, 1.0)
        kept_running += _ingest(core, seq, s, 1.0)
    assert restarted == kept_running and len(restarted) > 10
    assert samples_of(again) == samples_of(core)


def _framed(rec: dict[str, Any]) -> bytes:
    """One journal record as common.records frames it: length, msgpack body, CRC32."""
    body = msgpack.packb(rec, use_bin_type=True)
    return struct.pack(">I", len(body)) + body + struct.pack(">I", zlib.crc32(body))


def test_journal_written_before_records_had_a_kind_reads_the_same(tmp_path) -> None:
    old, new = tmp_path / "old.journal", tmp_path / "new.journal"
    rows = [[1, 2.0, 10.0, 20.0, 15.0], [2, 2.0, 30.0, 20.0, 16.0]]
    old.write_bytes(b"".join(_framed(r) for r in (   # the format of 62acea0: no "k"
        {"v": 1, "t": 1.0, "ping": 1, "n": 0, "samples": []},
        {"v": 1, "t": 2.0, "ping": 2, "n": 3, "samples": rows})))
    with records.Journal(new) as j:
        batch_journal.append(j, batch(1, t=1.0), [])
        batch_journal.append(j, batch(2, t=2.0, n=3), [Sample(*r) for r in rows])
    with records.Journal(old) as a, records.Journal(new) as b:
        ra, rb = batch_journal.resume(a.replay()), batch_journal.resume(b.replay())
    assert ra == rb and ra.last_ping == 2 and ra.soundings == 3
    assert ra.samples == [Sample(*r) for r in rows]
    with records.Journal(new) as b:   # what the old code reads: the same fields
        recs = list(b.replay())
    assert [(x["t"], x["ping"], x["n"], x["samples"]) for x in recs] == [
        (1.0, 1, 0, []), (2.0, 2, 3, rows)]


def test_journal_ends_at_a_malformed_or_foreign_record() -> None:
    good = {"k": "batch", "t": 1.0, "ping": 1, "n": 2, "samples": [[1, 1.0, 5.0, 5.0, 9.0]]}
    for bad in ({"k": "epoch", "t": 2.0, "ping": 2, "samples": []},
                {"k": "batch", "t": 2.0, "samples": []},
                {"k": "batch", "t": 2.0, "ping": 2, "samples": [[1, 2.0]]}):
        r = batch_journal.resume([good, bad, {**good, "ping": 3, "t": 3.0}])
        assert (r.last_ping, r.soundings, len(r.samples)) == (1, 2, 1)


# ---- the node's wiring, with a stand-in zenoh session ---------------------------------------
class _Pub:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)

    def undeclare(self) -> None:
        pass


class _Session:
    """Records publications and history requests; no network."""

    def __init__(self) -> None:
        self.pubs: dict[str, _Pub] = {}
        self.gets: list[tuple[str, bytes]] = []

    def declare_publisher(self, key: str, **kw: Any) -> _Pub:
        return self.pubs.setdefault(key, _Pub())

    def declare_subscriber(self, key: str, cb: Any) -> _Pub:
        return _Pub()

    declare_queryable = declare_subscriber

    def get(self, key: str, cb: Any, payload: bytes, timeout: float) -> None:
        self.gets.append((key, payload))


def _node(journal: str) -> tuple[MappingNode, Runtime, _Session]:
    cfg = config.validate({"area": {"polygon": AREA.tolist()},
                           "prior": {"line": [list(p) for p in PRIOR.line]},
                           "vehicle": {"start": [10.0, 10.0, 0.0]},
                           "mapping": {"journal": journal}})
    session = _Session()
    node = MappingNode(make_core(cfg), cfg.mission, cfg.mapping)
    rt = Runtime("mapping", session, node.vehicle)  # type: ignore[arg-type]
    node.start(rt)
    return node, rt, session


def _published(session: _Session, key: str, cls: Any) -> list[Any]:
    return [cls.decode(p) for p in session.pubs[key].sent]


def test_node_wires_the_sequencer_journal_and_counters(tmp_path) -> None:
    path = str(tmp_path / "mapping.journal")
    node, rt, session = _node(path)
    v = node.vehicle
    assert session.gets == []                       # nothing to catch up on
    sent = [batch(p, n=4, seed=2) for p in (1, 3, 2, 2, 4)]
    for s in sent:
        node.on_soundings(keys.soundings(v), s.encode())
    node.on_soundings(keys.soundings(v), b"\xc1 not msgpack")
    assert rt.counters == Counter({"batches_duplicate": 1, "gaps": 1, "rejected.soundings": 1})
    samples = _published(session, keys.map_samples(v), msg.Sample)
    assert [s.seq for s in samples] == list(range(1, len(samples) + 1))
    marks = _published(session, keys.map_watermark(v), msg.Watermark)
    assert [(w.t, w.soundings) for w in marks] == [(1.0, 4), (2.0, 8), (3.0, 12), (4.0, 16)]
    assert marks[-1].seq == len(samples) == node.counters["samples"]
    assert node.counters["soundings_in"] == 16 and node.vehicle_time == 4.0
    node.close()
    # restarted: the journal restores the samples, history is asked after the last batch
    again, rt2, session2 = _node(path)
    assert samples_of(again.core) == samples_of(node.core)
    assert [msg.HistoryRequest.decode(p).after for _, p in session2.gets] == [4.0]
    again.on_soundings(keys.soundings(v), batch(6, n=4, seed=2).encode())   # waits
    hist = msg.History(batches=[batch(p, n=4, seed=2).encode() for p in (4, 5)], complete=True)
    again._on_history(hist.encode())
    assert rt2.counters == Counter({"batches_duplicate": 1, "history_batches": 2})
    marks = _published(session2, keys.map_watermark(v), msg.Watermark)
    assert [(w.t, w.soundings) for w in marks] == [(5.0, 20), (6.0, 24)]
    new = _published(session2, keys.map_samples(v), msg.Sample)
    assert [s.seq for s in new] == list(range(len(samples) + 1, len(samples) + len(new) + 1))
    again.close()


@pytest.mark.parametrize("gap_s", [0.0, 10.0])
def test_node_asks_history_when_a_gap_outlives_the_wait(tmp_path, gap_s, monkeypatch) -> None:
    clock = [1000.0]
    monkeypatch.setattr("services.mapping.node.time.monotonic", lambda: clock[0])
    node, rt, session = _node("")
    v = node.vehicle
    node.on_soundings(keys.soundings(v), batch(1).encode())
    node.on_soundings(keys.soundings(v), batch(3).encode())
    clock[0] += gap_s
    node.tick()
    asked = [msg.HistoryRequest.decode(p).after for _, p in session.gets]
    assert asked == ([1.0] if gap_s > GAP_WAIT_S else [])


def test_grid_schedule_waits_a_period_and_a_change() -> None:
    g = GridSchedule(10.0, now=0.0)
    assert not g.due(5.0, 1)          # too soon after the start
    assert g.due(10.0, 1)
    assert not g.due(30.0, 1)         # the map has not changed
    assert g.due(30.0, 2)
    assert not g.due(35.0, 3)         # too soon after the last


def test_node_publishes_grid_and_isobath_each_period(monkeypatch) -> None:
    clock = [1000.0]
    monkeypatch.setattr("services.mapping.node.time.monotonic", lambda: clock[0])
    node, rt, session = _node("")
    v = node.vehicle
    for p in range(1, 30):
        node.on_soundings(keys.soundings(v), batch(p, n=4, seed=3).encode())
    node.tick()
    assert not session.pubs[keys.map_grid(v)].sent
    clock[0] += node.grid.period
    node.tick()
    (grid,) = _published(session, keys.map_grid(v), msg.Grid)
    (iso,) = _published(session, keys.map_isobath(v), msg.Isobath)
    north, east, mean, _ = node.core.grid(node.grid_spacing)
    np.testing.assert_array_equal(grid.mean, mean)
    assert grid.seq == iso.seq == node.core.last_seq and grid.t == iso.t == 29.0
    assert iso.level == node.level
    assert len(iso.lines) == len(node.core.isobath(node.level, node.grid_spacing))
