"""The vehicle link under a network fault, with real processes: router, mapping, navigation,
sim, gateway and planner (`lawnmower`), a short lockstep mission. A userspace TCP proxy
(tools/relay.py) sits between gateway and sim; mid-mission it stops forwarding for 10 s,
then resets every connection (what the sockets held is lost). The vehicle holds (lockstep:
its clock stops), the link comes back, every DVL ping the sim produced reaches the bus and
navigation exactly once, and no segment runs twice."""

from __future__ import annotations

import collections
import queue
import time

import msgpack

from isobath import procs
from proto import keys
from proto import messages as msg
from tools.relay import Relay

STEPS = 5
PAUSE_S = 10.0
LEAD_T = 8.0        # the real-time contingency test's --contingency-lead (vehicle s)


class Watch:
    """Everything the test checks, collected from the bus."""

    def __init__(self, st) -> None:
        v = st.vehicle
        self.q: queue.Queue = queue.Queue()
        self.keys = {keys.vehicle_event(v): "event", keys.dvl(v): "dvl",
                     keys.soundings(v): "soundings", keys.nav(v): "nav",
                     keys.heartbeat("sim", v): "sim", keys.heartbeat("gateway", v): "gateway",
                     keys.plan_segment(v): "segment"}
        self.subs = [st.session.declare_subscriber(
            k, lambda s: self.q.put((str(s.key_expr), s.payload.to_bytes(), time.monotonic())))
            for k in self.keys]
        self.events: list[tuple[float, msg.VehicleEvent]] = []
        self.dvl: collections.Counter[int] = collections.Counter()
        self.sound: collections.Counter[int] = collections.Counter()
        self.nav_t = -1.0
        self.sim: list[tuple[float, float, dict]] = []      # (wall, vehicle t, counters)
        self.gateway: dict = {}
        self.planner_segments: dict[int, msg.Segment] = {}

    def pump(self, seconds: float = 0.1) -> None:
        end = time.monotonic() + seconds
        while True:
            try:
                key, payload, wall = self.q.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                return
            kind = self.keys[key]
            if kind == "event":
                self.events.append((wall, msg.VehicleEvent.decode(payload)))
            elif kind == "dvl":
                self.dvl[msg.Dvl.decode(payload).ping] += 1
            elif kind == "soundings":
                p = msgpack.unpackb(payload)["ping"]
                if p >= 0:
                    self.sound[p] += 1
            elif kind == "nav":
                self.nav_t = max(self.nav_t, msg.Nav.decode(payload).t)
            elif kind == "sim":
                h = msg.Heartbeat.decode(payload)
                self.sim.append((wall, h.t, h.counters or {}))
            elif kind == "gateway":
                self.gateway = msg.Heartbeat.decode(payload).counters or {}
            elif kind == "segment":
                sg = msg.Segment.decode(payload)
                self.planner_segments[sg.seq] = sg

    def until(self, pred, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            self.pump(0.1)

    def kinds(self, kind: str, after: float = 0.0) -> list[msg.VehicleEvent]:
        return [e for w, e in self.events if e.kind == kind and w >= after]

    def sim_t_at(self, wall: float) -> float | None:
        """The sim's vehicle time in its last heartbeat before `wall`."""
        ts = [t for w, t, _ in self.sim if w <= wall and t is not None]
        return ts[-1] if ts else None

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def test_link_pause_and_reset_loses_no_sounding_and_runs_no_segment_twice(stack_factory):
    st = stack_factory({"mission": {"steps": STEPS}, "planner": {"kind": "lawnmower"}})
    w = Watch(st)
    sim_port = procs.free_port()
    proxy = Relay(sim_port)
    try:
        st.start("mapping")
        st.start("navigation")
        st.start("sim", "sim", ["--listen-tcp", f"127.0.0.1:{sim_port}"])
        st.start("gateway", extra=["--vehicle", f"127.0.0.1:{proxy.port}"])
        st.start("planner", extra=["--planner", "lawnmower"])

        # mid-mission: a few seconds into step 1, while data is flowing
        w.until(lambda: any(e.step == 1 for e in w.kinds("segment_accepted")), 90,
                "step 1 accepted")
        t_acc = w.kinds("segment_accepted")[-1].t
        w.until(lambda: w.nav_t >= t_acc + 4.0, 30, "the vehicle under way on step 1")
        proxy.pause()
        paused_at = time.monotonic()
        w.pump(PAUSE_S)
        resumed_at = time.monotonic()
        t_mid, t_end = w.sim_t_at(paused_at + 4.5), w.sim_t_at(resumed_at - 0.1)
        proxy.reset()

        w.until(lambda: w.kinds("link_up", after=resumed_at), 30, "link_up after the reset")
        w.until(lambda: w.kinds("mission_complete"), 120, "mission_complete")

        def all_delivered() -> bool:
            if not w.sim:
                return False
            n = int(w.sim[-1][2].get("pings", -1))
            return n > 0 and len(w.dvl) >= n and len(w.sound) >= n
        w.until(all_delivered, 30, "every ping on the bus")
        w.pump(1.0)     # late duplicates would show up here

        # the vehicle held: in lockstep its clock stopped while the gateway was unreachable,
        # and it said so with a hold frame, delivered when the link was back
        assert t_mid is not None and t_end is not None
        assert t_end == t_mid, f"vehicle clock ran on during the outage ({t_mid} → {t_end})"
        holds = w.kinds("hold", after=paused_at)
        assert holds and "gateway silent" in holds[0].detail, [e for _, e in w.events]
        # the link went down and came back
        assert w.kinds("link_down", after=paused_at)
        assert w.kinds("link_up", after=resumed_at)

        sim = w.sim[-1][2]
        pings = int(sim["pings"])
        assert pings == sim["dvl_pings"] > 0
        # something was lost in the reset sockets and re-sent ...
        assert sim.get("frames_resent", 0) > 0, sim
        assert sim.get("retained_dropped", 0) == 0
        # ... and every DVL ping reached the bus and navigation exactly once
        assert set(w.dvl) == set(range(pings)), sorted(set(range(pings)) - set(w.dvl))[:20]
        assert max(w.dvl.values()) == 1, [p for p, c in w.dvl.items() if c > 1][:20]
        missing = sorted(set(range(pings)) - set(w.sound))
        assert not missing, f"pings without a soundings batch: {missing[:20]}"
        assert max(w.sound.values()) == 1, [p for p, c in w.sound.items() if c > 1][:20]
        assert w.gateway.get("lseq_lost", 0) == 0, w.gateway

        # no segment ran twice: each planner segment reached once, in order, and the
        # vehicle accepted each exactly once
        reached = [e.seq for e in w.kinds("segment_reached")]
        assert reached == list(range(1, STEPS + 1)), reached
        accepted = [e.seq for e in w.kinds("segment_accepted")]
        assert len(accepted) == len(set(accepted)) == STEPS, accepted
        assert sim["segment_accepted"] == STEPS, sim
        # a 10 s outage in lockstep is not a silent planner: no contingency
        assert not w.kinds("contingency")
        assert proxy.accepted >= 2
        print(f"\npings {pings}; sim: resent {sim.get('frames_resent')}, connects "
              f"{sim.get('connects')}, holds {sim.get('holds')}; gateway: duplicates dropped "
              f"{w.gateway.get('rx_duplicates', 0)}, link timeouts "
              f"{w.gateway.get('link_timeouts', 0)}; vehicle clock held at {t_end:.1f} s")
    finally:
        w.close()
        proxy.close()


def test_silent_planner_contingency_finishes_the_mission(stack_factory):
    """The planner hangs (SIGSTOP) after step 1 was accepted (and before it planned step 3:
    the mission has 5): at the waypoint the gateway waits `--contingency-after` wall seconds
    (lockstep), then drives the last plan's remainder, from the first step the planner did
    not deliver, as contingency segments to the mission's end. The planner's late segment for
    a step the contingency already sent is superseded; no step runs twice; nothing is lost."""
    import signal

    st = stack_factory({"mission": {"steps": STEPS}, "planner": {"kind": "lawnmower"}})
    w = Watch(st)
    sim_port = procs.free_port()
    try:
        st.start("mapping")
        st.start("navigation")
        st.start("sim", "sim", ["--listen-tcp", f"127.0.0.1:{sim_port}"])
        st.start("gateway", extra=["--vehicle", f"127.0.0.1:{sim_port}",
                                   "--contingency-after", "2"])
        planner = st.start("planner", extra=["--planner", "lawnmower"])
        w.until(lambda: any(e.step == 1 for e in w.kinds("segment_accepted")), 90,
                "step 1 accepted")
        planner.popen.send_signal(signal.SIGSTOP)
        try:
            w.until(lambda: w.kinds("contingency"), 60, "the first contingency segment")
            # what the planner delivered before it froze (on a busy machine the test may
            # see step 1 accepted only after the planner has already sent step 2): the
            # contingency starts at the first step it did not deliver
            delivered = sorted({sg.step for sg in w.planner_segments.values()})
        finally:
            planner.popen.send_signal(signal.SIGCONT)
        w.until(lambda: w.kinds("mission_complete"), 120, "mission_complete")
        w.until(lambda: w.sim and len(w.sound) >= int(w.sim[-1][2].get("pings", 1 << 30)),
                30, "every ping on the bus")
        w.pump(1.0)

        n = len(delivered)
        assert delivered == list(range(n)) and 2 <= n < STEPS, delivered
        cont = w.kinds("contingency")
        assert [e.step for e in cont] == list(range(n, STEPS)), ([e.step for e in cont], n)
        assert all(e.seq is None for e in cont)
        assert all("contingency" in e.detail for e in cont)
        reached = w.kinds("segment_reached")
        assert [e.step for e in reached] == [0, 1, 2, 3, 4], [(e.seq, e.step) for e in reached]
        assert [e.seq for e in reached[:n]] == list(range(1, n + 1))
        assert all(e.seq is None and "contingency" in e.detail for e in reached[n:])
        done = w.kinds("mission_complete")
        assert len(done) == 1 and done[0].step == STEPS - 1
        # whatever the planner planned after it woke up (if it caught up: zenoh may have
        # dropped it while it hung) is superseded, never sent: the vehicle accepted STEPS
        # segments in all
        late = sorted((sg.seq, sg.step) for sg in w.planner_segments.values() if sg.step >= 2)
        sup = sorted((e.seq, e.step) for e in w.kinds("segment_rejected")
                     if "superseded" in e.detail)
        assert sup == late, [e for _, e in w.events]
        sim = w.sim[-1][2]
        assert sim["segment_accepted"] == STEPS and sim.get("segment_rejected", 0) == 0, sim
        pings = int(sim["pings"])
        assert set(w.sound) == set(range(pings)) and max(w.sound.values()) == 1
        assert set(w.dvl) == set(range(pings)) and max(w.dvl.values()) == 1
    finally:
        w.close()


def test_realtime_contingency_is_sent_before_the_vehicle_runs_out(stack_factory):
    """x4 clock, no planner process: the test publishes one epoch and its segment, as a
    planner that then goes silent. The gateway sends each next step of that plan (path
    remainder, then terminal) as a contingency segment ahead of arrival, so the vehicle never
    holds, and ends the mission on the plan's last step. (The default lead is 2 vehicle
    seconds: at x10 that is 0.2 wall seconds, at x4 0.5 s, which a busy machine's scheduling
    can eat — the suite failed so under load, the frame reaching the vehicle after its
    arrival; here the lead is LEAD_T = 8 vehicle seconds, 2 s of wall time at x4.)"""
    import math

    import numpy as np

    steps = 5
    st = stack_factory({"mission": {"steps": steps}, "sim": {"clock": "x4"}})
    v = st.vehicle
    w = Watch(st)
    sim_port = procs.free_port()
    try:
        st.start("sim", "sim", ["--listen-tcp", f"127.0.0.1:{sim_port}"])
        st.start("gateway", extra=["--vehicle", f"127.0.0.1:{sim_port}",
                                   "--contingency-lead", str(LEAD_T)])
        w.until(lambda: w.kinds("link_up"), 30, "link_up")
        n0, e0, hdeg = st.cfg["vehicle"]["start"]
        h = math.radians(hdeg)
        states = np.array([[h, n0 + 30.0 * k * math.cos(h), e0 + 30.0 * k * math.sin(h)]
                           for k in range(1, steps + 1)])
        ep = msg.Epoch(step=0, t=0.0, root=(h, n0, e0), planner="test", horizon=4,
                       chosen_value=1.0, lawnmower_value=0.5, iterations=1, plan_time_s=0.0,
                       path=states[:4], segment=1, terminal=states[4:], mission_steps=steps)
        seg = msg.Segment(seq=1, step=0, t=0.0, start=(n0, e0), end=tuple(states[0][1:]),
                          heading=h, speed=1.6, depth=2.0, valid_until=600.0)
        pubs = [st.session.declare_publisher(keys.plan_epoch(v)),
                st.session.declare_publisher(keys.plan_segment(v))]
        deadline = time.monotonic() + 20
        while not all(p.matching_status.matching for p in pubs):
            assert time.monotonic() < deadline, "the gateway never subscribed"
            time.sleep(0.02)   # polling a status
        pubs[0].put(ep.encode())
        pubs[1].put(seg.encode())
        w.until(lambda: w.kinds("mission_complete"), 60, "mission_complete")
        w.pump(0.5)

        events = [e for _, e in w.events]
        cont = [e for e in events if e.kind == "contingency"]
        assert [e.step for e in cont] == [1, 2, 3, 4], [(e.kind, e.step) for e in events]
        reached = [e for e in events if e.kind == "segment_reached"]
        assert [e.step for e in reached] == [0, 1, 2, 3, 4]
        assert reached[0].seq == 1 and all(e.seq is None for e in reached[1:])
        # each contingency step went out before the vehicle reached the end of the last one
        order = [(e.kind, e.step) for e in events]
        for k in range(1, steps):
            assert order.index(("contingency", k)) < order.index(("segment_reached", k - 1))
        # so the vehicle never ran out of segments between the first and the mission's end
        i0 = next(i for i, e in enumerate(events) if e.kind == "segment_accepted")
        i1 = next(i for i, e in enumerate(events) if e.kind == "mission_complete")
        assert not [e for e in events[i0:i1] if e.kind in ("hold", "loiter")]
        done = [e for e in events if e.kind == "mission_complete"]
        assert len(done) == 1 and done[0].step == steps - 1
        for p in pubs:
            p.undeclare()
    finally:
        w.close()
