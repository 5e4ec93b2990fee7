"""`isobath experiment --cluster`: a real `dask scheduler` and two `dask worker` processes on
127.0.0.1 (the project's environment), the same experiment on them and on the local pool,
and a worker killed (-9) while it holds a run (docs/design.md §3.5)."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import distributed  # the dev extra installs it (make setup): no skip when it is missing
import pytest

REPO = Path(__file__).resolve().parents[2]
DASK = str(Path(sys.executable).with_name("dask"))
#: 2 planners × 2 seeds × 10 steps: four short runs
EXPERIMENT = ["experiment", "--planners", "lawnmower,mcts-tr", "--seeds", "2", "--steps", "10"]
TIMING = {"plan_time_median_s", "plan_time_p95_s"}      # wall-clock figures: never equal


class Cluster:
    def __init__(self, tmp: Path) -> None:
        self.tmp, self.procs, self.logs = tmp, {}, {}
        sf = tmp / "scheduler.json"
        self._start("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", "0",
                                  "--no-dashboard", "--scheduler-file", str(sf)])
        deadline = time.monotonic() + 60
        while not (sf.exists() and sf.read_text().strip()):
            assert time.monotonic() < deadline, self.log("scheduler")
            time.sleep(0.1)
        self.address = json.loads(sf.read_text())["address"]
        assert self.address.startswith("tcp://127.0.0.1:")
        for w in ("w1", "w2"):
            self._start(w, ["worker", self.address, "--name", w, "--host", "127.0.0.1",
                            "--nthreads", "1", "--nworkers", "1", "--no-nanny",
                            "--no-dashboard", "--local-directory", str(tmp / w)])
        self.client = distributed.Client(self.address, timeout=30)
        self.client.wait_for_workers(2, timeout=120)

    def _start(self, name: str, args: list[str]) -> None:
        self.logs[name] = open(self.tmp / f"{name}.log", "w")
        self.procs[name] = subprocess.Popen([DASK, *args], stdout=self.logs[name],
                                            stderr=subprocess.STDOUT, start_new_session=True)

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()[-3000:]

    def worker(self, name: str) -> str:
        return next(a for a, w in self.client.scheduler_info()["workers"].items()
                    if w["name"] == name)

    def close(self) -> None:
        self.client.close()
        for p in reversed(self.procs.values()):     # the workers, then the scheduler
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in self.logs.values():
            f.close()


@pytest.fixture(scope="module", autouse=True)
def warm():
    """The numba kernels compiled once before any pool process or worker starts (as make
    setup does): processes compiling the same kernel at once can race on its cache file."""
    subprocess.run([sys.executable, "-c", "from services.planner.core.planners import warm_up; "
                    "warm_up(); from domain.objective import warm_up; warm_up()"],
                   cwd=REPO, check=True, timeout=900)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    c = Cluster(tmp_path_factory.mktemp("dask"))
    yield c
    c.close()


@pytest.fixture(scope="module")
def local_rows(tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    r = isobath(*EXPERIMENT, "--jobs", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    return rows(out)


def isobath(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "isobath", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=900, **kw)


def rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def assert_same_rows(got: list[dict[str, str]], want: list[dict[str, str]]) -> None:
    """Same runs in the same order, every column equal but the timings; a float equal to
    1e-12 relative (a run's `announced_*` can differ in the last bit with what its process
    allocated before it, on the local pool as on a worker)."""
    assert [(r["planner"], r["seed"]) for r in got] == [
        ("lawnmower", "0"), ("lawnmower", "1"), ("mcts-tr", "0"), ("mcts-tr", "1")]
    assert [(r["planner"], r["seed"]) for r in want] == [(r["planner"], r["seed"]) for r in got]
    for g, w in zip(got, want, strict=True):
        assert g.keys() == w.keys()
        for k in g.keys() - TIMING:
            try:
                a, b = float(g[k]), float(w[k])
            except ValueError:       # text, booleans and empty cells: exactly equal
                assert g[k] == w[k], (g["planner"], g["seed"], k)
                continue
            assert math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12), (g["planner"], k, a, b)


def test_cluster_gives_the_local_pools_rows(cluster, local_rows, tmp_path):
    r = isobath(*EXPERIMENT, "--cluster", cluster.address, "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr + cluster.log("w1") + cluster.log("w2")
    assert f"cluster {cluster.address}: 2 worker(s), 2 thread(s)" in r.stderr
    progress = [ln for ln in r.stderr.splitlines() if ln.startswith("[")]
    assert [ln.split("]")[0] for ln in progress] == ["[1/4", "[2/4", "[3/4", "[4/4"]
    assert all("final reward" in ln and "within 10 m" in ln for ln in progress)
    assert "0 run(s) retried on the cluster" in r.stderr
    assert_same_rows(rows(tmp_path), local_rows)
    s = json.loads((tmp_path / "runs" / "lawnmower-0.json").read_text())
    assert s["terrain"] == str(REPO / "configs" / "claytor_terrain.npz")   # the client's file


def test_a_run_that_raises_is_retried_then_reported(cluster, tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")     # loads on the worker only: every attempt raises
    r = isobath(*EXPERIMENT, "--planners", "lawnmower", "--seeds", "1", "--terrain", str(bad),
                "--cluster", cluster.address, "--retries", "1", "--out", str(tmp_path / "o"))
    assert r.returncode == 1, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("error: run lawnmower-0 failed on the cluster after 2 attempt(s)")
    assert "Traceback" not in r.stderr


def test_killed_worker_runs_are_retried_elsewhere(cluster, local_rows, tmp_path):
    """kill -9 of w1 while it runs a task: the scheduler reschedules what w1 held (running or
    waiting in its queue) on w2, the experiment completes with the local pool's rows and
    names exactly those runs as retried."""
    victim = cluster.worker("w1")
    p = subprocess.Popen([sys.executable, "-m", "isobath", *EXPERIMENT, "--cluster",
                          cluster.address, "--out", str(tmp_path)], cwd=REPO,
                         stderr=subprocess.PIPE, text=True)
    deadline, held = time.monotonic() + 300, []
    while not held:
        assert time.monotonic() < deadline and p.poll() is None, "w1 never held a run"
        held = cluster.client.processing(workers=[victim]).get(victim, [])
        time.sleep(0.05)
    time.sleep(0.5)      # the client submits run by run: let the scheduler place them all
    held = cluster.client.processing(workers=[victim])[victim]       # a run takes seconds
    os.kill(cluster.procs["w1"].pid, signal.SIGKILL)
    _, err = p.communicate(timeout=900)
    assert p.returncode == 0, err + cluster.log("w2")
    names = sorted(str(k).removeprefix("isobath-").rsplit("-", 1)[0] for k in held)
    assert f"{len(names)} run(s) retried on the cluster: " in err, err
    said = err.split("retried on the cluster: ")[1].splitlines()[0].split(", ")
    assert sorted(said) == names, err
    again = [ln for ln in err.splitlines() if ln.endswith("retried: 2 attempts")]
    assert sorted(f"{ln.split()[2]}-{ln.split()[4].rstrip(':')}" for ln in again) == names
    assert_same_rows(rows(tmp_path), local_rows)
