"""Faults with real processes, through `isobath mission` (lockstep, lawnmower, 8 steps, one
seed): kill -9 each service and the router mid-mission (the mission's supervisor restarts
it), and SIGSTOP the planner past its zenoh lease. In every case the mission completes, no
retained sample is lost compared with the fault-free run of the same seed, no segment is
driven twice or sent stale, the reward is the same, and both hypotheses still hold.

Every case records what happened (restarts, how long the service was gone from the bus,
its catch-up counters, the link counters) into `faults.md` next to the runs and prints it
(`pytest -s`); the fault-free run is shared by every case.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from services.logger.core.recorder import read_log

from .conftest import REPO

STEPS = 8
SEED = 4
TRIGGER_EPOCH = 3          # inject once the planner has published this epoch
STOP_S = 10.0              # SIGSTOP duration (well past the 2 s zenoh lease)
V = "auv/690"

# name -> (service[s], how); every case ends with one restart of each service named
FAULTS: dict[str, tuple[str, str]] = {
    "kill-mapping": ("mapping", "kill"),
    "kill-planner": ("planner", "kill"),
    "kill-navigation": ("navigation", "kill"),
    "kill-gateway": ("gateway", "kill"),
    "kill-logger": ("logger", "kill"),
    "kill-router": ("router", "kill"),
    "stop-planner": ("planner", "stop"),
    # a service restarted while the router is gone: the supervisor restarts the router first
    "kill-router+mapping": ("router,mapping", "kill"),
}

RESULTS: list[dict[str, Any]] = []


def mission(out: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "isobath", "mission", "--planner",
                             "lawnmower", "--steps", str(STEPS), "--seed", str(SEED), "--out",
                             str(out), "--timeout", "200"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)   # polling files the mission writes, not a readiness sleep


def read_bus_log(out: Path) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """key -> [(receive wall time ns, decoded message)] from the mission's MCAP files."""
    by_key: dict[str, list[tuple[int, dict[str, Any]]]] = defaultdict(list)
    for key, payload, log_ns, _ in read_log(out):
        by_key[key].append((log_ns, msgpack.unpackb(payload, raw=False)))
    return by_key


def heartbeats(log: dict, service: str) -> list[tuple[int, dict[str, Any]]]:
    return log.get(f"{V}/health/{service}/heartbeat", [])


def last_counters(log: dict, service: str) -> dict[str, int]:
    hb = heartbeats(log, service)
    return dict(hb[-1][1]["counters"]) if hb else {}


def counters_by_pid(log: dict, service: str) -> list[dict[str, int]]:
    """The last counters of each incarnation (pid) of a service, in order."""
    last: dict[int, dict[str, int]] = {}
    for _, h in heartbeats(log, service):
        last[h["pid"]] = h["counters"]
    return list(last.values())


def bus_gap_s(log: dict, service: str, t_fault_ns: int) -> float | None:
    """How long the service's heartbeat was absent from the bus around the fault."""
    ts = [t for t, _ in heartbeats(log, service)]
    before = [t for t in ts if t <= t_fault_ns]
    after = [t for t in ts if t > t_fault_ns]
    if not before or not after:
        return None
    return (after[0] - before[-1]) / 1e9


def largest_log_gap_s(log: dict, key: str) -> float:
    ts = sorted(t for t, _ in log.get(key, []))
    return max(np.diff(ts) / 1e9) if len(ts) > 1 else 0.0


LOG_LINES = [  # what the services said about their recovery (from logs/<service>.log)
    (r"state \S+: (\d+) epochs, (\d+) arrivals, (\d+) bounds restored",
     "planner journal restored {0} epochs, {1} arrivals, {2} bounds", lambda g: g[0] != "0"),
    (r"recovered (\d+) vehicle events from the logger", "planner got {0} missed events from "
     "the logger", None),
    (r"work loop stalled for ([\d.]+) s", "planner saw its loop stalled {0} s", None),
    (r"re-linked after the stall", "planner held publishing until re-linked", None),
    (r"stalled ([\d.]+) s, past the zenoh lease: exiting", "planner exited to be restarted "
     "(stalled {0} s)", None),
    (r"replayed (\d+) nav/dvl messages from the logger \(from t=([-\d.]+)\); (\d+) batches",
     "navigation replayed {0} nav/dvl msgs from the logger, republished {2} batches",
     lambda g: g[0] != "0"),
    (r"caught up (\d+) batches from navigation's history", "mapping caught up {0} batches",
     None),
    (r"journal \S+: (\d+) samples", "mapping journal held {0} samples", lambda g: g[0] != "0"),
    (r"reloaded (\d+) recorded messages", "logger reloaded {0} msgs from its files", None),
]


def service_log_lines(out: Path) -> list[str]:
    text = "\n".join(p.read_text(errors="replace") for p in sorted((out / "logs").glob("*.log")))
    found = []
    for pat, fmt_, keep in LOG_LINES:
        for m in re.finditer(pat, text):
            if keep is None or keep(m.groups()):
                found.append(fmt_.format(*m.groups()))
    return found


def check_segments(log: dict, *, complete_log: bool = True) -> dict[str, Any]:
    """No segment sent twice or stale, each step driven once, from the log and counters."""
    segs = [m for _, m in log[f"{V}/plan/segment"]]
    by_seq: dict[int, dict[str, Any]] = {}
    for m in segs:
        # a re-publication (until the gateway accepts it) must be the same segment
        assert by_seq.setdefault(m["seq"], m) == m, f"segment seq {m['seq']} reused"
    seqs = sorted(by_seq)
    steps = [by_seq[q]["step"] for q in seqs]
    if complete_log:
        assert steps == list(range(STEPS)), f"steps per seq {steps}: a step planned twice"
    else:   # the logger's own outage is a hole in the log
        assert steps == sorted(set(steps)) and set(steps) <= set(range(STEPS)), steps
    events = [m for _, m in log[f"{V}/vehicle/event"]]
    reached_msgs = [m for m in events if m["kind"] == "segment_reached"]
    # a restarted gateway hands on again the frames its predecessor had published but
    # not yet acknowledged (proto/LINK.md): the same arrival twice, byte for byte — a
    # duplicate report, not a segment driven twice. Distinct arrivals must be unique.
    arrivals: list[tuple] = []
    for m in reached_msgs:
        a = (m["seq"], m["t"], m.get("north"), m.get("east"))
        if a not in arrivals:
            arrivals.append(a)
    reached = [a[0] for a in arrivals]
    assert len(reached) == len(set(reached)), f"a segment reached twice: {arrivals}"
    if complete_log:
        assert reached == seqs, (reached, seqs)
    else:
        assert reached == sorted(reached) and set(reached) <= set(range(1, STEPS + 1))
    rejected = [m for m in events if m["kind"] == "segment_rejected"]
    assert not rejected, rejected
    assert not [m for m in events if m["kind"] == "contingency"]
    sim = last_counters(log, "sim")
    assert sim.get("segment_accepted") == STEPS, sim       # each step accepted once
    assert sim.get("segment_rejected", 0) == 0, sim        # nothing stale or out of area
    for gw in counters_by_pid(log, "gateway"):
        assert gw.get("segment_stale", 0) == 0, gw
    return {"segments_published": len(segs), "sim": sim,
            "reached_duplicates": len(reached_msgs) - len(arrivals)}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("faults")
    clean = base / "clean"
    t0 = time.monotonic()
    p = mission(clean)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err[-4000:]
    yield base, clean, time.monotonic() - t0
    table = base / "faults.md"
    lines = ["| fault | how injected | measured |", "|---|---|---|"]
    for r in RESULTS:
        lines.append(f"| {r['fault']} | {r['how']} | {r['measured']} |")
    table.write_text("\n".join(lines) + "\n")
    print("\n" + "\n".join(lines) + f"\n(table in {table})")


def fmt(d: dict[str, Any], names: list[str]) -> str:
    return ", ".join(f"{n}={d[n]}" for n in names if d.get(n))


@pytest.mark.parametrize("fault", list(FAULTS))
def test_fault_mid_mission(runs, fault):
    base, clean, clean_wall = runs
    service, how = FAULTS[fault]
    out = base / fault
    t_start = time.monotonic()
    p = mission(out)
    pids_file, planner_log = out / "pids.json", out / "logs" / "planner.log"
    try:
        wait_for(lambda: pids_file.exists() and planner_log.exists()
                 and f"epoch {TRIGGER_EPOCH}:" in planner_log.read_text(errors="replace"),
                 120, f"epoch {TRIGGER_EPOCH}")
        pids = json.loads(pids_file.read_text())
        pid = pids[service.split(",")[0]]
        t_fault_ns = time.time_ns()
        if how == "kill":
            for name in service.split(","):
                os.kill(pids[name], signal.SIGKILL)
            injected = f"kill -9 {' and '.join(service.split(','))} after epoch {TRIGGER_EPOCH}"
        else:
            os.kill(pid, signal.SIGSTOP)
            time.sleep(STOP_S)           # the fault itself: frozen this long
            os.kill(pid, signal.SIGCONT)
            injected = f"SIGSTOP {service} {STOP_S:.0f} s after epoch {TRIGGER_EPOCH}, SIGCONT"
        _, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
    wall = time.monotonic() - t_start
    assert p.returncode == 0, err[-5000:]

    sa = json.loads((clean / "summary.json").read_text())
    sb = json.loads((out / "summary.json").read_text())
    # a planner stalled past its zenoh lease exits to be restarted (services/planner/node.py)
    for name in service.split(","):
        assert f"{name} died" in err
    assert sb["restarts"] == {n: 1 for n in service.split(",")}, sb["restarts"]
    # no retained sample lost: the same samples with the same seqs as the fault-free run
    a, b = np.load(clean / "samples.npz"), np.load(out / "samples.npz")
    assert len(a["seqs"]) > 20
    np.testing.assert_array_equal(a["seqs"], b["seqs"])
    np.testing.assert_array_equal(a["points"], b["points"])
    np.testing.assert_array_equal(a["depths"], b["depths"])
    assert sb["samples"] == sa["samples"]
    assert sb["soundings"]["ingested"] == sa["soundings"]["ingested"]
    # the same mission: the same plan and reward, and the guarantee's hypotheses hold
    assert sb["hypotheses_held"], sb["hypothesis_failures"]
    assert sb["cumulative_reward"] == sa["cumulative_reward"]
    assert sb["lower_bound_to_go"] == sa["lower_bound_to_go"]
    assert sb["certified_bound"] == sa["certified_bound"]

    recovered = sum(int(n) for n in re.findall(r"(\d+) planner records missed", err))
    log = read_bus_log(out)
    seg = check_segments(log, complete_log=service != "logger")
    sim, gw = seg["sim"], last_counters(log, "gateway")
    pl, mp = counters_by_pid(log, "planner"), counters_by_pid(log, "mapping")
    nav = counters_by_pid(log, "navigation")
    gap = largest_log_gap_s(log, f"{V}/nav")
    clean_log = read_bus_log(clean)
    lost_in_log = len(clean_log[f"{V}/nav"]) - len(log[f"{V}/nav"])
    def per_pid(name: str, cs: list[dict[str, int]], names: list[str]) -> str:
        txt = [fmt(c, names) for c in cs]
        if len(txt) > 1:
            txt = [f"before: {txt[0] or '-'}", f"after restart: {txt[1] or '-'}"] + txt[2:]
        return f"{name} " + " / ".join(txt) if any(t.split(": ")[-1] not in ("", "-")
                                                    for t in txt) else ""
    parts = [f"exit 0 in {wall:.1f} s (clean run {clean_wall:.1f} s)",
             f"restarts {sb['restarts'] or 'none'}",
             *([f"log gap {gap:.2f} s: {lost_in_log} of {len(clean_log[f'{V}/nav'])} nav "
                f"msgs and {STEPS - len({m['seq'] for _, m in log[f'{V}/plan/segment']})} "
                f"segments missing from the log"] if service == "logger" else
               [f"{n} heartbeat absent {g:.2f} s" for n in service.split(",")
                if (g := bus_gap_s(log, n, t_fault_ns)) is not None]),
             f"samples {sb['samples']} identical, reward and bound identical, hypotheses held",
             f"{seg['segments_published']} plan/segment msgs for {STEPS} seqs",
             (f"{seg['reached_duplicates']} duplicate segment_reached reports"
              if seg["reached_duplicates"] else ""),
             (f"mission recovered {recovered} planner records it missed"
              if recovered else ""),
             *service_log_lines(out),
             "sim " + fmt(sim, ["segment_accepted", "segment_duplicate", "segment_rejected",
                                "connects", "frames_resent"]),
             "gateway " + fmt(gw, ["rx_duplicates", "segment_held", "segments_sent",
                                   "segment_stale", "lseq_lost"]),
             per_pid("planner", pl, ["resyncs", "sample_gaps", "watermark_ahead",
                                     "reconciles", "events_recovered", "state_restored_epochs",
                                     "segment_republished", "watermark_stalls", "loop_gaps",
                                     "relink_timeouts"]),
             per_pid("mapping", mp, ["history_batches", "gaps", "batches_duplicate",
                                     "history_incomplete"]),
             per_pid("navigation", nav, ["replayed_messages", "replay_published",
                                         "nav_duplicates", "dvl_duplicates",
                                         "replay_incomplete"])]
    RESULTS.append({"fault": fault, "how": injected,
                    "measured": "; ".join(x for x in parts if x and x.strip() not in
                                          ("sim", "gateway"))})
