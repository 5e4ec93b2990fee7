"""Real processes for integration tests: a router on a free port, services started with
`python -m`, readiness by liveliness token, SIGTERM at the end with exit codes asserted."""

from __future__ import annotations

import fcntl
import json
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from domain import config as mcfg
from isobath import procs

REPO = Path(__file__).resolve().parents[2]


def loopback_listener(backlog: int = 8, timeout: float = 0.1) -> socket.socket:
    """A TCP socket listening on 127.0.0.1 on a free port (`.getsockname()[1]`), with an
    accept timeout so an accept loop can notice it is stopping."""
    ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    ls.bind(("127.0.0.1", 0))
    ls.listen(backlog)
    ls.settimeout(timeout)
    return ls


class Stack:
    def __init__(self, tmp: Path, overrides: dict | None = None) -> None:
        self.tmp = tmp
        self.cfg = mcfg.load(REPO / "configs" / "claytor.toml", overrides or {})
        self.cfg_path = tmp / "mission.toml"
        self.cfg_path.write_text(mcfg.dumps(self.cfg))
        self.vehicle = self.cfg["mission"]["vehicle"]
        self.router_port = procs.free_port()
        self.router = f"tcp/127.0.0.1:{self.router_port}"
        self.ps = procs.ProcessSet(tmp / "logs")
        self.ps.start("router", "common.router", ["--config", str(self.cfg_path), "--listen",
                                                  self.router])
        self._session_cm = zenoh.open(procs.client_config(self.router))
        self.session = self._session_cm.__enter__()
        self.live = procs.Liveliness(self.session, self.vehicle)
        self.live.wait("router", 30, self.ps)

    def start(self, name: str, module: str | None = None, extra: list[str] | None = None,
              wait: bool = True) -> procs.Proc:
        p = self.ps.start(name, module or f"services.{name}",
                          procs.service_args(self.cfg_path, self.router, extra))
        if wait:
            self.live.wait(name, 30, self.ps)
        return p

    def subscribe(self, key: str) -> queue.Queue:
        q: queue.Queue = queue.Queue()
        sub = self.session.declare_subscriber(key, lambda s: q.put(
            (str(s.key_expr), s.payload.to_bytes())))
        self._subs = getattr(self, "_subs", []) + [sub]
        return q

    def stop(self, name: str, timeout: float = procs.STOP_S) -> tuple[int | None, float]:
        return self.ps.stop(name, timeout)

    def close(self) -> dict:
        for s in getattr(self, "_subs", []):
            s.undeclare()
        self.live.undeclare()
        res = {}
        for n in procs.stop_order():
            if n in self.ps.procs and self.ps.procs[n].alive():
                res[n] = self.ps.stop(n)
        self._session_cm.__exit__(None, None, None)
        return res

    def logs(self) -> str:
        return "\n".join(f"--- {p.name} ---\n{p.tail(60)}" for p in self.ps.procs.values())


@pytest.fixture
def stack_factory(tmp_path, request):
    stacks = []

    def make(overrides: dict | None = None) -> Stack:
        s = Stack(tmp_path, overrides)
        stacks.append(s)
        return s
    yield make
    for s in stacks:
        failed = request.node.rep_call.failed if hasattr(request.node, "rep_call") else False
        if failed:
            print(s.logs())
        for p in s.ps.procs.values():
            if p.alive():
                p.popen.send_signal(signal.SIGKILL)
        try:
            s.close()
        except Exception:
            pass


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    setattr(item, "rep_" + rep.when, rep)


#: a test mission's own time limit (`isobath mission --timeout`, wall s): generous, because
#: a loaded machine stretches everything (an 8-step mission: ~1 min at rest, 4+ at 10x load);
#: the mission's progress, not this, is what the tests assert
MISSION_WALL_S = 900.0
#: the fault-free lockstep mission several modules share (`clean_run`)
CLEAN_ARGS = ["--planner", "lawnmower", "--steps", "8", "--seed", "4"]


def mission_popen(out: Path, *extra: str, args: list[str] = CLEAN_ARGS,
                  timeout_s: float = MISSION_WALL_S) -> subprocess.Popen[str]:
    """`isobath mission ARGS --out OUT EXTRA` as a process (text pipes)."""
    return subprocess.Popen([sys.executable, "-m", "isobath", "mission", *args, "--out",
                             str(out), "--timeout", str(timeout_s), *extra], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@dataclass(frozen=True)
class CleanRun:
    out: Path          # the mission folder: read it, never write into it
    wall_s: float
    stderr: str


@pytest.fixture(scope="session")
def clean_run(tmp_path_factory) -> CleanRun:
    """One fault-free `isobath mission` (CLEAN_ARGS) for the whole test run, shared read-only
    by test_mission (the folder's contents), test_replay (its log replayed), test_crash and
    test_faults (the run every fault is compared with) and test_determinism (run a of the
    lawnmower case): a mission is the suite's costliest step. Under pytest-xdist each worker
    has its own session: the first to take the lock runs the mission in the run's common
    temp folder, the others wait for it and read its result."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent
    base, done = root / "clean-run", root / "clean-run" / "done.json"
    base.mkdir(exist_ok=True)
    with open(root / "clean-run.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)       # released when the file closes
        if not done.exists():
            shutil.rmtree(base / "mission", ignore_errors=True)   # a failed earlier try
            t0 = time.monotonic()
            p = mission_popen(base / "mission")
            try:
                _, err = p.communicate(timeout=MISSION_WALL_S + 100)
            finally:
                if p.poll() is None:
                    p.kill()
            assert p.returncode == 0, err[-4000:]
            done.write_text(json.dumps({"wall_s": time.monotonic() - t0, "stderr": err}))
        d = json.loads(done.read_text())
    return CleanRun(base / "mission", d["wall_s"], d["stderr"])


def get_until(q: queue.Queue, pred, timeout: float = 15.0):
    """Pop (key, payload) until pred(key, payload) returns a truthy value; return it."""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("expected message did not arrive")
        try:
            key, payload = q.get(timeout=left)
        except queue.Empty:
            continue
        r = pred(key, payload)
        if r:
            return r
