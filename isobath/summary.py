"""The mission folder's `summary.json` (docs/design.md §3.5) and report, from the bus."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from domain.area import Area
from domain.config import MissionConfig, gp_model
from domain.gp import LocalGP, SampleSet
from domain.isobath import isobath_accuracy
from domain.model_fit import model_for
from sim.terrain import Terrain

HYPOTHESIS_TOL = 1e-9
#: a per-step margin counts as a violation below −GUARANTEE_TOL (rounding: docs/guarantee.md)
GUARANTEE_TOL = 1e-9
ACCURACY_GRID_M = 5.0


def posterior_grid(cfg: MissionConfig, points: np.ndarray, depths: np.ndarray,
                   times: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Prior and posterior mean/std on an ACCURACY_GRID_M grid over the area (NaN outside);
    the posterior with the map's model for these samples ([gp] adapt: `model_for`)."""
    params, prior = gp_model(cfg)
    north, east, mask = Area(cfg.area.polygon).grid(ACCURACY_GRID_M)
    nn, ee = np.meshgrid(north, east, indexing="ij")
    q = np.column_stack([nn[mask], ee[mask]])
    ss = SampleSet(params.retain_distance)
    if len(depths):
        ss.extend_retained(np.asarray(points, float), np.asarray(depths, float),
                           np.asarray(times if times is not None else np.zeros(len(depths))))
    mean_q, std_q = LocalGP(*model_for(params, prior, points, depths), ss).predict(q)
    out = {"north": north, "east": east, "mask": mask}
    for name, vals in (("mean", mean_q), ("std", std_q), ("prior", prior(q))):
        g = np.full(mask.shape, np.nan)
        g[mask] = vals
        out[name] = g
    return out


def true_grid(terrain: Terrain, north: np.ndarray, east: np.ndarray) -> np.ndarray:
    nn, ee = np.meshgrid(north, east, indexing="ij")
    return terrain.depth_at(np.column_stack([nn.ravel(), ee.ravel()])).reshape(nn.shape)


def stats(xs: list[float]) -> dict[str, float | None]:
    if not xs:
        return {"median": None, "p95": None, "max": None}
    a = np.asarray(xs, float)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max())}


def hypotheses(epochs: list[Any]) -> tuple[bool, list[dict[str, Any]]]:
    """Prop. 4.2's hypotheses at every epoch: chosen ≥ remainder and chosen ≥ lawnmower, on
    the planner's own numbers. This is the incumbent rule (start from the better of the two,
    replace only by something better): true by construction for mcts-tr and exhaustive, so
    it is no evidence that the bound holds (see `guarantee`, docs/guarantee.md)."""
    fails = []
    for e in epochs:
        rem_ok = e.remainder_value is None or e.chosen_value >= e.remainder_value - HYPOTHESIS_TOL
        lm_ok = e.chosen_value >= e.lawnmower_value - HYPOTHESIS_TOL
        if not (rem_ok and lm_ok):
            fails.append({"step": e.step, "chosen": e.chosen_value,
                          "remainder": e.remainder_value, "lawnmower": e.lawnmower_value})
    return not fails, fails


def mission_length(epochs: list[Any], steps: int) -> int:
    """L: the epoch records' mission_steps (0 in old records), else `steps`."""
    return next((int(e.mission_steps) for e in epochs if getattr(e, "mission_steps", 0)),
                int(steps))


def condition_margins(epochs: list[Any], bounds: list[Any], steps: int
                      ) -> list[float | None]:
    """Per bound record k: m_k = r_k + R_k+1 − V_k (docs/guarantee.md; R_L = 0), or None
    when a term is missing (an epoch not logged, or a remainder_value that is null)."""
    ep = {int(e.step): e for e in epochs}
    last = mission_length(epochs, steps) - 1
    out: list[float | None] = []
    for b in bounds:
        k = int(b.step)
        nxt = ep.get(k + 1)
        rem = 0.0 if k >= last else None if nxt is None else nxt.remainder_value
        out.append(None if k not in ep or rem is None
                   else b.realized_reward + rem - ep[k].chosen_value)
    return out


def announced(epochs: list[Any], bounds: list[Any], length: int, final: float | None
              ) -> list[dict[str, Any]]:
    """The bounds announced at steps 0, L/4, L/2, 3L/4 (docs/guarantee.md §6): A_0 = epoch 0's
    fallback_bound, A_j = bound record j−1's announced_bound (None where not recorded), their
    sd, and whether the final realized J_L >= A_j."""
    ep = {int(e.step): e for e in epochs}
    bd = {int(b.step): b for b in bounds}
    out = []
    for j in dict.fromkeys((0, length // 4, length // 2, 3 * length // 4)):
        rec, name = (ep.get(0), "fallback") if j == 0 else (bd.get(j - 1), "announced")
        a = getattr(rec, f"{name}_bound", None)
        out.append({"step": j, "bound": a, "sd": getattr(rec, f"{name}_sd", None),
                    "held": None if a is None or final is None else bool(final >= a)})
    return out


def guarantee(epochs: list[Any], bounds: list[Any], steps: int) -> dict[str, Any]:
    """What holds of the lower bound in this mission, from its epoch and bound records;
    `steps`: the mission's length if the records do not carry it. The fields are those of
    summary.json's `guarantee` in docs/guarantee.md."""
    epochs = sorted(epochs, key=lambda e: e.step)
    bounds = sorted(bounds, key=lambda b: b.step)
    length = mission_length(epochs, steps)
    margins = condition_margins(epochs, bounds, steps)
    known = [m for m in margins if m is not None]
    ep = {int(e.step): e for e in epochs}
    e0 = ep.get(0)
    b0 = None if e0 is None else float(e0.lawnmower_value)
    v0 = None if e0 is None else float(e0.chosen_value)
    final = float(bounds[-1].cumulative_reward) if bounds else None
    cert = float(bounds[-1].certified_bound) if bounds else None
    complete = [int(b.step) for b in bounds] == list(range(length))
    all_known = bool(margins) and len(known) == len(margins)
    incumbent, _ = hypotheses(epochs)
    rems = [ep[k].remainder_value if k in ep else None for k in range(1, len(bounds))]
    slack = None if any(r is None for r in rems) or not all_known \
        else sum((ep[k].chosen_value - r for k, r in enumerate(rems, start=1)), 0.0)
    # the two parts of the incumbent rule the identity uses: V_k >= R_k (k >= 1), V_0 >= B_0
    rem_rule = all(r is None or ep[k].chosen_value >= r - HYPOTHESIS_TOL
                   for k, r in enumerate(rems, start=1))
    v0_rule = v0 is not None and b0 is not None and v0 >= b0 - HYPOTHESIS_TOL
    total = sum(known) if known else None
    viol = sum(1 for m in known if m < -GUARANTEE_TOL)

    def diff(a: float | None, b: float | None) -> float | None:
        return None if a is None or b is None else a - b

    return {
        "holds": None if final is None or b0 is None else bool(final >= b0),
        "telescoping_holds": bool(all_known and viol == 0) if margins else None,
        "identity_implies_bound": bool(complete and slack is not None and rem_rule
                                       and v0_rule and total is not None
                                       and total >= -GUARANTEE_TOL),
        "incumbent_rule_held": incumbent,
        "remainder_rule_held": rem_rule,
        "initial_value_ge_bound": v0_rule,
        "per_step_checked": len(known),
        "per_step_unknown": len(margins) - len(known),
        "per_step_violations": viol,
        "per_step_worst_margin": min(known) if known else None,
        "per_step_total_shortfall": sum(min(m, 0.0) for m in known) if known else None,
        "total_margin": total,
        "incumbent_slack": slack,
        "final_realized": final,
        "initial_bound": b0,
        "initial_value": v0,
        "certified_bound": cert,
        "final_minus_certified": diff(final, cert),
        "final_minus_initial_bound": diff(final, b0),
        "identity_residual": None if slack is None or final is None or v0 is None
        else final - (v0 + slack + total),
        "steps_accounted": len(bounds),
        "mission_steps": length,
        "complete": complete,
        "per_step_margins": margins,
        "announced": (ann := announced(epochs, bounds, length, final)),
        "announced_held": None if any(a["held"] is None for a in ann)
        else all(a["held"] for a in ann),
    }


def _f(x: float, d: int = 1) -> str:
    return f"{x:.{d}f}"


def guarantee_text(g: dict[str, Any] | None) -> list[str]:
    """What holds, in sentences, from a `guarantee` object (the report and `isobath
    follow` say the same). Never says the bound is guaranteed when a step's condition
    failed."""
    if not g or g.get("final_realized") is None or g.get("initial_bound") is None:
        return ["No guarantee figures: the epoch and bound records are missing (run "
                "`isobath report` on the mission's log.mcap)."]
    fr, b0 = g["final_realized"], g["initial_bound"]
    out = []
    if not g.get("complete"):
        out.append(f"The mission's record is incomplete ({g['steps_accounted']} of "
                   f"{g['mission_steps']} steps accounted); the figures are up to there.")
    if g["holds"]:
        out.append(f"Final realized {_f(fr)} >= B_l(s_0) {_f(b0)}: holds "
                   f"(by {_f(fr - b0)}).")
    else:
        out.append(f"**Final realized {_f(fr)} < B_l(s_0) {_f(b0)}: the lower bound failed** "
                   f"(short by {_f(b0 - fr)}).")
    n, bad = g["per_step_checked"], g["per_step_violations"]
    unknown = g.get("per_step_unknown") or 0
    cond = "The per-step condition r_k + R_k+1 >= V_k"
    if not n:
        step = "The per-step condition could not be checked at any step"
    elif bad:
        step = (f"{cond} failed at {bad} of {n} steps (worst "
                f"{_f(g['per_step_worst_margin'], 2)}, shortfall "
                f"{_f(g['per_step_total_shortfall'])})")
    else:
        step = f"{cond} held at " + (f"the {n} steps checked" if unknown else f"all {n} steps")
    if n and unknown:
        step += f" and could not be checked at {unknown}"
    v0 = _f(g["initial_value"]) if g.get("initial_value") is not None else "n/a"
    if g.get("identity_implies_bound") and not bad and not unknown:
        out.append(f"{step}, with V_k >= R_k at every epoch and V_0 >= B_l(s_0): the "
                   f"telescoping argument of Prop. 4.2's proof holds on the records, "
                   f"J >= V_0 = {v0} >= B_l(s_0) (docs/guarantee.md).")
    elif g.get("identity_implies_bound"):
        out.append(f"{step}: the proof's argument does not hold step by step, so no guarantee "
                   f"covered this run in advance; after the fact the margins sum to "
                   f"{_f(g['total_margin'])} >= 0, so the logged numbers still give "
                   f"J >= V_0 = {v0} >= B_l(s_0) through the telescoping identity (an "
                   f"observation, not a guarantee).")
    else:
        why = []
        if g.get("initial_value_ge_bound") is False:
            why.append(f"V_0 = {v0} < B_l(s_0)")
        if g.get("remainder_rule_held") is False:
            why.append("V_k < R_k at some epoch")
        if g.get("total_margin") is not None and g["total_margin"] < -GUARANTEE_TOL:
            why.append(f"the margins sum to {_f(g['total_margin'])} < 0")
        if not g.get("complete") or unknown:
            why.append("the record is incomplete")
        out.append(f"{step}: the proof of Prop. 4.2 does not cover this run"
                   + (f" ({'; '.join(why)})" if why else "")
                   + "; the comparison with B_l(s_0) is a measurement, not a guarantee.")
    ann = [a for a in g.get("announced") or [] if a["bound"] is not None]
    if ann:
        below = [str(a["step"]) for a in ann if not a["held"]]
        out.append("Announced bounds (the fallback statement, docs/guarantee.md §6): "
                   + ", ".join(f"step {a['step']} {_f(a['bound'])}" for a in ann)
                   + f"; final realized {_f(fr)} >= {len(ann) - len(below)} of {len(ann)}"
                   + (f" (**below** the bound of step {', '.join(below)})." if below else "."))
    cb = g.get("certified_bound")
    if cb is not None:
        d, c = fr - cb, f"Certified bound max_j(J_j + B_l(s_j)) = {_f(cb)}"
        if abs(d) <= GUARANTEE_TOL:
            out.append(f"{c} equals the final realized (its largest term is the last, J_L + 0).")
        elif d > 0:
            out.append(f"{c} is {_f(d)} below the final realized.")
        else:
            out.append(f"{c} is {_f(-d)} above the final realized: it is not a bound on the "
                       f"realized reward.")
    return out


def accuracy_by_step(cfg: MissionConfig, f: Any, snap: Any, truth: np.ndarray
                     ) -> list[dict[str, Any]]:
    """Isobath accuracy of the map as it was after step k (samples with t ≤ its arrival),
    at about 20 steps of the mission, and at the end; `truth`: the true depth on the grid."""
    bounds = [f.bounds[k] for k in sorted(f.bounds)]
    if not bounds or snap.times is None:
        return []
    n = len(bounds)
    every = max(1, n // 20)
    picks = sorted({k for k in range(every - 1, n, every)} | {n - 1})
    times = np.asarray(snap.times)
    out = []
    for k in picks:
        m = int(np.searchsorted(times, bounds[k].t, side="right"))
        g = posterior_grid(cfg, np.asarray(snap.points)[:m], np.asarray(snap.depths)[:m],
                           times[:m])
        acc = isobath_accuracy(g["north"], g["east"], g["mean"], truth, cfg.mission.level,
                               g["mask"])
        out.append({"step": k + 1, "within_10m": acc["within_10m"],
                    "mean_distance_m": acc["mean_distance_m"], "f1": acc["f1"]})
    return out


def build_summary(cfg: MissionConfig, f: Any, snap: Any, terrain_path: Path,
                  mission_wall_s: float, exit_codes: dict[str, Any]) -> dict[str, Any]:
    epochs = [f.epochs[k] for k in sorted(f.epochs)]
    bounds = [f.bounds[k] for k in sorted(f.bounds)]
    held, fails = hypotheses(epochs)
    track = np.asarray(f.track, float).reshape(-1, 3)
    distance = float(np.hypot(*np.diff(track[:, 1:], axis=0).T).sum())
    grid = posterior_grid(cfg, snap.points, snap.depths, snap.times)
    truth = true_grid(Terrain.load(terrain_path), grid["north"], grid["east"])
    acc = isobath_accuracy(grid["north"], grid["east"], grid["mean"], truth, cfg.mission.level,
                           grid["mask"])
    return {
        "planner": cfg.planner.kind,
        "steps": cfg.mission.steps,
        "seed": cfg.planner.seed,
        "clock": cfg.sim.clock,
        "cumulative_reward": [b.cumulative_reward for b in bounds],
        "realized_reward": [b.realized_reward for b in bounds],
        "lower_bound_to_go": [e.lawnmower_value for e in epochs] + [0.0],
        "certified_bound": bounds[-1].certified_bound if bounds else None,
        "initial_bound": epochs[0].lawnmower_value if epochs else None,
        "final_reward": bounds[-1].cumulative_reward if bounds else None,
        "hypotheses_held": held,
        "hypothesis_failures": fails,
        "incumbent_rule_held": held,
        "guarantee": guarantee(epochs, bounds, cfg.mission.steps),
        "planning_time_s": stats([e.plan_time_s for e in epochs]),
        "soundings": {"published": f.soundings_published,
                      "ingested": f.watermark.soundings if f.watermark else 0},
        "samples": int(snap.seq),
        "distance_m": distance,
        "isobath": acc,
        "isobath_by_step": accuracy_by_step(cfg, f, snap, truth),
        "segments": len({s.seq for s in f.segments}),
        "mission_wall_s": mission_wall_s,
        "exit_codes": exit_codes,
        "terrain": str(terrain_path),
        **health(getattr(f, "events", [])),
    }


def health(events: list[Any]) -> dict[str, list[str]]:
    """summary.json's `degraded` (each service's first degraded reason: its map or plan did
    not advance, docs/design.md §6) and `clock_events` (stamps dropped, clocks re-synced)."""
    first: dict[str, str] = {}
    for e in events:
        if e.kind == "degraded":
            first.setdefault(e.detail.partition(":")[0], e.detail)
    return {"degraded": list(first.values()),
            "clock_events": [e.detail for e in events if e.kind == "clock"]}


def write_outputs(out: Path, cfg: MissionConfig, summary: dict[str, Any], f: Any, snap: Any,
                  terrain_path: Path) -> None:
    from isobath.report import ReportData, write_report

    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json))
    np.savez(out / "samples.npz", points=np.asarray(snap.points), depths=np.asarray(snap.depths),
             times=np.asarray(snap.times if snap.times is not None else []),
             seqs=np.asarray(snap.seqs if snap.seqs is not None else []))
    grid = posterior_grid(cfg, snap.points, snap.depths, snap.times)
    if cfg.mission.origin:     # isobath.geojson, samples.csv, map.tif (rasterio, pyproj)
        from isobath.geo_outputs import write_geo
        write_geo(out, cfg, summary, snap, grid)
    epochs = [f.epochs[k] for k in sorted(f.epochs)]
    path = [cfg.vehicle.start[:2]] + [tuple(e.path[0, 1:]) for e in epochs]
    data = ReportData(
        config=cfg.as_dict(), summary=summary, grid_north=grid["north"], grid_east=grid["east"],
        prior_mean=grid["prior"], posterior_mean=grid["mean"], posterior_std=grid["std"],
        true_depth=true_grid(Terrain.load(terrain_path), grid["north"], grid["east"]),
        area=np.asarray(cfg.area.polygon, float),
        prior_line=np.asarray(cfg.prior.line, float),
        path=np.asarray(path, float),
        track=np.asarray(f.track, float).reshape(-1, 3)[:, 1:],
        samples=np.asarray(snap.points, float),
        bounds=[{k: getattr(b, k) for k in ("step", "realized_reward", "cumulative_reward",
                                            "bound_to_go", "certified_bound", "chosen_value",
                                            "remainder_next", "condition_margin")}
                for b in (f.bounds[k] for k in sorted(f.bounds))],
        accuracy_by_step=summary.get("isobath_by_step") or None,
    )
    write_report(out, data)


def _json(x: Any) -> Any:
    if isinstance(x, (np.generic, np.ndarray)):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
