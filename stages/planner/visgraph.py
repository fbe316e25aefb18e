"""Exact 2D shortest path around buffered convex polygons (visibility graph + Dijkstra).

Reference optimum for the sampling planner: the shortest collision-free path in the plane among
convex polygonal obstacles bends only at obstacle vertices, so the graph on {start, goal,
buffered-polygon vertices} with an edge for every pair that sees each other (touching a vertex or
running along an edge is allowed, cutting through a polygon's interior is not) contains it.

`VisibilityGraphPlanner` wraps it in the `interface.Planner` protocol (`planner.algorithm:
visibility_graph`): `solve` recomputes the exact optimum around the current buffers, and its
"tree" is Dijkstra's shortest-path tree over the visible vertices.
"""

from __future__ import annotations

import heapq

import numpy as np

from .geometry2d import ObstacleField
from .interface import SolveReport, Termination, path_length


def visibility_graph_shortest_path(start, goal, footprints, buffers, bounds, *, tol: float = 1e-9):
    """(path (P,2), length [m]) of the exact shortest path; (empty (0,2), inf) if none exists.

    footprints: convex polygons (K_i,2) [m] (or Prism-like objects); buffers: scalar or (N,) [m];
    bounds: ((xmin, ymin), (xmax, ymax)) [m] -- vertices outside the rectangle are not used
    (the rectangle is convex, so edges between inside points stay inside). `tol` [m]: how deep a
    segment may dip into a polygon and still count as grazing (floating-point slack).
    """
    path, length, _ = visibility_graph_search(start, goal, footprints, buffers, bounds, tol=tol)
    return path, length


def visibility_graph_search(start, goal, footprints, buffers, bounds, *, tol: float = 1e-9):
    """`visibility_graph_shortest_path` plus Dijkstra's shortest-path tree: (path, length,
    tree_edges (E,2,2)), one segment parent -> child per vertex reached before the goal was settled."""
    s = np.asarray(start, dtype=float).reshape(2)
    g = np.asarray(goal, dtype=float).reshape(2)
    lo, hi = np.asarray(bounds, dtype=float).reshape(2, 2)
    field = ObstacleField(footprints, buffers, eps=0.0)
    # interior test of a point: strictly inside by more than tol
    def strictly_inside(pts):
        if field.n_obstacles == 0:
            return np.zeros(len(pts), bool)
        d = field.halfspace_distance(pts) - field.buffers
        return np.any(d < -tol, axis=1)

    no_tree = np.zeros((0, 2, 2))
    if strictly_inside(np.array([s, g])).any():
        return np.zeros((0, 2)), float("inf"), no_tree
    verts = [s, g]
    for poly in field.buffered_polygons():
        verts.extend(poly)
    V = np.array(verts)
    ok = np.all((V >= lo - tol) & (V <= hi + tol), axis=1) & ~strictly_inside(V)
    ok[:2] = True
    idx = np.nonzero(ok)[0]
    V = V[idx]
    n = len(V)
    I, J = np.triu_indices(n, k=1)
    blocked = field.segments_cross_interior(V[I], V[J], tol=tol)
    W = np.full((n, n), np.inf)
    L = np.linalg.norm(V[I] - V[J], axis=1)
    W[I[~blocked], J[~blocked]] = L[~blocked]
    W[J[~blocked], I[~blocked]] = L[~blocked]
    # Dijkstra from node 0 (start) to node 1 (goal)
    dist = np.full(n, np.inf)
    prev = np.full(n, -1)
    dist[0] = 0.0
    heap = [(0.0, 0)]
    done = np.zeros(n, bool)
    while heap:
        d, u = heapq.heappop(heap)
        if done[u]:
            continue
        done[u] = True
        if u == 1:
            break
        nd = d + W[u]
        better = nd < dist
        for v in np.nonzero(better & ~done)[0]:
            dist[v] = nd[v]
            prev[v] = u
            heapq.heappush(heap, (float(nd[v]), int(v)))
    reached = np.nonzero(prev >= 0)[0]
    tree = np.stack([V[prev[reached]], V[reached]], axis=1) if len(reached) else no_tree
    if not np.isfinite(dist[1]):
        return np.zeros((0, 2)), float("inf"), tree
    chain = [1]
    while chain[-1] != 0:
        chain.append(int(prev[chain[-1]]))
    path = V[chain[::-1]]
    return path, float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))), tree


class VisibilityGraphPlanner:
    """Exact planner (`interface.Planner`) for convex buffered footprints inside a rectangle.

    start, goal (2,) [m]; bounds ((xmin, ymin), (xmax, ymax)) [m]; footprints convex polygons
    (K_i,2) [m]; buffers scalar or (N,) [m] >= 0. `solve` ignores the termination condition (one
    exact search, O(V^2) segment tests for V buffered vertices); seed and step are accepted and
    ignored so every planner is built the same way. The path bends only at buffered vertices and
    may graze them (as the sampling planner's paths may, up to its collision eps).
    """

    def __init__(self, start, goal, bounds, footprints, buffers=0.0, *, seed=None, step=None,
                 tol: float = 1e-9, collision_eps: float = 1e-9):
        self.start = np.asarray(start, dtype=float).reshape(2).copy()
        self.goal = np.asarray(goal, dtype=float).reshape(2).copy()
        lo, hi = np.asarray(bounds, dtype=float).reshape(2, 2)
        if not np.all(hi > lo):
            raise ValueError("bounds must be ((xmin, ymin), (xmax, ymax)) with xmax > xmin, ymax > ymin")
        if not (np.all((self.start >= lo) & (self.start <= hi)) and np.all((self.goal >= lo) & (self.goal <= hi))):
            raise ValueError("start and goal must lie inside the bounds")
        self.bounds = (lo.copy(), hi.copy())
        self.tol = float(tol)
        self.field = ObstacleField(footprints, 0.0, eps=collision_eps)
        self._footprints = [np.asarray(getattr(f, "footprint", f), dtype=float) for f in footprints]
        self._path: np.ndarray | None = None
        self._cost = float("inf")
        self._tree = np.zeros((0, 2, 2))
        self.set_buffers(buffers)

    @property
    def buffers(self) -> np.ndarray:
        return self.field.buffers.copy()

    @property
    def cost(self) -> float:
        return self._cost

    @property
    def c_best(self) -> float:
        return self._cost

    def max_buffers(self, margin: float = 1e-6) -> np.ndarray:
        """(N,) largest buffers [m] keeping start and goal outside every buffered obstacle."""
        d = self.field.halfspace_distance(np.array([self.start, self.goal]))
        return np.min(d, axis=0) - margin - self.field.eps if d.size else np.zeros(0)

    def set_buffers(self, buffers):
        """New buffers [m] (finite, >= 0, at most `max_buffers()`); the last solution is dropped."""
        new = np.broadcast_to(np.asarray(buffers, dtype=float), (self.field.n_obstacles,)).copy()
        if np.any(~np.isfinite(new)) or np.any(new < 0):
            raise ValueError("buffers must be finite and >= 0")
        limit = self.max_buffers(margin=0.0)
        if np.any(new > limit):
            bad = np.nonzero(new > limit)[0]
            raise ValueError(f"start or goal lies inside buffered obstacle(s) {bad.tolist()}; the largest buffers "
                             f"keeping them outside are {limit[bad].tolist()} m")
        self.field.set_buffers(new)
        self._path, self._cost, self._tree = None, float("inf"), np.zeros((0, 2, 2))
        return None

    def solve(self, stop: Termination | None = None) -> SolveReport:
        """The exact shortest path around the current buffers (one search; `stop` is not needed)."""
        path, length, tree = visibility_graph_search(self.start, self.goal, self._footprints, self.field.buffers,
                                                     self.bounds, tol=self.tol)
        self._tree = tree
        if len(path):
            self._path, self._cost = path, path_length(path)
        else:
            self._path, self._cost = None, float("inf")
        return SolveReport(1, "exact" if self._path is not None else "no path", self._cost)

    def repair(self):
        """Nothing to repair: `solve` searches from scratch."""
        return None

    def best_path(self) -> np.ndarray | None:
        return None if self._path is None else self._path.copy()

    def tree_edges(self) -> np.ndarray:
        """(E,2,2) Dijkstra's shortest-path tree of the last solve."""
        return self._tree.copy()

    def buffered_polygons(self) -> list[np.ndarray]:
        return self.field.buffered_polygons()
