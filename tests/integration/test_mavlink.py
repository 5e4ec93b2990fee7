"""The MAVLink link end to end (issue 14): `isobath mission --link mavlink`, every service its
own process, the vehicle a MAVSDK autopilot (`python -m sim.mavlink`: MissionRawServer takes
the gateway's uploads) over UDP on 127.0.0.1. The 30-step lockstep and x10 missions are
compared with the TCP link's on the same seed (samples and reward within 2 %); every segment
is executed once and never stale; a 10 s link loss (the vehicle's process SIGSTOPped) and a
reboot of the MAVSDK side mid-mission leave the mission complete and nothing twice on the
bus. Read from each mission's log.mcap (every bus payload as published)."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path
from typing import Any

import msgpack
import pytest
from mcap.reader import make_reader

from .conftest import mission_popen

# the long acceptance cases: `make test-long` (CI runs it after `make test`)
pytestmark = [pytest.mark.integration, pytest.mark.long]

STEPS, SEED = 30, 4
ARGS = ["--planner", "lawnmower", "--steps", str(STEPS), "--seed", str(SEED)]
V = "auv/690"
STOP_EPOCH, STOP_S = 8, 10.0      # SIGSTOP the vehicle's process after this epoch, this long
REBOOT = "--sim-arg=--mavlink-reboot=300:4"    # MAVSDK side restarted at vehicle t 300 s


def run(out: Path, *extra: str, fault=None) -> dict[str, Any]:
    p = mission_popen(out, *extra, args=ARGS, timeout_s=700)
    try:
        if fault:
            fault(out, p)
        _, err = p.communicate(timeout=800)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err[-4000:]
    return json.loads((out / "summary.json").read_text())


def bus_log(out: Path) -> dict[str, list[dict[str, Any]]]:
    log: dict[str, list[dict[str, Any]]] = {}
    for path in sorted(out.glob("log*.mcap")):
        with open(path, "rb") as f:
            for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
                log.setdefault(ch.topic, []).append(msgpack.unpackb(m.data))
    return log


def counters(log: dict, service: str) -> dict[str, int]:
    return log[f"{V}/health/{service}/heartbeat"][-1]["counters"]


def check_once(log: dict) -> dict[str, Any]:
    """Nothing on the bus twice, every segment executed once, none stale."""
    navs = [m["t"] for m in log[f"{V}/nav"]]
    pings = [m["ping"] for m in log[f"{V}/dvl"]]
    assert navs == sorted(set(navs)), "a nav published twice or out of order"
    assert pings == list(range(len(pings))), "a DVL ping twice, out of order or missing"
    segs = {m["seq"]: m for m in log[f"{V}/plan/segment"]}
    assert sorted(m["step"] for m in segs.values()) == list(range(STEPS))
    events = [m for m in log[f"{V}/vehicle/event"]]
    by_kind: dict[str, list] = {}
    for e in events:
        by_kind.setdefault(e["kind"], []).append(e)
    reached = [e["seq"] for e in by_kind["segment_reached"]]
    assert reached == sorted(segs), reached                 # each once, in order
    accepted = [e for e in by_kind["segment_accepted"]]
    assert [e["seq"] for e in accepted] == sorted(segs)     # each accepted once
    for e in accepted:                                      # never stale
        assert e["t"] <= segs[e["seq"]]["valid_until"], e
    assert not by_kind.get("segment_rejected") and not by_kind.get("contingency")
    assert len(by_kind["mission_complete"]) == 1
    sim = counters(log, "sim")
    assert sim["missions"] == sim["reached"] == STEPS, sim   # each driven once
    return {"events": by_kind, "sim": sim, "gateway": counters(log, "gateway")}


def close(a: dict, b: dict) -> None:
    """The same mission within noise: samples, reward and the guarantee's figures within
    2 %, the hypotheses held (or failed) at the same steps."""
    for k in ("samples", "final_reward", "initial_bound", "certified_bound"):
        assert a[k] == pytest.approx(b[k], rel=0.02), (k, a[k], b[k])
    assert a["hypotheses_held"] == b["hypotheses_held"]
    assert [f["step"] for f in a["hypothesis_failures"]] == [
        f["step"] for f in b["hypothesis_failures"]]


@pytest.fixture(scope="module")
def tcp(tmp_path_factory):
    base = tmp_path_factory.mktemp("mavlink")
    return base, run(base / "tcp")


def test_lockstep_mavlink_equals_tcp(tcp):
    base, ref = tcp
    got = run(base / "mavlink", "--link", "mavlink")
    close(got, ref)
    check_once(bus_log(base / "mavlink"))
    print(f"\nlockstep tcp: samples {ref['samples']} reward {ref['final_reward']:.3f}; "
          f"mavlink: samples {got['samples']} reward {got['final_reward']:.3f}")


def test_x10_mavlink_equals_tcp(tcp):
    base, _ = tcp
    ref = run(base / "tcp-x10", "--clock", "x10")
    got = run(base / "mavlink-x10", "--clock", "x10", "--link", "mavlink")
    close(got, ref)
    check_once(bus_log(base / "mavlink-x10"))
    print(f"\nx10 tcp: samples {ref['samples']} reward {ref['final_reward']:.3f}; "
          f"mavlink: samples {got['samples']} reward {got['final_reward']:.3f}")


def stop_vehicle(out: Path, mission) -> None:
    """After epoch STOP_EPOCH, SIGSTOP the vehicle's process (MAVSDK and the model) for
    STOP_S: its UDP side falls silent, then comes back."""
    pids, plog = out / "pids.json", out / "logs" / "planner.log"
    deadline = time.monotonic() + 400
    while not (pids.exists() and plog.exists()
               and f"epoch {STOP_EPOCH}:" in plog.read_text(errors="replace")):
        assert time.monotonic() < deadline and mission.poll() is None, (
            f"no epoch {STOP_EPOCH}", mission.poll())
        time.sleep(0.2)
    pid = json.loads(pids.read_text())["sim"]
    os.kill(pid, signal.SIGSTOP)
    time.sleep(STOP_S)
    os.kill(pid, signal.SIGCONT)


def test_link_loss_and_vehicle_reboot(tcp):
    base, ref = tcp
    out = base / "mavlink-faults"
    got = run(out, "--link", "mavlink", REBOOT, fault=stop_vehicle)
    close(got, ref)
    c = check_once(bus_log(out))
    kinds = [k for k in ("link_up", "link_down") for _ in c["events"].get(k, [])]
    assert kinds.count("link_down") >= 2 and kinds.count("link_up") >= 3, kinds
    assert c["gateway"]["vehicle_reboots"] == 1 and c["sim"]["boots"] == 2, c
    print(f"\nfaults: samples {got['samples']} reward {got['final_reward']:.3f}; gateway "
          f"{ {k: v for k, v in c['gateway'].items() if 'mavlink' in k or 'link' in k} }")
