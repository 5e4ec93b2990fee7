"""A planner segment that arrives after the gateway's contingency took its step (the stall
seen under load: docs/design.md §6), with the real pure cores and time passed in: the
gateway's `LinkSession` (segment book, contingency) and the planner's `RecedingHorizon`,
a lockstep vehicle in between that acknowledges, drives and reaches every frame it gets.
Before the fix the planner learnt arrivals only of its own segments: it re-sent the
superseded segment forever and never planned again (`ready_to_plan` stays None)."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from domain import config
from domain.area import Area
from domain.gp import SampleSet
from proto import frames as fr
from proto import messages as m
from services.gateway.core.segments import SegmentBook
from services.gateway.core.session import LinkSession
from services.planner.core.receding_horizon import READY, RecedingHorizon
from services.planner.core.stall import contingency_taken

S = fr.LINK_SEQ_STRIDE
MISSION = Path(__file__).resolve().parents[2] / "configs" / "claytor.toml"
AFTER_S = 5.0           # --contingency-after (wall s)


def no_clock() -> float:
    return 0.0


class Tally:
    def __init__(self) -> None:
        self.counters: Counter[str] = Counter()

    def count(self, key: str, n: int = 1) -> int:
        self.counters[key] += n
        return self.counters[key]

    def reject(self, key: str, what: str, why: object = "", n: int = 1) -> int:
        return self.count(key, n)


class Loop:
    """Gateway session + lockstep vehicle + planner driver, wired as the nodes wire them
    (epoch before its segment; every vehicle event to the planner)."""

    def __init__(self, steps: int, kind: str = "lawnmower", journal: Any = None) -> None:
        self.cfg = config.load(MISSION, overrides={"mission": {"steps": steps},
                                                   "planner": {"kind": kind, "budget": 30}})
        self.rh = RecedingHorizon(self.cfg)
        if journal is not None:
            self.rh.use_journal(journal, 0.0)
        self.tally = Tally()
        self.frames: list[Any] = []
        self.bus: list[m.VehicleEvent] = []
        self.gw = LinkSession("690", Area(np.asarray(self.cfg.area.polygon, float)),
                              "lockstep", "sim", send=self._send, publish=self.bus.append,
                              tally=self.tally, contingency_after_s=AFTER_S)
        self.samples = SampleSet(self.cfg.gp.retain_distance)
        self.watermark = -math.inf
        self.vt, self.now, self.lseq, self.fed = 0.0, 0.0, 1, 0
        self.driven: list[tuple[int, int, bool]] = []       # (link seq, step, contingency)
        self.gw.on_connect(0.0)
        self.gw.on_frame(fr.Hello(role="vehicle", vehicle="690", protocol=fr.PROTOCOL_VERSION,
                                  last_seq=0, clock="lockstep", t=0.0, boot=1, lseq=0), 0.0)

    def _send(self, frame: Any) -> bool:
        self.frames.append(frame)
        return True

    def _lseq(self) -> int:
        self.lseq += 1
        return self.lseq

    def vehicle(self) -> None:
        """Accept and drive every segment frame sent so far (soundings along it)."""
        todo = [f for f in self.frames if isinstance(f, fr.SegmentFrame)]
        self.frames.clear()
        for f in todo:
            self.gw.on_frame(fr.SegmentAck(seq=f.seq, t=self.vt, lseq=self._lseq()), self.now)
            dur = math.dist(f.start, f.end) / f.speed
            u = np.linspace(0.0, 1.0, 11)[1:, None]
            pts = np.asarray(f.start) + u * (np.asarray(f.end) - np.asarray(f.start))
            self.samples.add(pts, 15.0 + 6.0 * np.sin(pts[:, 1] / 60.0), self.vt + u[:, 0] * dur)
            self.vt += dur
            self.watermark = self.vt
            self.driven.append((f.seq, f.step, f.contingency))
            self.gw.on_frame(fr.SegmentReached(seq=f.seq, t=self.vt, north=f.end[0],
                                               east=f.end[1], lseq=self._lseq()), self.now)

    def events_to_planner(self) -> None:
        for e in self.bus[self.fed:]:
            self.rh.on_event(e, self.now)
        self.fed = len(self.bus)

    def plan(self) -> m.Segment | None:
        """The planner's turn: plan if ready; returns the segment (not yet delivered)."""
        self.events_to_planner()
        seg = None
        if self.rh.ready_to_plan(self.watermark, True, True, self.now) == READY:
            p = self.rh.plan_next(self.samples, self.watermark, no_clock)
            self.gw.on_epoch(m.Epoch.decode(p.epoch))
            seg = p.segment
        self.rh.account_ready(self.samples, self.watermark)
        return seg

    def deliver(self, seg: m.Segment | None) -> None:
        if seg is not None:
            self.gw.on_segment(m.Segment.decode(seg.encode()))

    def wait(self, s: float) -> None:
        """Wall time passes at the waypoint (the gateway's tick)."""
        self.now += s
        self.gw.on_frame(fr.HeartbeatFrame(count=1, t=self.vt), self.now)     # still there
        self.gw.tick(self.now)

    def run_to_end(self, rounds: int = 200) -> None:
        for _ in range(rounds):
            self.deliver(self.plan())
            self.vehicle()
            self.wait(0.5)
            self.vehicle()
            if self.rh.done:
                return
        raise AssertionError(f"mission stalled at epoch {self.rh.next_epoch}, "
                             f"driven {self.driven}, events {[e.kind for e in self.bus]}")


def late_segment(loop: Loop) -> m.Segment:
    """Step 0 driven; the planner plans step 1 but its segment reaches the gateway only
    after the contingency (AFTER_S at the waypoint) was sent and accepted for step 1."""
    loop.deliver(loop.plan())
    loop.vehicle()
    loop.events_to_planner()
    late = loop.plan()
    assert late is not None and late.step == 1
    loop.wait(AFTER_S + 0.1)        # the planner is silent past --contingency-after
    loop.vehicle()
    loop.deliver(late)
    return late


@pytest.mark.parametrize("kind", ["lawnmower", "mcts-tr"])
def test_late_segment_superseded_then_the_planner_takes_over_from_the_contingency(kind):
    steps = 5
    loop = Loop(steps, kind)
    late = late_segment(loop)
    assert loop.gw.counters["segment_superseded"] == 1
    [cont] = [e for e in loop.bus if e.kind == "contingency"]
    assert cont.step == 1 and cont.seq is None
    loop.events_to_planner()
    # the contingency's end is the second state of epoch 0's plan (path, then terminal);
    # the superseded epoch 1 is dropped, to be planned again with it, unless it went there
    # too (then its next segment, from there, is the gateway's takeover)
    ep0 = m.Epoch.decode(loop.rh.epoch_payloads[1])
    states0 = [*ep0.path, *(ep0.terminal if ep0.terminal is not None else ())]
    moved = math.dist(late.end, states0[1][1:]) > 1.0
    assert loop.rh.taken == {1: tuple(states0[1])} and loop.rh.next_epoch == (1 if moved else 2)
    assert (cont.north, cont.east) == pytest.approx(tuple(states0[1][1:]))
    assert loop.rh.pending_segment() is None        # the superseded segment is not re-sent
    loop.run_to_end()
    # every step driven once, step 1 by the contingency, the others by the planner, and
    # each segment starts where the one before it ended
    assert [s for _, s, _ in loop.driven] == list(range(steps))
    assert [c for _, _, c in loop.driven] == [False, True] + [False] * (steps - 2)
    assert [e.step for e in loop.bus if e.kind == "mission_complete"] == [steps - 1]
    assert math.dist(loop.rh.states[2][1:], states0[1][1:]) <= 1.0
    segs = [loop.rh.segments[q] for q in sorted(loop.rh.segments)]
    assert late in segs and len(loop.rh.bounds) == steps and loop.rh.done
    for k in range(steps):
        assert loop.rh.epochs[k]["step"] == k and loop.rh.epochs[k]["root"] == \
            pytest.approx(list(loop.rh.states[k]))
    sent = [s for s in segs if s.seq > late.seq]
    assert [s.step for s in sent] == list(range(2, steps))
    assert sent[0].start == pytest.approx(tuple(states0[1][1:]))
    assert loop.gw.counters["segment_superseded"] == 1
    assert loop.tally.counters.get("segment_not_increasing", 0) == 0


def test_planner_silent_for_several_steps_then_takes_over():
    """Three contingency steps (1, 2, 3) before the planner's late segment for step 1: the
    planner adopts them all and sends step 4 from the third one's end."""
    steps = 6
    loop = Loop(steps)
    late_segment(loop)
    for _ in range(2):
        loop.wait(AFTER_S + 0.1)
        loop.vehicle()
    assert [s for _, s, c in loop.driven if c] == [1, 2, 3]
    loop.run_to_end()
    assert [s for _, s, _ in loop.driven] == list(range(steps))
    assert sorted(loop.rh.taken) == [1, 2, 3] and len(loop.rh.bounds) == steps
    assert loop.rh.states[4] == loop.rh.taken[3]


class ListJournal:
    def __init__(self) -> None:
        self.records: list[dict[str, Any]] = []

    def replay(self) -> Any:
        return iter(list(self.records))

    def append(self, kind: str, *, sync: bool = False, **fields: Any) -> None:
        self.records.append({"k": kind, **fields})


def test_a_restarted_planner_restores_the_adopted_steps():
    j = ListJournal()
    loop = Loop(5, journal=j)
    late_segment(loop)
    loop.run_to_end()
    again = RecedingHorizon(loop.cfg)
    again.use_journal(j, 0.0)
    assert again.taken == loop.rh.taken and again.states == loop.rh.states
    assert again.bounds == loop.rh.bounds and again.next_epoch == loop.rh.next_epoch
    for a, b in zip(again.epochs, loop.rh.epochs, strict=True):
        assert m.Epoch(**a, t=0.0, segment=1).encode() == m.Epoch(**b, t=0.0, segment=1).encode()
    assert again.seq == loop.rh.seq and sorted(again.segments) == sorted(loop.rh.segments)
    assert all(again.segments[q].encode() == s.encode() for q, s in loop.rh.segments.items())


def test_book_takes_over_only_at_the_contingency_end():
    """After a contingency step the planner's segment must be the next step and start where
    that step ends; anything else would leave the vehicle a jump (superseded)."""
    ep = m.Epoch(step=0, t=0.0, root=[0.0, 0.0, 0.0], planner="lawnmower", horizon=2,
                 chosen_value=1.0, remainder_value=0.0, lawnmower_value=1.0, iterations=1,
                 plan_time_s=0.0, path=np.array([[0.0, 30.0, 0.0], [1.5, 30.0, 30.0]]),
                 terminal=None, segment=1, mission_steps=9)

    def seg(seq: int, step: int, start, end) -> m.Segment:
        return m.Segment(seq=seq, step=step, t=0.0, start=start, end=end, heading=0.0,
                         speed=1.6, depth=2.0, valid_until=1e6)
    for late, outcome in [(seg(2, 2, (30.0, 30.0), (60.0, 30.0)), "queued"),
                          (seg(2, 2, (30.0, 0.0), (60.0, 0.0)), "superseded"),
                          (seg(2, 3, (30.0, 30.0), (60.0, 30.0)), "superseded"),
                          (seg(2, 1, (30.0, 0.0), (30.0, 30.0)), "superseded")]:
        b = SegmentBook()
        b.epoch(ep)
        assert b.take(seg(1, 0, (0.0, 0.0), (30.0, 0.0)))[0] == "queued"
        b.acked(S)
        b.reached(S)
        c = b.next_contingency(10.0)
        assert c is not None and c.step == 1 and c.seg.end == (30.0, 30.0)
        b.acked(S + 1)
        assert check(b, late) == outcome, late
        if outcome == "queued":
            assert b.cont_step is None and S * 2 in b.pending
        assert check(SegmentBook(), late) == "queued"       # no contingency: taken


def check(book: SegmentBook, s: m.Segment) -> str:
    return book.take(s)[0]


def test_contingency_taken_reads_only_the_gateways_contingency_acceptances():
    ep = m.Epoch(step=3, t=0.0, root=[0.0, 0.0, 0.0], planner="lawnmower", horizon=2,
                 chosen_value=1.0, remainder_value=0.0, lawnmower_value=1.0, iterations=1,
                 plan_time_s=0.0, path=np.array([[0.0, 30.0, 0.0], [1.5, 30.0, 30.0]]),
                 terminal=np.array([[3.0, 0.0, 30.0]]), segment=4, mission_steps=9)
    epochs = {4: ep.encode()}

    def ev(kind: str, seq: int | None, step: int, link: int) -> m.VehicleEvent:
        return m.VehicleEvent(t=1.0, kind=kind, seq=seq, step=step,
                              detail=f"link_seq={link} contingency heading=1.5 index=1")
    assert contingency_taken(ev("segment_accepted", None, 4, 4 * S + 1), epochs) == \
        [(4, (1.5, 30.0, 30.0))]
    assert contingency_taken(ev("segment_accepted", None, 5, 4 * S + 2), epochs) == \
        [(4, (1.5, 30.0, 30.0)), (5, (3.0, 0.0, 30.0))]     # into the terminal, and the one
    #                                                         before it (its event missed)
    assert contingency_taken(ev("segment_accepted", None, 6, 4 * S + 3), epochs) == []
    assert contingency_taken(ev("segment_reached", None, 4, 4 * S + 1), epochs) == []
    assert contingency_taken(ev("segment_accepted", 4, 4, 4 * S + 1), epochs) == []
    assert contingency_taken(ev("segment_accepted", None, 4, 7 * S + 1), epochs) == []
    assert contingency_taken(ev("segment_accepted", None, 9, 4 * S + 1), epochs) == []
    plain = m.VehicleEvent(t=1.0, kind="segment_accepted", step=4, detail=f"link_seq={4 * S}")
    assert contingency_taken(plain, epochs) == []
