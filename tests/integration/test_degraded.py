"""Loud failure (issue #16 item 2, docs/design.md §6), real processes on 127.0.0.1: a
mission whose DVL is switched off for good mid-mission ends with a non-zero exit and the
reason on one line, summary.json and report.md (also rebuilt from the log) say why; the same
mission's services started one by one, with `isobath follow` beside them, the follower
prints the degraded state and the compose healthcheck says it; and a navigation service fed
a moving vehicle without soundings turns its heartbeat, its health file and the container
healthcheck (`python -m common.health`, the command docker-compose.yml runs) degraded,
with a vehicle event."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from isobath import procs
from proto import keys
from proto import messages as msg
from services.navigation.core.stream import NO_SOUNDINGS_S
from tests.integration.conftest import REPO, get_until, mission_popen
from tests.integration.test_clock_jump import finish

pytestmark = pytest.mark.integration
V = keys.DEFAULT_VEHICLE


def test_a_mission_whose_dvl_goes_off_for_good_fails_loudly(tmp_path):
    out = tmp_path / "dvl-off"
    p = mission_popen(out, "--sim-arg=--dvl-fault-at=60:off")
    err = finish(p)
    assert p.returncode == 1, err[-3000:]
    last = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert last and last[-1].startswith("error: the mission's map or plan was degraded: "
                                        "navigation: no DVL soundings for "), err[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert len(s["degraded"]) == 1 and "while the vehicle moves" in s["degraded"][0]
    assert s["steps"] == 8 and s["final_reward"] is not None     # it still completed
    report = (out / "report.md").read_text()
    assert "**degraded**: navigation: no DVL soundings for" in report
    # `isobath report` rebuilds the same from the log alone
    rebuilt = tmp_path / "rebuilt"
    r = subprocess.run([sys.executable, "-m", "isobath", "report", str(out), "--out",
                        str(rebuilt)], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((rebuilt / "summary.json").read_text())["degraded"] == s["degraded"]


def test_follow_and_the_healthcheck_see_a_dvl_off_mission_degraded(stack_factory, tmp_path):
    st = stack_factory({"mission": {"steps": 8}, "planner": {"kind": "lawnmower"}})
    health_file = tmp_path / "navigation.health"
    port = procs.free_port()
    for name, module, extra, env in (
            ("logger", None, ["--out", str(tmp_path)], None), ("mapping", None, [], None),
            ("navigation", None, [], {"ISOBATH_HEALTH_FILE": str(health_file)}),
            ("sim", "sim", ["--listen-tcp", f"127.0.0.1:{port}", "--dvl-fault-at=40:off"],
             None),
            ("gateway", None, ["--vehicle", f"127.0.0.1:{port}"], None),
            ("follow", "isobath", ["follow", "--config", str(st.cfg_path), "--interval", "2"],
             None),
            ("planner", None, [], None)):
        args = extra if name == "follow" else procs.service_args(st.cfg_path, st.router, extra)
        if name == "follow":
            args = [*args, "--connect", st.router]
        st.ps.start(name, module or f"services.{name}", args, env)
        if name != "follow":
            st.live.wait(name, 120, st.ps)
    check = [sys.executable, "-m", "common.health", "--file", str(health_file)]
    follow, seen = st.ps.procs["follow"], None
    deadline = time.monotonic() + 400
    while follow.alive() and time.monotonic() < deadline:
        r = subprocess.run(check, capture_output=True, text=True, cwd=REPO, timeout=30)
        if r.returncode == 1 and r.stdout.startswith("degraded: "):
            seen = r.stdout
        time.sleep(1.0)
    assert not follow.alive() and follow.popen.returncode == 0, follow.tail()
    assert seen and seen.startswith("degraded: navigation: no DVL soundings for "), seen
    text = follow.log_path.read_text()
    assert "mission complete: 8 steps" in text, text[-3000:]
    assert "\ndegraded: navigation: no DVL soundings for" in text, text[-3000:]


def test_navigation_degraded_on_heartbeat_health_file_and_healthcheck(stack_factory, tmp_path):
    st = stack_factory()
    health_file = tmp_path / "navigation.health"
    st.ps.start("navigation", "services.navigation",
                ["--config", str(st.cfg_path), "--connect", st.router],
                env={"ISOBATH_HEALTH_FILE": str(health_file)})
    st.live.wait("navigation", 60, st.ps)
    events, beats = st.subscribe(keys.vehicle_event(V)), st.subscribe(
        keys.heartbeat("navigation", V))
    check = [sys.executable, "-m", "common.health", "--file", str(health_file)]
    deadline = time.monotonic() + 30
    while not health_file.exists():
        assert time.monotonic() < deadline
        time.sleep(0.2)
    ok = subprocess.run(check, capture_output=True, text=True, cwd=REPO, timeout=30)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    # a vehicle moving at 1.5 m/s for NO_SOUNDINGS_S + 5 s of vehicle time, no DVL at all
    for k in range(int((NO_SOUNDINGS_S + 5.0) * 10)):
        st.session.put(keys.nav(V), msg.Nav(t=100.0 + 0.1 * k, north=0.15 * k, east=0.0,
                                            depth=2.0, heading=0.0, pitch=0.0, roll=0.0,
                                            speed=1.5).encode())
        time.sleep(0.002)
    e = get_until(events, lambda k, p: (x := msg.VehicleEvent.decode(p)).kind == "degraded"
                  and x, timeout=30)
    assert e.detail.startswith("navigation: no DVL soundings for ")
    get_until(beats, lambda k, p: (msg.Heartbeat.decode(p).counters or {}).get("degraded")
              == 1, timeout=30)
    deadline = time.monotonic() + 30
    while True:
        bad = subprocess.run(check, capture_output=True, text=True, cwd=REPO, timeout=30)
        if bad.returncode == 1 or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert bad.returncode == 1, bad.stdout
    assert bad.stdout.startswith("degraded: navigation: no DVL soundings for "), bad.stdout
    code, _ = st.stop("navigation")
    assert code == 0


def test_an_injected_far_ping_does_not_blind_navigation(stack_factory):
    """The outside client's far-ahead ping seq (a billion pings ahead) is dropped when the
    next real ping comes; the real pings go on as soundings batches."""
    st = stack_factory()
    st.start("navigation")
    q = st.subscribe(keys.soundings(V))

    def put(t: float, ping: int) -> None:
        st.session.put(keys.nav(V), msg.Nav(t=t, north=t, east=0.0, depth=2.0, heading=0.0,
                                            pitch=0.0, roll=0.0, speed=1.0).encode())
        st.session.put(keys.dvl(V), msg.Dvl(
            t=t, ping=ping, ranges=np.array([20.0, 20.5, 21.0, 20.2]) + 0.1 * (ping % 5),
            valid=np.ones(4, np.uint8), janus_deg=30.0,
            azimuths_deg=(45.0, 135.0, 225.0, 315.0)).encode())
    for k in range(20):
        put(1.0 + 0.1 * k, k)
        time.sleep(0.01)
    st.session.put(keys.dvl(V), msg.Dvl(t=2.95, ping=10**9, ranges=np.full(4, 20.0),
                                        valid=np.ones(4, np.uint8), janus_deg=30.0,
                                        azimuths_deg=(45.0, 135.0, 225.0, 315.0)).encode())
    for k in range(20, 40):
        put(1.0 + 0.1 * k, k)
        time.sleep(0.01)
    seen: set[int] = set()
    try:
        get_until(q, lambda k, p: seen.add(msg.Soundings.decode(p).ping) or 39 in seen,
                  timeout=30)
    except TimeoutError:
        pass
    assert 10**9 not in seen and set(range(20, 40)) <= seen, sorted(seen)
    code, _ = st.stop("navigation")
    assert code == 0
