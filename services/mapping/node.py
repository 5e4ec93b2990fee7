"""Mapping node: soundings → retained samples (in order), watermark, predictions, grid."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
import zenoh

from common import bus
from common.bus import Runtime
from common.gp import GPParams, PriorLine
from proto import keys
from proto import messages as msg
from proto.schema import ProtoError
from services.mapping.core import MappingCore

log = logging.getLogger("isobath.mapping")


def make_core(cfg: dict[str, Any]) -> MappingCore:
    g = cfg["gp"]
    params = GPParams(sigma_f=g["sigma_f"], length_scale=g["length_scale"], sigma_n=g["sigma_n"],
                      retain_distance=g["retain_distance"], local_radius=g["local_radius"])
    pr = cfg["prior"]
    prior = PriorLine(line=tuple(tuple(p) for p in pr["line"]), depth_max=pr["depth_max"],
                      width=pr["width"])
    return MappingCore(params, prior, np.asarray(cfg["area"]["polygon"], float))


class MappingNode:
    def __init__(self, cfg: dict[str, Any]) -> None:
        self.cfg = cfg
        self.vehicle = cfg["mission"]["vehicle"]
        self.level = cfg["mission"]["level"]
        self.core = make_core(cfg)
        self.grid_spacing = cfg["mapping"]["grid_spacing"]
        self.grid_period = cfg["mapping"]["grid_period_s"]
        self._grid_last = time.monotonic()
        self._grid_seq = -1
        self.soundings_in = 0
        self.vehicle_time: float | None = None

    @property
    def counters(self) -> dict[str, int]:
        c = {f"core.{k}": int(v) for k, v in self.core.counters.items()}
        c["soundings_in"] = self.soundings_in
        c["samples"] = self.core.last_seq
        return c

    def start(self, rt: Runtime) -> None:
        self.rt = rt
        v = self.vehicle
        self.pub_samples = rt.publisher(keys.map_samples(v))
        self.pub_watermark = rt.publisher(keys.map_watermark(v))
        self.pub_grid = rt.publisher(keys.map_grid(v), reliable=False)
        self.pub_isobath = rt.publisher(keys.map_isobath(v), reliable=False)
        rt.subscribe(keys.soundings(v), self.on_soundings)
        rt.queryable(keys.map_predict(v), self.on_predict)
        rt.queryable(keys.map_snapshot(v), self.on_snapshot)

    def on_soundings(self, key: str, payload: bytes) -> None:
        s = self.rt.decode(msg.Soundings, payload, key)
        if s is None:
            return
        self.soundings_in += len(s.depths)
        retained = self.core.ingest(s.t, s.points, s.depths) if len(s.depths) else []
        for smp in retained:
            self.pub_samples.put(msg.Sample(seq=smp.seq, t=smp.t, north=smp.north,
                                            east=smp.east, depth=smp.depth).encode())
        if self.vehicle_time is None or s.t > self.vehicle_time:
            self.vehicle_time = s.t
        self.pub_watermark.put(msg.Watermark(t=self.vehicle_time, seq=self.core.last_seq,
                                             soundings=self.soundings_in).encode())

    def on_predict(self, q: zenoh.Query) -> None:
        try:
            if q.payload is None:
                raise ProtoError("predict_request: the query carries no payload")
            req = msg.PredictRequest.decode(q.payload.to_bytes())
        except ProtoError as e:
            self.rt.counters["rejected.predict_request"] += 1
            bus.reply_error(q, str(e))
            return
        mean, std = self.core.predict(req.points)
        bus.reply(q, msg.PredictReply(mean=mean, std=std, seq=self.core.last_seq))

    def on_snapshot(self, q: zenoh.Query) -> None:
        after = 0
        if q.payload is not None and len(q.payload.to_bytes()):
            try:
                after = msg.SnapshotRequest.decode(q.payload.to_bytes()).after
            except ProtoError as e:
                self.rt.counters["rejected.snapshot_request"] += 1
                bus.reply_error(q, str(e))
                return
        snap = self.core.snapshot()
        sel = np.asarray(snap["seqs"]) > after
        bus.reply(q, msg.Snapshot(points=np.asarray(snap["points"])[sel],
                                  depths=np.asarray(snap["depths"])[sel], seq=snap["seq"],
                                  times=np.asarray(snap["times"])[sel],
                                  seqs=np.asarray(snap["seqs"], np.int64)[sel]))

    def tick(self) -> None:
        now = time.monotonic()
        if now - self._grid_last < self.grid_period or self._grid_seq == self.core.last_seq:
            return
        self._grid_last = now
        self._grid_seq = self.core.last_seq
        north, east, mean, std = self.core.grid(self.grid_spacing)
        t = self.vehicle_time or 0.0
        self.pub_grid.put(msg.Grid(t=t, seq=self.core.last_seq, north=north, east=east,
                                   mean=mean, std=std).encode())
        lines = self.core.isobath(self.level, self.grid_spacing)
        self.pub_isobath.put(msg.Isobath(t=t, seq=self.core.last_seq, level=self.level,
                                         lines=[np.asarray(x, float) for x in lines]).encode())

    def close(self) -> None:
        pass
