"""Faults with real processes, through `isobath mission` (lockstep, lawnmower, 8 steps, one
seed): kill -9 each service and the router mid-mission (the mission's supervisor restarts
it), SIGSTOP the planner past its zenoh lease, and fault the vehicle link itself — a TCP
relay put between gateway and sim (`isobath mission --sim-port/--vehicle-link`) stops
carrying traffic for 10 s (pause) or resets both sockets (reset), and the sim's own
`--link-drop` resets the link from the vehicle side and refuses connections for 5 s. In
every case the mission completes, no retained sample is lost compared with the fault-free
run of the same seed, no segment is driven twice, sent twice to the vehicle or sent stale,
the reward is the same, both hypotheses still hold, and the vehicle is never left without
a segment longer than the hold timeout (HOLD_TIME_S, after which it would loiter).

"Without a segment" in lockstep: the sim's clock stops at a waypoint with nothing to drive
(and while the gateway is silent), so the vehicle-time hold is ~0 by construction; what is
measured and bounded is therefore also wall time — the sim's gauges (sim/server.py):
`idle_max_wall_ms` / `idle_max_vehicle_ms` (no segment to drive, wall / vehicle time),
`clock_stop_max_ms` (the lockstep clock stood still for any reason: the longest a
real-time vehicle would have gone unattended), `gateway_silent_max_ms`, `loiters`; and,
from the log, the vehicle-time wait at each waypoint and the hold/loiter events.

Every case records what happened (restarts, how long the service was gone from the bus,
its catch-up counters, the link counters, the hold measurements) into `faults.md` next to
the runs and prints it (`pytest -s`); the fault-free run is shared by every case.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import struct
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from isobath import procs
from proto import frames as fr
from tools import accounting
from tools.accounting import read_bus_log
from tools.relay import read_chunk, shutdown

from .conftest import CLEAN_ARGS, MISSION_WALL_S, loopback_listener, mission_popen

STEPS = 8
SEED = 4
TRIGGER_EPOCH = 3          # inject once the planner has published this epoch
STOP_S = 10.0              # SIGSTOP duration (well past the 2 s zenoh lease)
LINK_STEP = 3              # link faults strike half-way along this step's segment
PAUSE_S = 10.0             # link pause (well past LINK_TIMEOUT_S: both sides declare it down)
DROP_S = 5.0               # sim --link-drop: connections refused this long (wall)
HOLD_S = fr.HOLD_TIME_S    # the vehicle holds this long without a segment, then loiters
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
    # the vehicle link (no process dies): through a relay, or the sim's own fault switch
    "link-pause": ("link", "pause"),
    "link-reset": ("link", "reset"),
    "link-drop": ("link", "drop"),
}

RESULTS: list[dict[str, Any]] = []


def mission(out: Path, extra: list[str] | None = None) -> subprocess.Popen[str]:
    return mission_popen(out, *(extra or []))


class LinkProxy:
    """A TCP relay in the vehicle link: 127.0.0.1:`port` (the gateway connects here) →
    127.0.0.1:`upstream` (the sim). It follows the vehicle's frames (nav `t`) and, at the
    first nav frame with t ≥ `at_t`, injects its fault once:
    - "pause": nothing is carried either way for `pause_s` wall seconds (a stalled network:
      the relay reads nothing, so the senders' socket buffers fill; the chunk that held the
      trigger is delivered late). Connections made meanwhile wait; at the end the newest
      one is connected to the sim (the gateway uses one at a time), older ones are closed.
    - "reset": both sockets of every connection are reset (RST, SO_LINGER 0): what they
      held is lost, the chunk that held the trigger too.
    Sockets are blocking with `select` for readiness, so a slow reader never times a send
    out (that would be a fault the test did not mean)."""

    def __init__(self, upstream: int, action: str, at_t: float | None, pause_s: float = 0.0,
                 after_seq: int | None = None, lead_t: float = 0.0) -> None:
        """`at_t` None: the trigger time is `lead_t` after the vehicle reports reaching the
        end of planner segment `after_seq` (a real-time clock: the times are not known)."""
        assert action in ("pause", "reset")
        self.upstream, self.action, self.at_t, self.pause_s = upstream, action, at_t, pause_s
        self.after_seq, self.lead_t = after_seq, lead_t
        self.ls = loopback_listener(8, 0.1)
        self.port = self.ls.getsockname()[1]
        self.lock = threading.Lock()
        self.socks: list[socket.socket] = []
        self.latest: socket.socket | None = None
        self.accepted = self.connected = self.held_closed = 0
        self.fired_t: float | None = None       # vehicle time of the triggering nav frame
        self.fired_wall = self.resumed_wall = 0.0
        self.resume_at = 0.0
        self.stopping = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def paused(self) -> bool:
        return time.monotonic() < self.resume_at

    def _wait_resumed(self) -> None:
        while self.paused() and not self.stopping.is_set():
            time.sleep(0.02)     # the fault itself: the link carries nothing this long

    def _accept(self) -> None:
        while not self.stopping.is_set():
            try:
                down, _ = self.ls.accept()
            except (TimeoutError, OSError):
                continue
            with self.lock:
                self.accepted += 1
                self.latest = down
                self.socks.append(down)
            threading.Thread(target=self._serve, args=(down,), daemon=True).start()

    def _serve(self, down: socket.socket) -> None:
        self._wait_resumed()
        if self.stopping.is_set():
            return
        if down is not self.latest:     # abandoned by the gateway during the pause
            self.held_closed += 1
            self._close(down)
            return
        try:
            up = socket.create_connection(("127.0.0.1", self.upstream), timeout=2.0)
        except OSError:
            self._close(down)
            return
        up.settimeout(None)
        down.settimeout(None)
        with self.lock:
            self.socks.append(up)
            self.connected += 1
        threading.Thread(target=self._pump, args=(up, down, True), daemon=True).start()
        threading.Thread(target=self._pump, args=(down, up, False), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, from_vehicle: bool) -> None:
        decoder = fr.FrameDecoder() if from_vehicle else None
        while not self.stopping.is_set():
            if self.paused():
                time.sleep(0.02)
                continue
            data = read_chunk(src)
            if data == b"":
                continue
            if data is None:
                break
            if decoder is not None and self.fired_t is None and self._trigger(decoder, data):
                if self.action == "reset":
                    self.reset()
                    break
                self._wait_resumed()
                self.resumed_wall = time.monotonic()
            try:
                dst.sendall(data)
            except OSError:
                break
        shutdown(src, dst)

    def _trigger(self, decoder: fr.FrameDecoder, data: bytes) -> bool:
        for item in decoder.feed(data):
            if (self.at_t is None and isinstance(item, fr.SegmentReached)
                    and item.seq == fr.link_seq(self.after_seq or 0)):
                self.at_t = item.t + self.lead_t
            if isinstance(item, fr.NavFrame) and self.at_t is not None and item.t >= self.at_t:
                with self.lock:
                    if self.fired_t is not None:
                        return False
                    self.fired_t, self.fired_wall = item.t, time.monotonic()
                    if self.action == "pause":
                        self.resume_at = self.fired_wall + self.pause_s
                return True
        return False

    @staticmethod
    def _close(sk: socket.socket, rst: bool = False) -> None:
        try:
            if rst:
                sk.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            sk.close()
        except OSError:
            pass

    def reset(self) -> None:
        with self.lock:
            socks, self.socks = self.socks, []
        for sk in socks:
            self._close(sk, rst=True)

    def close(self) -> None:
        self.stopping.set()
        self.reset()
        self.ls.close()


def wait_for(pred, timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    """Poll `pred` until `timeout`; fail at once if the mission `proc` exited meanwhile."""
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        assert proc is None or proc.poll() is None, \
            f"the mission exited ({proc.returncode}) before {what}"
        time.sleep(0.02)   # polling files the mission writes, not a readiness sleep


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


def vehicle_events(log: dict) -> list[dict[str, Any]]:
    return [m for _, m in log.get(f"{V}/vehicle/event", [])]


def relayed_acceptance(m: dict[str, Any]) -> bool:
    """An acceptance the gateway learnt from the vehicle's hello ("held by the vehicle") or
    repeats ("again"): its `t` is the time of that, not of the acceptance."""
    d = m.get("detail") or ""
    return m["kind"] == "segment_accepted" and ("held by the vehicle" in d
                                                 or d.startswith("again"))


def step_times(log: dict, kind: str) -> dict[int, float]:
    """step -> the earliest vehicle time of a `kind` event for it (acceptances: the
    vehicle's own, not relayed ones)."""
    out: dict[int, float] = {}
    for m in vehicle_events(log):
        if relayed_acceptance(m):
            continue
        if m["kind"] == kind and m.get("step") is not None and m.get("t") is not None:
            out[m["step"]] = min(out.get(m["step"], m["t"]), m["t"])
    return out


def link_fault_t(clean_log: dict) -> float:
    """Half-way along step LINK_STEP's segment in the fault-free run (lockstep: the same
    vehicle times in every run of the seed)."""
    reached = step_times(clean_log, "segment_reached")
    return round((reached[LINK_STEP - 1] + reached[LINK_STEP]) / 2, 1)


def check_hold(log: dict) -> dict[str, float]:
    """The vehicle is never left without a segment longer than HOLD_S: in vehicle time and in
    wall time (sim gauges), with the lockstep clock's longest stop as the conservative wall
    bound, from the sim; no loiter, and from the log the vehicle-time wait at waypoints."""
    sim = last_counters(log, "sim")
    for k in ("idle_max_wall_ms", "idle_max_vehicle_ms", "clock_stop_max_ms",
              "gateway_silent_max_ms"):
        assert k in sim, f"sim heartbeat lacks {k}: {sim}"
    h = {"idle_wall_s": sim["idle_max_wall_ms"] / 1000,
         "idle_vehicle_s": sim["idle_max_vehicle_ms"] / 1000,
         "clock_stop_s": sim["clock_stop_max_ms"] / 1000,
         "gateway_silent_s": sim["gateway_silent_max_ms"] / 1000}
    # vehicle time from reaching step k-1's end to the acceptance of step k (> 0: it waited;
    # lockstep: 0, its clock stops at the waypoint), where the log has both
    reached, accepted = step_times(log, "segment_reached"), step_times(log, "segment_accepted")
    waits = [accepted[k] - reached[k - 1] for k in range(1, STEPS)
             if k in accepted and k - 1 in reached]
    h["waypoint_wait_vehicle_s"] = max([0.0, *waits])
    ev = vehicle_events(log)
    h["holds"] = sum(m["kind"] == "hold" for m in ev)
    h["hold_reasons"] = sorted({m.get("detail") or "" for m in ev if m["kind"] == "hold"})
    # loiters up to the mission's end (real time: after the final segment the vehicle
    # holds, and loiters HOLD_S later while the services are being stopped)
    end = max([m["t"] for m in ev if m["kind"] == "segment_reached"], default=None)
    assert not [m for m in ev if m["kind"] == "loiter" and (
        end is None or m["t"] < end + HOLD_S)], "the vehicle loitered"
    hbs = [hb.get("counters") or {} for _, hb in heartbeats(log, "sim")
           if end is None or hb.get("t") is None or hb["t"] < end + HOLD_S]
    assert (hbs[-1] if hbs else sim).get("loiters", 0) == 0, sim
    for k in ("idle_vehicle_s", "waypoint_wait_vehicle_s", "idle_wall_s", "clock_stop_s"):
        assert h[k] < HOLD_S, f"vehicle without a segment too long: {k}={h[k]} s ≥ {HOLD_S}"
    return h


def hold_text(h: dict[str, Any]) -> str:
    reasons = f" ({'; '.join(h['hold_reasons'])})" if h["hold_reasons"] else ""
    return (f"without a segment: max {h['idle_wall_s']:.2f} s wall / "
            f"{h['idle_vehicle_s']:.1f} s vehicle time (log: waypoint wait "
            f"{h['waypoint_wait_vehicle_s']:.1f} s vehicle), lockstep clock stopped max "
            f"{h['clock_stop_s']:.2f} s wall, gateway unheard max {h['gateway_silent_s']:.2f} s;"
            f" {h['holds']} hold events{reasons}, 0 loiter (limit {HOLD_S:.0f} s)")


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


def check_segments(log: dict, *, complete_log: bool = True,
                   contingency_ok: bool = False) -> dict[str, Any]:
    """No segment sent twice or stale, each step driven once, from the log and counters.
    `contingency_ok` (real time): steps the gateway's contingency drove (and the planner
    segments it superseded, never sent) are allowed; each step is still driven once."""
    segs = [m for _, m in log[f"{V}/plan/segment"]]
    by_seq: dict[int, dict[str, Any]] = {}
    for m in segs:
        # a re-publication (until the gateway accepts it) must be the same segment
        assert by_seq.setdefault(m["seq"], m) == m, f"segment seq {m['seq']} reused"
    seqs = sorted(by_seq)
    steps = [by_seq[q]["step"] for q in seqs]
    if complete_log and not contingency_ok:
        assert steps == list(range(STEPS)), f"steps per seq {steps}: a step planned twice"
    else:   # the logger's own outage is a hole in the log; the contingency's steps and the
        # planner segments it superseded, planned again from its end (real time)
        sup = {m.get("seq") for _, m in log[f"{V}/vehicle/event"] if contingency_ok
               and m["kind"] == "segment_rejected" and "superseded" in (m.get("detail") or "")}
        steps = [by_seq[q]["step"] for q in seqs if q not in sup]
        assert steps == sorted(set(steps)) and set(steps) <= set(range(STEPS)), steps
    events = [m for _, m in log[f"{V}/vehicle/event"]]
    reached_msgs = [m for m in events if m["kind"] == "segment_reached"]
    # a restarted gateway hands on again the frames its predecessor had published but
    # not yet acknowledged (proto/LINK.md): the same arrival twice, byte for byte — a
    # duplicate report, not a segment driven twice. Distinct arrivals must be unique.
    arrivals: list[tuple] = []
    for m in reached_msgs:
        a = (m.get("seq"), m["t"], m.get("north"), m.get("east"))     # a contingency: none
        if a not in arrivals:
            arrivals.append(a)
    reached = [a[0] for a in arrivals if a[0] is not None or not contingency_ok]
    assert len(reached) == len(set(reached)), f"a segment reached twice: {arrivals}"
    if contingency_ok:
        assert set(reached) <= set(seqs), (reached, seqs)
        events_ = [m for m in events if m["kind"] == "segment_reached"]
        accounting.check_steps(events_, STEPS)        # each step once, whoever sent it
    elif complete_log:
        assert reached == seqs, (reached, seqs)
    else:
        assert reached == sorted(reached) and set(reached) <= set(range(1, STEPS + 1))
    rejected = [m for m in events if m["kind"] == "segment_rejected"
                and not (contingency_ok and "superseded" in (m.get("detail") or ""))]
    assert not rejected, rejected
    assert contingency_ok or not [m for m in events if m["kind"] == "contingency"]
    # never stale: each segment was accepted by the vehicle within its validity
    for m in events:
        if (m["kind"] == "segment_accepted" and m.get("seq") in by_seq
                and m.get("t") is not None and not relayed_acceptance(m)):
            assert m["t"] <= by_seq[m["seq"]]["valid_until"], (m, by_seq[m["seq"]])
    sim = last_counters(log, "sim")
    assert sim.get("segment_accepted") == STEPS, sim       # each step accepted once
    assert sim.get("segment_rejected", 0) == 0, sim        # nothing stale or out of area
    # never sent twice: the vehicle never received a segment it already had (a re-send
    # after a reconnect is only of a segment the vehicle's hello shows it lacks)
    assert sim.get("segment_duplicate", 0) == 0, sim
    for gw in counters_by_pid(log, "gateway"):
        assert gw.get("segment_stale", 0) == 0, gw
        assert gw.get("lseq_lost", 0) == 0, gw              # no vehicle data given up
    assert sim.get("retained_dropped", 0) == 0, sim
    return {"segments_published": len(segs), "sim": sim,
            "reached_duplicates": len(reached_msgs) - len(arrivals)}


@pytest.fixture(scope="module")
def runs(tmp_path_factory, clean_run):
    base = tmp_path_factory.mktemp("faults")
    # the fault-free run: the session's shared mission, the same command as mission()
    assert CLEAN_ARGS == ["--planner", "lawnmower", "--steps", str(STEPS), "--seed", str(SEED)]
    clean, clean_wall = clean_run.out, clean_run.wall_s
    clean_log = read_bus_log(clean)
    check_segments(clean_log)
    h = check_hold(clean_log)
    RESULTS.append({"fault": "none", "how": "the fault-free run every case is compared with",
                    "measured": f"exit 0 in {clean_wall:.1f} s; {hold_text(h)}"})
    yield base, clean, clean_wall, clean_log
    table = base / "faults.md"
    lines = ["| fault | how injected | measured |", "|---|---|---|"]
    for r in RESULTS:
        lines.append(f"| {r['fault']} | {r['how']} | {r['measured']} |")
    table.write_text("\n".join(lines) + "\n")
    print("\n" + "\n".join(lines) + f"\n(table in {table})")


def fmt(d: dict[str, Any], names: list[str]) -> str:
    return ", ".join(f"{n}={d[n]}" for n in names if d.get(n))


def inject_process_fault(out: Path, service: str, how: str, stop_s: float = STOP_S,
                         proc: subprocess.Popen | None = None) -> tuple[str, int]:
    """Wait for epoch TRIGGER_EPOCH, then kill -9 or SIGSTOP/SIGCONT (`stop_s`) the
    service(s). Returns what was done and when (wall ns)."""
    pids_file, planner_log = out / "pids.json", out / "logs" / "planner.log"
    wait_for(lambda: pids_file.exists() and planner_log.exists()
             and f"epoch {TRIGGER_EPOCH}:" in planner_log.read_text(errors="replace"),
             MISSION_WALL_S, f"epoch {TRIGGER_EPOCH}", proc)
    pids = json.loads(pids_file.read_text())
    pid = pids[service.split(",")[0]]
    t_fault_ns = time.time_ns()
    if how == "kill":
        for name in service.split(","):
            os.kill(pids[name], signal.SIGKILL)
        return (f"kill -9 {' and '.join(service.split(','))} after epoch {TRIGGER_EPOCH}",
                t_fault_ns)
    os.kill(pid, signal.SIGSTOP)
    time.sleep(stop_s)           # the fault itself: frozen this long
    os.kill(pid, signal.SIGCONT)
    return f"SIGSTOP {service} {stop_s:g} s after epoch {TRIGGER_EPOCH}, SIGCONT", t_fault_ns


def check_link_fault(log: dict, how: str, proxy: LinkProxy | None, at_t: float,
                     pause_s: float = PAUSE_S) -> list[str]:
    """The link fault really happened and the link came back; what it did, for the table."""
    sim, ev = last_counters(log, "sim"), vehicle_events(log)
    gws = counters_by_pid(log, "gateway")
    assert len(gws) == 1, "the gateway restarted"
    gw = gws[0]
    downs = [i for i, m in enumerate(ev) if m["kind"] == "link_down"]
    ups = [i for i, m in enumerate(ev) if m["kind"] == "link_up"]
    # the link went down and came back (the mission's first link_up can precede the
    # logger's discovery of the gateway, so it is not counted on)
    assert downs and [i for i in ups if i > downs[0]], [m["kind"] for m in ev]
    assert sim.get("connects", 0) >= 2, sim
    silent = sim["gateway_silent_max_ms"] / 1000
    parts = []
    if proxy is not None:
        assert proxy.fired_t is not None, "the relay never saw the trigger time"
        assert at_t <= proxy.fired_t < at_t + 1.0, (proxy.fired_t, at_t)
        parts.append(f"relay fired at vehicle t={proxy.fired_t:.1f} s; relay connections "
                     f"{proxy.connected}"
                     + (f" ({proxy.held_closed} made during the pause closed)"
                        if proxy.held_closed else ""))
        # the frames in the trigger chunk never reached the gateway: re-sent by the sim
        assert sim.get("frames_resent", 0) > 0, sim
    if how == "pause":
        assert proxy is not None and proxy.resumed_wall - proxy.fired_wall >= pause_s - 0.05
        # the vehicle heard nothing for the whole pause, the gateway timed the link out,
        # and the vehicle said it held (lockstep: its clock stopped), delivered afterwards
        assert silent >= pause_s - 0.5, silent
        assert gw.get("link_timeouts", 0) >= 1, gw
        assert [m for m in ev if m["kind"] == "hold" and "gateway silent" in
                (m.get("detail") or "")], "no hold event for the silent gateway"
        parts.append(f"link carried nothing {proxy.resumed_wall - proxy.fired_wall:.1f} s")
    if how == "drop":
        assert sim.get("link_drops") == 1, sim
        assert sim.get("connects_refused", 0) >= 1, sim      # the gateway tried meanwhile
    parts.append(f"vehicle heard nothing from the gateway for {silent:.2f} s; "
                 f"{len(downs)} link_down, {len(ups)} link_up")
    parts.append("sim " + fmt(sim, ["connects", "connects_refused", "link_drops",
                                    "frames_resent", "holds"]))
    parts.append("gateway " + fmt(gw, ["connects", "link_timeouts", "rx_duplicates",
                                       "send_errors"]))
    return parts


@pytest.mark.parametrize("fault", list(FAULTS))
def test_fault_mid_mission(runs, fault):
    base, clean, clean_wall, clean_log = runs
    service, how = FAULTS[fault]
    link = service == "link"
    out = base / fault
    proxy: LinkProxy | None = None
    at_t = link_fault_t(clean_log)
    extra: list[str] = []
    if how in ("pause", "reset"):
        sim_port = procs.free_port()
        proxy = LinkProxy(sim_port, how, at_t, PAUSE_S)
        extra = ["--sim-port", str(sim_port), "--vehicle-link", f"127.0.0.1:{proxy.port}"]
        injected = (f"TCP relay gateway↔sim (`--sim-port`, `--vehicle-link`): when the "
                    f"vehicle's nav for t≥{at_t} s (half-way along step {LINK_STEP}) passes "
                    f"(the lockstep sim may be ahead by its flow-control window), it " +
                    (f"carries nothing either way for {PAUSE_S:.0f} s, then resumes"
                     if how == "pause" else "resets both sockets (RST, buffers lost)"))
    elif how == "drop":
        extra = [f"--sim-arg=--link-drop={at_t}:{DROP_S}"]
        injected = (f"sim `--link-drop {at_t}:{DROP_S:.0f}` (via `--sim-arg`): at vehicle "
                    f"t={at_t} s the sim resets the connection and refuses connections for "
                    f"{DROP_S:.0f} s")
    t_start = time.monotonic()
    p = mission(out, extra)
    try:
        t_fault_ns = time.time_ns()
        if not link:
            injected, t_fault_ns = inject_process_fault(out, service, how, proc=p)
        _, err = p.communicate(timeout=MISSION_WALL_S + 100)
    finally:
        if p.poll() is None:
            p.kill()
        if proxy is not None:
            proxy.close()
    wall = time.monotonic() - t_start
    assert p.returncode == 0, err[-5000:]

    sa = json.loads((clean / "summary.json").read_text())
    sb = json.loads((out / "summary.json").read_text())
    # a planner stalled past its zenoh lease exits to be restarted (services/planner/node.py)
    if link:
        assert "died" not in err and sb["restarts"] == {}, (sb["restarts"], err[-3000:])
    else:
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
    # the log holds every retained sample too (the logger records what it missed from
    # mapping's snapshot): a report from the log alone equals the mapping service's set
    logged = sorted({m["seq"] for _, m in log[f"{V}/map/samples"]})
    assert logged == list(range(1, sb["samples"] + 1)), \
        f"samples missing from the log: {sorted(set(range(1, sb['samples'] + 1)) - set(logged))}"
    seg = check_segments(log, complete_log=service != "logger")
    hold = check_hold(log)
    link_parts = check_link_fault(log, how, proxy, at_t) if link else []
    sim, gw = seg["sim"], last_counters(log, "gateway")
    pl, mp = counters_by_pid(log, "planner"), counters_by_pid(log, "mapping")
    nav = counters_by_pid(log, "navigation")
    gap = largest_log_gap_s(log, f"{V}/nav")
    lost_in_log = len(clean_log[f"{V}/nav"]) - len(log[f"{V}/nav"])

    def per_pid(name: str, cs: list[dict[str, int]], names: list[str]) -> str:
        txt = [fmt(c, names) for c in cs]
        if len(txt) > 1:
            txt = [f"before: {txt[0] or '-'}", f"after restart: {txt[1] or '-'}"] + txt[2:]
        return f"{name} " + " / ".join(txt) if any(t.split(": ")[-1] not in ("", "-")
                                                    for t in txt) else ""
    if service == "logger":
        absent = [f"log gap {gap:.2f} s: {lost_in_log} of {len(clean_log[f'{V}/nav'])} nav "
                  f"msgs and {STEPS - len({m['seq'] for _, m in log[f'{V}/plan/segment']})} "
                  f"segments missing from the log"]
    elif link:
        absent = link_parts
    else:
        absent = [f"{n} heartbeat absent {g:.2f} s" for n in service.split(",")
                  if (g := bus_gap_s(log, n, t_fault_ns)) is not None]
    parts = [f"exit 0 in {wall:.1f} s (clean run {clean_wall:.1f} s)",
             f"restarts {sb['restarts'] or 'none'}",
             *absent,
             f"samples {sb['samples']} identical, reward and bound identical, hypotheses held",
             f"{seg['segments_published']} plan/segment msgs for {STEPS} seqs, each accepted "
             f"once, 0 re-sent to the vehicle, 0 stale",
             hold_text(hold),
             (f"{seg['reached_duplicates']} duplicate segment_reached reports"
              if seg["reached_duplicates"] else ""),
             (f"mission recovered {recovered} planner records it missed"
              if recovered else ""),
             *service_log_lines(out),
             *([] if link else [
                 "sim " + fmt(sim, ["segment_accepted", "segment_duplicate",
                                    "segment_rejected", "connects", "frames_resent"]),
                 "gateway " + fmt(gw, ["rx_duplicates", "segment_held", "segments_sent",
                                       "segment_stale", "lseq_lost"])]),
             per_pid("planner", pl, ["resyncs", "sample_gaps", "watermark_ahead",
                                     "reconciles", "events_recovered", "state_restored_epochs",
                                     "segment_republished", "watermark_stalls", "loop_gaps",
                                     "relink_timeouts"]),
             per_pid("mapping", mp, ["history_batches", "gaps", "batches_duplicate",
                                     "history_incomplete"]),
             per_pid("navigation", nav, ["replayed_messages", "replay_published",
                                         "nav_duplicates", "dvl_duplicates",
                                         "replay_incomplete"]),
             per_pid("logger", counters_by_pid(log, "logger"), ["samples_recovered",
                                                                "reloaded"]),
             f"all {sb['samples']} samples in the log"]
    RESULTS.append({"fault": fault, "how": injected,
                    "measured": "; ".join(x for x in parts if x and x.strip() not in
                                          ("sim", "gateway"))})
