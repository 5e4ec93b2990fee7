"""What a mission folder says happened, recounted from what the vehicle produced: the soak
(`bench/bench_soak.py`) and the real-time fault tests use it.

- the DVL pings the gateway published and their soundings batches (one per ping) from
  `log.mcap`, plus any a live subscriber saw (a killed logger leaves a hole in the log);
- the retained samples those batches give, recomputed from scratch by the retention rule in
  ping order (a fresh `MappingCore`), compared with the mapping service's own set
  (`samples.npz`): a batch lost, ingested twice or out of order shifts the seqs or points;
- each step's arrival (vehicle events), driven once whether by a planner segment or a
  contingency step.
"""

from __future__ import annotations

import threading
from collections import defaultdict
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

from domain import config as mcfg
from isobath import procs
from proto import keys
from proto import messages as msg
from services.logger.core.recorder import read_log
from services.mapping.core import make_core


def read_bus_log(out: Path) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """key -> [(receive wall time ns, decoded message)] from the mission's MCAP files."""
    by_key: dict[str, list[tuple[int, dict[str, Any]]]] = defaultdict(list)
    for key, payload, log_ns, _ in read_log(out):
        by_key[key].append((log_ns, msgpack.unpackb(payload, raw=False)))
    return by_key


def logged_pings(out: Path, vehicle: str) -> tuple[dict[int, msg.Soundings], set[int]]:
    """From the mission's log: ping -> its soundings batch (each ping once), and the pings
    of the DVL messages the gateway published (what the vehicle delivered)."""
    got: dict[int, msg.Soundings] = {}
    dvl: set[int] = set()
    for key, payload, _, _ in read_log(out):
        if key == keys.soundings(vehicle):
            s = msg.Soundings.decode(payload)
            if s.ping >= 0:
                got.setdefault(s.ping, s)
        elif key == keys.dvl(vehicle):
            dvl.add(int(msgpack.unpackb(payload)["ping"]))
    return got, dvl


def check_soundings(out: Path, cfg: mcfg.MissionConfig, batches: dict[int, msg.Soundings],
                    dvl: set[int], sim_pings: int) -> dict[str, Any]:
    """Every DVL ping the gateway published (`dvl`) has its soundings batch, and they are
    the vehicle's pings from the first on, none skipped; the mapping service's retained
    samples equal the retention rule over those batches. `sim_pings`: the vehicle's own
    count, for the figures (it also counts the pings made after the gateway stopped).
    Returns the figures; raises AssertionError naming what is missing or different."""
    assert dvl, "no DVL ping on the bus"
    assert sorted(dvl) == list(range(len(dvl))), \
        f"DVL pings skipped: {sorted(set(range(max(dvl))) - dvl)[:10]}"
    missing = sorted(dvl - set(batches))
    assert not missing, f"{len(missing)} of {len(dvl)} pings without a batch: {missing[:10]}"
    pings = sorted(p for p in batches if p in dvl)
    got = np.load(out / "samples.npz")
    n = len(got["seqs"])
    core = make_core(cfg)
    seqs, pts, deps = [], [], []
    for p in pings:
        if len(seqs) >= n:
            break
        b = batches[p]
        for s in core.ingest(b.t, b.points, b.depths):
            seqs.append(s.seq)
            pts.append((s.north, s.east))
            deps.append(s.depth)
    assert n > 0 and len(seqs) >= n, f"the batches retain {len(seqs)} samples, mapping {n}"
    np.testing.assert_array_equal(got["seqs"], np.arange(1, n + 1))
    np.testing.assert_array_equal(np.asarray(seqs[:n]), got["seqs"])
    np.testing.assert_array_equal(np.asarray(pts[:n]), got["points"])
    np.testing.assert_array_equal(np.asarray(deps[:n]), got["depths"])
    return {"sim_pings": sim_pings, "pings": len(dvl), "batches": len(pings), "samples": n,
            "soundings": int(sum(len(batches[p].depths) for p in pings))}


def arrivals_by_step(events: list[dict[str, Any]]) -> dict[int, list[tuple]]:
    """step -> its distinct `segment_reached` reports (seq, t, north, east): a restarted
    gateway hands on again what its predecessor published, byte for byte (a duplicate
    report, not a second drive)."""
    by_step: dict[int, list[tuple]] = defaultdict(list)
    for m in events:
        if m["kind"] == "segment_reached" and m.get("step") is not None:
            a = (m.get("seq"), m["t"], m.get("north"), m.get("east"))
            if a not in by_step[m["step"]]:
                by_step[m["step"]].append(a)
    return by_step


def check_steps(events: list[dict[str, Any]], steps: int) -> dict[str, Any]:
    """Every step reached exactly once (by the planner's segment or a contingency step), and
    no planner seq reached twice."""
    by_step = arrivals_by_step(events)
    twice = {k: v for k, v in by_step.items() if len(v) > 1}
    assert not twice, f"steps driven twice: {twice}"
    assert sorted(by_step) == list(range(steps)), \
        f"steps never reached: {sorted(set(range(steps)) - set(by_step))[:10]}"
    seqs = [v[0][0] for v in by_step.values() if v[0][0] is not None]
    assert len(seqs) == len(set(seqs)), "a planner segment reached twice"
    return {"steps": steps, "by_planner": len(seqs), "by_contingency": steps - len(seqs)}


def router_endpoint(pid: int) -> str:
    """The endpoint a running router listens on (its --listen)."""
    args = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    return args[args.index("--listen") + 1]


class BusWatch:
    """A session of our own on the mission's bus (peer, linked to `router`): soundings
    batches by ping, vehicle events and the sim's last counters, as published."""

    def __init__(self, router: str, vehicle: str) -> None:
        self.lock = threading.Lock()
        self.batches: dict[int, msg.Soundings] = {}
        self.dvl: set[int] = set()
        self.events: list[dict] = []
        self.sim: dict[str, int] = {}
        self.session = zenoh.open(procs.client_config(router))
        self.subs = [self.session.declare_subscriber(k, cb) for k, cb in (
            (keys.soundings(vehicle), self._sound), (keys.vehicle_event(vehicle), self._event),
            (keys.heartbeat("sim", vehicle), self._sim), (keys.dvl(vehicle), self._dvl))]

    def _sound(self, s: zenoh.Sample) -> None:
        b = msg.Soundings.decode(s.payload.to_bytes())
        with self.lock:
            if b.ping >= 0:
                self.batches.setdefault(b.ping, b)

    def _dvl(self, s: zenoh.Sample) -> None:
        p = int(msgpack.unpackb(s.payload.to_bytes())["ping"])
        with self.lock:
            self.dvl.add(p)

    def _event(self, s: zenoh.Sample) -> None:
        with self.lock:
            self.events.append(msgpack.unpackb(s.payload.to_bytes(), raw=False))

    def _sim(self, s: zenoh.Sample) -> None:
        self.sim = dict(msg.Heartbeat.decode(s.payload.to_bytes()).counters or {})

    def steps_reached(self) -> int:
        with self.lock:
            return len(arrivals_by_step(self.events))

    def close(self) -> None:
        """Idempotent: an open session would keep the interpreter from exiting."""
        subs, self.subs = self.subs, []
        for s in subs:
            s.undeclare()
        if subs:
            self.session.close()
