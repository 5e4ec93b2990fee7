"""Time that can jump (issue #16 item 1, docs/design.md §4.1), with real processes on
127.0.0.1: the sim's vehicle clock jumps forward 1 h and back 10 min mid-mission, and, in
another mission, a plain zenoh client publishes one nav and one DVL ping stamped an hour
ahead of the vehicle's clock. Each mission must complete like the session's fault-free run
(conftest.clean_run: the same args and seed), its retained samples and reward within 5 %,
with the events counted in summary.json and logged."""

from __future__ import annotations

import json
import queue
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from isobath import procs
from proto import keys
from proto import messages as msg
from services.logger.core.recorder import read_log
from tests.integration.conftest import mission_popen

pytestmark = pytest.mark.integration
V = keys.DEFAULT_VEHICLE


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def finish(p, timeout: float = 420.0) -> str:
    try:
        _, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
    return err


def assert_like_clean(out: Path, clean_out: Path, err: str, rc: int) -> dict:
    s, c = summary(out), summary(clean_out)
    assert rc == 0, err[-4000:]
    assert s["degraded"] == [], s["degraded"]
    assert s["samples"] == pytest.approx(c["samples"], rel=0.05)
    assert s["final_reward"] == pytest.approx(c["final_reward"], rel=0.05)
    return s


def bus_times(out: Path, key: str) -> np.ndarray:
    return np.array([msgpack.unpackb(p)["t"] for k, p, _, _ in read_log(out) if k == key])


def test_vehicle_clock_jumps_forward_an_hour_and_back_ten_minutes(tmp_path, clean_run):
    out = tmp_path / "jump"
    p = mission_popen(out, "--sim-arg=--clock-jump=40:3600", "--sim-arg=--clock-jump=100:-600")
    err = finish(p)
    s = assert_like_clean(out, clean_run.out, err, p.returncode)
    moved = [e for e in s["clock_events"] if e.startswith("gateway: vehicle clock moved")]
    assert [m.split()[4] for m in moved] == ["+3600.000", "-600.000"], s["clock_events"]
    log = (out / "logs" / "gateway.log").read_text()
    assert log.count("clock.vehicle_resyncs #") == 2
    # the bus never saw the jump: nav times run on in 0.1 s steps, as in the clean run
    t = bus_times(out, keys.nav(V))
    assert np.diff(t).max() < 1.0 and np.diff(t).min() > 0.0
    assert t[-1] == pytest.approx(bus_times(clean_run.out, keys.nav(V))[-1], abs=1.0)
    # the vehicle's own clock did jump: mission time = vehicle time - 3000 s at the end
    assert "offset -3000.000 s" in moved[-1]


def router_of(out: Path, deadline_s: float = 300.0) -> str:
    """The mission's router endpoint, from its pid's command line (`--listen ENDPOINT`)."""
    deadline = time.monotonic() + deadline_s
    while not (out / "pids.json").exists():
        assert time.monotonic() < deadline, "the mission's services never came up"
        time.sleep(0.2)
    pid = json.loads((out / "pids.json").read_text())["router"]
    argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    return argv[argv.index(b"--listen") + 1].decode()


def test_one_nav_and_one_ping_an_hour_ahead_from_an_outside_client(tmp_path, clean_run):
    out = tmp_path / "inject"
    p = mission_popen(out)
    try:
        with zenoh.open(procs.client_config(router_of(out))) as session:
            got: queue.Queue = queue.Queue()
            subs = [session.declare_subscriber(k, lambda s: got.put(
                (str(s.key_expr), s.payload.to_bytes()))) for k in (keys.nav(V), keys.dvl(V))]
            last: dict[str, bytes] = {}
            deadline = time.monotonic() + 300
            while not (keys.dvl(V) in last and keys.nav(V) in last
                       and msg.Nav.decode(last[keys.nav(V)]).t > 30.0):
                assert time.monotonic() < deadline and p.poll() is None, "no nav past t=30"
                try:
                    k, payload = got.get(timeout=1.0)
                except queue.Empty:
                    continue
                last[k] = payload
            n, d = msg.Nav.decode(last[keys.nav(V)]), msg.Dvl.decode(last[keys.dvl(V)])
            n.t, d.t, d.ping = n.t + 3600.0, d.t + 3600.0, d.ping + 1   # the next ping's seq
            session.put(keys.nav(V), n.encode())
            session.put(keys.dvl(V), d.encode())
            for sub in subs:
                sub.undeclare()
        err = finish(p)
    finally:
        if p.poll() is None:
            p.kill()
    s = assert_like_clean(out, clean_run.out, err, p.returncode)
    dropped = [e for e in s["clock_events"] if e.startswith("navigation: dropped")]
    assert sorted(e.split()[2] for e in dropped) == ["dvl", "nav"], s["clock_events"]
    assert all("an outlier" in e for e in dropped)
    log = (out / "logs" / "navigation.log").read_text()
    assert "clock.nav_outliers #1" in log and "clock.dvl_outliers #1" in log
    # the outliers reached the log (the logger records everything) but no soundings batch
    # carries their time
    assert bus_times(out, keys.soundings(V)).max() < n.t - 1000.0
