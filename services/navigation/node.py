"""Navigation node: nav + DVL ranges from the bus → soundings batches on the bus, through the
core's `SoundingsStream` and, while starting, `CatchUp` (the replay from the logger).
"""

from __future__ import annotations

import logging
import math
import time

import zenoh

from common import bus
from common.bus import Runtime
from common.queries import query_recent
from domain.config import SimTable
from proto import keys
from proto import messages as msg
from services.navigation.core import MAX_WAIT_S, CatchUp, Duplicate, NavigationCore, SoundingsStream
from services.navigation.core.stream import NO_LOGGER, REPLAY_MARGIN_S, WAIT

log = logging.getLogger("isobath.navigation")

REPLAY_TIMEOUT_S = 2.0


class NavigationNode:
    def __init__(self, vehicle: str, sim: SimTable) -> None:
        """`sim`: the mission's [sim] table (the DVL's geometry and range)."""
        self.core = NavigationCore(janus_deg=sim.janus_deg, azimuths_deg=sim.azimuths_deg,
                                   max_range=sim.max_range, max_wait_s=MAX_WAIT_S)
        self.stream = SoundingsStream(self.core, rate=sim.clock_factor)
        self.catch_up = CatchUp(time.monotonic())
        self.vehicle = vehicle
        self.classes = {keys.nav(vehicle): msg.Nav, keys.dvl(vehicle): msg.Dvl}

    @property
    def vehicle_time(self) -> float | None:
        return self.stream.vehicle_time

    @property
    def counters(self) -> dict[str, int]:
        return {**{f"qc.{k}": int(v) for k, v in self.core.counters.items()},
                "soundings_published": self.stream.published,
                "replay_published": self.stream.republished}

    def degraded(self) -> str | None:
        return self.stream.degraded(time.monotonic())

    def start(self, rt: Runtime) -> None:
        self.rt = rt
        self.pub = rt.publisher(keys.soundings(self.vehicle))
        rt.events = rt.publisher(keys.vehicle_event(self.vehicle))   # clock, degraded (§6)
        self.catch_up.start = time.monotonic()
        # one subscriber for both, so a ping is never seen before the nav sent before it
        rt.subscribe_ordered(keys.vehicle_streams(self.vehicle),
                             dict.fromkeys(self.classes, self.on_input))
        rt.liveliness_subscribe(keys.health("logger", self.vehicle), self.on_logger_alive)
        rt.queryable(keys.soundings_history(self.vehicle), self.on_history)

    def on_logger_alive(self, key: str, alive: bool) -> None:
        self.catch_up.logger_alive = alive

    def on_input(self, key: str, payload: bytes) -> None:
        self._turn()
        if not self.catch_up.hold((key, payload)):
            self._process(key, payload)

    def _process(self, key: str, payload: bytes) -> None:
        m = self.rt.decode(self.classes[key], payload, key)
        if m is None:
            return
        out = self.stream.offer(m, time.monotonic())
        for n in self.stream.notices:    # stamps dropped as outliers, clocks re-synced
            self.rt.reject(*n, event="clock")
        self.stream.notices.clear()
        if isinstance(out, Duplicate):
            self.rt.reject(*out)
            return
        for p in out:
            self.pub.put(p)

    def _turn(self) -> None:
        """A loop that stood still (frozen past the zenoh lease) may have lost live input:
        it catches up from the logger again, as when starting."""
        if (gap := self.catch_up.turn(time.monotonic())) is not None:
            log.warning("the loop stood still %.1f s: catching up from the logger", gap)
            self.rt.count("frozen_catch_ups")

    def tick(self) -> None:
        self._turn()
        if not self.catch_up.active:
            return
        now = time.monotonic()
        step = self.catch_up.step(now)
        if step == WAIT:
            return
        if step == NO_LOGGER:
            log.info("no logger on the bus: starting from live data only")
            self.rt.count("no_logger")
        else:
            try:
                answered = self._replay()
            except Exception:
                self.rt.count("replay_failed")
                log.exception("replay from the logger failed: starting from live data only")
                answered = True
            if not answered:
                if not self.catch_up.gave_up(now):
                    return
                log.error("the logger did not answer: starting from live data only")
                self.rt.count("replay_failed")
        held = self.catch_up.finish(time.monotonic())
        for key, payload in held:   # duplicates of the replay are dropped
            self._process(key, payload)
        if held:
            self.rt.count("buffered_while_catching_up", len(held))

    def _replay(self) -> bool:
        """Rebuild from the logger's record; False if it did not answer (retried). Live
        (frozen): the batches published after the logger's last may have been lost with
        the session, they go again first; then the record from REPLAY_MARGIN_S before the
        last nav (the stream drops what it had)."""
        v, session = self.vehicle, self.rt.session
        head = query_recent(session, v, [], last=[keys.soundings(v)], timeout=REPLAY_TIMEOUT_S)
        if head is None:
            return False
        last = head.last.get(keys.soundings(v))
        last_t = None if last is None else msg.Soundings.decode(last).t
        since = -math.inf if last_t is None else last_t - REPLAY_MARGIN_S
        if (t := self.stream.vehicle_time) is not None:
            again = self.stream.history_after(-math.inf if last_t is None else last_t).batches
            for b in again:
                self.pub.put(b)
            self.rt.count("unlogged_republished", len(again))
            last_t, since = None, t - REPLAY_MARGIN_S
        rec = query_recent(session, v, list(self.classes), since=since,
                           timeout=REPLAY_TIMEOUT_S)
        if rec is None:
            return False
        if not rec.items:
            return True
        if not rec.complete:
            self.rt.count("replay_incomplete")
            log.error("the logger no longer holds nav/dvl from t=%.2f", since)
        with self.stream.replaying(last_t):
            for key, payload in rec.items:
                if key in self.classes:
                    self._process(key, payload)
        self.rt.count("replayed_messages", len(rec.items))
        log.info("replayed %d nav/dvl messages from the logger (from t=%.2f); %d batches "
                 "republished", len(rec.items), since, self.stream.republished)
        return True

    def on_history(self, q: zenoh.Query) -> None:
        """Batches after a vehicle time, for a mapping service catching up after a restart."""
        if self.catch_up.active:
            # no partial answer: the asker retries (mapping: every second)
            self.rt.count("history_deferred")
            q.drop()
            return
        try:
            if q.payload is None:
                raise ValueError("history query without payload")
            after = msg.HistoryRequest.decode(q.payload.to_bytes()).after
        except Exception as e:
            self.rt.reject("rejected.history_request", "rejected history query", e)
            bus.reply_error(q, str(e))
            return
        bus.reply(q, self.stream.history_after(after))

    def close(self) -> None:
        pass
