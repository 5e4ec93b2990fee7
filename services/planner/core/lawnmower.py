"""The lawnmower pair behind the terminal reward B_l(s) (paper §VI-B, DESIGN §4.5).

From a state s with heading h, a lawnmower runs straight lanes parallel to h, one step
apart, stepping outward on one side. The pair is the two sides: index 0 steps to starboard
(its first turn is +90°, towards h + 90°), index 1 to port (first turn −90°). Each path goes
straight until the boundary forces the first turn, then U-turns towards its side.

Only the discrete dynamics are used, with the actions 0 and ±90° (which must be in the
action set): a U-turn is two ±90° steps of the same sign, the first one being the lane
change of one step, the second the first step of the reversed lane. Every state therefore
lies on the lattice s + step·(i·u + j·v), u = (cos h, sin h), v = (cos, sin)(h + 90°),
heading h + q·90°; lane j is the line of constant j.

The rule, in order of preference (a candidate is taken only if its segment is feasible):

- on a lane (heading ±u): straight on; else turn towards the sweep side w (lane change);
  else the sweep has met the far boundary: turn towards −w and sweep back (w ← −w);
- just after a lane change (heading ±v): turn again the same way (reversed lane, the
  classic U-turn); else keep going sideways (the lane there is blocked: skip it); else turn
  the other way (carry on in the old lane direction, one lane over) and sweep back.

Sweeping back retraces earlier lanes (still feasible, it just earns little): the pair is a
lower bound on the value-to-go, not a good path.

Dead ends: every rule state offers all three moves (0, ±90°), only in a different order,
so the rule is run as a depth-first search in that order with backtracking. It follows
the rule exactly until the rule would walk into a pocket with no way out within the
remaining steps; then it takes the latest alternative that has one. A memo of lattice
states known to have no continuation of r steps keeps this polynomial. If no 0/±90°
continuation of the requested length exists at all (e.g. s points into a corner), or a
safety cap on the search is hit, the path stops early: it is the longest prefix found,
so `len(path) < n_steps` means "no feasible lawnmower of that length from s".
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from common.area import Area
from services.planner.core.dynamics import State, step

LANE = 0
CROSS = 1
STARBOARD = 1
PORT = -1
_INF = 1 << 60

# controller state: (i, j, q, mode, w, t)
#   i, j  lattice indices (along u, along v); q heading index, heading = h + q·90°
#   mode  LANE or CROSS; w sweep direction (+1 towards +v, −1 towards −v)
#   t     sign of the pending second turn of a U-turn (CROSS only)
_Ctrl = tuple[int, int, int, int, int, int]
_DI = (1, 0, -1, 0)
_DJ = (0, 1, 0, -1)


def turn_actions(actions: Sequence[float]) -> tuple[float, float, float]:
    """The entries of `actions` (rad) equal to 0, +90° and −90° (within 1e-9 rad).

    Raises ValueError when one is missing: the lawnmower needs all three.
    """
    found: dict[int, float] = {}
    for a in actions:
        for key, target in ((0, 0.0), (1, math.pi / 2), (-1, -math.pi / 2)):
            if abs(a - target) <= 1e-9:
                found.setdefault(key, float(a))
    missing = [name for key, name in ((0, "0"), (1, "+90"), (-1, "-90")) if key not in found]
    if missing:
        raise ValueError(f"lawnmower needs actions 0, +90 and -90 deg; missing {missing}")
    return found[0], found[1], found[-1]


def _candidates(c: _Ctrl) -> list[tuple[int, _Ctrl]]:
    """Moves (turn sign in {0, +1, −1}, next controller state) in the rule's preference order."""
    i, j, q, mode, w, t = c

    def mv(sign: int, mode2: int, w2: int, t2: int) -> tuple[int, _Ctrl]:
        q2 = (q + sign) % 4
        return sign, (i + _DI[q2], j + _DJ[q2], q2, mode2, w2, t2)

    if mode == LANE:
        side_q = 1 if w > 0 else 3
        s = 1 if (q + 1) % 4 == side_q else -1      # the turn that points to side w
        return [mv(0, LANE, w, 0), mv(s, CROSS, w, s), mv(-s, CROSS, -w, -s)]
    return [mv(t, LANE, w, 0), mv(0, CROSS, w, t), mv(-t, LANE, -w, 0)]


def lawnmower(state: State, n_steps: int, area: Area, actions: Sequence[float],
              step_len: float, side: int, *,
              _feasible: dict[tuple[float, float, float, float], bool] | None = None,
              _fail: dict[tuple[int, int, int], int] | None = None,
              max_expansions: int | None = None) -> list[State]:
    """One lawnmower from `state` (excluded) for `n_steps` steps, stepping towards `side`.

    side: STARBOARD (+1, first turn +90°) or PORT (−1). Returns the states after `state`,
    exactly `n_steps` of them unless no feasible continuation exists (see module doc).
    """
    if side not in (STARBOARD, PORT):
        raise ValueError(f"side: expected +1 or -1, got {side!r}")
    if n_steps <= 0:
        return []
    a0, ap, am = turn_actions(actions)
    act = {0: a0, 1: ap, -1: am}
    feas = {} if _feasible is None else _feasible
    fail = {} if _fail is None else _fail
    cap = max_expansions if max_expansions is not None else 50 * n_steps + 1000
    seg_inside = area.segment_inside

    root: _Ctrl = (0, 0, 0, LANE, side, 0)
    path: list[State] = []
    # frame: [ctrl, state, candidates, next candidate index]
    stack: list[list] = [[root, state, _candidates(root), 0]]
    best: list[State] = []
    expansions = 0
    while stack:
        if len(path) >= n_steps:
            return path
        frame = stack[-1]
        ctrl, st, cands = frame[0], frame[1], frame[2]
        remaining = n_steps - len(path)
        advanced = False
        while frame[3] < len(cands):
            sign, nctrl = cands[frame[3]]
            frame[3] += 1
            key = (nctrl[0], nctrl[1], nctrl[2])
            if fail.get(key, _INF) <= remaining - 1:
                continue
            nxt = step(st, act[sign], step_len)
            fkey = (st[1], st[2], nxt[1], nxt[2])
            ok = feas.get(fkey)
            if ok is None:
                ok = seg_inside((st[1], st[2]), (nxt[1], nxt[2]))
                feas[fkey] = ok
            if not ok:
                continue
            path.append(nxt)
            stack.append([nctrl, nxt, _candidates(nctrl), 0])
            expansions += 1
            advanced = True
            break
        if not advanced:
            key = (ctrl[0], ctrl[1], ctrl[2])
            if remaining < fail.get(key, _INF):
                fail[key] = remaining
            if len(path) > len(best):
                best = list(path)
            stack.pop()
            if path:
                path.pop()
        if expansions > cap:
            break
    if len(path) > len(best):
        best = list(path)
    return best


def lawnmower_pair(state: State, n_steps: int, area: Area, actions: Sequence[float],
                   step_len: float) -> list[list[State]]:
    """The pair [starboard, port] of lawnmowers from `state` for `n_steps` steps each.

    Each path excludes `state` and has exactly `n_steps` states, or fewer when no feasible
    0/±90° continuation of that length exists (the longest prefix found; module doc).
    """
    feas: dict[tuple[float, float, float, float], bool] = {}
    fail: dict[tuple[int, int, int], int] = {}     # shared: same lattice for both sides
    return [lawnmower(state, n_steps, area, actions, step_len, s, _feasible=feas, _fail=fail)
            for s in (STARBOARD, PORT)]
