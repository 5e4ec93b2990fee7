"""The fault matrix on a real-time clock: `isobath mission --clock x10` (lawnmower, 8 steps,
seed 4, as test_faults), each service and the router killed (kill -9, here) or frozen
(SIGSTOP STOP_S, past the 2 s zenoh lease: test_realtime_faults_stop.py) after epoch 3; the
vehicle link faults are in test_realtime_faults_link.py (three files: pytest-xdist runs a
file on one worker). In real time the mission is not bit-exact (when a planner
epoch starts depends on the machine), so it is checked against what the vehicle itself
produced, not against a fault-free run:

- every DVL ping on the bus (the gateway's, from the vehicle's first ping on, none
  skipped) has its soundings batch (in log.mcap or seen live by a session of the test's
  own on the mission's bus), and the mapping service's retained
  samples equal the retention rule re-run over those batches (`tools/accounting.py`): none
  lost that was published, none twice; summary soundings published == ingested;
- the vehicle was never left without a valid segment past the hold timeout (the sim's
  vehicle-time gauge `idle_max_vehicle_ms`, no loiter), each step driven once, each segment
  accepted once and never stale (test_faults.check_segments / check_hold);
- every retained sample is in the log.

When the planner falls behind the vehicle by more than its lead (one step, 1.9 s of wall
time at x10: an outage, or a loaded machine), the gateway's contingency drives the next
steps and supersedes the planner's late segments; the planner adopts those steps and takes
over from the contingency's end (docs/design.md §6). A mission that reaches no new step for
STALL_S is stopped and fails, naming the stall's signature in the gateway's log if it is
there (DEFECTS: the defects this fixed); a mission that completes (the contingency's steps
allowed, each step once) is asserted in full.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest

from domain import config as mcfg
from tools import accounting

from .conftest import mission_popen
from .test_faults import (
    STEPS,
    check_hold,
    check_segments,
    counters_by_pid,
    inject_process_fault,
    last_counters,
    read_bus_log,
    wait_for,
)

# the long acceptance cases: `make test-long` (CI runs it after `make test`)
pytestmark = [pytest.mark.integration, pytest.mark.long]

CLOCK = "x10"
STOP_S = 3.0        # past the 2 s zenoh lease; 30 s of vehicle time, under the 60 s hold
V = "auv/690"
SERVICES = ["mapping", "planner", "navigation", "gateway", "logger", "router"]
# the sim's clock jumps: test_realtime_faults_link.py (a sim switch, like the link drop)
KILLS = [(s, "kill") for s in SERVICES]      # the SIGSTOPs: test_realtime_faults_stop.py
# the signatures in the gateway's log of the stalls fixed in 0e169fd, and what they meant
DEFECTS = {
    "superseded by the contingency": "the planner never plans again after the contingency "
                                     "superseded its segment",
    "went stale before it was sent": "the planner re-sends a segment that was stale when "
                                     "planned (its epoch's time lagged the vehicle's) and "
                                     "never re-plans it: the vehicle loiters",
}
STALL_S = 45.0      # wall s without a step reached (a step takes 1.9 s at x10)
DONE = re.compile(r"done in [\d.]+ s")


def run_mission(out: Path, extra: list[str], inject) -> tuple[subprocess.Popen[str], str,
                                                                 accounting.BusWatch | None]:
    """Start the x10 mission, attach a bus watch once its router is up, run `inject(out)`,
    and wait for the end. A mission that reaches no new step for STALL_S is stopped and
    fails (with a stall signature's evidence, DEFECTS, when the gateway's log has one)."""
    p = mission_popen(out, "--clock", CLOCK, *extra, timeout_s=240)
    watch = None
    try:
        wait_for(lambda: (out / "pids.json").exists(), 180, "the mission's services", p)
        watch = accounting.BusWatch(accounting.router_endpoint(
            json.loads((out / "pids.json").read_text())["router"]),
            mcfg.load(out / "mission.toml").mission.vehicle)
        injected = inject(out, p) if inject else "link fault (see the relay)"
        gw_log = out / "logs" / "gateway.log"
        progress = (0, time.monotonic())
        while p.poll() is None:
            if (n := watch.steps_reached()) != progress[0]:
                progress = (n, time.monotonic())
            elif n < STEPS and time.monotonic() - progress[1] > STALL_S:   # (then: the report)
                # no step for STALL_S: a known defect's signature, or a failure
                text = gw_log.read_text(errors="replace")
                p.send_signal(signal.SIGTERM)
                p.communicate(timeout=120)
                found = [k for k in DEFECTS if k in text]
                lines = [ln[24:] for ln in text.splitlines() if found and (
                    found[0] in ln or "contingency step" in ln)]
                pytest.fail(f"no step reached for {STALL_S:.0f} s after {n} of {STEPS} "
                            f"({injected})" + (f"; {DEFECTS[found[0]]}: {lines[0]} ... "
                                               f"{len(lines)} such gateway lines" if found
                                               else ""))
            time.sleep(0.2)     # polling the bus watch and the mission's log files
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
        if watch is not None:
            watch.close()     # its lists stay readable
    return p, err, watch


def check_realtime(out: Path, err: str, watch: accounting.BusWatch | None,
                   complete_log: bool = True) -> dict:
    """What every real-time case asserts; returns the figures."""
    cfg = mcfg.load(out / "mission.toml")
    log = read_bus_log(out)
    s = json.loads((out / "summary.json").read_text())
    assert s["clock"] == CLOCK and len(s["cumulative_reward"]) == STEPS
    # (summary soundings "published" is what the mission's own follower happened to receive:
    # a best-effort observer that misses batches a frozen navigation flushes at once, which
    # mapping then catches up from navigation's history; the account below is the check)
    batches, dvl = accounting.logged_pings(out, cfg.mission.vehicle)
    live = 0
    sim = last_counters(log, "sim")
    if watch is not None:
        live = len(watch.batches)
        for k, b in watch.batches.items():
            batches.setdefault(k, b)
        dvl |= watch.dvl
        if watch.sim.get("pings", 0) > sim.get("pings", 0):
            sim = watch.sim
    sound = accounting.check_soundings(out, cfg, batches, dvl, int(sim["pings"]))
    # the vehicle's own count: every ping it made before the gateway stopped was delivered
    # (the gateway stops before the sim, so the sim may count a few more)
    assert sound["pings"] <= sim["pings"], (sound, sim)
    assert sound["samples"] == s["samples"] > 20
    # every sample in the log, none skipped (real time: mapping goes on retaining after the
    # mission's snapshot at the last bound, while the services are being stopped)
    logged = sorted({m["seq"] for _, m in log[f"{V}/map/samples"]})
    assert logged == list(range(1, len(logged) + 1)) and len(logged) >= s["samples"], \
        f"samples missing from the log: {sorted(set(range(1, s['samples'] + 1)) - set(logged))}"
    if watch is not None:   # the events the log missed (a logger or router outage)
        log[f"{V}/vehicle/event"] += [(0, m) for m in watch.events]
    seg = check_segments(log, complete_log=complete_log, contingency_ok=True)
    hold = check_hold(log)
    return {"summary": s, "sound": sound, "live": live, "seg": seg, "hold": hold, "log": log}


def process_fault(tmp_path: Path, service: str, how: str) -> None:
    out = tmp_path / f"{how}-{service}"
    p, err, watch = run_mission(out, [], lambda o, proc: inject_process_fault(
        o, service, how, STOP_S, proc)[0])
    assert p.returncode == 0, err[-5000:]
    r = check_realtime(out, err, watch, complete_log=service != "logger")
    restarts = r["summary"]["restarts"]
    if how == "kill":
        assert f"{service} died" in err and restarts == {service: 1}, restarts
    else:   # frozen, not dead: only a planner stalled past its lease exits for a restart
        assert set(restarts) <= {"planner"} and (service == "planner") == bool(restarts), \
            restarts
    # the fault reached the service: its heartbeat went quiet, or a new incarnation
    incarnations = counters_by_pid(r["log"], service) if service != "router" else []
    if how == "kill" and service not in ("router", "logger"):
        assert len(incarnations) == 2, len(incarnations)
    print(f"\n{how}-{service} at {CLOCK}: restarts {restarts or 'none'}; "
          f"{r['sound']['pings']} pings, all batched ({r['live']} seen live), "
          f"{r['sound']['samples']} samples = the retention rule's; "
          f"longest without a segment {r['hold']['idle_vehicle_s']:.1f} s vehicle "
          f"({r['hold']['idle_wall_s']:.2f} s wall), {r['hold']['holds']} holds, 0 loiter; "
          f"{' '.join(DONE.findall(err))}")


def measured_defect(service: str, what: str):
    """A case that failed here for a defect outside the tests (AssertionError only: any
    other error still fails; XFAIL in the summary, so it stays in view)."""
    return pytest.param(service, marks=pytest.mark.xfail(raises=AssertionError, reason=what))


@pytest.mark.parametrize("service", SERVICES)
def test_kill_on_a_realtime_clock(tmp_path, service):
    process_fault(tmp_path, service, "kill")
