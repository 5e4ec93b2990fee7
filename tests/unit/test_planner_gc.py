"""An epoch leaves no cyclic garbage (issue 11: the planner epoch no slower than before).

Everything a planner builds for an epoch (its Geometry and LRU caches, the search tree, the
result) must be freed by reference counting alone when dropped. A cycle (an `lru_cache` over
a bound method of the Geometry was one) keeps every cached state and lawnmower alive until a
full gc pass, which then scans them during a later epoch."""

from __future__ import annotations

import gc
import weakref

import numpy as np

from domain.area import Area
from services.planner.core import PLANNERS, Budget, State, make_planner

AREA = [[0.0, 0.0], [0.0, 300.0], [150.0, 300.0], [150.0, 200.0], [250.0, 200.0],
        [250.0, 0.0]]


class Spread:
    """A deterministic objective: the summed distance of the path points to the prefix's
    first point (so paths differ in value)."""

    def path_value(self, points: np.ndarray, prefix: np.ndarray | None = None) -> float:
        ref = np.zeros(2) if prefix is None or not len(prefix) else prefix[0]
        return float(np.hypot(*(np.asarray(points) - ref).T).sum())


def _epoch(name: str) -> weakref.ref:
    planner = make_planner(name, horizon=3)
    area = Area(AREA)
    res = planner.plan(State(0.0, 40.0, 40.0), 0, 30, Spread(), area, None,
                       np.random.default_rng(1), Budget(iterations=300))
    assert len(res.path) == 3 and res.complete
    return weakref.ref(planner._geom)


def test_an_epoch_is_freed_without_the_cyclic_gc() -> None:
    for name in sorted(PLANNERS):
        _epoch(name)                    # compiled kernels loaded, module caches warm
        gc.collect()
        gc.disable()
        try:
            geom = _epoch(name)
            alive = geom() is not None
            cyclic = gc.collect()       # unreachable objects only a cycle kept
        finally:
            gc.enable()
        assert not alive, f"{name}: the Geometry outlived its planner"
        assert cyclic == 0, f"{name}: {cyclic} objects of the epoch were cyclic garbage"
