"""The receding-horizon driver (pure): one epoch per step with a registered planner over the
GP map, the segment it sends, the realized reward and the certified bound, the vehicle's
progress, the state journal and the restore from it (docs/design.md §4.5).

The planner node and the in-process mission drive this same object, so a lockstep
distributed run equals the in-process run of the same cores. Time is an argument: `now`
(a clock for the planning budget) and `wall` (monotonic seconds, for the stall rules).
Epoch k plans from the root s_k (s_0 = the start); step k is the segment s_k → s_k+1, and
`arrivals[k]` is the vehicle time it reached s_k+1. The bound record of step k also carries
the per-step condition of Prop. 4.2's proof (docs/guarantee.md), so it waits for epoch k+1.
Ready-to-plan rules: docs/design.md §4.1; journal records and their fsync order: §3.5.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from domain import fallback, model_fit
from domain.area import Area
from domain.config import MissionConfig, gp_model
from domain.gp import LocalGP, SampleSet
from domain.objective import GPObjective, ambiguity
from domain.objective import warm_up as objective_warm_up
from proto import messages as msg
from proto.schema import ProtoError
from services.planner.core import Budget, Path, PlanResult, State, make_planner
from services.planner.core import warm_up as geometry_warm_up
from services.planner.core.stall import contingency_taken

log = logging.getLogger("isobath.planner")

# lockstep: if the watermark has not reached an arrival this long (wall) after it, the DVL
# stream is gone (a fault); plan anyway on what is there, counted, so the vehicle goes on
WATERMARK_STALL_S = 15.0
# a segment is valid for three times its driving time plus this margin (vehicle seconds)
SEGMENT_MARGIN_S = 60.0

READY = "ready"
WATERMARK_STALL = "watermark stall"


def prefix_set(samples: SampleSet, t_max: float, retain_distance: float) -> SampleSet:
    """The samples with t ≤ t_max (samples are in time order) as a new SampleSet."""
    times = np.asarray(samples.times)
    m = int(np.searchsorted(times, t_max, side="right"))
    out = SampleSet(retain_distance)
    if m:
        out.extend_retained(np.asarray(samples.points)[:m], np.asarray(samples.depths)[:m],
                            times[:m])
    return out


def records_request_problem(payload: bytes) -> str | None:
    """Why a `plan/records` query payload is bad (not a RecordsRequest), or None (empty is
    the default request)."""
    try:
        if payload:
            msg.RecordsRequest.decode(payload)
    except ProtoError as e:
        return str(e)
    return None


class StateJournal(Protocol):
    """What the driver needs of its journal (common.records.Journal)."""

    def replay(self) -> Iterator[dict[str, Any]]: ...

    def append(self, kind: str, *, sync: bool = False, **fields: Any) -> None: ...


@dataclass
class Planned:
    """What one epoch publishes: its record (the Epoch message fields without t/segment),
    its Epoch payload and the Segment it sends."""
    record: dict[str, Any]
    epoch: bytes
    segment: msg.Segment


class RecedingHorizon:
    """The driver of one mission (`cfg`: its [mission], [objective], [planner], [gp],
    [prior], [area] and [vehicle]); `lockstep`: the [sim] clock is lockstep (the in-process
    mission always is)."""

    def __init__(self, cfg: MissionConfig, lockstep: bool = True) -> None:
        pl, veh = cfg.planner, cfg.vehicle
        self.kind = pl.kind
        self.vehicle = cfg.mission.vehicle
        self.steps = cfg.mission.steps
        self.level = cfg.mission.level
        self.beta = cfg.objective.beta
        self.confidence = cfg.objective.confidence
        self.delay = pl.sample_delay_s
        # the fallback's footprint (domain.fallback): a single beam's soundings are on the track
        self.on_track = cfg.sensor.kind == "single-beam"
        self.params, self.prior = gp_model(cfg)
        # the map's models by valid_from_seq (0: the mission file's), [gp] adapt "ml"
        self.adapt = cfg.gp.adapt == "ml"
        self.models = {0: (self.params, self.prior)}
        self.retain = cfg.gp.retain_distance
        self.area = Area(np.asarray(cfg.area.polygon, float))
        self.seed = pl.seed
        self.budget = pl.budget
        self.planner = make_planner(
            self.kind, horizon=pl.horizon, step=pl.step, actions_deg=list(pl.actions_deg),
            budget=pl.budget, exploration=pl.exploration)
        self.deadline_s = pl.deadline_s
        self.speed, self.depth = veh.speed, veh.depth
        self.segment_s = pl.step / self.speed     # driving time of one segment
        self.lockstep = lockstep
        # compile the kernels, or load them from numba's disk cache (__pycache__), before the
        # first epoch: ~15 s the first time in a fresh checkout, ~0.3 s afterwards
        geometry_warm_up()
        objective_warm_up()
        n, e, hdeg = veh.start
        self.states: list[tuple[float, float, float]] = [(math.radians(hdeg), n, e)]
        self.prev: PlanResult | None = None
        self.lawnmower_values: dict[int, float] = {}
        self.a_before: dict[int, float] = {}
        self.realized: dict[int, float] = {}
        self.bounds: list[dict[str, Any]] = []
        self.epochs: list[dict[str, Any]] = []
        # the vehicle's progress (from its events) and what was published
        self.arrivals: dict[int, float] = {}
        self.arrival_wall: dict[int, float] = {}    # when each arrival was learnt (wall)
        self.accepted: set[int] = set()
        self.taken: dict[int, tuple[float, float, float]] = {}  # contingency: step -> its end
        self.final = False
        self.seq = 0
        self.segments: dict[int, msg.Segment] = {}
        self.epoch_payloads: dict[int, bytes] = {}  # by segment seq
        self.bound_payloads: list[bytes] = []
        self.journal: StateJournal | None = None
        self.counters: Counter[str] = Counter()

    @property
    def next_epoch(self) -> int:
        return len(self.epochs)

    @property
    def done(self) -> bool:
        return len(self.bounds) >= self.steps

    # -- planning -----------------------------------------------------------------------
    def ready_to_plan(self, watermark_t: float, replica_complete: bool, gateway_alive: bool,
                      wall: float) -> str | None:
        """READY or WATERMARK_STALL if the next epoch can be planned now, else None (see
        the module docstring). `replica_complete`: the sample replica holds every seq the
        watermarks announced."""
        k = self.next_epoch
        while k in self.taken:      # its epoch first (plan_taken), then the next is sent
            if watermark_t < self.arrivals.get(k - 1, math.inf):
                return None
            k += 1
        if k >= self.steps or not gateway_alive:
            return None
        if k == 0:
            return READY
        if self.lockstep:
            a = self.arrivals.get(k - 1)
            if a is None:
                return None
            if watermark_t >= a and replica_complete:
                return READY
            if wall - self.arrival_wall[k - 1] > WATERMARK_STALL_S:
                self.counters["watermark_stalls"] += 1
                log.error("watermark stuck at %.2f < arrival %.2f: planning step %d anyway",
                          watermark_t, a, k)
                return WATERMARK_STALL
            return None
        if k == 1:
            return READY if 0 in self.accepted else None
        return READY if (k - 2) in self.arrivals else None

    def plan_next(self, samples: SampleSet, watermark_t: float,
                  now: Callable[[], float]) -> Planned:
        """Plan the next epoch on the replica `samples` (lockstep: the samples with t ≤ the
        root's arrival), build its segment, journal both (fsynced) before returning them."""
        self.plan_taken(samples, watermark_t, now)
        k = self.next_epoch
        if self.lockstep and k > 0:
            samples = prefix_set(samples, self.arrivals[k - 1], self.retain)
        rec = self.plan(k, samples, now, wall_deadline=not self.lockstep)
        t = self.arrivals.get(k - 1, 0.0) if k > 0 else 0.0
        if not self.lockstep:
            t = max(t, watermark_t if math.isfinite(watermark_t) else 0.0)
        seg = self.segment(k, self.states[k], self.states[k + 1], t)
        epoch = msg.Epoch(**rec, t=t, segment=seg.seq).encode()
        self.epoch_payloads[seg.seq] = epoch
        prev = self.prev
        self._journal("epoch", sync=True, epoch=epoch, segment=seg.encode(),
                      a_before=self.a_before[k], horizon=int(getattr(prev, "horizon", 0)),
                      complete=bool(getattr(prev, "complete", True)))
        return Planned(rec, epoch, seg)

    def plan_taken(self, samples: SampleSet, watermark_t: float,
                   now: Callable[[], float]) -> None:
        """Plan the epochs of steps the contingency drove (their bounds need them) once their
        root's data is there, with the driven next state; journaled, sent to no one."""
        while (k := self.next_epoch) in self.taken and watermark_t >= self.arrivals.get(
                k - 1, math.inf):
            rec = self.plan(k, prefix_set(samples, self.arrivals[k - 1], self.retain)
                            if self.lockstep else samples, now)
            epoch = msg.Epoch(**rec, t=self.arrivals[k - 1], segment=self.seq).encode()
            self._journal("epoch", sync=True, epoch=epoch, segment=None,
                          a_before=self.a_before[k])

    def adopt(self, k: int, state: tuple[float, float, float]) -> None:
        """The contingency drove step k to `state`: epochs planned for step k on, unless
        from there (≤ 1 m: the gateway takes them), are dropped, k planned again so."""
        self.taken[k] = state
        if k < len(self.epochs) and math.dist(self.states[k + 1][1:], state[1:]) > 1.0:
            del self.epochs[k:], self.states[k + 1:]
            self.lawnmower_values = {j: v for j, v in self.lawnmower_values.items() if j < k}
            self.a_before = {j: v for j, v in self.a_before.items() if j < k}
            self.prev = None

    def segment(self, k: int, root: tuple[float, float, float],
                nxt: tuple[float, float, float], t: float) -> msg.Segment:
        """The segment of step k (root → next state) sent at vehicle time t, with the next
        seq; valid for three times its driving time plus SEGMENT_MARGIN_S."""
        self.seq += 1
        seg = msg.Segment(seq=self.seq, step=k, t=t, start=(root[1], root[2]),
                          end=(nxt[1], nxt[2]), heading=nxt[0], speed=self.speed,
                          depth=self.depth, valid_until=t + 3.0 * self.segment_s
                          + SEGMENT_MARGIN_S, final=(k == self.steps - 1))
        self.segments[seg.seq] = seg
        return seg

    def plan(self, k: int, samples: SampleSet, now: Callable[[], float],
             wall_deadline: bool = False) -> dict[str, Any]:
        """Plan epoch k on `samples` (the data at the root's time): its record. The budget is
        [planner] budget iterations; with `wall_deadline` also at most deadline_s of
        `now()` (never in lockstep: that would make the result depend on compute speed)."""
        assert k == self.next_epoch, f"epoch {k} planned out of order"
        root = self.states[k]
        model_seq = max(s for s in self.models if s <= len(samples))   # seqs 1..len(samples)
        gp = LocalGP(*self.models[model_seq], samples)
        objective = GPObjective(gp, self.level, self.beta)
        rng = np.random.default_rng([self.seed, k])
        t0 = now()
        budget = Budget(iterations=self.budget, seconds=self.deadline_s, now=now) \
            if wall_deadline else Budget(iterations=self.budget)
        res = self.planner.plan(State(*root), k, self.steps, objective, self.area, self.prev,
                                rng, budget)
        plan_time = now() - t0
        self.prev = None if k in self.taken else res     # a plan not driven is no incumbent
        nxt = self.taken.get(k, tuple(res.path[0]))
        self.states.append(nxt)
        self.lawnmower_values[k] = float(res.lawnmower_value)
        self.a_before[k] = self._ambiguity(gp, nxt)
        rec = {
            "step": k, "root": list(root), "planner": self.kind, "horizon": len(res.path),
            "chosen_value": float(res.chosen_value),
            "remainder_value": None if res.remainder_value is None
            else float(res.remainder_value),
            "lawnmower_value": float(res.lawnmower_value), "iterations": int(res.iterations),
            "plan_time_s": float(plan_time),
            "path": res.path.states.copy(),
            "terminal": res.terminal.states.copy(),
            "mission_steps": self.steps,
            "model_seq": model_seq if self.adapt else None,
            **self._fallback(k, root, gp, objective, res),
        }
        self.epochs.append(rec)
        return rec

    def _fallback(self, k: int, root: tuple[float, float, float], gp: LocalGP,
                  objective: GPObjective, res: PlanResult) -> dict[str, float]:
        """Epoch k's fallback statement (docs/guarantee.md §6): the expected realized reward
        of flying the planner's fallback path from s_k, its sd and the lower bound at
        [objective] confidence, on epoch k's data."""
        path = self.planner.fallback(State(*root), k, self.steps, objective, self.area, res)
        st = fallback.statement(gp, self.level, self.beta,
                                np.vstack([[root[1], root[2]], path.points]),
                                lead=self.delay * self.speed, on_track=self.on_track)
        return {"fallback_expected": st.expected, "fallback_sd": st.sd,
                "fallback_bound": st.bound(self.confidence)}

    def _ambiguity(self, gp: LocalGP, state: tuple[float, float, float]) -> float:
        mu, sd = gp.predict(np.array([[state[1], state[2]]]))
        return max(float(ambiguity(mu, sd, self.level, self.beta)[0]), 0.0)

    def add_model(self, m: msg.MapModel) -> bool:
        """A map model from mapping (idempotent by valid_from_seq; journaled): epochs whose
        data reaches its seq plan with it (the newest such), and their steps' realized
        rewards are accounted with it. True if it was new."""
        if m.valid_from_seq in self.models:
            return False
        self.models[m.valid_from_seq] = model_fit.apply(self.params, self.prior, m)
        self._journal("model", model=m.encode())
        return True

    def pending_segment(self) -> msg.Segment | None:
        """The last segment, while the vehicle has not accepted it (to be sent again)."""
        if not self.seq or self.final or self.segments[self.seq].step in self.accepted:
            return None
        return self.segments[self.seq]

    # -- the vehicle's progress ---------------------------------------------------------
    def on_event(self, e: msg.VehicleEvent, wall: float) -> bool:
        """Apply one vehicle event (idempotent; `e.seq` names our segment); True if it told
        us something new (journaled)."""
        kind = e.kind
        seg = self.segments.get(e.seq) if e.seq is not None else None
        for k, state in contingency_taken(e, self.epoch_payloads):
            if k not in self.taken:
                self.adopt(k, state)
                self._journal("contingency", step=k, state=list(state))
        step = seg.step if seg is not None else e.step if e.step in self.taken else None
        if kind == "segment_reached" and step is not None and step not in self.arrivals:
            self.arrivals[step] = e.t
            self.arrival_wall[step] = wall
            self._journal("arrival", step=step, t=e.t)
            return True
        if kind == "segment_accepted" and step is not None and step not in self.accepted:
            self.accepted.add(step)
            self._journal("accepted", step=step)
            return True
        if kind == "mission_complete" and not self.final:
            self.final = True
            self._journal("final")
            return True
        if kind == "segment_rejected":
            self.counters["segments_rejected"] += 1
            log.error("vehicle rejected segment %s: %s", e.seq, e.detail)
        return False

    def shift_wall(self, frozen: float) -> None:
        """The process was frozen this long (wall): that is not the watermark's fault."""
        for k in self.arrival_wall:
            self.arrival_wall[k] += frozen

    # -- reward accounting --------------------------------------------------------------
    def bound_ready(self, k: int, watermark_t: float) -> bool:
        """Can the bound record of executed step k be computed now? It needs epoch k+1
        (its B_l(s_k+1) and its remainder R_k+1) unless k is the last step."""
        if k in self.realized or k not in self.arrivals or k not in self.a_before:
            return False
        if k + 1 < self.steps and (k + 1 not in self.lawnmower_values
                                   or k + 1 >= len(self.epochs)):
            return False
        if k == self.steps - 1:
            return self.final and watermark_t >= self.arrivals[k]
        return watermark_t >= self.arrivals[k] + self.delay

    def account_ready(self, samples: SampleSet, watermark_t: float,
                      publish: Callable[[bytes], None] | None = None,
                      now: Callable[[], float] = lambda: 0.0) -> int:
        """Compute every bound record that is ready, in order, on the replica `samples`
        (after the epochs of steps the contingency drove: `plan_taken`, timed by `now`);
        each Bound payload goes to `publish`, then to the journal. Returns how many."""
        self.plan_taken(samples, watermark_t, now)
        n = 0
        while not self.done and self.bound_ready(k := len(self.bounds), watermark_t):
            data = samples if k == self.steps - 1 else prefix_set(
                samples, self.arrivals[k] + self.delay, self.retain)
            rec = self.account(k, data)
            payload = msg.Bound(t=self.arrivals[k], **rec).encode()
            self.bound_payloads.append(payload)
            if publish is not None:
                publish(payload)
            self._journal("bound", rec=dict(rec), bound=payload)
            n += 1
        return n

    def account(self, k: int, samples_after: SampleSet) -> dict[str, Any]:
        """The bound record of step k; `samples_after` = the samples of t ≤ arrival + delay."""
        gp = LocalGP(*self.models[self.epochs[k].get("model_seq") or 0], samples_after)
        r = self.a_before[k] - self._ambiguity(gp, self.states[k + 1])
        self.realized[k] = r
        cum = (self.bounds[-1]["cumulative_reward"] if self.bounds else 0.0) + r
        btg = self.lawnmower_values.get(k + 1, 0.0) if k + 1 < self.steps else 0.0
        prev_cert = self.bounds[-1]["certified_bound"] if self.bounds else \
            self.lawnmower_values[0]
        rec = {"step": k, "realized_reward": r, "cumulative_reward": cum,
               "bound_to_go": btg, "certified_bound": max(prev_cert, cum + btg),
               **self.condition(k, r), **self.announce(k, cum)}
        self.bounds.append(rec)
        return rec

    def condition(self, k: int, realized: float) -> dict[str, float | None]:
        """The per-step condition of Prop. 4.2's proof for step k (docs/guarantee.md):
        V_k = epoch k's chosen_value, R_k+1 = epoch k+1's remainder_value (0 after the last
        step; None when epoch k+1 has no remainder) and the margin r_k + R_k+1 − V_k."""
        v = float(self.epochs[k]["chosen_value"])
        rem: float | None = 0.0
        if k + 1 < self.steps:
            rv = self.epochs[k + 1]["remainder_value"] if k + 1 < len(self.epochs) else None
            rem = None if rv is None else float(rv)
        return {"chosen_value": v, "remainder_next": rem,
                "condition_margin": None if rem is None else realized + rem - v}

    def announce(self, k: int, cumulative: float) -> dict[str, float | None]:
        """The bound announced after step k (docs/guarantee.md §6): J_k+1 = `cumulative` plus
        epoch k+1's fallback bound, and its sd (after the last step: J_L, sd 0); None when
        epoch k+1 has no fallback statement (planned before it existed)."""
        if k + 1 >= self.steps:
            return {"announced_bound": cumulative, "announced_sd": 0.0}
        ep = self.epochs[k + 1]
        fb = ep.get("fallback_bound")
        return {"announced_bound": None if fb is None else cumulative + float(fb),
                "announced_sd": ep.get("fallback_sd")}

    def records(self) -> msg.Records:
        """What was published so far (the plan/records reply)."""
        return msg.Records(
            epochs=[self.epoch_payloads[sq] for sq in sorted(self.epoch_payloads)],
            bounds=list(self.bound_payloads),
            segments=[self.segments[sq].encode() for sq in sorted(self.segments)])

    # -- state journal ------------------------------------------------------------------
    def header(self) -> dict[str, Any]:
        return {"vehicle": self.vehicle, "steps": self.steps, "planner": self.kind,
                "seed": self.seed, "lockstep": self.lockstep}

    def use_journal(self, journal: StateJournal, wall: float) -> int:
        """Restore from what `journal` holds, then journal every
        decision into it. Returns the number of records restored."""
        records = list(journal.replay())
        self.restore(records, wall)
        if not records:
            journal.append("mission", sync=True, **self.header())
        self.journal = journal
        return len(records)

    def _journal(self, kind: str, sync: bool = False, **fields: Any) -> None:
        if self.journal is not None:
            self.journal.append(kind, sync=sync, **fields)

    def restore(self, records: Iterable[dict[str, Any]], wall: float = 0.0) -> None:
        """Rebuild the driver from a state journal's records (a fresh driver only)."""
        it = iter(records)
        head = next(it, None)
        if head is None:
            return
        want = self.header()
        if head.get("k") != "mission" or {k: head.get(k) for k in want} != want:
            raise RuntimeError(f"planner state file belongs to another mission: {head} "
                               f"(this one: {want})")
        for r in it:
            kind = r.get("k")
            if kind == "epoch":
                self._restore_epoch(r)
            elif kind == "bound":
                rec = dict(r["rec"])
                if int(rec["step"]) != len(self.bounds):
                    raise RuntimeError(f"planner state: bound {rec['step']} out of order")
                if "condition_margin" not in rec:       # journaled before these fields
                    rec.update(self.condition(int(rec["step"]),
                                              float(rec["realized_reward"])))
                if "announced_bound" not in rec:
                    rec.update(self.announce(int(rec["step"]), float(rec["cumulative_reward"])))
                self.bounds.append(rec)
                self.bound_payloads.append(r["bound"])
                self.realized[int(rec["step"])] = float(rec["realized_reward"])
            elif kind == "model":
                self.add_model(msg.MapModel.decode(r["model"]))
            elif kind == "arrival":
                self.arrivals[int(r["step"])] = float(r["t"])
            elif kind == "accepted":
                self.accepted.add(int(r["step"]))
            elif kind == "contingency":
                self.adopt(int(r["step"]), tuple(map(float, r["state"])))
            elif kind == "final":
                self.final = True
        self.arrival_wall = {k: wall for k in self.arrivals}
        self.counters["state_restored_epochs"] += self.next_epoch

    def _restore_epoch(self, r: dict[str, Any]) -> None:
        ep = msg.Epoch.decode(r["epoch"])
        if ep.step != self.next_epoch:
            raise RuntimeError(f"planner state: epoch {ep.step} out of order")
        path = Path(ep.path)
        term = Path(ep.terminal if ep.terminal is not None else ())
        self.epochs.append({f.name: getattr(ep, f.name) for f in msg.Epoch.FIELDS
                            if f.name not in ("t", "segment")})
        self.states.append(self.taken.get(ep.step, tuple(path[0])))
        self.lawnmower_values[ep.step] = float(ep.lawnmower_value)
        self.a_before[ep.step] = float(r["a_before"])
        self.prev = None if ep.step in self.taken else PlanResult(
            path=path, chosen_value=float(ep.chosen_value),
            remainder_value=None if ep.remainder_value is None else float(ep.remainder_value),
            lawnmower_value=float(ep.lawnmower_value),
            terminal=term, iterations=int(ep.iterations),
            horizon=int(r.get("horizon", len(path))), complete=bool(r.get("complete", True)))
        if r.get("segment") is None:        # a step the contingency drove: nothing sent
            return
        seg = msg.Segment.decode(r["segment"])
        self.segments[seg.seq] = seg
        self.epoch_payloads[seg.seq] = r["epoch"]
        self.seq = seg.seq
