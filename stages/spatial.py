"""A uniform-grid spatial index over obstacle bounding boxes, with vectorized candidate queries.

Frame: world frame, metres, x and y horizontal, z up. The index holds each obstacle's
axis-aligned bounding box (AABB) lo = (x_min, y_min, z_min), hi = (x_max, y_max, z_max), grown by
`pad` metres on every side (default 1e-9 of the largest coordinate magnitude, at least 1e-9 m, so
rounding in a query can never drop a box that touches the query by less than that). Buildings are
vertical columns, so the grid is 2-D: square cells of side `cell` in x-y, keyed by (ix, iy) =
floor((x - x0) / cell) and stored sparsely (a sorted array of the occupied cell keys with a CSR
list of obstacles per cell), so memory is proportional to the obstacles plus the cells their
boxes touch, whatever the extent of the city; z is tested exactly on each candidate.

Every query first gathers the obstacles of the cells the query's own x-y box touches (widened by
a 1e-9-cell margin against rounding), then applies an exact test to those candidates, so its
result is *exactly* the brute-force result of the same exact test over all obstacles (tested):

* `spheres(centres (M,3), radii (M,) or scalar)` -> pairs (sphere index, obstacle index), sorted by
  sphere then obstacle: the (padded) AABB meets the closed ball, i.e. the Euclidean distance from
  the centre to the box is <= the radius. For the tube scan: the M ellipsoids' bounding spheres
  (centre r̄_k, radius c·sqrt(λ_max(Σ_k))) -> (time index, obstacle) pairs in time order, then
  the exact ellipsoid test on those pairs only.
* `near_points(points (P,3), r)` -> the same pairs for points and a distance r (the Monte Carlo
  containment test: the sample positions of a block of steps -> the obstacles within r of one
  of them); `near_points_any` -> the sorted unique obstacle indices.
* `segments_2d(a (S,2), b (S,2), r)` -> pairs (segment, obstacle): the obstacle's 2-D AABB meets
  the segment's bounding box grown by r (the planner's edge checks; a superset of the obstacles
  within r of the segment, by construction of the test).
* `corridor(polyline (P,2), w, z_lo, z_hi)` -> sorted obstacle indices whose 2-D AABB is within
  distance w of the polyline (exact segment-rectangle distance) and whose z extent meets
  [z_lo, z_hi] (a planning corridor around the declared plan; the AABB contains the footprint, so
  this is a superset of the buildings whose footprint is within w).

All results are int64 numpy arrays; pairs are (K, 2) arrays. Nothing is (queries x obstacles).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import IdentityCache

_MARGIN = 1e-9  # of a cell: widens each query's cell range against rounding
_CHUNK_BUDGET = 2_000_000  # candidate work per chunk of queries (bounds a query's memory)
DENSE_PAIRS = 4096  # (point, obstacle) pairs up to which near_points_any tests every pair directly


def _expand_ranges(start: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ranges (start_i, count_i): (owner index i per element, start_i + k) concatenated."""
    count = np.asarray(count, dtype=np.int64)
    total = int(count.sum())
    owner = np.repeat(np.arange(len(count), dtype=np.int64), count)
    if total == 0:
        return owner, np.zeros(0, dtype=np.int64)
    first = np.cumsum(count) - count
    offs = np.arange(total, dtype=np.int64) - np.repeat(first, count)
    return owner, np.repeat(np.asarray(start, dtype=np.int64), count) + offs


@dataclass(frozen=True)
class GridIndex:
    """Uniform x-y grid over padded obstacle AABBs; build with `GridIndex.build(lo, hi)`."""

    lo: np.ndarray          # (N, 3) padded box minima [m]
    hi: np.ndarray          # (N, 3) padded box maxima [m]
    origin: np.ndarray      # (2,) grid origin x0, y0 [m]
    cell: float             # cell side [m]
    keys: np.ndarray        # (C,) sorted occupied cell keys ix * stride + iy
    stride: int
    start: np.ndarray       # (C + 1,) CSR offsets into `items`
    items: np.ndarray       # (E,) obstacle indices per cell, ascending within a cell
    big: np.ndarray         # obstacles spanning more than `max_cells` cells: candidates of every query
    pad: float

    @property
    def n(self) -> int:
        return len(self.lo)

    @staticmethod
    def build(lo, hi, cell: float | None = None, pad: float | None = None, max_cells: int = 256) -> "GridIndex":
        """Index the boxes lo (N,3) .. hi (N,3) [m]. `cell` defaults to twice the median x-y
        extent of the boxes (at least 1 m); `pad` as in the module docstring. A box touching more
        than `max_cells` cells is not registered in cells but kept in `big`, a list every query
        tests (so one huge building costs one entry, not its area in cells)."""
        lo = np.array(lo, dtype=float).reshape(-1, 3)
        hi = np.array(hi, dtype=float).reshape(-1, 3)
        if lo.shape != hi.shape or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("expected finite boxes lo (N,3) and hi (N,3)")
        if np.any(hi < lo):
            raise ValueError("expected hi >= lo for every box")
        n = len(lo)
        scale = float(max(np.max(np.abs(lo)) if n else 0.0, np.max(np.abs(hi)) if n else 0.0, 1.0))
        pad = 1e-9 * scale if pad is None else float(pad)
        lo, hi = lo - pad, hi + pad
        if cell is None:
            ext = np.max(hi[:, :2] - lo[:, :2], axis=1) if n else np.ones(1)
            cell = max(2.0 * float(np.median(ext)), 1.0)
        cell = float(cell)
        if not cell > 0:
            raise ValueError("expected cell > 0")
        origin = np.min(lo[:, :2], axis=0) if n else np.zeros(2)
        i0 = np.floor((lo[:, :2] - origin) / cell).astype(np.int64)
        i1 = np.floor((hi[:, :2] - origin) / cell).astype(np.int64)
        stride = int(i1[:, 1].max()) + 2 if n else 1
        nx, ny = i1[:, 0] - i0[:, 0] + 1, i1[:, 1] - i0[:, 1] + 1
        big = nx * ny > max_cells
        ob, flat = _expand_ranges(np.zeros(n, dtype=np.int64), np.where(big, 0, nx * ny))
        ix = i0[ob, 0] + flat // ny[ob]
        iy = i0[ob, 1] + flat % ny[ob]
        key = ix * stride + iy
        order = np.lexsort((ob, key))
        key, ob = key[order], ob[order]
        keys, first = np.unique(key, return_index=True)
        start = np.append(first, len(key)).astype(np.int64)
        return GridIndex(lo=lo, hi=hi, origin=origin, cell=cell, keys=keys, stride=stride, start=start,
                         items=ob.astype(np.int64), big=np.flatnonzero(big).astype(np.int64), pad=pad)

    # --- candidate gathering -----------------------------------------------------------------------
    def _cell_ranges(self, qlo: np.ndarray, qhi: np.ndarray):
        i0 = np.floor((qlo - self.origin) / self.cell - _MARGIN).astype(np.int64)
        i1 = np.floor((qhi - self.origin) / self.cell + _MARGIN).astype(np.int64)
        # clip to the occupied key range (cells outside it are empty)
        gmax = np.array([int(self.keys[-1] // self.stride), self.stride - 2])
        i0 = np.maximum(i0, 0)
        i1 = np.minimum(i1, gmax)
        nx = np.maximum(i1[:, 0] - i0[:, 0] + 1, 0)
        ny = np.maximum(i1[:, 1] - i0[:, 1] + 1, 0)
        return i0, ny, nx * ny

    def _chunks(self, qlo: np.ndarray, qhi: np.ndarray, budget: int | None = None):
        """Consecutive query slices whose candidate work (cells, or every obstacle for a wide
        query, plus the big list) stays within `budget`, so memory stays bounded."""
        budget = _CHUNK_BUDGET if budget is None else budget
        Q = len(qlo)
        if Q == 0 or self.n == 0 or len(self.keys) == 0:
            yield slice(0, Q)
            return
        _, _, ncell = self._cell_ranges(qlo, qhi)
        est = np.where(ncell > max(len(self.keys), 64), self.n, ncell) + len(self.big) + 1
        cum = np.cumsum(est)
        lo = 0
        while lo < Q:
            hi = int(np.searchsorted(cum, (cum[lo - 1] if lo else 0) + budget, side="right"))
            hi = min(max(hi, lo + 1), Q)
            yield slice(lo, hi)
            lo = hi

    def _candidates(self, qlo: np.ndarray, qhi: np.ndarray) -> np.ndarray:
        """Unique (query, obstacle) pairs (K,2), sorted, for every obstacle registered in a cell the
        query box qlo (Q,2) .. qhi (Q,2) touches, and every `big` obstacle (before any exact test).
        A query touching more cells than there are occupied cells (at least 64) takes every
        obstacle as a candidate instead of enumerating its cells."""
        Q = len(qlo)
        if Q == 0 or self.n == 0:
            return np.zeros((0, 2), dtype=np.int64)
        extra_q: list[np.ndarray] = []
        extra_o: list[np.ndarray] = []
        if len(self.keys) == 0:  # every obstacle is big
            return self._pairs_with(np.arange(Q, dtype=np.int64), self.big)
        i0, ny, ncell = self._cell_ranges(qlo, qhi)
        wide = ncell > max(len(self.keys), 64)
        if np.any(wide):
            w = self._pairs_with(np.flatnonzero(wide), np.arange(self.n, dtype=np.int64))
            extra_q.append(w[:, 0])
            extra_o.append(w[:, 1])
            ncell = np.where(wide, 0, ncell)
        if len(self.big):
            w = self._pairs_with(np.flatnonzero(~wide), self.big)
            extra_q.append(w[:, 0])
            extra_o.append(w[:, 1])
        q, flat = _expand_ranges(np.zeros(Q, dtype=np.int64), ncell)
        key = (i0[q, 0] + flat // ny[q]) * self.stride + (i0[q, 1] + flat % ny[q])
        pos = np.searchsorted(self.keys, key)
        pos_c = np.minimum(pos, len(self.keys) - 1)
        hit = self.keys[pos_c] == key
        q, pos_c = q[hit], pos_c[hit]
        cnt = self.start[pos_c + 1] - self.start[pos_c]
        owner, idx = _expand_ranges(self.start[pos_c], cnt)
        pairs_q = np.concatenate([q[owner]] + extra_q)
        pairs_o = np.concatenate([self.items[idx]] + extra_o)
        if len(pairs_q) == 0:
            return np.zeros((0, 2), dtype=np.int64)
        code = np.unique(pairs_q * self.n + pairs_o)
        return np.stack([code // self.n, code % self.n], axis=1)

    @staticmethod
    def _pairs_with(queries: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
        """Every (query, obstacle) combination (len(queries) * len(obstacles), 2)."""
        return np.stack([np.repeat(queries, len(obstacles)), np.tile(obstacles, len(queries))], axis=1)

    # --- queries -----------------------------------------------------------------------------------
    def spheres(self, centres, radii) -> np.ndarray:
        """(K,2) pairs (sphere, obstacle), sorted: distance(centre, padded AABB) <= radius."""
        c = np.asarray(centres, dtype=float).reshape(-1, 3)
        r = np.broadcast_to(np.asarray(radii, dtype=float), (len(c),))
        if np.any(~np.isfinite(c)) or np.any(~(r >= 0)) or np.any(~np.isfinite(r)):
            raise ValueError("expected finite centres and finite radii >= 0")
        qlo, qhi = c[:, :2] - r[:, None], c[:, :2] + r[:, None]
        out = [np.zeros((0, 2), dtype=np.int64)]
        for sl in self._chunks(qlo, qhi):
            cand = self._candidates(qlo[sl], qhi[sl])
            if len(cand) == 0:
                continue
            cand[:, 0] += sl.start
            cc, rr = c[cand[:, 0]], r[cand[:, 0]]
            d = np.maximum(np.maximum(self.lo[cand[:, 1]] - cc, cc - self.hi[cand[:, 1]]), 0.0)
            out.append(cand[np.einsum("ij,ij->i", d, d) <= rr * rr])
        return np.concatenate(out)

    def near_points(self, points, r) -> np.ndarray:
        """(K,2) pairs (point, obstacle), sorted: the point is within r [m] of the padded AABB."""
        return self.spheres(points, r)

    def near_points_any(self, points, r) -> np.ndarray:
        """Sorted unique obstacle indices within r [m] of at least one of the points (P,3).
        Few (point, obstacle) pairs (<= DENSE_PAIRS, e.g. a scan of a handful of buildings): every
        pair tested directly with `spheres`' predicate, without the grid (same result)."""
        c = np.asarray(points, dtype=float).reshape(-1, 3)
        if len(c) * len(self.lo) > DENSE_PAIRS:
            return np.unique(self.spheres(points, r)[:, 1])
        rr = np.broadcast_to(np.asarray(r, dtype=float), (len(c),))
        if np.any(~np.isfinite(c)) or np.any(~(rr >= 0)) or np.any(~np.isfinite(rr)):
            raise ValueError("expected finite centres and finite radii >= 0")
        d = np.maximum(np.maximum(self.lo[None] - c[:, None], c[:, None] - self.hi[None]), 0.0)  # (P, N, 3)
        d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
        return np.flatnonzero(np.any(d2 <= (rr * rr)[:, None], axis=0)).astype(np.int64)

    def segments_2d(self, a, b, r) -> np.ndarray:
        """(K,2) pairs (segment, obstacle), sorted: the obstacle's padded 2-D AABB meets the
        bounding box of segment a_s-b_s (a, b (S,2) [m]) grown by r >= 0 [m]."""
        a = np.asarray(a, dtype=float).reshape(-1, 2)
        b = np.asarray(b, dtype=float).reshape(-1, 2)
        r = np.broadcast_to(np.asarray(r, dtype=float), (len(a),))
        if a.shape != b.shape or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))) or np.any(~(r >= 0)):
            raise ValueError("expected finite segments a, b (S,2) and radii r >= 0")
        qlo = np.minimum(a, b) - r[:, None]
        qhi = np.maximum(a, b) + r[:, None]
        out = [np.zeros((0, 2), dtype=np.int64)]
        for sl in self._chunks(qlo, qhi):
            cand = self._candidates(qlo[sl], qhi[sl])
            if len(cand) == 0:
                continue
            cand[:, 0] += sl.start
            s, o = cand[:, 0], cand[:, 1]
            out.append(cand[np.all((self.lo[o, :2] <= qhi[s]) & (qlo[s] <= self.hi[o, :2]), axis=1)])
        return np.concatenate(out)

    def corridor(self, polyline, w: float, z_lo: float = -np.inf, z_hi: float = np.inf) -> np.ndarray:
        """Sorted obstacle indices whose padded 2-D AABB is within distance w [m] of the polyline
        (P,2) and whose padded z extent meets [z_lo, z_hi] [m]."""
        p = np.asarray(polyline, dtype=float).reshape(-1, 2)
        if len(p) == 0 or not np.all(np.isfinite(p)) or not w >= 0 or not z_lo <= z_hi:
            raise ValueError("expected a finite polyline (P,2), w >= 0 and z_lo <= z_hi")
        a, b = (p[:-1], p[1:]) if len(p) > 1 else (p, p)
        pairs = self.segments_2d(a, b, w)
        if len(pairs) == 0:
            return np.zeros(0, dtype=np.int64)
        s, o = pairs[:, 0], pairs[:, 1]
        zk = (self.lo[o, 2] <= z_hi) & (z_lo <= self.hi[o, 2])
        s, o = s[zk], o[zk]
        d = segment_box_distance(a[s], b[s], self.lo[o, :2], self.hi[o, :2])
        return np.unique(o[d <= w])


def _point_box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    d = np.maximum(np.maximum(lo - p, p - hi), 0.0)
    return np.hypot(d[:, 0], d[:, 1])


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    t = np.where(L2 > 0, np.einsum("ij,ij->i", p - a, ab) / np.where(L2 > 0, L2, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    q = a + t[:, None] * ab
    return np.hypot(p[:, 0] - q[:, 0], p[:, 1] - q[:, 1])


def segment_box_distance(a, b, lo, hi) -> np.ndarray:
    """Euclidean distance [m] between segments a-b (K,2) and rectangles lo..hi (K,2), row by row
    (0 where they meet): the minimum of the endpoint-to-rectangle and corner-to-segment distances
    when disjoint, which is exact for two convex sets in the plane."""
    a, b, lo, hi = (np.asarray(v, dtype=float).reshape(-1, 2) for v in (a, b, lo, hi))
    d = np.minimum(_point_box_distance(a, lo, hi), _point_box_distance(b, lo, hi))
    for cx, cy in ((lo[:, 0], lo[:, 1]), (hi[:, 0], lo[:, 1]), (hi[:, 0], hi[:, 1]), (lo[:, 0], hi[:, 1])):
        d = np.minimum(d, _point_segment_distance(np.stack([cx, cy], axis=1), a, b))
    return np.where(segment_meets_box(a, b, lo, hi), 0.0, d)


def segment_meets_box(a, b, lo, hi) -> np.ndarray:
    """Whether segment a-b meets the closed rectangle lo..hi, row by row (Liang-Barsky clipping)."""
    a, b, lo, hi = (np.asarray(v, dtype=float).reshape(-1, 2) for v in (a, b, lo, hi))
    t0 = np.zeros(len(a))
    t1 = np.ones(len(a))
    ok = np.ones(len(a), dtype=bool)
    dv = b - a
    for k in range(2):
        for p, q in ((-dv[:, k], a[:, k] - lo[:, k]), (dv[:, k], hi[:, k] - a[:, k])):
            zero = p == 0
            ok &= ~(zero & (q < 0))
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(zero, 0.0, q / np.where(zero, 1.0, p))
            t0 = np.where(~zero & (p < 0), np.maximum(t0, t), t0)
            t1 = np.where(~zero & (p > 0), np.minimum(t1, t), t1)
    return ok & (t0 <= t1)


def obstacle_boxes(obstacles) -> tuple[np.ndarray, np.ndarray]:
    """(lo (N,3), hi (N,3)) [m]: the AABB of each prism of an `ObstacleSet` (footprint x-y extent,
    z_min..z_max)."""
    prisms = obstacles.prisms
    n = len(prisms)
    lo, hi = np.empty((n, 3)), np.empty((n, 3))
    if n == 0:
        return lo, hi
    fps = [pr.footprint for pr in prisms]
    counts = np.fromiter(map(len, fps), dtype=np.int64, count=n)
    starts = np.cumsum(counts) - counts
    V = np.concatenate(fps)
    lo[:, :2] = np.minimum.reduceat(V, starts, axis=0)
    hi[:, :2] = np.maximum.reduceat(V, starts, axis=0)
    lo[:, 2] = np.fromiter((pr.z_min for pr in prisms), dtype=float, count=n)
    hi[:, 2] = np.fromiter((pr.z_max for pr in prisms), dtype=float, count=n)
    return lo, hi


def ellipsoid_bounding_radii(cov, c2: float) -> np.ndarray:
    """(M,) radius [m] of the smallest centred sphere containing each ellipsoid
    {z : (z - m)^T S^-1 (z - m) <= c2} for position covariances S (M,3,3) [m^2]: sqrt(c2 * l_max),
    l_max the largest eigenvalue (negative round-off clipped to 0). Feed these with the means to
    `GridIndex.spheres` for the tube scan's candidates."""
    S = np.asarray(cov, dtype=float).reshape(-1, 3, 3)
    lam = np.linalg.eigvalsh(0.5 * (S + np.swapaxes(S, 1, 2)))[:, -1]
    return np.sqrt(float(c2) * np.maximum(lam, 0.0))


def index_obstacles(obstacles, cell: float | None = None, pad: float | None = None) -> GridIndex:
    """The grid index of an `ObstacleSet` (indices are positions in `obstacles.prisms`)."""
    lo, hi = obstacle_boxes(obstacles)
    return GridIndex.build(lo, hi, cell=cell, pad=pad)


def obstacle_spheres(obstacles) -> tuple[np.ndarray, np.ndarray]:
    """(centre (N,3), radius (N,)) [m] of each prism's bounding sphere (`Prism.bounding_sphere`:
    footprint centroid at mid-height, radius hypot(largest vertex distance, half height)), computed
    in bulk. Equal to the per-prism method up to rounding (a few ulps; the index pads for that)."""
    prisms = obstacles.prisms
    n = len(prisms)
    if n == 0:
        return np.zeros((0, 3)), np.zeros(0)
    fps = [pr.footprint for pr in prisms]
    counts = np.fromiter(map(len, fps), dtype=np.int64, count=n)
    starts = np.cumsum(counts) - counts
    V = np.concatenate(fps)
    cxy = np.add.reduceat(V, starts, axis=0) / counts[:, None]
    r2 = np.maximum.reduceat(np.sum((V - np.repeat(cxy, counts, axis=0)) ** 2, axis=1), starts)
    zlo = np.fromiter((pr.z_min for pr in prisms), dtype=float, count=n)
    zhi = np.fromiter((pr.z_max for pr in prisms), dtype=float, count=n)
    centre = np.column_stack([cxy, 0.5 * (zlo + zhi)])
    return centre, np.hypot(np.sqrt(r2), 0.5 * (zhi - zlo))


@dataclass(frozen=True)
class ObstacleIndex:
    """The spatial indexes of one `ObstacleSet` (built once, `obstacle_index`): `boxes` over the
    prisms' AABBs (the planner corridor, point queries) and `spheres` over the cubes
    [c - s, c + s] around each bounding sphere (c, r) with s = r (1 + 1e-9) + 1e-6 m, so that
    `spheres.spheres(p, R)` returns every obstacle whose bounding sphere a ball (p, R) meets (the
    scan's sphere prefilter) and more. centre, radius: the bounding spheres (N,3), (N,) [m]."""

    boxes: GridIndex
    spheres: GridIndex
    centre: np.ndarray
    radius: np.ndarray

    @property
    def n(self) -> int:
        return self.boxes.n


def _build_index(obstacles) -> ObstacleIndex:
    lo, hi = obstacle_boxes(obstacles)
    c, r = obstacle_spheres(obstacles)
    s = (r * (1.0 + 1e-9) + 1e-6)[:, None]
    return ObstacleIndex(boxes=GridIndex.build(lo, hi), spheres=GridIndex.build(c - s, c + s), centre=c, radius=r)


_INDEX_CACHE = IdentityCache()


def obstacle_index(obstacles) -> ObstacleIndex:
    """`ObstacleIndex` of an `ObstacleSet`, cached by object identity (the set is frozen)."""
    return _INDEX_CACHE.get(obstacles, _build_index)
