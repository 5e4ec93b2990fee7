"""Navigation node: nav + DVL ranges from the bus → soundings batches on the bus."""

from __future__ import annotations

import collections
from typing import Any

import numpy as np
import zenoh

from common import bus
from common.bus import Runtime
from proto import keys
from proto import messages as msg
from services.navigation.core import NavigationCore

# Every DVL ping yields one batch (empty when every beam fails a check or no pose exists),
# so the mapping watermark advances with the pings. Nav and DVL arrive on two keys whose
# relative order the bus does not guarantee, so a ping waits (up to MAX_WAIT_S of vehicle
# time) for the nav of its time instead of relying on nav arriving first.
MAX_WAIT_S = 5.0
# recent batches kept for a restarted mapping service to catch up (~55 min at 10 Hz)
HISTORY_BATCHES = 32768


class NavigationNode:
    def __init__(self, cfg: dict[str, Any]) -> None:
        sim = cfg["sim"]
        self.core = NavigationCore(janus_deg=sim["janus_deg"], azimuths_deg=sim["azimuths_deg"],
                                   max_range=sim["max_range"], max_wait_s=MAX_WAIT_S)
        self.vehicle = cfg["mission"]["vehicle"]
        self.vehicle_time: float | None = None
        self._last_out_t = -np.inf
        self._published = 0
        self._history: collections.deque[tuple[float, bytes]] = collections.deque(
            maxlen=HISTORY_BATCHES)

    @property
    def counters(self) -> dict[str, int]:
        c = {f"qc.{k}": int(v) for k, v in self.core.counters.items()}
        c["soundings_published"] = self._published
        return c

    def start(self, rt: Runtime) -> None:
        self.rt = rt
        self.pub = rt.publisher(keys.soundings(self.vehicle))
        # one subscriber for both, so a ping is never seen before the nav sent before it
        rt.subscribe_ordered(keys.vehicle_streams(self.vehicle),
                             {keys.nav(self.vehicle): self.on_nav,
                              keys.dvl(self.vehicle): self.on_dvl})
        rt.queryable(keys.soundings_history(self.vehicle), self.on_history)

    def on_history(self, q: zenoh.Query) -> None:
        """Batches after a vehicle time, for a mapping service catching up after a restart."""
        try:
            if q.payload is None:
                raise ValueError("history query without payload")
            after = msg.HistoryRequest.decode(q.payload.to_bytes()).after
        except Exception as e:
            self.rt.counters["rejected.history_request"] += 1
            bus.reply_error(q, str(e))
            return
        batches = [b for t, b in self._history if t > after]
        complete = not self._history or self._history[0][0] <= after or \
            len(self._history) < HISTORY_BATCHES
        bus.reply(q, msg.History(batches=batches, complete=complete))

    def on_nav(self, key: str, payload: bytes) -> None:
        n = self.rt.decode(msg.Nav, payload, key)
        if n is None:
            return
        self.vehicle_time = n.t
        released = self.core.on_nav(n.t, n.north, n.east, n.depth, n.heading, n.pitch, n.roll,
                                    n.speed)
        for t, ping, out in released:   # pings that waited for this nav
            self._publish_out(t, ping, out)

    def on_dvl(self, key: str, payload: bytes) -> None:
        d = self.rt.decode(msg.Dvl, payload, key)
        if d is None:
            return
        # pings that waited too long for their nav are published (empty), never dropped
        for t, ping, _ in self.core.expire_pending(d.t):
            self._publish_out(t, ping, None)
        pending = self.core.counters["pending"]
        out = self.core.on_dvl(d.t, d.ranges, d.valid.astype(bool), tag=d.ping,
                               janus_deg=d.janus_deg, azimuths_deg=d.azimuths_deg)
        if out is None and self.core.counters["pending"] > pending:
            return   # waits for a newer nav; on_nav releases it
        self._publish_out(d.t, d.ping, out)

    def _publish_out(self, t: float, ping: int, out: tuple | None) -> None:
        if out is None:   # no pose for this ping (counted): an empty batch keeps the time
            pts, dep, beams = np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.uint8)
        else:
            pts, dep, beams = out
        self._publish(t, ping, pts, dep, beams)

    def _publish(self, t: float, ping: int, pts: np.ndarray, dep: np.ndarray,
                 beams: np.ndarray) -> None:
        self._last_out_t = max(self._last_out_t, t)
        self._published += len(dep)
        payload = msg.Soundings(t=t, ping=ping, points=np.asarray(pts, np.float64),
                                depths=np.asarray(dep, np.float64),
                                beams=np.asarray(beams, np.uint8)).encode()
        self._history.append((t, payload))
        self.pub.put(payload)

    def tick(self) -> None:
        pass

    def close(self) -> None:
        pass
