"""Planner node: a replica of the retained samples, one epoch per step, the segment out.

Lockstep: epoch k+1 is planned when waypoint k is reached and the mapping watermark has
caught up with the arrival time, on exactly the samples with t ≤ arrival. Other clocks:
epoch k+1 is planned as soon as the vehicle accepts segment k (it plans ahead while the
vehicle drives), so the next segment is there before the vehicle arrives.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np

from common.bus import Runtime
from common.gp import SampleSet
from proto import keys
from proto import messages as msg
from services.planner.engine import RecedingHorizon, prefix_set

log = logging.getLogger("isobath.planner")
RESEND_S = 2.0
# lockstep: if the watermark has not reached an arrival this long (wall) after it, the DVL
# stream is gone (a fault); plan anyway on what is there, counted, so the vehicle goes on
WATERMARK_STALL_S = 15.0


class PlannerNode:
    def __init__(self, cfg: dict[str, Any], planner_kind: str | None = None) -> None:
        self.cfg = cfg
        self.vehicle = cfg["mission"]["vehicle"]
        self.lockstep = cfg["sim"]["clock"] == "lockstep"
        self.rh = RecedingHorizon(cfg, planner_kind)
        self.steps = self.rh.steps
        self.speed = float(cfg["vehicle"]["speed"])
        self.depth = float(cfg["vehicle"]["depth"])
        self.step_len = float(cfg["planner"]["step"])
        self.samples = SampleSet(cfg["gp"]["retain_distance"])
        self.last_seq = 0
        self.watermark_t = -math.inf
        self.arrivals: dict[int, float] = {}
        self._arrival_wall: dict[int, float] = {}
        self.accepted: set[int] = set()
        self.final = False
        self.gateway_alive = False
        self.seq = 0
        self.segments: dict[int, msg.Segment] = {}
        self._last_sent_wall = 0.0
        self.vehicle_time: float | None = None
        self.counters: dict[str, int] = {}

    def _count(self, k: str, n: int = 1) -> None:
        self.counters[k] = self.counters.get(k, 0) + n

    def start(self, rt: Runtime) -> None:
        self.rt = rt
        v = self.vehicle
        self.pub_segment = rt.publisher(keys.plan_segment(v))
        self.pub_epoch = rt.publisher(keys.plan_epoch(v))
        self.pub_bound = rt.publisher(keys.plan_bound(v))
        # one subscriber: samples always precede the watermark that counts them
        rt.subscribe_ordered(keys.map_streams(v), {keys.map_samples(v): self.on_sample,
                                                   keys.map_watermark(v): self.on_watermark})
        rt.subscribe(keys.vehicle_event(v), self.on_event)
        rt.liveliness_subscribe(keys.health("gateway", v), self.on_gateway_alive)
        self._resync()

    # -- replica --------------------------------------------------------------------------
    def on_sample(self, key: str, payload: bytes) -> None:
        s = self.rt.decode(msg.Sample, payload, key)
        if s is None:
            return
        if s.seq <= self.last_seq:
            self._count("sample_duplicates")
            return
        if s.seq != self.last_seq + 1:
            self._count("sample_gaps")
            log.warning("sample gap: got %d after %d; resyncing from snapshot", s.seq,
                        self.last_seq)
            self._resync()
            if s.seq != self.last_seq + 1:
                return
        self.samples.extend_retained(np.array([[s.north, s.east]]), np.array([s.depth]),
                                     np.array([s.t]))
        self.last_seq = s.seq

    def _resync(self) -> None:
        """Fill the replica from the mapping snapshot (samples after our last seq)."""
        req = msg.SnapshotRequest(after=self.last_seq).encode()
        try:
            replies = self.rt.session.get(keys.map_snapshot(self.vehicle), payload=req,
                                          timeout=2.0)
            for r in replies:
                if r.ok is None:
                    continue
                snap = self.rt.decode(msg.Snapshot, r.ok.payload.to_bytes(), "snapshot")
                if snap is None or snap.seqs is None:
                    continue
                order = np.argsort(snap.seqs)
                for i in order:
                    sq = int(snap.seqs[i])
                    if sq == self.last_seq + 1:
                        self.samples.extend_retained(snap.points[i:i + 1], snap.depths[i:i + 1],
                                                     snap.times[i:i + 1])
                        self.last_seq = sq
                self._count("resyncs")
        except Exception as e:  # the mapping service may not be up yet
            log.info("snapshot unavailable: %s", e)

    def on_watermark(self, key: str, payload: bytes) -> None:
        w = self.rt.decode(msg.Watermark, payload, key)
        if w is None:
            return
        self.watermark_t = max(self.watermark_t, w.t)
        self.vehicle_time = self.watermark_t
        if w.seq > self.last_seq:
            # samples precede their watermark on the same publisher session: a watermark
            # ahead of the replica means samples were lost (e.g. mapping restarted)
            self._count("watermark_ahead")
            self._resync()
            self._wanted_seq = w.seq
        self._progress()

    def on_gateway_alive(self, key: str, alive: bool) -> None:
        self.gateway_alive = alive
        self._progress()

    def on_event(self, key: str, payload: bytes) -> None:
        e = self.rt.decode(msg.VehicleEvent, payload, key)
        if e is None:
            return
        seg = self.segments.get(e.seq) if e.seq is not None else None
        if e.kind == "segment_reached" and seg is not None:
            self.arrivals[seg.step] = e.t
            self._arrival_wall[seg.step] = time.monotonic()
        elif e.kind == "segment_accepted" and seg is not None:
            self.accepted.add(seg.step)
        elif e.kind == "mission_complete":
            self.final = True
        elif e.kind == "segment_rejected":
            self._count("segments_rejected")
            log.error("vehicle rejected segment %s: %s", e.seq, e.detail)
        self._progress()

    # -- the work -------------------------------------------------------------------------
    def _can_plan(self, k: int) -> bool:
        if k >= self.steps or not self.gateway_alive:
            return False
        if k == 0:
            return True
        if self.lockstep:
            a = self.arrivals.get(k - 1)
            if a is None:
                return False
            if self.watermark_t >= a and self.last_seq >= getattr(self, "_wanted_seq", 0):
                return True
            if time.monotonic() - self._arrival_wall[k - 1] > WATERMARK_STALL_S:
                self._count("watermark_stalls")
                log.error("watermark stuck at %.2f < arrival %.2f: planning step %d anyway",
                          self.watermark_t, a, k)
                return True
            return False
        return (k - 1) in self.accepted

    def _progress(self) -> None:
        k = self.rh.next_epoch
        if self._can_plan(k):
            self._plan(k)
        self._account()

    def _plan(self, k: int) -> None:
        data = self.samples
        if self.lockstep and k > 0:
            data = prefix_set(self.samples, self.arrivals[k - 1], self.samples_retain)
        out = self.rh.plan(k, data, time.perf_counter, wall_deadline=not self.lockstep)
        t = self.arrivals.get(k - 1, 0.0) if k > 0 else 0.0
        if not self.lockstep:
            t = max(t, self.watermark_t if math.isfinite(self.watermark_t) else 0.0)
        self.seq += 1
        dur = self.step_len / self.speed
        seg = msg.Segment(seq=self.seq, step=k, t=t, start=(out.root[1], out.root[2]),
                          end=(out.next_state[1], out.next_state[2]),
                          heading=out.next_state[0], speed=self.speed, depth=self.depth,
                          valid_until=t + 3.0 * dur + 60.0, final=(k == self.steps - 1))
        self.segments[seg.seq] = seg
        rec = dict(out.record)
        rec.update(t=t, segment=seg.seq)
        self.pub_epoch.put(msg.Epoch(**rec).encode())
        self.pub_segment.put(seg.encode())
        self._last_sent_wall = time.monotonic()
        log.info("epoch %d: %s value %.3f (lawnmower %.3f) in %.3f s", k, self.rh.kind,
                 rec["chosen_value"], rec["lawnmower_value"], rec["plan_time_s"])

    @property
    def samples_retain(self) -> float:
        return float(self.cfg["gp"]["retain_distance"])

    def _account(self) -> None:
        while True:
            k = len(self.rh.bounds)
            if k >= self.steps or not self.rh.bound_ready(k, self.watermark_t, self.arrivals,
                                                          self.final):
                return
            if k == self.steps - 1:
                data = self.samples
            else:
                data = prefix_set(self.samples, self.arrivals[k] + self.rh.delay,
                                  self.samples_retain)
            rec = self.rh.account(k, data)
            self.pub_bound.put(msg.Bound(t=self.arrivals[k], **rec).encode())

    def tick(self) -> None:
        # a segment not yet accepted is re-published (the gateway drops duplicates by seq)
        if self.seq and self.segments[self.seq].step not in self.accepted and not self.final:
            if time.monotonic() - self._last_sent_wall > RESEND_S:
                self._count("segment_republished")
                self.pub_segment.put(self.segments[self.seq].encode())
                self._last_sent_wall = time.monotonic()
        self._progress()

    def close(self) -> None:
        pass
