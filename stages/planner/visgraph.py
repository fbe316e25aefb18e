"""Exact 2D shortest path around buffered convex polygons (visibility graph + Dijkstra).

Reference optimum for the sampling planner: the shortest collision-free path in the plane among
convex polygonal obstacles bends only at obstacle vertices, so the graph on {start, goal,
buffered-polygon vertices} with an edge for every pair that sees each other (touching a vertex or
running along an edge is allowed, cutting through a polygon's interior is not) contains it.
"""

from __future__ import annotations

import heapq

import numpy as np

from .geometry2d import ObstacleField


def visibility_graph_shortest_path(start, goal, footprints, buffers, bounds, *, tol: float = 1e-9):
    """(path (P,2), length [m]) of the exact shortest path; (empty (0,2), inf) if none exists.

    footprints: convex polygons (K_i,2) [m] (or Prism-like objects); buffers: scalar or (N,) [m];
    bounds: ((xmin, ymin), (xmax, ymax)) [m] -- vertices outside the rectangle are not used
    (the rectangle is convex, so edges between inside points stay inside). `tol` [m]: how deep a
    segment may dip into a polygon and still count as grazing (floating-point slack).
    """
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

    if strictly_inside(np.array([s, g])).any():
        return np.zeros((0, 2)), float("inf")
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
    if not np.isfinite(dist[1]):
        return np.zeros((0, 2)), float("inf")
    chain = [1]
    while chain[-1] != 0:
        chain.append(int(prev[chain[-1]]))
    path = V[chain[::-1]]
    return path, float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
