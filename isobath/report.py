"""Mission report: ``report.md`` and its figures (:mod:`isobath.figures`) from decoded mission
data. Every field that may be missing (None) is tolerated: the figure or table row says "n/a".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from isobath.figures import area_mask, draw, level_of, lookup, num
from isobath.summary import guarantee_text

NA = "n/a"


@dataclass
class ReportData:
    """Everything the report draws. Arrays are (north, east) metres unless noted.

    config: the mission as a dict (`MissionConfig.as_dict()`); summary: summary.json content;
    grid_north (nn,), grid_east (ne,): axes of a grid over the area; prior_mean,
    posterior_mean, posterior_std, true_depth: (nn, ne) metres (depth positive down);
    area (k, 2) polygon; prior_line (2, 2); path (m, 2) executed waypoints from the start;
    track (q, 2) navigation track; samples (s, 2) retained sample positions;
    bounds: per executed step {step, realized_reward, cumulative_reward, bound_to_go,
    certified_bound}; accuracy_by_step: [{step, within_10m, mean_distance_m}].
    """

    config: dict[str, Any]
    summary: dict[str, Any]
    grid_north: np.ndarray
    grid_east: np.ndarray
    prior_mean: np.ndarray
    posterior_mean: np.ndarray | None
    posterior_std: np.ndarray | None
    true_depth: np.ndarray | None
    area: np.ndarray
    prior_line: np.ndarray
    path: np.ndarray
    track: np.ndarray | None = None
    samples: np.ndarray | None = None
    bounds: list[dict[str, Any]] = field(default_factory=list)
    accuracy_by_step: list[dict[str, Any]] | None = None


def _fmt(x: Any, digits: int = 2, unit: str = "") -> str:
    f = num(x)
    if f is None:
        return NA
    s = f"{f:.{digits}f}"
    return f"{s} {unit}".rstrip() if unit else s


def _table(rows: list[tuple[str, str]]) -> str:
    return "\n".join(["| quantity | value |", "|---|---|",
                      *(f"| {k} | {str(v).replace('|', '/')} |" for k, v in rows)])


def _yes_no(x: Any) -> str:
    return NA if x is None else ("yes" if bool(x) else "**no**")


def _summary_rows(data: ReportData) -> list[tuple[str, str]]:
    s = data.summary
    iso = lookup(s, "isobath") or {}
    pt = lookup(s, "planning_time_s") or {}
    snd = lookup(s, "soundings") or {}
    return [
        ("planner", str(s.get("planner") or lookup(data.config, "planner", "kind") or NA)),
        ("steps executed", _fmt(s.get("steps"), 0)),
        ("seed", _fmt(s.get("seed"), 0)),
        ("final realized reward", _fmt(s.get("final_reward"), 2)),
        ("initial lower bound B_l(s_0)", _fmt(s.get("initial_bound"), 2)),
        *_guarantee_rows(s),
        ("certified bound max_j(J_j + B_l(s_j)) (the paper's certified lower bound; not a "
         "bound on the realized reward)", _fmt(s.get("certified_bound"), 2)),
        ("incumbent rule (true by construction for mcts-tr, exhaustive): Prop. 4.2's "
         "hypotheses held at every epoch",
         _yes_no(s.get("incumbent_rule_held", s.get("hypotheses_held")))),
        ("planning time median / p95 / max",
         " / ".join(_fmt(pt.get(k), 3) for k in ("median", "p95", "max")) + " s"),
        ("soundings published / ingested",
         f"{_fmt(snd.get('published'), 0)} / {_fmt(snd.get('ingested'), 0)}"),
        ("retained samples", _fmt(s.get("samples"), 0)),
        ("health (docs/design.md §6)", "; ".join(f"**degraded**: {d}" for d in
                                                 s.get("degraded") or []) or "not degraded"),
        ("clock events (stamps dropped, clocks re-synced)",
         _fmt(len(s["clock_events"]), 0) if "clock_events" in s else NA),
        ("distance travelled", _fmt(s.get("distance_m"), 0, "m")),
        ("isobath level", _fmt(iso.get("level", level_of(data)), 1, "m")),
        ("isobath F1 (deeper than level)", _fmt(iso.get("f1"), 3)),
        ("mean distance true -> estimated isobath", _fmt(iso.get("mean_distance_m"), 1, "m")),
        ("true isobath within 10 m of the estimate",
         NA if num(iso.get("within_10m")) is None
         else f"{100 * float(iso['within_10m']):.1f} %"),
    ]


def _guarantee_rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    g = s.get("guarantee")
    if not isinstance(g, dict):
        return []
    n = g.get("per_step_checked")
    return [
        ("final realized >= B_l(s_0) (holds)", _yes_no(g.get("holds"))),
        ("final realized − B_l(s_0)", _fmt(g.get("final_minus_initial_bound"), 2)),
        ("per-step condition r_k + R_k+1 >= V_k failed at",
         NA if n is None else f"{g.get('per_step_violations')} of {n} steps"),
        ("per-step worst margin / total shortfall / sum of margins",
         " / ".join(_fmt(g.get(k), 2) for k in ("per_step_worst_margin",
                                                "per_step_total_shortfall", "total_margin"))),
        ("per-step condition held at every step (telescoping_holds)",
         _yes_no(g.get("telescoping_holds"))),
        ("chosen value at epoch 0, V_0", _fmt(g.get("initial_value"), 2)),
        ("final realized − certified bound", _fmt(g.get("final_minus_certified"), 2)),
    ]


def _config_rows(cfg: dict[str, Any]) -> list[tuple[str, str]]:
    rows: list[tuple[str, str]] = []

    def add(label: str, *path: str, unit: str = "") -> None:
        v = lookup(cfg, *path)
        if v is not None:
            rows.append((label, f"{v} {unit}".rstrip()))

    add("vehicle", "mission", "vehicle")
    add("mission steps", "mission", "steps")
    add("isobath level", "mission", "level", unit="m")
    add("planner", "planner", "kind")
    add("horizon", "planner", "horizon")
    add("step length", "planner", "step", unit="m")
    add("actions", "planner", "actions_deg", unit="deg")
    add("planner budget", "planner", "budget")
    if lookup(cfg, "gp", "sigma_f") is not None:
        gp = " / ".join(str(lookup(cfg, "gp", k)) for k in ("sigma_f", "length_scale", "sigma_n"))
        rows.append(("GP sigma_f / length scale / sigma_n", f"{gp} m"))
    add("retain distance", "gp", "retain_distance", unit="m")
    add("beta", "objective", "beta")
    add("vehicle speed", "vehicle", "speed", unit="m/s")
    add("start [n, e, heading]", "vehicle", "start")
    add("terrain", "sim", "terrain")
    add("clock", "sim", "clock")
    return rows


def _reading(data: ReportData) -> str:
    s = data.summary
    level = level_of(data)
    parts: list[str] = []
    planner = s.get("planner") or lookup(data.config, "planner", "kind")
    steps = num(s.get("steps"))
    dist = num(s.get("distance_m"))
    head = f"The {planner} planner" if planner else "The planner"
    if steps is not None:
        head += f" executed {int(steps)} steps"
        if dist is not None:
            head += f" ({dist:.0f} m travelled)"
    parts.append(head + ".")
    fr = num(s.get("final_reward"))
    if fr is not None:
        parts.append(f"It realized a total reward (ambiguity reduction) of {fr:.2f}; "
                     f"B_l(s_0) and the planner's values are anticipated rewards (one "
                     f"fantasized sounding per waypoint), realized rewards come from the "
                     f"retained soundings.")
    parts += guarantee_text(s.get("guarantee"))
    held = s.get("incumbent_rule_held", s.get("hypotheses_held"))
    if held is True:
        parts.append("The incumbent rule held at every epoch (chosen >= remainder and chosen "
                     ">= B_l(s_k) on the planner's own numbers, the hypotheses of Prop. 4.2 "
                     "that `hypotheses_held` reports): true by construction for mcts-tr and "
                     "exhaustive, it does not show that the bound holds.")
    elif held is False:
        parts.append("The incumbent rule did not hold at every epoch (see "
                     "`hypothesis_failures`; mcts and lawnmower do not apply it).")
    iso = lookup(s, "isobath") or {}
    md, w10, f1 = (num(iso.get(k)) for k in ("mean_distance_m", "within_10m", "f1"))
    if md is not None and w10 is not None:
        parts.append(f"Against the true terrain, the estimated {level:g} m isobath lies on "
                     f"average {md:.1f} m from the true one, and {100 * w10:.0f} % of the true "
                     f"isobath's length is within 10 m of the estimate"
                     + (f"; the deep/shallow classification has F1 = {f1:.2f}." if f1 is not
                        None else "."))
    elif iso and (iso.get("within_10m") is not None or f1 is not None):
        parts.append(f"No {level:g} m isobath was found in the estimate or in the true "
                     f"terrain inside the area, so its distance cannot be measured"
                     + (f" (F1 of the deep/shallow classification {f1:.2f})." if f1 is not
                        None else "."))
    else:
        parts.append("No true terrain was available, so the isobath's accuracy is not "
                     "measured.")
    return " ".join(parts)


def write_report(out_dir: str | Path, data: ReportData) -> dict[str, Any]:
    """Write the figures and ``report.md`` into ``out_dir`` (created if needed).

    Returns ``{"figures": [file names written], "report": "report.md"}``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = np.asarray(data.grid_north, dtype=float)
    e = np.asarray(data.grid_east, dtype=float)
    data.grid_north, data.grid_east = n, e
    figures = draw(out, data, area_mask(n, e, data.area))

    captions = {
        "prior.png": "Prior mean depth with its isobath (green), the area boundary (black), "
                     "the prior line (dash-dot) and the true isobath (orange, dashed).",
        "posterior.png": "Posterior mean depth with the executed path (red), the estimated "
                         "isobath (green) and the true isobath (orange, dashed).",
        "posterior_std.png": "Posterior standard deviation of the depth, with the path (blue).",
        "rewards.png": "Cumulative realized reward (green), cumulative reward plus the lower "
                       "bound to go (red), the certified bound (black) and the initial bound "
                       "(blue, dashed); realized reward per step below.",
        "accuracy.png": "Isobath accuracy by step: fraction within 10 m and mean distance.",
    }
    title, vehicle = (lookup(data.config, "mission", k) for k in ("name", "vehicle"))
    heading = "# isobath mission report" + (f": {title}" if title else "" if vehicle is None
                                             else f": vehicle {vehicle}")
    md = [heading, "", "## Result", "", _reading(data), "", "## Key figures", "",
          _table(_summary_rows(data)), ""]
    cfg_rows = _config_rows(data.config)
    if cfg_rows:
        md += ["## Mission configuration", "", _table(cfg_rows), ""]
    md += ["## Figures", ""]
    for f in figures:
        md += [f"![{f.removesuffix('.png')}]({f})", "", f"*{captions[f]}*", ""]
    (out / "report.md").write_text("\n".join(md), encoding="utf-8")
    return {"figures": figures, "report": "report.md"}
