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

# name -> (service, how)
FAULTS: dict[str, tuple[str, str]] = {
    "kill-mapping": ("mapping", "kill"),
    "kill-planner": ("planner", "kill"),
    "kill-navigation": ("navigation", "kill"),
    "kill-gateway": ("gateway", "kill"),
    "kill-logger": ("logger", "kill"),
    "kill-router": ("router", "kill"),
    "stop-planner": ("planner", "stop"),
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


def check_segments(log: dict, *, complete_log: bool = True) -> dict[str, Any]:
    """No segment sent twice or stale, each step driven once, from the log and counters."""
    segs = [m for _, m in log[f"{V}/plan/segment"]]
    by_seq: dict[int, dict[str, Any]] = {}
    for m in segs:
        # a re-publication (until the gateway accepts it) must be the same segment
        assert by_seq.setdefault(m["seq"], m) == m, f"segment seq {m['seq']} reused"
    seqs = sorted(by_seq)
    steps = [by_seq[q]["step"] for q in seqs]
    assert steps == list(range(STEPS)), f"steps per seq {steps}: a step planned twice"
    events = [m for _, m in log[f"{V}/vehicle/event"]]
    reached = [m["seq"] for m in events if m["kind"] == "segment_reached"]
    assert len(reached) == len(set(reached)), f"segment_reached twice: {reached}"
    if complete_log:
        assert reached == seqs, (reached, seqs)
    else:
        assert set(reached) <= set(seqs) and reached == sorted(reached)
    rejected = [m for m in events if m["kind"] == "segment_rejected"]
    assert not rejected, rejected
    assert not [m for m in events if m["kind"] == "contingency"]
    sim = last_counters(log, "sim")
    assert sim.get("segment_accepted") == STEPS, sim       # each step accepted once
    assert sim.get("segment_rejected", 0) == 0, sim        # nothing stale or out of area
    for gw in counters_by_pid(log, "gateway"):
        assert gw.get("segment_stale", 0) == 0, gw
    return {"segments_published": len(segs), "sim": sim}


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
        pid = json.loads(pids_file.read_text())[service]
        t_fault_ns = time.time_ns()
        if how == "kill":
            os.kill(pid, signal.SIGKILL)
            injected = f"kill -9 {service} after epoch {TRIGGER_EPOCH}"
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
    if how == "kill":
        assert f"{service} died" in err
        assert sb["restarts"] == {service: 1}, sb["restarts"]
    else:
        assert sb["restarts"] == {}, sb["restarts"]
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

    log = read_bus_log(out)
    seg = check_segments(log, complete_log=service != "logger")
    sim, gw = seg["sim"], last_counters(log, "gateway")
    pl, mp = counters_by_pid(log, "planner"), counters_by_pid(log, "mapping")
    nav = counters_by_pid(log, "navigation")
    gap = bus_gap_s(log, service, t_fault_ns) if service != "logger" else \
        largest_log_gap_s(log, f"{V}/nav")
    clean_log = read_bus_log(clean)
    lost_in_log = len(clean_log[f"{V}/nav"]) - len(log[f"{V}/nav"])
    parts = [f"exit 0 in {wall:.1f} s (clean {clean_wall:.1f} s)",
             f"restarts {sb['restarts'] or 'none'}",
             (f"heartbeat gap on the bus {gap:.2f} s" if gap is not None else "")
             if service != "logger" else f"log gap {gap:.2f} s, {lost_in_log} nav msgs "
                                          f"missing from the log",
             f"samples {sb['samples']} = clean, reward/bound = clean, hypotheses held",
             f"plan/segment msgs {seg['segments_published']} for {STEPS} seqs",
             "sim: " + fmt(sim, ["segment_accepted", "segment_duplicate", "connects",
                                 "frames_resent"]),
             "gateway: " + fmt(gw, ["rx_duplicates", "segment_held", "segments_sent",
                                    "lseq_lost"]),
             "planner: " + " | ".join(fmt(c, ["resyncs", "sample_gaps", "watermark_ahead",
                                              "reconciles", "events_recovered",
                                              "state_restored_epochs", "segment_republished",
                                              "watermark_stalls", "loop_gaps"]) for c in pl),
             "mapping: " + " | ".join(fmt(c, ["history_batches", "gaps", "batches_duplicate",
                                              "history_incomplete"]) for c in mp),
             "navigation: " + " | ".join(fmt(c, ["replayed_batches", "nav_duplicates",
                                                 "dvl_duplicates", "replay_published"])
                                         for c in nav)]
    RESULTS.append({"fault": fault, "how": injected,
                    "measured": "; ".join(x for x in parts if x and not x.endswith(": "))})
