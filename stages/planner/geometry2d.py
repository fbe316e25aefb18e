"""2D validity checking against buffered convex polygons (the planner's collision model).

An obstacle is a convex footprint polygon (K,2) [m], counter-clockwise, written as half-planes
n_k . z <= c_k with unit outward normals n_k. Its buffered version with buffer b [m] is
{z : n_k . z <= c_k + b for all k} -- the paper's A z <= b_O + b*1: every edge pushed outward by
b, i.e. a polygon offset with mitred (sharp) corners, not rounded ones.

Two intersection semantics are provided:

* `ObstacleField.segments_collide` / `points_inside` (the planner's test) treat the *closed*
  buffered polygon, grown by a tiny `eps` [m], as forbidden: touching counts as a collision.
  This is conservative, so any path the planner returns keeps out of every buffered polygon.
* `ObstacleField.segments_cross_interior` (the visibility graph's test) forbids only passing
  through the open interior: a segment that grazes along an edge or touches a vertex is allowed.
  Shortest paths around polygons live exactly there, so this gives the exact optimum.

Both are exact (Cyrus-Beck clipping of the segment against the half-planes) and vectorized over
segments and obstacles. The numba kernels at the bottom are the same test for the planner's
inner loop.
"""

from __future__ import annotations

import numba
import numpy as np

from ..geometry import convexity_problem


def _as_footprint(fp) -> np.ndarray:
    """A footprint as a float (K,2) counter-clockwise array; accepts arrays or objects with .footprint."""
    v = np.asarray(getattr(fp, "footprint", fp), dtype=float)
    problem = convexity_problem(v)
    if problem is not None:
        raise ValueError(f"obstacle footprint {problem}")
    x, y = v[:, 0], v[:, 1]
    if np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) < 0:
        v = v[::-1]
    return np.ascontiguousarray(v)


def polygon_halfspaces(footprint) -> tuple[np.ndarray, np.ndarray]:
    """(normals (K,2), offsets (K,)): the footprint is {z : normals @ z <= offsets}, unit normals."""
    v = _as_footprint(footprint)
    e = np.roll(v, -1, axis=0) - v
    n = np.stack([e[:, 1], -e[:, 0]], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return n, np.sum(n * v, axis=1)


def buffered_polygon(footprint, buffer: float) -> np.ndarray:
    """Vertices (K,2), CCW, of the footprint with every edge pushed out by `buffer` [m] (mitred).

    Vertex k is the intersection of the offset lines of edges k-1 and k, so vertex k of the result
    corresponds to vertex k of the footprint. Requires buffer >= 0 (an outward offset of a convex
    polygon keeps all its edges).
    """
    if buffer < 0:
        raise ValueError("buffer must be >= 0")
    n, c = polygon_halfspaces(footprint)
    cb = c + float(buffer)
    n_prev, c_prev = np.roll(n, 1, axis=0), np.roll(cb, 1)
    det = n_prev[:, 0] * n[:, 1] - n_prev[:, 1] * n[:, 0]
    x = (c_prev * n[:, 1] - n_prev[:, 1] * cb) / det
    y = (n_prev[:, 0] * cb - c_prev * n[:, 0]) / det
    return np.stack([x, y], axis=1)


def polygon_area(vertices: np.ndarray) -> float:
    x, y = vertices[:, 0], vertices[:, 1]
    return 0.5 * abs(float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)))


def clip_polygon_to_box(vertices: np.ndarray, lo, hi) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon to the rectangle [lo, hi]; may return (0,2)."""
    poly = [tuple(p) for p in np.asarray(vertices, float)]
    for axis, bound, keep_le in ((0, hi[0], True), (0, lo[0], False), (1, hi[1], True), (1, lo[1], False)):
        out = []
        m = len(poly)
        for i in range(m):
            p, q = poly[i], poly[(i + 1) % m]
            pin = p[axis] <= bound if keep_le else p[axis] >= bound
            qin = q[axis] <= bound if keep_le else q[axis] >= bound
            if pin:
                out.append(p)
            if pin != qin:
                t = (bound - p[axis]) / (q[axis] - p[axis])
                out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
        poly = out
        if not poly:
            return np.zeros((0, 2))
    return np.array(poly, dtype=float)


class ObstacleField:
    """Buffered convex polygons: the planner's validity checker.

    footprints: sequence of (K_i,2) convex polygons [m] (or objects with a `.footprint`, e.g.
    `sutm.stages.geometry.Prism`); buffers: scalar or (N,) [m], each >= 0. `eps` [m] grows every
    polygon a little more for the planner's conservative (touching = collision) tests.

    Packed arrays (read by the planner kernels): `normals` (E,2), `base_offsets` (E,) of all
    edges of all footprints, `edge_start` (N+1,) so obstacle i owns edges edge_start[i]:edge_start[i+1].
    """

    def __init__(self, footprints, buffers=0.0, eps: float = 1e-9):
        self.footprints = [_as_footprint(fp) for fp in footprints]
        self.eps = float(eps)
        ns, cs, starts = [], [], [0]
        for fp in self.footprints:
            n, c = polygon_halfspaces(fp)
            ns.append(n)
            cs.append(c)
            starts.append(starts[-1] + len(c))
        self.normals = np.ascontiguousarray(np.concatenate(ns)) if ns else np.zeros((0, 2))
        self.base_offsets = np.concatenate(cs) if cs else np.zeros(0)
        self.edge_start = np.asarray(starts, dtype=np.int64)
        self.edge_owner = np.repeat(np.arange(len(self.footprints)), np.diff(self.edge_start))
        self.buffers = np.zeros(len(self.footprints))
        self.set_buffers(buffers)

    @property
    def n_obstacles(self) -> int:
        return len(self.footprints)

    def set_buffers(self, buffers) -> None:
        b = np.broadcast_to(np.asarray(buffers, dtype=float), (self.n_obstacles,)).copy()
        if np.any(~np.isfinite(b)) or np.any(b < 0):
            raise ValueError("buffers must be finite and >= 0")
        self.buffers = b
        self.offsets = np.ascontiguousarray(self.base_offsets + b[self.edge_owner])
        polys = self.buffered_polygons()
        self.boxes = np.zeros((self.n_obstacles, 4))  # xmin, xmax, ymin, ymax of the buffered polygons
        for i, p in enumerate(polys):
            self.boxes[i] = (p[:, 0].min(), p[:, 0].max(), p[:, 1].min(), p[:, 1].max())

    def buffered_polygons(self) -> list[np.ndarray]:
        return [buffered_polygon(fp, b) for fp, b in zip(self.footprints, self.buffers)]

    def kernel_arrays(self):
        """(normals, offsets incl. eps, edge_start, boxes incl. eps) for the numba kernels."""
        return (
            self.normals,
            np.ascontiguousarray(self.offsets + self.eps),
            self.edge_start,
            np.ascontiguousarray(self.boxes + np.array([-1.0, 1.0, -1.0, 1.0]) * self.eps),
        )

    # -- distances --------------------------------------------------------------------------
    def halfspace_distance(self, points) -> np.ndarray:
        """(M,N): max_k (n_k . p - c_k) per obstacle, i.e. the largest buffer that keeps p outside.

        Negative inside the raw footprint. A point is inside buffered obstacle i iff the value
        is <= buffers[i]. Useful to cap buffers so start/goal stay outside.
        """
        p = np.atleast_2d(np.asarray(points, dtype=float))
        s = p @ self.normals.T - self.base_offsets  # (M,E)
        if self.n_obstacles == 0:
            return np.zeros((len(p), 0))
        return np.maximum.reduceat(s, self.edge_start[:-1], axis=1)

    def points_inside(self, points, obstacles=None) -> np.ndarray:
        """(M,) bool: point inside (or on, within eps) any of the given buffered obstacles (default all)."""
        d = self.halfspace_distance(points) - self.buffers - self.eps
        if obstacles is not None:
            d = d[:, np.asarray(obstacles)]
        return np.any(d <= 0.0, axis=1) if d.shape[1] else np.zeros(len(d), bool)

    # -- segments ---------------------------------------------------------------------------
    def _clip(self, P, Q, offsets):
        """Cyrus-Beck: parameter interval [t0,t1] of each segment inside each polygon, (M,N) each."""
        P = np.atleast_2d(np.asarray(P, dtype=float))
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        D = Q - P
        num = offsets[None, :] - P @ self.normals.T  # (M,E): >= 0 where P satisfies the half-plane
        den = D @ self.normals.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / den
        enter = np.where(den < 0, t, -np.inf)
        leave = np.where(den > 0, t, np.inf)
        # parallel and outside: the segment never enters this polygon
        leave = np.where((den == 0) & (num < 0), -np.inf, leave)
        t0 = np.maximum(np.maximum.reduceat(enter, self.edge_start[:-1], axis=1), 0.0)
        t1 = np.minimum(np.minimum.reduceat(leave, self.edge_start[:-1], axis=1), 1.0)
        return P, D, t0, t1

    def segments_collide(self, P, Q, obstacles=None) -> np.ndarray:
        """(M,) bool: segment P[m]->Q[m] meets a closed buffered polygon (grown by eps). Planner test."""
        if self.n_obstacles == 0:
            return np.zeros(len(np.atleast_2d(P)), bool)
        _, _, t0, t1 = self._clip(P, Q, self.offsets + self.eps)
        hit = t0 <= t1
        if obstacles is not None:
            hit = hit[:, np.asarray(obstacles)]
        return np.any(hit, axis=1)

    def segment_collides(self, p, q) -> bool:
        return bool(self.segments_collide(np.asarray(p, float)[None], np.asarray(q, float)[None])[0])

    def segments_cross_interior(self, P, Q, tol: float = 1e-9) -> np.ndarray:
        """(M,) bool: segment passes through the open interior of a buffered polygon by more than tol [m].

        Grazing along an edge or touching a vertex is allowed. The clipped piece of a segment is
        inside the closed convex polygon; it reaches the interior iff its midpoint does.
        """
        if self.n_obstacles == 0:
            return np.zeros(len(np.atleast_2d(P)), bool)
        P, D, t0, t1 = self._clip(P, Q, self.offsets)
        cand = t0 <= t1
        out = np.zeros(len(P), bool)
        for m, i in zip(*np.nonzero(cand)):
            mid = P[m] + 0.5 * (t0[m, i] + t1[m, i]) * D[m]
            a, b = self.edge_start[i], self.edge_start[i + 1]
            depth = np.max(self.normals[a:b] @ mid - self.offsets[a:b])
            if depth < -tol:
                out[m] = True
        return out


# ---- numba kernels (planner inner loop) ---------------------------------------------------


@numba.njit(cache=True, inline="always")
def seg_collides_nb(ax, ay, bx, by, nrm, off, est, box):
    """Segment (ax,ay)-(bx,by) meets a closed polygon {n.z <= off} (off already includes eps)."""
    dx = bx - ax
    dy = by - ay
    sxmin = min(ax, bx)
    sxmax = max(ax, bx)
    symin = min(ay, by)
    symax = max(ay, by)
    for o in range(box.shape[0]):
        if sxmax < box[o, 0] or sxmin > box[o, 1] or symax < box[o, 2] or symin > box[o, 3]:
            continue
        t0 = 0.0
        t1 = 1.0
        hit = True
        for k in range(est[o], est[o + 1]):
            nx = nrm[k, 0]
            ny = nrm[k, 1]
            num = off[k] - (nx * ax + ny * ay)
            den = nx * dx + ny * dy
            if den == 0.0:
                if num < 0.0:
                    hit = False
                    break
            else:
                t = num / den
                if den < 0.0:
                    if t > t0:
                        t0 = t
                else:
                    if t < t1:
                        t1 = t
                if t0 > t1:
                    hit = False
                    break
        if hit:
            return True
    return False


@numba.njit(cache=True)
def segs_collide_batch_nb(P, Q, nrm, off, est, box):
    out = np.zeros(P.shape[0], dtype=np.bool_)
    for m in range(P.shape[0]):
        out[m] = seg_collides_nb(P[m, 0], P[m, 1], Q[m, 0], Q[m, 1], nrm, off, est, box)
    return out
