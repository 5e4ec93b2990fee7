"""Mapping node: soundings → retained samples (in order), watermark, predictions, grid. The
zenoh side only: batches go through the core's `BatchSequencer` into `MappingCore`; each
processed batch is journaled before its samples are published.
"""

from __future__ import annotations

import logging
import time

import zenoh

from common import bus
from common.bus import Runtime
from domain.config import MappingTable, MissionTable
from proto import keys
from proto import messages as msg
from proto.schema import ProtoError
from services.mapping import journal as batch_journal
from services.mapping.core import MAX_DEPTH, BatchSequencer, GridSchedule, MappingCore, Sequenced
from services.mapping.core.sequencer import HISTORY_RETRY_S

log = logging.getLogger("isobath.mapping")
#: points per predict query (~1.5 s of the work loop on a loaded 2-core machine); a larger
#: query gets an error reply asking to split it
MAX_PREDICT_POINTS = 200_000


class MappingNode:
    """`core` the mission's map (`make_core`), `mission` its vehicle and level, `mapping` the
    journal and grid settings; `journal` overrides [mapping] journal."""

    def __init__(self, core: MappingCore, mission: MissionTable, mapping: MappingTable,
                 journal: str | None = None) -> None:
        self.vehicle = mission.vehicle
        self.level = mission.level
        self.core = core
        self.grid_spacing = mapping.grid_spacing
        self.grid = GridSchedule(mapping.grid_period_s, time.monotonic())
        self.seq = BatchSequencer()
        self.journal: batch_journal.Journal | None = None
        path = journal or mapping.journal
        if path:
            self.journal = batch_journal.Journal(path)
            j = batch_journal.resume(self.journal.replay())
            self.core.restore(j.samples)
            for m in j.models:
                self.core.add_model(m)
            self.seq = BatchSequencer(j.last_ping, j.last_t, j.soundings)
            log.info("journal %s: %d samples, last batch t=%.2f, %d torn bytes cut",
                     path, len(j.samples), j.last_t, self.journal.truncated_bytes)

    @property
    def vehicle_time(self) -> float | None:
        return self.seq.vehicle_time

    @property
    def counters(self) -> dict[str, int]:
        c = {f"core.{k}": int(v) for k, v in self.core.counters.items()}
        c["soundings_in"] = self.seq.soundings
        c["samples"] = self.core.last_seq
        return c

    def degraded(self) -> str | None:
        return self.seq.degraded(time.monotonic())

    def start(self, rt: Runtime) -> None:
        self.rt = rt
        v = self.vehicle
        self.pub_samples = rt.publisher(keys.map_samples(v))
        self.pub_watermark = rt.publisher(keys.map_watermark(v))
        self.pub_grid = rt.publisher(keys.map_grid(v), reliable=False)
        self.pub_isobath = rt.publisher(keys.map_isobath(v), reliable=False)
        self.pub_model = rt.publisher(keys.map_model(v))
        rt.events = rt.publisher(keys.vehicle_event(v))   # clock, degraded (§6)
        rt.subscribe(keys.soundings(v), self.on_soundings)
        rt.queryable(keys.map_predict(v), self.on_predict)
        rt.queryable(keys.map_snapshot(v), self.on_snapshot)
        self._ask_history(time.monotonic())   # restarted: catch up before going live

    def _ask_history(self, now: float) -> None:
        """Ask navigation for the batches after the last one processed, when the sequencer
        says so (non-blocking; the answer comes back through the inbox)."""
        after = self.seq.history_due(now)
        if after is None:
            return

        def on_reply(r: zenoh.Reply) -> None:
            if r.ok is not None:
                self.rt.call_soon(self._on_history, r.ok.payload.to_bytes())
        self.rt.session.get(keys.soundings_history(self.vehicle), on_reply,
                            payload=msg.HistoryRequest(after=after).encode(),
                            timeout=HISTORY_RETRY_S)

    def _on_history(self, payload: bytes) -> None:
        h = self.rt.decode(msg.History, payload, "history")
        if h is None:
            self.seq.on_history(None, time.monotonic())
            return
        if not h.complete:
            self.rt.count("history_incomplete")
            log.error("navigation's history no longer reaches t=%.2f: soundings were lost",
                      self.seq.last_t)
        batches = [b for b in (self.rt.decode(msg.Soundings, x, "history") for x in h.batches)
                   if b is not None]
        self._process(self.seq.on_history(batches, time.monotonic()))
        self.rt.count("history_batches", len(batches))
        log.info("caught up %d batches from navigation's history", len(batches))

    def on_soundings(self, key: str, payload: bytes) -> None:
        """Batches are processed in DVL-ping order, exactly once (see the sequencer)."""
        s = self.rt.decode(msg.Soundings, payload, key)
        if s is not None:
            self._process(self.seq.offer(s, time.monotonic()))

    def _process(self, out: Sequenced) -> None:
        for d in out.duplicates:
            self.rt.reject("batches_duplicate", f"dropped soundings batch ping {d.batch.ping} "
                           f"t={d.batch.t:.3f}", f"not after the last processed (ping "
                           f"{d.last_ping} t={d.last_t:.3f}): a duplicate, or time going "
                           "backwards")
        if out.gap_opened:
            self.rt.count("gaps")
        for b, why in out.outliers:      # docs/design.md §4.1
            self.rt.reject("clock.batch_outliers", f"dropped soundings batch ping {b.ping} "
                           f"t={b.t:.3f}", why, event="clock")
        for moved in out.resyncs:
            self.rt.reject("clock.batch_resyncs", f"soundings stream moved {moved:+.3f}",
                           "batches in a row agree on it: followed", event="clock")
        for r in out.ready:
            s = r.batch
            bad, fitted = self.core.rejected, len(self.core.models)
            retained = self.core.ingest(s.t, s.points, s.depths) if len(s.depths) else []
            models = self.core.models[fitted:]
            bad = self.core.rejected - bad
            if bad:
                c = self.core.counters
                self.rt.reject("batches_rejected_soundings", f"soundings batch ping {s.ping} "
                               f"t={s.t:.3f}: {bad} of {len(s.depths)} soundings rejected",
                               f"non-finite, depth outside (0, {MAX_DEPTH:g}] m, or outside "
                               f"the area; totals {c['rejected_nonfinite']}/"
                               f"{c['rejected_depth']}/{c['rejected_outside']}")
            if self.journal is not None:   # write-ahead: durable before it is published
                batch_journal.append(self.journal, s, retained, models)
            for x in retained:
                self.pub_samples.put(msg.Sample(seq=x.seq, t=x.t, north=x.north, east=x.east,
                                                depth=x.depth).encode())
            for m in models:    # after its samples, before the watermark that counts them
                self.pub_model.put(m.encode())
            self.pub_watermark.put(msg.Watermark(t=r.vehicle_time, seq=self.core.last_seq,
                                                 soundings=r.soundings).encode())

    def _reject_query(self, q: zenoh.Query, name: str, err: Exception) -> None:
        """Count, log and answer a bad query with an error reply (never a silent drop)."""
        self.rt.reject(f"rejected.{name}", f"rejected {name}", err)
        bus.reply_error(q, str(err))

    def on_predict(self, q: zenoh.Query) -> None:
        try:
            if q.payload is None:
                raise ProtoError("predict_request: the query carries no payload")
            req = msg.PredictRequest.decode(q.payload.to_bytes())
            if len(req.points) > MAX_PREDICT_POINTS:
                raise ProtoError(f"predict_request.points: {len(req.points)} points exceed "
                                 f"{MAX_PREDICT_POINTS} per query; split the query")
        except ProtoError as e:
            self._reject_query(q, "predict_request", e)
            return
        try:
            mean, std = self.core.predict(req.points)
        except Exception as e:   # an answer, not a hung query, whatever the points
            log.exception("predict failed")
            self._reject_query(q, "predict_request", ProtoError(f"predict failed: {e}"))
            return
        bus.reply(q, msg.PredictReply(mean=mean, std=std, seq=self.core.last_seq))

    def on_snapshot(self, q: zenoh.Query) -> None:
        after = 0
        if q.payload is not None and len(q.payload.to_bytes()):
            try:
                after = msg.SnapshotRequest.decode(q.payload.to_bytes()).after
            except ProtoError as e:
                self._reject_query(q, "snapshot_request", e)
                return
        bus.reply(q, msg.Snapshot(**self.core.snapshot(after)))

    def tick(self) -> None:
        """Ask navigation's history when the sequencer says so; the grid and isobath when due."""
        now = time.monotonic()
        self._ask_history(now)
        if not self.grid.due(now, self.core.last_seq):
            return
        north, east, mean, std = self.core.grid(self.grid_spacing)
        t = self.vehicle_time or 0.0
        self.pub_grid.put(msg.Grid(t=t, seq=self.core.last_seq, north=north, east=east,
                                   mean=mean, std=std).encode())
        lines = self.core.isobath(self.level, self.grid_spacing)
        self.pub_isobath.put(msg.Isobath(t=t, seq=self.core.last_seq, level=self.level,
                                         lines=lines).encode())

    def close(self) -> None:
        if self.journal is not None:
            self.journal.close()
