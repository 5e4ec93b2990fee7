"""Planner core (pure): dynamics, lawnmower pair, receding-horizon planners (DESIGN §4.5).

No zenoh, no clock, no files: the objective, the area, the random generator and (for a
wall-clock budget) a `now` callable are arguments.
"""

from services.planner.core.dynamics import (
    State,
    as_state,
    feasible_actions,
    path_points,
    step,
    wrap_heading,
)
from services.planner.core.lawnmower import PORT, STARBOARD, lawnmower, lawnmower_pair
from services.planner.core.planners import (
    PLANNERS,
    Budget,
    ExhaustivePlanner,
    LawnmowerPlanner,
    MCTSPlanner,
    Objective,
    Planner,
    PlannerConfig,
    PlanResult,
    make_planner,
)

__all__ = [
    "PLANNERS", "PORT", "STARBOARD", "Budget", "ExhaustivePlanner", "LawnmowerPlanner",
    "MCTSPlanner", "Objective", "PlanResult", "Planner", "PlannerConfig", "State", "as_state",
    "feasible_actions", "lawnmower", "lawnmower_pair", "make_planner", "path_points", "step",
    "wrap_heading",
]
