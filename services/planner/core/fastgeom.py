"""Compiled (numba) twins of the planner's geometric hot loops, bit-for-bit equal to the
pure-Python reference (DESIGN §4.5):

- `Area._contains1` / `Area._segment_from_inside` (same operations in the same order, so
  the same IEEE results);
- `dynamics.step` (heading wrapped like `math.remainder`, see `_wrap`);
- the *rule-following* part of `lawnmower.lawnmower`: the controller without its
  dead-end search. It walks a whole lane at once: on a lane, the rule goes straight and
  changes lane at the last spot J of the lane where the lane change is feasible (checked
  from the lane's end backwards, as `_Moves.turn_ahead` does), or, if there is none, at
  the lane's end turns the other way; just after a lane change it tries the three turns
  in the rule's order. When the rule meets a dead end it reports failure and the caller
  runs the reference search (which retraces the same path up to the dead end and then
  backtracks), so results are identical in every case.

`AVAILABLE` is False when numba cannot be imported: callers then use the reference code.
Compiled functions are cached on disk (numba `cache=True`); the first call in a fresh
checkout compiles them (a few seconds), `warm_up()` does it eagerly.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

try:  # pragma: no cover - exercised by the import itself
    from numba import njit

    AVAILABLE = True
except ImportError:  # pragma: no cover - numba is a dependency; keep the reference path
    AVAILABLE = False

    def njit(*args: Any, **kwargs: Any) -> Any:  # type: ignore[no-redef]
        def deco(f: Any) -> Any:
            return f
        return deco(args[0]) if args and callable(args[0]) else deco

PI = math.pi
TWO_PI = 2.0 * math.pi
LANE = 0
CROSS = 1


@njit(cache=True, nogil=True)
def _wrap(x: float) -> float:
    """`math.remainder(x, TWO_PI)` for |x| <= 3π: x, x − 2π or x + 2π. Exact: the result
    of x ∓ TWO_PI is representable (Sterbenz), and the ties |x| = TWO_PI/2 keep x, as the
    round-half-even quotient of `math.remainder` does."""
    if x > PI:
        return x - TWO_PI
    if x < -PI:
        return x + TWO_PI
    return x


@njit(cache=True, nogil=True)
def _contains1(edges: np.ndarray, tol: float, x: float, y: float) -> bool:
    """`Area._contains1`. edges (k, 7): px, py, qx, qy, ex, ey, e2."""
    inside = False
    k = edges.shape[0]
    for i in range(k):
        px = edges[i, 0]
        py = edges[i, 1]
        qy = edges[i, 3]
        if (py > y) != (qy > y):
            if x < px + (y - py) * edges[i, 4] / edges[i, 5]:
                inside = not inside
    if inside:
        return True
    tol2 = tol * tol
    for i in range(k):
        px = edges[i, 0]
        py = edges[i, 1]
        ex = edges[i, 4]
        ey = edges[i, 5]
        dx = x - px
        dy = y - py
        t = (dx * ex + dy * ey) / edges[i, 6]
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
        rx = dx - t * ex
        ry = dy - t * ey
        if rx * rx + ry * ry <= tol2:
            return True
    return False


@njit(cache=True, nogil=True)
def _segment_from_inside(edges: np.ndarray, bb: np.ndarray, verts: np.ndarray, tol: float,
                         ax: float, ay: float, bx: float, by: float) -> bool:
    """`Area._segment_from_inside` (start known inside). bb (k, 4): x0, x1, y0, y1 of each
    edge inflated by tol; verts (k, 2)."""
    if not _contains1(edges, tol, bx, by):
        return False
    dx = bx - ax
    dy = by - ay
    d2 = dx * dx + dy * dy
    if d2 == 0.0:
        return True
    dn = math.sqrt(d2)
    k = edges.shape[0]
    ts = np.empty(3 * k + 2)
    nt = 0
    if ax <= bx:
        sx0, sx1 = ax, bx
    else:
        sx0, sx1 = bx, ax
    if ay <= by:
        sy0, sy1 = ay, by
    else:
        sy0, sy1 = by, ay
    for i in range(k):
        if bb[i, 1] < sx0 or bb[i, 0] > sx1 or bb[i, 3] < sy0 or bb[i, 2] > sy1:
            continue
        px = edges[i, 0]
        py = edges[i, 1]
        qx = edges[i, 2]
        qy = edges[i, 3]
        ex = edges[i, 4]
        ey = edges[i, 5]
        e2 = edges[i, 6]
        wx = px - ax
        wy = py - ay
        den = dx * ey - dy * ex
        if abs(den) > 1e-12 * dn * math.sqrt(e2):
            t = (wx * ey - wy * ex) / den
            u = (wx * dy - wy * dx) / den
            en = math.sqrt(e2)
            if -tol / dn <= t and t <= 1.0 + tol / dn and -tol / en <= u \
                    and u <= 1.0 + tol / en:
                ts[nt] = t
                nt += 1
        else:
            if abs(wx * dy - wy * dx) / dn <= tol:
                ts[nt] = (wx * dx + wy * dy) / d2
                ts[nt + 1] = ((qx - ax) * dx + (qy - ay) * dy) / d2
                nt += 2
    if nt == 0:
        return True
    tol2 = tol * tol
    for i in range(verts.shape[0]):
        vx = verts[i, 0]
        vy = verts[i, 1]
        t = ((vx - ax) * dx + (vy - ay) * dy) / d2
        if 0.0 <= t and t <= 1.0:
            rx = vx - ax - t * dx
            ry = vy - ay - t * dy
            if rx * rx + ry * ry <= tol2:
                ts[nt] = t
                nt += 1
    for i in range(nt):          # clamp, then insertion sort (a handful of values)
        t = min(1.0, max(0.0, ts[i]))
        j = i
        while j > 0 and ts[j - 1] > t:
            ts[j] = ts[j - 1]
            j -= 1
        ts[j] = t
    ts[nt] = 1.0
    prev = 0.0
    for i in range(nt + 1):
        t = ts[i]
        if t - prev > 1e-12:
            m = 0.5 * (prev + t)
            if not _contains1(edges, tol, ax + m * dx, ay + m * dy):
                return False
            prev = t
    return True


@njit(cache=True, nogil=True)
def moves(edges: np.ndarray, bb: np.ndarray, verts: np.ndarray, tol: float, h: float,
          n: float, e: float, actions: np.ndarray, step_len: float,
          out: np.ndarray) -> int:
    """Feasible moves from state (h, n, e) (`Area.segment_inside`, start checked too):
    writes rows (action index, heading, north, east) to out (len(actions), 4) in action
    order; returns their count."""
    if not _contains1(edges, tol, n, e):
        return 0
    c = 0
    for i in range(actions.shape[0]):
        h2 = _wrap(h + actions[i])
        n2 = n + step_len * math.cos(h2)
        e2 = e + step_len * math.sin(h2)
        if _segment_from_inside(edges, bb, verts, tol, n, e, n2, e2):
            out[c, 0] = i
            out[c, 1] = h2
            out[c, 2] = n2
            out[c, 3] = e2
            c += 1
    return c


@njit(cache=True, nogil=True)
def rule_lawnmower(edges: np.ndarray, bb: np.ndarray, verts: np.ndarray, tol: float,
                   h0: float, n0: float, e0: float, n_steps: int, side: int, a0: float,
                   ap: float, am: float, step_len: float, lane_cap: int,
                   out: np.ndarray) -> int:
    """The rule-following lawnmower from (h0, n0, e0) (inside), `n_steps` states into out
    (n_steps, 3) [heading, north, east]. Returns n_steps, or −1 at a dead end of the rule
    (the caller then runs the reference search). lane_cap bounds a lane's length (a lane
    longer than that also returns −1)."""
    lane = np.empty((lane_cap + 1, 3))
    h = h0
    n = n0
    e = e0
    q = 0
    mode = LANE
    w = side
    t = 0
    count = 0
    while count < n_steps:
        if mode == LANE:
            side_q = 1 if w > 0 else 3
            sg = 1 if (q + 1) % 4 == side_q else -1
            a_s = ap if sg > 0 else am
            a_o = am if sg > 0 else ap
            lane[0, 0] = h
            lane[0, 1] = n
            lane[0, 2] = e
            m = 0
            while True:
                hh = _wrap(lane[m, 0] + a0)
                nn = lane[m, 1] + step_len * math.cos(hh)
                ee = lane[m, 2] + step_len * math.sin(hh)
                if not _segment_from_inside(edges, bb, verts, tol, lane[m, 1], lane[m, 2],
                                            nn, ee):
                    break
                if m == lane_cap:
                    return -1
                m += 1
                lane[m, 0] = hh
                lane[m, 1] = nn
                lane[m, 2] = ee
            jt = -1
            th = 0.0
            tn = 0.0
            te = 0.0
            for j in range(m, -1, -1):
                hh = _wrap(lane[j, 0] + a_s)
                nn = lane[j, 1] + step_len * math.cos(hh)
                ee = lane[j, 2] + step_len * math.sin(hh)
                if _segment_from_inside(edges, bb, verts, tol, lane[j, 1], lane[j, 2],
                                        nn, ee):
                    jt = j
                    th = hh
                    tn = nn
                    te = ee
                    break
            if jt < 0:   # no lane change anywhere: to the lane's end, turn the other way
                hh = _wrap(lane[m, 0] + a_o)
                nn = lane[m, 1] + step_len * math.cos(hh)
                ee = lane[m, 2] + step_len * math.sin(hh)
                if not _segment_from_inside(edges, bb, verts, tol, lane[m, 1], lane[m, 2],
                                            nn, ee):
                    for j in range(1, m + 1):
                        if count == n_steps:
                            return count
                        out[count, 0] = lane[j, 0]
                        out[count, 1] = lane[j, 1]
                        out[count, 2] = lane[j, 2]
                        count += 1
                    return count if count == n_steps else -1
                jt = m
                th = hh
                tn = nn
                te = ee
                q = (q - sg) % 4
                w = -w
                t = -sg
            else:
                q = (q + sg) % 4
                t = sg
            for j in range(1, jt + 1):
                if count == n_steps:
                    return count
                out[count, 0] = lane[j, 0]
                out[count, 1] = lane[j, 1]
                out[count, 2] = lane[j, 2]
                count += 1
            if count == n_steps:
                return count
            h = th
            n = tn
            e = te
            out[count, 0] = h
            out[count, 1] = n
            out[count, 2] = e
            count += 1
            mode = CROSS
        else:
            # just after a lane change: turn t (reversed lane), straight, turn −t
            a_t = ap if t > 0 else am
            a_u = am if t > 0 else ap
            hh = _wrap(h + a_t)
            nn = n + step_len * math.cos(hh)
            ee = e + step_len * math.sin(hh)
            if _segment_from_inside(edges, bb, verts, tol, n, e, nn, ee):
                q = (q + t) % 4
                mode = LANE
            else:
                hh = _wrap(h + a0)
                nn = n + step_len * math.cos(hh)
                ee = e + step_len * math.sin(hh)
                if not _segment_from_inside(edges, bb, verts, tol, n, e, nn, ee):
                    hh = _wrap(h + a_u)
                    nn = n + step_len * math.cos(hh)
                    ee = e + step_len * math.sin(hh)
                    if not _segment_from_inside(edges, bb, verts, tol, n, e, nn, ee):
                        return -1
                    q = (q - t) % 4
                    mode = LANE
                    w = -w
                    t = 0
            h = hh
            n = nn
            e = ee
            out[count, 0] = h
            out[count, 1] = n
            out[count, 2] = e
            count += 1
    return count


@njit(cache=True, nogil=True)
def _move(edges: np.ndarray, bb: np.ndarray, verts: np.ndarray, tol: float, h: float,
          n: float, e: float, a: float, step_len: float, nxt: np.ndarray) -> bool:
    """`dynamics.step` by action a into nxt (3,); True when the move is feasible."""
    hh = _wrap(h + a)
    nn = n + step_len * math.cos(hh)
    ee = e + step_len * math.sin(hh)
    nxt[0] = hh
    nxt[1] = nn
    nxt[2] = ee
    return _segment_from_inside(edges, bb, verts, tol, n, e, nn, ee)


@njit(cache=True, nogil=True)
def _turn_ahead(edges: np.ndarray, bb: np.ndarray, verts: np.ndarray, tol: float, h: float,
                n: float, e: float, a0: float, a_turn: float, step_len: float,
                lane: np.ndarray) -> bool:
    """`_Moves.turn_ahead`: is the turn feasible at (h, n, e) or further along its lane?
    lane: scratch (lane_cap + 1, 3)."""
    lane[0, 0] = h
    lane[0, 1] = n
    lane[0, 2] = e
    nxt = np.empty(3)
    m = 0
    while m + 1 < lane.shape[0] and _move(edges, bb, verts, tol, lane[m, 0], lane[m, 1],
                                          lane[m, 2], a0, step_len, nxt):
        m += 1
        lane[m, 0] = nxt[0]
        lane[m, 1] = nxt[1]
        lane[m, 2] = nxt[2]
    for j in range(m, -1, -1):
        if _move(edges, bb, verts, tol, lane[j, 0], lane[j, 1], lane[j, 2], a_turn, step_len,
                 nxt):
            return True
    return False


@njit(cache=True, nogil=True)
def _cand(cands: np.ndarray, k: int, sign: int, i: int, j: int, q: int, mode: int, w: int,
          t: int) -> None:
    """Row k of cands: the move `sign` from lattice (i, j, q) into controller mode/w/t
    (`lawnmower._rule`: q2 = (q + sign) mod 4, one step along heading q2)."""
    q2 = (q + sign) % 4
    cands[k, 0] = sign
    cands[k, 1] = i + (1 if q2 == 0 else (-1 if q2 == 2 else 0))
    cands[k, 2] = j + (1 if q2 == 1 else (-1 if q2 == 3 else 0))
    cands[k, 3] = q2
    cands[k, 4] = mode
    cands[k, 5] = w
    cands[k, 6] = t


@njit(cache=True, nogil=True)
def _ordered(edges: np.ndarray, bb: np.ndarray, verts: np.ndarray, tol: float,
             ctrl: np.ndarray, st: np.ndarray, acts: np.ndarray, step_len: float,
             lane: np.ndarray, cands: np.ndarray) -> None:
    """`lawnmower._ordered`: the 3 moves of controller ctrl (i, j, q, mode, w, t) at state
    st (3,) in preference order, into cands (3, 7): sign, i, j, q, mode, w, t.
    acts: the actions of turn signs 0, +1, −1 at indices 0, 1, 2."""
    i = ctrl[0]
    j = ctrl[1]
    q = ctrl[2]
    mode = ctrl[3]
    w = ctrl[4]
    t = ctrl[5]
    if mode == LANE:
        side_q = 1 if w > 0 else 3
        s = 1 if (q + 1) % 4 == side_q else -1
        _cand(cands, 0, 0, i, j, q, LANE, w, 0)
        _cand(cands, 1, s, i, j, q, CROSS, w, s)
        _cand(cands, 2, -s, i, j, q, CROSS, -w, -s)
    else:
        _cand(cands, 0, t, i, j, q, LANE, w, 0)
        _cand(cands, 1, 0, i, j, q, CROSS, w, t)
        _cand(cands, 2, -t, i, j, q, LANE, -w, 0)
    if mode == LANE:
        nxt = np.empty(3)
        if _move(edges, bb, verts, tol, st[0], st[1], st[2], acts[0], step_len, nxt):
            a_s = acts[1] if cands[1, 0] > 0 else acts[2]
            if not _turn_ahead(edges, bb, verts, tol, nxt[0], nxt[1], nxt[2], acts[0], a_s,
                               step_len, lane):
                for c in range(7):
                    x = cands[0, c]
                    cands[0, c] = cands[1, c]
                    cands[1, c] = x


@njit(cache=True, nogil=True)
def search_lawnmower(edges: np.ndarray, bb: np.ndarray, verts: np.ndarray, tol: float,
                     h0: float, n0: float, e0: float, n_steps: int, side: int, a0: float,
                     ap: float, am: float, step_len: float, lane_cap: int, cap: int,
                     fail: np.ndarray, off: int, out: np.ndarray) -> int:
    """The reference's backtracking search (`lawnmower._search` after its rule pass), from
    (h0, n0, e0) (inside): the path into out (n_steps, 3); returns its length. fail: the
    dead-end memo over lattice (i + off, j + off, q) (shared by the two sides of a pair;
    entries >= 2**62 mean none). Returns −2 if a lattice index falls outside the memo
    (impossible inside a bounded area with off >= lane_cap; the caller then runs the
    reference)."""
    acts = np.array([a0, ap, am])
    lane = np.empty((lane_cap + 1, 3))
    depth_max = n_steps + 1
    ctrl = np.zeros((depth_max, 6), dtype=np.int64)
    cands = np.zeros((depth_max, 3, 7), dtype=np.int64)
    nxi = np.zeros(depth_max, dtype=np.int64)
    st = np.empty((depth_max, 3))
    nxt = np.empty(3)
    ctrl[0, 4] = side
    st[0, 0] = h0
    st[0, 1] = n0
    st[0, 2] = e0
    _ordered(edges, bb, verts, tol, ctrl[0], st[0], acts, step_len, lane, cands[0])
    top = 0               # frames 0..top; path = states of frames 1..top
    best_len = 0
    expansions = 0
    while top >= 0:
        if top >= n_steps:
            for k in range(n_steps):
                out[k, 0] = st[k + 1, 0]
                out[k, 1] = st[k + 1, 1]
                out[k, 2] = st[k + 1, 2]
            return n_steps
        remaining = n_steps - top
        advanced = False
        while nxi[top] < 3:
            c = nxi[top]
            nxi[top] += 1
            ci = cands[top, c, 1] + off
            cj = cands[top, c, 2] + off
            cq = cands[top, c, 3]
            if ci < 0 or cj < 0 or ci >= fail.shape[0] or cj >= fail.shape[1]:
                return -2
            if fail[ci, cj, cq] <= remaining - 1:
                continue
            sgn = cands[top, c, 0]
            a = acts[0] if sgn == 0 else (acts[1] if sgn > 0 else acts[2])
            if not _move(edges, bb, verts, tol, st[top, 0], st[top, 1], st[top, 2], a,
                         step_len, nxt):
                continue
            nt = top + 1
            for k in range(6):
                ctrl[nt, k] = cands[top, c, k + 1]
            st[nt, 0] = nxt[0]
            st[nt, 1] = nxt[1]
            st[nt, 2] = nxt[2]
            nxi[nt] = 0
            _ordered(edges, bb, verts, tol, ctrl[nt], st[nt], acts, step_len, lane,
                     cands[nt])
            top = nt
            expansions += 1
            advanced = True
            break
        if not advanced:
            ki = ctrl[top, 0] + off
            kj = ctrl[top, 1] + off
            kq = ctrl[top, 2]
            if ki < 0 or kj < 0 or ki >= fail.shape[0] or kj >= fail.shape[1]:
                return -2
            if remaining < fail[ki, kj, kq]:
                fail[ki, kj, kq] = remaining
            if top > best_len:
                best_len = top
                for k in range(top):
                    out[k, 0] = st[k + 1, 0]
                    out[k, 1] = st[k + 1, 1]
                    out[k, 2] = st[k + 1, 2]
            top -= 1
        if expansions > cap:
            break
    if top > best_len:
        best_len = top
        for k in range(top):
            out[k, 0] = st[k + 1, 0]
            out[k, 1] = st[k + 1, 1]
            out[k, 2] = st[k + 1, 2]
    return best_len


@njit(cache=True, nogil=True)
def lawnmower_pair(edges: np.ndarray, bb: np.ndarray, verts: np.ndarray, tol: float,
                   h0: float, n0: float, e0: float, n_steps: int, a0: float, ap: float,
                   am: float, step_len: float, lane_cap: int, cap: int, out: np.ndarray,
                   pts: np.ndarray, lens: np.ndarray) -> bool:
    """`lawnmower.lawnmower_pair` from (h0, n0, e0): side 0 starboard, 1 port, each the
    rule (`rule_lawnmower`) or, at its dead end, the search (`search_lawnmower`) with the
    dead-end memo shared by the sides. Writes out (2, n_steps, 3) [heading, north, east],
    pts (2, n_steps, 2) [north, east] and lens (2,); False if the caller must run the
    reference instead (see `search_lawnmower`)."""
    lens[0] = 0
    lens[1] = 0
    if n_steps <= 0 or not _contains1(edges, tol, n0, e0):
        return True
    off = lane_cap + 1
    fail = np.empty((0, 0, 4), dtype=np.int64)
    for k in range(2):
        side = 1 if k == 0 else -1
        got = rule_lawnmower(edges, bb, verts, tol, h0, n0, e0, n_steps, side, a0, ap, am,
                             step_len, lane_cap, out[k])
        if got != n_steps:
            if fail.shape[0] == 0:
                fail = np.full((2 * off + 1, 2 * off + 1, 4), 1 << 60, dtype=np.int64)
            got = search_lawnmower(edges, bb, verts, tol, h0, n0, e0, n_steps, side, a0, ap,
                                   am, step_len, lane_cap, cap, fail, off, out[k])
            if got < 0:
                return False
        lens[k] = got
        for i in range(got):
            pts[k, i, 0] = out[k, i, 1]
            pts[k, i, 1] = out[k, i, 2]
    return True


class AreaArrays:
    """An `Area` as the arrays the kernels take (edges, inflated edge boxes, vertices),
    plus a bound on a lane's length (steps) for `rule_lawnmower`."""

    __slots__ = ("edges", "bb", "verts", "tol", "diameter")

    def __init__(self, area: Any) -> None:
        self.edges = np.array(area._edges, dtype=float).reshape(-1, 7)
        self.bb = np.array([b[1:] for b in area._edges_bb], dtype=float).reshape(-1, 4)
        self.verts = np.array(area._verts, dtype=float).reshape(-1, 2)
        self.tol = float(area.tol)
        n0, e0, n1, e1 = area.bbox
        self.diameter = math.hypot(n1 - n0, e1 - e0) + 2.0 * self.tol

    def lane_cap(self, step_len: float) -> int:
        return int(self.diameter / step_len) + 2


def area_arrays(area: Any) -> AreaArrays:
    """The (cached on the object) kernel arrays of an `Area`."""
    got = area.__dict__.get("_kernel_arrays")
    if got is None:
        got = AreaArrays(area)
        area.__dict__["_kernel_arrays"] = got
    return got


def warm_up() -> None:
    """Compile (or load from the disk cache) every kernel now."""
    if not AVAILABLE:
        return
    sq = [(0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 1.0), (0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0),
          (1.0, 1.0, 1.0, 0.0, 0.0, -1.0, 1.0), (1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0)]
    edges = np.array(sq)
    bb = np.array([[min(a[0], a[2]), max(a[0], a[2]), min(a[1], a[3]), max(a[1], a[3])]
                   for a in sq])
    verts = edges[:, :2].copy()
    out = np.empty((7, 4))
    moves(edges, bb, verts, 1e-9, 0.0, 0.5, 0.5, np.array([0.0, 0.5]), 0.1, out)
    rule_lawnmower(edges, bb, verts, 1e-9, 0.0, 0.05, 0.05, 3, 1, 0.0, PI / 2, -PI / 2, 0.3,
                   8, np.empty((3, 3)))
    fail = np.full((21, 21, 4), 1 << 60, dtype=np.int64)
    search_lawnmower(edges, bb, verts, 1e-9, 0.0, 0.05, 0.05, 3, 1, 0.0, PI / 2, -PI / 2,
                     0.3, 8, 1000, fail, 10, np.empty((3, 3)))
    lawnmower_pair(edges, bb, verts, 1e-9, 0.0, 0.05, 0.05, 3, 0.0, PI / 2, -PI / 2, 0.3, 8,
                   1000, np.empty((2, 3, 3)), np.empty((2, 3, 2)), np.zeros(2, dtype=np.int64))
