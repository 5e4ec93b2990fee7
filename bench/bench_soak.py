"""The chaos soak (`make soak`, `python -m bench.bench_soak`): a long simulated mission
with random faults from the whole fault matrix, then an account of what the vehicle produced.

    python -m bench.bench_soak [--config configs/soak.toml] [--steps 1000] [--clock x50]
        [--seed 16] [--gap 20:60] [--faults all|kill,stop,link] [--spare planner] [--out DIR]

`isobath mission` runs the mission (its supervisor restarts what dies) with this relay in
the vehicle link (`--sim-port`, `--vehicle-link`). Every 20-60 s (seeded) one fault from
the matrix: kill -9 or SIGSTOP (STOP_S) of a service or the router, or the link paused
(PAUSE_S), reset, or dropped (refused DROP_S); each printed as it happens. A service is
not faulted again once the supervisor has restarted it MAX_RESTARTS times (the mission
would give up; a kill is a restart, and so is a SIGSTOP the service exits after). A zenoh
session of its own (to the mission's router) counts the soundings batches and vehicle
events as they are published; the resident memory (VmRSS of /proc/PID/status) of every
process is sampled every SAMPLE_S.

At the end it prints: every published sounding batch accounted for (each ping the sim
produced has its batch, on the bus or in log.mcap, and mapping's retained samples equal the
retention rule over them), every step driven once, the mission complete, and each
service's memory (start, max, end, growth) with mapping's and planner's growth set beside
what they hold (samples, epoch records). Exit 1 if any of it fails.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

from domain import config as mcfg
from isobath import procs
from isobath.mission import MAX_RESTARTS
from proto import keys
from tools import accounting
from tools.relay import Relay

SERVICES = ["mapping", "planner", "navigation", "gateway", "logger", "router"]
STOP_S, PAUSE_S, DROP_S = 3.0, 5.0, 5.0
SAMPLE_S = 2.0
WARM_S = 20.0     # an incarnation's memory baseline: its first sample this long after start
REPO = procs.REPO


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


class Memory:
    """VmRSS samples by (service, pid)."""

    def __init__(self) -> None:
        self.by: dict[tuple[str, int], list[tuple[float, int]]] = {}

    def sample(self, pids: dict[str, int], now: float) -> None:
        for name, pid in pids.items():
            kb = rss_kb(pid)
            if kb is not None:
                self.by.setdefault((name, pid), []).append((now, kb))

    def table(self) -> dict[str, dict[str, float]]:
        """service -> start, max, end (MB) over the mission, and growth: the largest rise of
        one incarnation from its baseline (WARM_S after start) to its end."""
        out: dict[str, dict[str, float]] = {}
        for (name, _), xs in self.by.items():
            t0 = xs[0][0]
            base = next((kb for t, kb in xs if t - t0 >= WARM_S), xs[-1][1])
            d = out.setdefault(name, {"start": xs[0][1] / 1024, "max": 0.0, "growth": -1e9,
                                      "incarnations": 0})
            d["max"] = max(d["max"], max(kb for _, kb in xs) / 1024)
            d["end"] = xs[-1][1] / 1024
            d["growth"] = max(d["growth"], (xs[-1][1] - base) / 1024)
            d["incarnations"] += 1
        return out


def choose(rng: random.Random, kinds: set[str], deaths: dict[str, int],
           spare: set[str]) -> tuple[str, str]:
    matrix = [("kill", s) for s in SERVICES] + [("stop", s) for s in SERVICES] + \
             [("link", a) for a in ("pause", "reset", "drop")]
    ok = [(k, t) for k, t in matrix if k in kinds and t not in spare
          and (k == "link" or deaths.get(t, 0) < MAX_RESTARTS)]
    return rng.choice(ok)


def inject(kind: str, target: str, pids: dict[str, int], relay: Relay) -> str:
    if kind == "kill":
        os.kill(pids[target], signal.SIGKILL)
        return f"kill -9 {target} (pid {pids[target]})"
    if kind == "stop":
        os.kill(pids[target], signal.SIGSTOP)
        time.sleep(STOP_S)          # the fault itself: frozen this long
        os.kill(pids[target], signal.SIGCONT)
        return f"SIGSTOP {target} (pid {pids[target]}) {STOP_S:.0f} s, SIGCONT"
    if target == "pause":
        relay.pause()
        time.sleep(PAUSE_S)         # the fault itself: the link carries nothing this long
        relay.resume()
        return f"link pause {PAUSE_S:.0f} s"
    if target == "reset":
        relay.reset()
        return "link reset (RST both sockets)"
    relay.drop(DROP_S)
    return f"link drop (reset, connections refused {DROP_S:.0f} s)"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=str(REPO / "configs" / "soak.toml"))
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--clock", default="x50")
    p.add_argument("--seed", type=int, default=16, help="the fault schedule's seed")
    p.add_argument("--gap", default="20:60", help="MIN:MAX wall seconds between faults")
    p.add_argument("--faults", default="all", help="all, or a subset of kill,stop,link")
    p.add_argument("--spare", default="", help="services never faulted (comma-separated)")
    p.add_argument("--stall", type=float, default=180.0,
                   help="stop the mission after this many wall seconds without a step reached")
    p.add_argument("--out", help="mission folder (default runs/<time>-soak)")
    a = p.parse_args(argv)
    lo, hi = (float(x) for x in a.gap.split(":"))
    kinds = {"kill", "stop", "link"} if a.faults == "all" else set(a.faults.split(","))
    spare = set(filter(None, a.spare.split(",")))
    out = Path(a.out or REPO / "runs" / time.strftime("%Y%m%d-%H%M%S-soak"))
    cfg = mcfg.load(a.config, {"mission": {"steps": a.steps}, "sim": {"clock": a.clock}})
    rng = random.Random(a.seed)
    sim_port = procs.free_port()
    relay = Relay(sim_port)
    timeout = int(600 + 60 * a.steps / (cfg.sim.clock_factor or 10.0))   # wall s
    cmd = [sys.executable, "-m", "isobath", "mission", "--config", a.config, "--steps",
           str(a.steps), "--clock", a.clock, "--out", str(out), "--sim-port", str(sim_port),
           "--vehicle-link", f"127.0.0.1:{relay.port}", "--timeout", str(timeout)]
    print(f"soak: {' '.join(cmd[1:])}\n  faults {sorted(kinds)} every {lo:g}-{hi:g} s, seed "
          f"{a.seed}{f', sparing {sorted(spare)}' if spare else ''}", flush=True)
    t0 = time.monotonic()
    # a SIGTERM to the soak stops the mission too (the finally below)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))
    mission = subprocess.Popen(cmd, cwd=REPO, stderr=subprocess.PIPE, text=True)
    tail: list[str] = []

    def echo() -> None:
        for line in mission.stderr:     # type: ignore[union-attr]
            tail.append(line)
            print(f"  mission: {line.rstrip()}", flush=True)
    threading.Thread(target=echo, daemon=True).start()
    mem, bus, deaths, faults = Memory(), None, dict.fromkeys(SERVICES, 0), []
    next_fault, progress = None, (0, time.monotonic())
    try:
        while mission.poll() is None:
            time.sleep(SAMPLE_S)
            now = time.monotonic() - t0
            try:
                pids = json.loads((out / "pids.json").read_text())
            except (OSError, ValueError):
                continue        # not up yet
            mem.sample(pids, now)
            if bus is None:
                bus = accounting.BusWatch(accounting.router_endpoint(pids["router"]),
                                           cfg.mission.vehicle)
                next_fault, progress = now + rng.uniform(lo, hi), (0, time.monotonic())
            if bus is not None and (n := bus.steps_reached()) != progress[0]:
                progress = (n, time.monotonic())
            elif bus is not None and time.monotonic() - progress[1] > a.stall:
                print(f"[{now:7.1f} s] STALLED: no step reached for {a.stall:.0f} s (at "
                      f"{progress[0]} of {a.steps}); stopping the mission", flush=True)
                break
            if (next_fault is not None and now >= next_fault and mission.poll() is None
                    and progress[0] < a.steps):     # none after the last step

                for name in deaths:     # the supervisor's restarts so far (its stderr)
                    deaths[name] = sum(f"warning: {name} died" in ln for ln in tail)
                kind, target = choose(rng, kinds, deaths, spare)
                try:
                    what = inject(kind, target, pids, relay)
                except ProcessLookupError:
                    what = f"{kind} {target}: not running (restarting), skipped"
                faults.append((now, what))
                print(f"[{now:7.1f} s] fault {len(faults)}: {what}", flush=True)
                next_fault = time.monotonic() - t0 + rng.uniform(lo, hi)
    finally:
        if mission.poll() is None:
            mission.send_signal(signal.SIGTERM)
            mission.wait(120)
        relay.close()
    time.sleep(1.0)
    return report(out, cfg, mission.returncode, bus, mem, faults, time.monotonic() - t0)


def report(out: Path, cfg: mcfg.MissionConfig, rc: int, bus: accounting.BusWatch | None,
           mem: Memory, faults: list, wall: float) -> int:
    ok = True

    def check(what: str, fn) -> dict | None:
        nonlocal ok
        try:
            r = fn()
            print(f"PASS {what}: {r}")
            return r
        except (AssertionError, OSError, KeyError, ValueError) as e:
            ok = False
            print(f"FAIL {what}: {str(e).splitlines()[0][:300] if str(e) else repr(e)}")
            return None
    print(f"\n=== soak: {len(faults)} faults in {wall:.0f} s, mission exit {rc} ===")
    log = accounting.read_bus_log(out)
    events = [m for _, m in log.get(keys.vehicle_event(cfg.mission.vehicle), [])]
    batches, dvl = accounting.logged_pings(out, cfg.mission.vehicle)
    live = len(bus.batches) if bus else 0
    sim = bus.sim if bus else {}
    if bus is not None:
        with bus.lock:
            for k, b in bus.batches.items():
                batches.setdefault(k, b)
            dvl |= bus.dvl
            events += bus.events
        bus.close()
    hb = log.get(keys.heartbeat("sim", cfg.mission.vehicle), [])
    if hb and hb[-1][1]["counters"].get("pings", 0) >= sim.get("pings", 0):
        sim = hb[-1][1]["counters"]

    def summary() -> dict:
        s = json.loads((out / "summary.json").read_text())
        assert rc == 0, f"isobath mission exited {rc}"
        assert len(s["cumulative_reward"]) == cfg.mission.steps, "not every step accounted"
        return {"restarts": s["restarts"], "final_reward": round(s["final_reward"], 3),
                "samples": s["samples"], "soundings": s["soundings"]}
    check("mission complete", summary)
    check(f"every published sounding batch accounted for ({live} seen live, the rest from "
          f"log.mcap)", lambda: accounting.check_soundings(out, cfg, batches, dvl,
                                                            int(sim.get("pings", 0))))
    check("every step driven once", lambda: accounting.check_steps(events, cfg.mission.steps))

    def vehicle() -> dict:
        assert sim.get("segment_duplicate", 0) == 0, f"segment_duplicate {sim}"
        return {k: sim.get(k, 0) for k in ("segment_accepted", "segment_duplicate",
                                           "segment_rejected", "holds", "loiters")}
    check("no segment sent twice to the vehicle", vehicle)
    table = mem.table()
    print("\nresident memory (MB): service  start  max  end  growth  incarnations")
    for name in sorted(table):
        d = table[name]
        print(f"  {name:10s} {d['start']:6.1f} {d['max']:6.1f} {d['end']:6.1f} "
              f"{d['growth']:+6.1f}  {d['incarnations']}")
    ekey = keys.plan_epoch(cfg.mission.vehicle)
    epochs = {m["step"]: len(msgpack.packb(m)) for _, m in log.get(ekey, [])}
    n = len(np.load(out / "samples.npz")["seqs"]) if (out / "samples.npz").exists() else 0
    print(f"  held: {n} retained samples ({n * 32 / 2**20:.1f} MB as 4 float64 each; mapping "
          f"also indexes them for the GP, the planner keeps a replica), {len(epochs)} epoch "
          f"records ({sum(epochs.values()) / 2**20:.1f} MB of msgpack: the planner keeps "
          f"each, with its path and terminal lawnmower, for re-sending and plan/records)")
    for name, d in table.items():
        if name not in ("mapping", "planner") and d["growth"] >= 20.0:
            ok = False
            print(f"FAIL memory: {name} grew {d['growth']:.1f} MB (limit 20 MB)")
    print(f"\nsoak {'PASSED' if ok else 'FAILED'}; mission folder {out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
