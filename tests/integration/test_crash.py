"""Crash-proof mapping: kill -9 the mapping service mid-mission; the mission's supervisor
restarts it, it reloads its journal and catches up from navigation's history; the final
retained set and sequence numbers equal those of the same mission without the crash."""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np

from .conftest import MISSION_WALL_S, mission_popen


def wait_for(pred, timeout, what):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)   # polling a file the mission writes, not a readiness sleep


def test_kill_mapping_mid_mission_loses_nothing(tmp_path, clean_run):
    # the same mission without the crash: the session's shared run (conftest.CLEAN_ARGS)
    clean, crash = clean_run.out, tmp_path / "crash"
    p = mission_popen(crash)
    journal = crash / "mapping.journal"
    pids = crash / "pids.json"
    # mid-stream: once the journal holds a few batches with samples
    wait_for(lambda: journal.exists() and journal.stat().st_size > 20_000 and pids.exists(),
             MISSION_WALL_S, "mapping to have ingested data")
    os.kill(json.loads(pids.read_text())["mapping"], signal.SIGKILL)
    _, err = p.communicate(timeout=MISSION_WALL_S + 100)
    assert p.returncode == 0, err[-3000:]
    assert "mapping died" in err

    a, b = np.load(clean / "samples.npz"), np.load(crash / "samples.npz")
    assert len(a["seqs"]) > 20
    np.testing.assert_array_equal(a["seqs"], b["seqs"])
    np.testing.assert_array_equal(a["points"], b["points"])
    np.testing.assert_array_equal(a["depths"], b["depths"])
    sa = json.loads((clean / "summary.json").read_text())
    sb = json.loads((crash / "summary.json").read_text())
    assert sb["restarts"] == {"mapping": 1}
    assert sa["samples"] == sb["samples"]
    assert sa["soundings"] == sb["soundings"]
    assert sa["cumulative_reward"] == sb["cumulative_reward"]
