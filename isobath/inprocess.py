"""The in-process mission: the same cores as the distributed run, in one process.

Lockstep semantics exactly as DESIGN §4.1: epoch k is planned on the samples with
t ≤ arrival at waypoint k (the vehicle clock stops there), the sim steps one DVL period at a
time, every nav and ping goes through the navigation core and every batch through the
mapping core in order. The distributed lockstep mission must produce the same segments,
epochs and samples (tests/integration/test_determinism.py); `isobath experiment` uses this
for speed.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from proto import messages as msg
from services.mapping.node import make_core
from services.navigation.core import NavigationCore
from services.navigation.node import MAX_WAIT_S
from services.planner.engine import RecedingHorizon, prefix_set
from sim.model import SimModel
from sim.terrain import Terrain

MAX_TICKS_PER_SEGMENT = 100_000


class InProcessMission:
    def __init__(self, cfg: dict[str, Any], terrain: Terrain | None = None) -> None:
        self.cfg = cfg
        self.terrain = terrain or Terrain.load(cfg["sim"]["terrain"])
        self.model = SimModel(cfg, self.terrain)
        s = cfg["sim"]
        self.nav = NavigationCore(janus_deg=s["janus_deg"], azimuths_deg=s["azimuths_deg"],
                                  max_range=s["max_range"], max_wait_s=MAX_WAIT_S)
        self.mapping = make_core(cfg)
        self.rh = RecedingHorizon(cfg)
        self.dt = 1.0 / s["dvl_rate"]
        self.arrivals: dict[int, float] = {}
        self.track: list[tuple[float, float, float]] = []
        self.soundings = 0
        self.segments: list[dict[str, Any]] = []
        self.watermark_t = -np.inf

    def _ingest(self, t: float, out: tuple | None) -> None:
        if out is not None:
            pts, dep, _ = out
            self.soundings += len(dep)
            if len(dep):
                self.mapping.ingest(t, np.asarray(pts, float), np.asarray(dep, float))
        self.watermark_t = max(self.watermark_t, t)

    def _drive(self, start: tuple[float, float], end: tuple[float, float]) -> float:
        """Drive one segment; returns the arrival time."""
        v = self.cfg["vehicle"]
        self.model.set_segment(np.asarray(start), np.asarray(end), v["speed"], v["depth"])
        for _ in range(MAX_TICKS_PER_SEGMENT):
            events = self.model.step(self.dt)
            for kind, f in self.model.outputs():
                if kind == "nav":
                    n = msg.Nav(**f)
                    self.track.append((n.t, n.north, n.east))
                    for t, _tag, out in self.nav.on_nav(n.t, n.north, n.east, n.depth,
                                                        n.heading, n.pitch, n.roll, n.speed):
                        self._ingest(t, out)
                else:
                    d = msg.Dvl(**f)
                    for t, _tag, _ in self.nav.expire_pending(d.t):
                        self._ingest(t, None)
                    pending = self.nav.counters["pending"]
                    out = self.nav.on_dvl(d.t, d.ranges, d.valid.astype(bool), tag=d.ping,
                                          janus_deg=d.janus_deg, azimuths_deg=d.azimuths_deg)
                    if out is None and self.nav.counters["pending"] > pending:
                        continue
                    self._ingest(d.t, out)
            if "reached" in events:
                return self.model.t
        raise RuntimeError(f"segment {start} → {end} not reached")

    def run(self, progress: Any = None) -> dict[str, Any]:
        steps = self.rh.steps
        samples = self.mapping.samples
        retain = float(self.cfg["gp"]["retain_distance"])
        plan_times = []
        for k in range(steps):
            data = samples if k == 0 else prefix_set(samples, self.arrivals[k - 1], retain)
            out = self.rh.plan(k, data, time.perf_counter)
            plan_times.append(out.record["plan_time_s"])
            self.segments.append({"step": k, "start": (out.root[1], out.root[2]),
                                  "end": (out.next_state[1], out.next_state[2]),
                                  "heading": out.next_state[0]})
            self.arrivals[k] = self._drive((out.root[1], out.root[2]),
                                           (out.next_state[1], out.next_state[2]))
            self._account(final=(k == steps - 1))
            if progress is not None:
                progress(k + 1, steps)
        return self.result()

    def _account(self, final: bool) -> None:
        retain = float(self.cfg["gp"]["retain_distance"])
        while len(self.rh.bounds) < self.rh.steps:
            k = len(self.rh.bounds)
            if not self.rh.bound_ready(k, self.watermark_t, self.arrivals, final):
                return
            data = self.mapping.samples if k == self.rh.steps - 1 else prefix_set(
                self.mapping.samples, self.arrivals[k] + self.rh.delay, retain)
            self.rh.account(k, data)

    def result(self) -> dict[str, Any]:
        snap = self.mapping.snapshot()
        return {"epochs": self.rh.epochs, "bounds": self.rh.bounds, "segments": self.segments,
                "arrivals": self.arrivals, "snapshot": snap, "track": self.track,
                "soundings": self.soundings}


def as_follower(res: dict[str, Any]) -> Any:
    """The in-process result in the shape `isobath.summary.build_summary` reads."""
    class F:
        pass
    f = F()
    f.epochs = {e["step"]: msg.Epoch(t=0.0, segment=e["step"] + 1, **{
        k: v for k, v in e.items() if k not in ("t", "segment")}) for e in res["epochs"]}
    f.bounds = {b["step"]: msg.Bound(t=res["arrivals"][b["step"]], **b) for b in res["bounds"]}
    f.track = res["track"]
    f.soundings_published = res["soundings"]
    f.watermark = msg.Watermark(t=max(res["arrivals"].values()), seq=res["snapshot"]["seq"],
                                soundings=res["soundings"])
    f.segments = []
    f.events = []
    return f


def snapshot_msg(snap: dict[str, Any]) -> msg.Snapshot:
    return msg.Snapshot(points=np.asarray(snap["points"]), depths=np.asarray(snap["depths"]),
                        seq=int(snap["seq"]), times=np.asarray(snap["times"]),
                        seqs=np.asarray(snap["seqs"], np.int64))


def run_summary(cfg: dict[str, Any], terrain_path: Path) -> dict[str, Any]:
    """One in-process mission → its summary (the fields of DESIGN §3.5)."""
    from isobath.summary import build_summary
    t0 = time.monotonic()
    res = InProcessMission(cfg, Terrain.load(terrain_path)).run()
    f = as_follower(res)
    s = build_summary(cfg, f, snapshot_msg(res["snapshot"]), terrain_path,
                      time.monotonic() - t0, {})
    s["segments"] = len(res["segments"])
    return s
