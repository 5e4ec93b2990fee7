"""Starting and stopping isobath's processes (used by `isobath mission` and the tests).

Each service is its own OS process (`python -m services.<name>`), in its own session so a
signal reaches only it; readiness is its liveliness token, never a sleep.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import zenoh

from proto import keys

REPO = Path(__file__).resolve().parent.parent
#: the planner's state journal (services/planner/node.py reads it)
PLANNER_STATE_ENV = "ISOBATH_PLANNER_STATE"
READY_S = 60.0  # start_stack: a service's liveliness token must be up within this (wall)
# a SIGTERMed service must have exited within this (wall), else SIGKILL (a clean stop takes
# well under a second at rest, 5+ s on a machine loaded ~10x its cores)
STOP_S = 20.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def client_config(router: str | list[str], zenoh_config: str | None = None) -> zenoh.Config:
    """A peer session linked to the router (one endpoint or several), multicast scouting
    off; `zenoh_config` is a zenoh JSON5 file applied first."""
    conf = zenoh.Config.from_file(zenoh_config) if zenoh_config else zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints",
                      json.dumps([router] if isinstance(router, str) else list(router)))
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    log_file: IO[bytes]
    module: str = ""
    args: list[str] = field(default_factory=list)
    restarts: int = 0
    env: dict[str, str] = field(default_factory=dict)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def tail(self, n: int = 40) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


@dataclass
class ProcessSet:
    """A set of started processes with their logs in `log_dir`."""

    log_dir: Path
    procs: dict[str, Proc] = field(default_factory=dict)
    env: dict[str, str] = field(default_factory=dict)   # added to every process's environment

    def start(self, name: str, module: str, args: list[str],
              env: dict[str, str] | None = None) -> Proc:
        """Start `python -m module args`; `env` is added to this process's environment
        (and kept for a restart)."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        path = self.log_dir / f"{name}.log"
        f = open(path, "ab")
        penv = dict(env or {})
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1",
                    "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                    **self.env, **penv}
        p = subprocess.Popen([sys.executable, "-m", module, *args], stdout=f,
                             stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             start_new_session=True, env=full_env, cwd=str(REPO))
        old = self.procs.get(name)
        self.procs[name] = proc = Proc(name, p, path, f, module, list(args),
                                       restarts=0 if old is None else old.restarts + 1, env=penv)
        return proc

    def restart(self, name: str) -> Proc:
        """Start a (dead) process again with the same module and arguments."""
        old = self.procs[name]
        old.log_file.close()
        return self.start(name, old.module, old.args, old.env)

    def pids(self) -> dict[str, int]:
        return {n: p.popen.pid for n, p in self.procs.items()}

    def dead(self) -> list[Proc]:
        return [p for p in self.procs.values() if not p.alive()]

    def stop(self, name: str, timeout: float = STOP_S) -> tuple[int | None, float]:
        """SIGTERM one process; returns (exit code, seconds it took). SIGKILL on timeout."""
        proc = self.procs[name]
        t0 = time.monotonic()
        if proc.alive():
            with contextlib.suppress(ProcessLookupError):
                proc.popen.send_signal(signal.SIGTERM)
        try:
            code: int | None = proc.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.popen.kill()
            proc.popen.wait()
            code = None
        proc.log_file.close()
        return code, time.monotonic() - t0

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        self.procs[name].popen.send_signal(sig)

    def stop_all(self, order: list[str], timeout: float = STOP_S
                 ) -> dict[str, tuple[int | None, float]]:
        """Stop the started ones of `order`, in that order."""
        return {n: self.stop(n, timeout) for n in order if n in self.procs}


class Liveliness:
    """Tracks `auv/V/health/*` tokens through a session."""

    def __init__(self, session: zenoh.Session, vehicle: str) -> None:
        self._alive: set[str] = set()
        self._cv = threading.Condition()
        self._sub = session.liveliness().declare_subscriber(
            keys.health_all(vehicle), self._cb, history=True)

    def _cb(self, sample: zenoh.Sample) -> None:
        name = keys.service_of_health_key(str(sample.key_expr))
        with self._cv:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(name)
            else:
                self._alive.discard(name)
            self._cv.notify_all()

    def alive(self, name: str) -> bool:
        with self._cv:
            return name in self._alive

    def wait(self, names: list[str] | str, timeout: float = 30.0,
             procs: ProcessSet | None = None, gone: bool = False) -> None:
        """Wait until every name's token is up (or, with gone=True, down)."""
        want = [names] if isinstance(names, str) else list(names)
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                pending = [n for n in want if (n in self._alive) == gone]
                if not pending:
                    return
                if procs is not None:
                    dead = [p for p in procs.dead() if p.name in pending]
                    if dead:
                        raise RuntimeError(f"{dead[0].name} exited with code "
                                           f"{dead[0].popen.returncode} before it was ready:\n"
                                           f"{dead[0].tail()}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"liveliness of {pending} not "
                                       f"{'gone' if gone else 'up'} after {timeout:.0f} s")
                self._cv.wait(min(left, 0.2))

    def undeclare(self) -> None:
        self._sub.undeclare()


def service_args(config: Path, router: str, extra: list[str] | None = None) -> list[str]:
    return ["--config", str(config), "--connect", router, *(extra or [])]


def start_stack(ps: ProcessSet, config: Path, *, router_port: int, sim_port: int,
                out_dir: Path, live: Liveliness, sim_args: list[str] | None = None,
                vehicle_link: str | None = None, mavlink: str | None = None) -> None:
    """Start router, logger, mapping, navigation, sim, gateway and planner in that order,
    each waited for (READY_S). The sim listens on 127.0.0.1:`sim_port` (with `sim_args`
    added to its command line); the gateway connects to `vehicle_link` (HOST:PORT), by
    default the sim; the planner's state journal lives in `out_dir` (a restart resumes).
    `mavlink`: the sim is the MAVLink vehicle (`python -m sim.mavlink`) sending to that
    MAVSDK URL (the gateway's [vehicle] mavlink endpoint)."""
    router = f"tcp/127.0.0.1:{router_port}"
    ps.start("router", "common.router", ["--config", str(config), "--listen", router])
    live.wait("router", READY_S, ps)
    order: list[tuple[str, str, list[str], dict[str, str]]] = [
        ("logger", "services.logger", ["--out", str(out_dir)], {}),
        ("mapping", "services.mapping", [], {}),
        ("navigation", "services.navigation", [], {}),
        ("sim", "sim.mavlink", ["--mavlink", mavlink, *(sim_args or [])], {}) if mavlink else
        ("sim", "sim", ["--listen-tcp", f"127.0.0.1:{sim_port}", *(sim_args or [])], {}),
        ("gateway", "services.gateway", ["--vehicle", vehicle_link or f"127.0.0.1:{sim_port}"],
         {}),
        ("planner", "services.planner", [], {PLANNER_STATE_ENV: str(out_dir / "planner.state")}),
    ]
    for name, module, extra, env in order:
        ps.start(name, module, service_args(config, router, extra), env)
        live.wait(name, READY_S, ps)


def stop_order() -> list[str]:
    """Producers first, the logger and the router last (so everything is recorded)."""
    return ["planner", "gateway", "sim", "navigation", "mapping", "logger", "router"]
