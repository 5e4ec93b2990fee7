"""`isobath experiment`: several planners × seeds × missions (lakes), one table and plots
(docs/design.md §3.5). Each mission is labelled (lake, prior) by `label`; each run is an
in-process mission (`isobath.inprocess`) in a pool of spawned processes (`--jobs`), or with
`--distributed` a full `isobath mission`, or with `--cluster` on a Dask.distributed
scheduler's workers (`isobath.cluster`), with one progress line per finished run.
"""

from __future__ import annotations

import csv
import json
import multiprocessing as mp
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from domain import config as mcfg

REPO = Path(__file__).resolve().parent.parent

#: (mission file, planner, seed, steps or None, terrain or None, lake, prior)
Job = tuple[str, str, int, int | None, str | None, str, str]


def label(cfg_path: str | Path, terrain: str | None = None) -> tuple[str, str]:
    """(lake, prior) of a mission file: DIR/<lake>/mission-<prior>.toml, else (stem, "");
    a terrain override adds its stem to the lake."""
    p = Path(cfg_path)
    if p.name.startswith("mission-") and p.suffix == ".toml":
        lake, prior = p.parent.name, p.stem.removeprefix("mission-")
    else:
        lake, prior = p.stem, ""
    if terrain:
        lake = f"{lake}@{Path(terrain).stem}"
    return lake, prior


def suite_configs(suite: str | Path) -> list[str]:
    """Every DIR/*/mission-*.toml, sorted."""
    d = Path(suite)
    found = sorted(str(p.resolve()) for p in d.glob("*/mission-*.toml"))
    if not found:
        raise mcfg.ConfigError(f"--suite {d}: no */mission-*.toml there (write a suite with "
                               f"`isobath lakes --out {d}`)")
    return found


def job_config(job: Job) -> mcfg.MissionConfig:
    cfg_path, planner, seed, steps, terrain = job[:5]
    over: dict[str, dict[str, Any]] = {"planner": {"kind": planner, "seed": seed},
                                       "sim": {"seed": seed}}
    if steps:
        over["mission"] = {"steps": steps}
    if terrain:
        over["sim"]["terrain"] = str(Path(terrain).resolve())
    return mcfg.load(cfg_path, over)


def _one(item: tuple[int, mcfg.MissionConfig]) -> tuple[int, dict[str, Any]]:
    from isobath.inprocess import run_summary
    i, cfg = item
    return i, run_summary(cfg, Path(cfg.sim.terrain))


def _distributed(job: Job, out: Path, name: str) -> dict[str, Any]:
    cfg_path, planner, seed, steps, terrain = job[:5]
    folder = out / "missions" / name
    cmd = [sys.executable, "-m", "isobath", "mission", "--config", cfg_path, "--planner",
           planner, "--seed", str(seed), "--out", str(folder)]
    if steps:
        cmd += ["--steps", str(steps)]
    if terrain:
        cmd += ["--terrain", terrain]
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"mission {planner} seed {seed} failed:\n{r.stderr[-2000:]}")
    return json.loads((folder / "summary.json").read_text())


#: summary.json `guarantee` figures in results.csv (docs/guarantee.md)
GUARANTEE_COLUMNS = ["holds", "telescoping_holds", "per_step_violations",
                     "per_step_worst_margin", "per_step_total_shortfall", "total_margin",
                     "initial_value", "final_minus_initial_bound", "final_minus_certified"]
#: the bounds announced at steps 0, L/4, L/2, 3L/4 (docs/guarantee.md §6)
ANNOUNCED = [f"announced_{q}" for q in range(4)]
ROW = ["planner", "seed", "final_reward", "initial_bound", "certified_bound", "hypotheses_held",
       "within_10m", "mean_distance_m", "f1", "plan_time_median_s", "plan_time_p95_s",
       "samples", "distance_m", "incumbent_rule_held", *GUARANTEE_COLUMNS, "lake", "prior",
       *ANNOUNCED]


def row(s: dict[str, Any]) -> dict[str, Any]:
    iso = s.get("isobath") or {}
    pt = s.get("planning_time_s") or {}
    g = s.get("guarantee") or {}
    return {**{k: s[k] for k in ROW[:6]}, **{k: iso.get(k) for k in ROW[6:9]},
            "plan_time_median_s": pt.get("median"), "plan_time_p95_s": pt.get("p95"),
            "samples": s["samples"], "distance_m": s["distance_m"],
            "incumbent_rule_held": s.get("incumbent_rule_held", s["hypotheses_held"]),
            **{k: g.get(k) for k in GUARANTEE_COLUMNS},
            "lake": s.get("lake", ""), "prior": s.get("prior", ""),
            **dict(zip(ANNOUNCED, [a["bound"] for a in g.get("announced") or []][:4]
                       + [None] * 4, strict=False))}


def coverage_table(rows: list[dict[str, Any]]) -> str:
    """Per planner: how many runs ended at or above the bound announced at steps 0, L/4, L/2,
    3L/4 and above B_l(s_0), and A_0 / the final reward of `lawnmower` on the same lake,
    prior and seed (docs/guarantee.md §6)."""
    lm = {(r["lake"], r["prior"], r["seed"]): r["final_reward"] for r in rows
          if r["planner"] == "lawnmower"}
    head = ["planner", "runs", *(f"final >= A at {q}" for q in ("0", "L/4", "L/2", "3L/4")),
            "final >= B_l(s_0)", "A_0 / lawnmower final (mean, min)"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for p in dict.fromkeys(r["planner"] for r in rows):
        rs = [r for r in rows if r["planner"] == p]
        cov = []
        for a in ANNOUNCED:
            known = [r for r in rs if r.get(a) is not None]
            cov.append(f"{sum(r['final_reward'] >= r[a] for r in known)}/{len(known)}")
        ratio = [r["announced_0"] / lm[key] for r in rs if r.get("announced_0") is not None
                 and lm.get(key := (r["lake"], r["prior"], r["seed"]))]
        rt = f"{np.mean(ratio):.3f}, {np.min(ratio):.3f}" if ratio else "n/a"
        lines.append(f"| {p} | {len(rs)} | " + " | ".join(cov) + f" | {_count(rs, 'holds')} | "
                     f"{rt} |")
    return "\n".join(lines)


def _count(rs: list[dict[str, Any]], key: str) -> str:
    """How many runs have `key` true, of those that report it."""
    known = [r[key] for r in rs if r.get(key) is not None]
    return f"{sum(1 for v in known if v)}/{len(known)}" if known else "n/a"


def _ms(xs: list[Any], fmt: str = "{:.2f}") -> str:
    v = np.array([x for x in xs if x is not None], float)
    if not len(v):
        return "n/a"
    return f"{fmt.format(v.mean())} ± {fmt.format(v.std(ddof=1) if len(v) > 1 else 0.0)}"


#: results.md's columns after planner and runs: (header, row key, format of the mean ± sd;
#: None: a flag, shown as how many runs held it)
COLUMNS: list[tuple[str, str, str | None]] = [
    ("final reward", "final_reward", "{:.2f}"),
    ("initial bound B_l(s_0)", "initial_bound", "{:.2f}"),
    ("certified bound", "certified_bound", "{:.2f}"),
    ("incumbent rule held (hypotheses held)", "incumbent_rule_held", None),
    ("final >= B_l(s_0)", "holds", None),
    ("per-step condition held at every step", "telescoping_holds", None),
    ("per-step violations", "per_step_violations", "{:.1f}"),
    ("per-step total shortfall", "per_step_total_shortfall", "{:.2f}"),
    ("final − certified", "final_minus_certified", "{:.2f}"),
    ("within 10 m", "within_10m", "{:.3f}"),
    ("mean distance (m)", "mean_distance_m", "{:.1f}"),
    ("F1", "f1", "{:.3f}"),
    ("planning time median (s)", "plan_time_median_s", "{:.3f}")]


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| planner | runs | " + " | ".join(h for h, _, _ in COLUMNS) + " |",
             "|---|---|" + "---|" * len(COLUMNS)]
    for p in dict.fromkeys(r["planner"] for r in rows):
        rs = [r for r in rows if r["planner"] == p]
        cells = [_count(rs, k) if f is None else _ms([r.get(k) for r in rs], f)
                 for _, k, f in COLUMNS]
        lines.append(f"| {p} | {len(rs)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _group(r: dict[str, Any]) -> tuple[str, str]:
    return r.get("lake", ""), r.get("prior", "")


def _name(g: tuple[str, str]) -> str:
    return f"{g[0]} / {g[1]}" if g[1] else g[0]


def _runs(rows: list[dict[str, Any]], g: tuple[str, str], p: str) -> list[dict[str, Any]]:
    """The rows of mission g and planner p."""
    return [r for r in rows if _group(r) == g and r["planner"] == p]


def suite_tables(rows: list[dict[str, Any]]) -> str:
    """Several missions: an overview (within 10 m and final reward per lake × prior and
    planner), a table per lake × prior, and the suite mean (per planner: mean ± sd over the
    missions of their means over seeds)."""
    planners = list(dict.fromkeys(r["planner"] for r in rows))
    groups = list(dict.fromkeys(_group(r) for r in rows))
    head = "| lake | prior | " + " | ".join(f"{p}: within 10 m | {p}: final reward"
                                          for p in planners) + " |"
    out = ["## Overview (mean ± sd over seeds)", "", head,
           "|---|---|" + "---|---|" * len(planners)]
    for g in groups:
        cells = [c for p in planners for c in (
            _ms([r["within_10m"] for r in _runs(rows, g, p)], "{:.3f}"),
            _ms([r["final_reward"] for r in _runs(rows, g, p)]))]
        out.append(f"| {g[0]} | {g[1]} | " + " | ".join(cells) + " |")
    means: list[dict[str, Any]] = []       # per mission and planner: the flags' all, means
    for g in groups:
        for p in planners:
            if not (rs := _runs(rows, g, p)):
                continue
            m: dict[str, Any] = {"planner": p}
            for _, k, f in COLUMNS:
                vals = [r.get(k) for r in rs]
                known = [v for v in vals if v is not None]
                if f is None:
                    m[k] = None if len(known) < len(vals) else all(vals)
                else:
                    m[k] = float(np.mean(known)) if known else None
            means.append(m)
    out += ["", f"## Suite mean ({len(groups)} missions; mean ± sd over the missions of "
            "each one's mean over seeds; the held columns: missions whose every run held)",
            "",
            table(means), ""]
    for g in groups:
        out += [f"## {_name(g)}", "", table([r for r in rows if _group(r) == g]), ""]
    return "\n".join(out)


def plot_suite(rows: list[dict[str, Any]], path: Path) -> None:
    """Within 10 m per mission (bars: planners, mean over seeds; dots: runs)."""
    from matplotlib.figure import Figure
    planners = list(dict.fromkeys(r["planner"] for r in rows))
    groups = list(dict.fromkeys(_group(r) for r in rows))
    fig = Figure(figsize=(max(8.0, 0.9 * len(groups) * len(planners) ** 0.5 + 3), 5))
    ax = fig.subplots()
    w = 0.8 / len(planners)
    for k, p in enumerate(planners):
        for i, g in enumerate(groups):
            v = [r["within_10m"] or 0.0 for r in _runs(rows, g, p)]
            if not v:
                continue
            x = i - 0.4 + (k + 0.5) * w
            ax.bar(x, float(np.mean(v)), w, color=f"C{k}", label=p if i == 0 else None)
            ax.scatter(np.full(len(v), x), v, s=8, color="k", zorder=3)
    ax.set_xticks(range(len(groups)), [_name(g) for g in groups], rotation=35, ha="right",
                  fontsize=8)
    ax.set_ylabel("fraction of the true isobath within 10 m")
    ax.set_title("Isobath found, per lake and prior")
    ax.legend()
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot(summaries: list[dict[str, Any]], path: Path) -> None:
    """One mission: cumulative reward per planner against the step, final reward per run."""
    from matplotlib.figure import Figure
    planners = list(dict.fromkeys(s["planner"] for s in summaries))
    colors = {"mcts-tr": "tab:green", "mcts": "tab:blue", "lawnmower": "tab:gray",
              "exhaustive": "tab:purple"}
    fig = Figure(figsize=(13, 5))
    a1, a2 = fig.subplots(1, 2)
    for p in planners:
        cs = [np.asarray(s["cumulative_reward"], float) for s in summaries if s["planner"] == p]
        n = min(len(c) for c in cs)
        m = np.stack([c[:n] for c in cs])
        x = np.arange(1, n + 1)
        c = colors.get(p, None)
        a1.plot(x, m.mean(0), color=c, label=f"{p} (mean of {len(cs)})")
        a1.fill_between(x, m.min(0), m.max(0), color=c, alpha=0.15)
        b0 = np.mean([s["initial_bound"] for s in summaries if s["planner"] == p])
        a1.axhline(b0, color=c, ls=":", lw=1)
    a1.set_xlabel("step")
    a1.set_ylabel("cumulative realized reward")
    a1.set_title("Cumulative reward (band: min–max over seeds; dotted: mean B_l(s_0))")
    a1.legend()
    a1.grid(alpha=0.3)
    data = [[s["final_reward"] for s in summaries if s["planner"] == p] for p in planners]
    a2.boxplot(data, tick_labels=planners)
    for i, d in enumerate(data, start=1):
        a2.scatter(np.full(len(d), i), d, s=12, color="k", zorder=3)
    a2.set_ylabel("final realized reward")
    a2.set_title("Final reward per run")
    a2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _missions(args: Any) -> list[tuple[str, str | None]]:
    """(mission file, terrain or None) for every mission of the call."""
    paths = [str(Path(c).resolve()) for c in args.config or []]
    if args.suite:
        paths += suite_configs(args.suite)
    if not paths:
        paths = [str((REPO / "configs" / "claytor.toml").resolve())]
    terrains = args.terrain or [None]
    return [(c, t) for c in dict.fromkeys(paths) for t in terrains]


def run(args: Any) -> int:
    if args.cluster and args.distributed:
        raise mcfg.ConfigError("--cluster and --distributed: use one (--cluster runs the "
                               "in-process missions on the cluster's workers)")
    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    bad = [p for p in planners if p not in mcfg.PLANNER_KINDS]
    if bad or not planners:
        raise mcfg.ConfigError(f"--planners: unknown planner(s) {bad or [args.planners]} "
                               f"(expected a comma-separated subset of "
                               f"{list(mcfg.PLANNER_KINDS)})")
    seeds = list(range(args.seed0, args.seed0 + args.seeds))
    missions = _missions(args)
    groups = [label(c, t) for c, t in missions]
    for g in groups:
        if groups.count(g) > 1:
            raise mcfg.ConfigError(f"two missions are both labelled {_name(g)} (use "
                                   "DIR/<lake>/mission-<prior>.toml or distinct file names)")
    multi = len(groups) > 1
    jobs: list[Job] = [(c, p, s, args.steps, t, *g)
                       for (c, t), g in zip(missions, groups, strict=True)
                       for s in seeds for p in planners]
    configs = [job_config(j) for j in jobs]     # every run's mission checked before any runs

    def name(j: Job) -> str:
        return (f"{j[5]}-{j[6]}-" if multi and j[6] else f"{j[5]}-" if multi else "") + \
            f"{j[1]}-{j[2]}"

    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    summaries: list[dict[str, Any] | None] = [None] * len(jobs)
    t0 = time.monotonic()
    at = f"on {args.cluster}" if args.cluster else \
        f"{args.jobs if not args.distributed else 1} at a time"
    sys.stderr.write(f"{len(jobs)} runs: {len(groups)} mission(s) × {len(seeds)} seed(s) × "
                     f"{len(planners)} planner(s), {at}\n")
    retried: list[str] = []

    def finished(i: int, s: dict[str, Any], attempts: int = 1) -> None:
        j = jobs[i]
        s["lake"], s["prior"] = j[5], j[6]
        summaries[i] = s
        done = sum(x is not None for x in summaries)
        el = time.monotonic() - t0
        eta = el / done * (len(jobs) - done)
        w10 = (s.get("isobath") or {}).get("within_10m")
        sys.stderr.write(
            f"[{done}/{len(jobs)}] {_name(j[5:])} {j[1]} seed {j[2]}: final reward "
            f"{s['final_reward']:.2f}, within 10 m "
            f"{'n/a' if w10 is None else f'{w10:.3f}'}  ({el:.0f} s, eta {eta:.0f} s)"
            + (f", retried: {attempts} attempts\n" if attempts > 1 else "\n"))
        sys.stderr.flush()
        if attempts > 1:
            retried.append(name(j))

    if args.cluster:
        from isobath.cluster import run_jobs
        for i, s, n in run_jobs(args.cluster, configs, [name(j) for j in jobs], args.retries):
            finished(i, s, n)
        sys.stderr.write(f"{len(retried)} run(s) retried on the cluster"
                         + (f": {', '.join(retried)}\n" if retried else "\n"))
    elif args.distributed:
        for i, j in enumerate(jobs):
            finished(i, _distributed(j, out, name(j)))
    else:
        ctx = mp.get_context("spawn")   # never fork (zenoh, and clean state per run)
        with ctx.Pool(min(args.jobs, len(jobs))) as pool:
            for i, s in pool.imap_unordered(_one, list(enumerate(configs))):
                finished(i, s)
    order = sorted(range(len(jobs)), key=lambda i: (groups.index(jobs[i][5:]),
                                                    planners.index(jobs[i][1]), jobs[i][2]))
    kept = [(i, s) for i in order if (s := summaries[i]) is not None]
    for i, s in kept:
        (out / "runs" / f"{name(jobs[i])}.json").write_text(json.dumps(s, indent=1, default=float))
    rows = [row(s) for _, s in kept]
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=ROW)
        w.writeheader()
        w.writerows(rows)
    what = f"{len(seeds)} seeds × {len(planners)} planners, {args.steps or 'default'} steps"
    if multi:
        md = suite_tables(rows)
        listing = "\n".join(f"- {_name(g)}: `{c}`" + (f", terrain `{t}`" if t else "")
                            for (c, t), g in zip(missions, groups, strict=True))
        (out / "results.md").write_text(
            f"# isobath experiment\n\n{len(groups)} missions × {what}.\n\n{listing}\n\n"
            f"{md}\n## Announced bounds\n\n{coverage_table(rows)}\n\n"
            "![comparison](comparison.png)\n")
        plot_suite(rows, out / "comparison.png")
    else:
        md = table(rows)
        (out / "results.md").write_text(
            f"# isobath experiment\n\n{what}, config `{jobs[0][0]}`.\n\n{md}\n\n"
            f"## Announced bounds\n\n{coverage_table(rows)}\n\n![comparison](comparison.png)\n")
        plot([s for _, s in kept], out / "comparison.png")
    print(md + "\n\n" + coverage_table(rows))
    print(f"\nwrote {out / 'results.md'}, results.csv, comparison.png", file=sys.stderr)
    return 0
