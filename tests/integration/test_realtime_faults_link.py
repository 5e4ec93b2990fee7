"""The vehicle-link faults of the fault matrix on a real-time clock (`--clock x10`), checked
as test_realtime_faults checks the process faults (every ping batched, mapping's samples
equal the retention rule over the batches, never without a segment past the hold
timeout, each step driven once), and as test_faults checks the link itself: the relay
between gateway and sim stops carrying anything for PAUSE_S (past the 3 s link timeout) or
resets both sockets, half-way along step LINK_STEP; the sim's own `--link-drop` resets the
link and refuses connections for DROP_S. PAUSE_S and DROP_S are 4 and 2 wall seconds: 40 and
20 s of vehicle time, so the vehicle, which finishes its segment and then holds while the
gateway is silent, holds less than the 60 s hold timeout."""

from __future__ import annotations

import pytest

from isobath import procs

from .test_faults import LINK_STEP, LinkProxy, check_link_fault
from .test_realtime_faults import check_realtime, run_mission

# the long acceptance cases: `make test-long` (CI runs it after `make test`)
pytestmark = [pytest.mark.integration, pytest.mark.long]

PAUSE_S = 4.0
DROP_S = 2.0
HALF_STEP_T = 30.0 / 1.6 / 2     # half a segment's driving time (vehicle s): 30 m at 1.6 m/s
DROP_T = 50.0       # vehicle time of the drop: step 2 or 3 (x10: the first segment at ~6 s)
JUMP_T = 50.0       # the clock jumps: +1 h at this vehicle time, -10 min 40 s later


@pytest.mark.parametrize("how", ["pause", "reset", "drop"])
def test_link_fault_on_a_realtime_clock(tmp_path, how):
    out = tmp_path / f"link-{how}"
    proxy = None
    if how == "drop":
        extra = [f"--sim-arg=--link-drop={DROP_T}:{DROP_S}"]
    else:
        sim_port = procs.free_port()
        # the trigger: half-way along step LINK_STEP, i.e. after planner segment LINK_STEP
        proxy = LinkProxy(sim_port, how, None, PAUSE_S, after_seq=LINK_STEP,
                          lead_t=HALF_STEP_T)
        extra = ["--sim-port", str(sim_port), "--vehicle-link", f"127.0.0.1:{proxy.port}"]
    try:
        p, err, watch = run_mission(out, extra, None)
    finally:
        if proxy is not None:
            proxy.close()
    assert p.returncode == 0, err[-5000:]
    r = check_realtime(out, err, watch)
    assert "died" not in err and r["summary"]["restarts"] == {}, err[-3000:]
    at_t = proxy.at_t if proxy is not None else DROP_T
    parts = check_link_fault(r["log"], how, proxy, at_t, PAUSE_S)
    print(f"\nlink-{how} at x10: " + "; ".join(parts) +
          f"; {r['sound']['pings']} pings, all batched, {r['sound']['samples']} samples = the "
          f"retention rule's; longest without a segment {r['hold']['idle_vehicle_s']:.1f} s "
          f"vehicle, 0 loiter")


def test_clock_jump_on_a_realtime_clock(tmp_path):
    """The sim's vehicle clock jumps +1 h, then -10 min (`--clock-jump`, the gateway keeps
    the bus on mission time): checked as every real-time case."""
    out = tmp_path / "clock-jump"
    p, err, watch = run_mission(out, [f"--sim-arg=--clock-jump={JUMP_T}:3600",
                                      f"--sim-arg=--clock-jump={JUMP_T + 40}:-600"], None)
    assert p.returncode == 0, err[-5000:]
    r = check_realtime(out, err, watch)
    assert "died" not in err and r["summary"]["restarts"] == {}, err[-3000:]
    print(f"\nclock jumps at x10: {r['sound']['pings']} pings, all batched, "
          f"{r['sound']['samples']} samples = the retention rule's; longest without a segment "
          f"{r['hold']['idle_vehicle_s']:.1f} s vehicle, 0 loiter")
