"""The planner falls behind the gateway's contingency and takes over again (docs/design.md
§6), with real processes: router, logger, mapping, navigation, sim, gateway
(`--contingency-after 3`) and planner, a lockstep mission. The planner is frozen (SIGSTOP)
after step 1 was accepted for longer than the contingency wait, so the gateway drives the
last plan's next steps and supersedes whatever the planner sends for them; after SIGCONT
the planner learns which steps the contingency took (the gateway's events, or the logger's
copy of those it missed), plans from where the vehicle is, and finishes the mission itself:
every step driven once, a bound for every step. Before this fix the planner re-sent its
superseded segment every 2 s and never planned again (the mission never got a bound past
step 0)."""

from __future__ import annotations

import math
import signal
import time

import pytest

from isobath import procs
from proto import keys
from proto import messages as msg

from .test_link import Watch

STEPS = 8
AFTER_S = 3.0           # --contingency-after (wall s at a lockstep waypoint)
FROZEN_S = 8.0          # > AFTER_S: at least one contingency step while frozen


@pytest.mark.parametrize("kind", ["lawnmower", "mcts-tr"])
def test_frozen_planner_takes_over_from_the_contingency(stack_factory, tmp_path, kind):
    st = stack_factory({"mission": {"steps": STEPS}, "planner": {"kind": kind}})
    w = Watch(st)
    bounds = st.subscribe(keys.plan_bound(st.vehicle))
    sim_port = procs.free_port()
    try:
        st.start("logger", extra=["--out", str(tmp_path / "log")])
        st.start("mapping")
        st.start("navigation")
        st.start("sim", "sim", ["--listen-tcp", f"127.0.0.1:{sim_port}"])
        st.start("gateway", extra=["--vehicle", f"127.0.0.1:{sim_port}",
                                   "--contingency-after", str(AFTER_S)])
        planner = st.start("planner")
        w.until(lambda: any(e.step == 1 for e in w.kinds("segment_accepted")), 240,
                "step 1 accepted")
        planner.popen.send_signal(signal.SIGSTOP)
        try:
            t_end = time.monotonic() + FROZEN_S
            w.until(lambda: time.monotonic() > t_end, FROZEN_S + 5, "the freeze")
            assert w.kinds("contingency"), "no contingency while the planner was frozen"
        finally:
            planner.popen.send_signal(signal.SIGCONT)
        w.until(lambda: w.kinds("mission_complete"), 300, "mission_complete")
        w.until(lambda: w.sim and len(w.sound) >= int(w.sim[-1][2].get("pings", 1 << 30)),
                30, "every ping on the bus")
        got: dict[int, int] = {}
        deadline = time.monotonic() + 120
        while len(got) < STEPS and time.monotonic() < deadline:
            try:
                _, payload = bounds.get(timeout=1.0)
            except Exception:
                continue
            b = msg.Bound.decode(payload)
            got[b.step] = got.get(b.step, 0) + 1
        w.pump(1.0)

        # the planner planned again after the contingency: a bound for every step, once
        assert got == {k: 1 for k in range(STEPS)}, got
        reached = w.kinds("segment_reached")
        assert [e.step for e in reached] == list(range(STEPS)), [(e.seq, e.step) for e in reached]
        cont = sorted(e.step for e in reached if e.seq is None)
        assert cont and all("contingency" in e.detail for e in reached if e.seq is None)
        assert cont == list(range(cont[0], cont[-1] + 1)) and cont[0] >= 1, cont
        # ... and drove the steps after the contingency itself, each from where the vehicle was
        assert cont[-1] < STEPS - 1 and all(e.seq is not None for e in reached[cont[-1] + 1:])
        last = [e for e in w.kinds("contingency") if e.step == cont[-1]][-1]
        sg = w.planner_segments[reached[cont[-1] + 1].seq]
        assert sg.step == cont[-1] + 1 and math.dist(sg.start, (last.north, last.east)) < 1e-6
        done = w.kinds("mission_complete")
        assert len(done) == 1 and done[0].step == STEPS - 1
        sim = w.sim[-1][2]
        assert sim["segment_accepted"] == STEPS and sim.get("segment_rejected", 0) == 0, sim
        pings = int(sim["pings"])
        assert set(w.sound) == set(range(pings)) and max(w.sound.values()) == 1
        assert set(w.dvl) == set(range(pings)) and max(w.dvl.values()) == 1
        # no endless re-send of a refused segment (the stall's signature)
        assert w.gateway.get("segment_not_increasing", 0) <= 10, w.gateway
    finally:
        w.close()
