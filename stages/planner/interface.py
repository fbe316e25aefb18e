"""The planner interface Algorithm 3 drives, in the spirit of OMPL's `ompl::base::Planner`.

A planner searches a 2-D path from start to goal inside a bounds rectangle around convex
footprints grown by per-obstacle buffers [m]. The replanner only uses what `Planner` names:

    solve(Termination) -> SolveReport   search until the termination condition (OMPL: solve(ptc))
    best_path() / cost                  best path (P,2) [m] or None, and its length [m] (inf if none)
    set_buffers(b)                      new buffers; a grown buffer invalidates part of the search
    repair()                            restore the search after a buffer change (RRT*: regrow)
    tree_edges()                        (E,2,2) segments of the search structure, for the MCAP
    max_buffers()                       largest buffers keeping start and goal outside every obstacle
    buffered_polygons()                 the grown footprints (K_i,2) [m] the planner avoids

`PLANNERS` maps the scenario's `planner.algorithm` to a class; `make_planner` builds one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Termination:
    """When `solve` stops (OMPL's PlannerTerminationCondition): after max_iter iterations, after
    time_budget [s], or when the relative cost change over n_conv iterations is <= tol (Algorithm 3
    lines 5-12). None = no such limit; at least one must be given. Exact planners ignore it."""

    max_iter: int | None = None
    tol: float | None = None
    n_conv: int | None = None
    time_budget: float | None = None


@dataclass
class SolveReport:
    """What one `solve` did: iterations spent, why it stopped, best cost [m] (inf if none), and the
    last relative cost change (nan if not evaluated)."""

    iterations: int
    reason: str
    c_best: float
    delta: float = float("nan")


@runtime_checkable
class Planner(Protocol):
    """The members Algorithm 3 uses (see the module docstring)."""

    start: np.ndarray
    goal: np.ndarray

    def solve(self, stop: Termination) -> SolveReport: ...

    def best_path(self) -> np.ndarray | None: ...

    @property
    def cost(self) -> float: ...

    def set_buffers(self, buffers) -> object: ...

    def repair(self) -> object: ...

    def tree_edges(self) -> np.ndarray: ...

    def max_buffers(self, margin: float = 1e-6) -> np.ndarray: ...

    def buffered_polygons(self) -> list[np.ndarray]: ...


def path_length(path) -> float:
    """Euclidean length [m] of a polyline (P,2); 0 for fewer than two points. The objective every
    planner here minimises."""
    p = np.asarray(path, dtype=float)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0


def planner_classes() -> dict[str, type]:
    """{algorithm name: class}; imported lazily so this module has no import cycle."""
    from .rrtstar import InformedRRTStar
    from .visgraph import VisibilityGraphPlanner

    return {"rrt_star": InformedRRTStar, "visibility_graph": VisibilityGraphPlanner}


PLANNER_NAMES = ("rrt_star", "visibility_graph")  # the values of planner.algorithm


def make_planner(algorithm: str, start, goal, bounds, footprints, buffers=0.0, *, seed=0, step=None) -> Planner:
    """Build the planner named `algorithm` (one of PLANNER_NAMES). bounds ((xmin, ymin), (xmax, ymax)) [m];
    seed and step [m] are used by sampling planners and ignored by exact ones."""
    classes = planner_classes()
    if algorithm not in classes:
        raise ValueError(f"unknown planner algorithm {algorithm!r} (expected one of {', '.join(PLANNER_NAMES)})")
    return classes[algorithm](start, goal, bounds, footprints, buffers, seed=seed, step=step)
