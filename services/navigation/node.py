"""Navigation node: nav + DVL ranges from the bus → soundings batches on the bus."""

from __future__ import annotations

from typing import Any

import numpy as np

from common.bus import Runtime
from proto import keys
from proto import messages as msg
from services.navigation.core import NavigationCore

# with no DVL ping for this long (vehicle time), a nav message alone advances the
# pipeline's clock with an empty, time-only batch (ping -1), so a dead DVL cannot stall
# the planner's wait for the mapping watermark
TIME_ONLY_AFTER_S = 1.0


class NavigationNode:
    def __init__(self, cfg: dict[str, Any]) -> None:
        sim = cfg["sim"]
        self.core = NavigationCore(janus_deg=sim["janus_deg"], azimuths_deg=sim["azimuths_deg"],
                                   max_range=sim["max_range"])
        self.vehicle = cfg["mission"]["vehicle"]
        self.vehicle_time: float | None = None
        self._last_out_t = -np.inf
        self._published = 0

    @property
    def counters(self) -> dict[str, int]:
        c = {f"qc.{k}": int(v) for k, v in self.core.counters.items()}
        c["soundings_published"] = self._published
        return c

    def start(self, rt: Runtime) -> None:
        self.rt = rt
        self.pub = rt.publisher(keys.soundings(self.vehicle))
        rt.subscribe(keys.nav(self.vehicle), self.on_nav)
        rt.subscribe(keys.dvl(self.vehicle), self.on_dvl)

    def on_nav(self, key: str, payload: bytes) -> None:
        n = self.rt.decode(msg.Nav, payload, key)
        if n is None:
            return
        self.vehicle_time = n.t
        released = self.core.on_nav(n.t, n.north, n.east, n.depth, n.heading, n.pitch, n.roll,
                                    n.speed)
        for t, ping, out in released:   # pings that waited for this nav
            self._publish_out(t, ping, out)
        if n.t - self._last_out_t > TIME_ONLY_AFTER_S:
            self._publish(n.t, -1, np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.uint8))

    def on_dvl(self, key: str, payload: bytes) -> None:
        d = self.rt.decode(msg.Dvl, payload, key)
        if d is None:
            return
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
        self.pub.put(msg.Soundings(t=t, ping=ping, points=np.asarray(pts, np.float64),
                                   depths=np.asarray(dep, np.float64),
                                   beams=np.asarray(beams, np.uint8)).encode())

    def tick(self) -> None:
        pass

    def close(self) -> None:
        pass
