"""`isobath experiment --cluster ADDRESS`: the experiment's in-process runs on a Dask.distributed
scheduler's workers (docs/design.md §3.5). The only module that imports dask; the mission code
does not. Each run is one task (`retries` re-runs one that raised; a task whose worker died
is rescheduled by the scheduler, up to `distributed.scheduler.allowed-failures` times); each
terrain goes to every worker, also those that join later, as a worker plugin, so workers need
the project installed but none of the client's files.
"""

from __future__ import annotations

import hashlib
import shutil
import sys
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from domain.config import ConfigError, MissionConfig

CONNECT_TIMEOUT_S = 10.0     # no scheduler answering: a one-line error
WORKER_WAIT_S = 120.0        # no worker joining the scheduler: a one-line error


def terrain_file(path: str | Path) -> str:
    """The name a terrain has on the workers: its content's digest (two lakes' terrain.npz
    differ; the same file sent twice is one)."""
    return f"isobath-terrain-{hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]}.npz"


def run_remote(cfg: MissionConfig, name: str) -> dict[str, Any]:
    """On a worker: the run's summary, on the terrain its plugin wrote to the worker's
    directory (the summary names the client's terrain, as the local pool's does)."""
    from distributed import get_worker

    from isobath.inprocess import run_summary
    s = run_summary(cfg, Path(get_worker().local_directory) / name)
    s["terrain"] = str(Path(cfg.sim.terrain))
    return s


def _attempts(client: Any, key: str) -> int:
    """How many times the scheduler started the task (its transition log)."""
    story = client.sync(client.scheduler.get_story, keys_or_stimuli=[key])
    return max(1, sum(1 for t in story if t[0] == key and t[2] == "processing"))


def run_jobs(address: str, configs: list[MissionConfig], names: list[str],
             retries: int) -> Iterator[tuple[int, dict[str, Any], int]]:
    """(index, summary, attempts) of each run as it finishes on the cluster at `address`.
    Raises ConfigError when no scheduler answers or no worker joins, SystemExit (one line)
    when a run failed on every attempt."""
    if retries < 0:
        raise ConfigError(f"--retries {retries}: expected 0 or more")
    try:
        from distributed import Client, as_completed
        from distributed.diagnostics.plugin import UploadFile
    except ImportError as e:
        raise ConfigError(f"--cluster needs dask.distributed ({e}): pip install "
                          "'isobath[cluster]' (make setup installs it)") from None
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT_S)
    except (OSError, ValueError, TypeError) as e:
        raise ConfigError(f"--cluster {address}: no scheduler answered ({e})") from None
    with client:
        try:
            client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except TimeoutError:
            raise ConfigError(f"--cluster {address}: no worker joined in {WORKER_WAIT_S:.0f} s "
                              f"(start some: dask worker {address} --nthreads 1)") from None
        info = client.scheduler_info()["workers"].values()
        sys.stderr.write(f"cluster {address}: {len(info)} worker(s), "
                         f"{sum(w['nthreads'] for w in info)} thread(s)\n")
        plugins = {}
        with tempfile.TemporaryDirectory() as tmp:
            for t in dict.fromkeys(c.sim.terrain for c in configs):
                copy = Path(tmp) / terrain_file(t)
                shutil.copyfile(t, copy)
                plugins[t] = copy.name
                client.register_plugin(UploadFile(str(copy), load=False), name=copy.name)
        tag = uuid.uuid4().hex[:8]
        futures = {client.submit(run_remote, c, plugins[c.sim.terrain], retries=retries,
                                 key=f"isobath-{n}-{tag}"): i
                   for i, (c, n) in enumerate(zip(configs, names, strict=True))}
        try:
            for f in as_completed(futures):
                i, n = futures[f], _attempts(client, f.key)
                if f.status != "finished":
                    why = f.exception() if f.status == "error" else f.status
                    raise SystemExit(f"error: run {names[i]} failed on the cluster after {n} "
                                     f"attempt(s): {why!r}")
                yield i, f.result(), n
        finally:
            client.cancel(list(futures))
            for name in plugins.values():
                client.unregister_worker_plugin(name)
