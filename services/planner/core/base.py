"""What every receding-horizon planner shares (paper §IV, §VI-D): its configuration,
budget and result, the per-area geometry caches, one epoch's evaluator, the incumbents.

Every planner answers `plan(root, k, mission_steps, objective, area, prev, rng, budget)` at
step k of an l-step mission with a `PlanResult`; the terms (n_k, V = J_n + B_l(s_n),
`lawnmower_value`, `remainder_value`), the incumbent rule and the states that cannot be
certified (−inf) are those of docs/design.md §4.5. Objective calls get the root as the first
prefix point (the paper's P_i includes p_0). The wall clock is read only through
`Budget.now`, so the core stays pure.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from domain.area import Area
from domain.kernels import wrap_angle
from services.planner.core import dynamics
from services.planner.core.dynamics import EMPTY_PATH, Path, State
from services.planner.core.lawnmower import Lawnmowers, turn_actions

NEG_INF = float("-inf")


class Objective(Protocol):
    """The path reward J (domain.objective)."""

    def path_value(self, points: NDArray[np.float64],
                   prefix: NDArray[np.float64] | None = None) -> float:
        """J of `points` (m, 2) [north, east], each point's reward computed with the
        earlier points of the path and all of `prefix` (p, 2) fantasized as samples."""
        ...


@dataclass(frozen=True)
class Budget:
    """Search budget: stop at `iterations`, or when `now()` passes `deadline` (absolute,
    in now()'s time base) or `seconds` after the start of `plan`, whichever comes first.
    At least one limit; the time limits need `now` (e.g. time.monotonic)."""

    iterations: int | None = 2000
    seconds: float | None = None
    deadline: float | None = None
    now: Callable[[], float] | None = None

    def __post_init__(self) -> None:
        if self.iterations is None and self.seconds is None and self.deadline is None:
            raise ValueError("Budget: give iterations, seconds or deadline")
        if self.iterations is not None and self.iterations < 0:
            raise ValueError(f"Budget.iterations: must be >= 0, got {self.iterations}")
        if (self.seconds is not None or self.deadline is not None) and self.now is None:
            raise ValueError("Budget: a time limit needs a `now` callable")


@dataclass
class PlanResult:
    """One planning epoch.

    path: the chosen short path, root excluded, n_k states (fewer only if the area leaves
    no feasible path); terminal: its continuation to the end of the mission (the best
    terminal lawnmower after the path, for the contingency); path + terminal is the full
    path whose value is `chosen_value`. `iterations`: MCTS iterations, paths evaluated by
    `exhaustive`, 0 for `lawnmower`. `horizon`: n_k. `complete`: path + terminal has all
    l − k states (False only when the root admits no feasible lawnmower continuation).
    """

    path: Path
    chosen_value: float
    remainder_value: float | None
    lawnmower_value: float
    terminal: Path
    iterations: int
    horizon: int = 0
    complete: bool = True

    @property
    def full(self) -> Path:
        """path + terminal."""
        return self.path + self.terminal

    def leads_to(self, root: State) -> bool:
        """Does the path's first state (the executed step) equal `root`?"""
        if len(self.path.states) == 0:
            return False
        h, n, e = self.path[0]
        return (abs(n - root[1]) <= 1e-6 and abs(e - root[2]) <= 1e-6
                and abs(wrap_angle(h - root[0])) <= 1e-9)


@dataclass(frozen=True)
class PlannerConfig:
    """Planner settings (mission file `[planner]`): horizon (steps), step (m), actions_deg,
    budget (default MCTS iterations), exploration C, deadline_s (kept for the node: used
    only when it passes a Budget with `now`)."""

    horizon: int = 5
    step: float = 30.0
    actions_deg: tuple[float, ...] = (-90.0, -45.0, -15.0, 0.0, 15.0, 45.0, 90.0)
    budget: int = 2000      # bench: median epoch ~0.5 s, value ~0.99 of the exhaustive optimum
    exploration: float = 0.7
    deadline_s: float | None = None

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon: must be >= 1, got {self.horizon}")
        if not self.step > 0:
            raise ValueError(f"step: must be > 0, got {self.step}")
        if self.budget < 0:
            raise ValueError(f"budget: must be >= 0, got {self.budget}")
        if self.exploration < 0:
            raise ValueError(f"exploration: must be >= 0, got {self.exploration}")
        turn_actions(self.actions)  # the lawnmower needs 0 and ±90°

    @property
    def actions(self) -> tuple[float, ...]:
        """Actions in radians, in the configured order."""
        return tuple(math.radians(a) for a in self.actions_deg)


class Geometry:
    """Objective-independent caches for one area, kept across epochs by the planner:
    `moves(s)`, the feasible moves from s [(action index, next state)] in action order, and
    `pair(s, steps)`, the lawnmower pair from s for `steps` steps (LRU caches)."""

    def __init__(self, area: Area, cfg: PlannerConfig) -> None:
        self.area = area
        self.actions = cfg.actions
        self.step_len = cfg.step
        # caches of functions that do not reference self: a Geometry is no reference cycle,
        # so a dropped one is freed at once (not by a later full gc pass over its caches)
        self.moves = functools.lru_cache(maxsize=20_000)(functools.partial(
            _moves, area.edges, area.tol, np.array(self.actions, dtype=float), self.step_len,
            np.empty((len(self.actions), 4))))
        self.pair = functools.lru_cache(maxsize=1024)(
            Lawnmowers(area, self.actions, self.step_len).paths)


def _moves(edges: NDArray[np.float64], tol: float, act: NDArray[np.float64], step_len: float,
           buf: NDArray[np.float64], s: State) -> list[tuple[int, State]]:
    c = dynamics.moves(edges, tol, s[0], s[1], s[2], act, step_len, buf)
    return [(int(i), State(h, n, e)) for i, h, n, e in buf[:c].tolist()]


class Evaluator:
    """Path values for one epoch: root, remaining steps L, horizon n, objective, caches."""

    def __init__(self, geom: Geometry, objective: Objective, root: State, remaining: int,
                 n: int) -> None:
        self.geom = geom
        self.objective = objective
        self.root = root
        self.remaining = remaining
        self.n = n
        self.root_pts = np.array([[root[1], root[2]]])

    def prefix(self, before: Path) -> NDArray[np.float64]:
        """The fantasized points (p, 2) before a path that follows `before`: the root,
        then before's points."""
        if len(before.points):
            return np.concatenate([self.root_pts, before.points])
        return self.root_pts

    def value(self, path: Path, before: Path = EMPTY_PATH) -> float:
        """J of `path` after the root and `before`."""
        return self.points_value(path.points, self.prefix(before))

    def points_value(self, pts: NDArray[np.float64], prefix: NDArray[np.float64]) -> float:
        """J of points (m, 2) after the prefix points (p, 2)."""
        if len(pts) == 0:
            return 0.0
        return float(self.objective.path_value(pts, prefix))

    def best_terminal(self, short: Path) -> tuple[float, Path, bool]:
        """Best of the lawnmower pair after `short` (from its end, or the root) for the
        remaining L − len(short) steps, valued after the short path's points.
        Returns (value, path, complete); prefers complete paths."""
        m = len(short.states)
        steps = self.remaining - m
        if steps <= 0:
            return 0.0, EMPTY_PATH, True
        end = State(*short.states[m - 1].tolist()) if m else self.root
        best: tuple[float, Path, bool] | None = None
        prefix = self.prefix(short)
        for p in self.geom.pair(end, steps):
            full = len(p.states) == steps
            if best is not None and best[2] and not full:
                continue
            v = self.points_value(p.points, prefix)
            if best is None or (full and not best[2]) or (full == best[2] and v > best[0]):
                best = (v, p, full)
        assert best is not None
        return best


@dataclass
class Candidate:
    """A full path as its short part (n states) and terminal, with its value V."""

    value: float
    short: Path
    terminal: Path

    @classmethod
    def split(cls, value: float, full: Path, n: int) -> Candidate:
        return cls(value, full[:n], full[n:])


class PlannerBase:
    """Shared machinery: config, geometry cache, incumbents, result assembly."""

    name = "base"
    terminal_reward = True
    #: flies the full path chosen at k = 0 unchanged (lawnmower, survey)
    commits = False

    def __init__(self, config: PlannerConfig | None = None) -> None:
        self.config = config or PlannerConfig()
        self._geom: Geometry | None = None

    @property
    def default_budget(self) -> Budget:
        return Budget(iterations=self.config.budget)

    def _evaluator(self, root: State, k: int, mission_steps: int, objective: Objective,
                   area: Area) -> Evaluator:
        if not 0 <= k < mission_steps:
            raise ValueError(f"step k={k} outside the mission [0, {mission_steps})")
        if self._geom is None or self._geom.area is not area:
            self._geom = Geometry(area, self.config)
        remaining = mission_steps - k
        return Evaluator(self._geom, objective, dynamics.as_state(root), remaining,
                         min(self.config.horizon, remaining))

    def _leaf_value(self, ev: Evaluator, short: Path) -> tuple[float, Path]:
        """V of a short path of n states: J_n + B_l(s_n) (−inf if B cannot be certified);
        without terminal reward J_n (terminal filled in at the end)."""
        jn = ev.value(short)
        if not self.terminal_reward:
            return jn, EMPTY_PATH
        b, term, complete = ev.best_terminal(short)
        if not complete:
            return NEG_INF, term
        return jn + b, term

    def fallback(self, root: State, k: int, mission_steps: int, objective: Objective,
                 area: Area, res: PlanResult) -> Path:
        """The full path from `root` the fallback statement (docs/guarantee.md §6) is about,
        given epoch k's result: `res.full` when the planner commits (it flies exactly that),
        else the best root lawnmower of B_l(s_k), what the planner can always fall back to."""
        if self.commits:
            return res.full
        ev = self._evaluator(root, k, mission_steps, objective, area)
        return ev.best_terminal(EMPTY_PATH)[1]

    def _root_lawnmower(self, ev: Evaluator) -> tuple[float, Candidate]:
        """B_l(s_k) (full value of the best root lawnmower) and it as a candidate."""
        b, lm, _ = ev.best_terminal(EMPTY_PATH)
        return b, Candidate.split(b if self.terminal_reward else ev.value(lm[:ev.n]), lm, ev.n)

    def _committed(self, root: State, k: int, mission_steps: int, objective: Objective,
                   area: Area, prev: PlanResult | None
                   ) -> tuple[Evaluator, float, Candidate, PlanResult | None]:
        """For the planners that fly a path fixed at k = 0 (lawnmower, survey): the evaluator,
        B_l(s_k), the root lawnmower and, when `prev` leads to the root, the result that keeps
        following it (the rest of its full path, valued now); else None."""
        ev = self._evaluator(root, k, mission_steps, objective, area)
        b, lm = self._root_lawnmower(ev)
        if prev is None or not prev.leads_to(ev.root):
            return ev, b, lm, None
        rest = prev.full[1:ev.remaining + 1]
        cand = Candidate.split(ev.value(rest), rest, ev.n)
        return ev, b, lm, self._result(ev, cand, cand, b, 0)

    def _remainder(self, ev: Evaluator, prev: PlanResult | None) -> Candidate | None:
        if prev is None or not prev.leads_to(ev.root):
            return None
        rest = prev.full[1:ev.remaining + 1]
        best = Candidate.split(ev.value(rest if self.terminal_reward else rest[:ev.n]), rest, ev.n)
        short = prev.path[1:]
        if self.terminal_reward and 0 < len(short) <= ev.remaining:
            b, term, complete = ev.best_terminal(short)
            if complete:
                v = ev.value(short) + b
                if v > best.value:
                    best = Candidate.split(v, short + term, ev.n)
        return best

    def _result(self, ev: Evaluator, inc: Candidate, remainder: Candidate | None,
                lawnmower_value: float, iterations: int) -> PlanResult:
        short, term = inc.short, inc.terminal
        if not self.terminal_reward and len(term) == 0 and ev.remaining > len(short):
            term = ev.best_terminal(short)[1]          # contingency continuation
        if len(short) < ev.n and len(term):            # re-split so path has n states
            full = short + term
            short, term = full[:ev.n], full[ev.n:]
        return PlanResult(path=short, chosen_value=inc.value,
                          remainder_value=None if remainder is None else remainder.value,
                          lawnmower_value=lawnmower_value, terminal=term,
                          iterations=iterations, horizon=ev.n,
                          complete=len(short) + len(term) == ev.remaining)

    def _incumbent(self, ev: Evaluator, prev: PlanResult | None
                   ) -> tuple[Candidate, Candidate | None, float]:
        b, lm = self._root_lawnmower(ev)
        rem = self._remainder(ev, prev)
        inc = rem if rem is not None and rem.value >= lm.value else lm
        return inc, rem, b
