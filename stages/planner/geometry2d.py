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

from ..geometry import IdentityCache, Prism, convexity_problem, offset_halfplanes, orient_ccw, polygon_halfplanes

_CHECKED = IdentityCache()  # a Prism's validated counter-clockwise footprint (Prisms are frozen)


def _checked_footprint(fp, what: str) -> np.ndarray:
    v = np.asarray(getattr(fp, "footprint", fp), dtype=float)
    problem = convexity_problem(v)
    if problem is not None:
        raise ValueError(f"{what} {problem}")
    return np.ascontiguousarray(orient_ccw(v))


def _as_footprint(fp, what: str = "obstacle footprint") -> np.ndarray:
    """A footprint as a float (K,2) counter-clockwise array; accepts arrays or objects with .footprint.

    Validated by the one convexity validator, `sutm.stages.geometry.convexity_problem`; for a
    `geometry.Prism` once per Prism (a replan builds a planner per corridor and per Monte Carlo
    round over the same buildings: 1,177 checks were 0.6 s of a 10 km city replan)."""
    if isinstance(fp, Prism):
        return _CHECKED.get(fp, lambda p: _checked_footprint(p, what))
    return _checked_footprint(fp, what)


def polygon_halfspaces(footprint) -> tuple[np.ndarray, np.ndarray]:
    """(normals (K,2), offsets (K,)): the footprint is {z : normals @ z <= offsets}, unit normals."""
    return polygon_halfplanes(_as_footprint(footprint))


def buffered_polygon(footprint, buffer: float) -> np.ndarray:
    """Vertices (K,2), CCW, of the footprint with every edge pushed out by `buffer` [m] (mitred).

    Vertex k is the intersection of the offset lines of edges k-1 and k, so vertex k of the result
    corresponds to vertex k of the footprint. Requires buffer >= 0 (an outward offset of a convex
    polygon keeps all its edges). The one polygon offset, `sutm.stages.geometry.offset_halfplanes`.
    """
    if buffer < 0:
        raise ValueError("buffer must be >= 0")
    n, c = polygon_halfspaces(footprint)
    return offset_halfplanes(n, c + float(buffer), True)


class ObstacleField:
    """Buffered convex polygons: the planner's validity checker.

    footprints: sequence of (K_i,2) convex polygons [m] in either winding (or objects with a
    `.footprint`, e.g. `sutm.stages.geometry.Prism`); buffers: scalar or (N,) [m], each >= 0.
    `eps` [m] grows every polygon a little more for the planner's conservative (touching =
    collision) tests.

    Packed arrays (read by the planner kernels): `normals` (E,2), `base_offsets` (E,) of all
    edges of all footprints, `edge_start` (N+1,) so obstacle i owns edges edge_start[i]:edge_start[i+1];
    `vertices` (E,2) the CCW footprint vertices, `buffered_vertices` (E,2) the offset polygons.
    """

    def __init__(self, footprints, buffers=0.0, eps: float = 1e-9):
        fps = [_as_footprint(fp, f"obstacle footprint {i}") for i, fp in enumerate(footprints)]
        starts = [0]
        for v in fps:
            starts.append(starts[-1] + v.shape[0])
        self.edge_start = np.asarray(starts, dtype=np.int64)
        V = np.ascontiguousarray(np.concatenate(fps)) if fps else np.zeros((0, 2))
        planes = [polygon_halfplanes(v) for v in fps]
        self.normals = np.ascontiguousarray(np.concatenate([n for n, _ in planes])) if fps else np.zeros((0, 2))
        self.base_offsets = np.ascontiguousarray(np.concatenate([c for _, c in planes])) if fps else np.zeros(0)
        self.vertices = V
        self.footprints = [V[a:b] for a, b in zip(starts[:-1], starts[1:])]
        self.edge_owner = np.repeat(np.arange(len(fps)), np.diff(self.edge_start))
        # each edge's predecessor within its own polygon (edge k-1, the first edge's is the last):
        # the mitred offset vertex k is where the offset lines of edges k-1 and k meet
        prev = np.arange(len(V), dtype=np.int64) - 1
        prev[self.edge_start[:-1]] = self.edge_start[1:] - 1
        self._prev_edge = prev
        self.eps = float(eps)
        self.set_buffers(buffers)

    @property
    def n_obstacles(self) -> int:
        return len(self.footprints)

    def set_buffers(self, buffers) -> None:
        b = np.broadcast_to(np.asarray(buffers, dtype=float), (self.n_obstacles,)).copy()
        if not (np.all(np.isfinite(b)) and np.all(b >= 0)):
            raise ValueError("buffers must be finite and >= 0")
        self.buffers = b
        self.offsets = self.base_offsets + b[self.edge_owner]
        # every polygon's offset vertices in one call (each edge's predecessor within its polygon),
        # not a call per obstacle (1,177 per outer iteration of a 10 km city replan: 1.0 s of 7)
        self.buffered_vertices = np.ascontiguousarray(offset_halfplanes(self.normals, self.offsets, True,
                                                                        prev=self._prev_edge))
        x, y = self.buffered_vertices[:, 0], self.buffered_vertices[:, 1]
        # boxes: xmin, xmax, ymin, ymax of the buffered polygons
        e = self.edge_start[:-1]
        if self.n_obstacles:
            self.boxes = np.column_stack([np.minimum.reduceat(x, e), np.maximum.reduceat(x, e),
                                          np.minimum.reduceat(y, e), np.maximum.reduceat(y, e)])
        else:
            self.boxes = np.zeros((0, 4))

    def buffered_polygons(self) -> list[np.ndarray]:
        """The buffered obstacles (K_i,2), CCW, vertex k offset from footprint vertex k."""
        e = self.edge_start
        return [self.buffered_vertices[e[i]:e[i + 1]].copy() for i in range(self.n_obstacles)]

    def blocked_area(self, lo, hi) -> float:
        """Sum of the buffered polygons' areas inside [lo, hi] [m^2] (overlaps counted twice)."""
        return float(_clipped_area_nb(self.buffered_vertices, self.edge_start,
                                      float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])))

    def kernel_arrays(self):
        """(normals, offsets incl. eps, edge_start, boxes incl. eps) for the numba kernels."""
        e = self.eps
        box = self.boxes.copy()
        box[:, 0] -= e
        box[:, 2] -= e
        box[:, 1] += e
        box[:, 3] += e
        return self.normals, self.offsets + e, self.edge_start, box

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


# ---- numba kernels ------------------------------------------------------------------------

@numba.njit(cache=True)
def _clipped_area_nb(P, est, lox, loy, hix, hiy):
    """Sum over the convex polygons of the area inside the rectangle (Sutherland-Hodgman)."""
    total = 0.0
    maxk = 0
    for o in range(est.shape[0] - 1):
        maxk = max(maxk, est[o + 1] - est[o])
    buf_a = np.zeros((maxk + 8, 2))
    buf_b = np.zeros((maxk + 8, 2))
    for o in range(est.shape[0] - 1):
        m = est[o + 1] - est[o]
        for i in range(m):
            buf_a[i, 0] = P[est[o] + i, 0]
            buf_a[i, 1] = P[est[o] + i, 1]
        for side in range(4):
            axis = 0 if side < 2 else 1
            bound = hix if side == 0 else (lox if side == 1 else (hiy if side == 2 else loy))
            le = side == 0 or side == 2
            mm = 0
            for i in range(m):
                p0 = buf_a[i, axis]
                q0 = buf_a[(i + 1) % m, axis]
                pin = p0 <= bound if le else p0 >= bound
                qin = q0 <= bound if le else q0 >= bound
                if pin:
                    buf_b[mm, 0] = buf_a[i, 0]
                    buf_b[mm, 1] = buf_a[i, 1]
                    mm += 1
                if pin != qin:
                    t = (bound - p0) / (q0 - p0)
                    j = (i + 1) % m
                    buf_b[mm, 0] = buf_a[i, 0] + t * (buf_a[j, 0] - buf_a[i, 0])
                    buf_b[mm, 1] = buf_a[i, 1] + t * (buf_a[j, 1] - buf_a[i, 1])
                    mm += 1
            m = mm
            for i in range(m):
                buf_a[i, 0] = buf_b[i, 0]
                buf_a[i, 1] = buf_b[i, 1]
            if m == 0:
                break
        area = 0.0
        for i in range(m):
            j = (i + 1) % m
            area += buf_a[i, 0] * buf_a[j, 1] - buf_a[j, 0] * buf_a[i, 1]
        total += 0.5 * abs(area)
    return total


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
