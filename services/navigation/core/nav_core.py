"""Navigation core: the sounder's beam ranges (a 4-beam DVL's, a single beam's) + navigation
solution → lake-bed soundings.

Pure (no bus, no clock): navigation solutions and pings are passed in with their vehicle
times. The beam geometry (docs/CONVENTIONS.md, `domain.geometry`), the pose at a ping's time,
a ping's wait for its nav and the per-beam quality checks (the first failing reason counted,
`BEAM_REASONS`; a ping of fewer than 3 beams gets the jump test instead of the disagreement
test) are docs/design.md §4.2. Other counters: per ping `pings`, `pending` (waited
for a nav), `no_pose`; per nav `nav`, `nav_rejected` (non-finite), `nav_out_of_order`;
output `soundings`.
"""

from __future__ import annotations

import math
import statistics
from bisect import bisect_left, insort
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from domain.geometry import DEFAULT_AZIMUTHS_DEG, DEFAULT_JANUS_DEG, beam_vectors_body, wrap_angle

FloatArray = NDArray[np.float64]
Soundings = tuple[FloatArray, FloatArray, NDArray[np.uint8]]

BEAM_REASONS = ("invalid_flag", "non_finite", "out_of_range", "stuck", "bad_depth",
                "disagreement", "jump")
COUNTER_NAMES = ("nav", "nav_rejected", "nav_out_of_order", "pings", "pending", "no_pose",
                 "soundings") + BEAM_REASONS

#: in a mission a ping waits this long (vehicle s) for the nav of its time: nav and DVL
#: arrive on two keys whose relative order the bus does not guarantee
MAX_WAIT_S = 5.0


def no_soundings() -> Soundings:
    return np.empty((0, 2)), np.empty(0), np.empty(0, dtype=np.uint8)


class NavigationCore:
    """Turns DVL pings into soundings using a short buffer of navigation solutions.

    janus_deg, azimuths_deg: beam geometry (degrees). min_range, max_range: accepted slant
    ranges (m). max_beam_disagreement (fraction) and disagreement_floor_m (m): the beam
    disagreement test (docs/design.md §4.2). stuck_pings: repeats that mark a beam stuck
    (0: never). max_nav_gap_s: the longest interval between two solutions to interpolate
    across (s). nav_buffer_s: how much navigation history to keep (s). max_wait_s: how long
    a ping newer than the latest solution may wait for the next one (s; 0 = never wait).
    jump_window_s, jump_min: a ping of fewer than 3 beams has no disagreement test; each of
    its soundings is tested against the median depth of the soundings such pings gave in the
    last jump_window_s (s), when there are at least jump_min, with the same tolerance.
    """

    def __init__(self, janus_deg: float = DEFAULT_JANUS_DEG,
                 azimuths_deg: Sequence[float] = DEFAULT_AZIMUTHS_DEG,
                 min_range: float = 0.5, max_range: float = 80.0,
                 max_beam_disagreement: float = 0.5, disagreement_floor_m: float = 3.0,
                 stuck_pings: int = 10, max_nav_gap_s: float = 1.0,
                 nav_buffer_s: float = 30.0, max_wait_s: float = 0.5,
                 jump_window_s: float = 2.0, jump_min: int = 3) -> None:
        if not 0 <= min_range < max_range:
            raise ValueError(f"need 0 <= min_range < max_range, got {min_range}, {max_range}")
        self.janus_deg = float(janus_deg)
        self.azimuths_deg = tuple(float(a) for a in azimuths_deg)
        self.nb = len(self.azimuths_deg)
        if self.nb > 255:
            raise ValueError("at most 255 beams")
        self._body = [tuple(map(float, row))
                      for row in beam_vectors_body(self.janus_deg, self.azimuths_deg)]
        self.min_range = float(min_range)
        self.max_range = float(max_range)
        self.max_beam_disagreement = float(max_beam_disagreement)
        self.disagreement_floor_m = float(disagreement_floor_m)
        self.stuck_pings = int(stuck_pings)
        self.max_nav_gap_s = float(max_nav_gap_s)
        self.nav_buffer_s = float(nav_buffer_s)
        self.max_wait_s = float(max_wait_s)
        self.counters: dict[str, int] = {k: 0 for k in COUNTER_NAMES}
        self._nav_t: list[float] = []
        self._nav: list[tuple[float, float, float, float, float, float, float]] = []
        self._pending: deque[tuple[float, Any, Any, Any, Any, Any]] = deque()
        self._stuck_last = [math.nan] * self.nb
        self._stuck_run = [0] * self.nb
        self.jump_window_s = float(jump_window_s)
        self.jump_min = int(jump_min)
        self._recent: deque[tuple[float, float]] = deque()   # (t, depth) for the jump test

    # ------------------------------------------------------------------ navigation
    def on_nav(self, t: float, north: float, east: float, depth: float, heading: float,
               pitch: float, roll: float, speed: float = 0.0
               ) -> list[tuple[float, Any, Soundings | None]]:
        """Add a navigation solution (t s; m; rad; m/s).

        Returns the pings that were waiting for it, as (t, tag, soundings or None) in time
        order — usually an empty list (pings normally arrive after the nav of their time).
        """
        vals = (float(north), float(east), float(depth), float(heading), float(pitch),
                float(roll), float(speed))
        t = float(t)
        if not (math.isfinite(t) and all(math.isfinite(v) for v in vals)):
            self.counters["nav_rejected"] += 1
            return []
        self.counters["nav"] += 1
        ts = self._nav_t
        if not ts or t > ts[-1]:
            ts.append(t)
            self._nav.append(vals)
        elif t == ts[-1]:
            self._nav[-1] = vals
        else:
            self.counters["nav_out_of_order"] += 1
            i = bisect_left(ts, t)
            if ts[i] == t:
                self._nav[i] = vals
            else:
                insort(ts, t)
                self._nav.insert(i, vals)
        # prune old history (in chunks, keeping at least two solutions)
        if len(ts) > 64 and ts[-1] - ts[32] > self.nav_buffer_s:
            k = bisect_left(ts, ts[-1] - self.nav_buffer_s)
            k = min(k, len(ts) - 2)
            del ts[:k]
            del self._nav[:k]
        return self._release()

    def _release(self) -> list[tuple[float, Any, Soundings | None]]:
        out: list[tuple[float, Any, Soundings | None]] = []
        while self._pending and self._pending[0][0] <= self._nav_t[-1]:
            tp, ranges, valid, tag, janus, az = self._pending.popleft()
            pose = self.pose_at(tp)
            if pose is None:
                self.counters["no_pose"] += 1
            out.append((tp, tag, None if pose is None
                        else self._process(tp, pose, ranges, valid, janus, az)))
        return out

    def expire_pending(self, t_now: float) -> list[tuple[float, Any, None]]:
        """Drop (and count as no_pose) waiting pings older than t_now - max_wait_s."""
        out: list[tuple[float, Any, None]] = []
        while self._pending and self._pending[0][0] < t_now - self.max_wait_s:
            tp, _, _, tag, _, _ = self._pending.popleft()
            self.counters["no_pose"] += 1
            out.append((tp, tag, None))
        return out

    def pose_at(self, t: float) -> tuple[float, float, float, float, float, float] | None:
        """The interpolated pose (north, east, depth, heading, pitch, roll) at t, or None."""
        ts = self._nav_t
        if not ts:
            return None
        i = bisect_left(ts, t)
        if i < len(ts) and ts[i] == t:
            return self._nav[i][:6]
        if i == 0 or i == len(ts):
            return None
        t0, t1 = ts[i - 1], ts[i]
        if t1 - t0 > self.max_nav_gap_s:
            return None
        a = self._nav[i - 1]
        b = self._nav[i]
        w = (t - t0) / (t1 - t0)
        return (a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]),
                a[3] + w * wrap_angle(b[3] - a[3]), a[4] + w * (b[4] - a[4]),
                a[5] + w * (b[5] - a[5]))

    # ------------------------------------------------------------------ pings
    def on_dvl(self, t: float, ranges: ArrayLike, valid: ArrayLike, tag: Any = None,
               janus_deg: float | None = None, azimuths_deg: Sequence[float] | None = None
               ) -> Soundings | None:
        """One ping at vehicle time t: ranges (nb,) m, valid (nb,) flags (nb: the core's, or
        that of azimuths_deg when given).

        Returns (points (k, 2) north/east m, depths (k,) m, beams (k,) uint8) — possibly
        empty when every beam fails a check — or None when there is no pose for t (counted
        as no_pose) or the ping waits for a newer nav (counted as pending; it is then
        returned later by `on_nav`, with `tag`). janus_deg/azimuths_deg override the
        geometry for this ping (as carried by the DVL message).
        """
        self.counters["pings"] += 1
        t = float(t)
        if self._pending:
            self.expire_pending(t)
        ts = self._nav_t
        if ts and t > ts[-1] and self.max_wait_s > 0 and t - ts[-1] <= self.max_wait_s \
                + self.max_nav_gap_s:
            self.counters["pending"] += 1
            self._pending.append((t, ranges, valid, tag, janus_deg, azimuths_deg))
            return None
        pose = self.pose_at(t)
        if pose is None:
            self.counters["no_pose"] += 1
            return None
        return self._process(t, pose, ranges, valid, janus_deg, azimuths_deg)

    def _geometry(self, janus_deg: float | None, azimuths_deg: Sequence[float] | None
                  ) -> list[tuple[float, ...]]:
        if janus_deg is None and azimuths_deg is None:
            return self._body
        j = self.janus_deg if janus_deg is None else float(janus_deg)
        az = self.azimuths_deg if azimuths_deg is None else tuple(azimuths_deg)
        return [tuple(map(float, row)) for row in beam_vectors_body(j, az)]

    def _process(self, t: float, pose: tuple[float, float, float, float, float, float],
                 ranges: Any, valid: Any, janus_deg: float | None,
                 azimuths_deg: Sequence[float] | None) -> Soundings:
        body = self._geometry(janus_deg, azimuths_deg)
        nb = len(body)
        try:
            rl = [float(x) for x in np.asarray(ranges, dtype=float).reshape(nb)]
            vl = [bool(x) for x in np.asarray(valid).reshape(nb)]
        except (ValueError, TypeError):
            self.counters["non_finite"] += nb
            return no_soundings()
        if nb > len(self._stuck_run):
            grow = nb - len(self._stuck_run)
            self._stuck_last += [math.nan] * grow
            self._stuck_run += [0] * grow
        n, e, d, h, p, r = pose
        ch, sh = math.cos(h), math.sin(h)
        cp, sp = math.cos(p), math.sin(p)
        cr, sr = math.cos(r), math.sin(r)
        r00, r01, r02 = ch * cp, ch * sp * sr - sh * cr, ch * sp * cr + sh * sr
        r10, r11, r12 = sh * cp, sh * sp * sr + ch * cr, sh * sp * cr - ch * sr
        r20, r21, r22 = -sp, cp * sr, cp * cr
        c = self.counters
        kept: list[tuple[int, float, float, float]] = []
        lo, hi = self.min_range, self.max_range
        ns = self.stuck_pings
        for i in range(nb):
            if not vl[i]:
                c["invalid_flag"] += 1
                continue
            ri = rl[i]
            if not math.isfinite(ri):
                c["non_finite"] += 1
                continue
            if ri == self._stuck_last[i]:
                self._stuck_run[i] += 1
            else:
                self._stuck_last[i] = ri
                self._stuck_run[i] = 1
            if ri < lo or ri > hi:
                c["out_of_range"] += 1
                continue
            if ns > 0 and self._stuck_run[i] >= ns:
                c["stuck"] += 1
                continue
            bx, by, bz = body[i]
            pn = n + ri * (r00 * bx + r01 * by + r02 * bz)
            pe = e + ri * (r10 * bx + r11 * by + r12 * bz)
            pd = d + ri * (r20 * bx + r21 * by + r22 * bz)
            if not pd > 0:
                c["bad_depth"] += 1
                continue
            kept.append((i, pn, pe, pd))
        if len(kept) >= 3:
            med = statistics.median(k[3] for k in kept)
            tol = max(self.disagreement_floor_m, self.max_beam_disagreement * abs(med))
            good = [k for k in kept if abs(k[3] - med) <= tol]
            c["disagreement"] += len(kept) - len(good)
            kept = good
        elif nb < 3:
            kept = self._jump_test(t, kept)
        k = len(kept)
        c["soundings"] += k
        if k == 0:
            return no_soundings()
        pts = np.array([(q[1], q[2]) for q in kept], dtype=float)
        dep = np.array([q[3] for q in kept], dtype=float)
        beams = np.array([q[0] for q in kept], dtype=np.uint8)
        return pts, dep, beams

    def _jump_test(self, t: float, kept: list[tuple[int, float, float, float]]
                   ) -> list[tuple[int, float, float, float]]:
        """The soundings of a ping with too few beams for the disagreement test, without
        those off the recent soundings' median by more than the disagreement tolerance."""
        recent = self._recent
        while recent and recent[0][0] < t - self.jump_window_s:
            recent.popleft()
        if len(recent) >= self.jump_min:
            med = statistics.median(d for _, d in recent)
            tol = max(self.disagreement_floor_m, self.max_beam_disagreement * abs(med))
            good = [k for k in kept if abs(k[3] - med) <= tol]
            self.counters["jump"] += len(kept) - len(good)
            kept = good
        recent.extend((t, k[3]) for k in kept)
        return kept
