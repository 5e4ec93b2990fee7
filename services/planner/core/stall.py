"""The planner's stall policy (pure, wall time passed in): what its work loop does after it
did not run for a while (SIGSTOP, swap, a frozen VM), before anything is published; and
which steps the gateway's contingency drove meanwhile (`contingency_taken`)."""

from __future__ import annotations

import logging
import re
from collections import Counter
from collections.abc import Mapping

from proto import messages as msg
from proto.frames import split_link_seq

log = logging.getLogger("isobath.planner")

LOOP_GAP_S = 1.0        # a work loop that did not run this long was stalled: reconcile
# Past the zenoh lease (2 s, common/bus.py) the peers have closed our links: a put before the
# session re-linked is lost silently (measured: the first puts after SIGCONT), and in 1 of 4
# SIGSTOP runs the session never re-linked to some peers (for minutes) while others worked.
RELINK_GAP_S = 2.0
RELINK_WAIT_S = 3.0


class StallPolicy:
    """Past LOOP_GAP_S it reconciles; past RELINK_GAP_S, with the state journaled, it exits
    (`exiting`) for its supervisor to restart it (a fresh session, the journal and a
    reconcile make that exact); without a journal it holds publishing until the gateway's
    liveliness went down and came back (the session re-linked), or at most RELINK_WAIT_S."""

    def __init__(self, journaled: bool) -> None:
        self.journaled = journaled
        self.last_tick: float | None = None
        self.hold_until: float | None = None
        self.seen_gateway_down = False
        self.exiting = False
        self.counters: Counter[str] = Counter()

    def check(self, wall: float) -> float:
        """Stamp the loop's turn; returns how long it was frozen (0 if it was not)."""
        if self.exiting:
            return 0.0
        frozen = 0.0
        if self.last_tick is not None and wall - self.last_tick > LOOP_GAP_S:
            frozen = wall - self.last_tick
            self.counters["loop_gaps"] += 1
            log.warning("work loop stalled for %.1f s", frozen)
            if frozen > RELINK_GAP_S and self.journaled:
                log.error("stalled %.1f s, past the zenoh lease: exiting to be restarted with "
                          "a fresh session (the state is journaled)", frozen)
                self.counters["stall_exits"] += 1
                self.exiting = True
                return frozen
            if frozen > RELINK_GAP_S:
                self.hold_until = wall + RELINK_WAIT_S
                self.seen_gateway_down = False
        self.last_tick = wall
        return frozen

    def worked(self, wall: float) -> None:
        """A long call of the loop's own (planning, a blocking query) is not a stall."""
        if self.last_tick is not None:
            self.last_tick = wall

    def may_publish(self, wall: float) -> bool:
        if self.exiting:
            return False
        if self.hold_until is None:
            return True
        if wall > self.hold_until:
            self.counters["relink_timeouts"] += 1
            self.hold_until = None
            return True
        return False

    def on_gateway(self, alive: bool) -> None:
        if self.hold_until is None:
            return
        if not alive:
            self.seen_gateway_down = True
        elif self.seen_gateway_down:
            log.info("re-linked after the stall: publishing again")
            self.hold_until = None


# the gateway's events about its contingency steps name them so (proto/LINK.md "Link seq")
_CONTINGENCY = re.compile(r"link_seq=(\d+) contingency\b")


def contingency_taken(e: msg.VehicleEvent, epochs: Mapping[int, bytes]
                      ) -> list[tuple[int, tuple[float, float, float]]]:
    """[(step, the state [heading, north, east] at its end)] of the contingency steps the
    vehicle drives when `e` says it accepted contingency step i of one of our plans
    (`epochs`: our Epoch payloads by segment seq): steps 1..i of that plan (the gateway
    sends them in order), else []. Contingency step i after planner segment p (link seq
    p × 1024 + i) drives to the i-th state after the root of p's epoch (its path, then its
    terminal), as the gateway's `core.segments.SegmentBook.next_contingency` does."""
    m = _CONTINGENCY.search(e.detail or "")
    if e.kind != "segment_accepted" or e.seq is not None or e.step is None or m is None:
        return []
    p, i = split_link_seq(int(m.group(1)))
    if i < 1 or p not in epochs:
        return []
    ep = msg.Epoch.decode(epochs[p])
    states = [*ep.path, *(ep.terminal if ep.terminal is not None else ())]
    if len(states) <= i or int(ep.step) + i != e.step:
        return []
    return [(int(ep.step) + j, tuple(map(float, states[j]))) for j in range(1, i + 1)]
