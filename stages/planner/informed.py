"""Informed RRT*'s sampling space and reports (split from rrtstar.py, where the planner itself is):
the prolate ellipse {q : |q-start| + |q-goal| <= c_best} of informed sampling (`ellipse_axes`,
`sample_informed`, Gammell et al. 2014), the bounds rectangle (`SamplingSpace`), the kernels'
parameter vector (`_param_floats`), and the dataclasses the planner returns. Units: metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import _kernels as K
from . import _tree as T
from .interface import SolveReport


def _param_floats(start, goal, lo, hi) -> np.ndarray:
    pf = np.zeros(T.P_SIZE)
    pf[T.P_LOX], pf[T.P_LOY] = lo
    pf[T.P_HIX], pf[T.P_HIY] = hi
    pf[T.P_SX], pf[T.P_SY] = start
    pf[T.P_GX], pf[T.P_GY] = goal
    pf[T.P_DEADLINE] = np.inf
    pf[T.P_TOL] = -1.0
    return pf


def ellipse_axes(start, goal, c_best) -> tuple[float, float]:
    """Semi-axes (a, b) [m] of the informed ellipse (8): a = c/2, b = sqrt(c^2 - d^2)/2."""
    d = float(np.linalg.norm(np.asarray(goal, float) - np.asarray(start, float)))
    return 0.5 * c_best, 0.5 * float(np.sqrt(max(c_best * c_best - d * d, 0.0)))


def sample_informed(start, goal, c_best, n, *, seed=0, rng=None, bounds=None) -> np.ndarray:
    """(n,2) points uniform in {q : |q-start| + |q-goal| <= c_best} (intersected with bounds if given).

    Same code the planner runs: unit-disk point (sqrt radius) scaled by the semi-axes, rotated onto
    the start-goal axis, centred on the midpoint; bounds by rejection. With bounds and an ellipse
    larger than the rectangle it samples the rectangle and rejects points outside the ellipse.
    """
    rng = np.random.default_rng(seed) if rng is None else rng
    s = np.asarray(start, float).reshape(2)
    g = np.asarray(goal, float).reshape(2)
    if c_best < np.linalg.norm(g - s):
        raise ValueError("c_best is below the start-goal distance: the ellipse is empty")
    if bounds is None:
        lo, hi = np.full(2, -np.inf), np.full(2, np.inf)
        ell_first = True
    else:
        lo, hi = np.asarray(bounds, float).reshape(2, 2)
        a, b = ellipse_axes(s, g, c_best)
        ell_first = np.pi * a * b <= float(np.prod(hi - lo))
    pf = _param_floats(s, g, lo, hi)
    return K.sample_informed_nb(rng, pf, float(c_best), int(n), bool(ell_first))


@dataclass
class SamplingSpace:
    """The planning rectangle [lo, hi] and the informed subset of a cost bound."""

    lo: np.ndarray
    hi: np.ndarray

    @property
    def area(self) -> float:
        return float(np.prod(self.hi - self.lo))

    def contains(self, points) -> np.ndarray:
        p = np.atleast_2d(points)
        return np.all((p >= self.lo) & (p <= self.hi), axis=1)


@dataclass
class PlanResult:
    """Outcome of `plan` / `InformedRRTStar.result()`.

    path (P,2) from start to goal ((0,2) if none), cost [m] (inf if none), the tree: nodes (M,2),
    parents (M,) (-1 for the root, for an unconnected goal and -- only between `set_buffers` and
    `regrow` -- for stranded branch roots), costs (M,) cost-to-come [m] (inf when not connected);
    node 0 is the start, node 1 the goal. iterations: AddNode calls; history (H,3)
    rows (iteration, time [s], c_best [m]) written whenever c_best changes, where time is the
    planner's own compute time: setup plus the time spent inside run/set_buffers/regrow (for
    `plan` this is the wall time since the call); elapsed [s] that total. Node indices other than
    0 and 1 are not stable across calls (pruning and cleanup compact the arrays).
    """

    path: np.ndarray
    cost: float
    nodes: np.ndarray
    parents: np.ndarray
    costs: np.ndarray
    iterations: int
    history: np.ndarray
    elapsed: float
    stats: dict = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return bool(np.isfinite(self.cost))

    def time_to(self, threshold: float) -> float:
        """Planner time [s] at which c_best first was <= threshold (inf if never)."""
        h = self.history
        ok = np.nonzero(h[:, 2] <= threshold)[0] if len(h) else []
        return float(h[ok[0], 1]) if len(ok) else float("inf")

    def iterations_to(self, threshold: float) -> float:
        h = self.history
        ok = np.nonzero(h[:, 2] <= threshold)[0] if len(h) else []
        return float(h[ok[0], 0]) if len(ok) else float("inf")


# run(): iterations = AddNode calls in this run; reason "max_iter", "time" or "converged";
# delta = last |cost_k - cost_{k-N_conv}| / cost_{k-N_conv} (nan if not evaluated)
RunReport = SolveReport


@dataclass
class CleanupReport:
    grown: np.ndarray  # (N,) bool: obstacles whose buffer grew
    deleted: int  # nodes deleted (inside a grown buffered obstacle)
    cut: int  # edges removed (crossing a grown obstacle, or to a deleted parent)
    stranded: int  # nodes now not connected to the root (goal excluded)
    branches: int  # stranded branch roots (goal excluded unless it roots a branch of its own... never)
    c_best_before: float
    c_best: float


@dataclass
class RegrowReport:
    iterations: int
    reason: str  # "reconnected" (no stranded node left), "adopted" (until="any"), "max_iter", "time", "nothing stranded"
    adopted: int  # stranded nodes re-attached to the root tree (each adoption brings its whole branch)
    reconnected_nodes: int  # stranded nodes that are connected again
    pruned: int  # stranded nodes removed at the end because they were not reconnected
    # (stranded nodes that informed pruning removed meanwhile -- f_hat > c_best -- count in neither)
    goal_connected: bool
    c_best: float
