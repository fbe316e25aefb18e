"""Space-time volumes that contain a probability tube, and the search for volumes that meet.

One construction for every consumer: the fleet conflict check of `sutm batch` uses these volumes in
the local frame, and the F3548 operational intent (pipeline/utm/intent.py) converts the same
volumes to WGS84 (outline vertices to lat/lng, the altitude band to ellipsoidal heights, the times
to RFC 3339). Frame: local, x east, y north, z up [m]; times relative to the plan's start [s].

Construction (all conservative), for a tube of times t (N,), centres (N,3), position covariances
(N,3,3) and the beta-ellipsoid (z - m)^T S^-1 (z - m) <= c^2:
* per instant the horizontal projection of the 3-D ellipsoid is the ellipse u^T S_xy^-1 u <= c^2;
  it lies inside the affine image of the regular k-gon circumscribing the unit circle (vertex
  radius 1/cos(pi/k)) under c*chol(S_xy);
* the flight is cut into segments (<= max_segment_s and <= max_segment_m of path); consecutive
  segments share their boundary instant, so they overlap in space and time. A segment's outline is
  the convex hull of its instants' polygons (it also contains every convex combination of
  consecutive ellipses, i.e. the motion between tube samples), buffered by `margin_m` (mitre
  joins), densified to edges <= max_edge_m;
* altitude band: min/max over the segment of z -/+ c*sqrt(S_zz), -/+ margin;
* times: the segment's instants widened by the along-track uncertainty over the ground speed,
  c*sigma_along/max(|v|, v_min), capped at max_time_pad_s, plus clock_margin_s.

`candidate_pairs` is the one search for volumes of different owners that may meet (the batch's
local volumes and the deconfliction of geodetic intents both use it): a sweep over the volumes
sorted by start time visits every pair whose (tolerance-widened) windows overlap once, then the
altitude bands and the bounding boxes are compared vectorized; the caller tests the survivors'
outlines exactly. The cost is proportional to the pairs that are close in time, not the fleet².
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np


@dataclass(frozen=True)
class VolumeConfig:
    """Knobs of the construction (SI units): margin_m pads outline and band (vehicle half-size +
    geodesy/rounding); sides: k of the circumscribed k-gons."""

    margin_m: float = 1.0
    sides: int = 16
    max_segment_s: float = 10.0
    max_segment_m: float = 40.0
    max_edge_m: float = 500.0
    v_min: float = 0.5
    max_time_pad_s: float = 30.0
    clock_margin_s: float = 1.0


@dataclass(frozen=True)
class TubeVolumes:
    """V volumes: t0, t1 (V,) [s] relative to the plan's start; z_lo, z_hi (V,) [m]; polygons:
    list of (K_v, 2) counter-clockwise convex outline vertices [m] (no repeated closing vertex);
    index: (V, 2) first and last tube instant of each segment."""

    t0: np.ndarray
    t1: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray
    polygons: list
    index: np.ndarray

    def __len__(self) -> int:
        return int(self.t0.shape[0])

    def as_row(self) -> tuple:
        """(t0, t1, z_lo, z_hi, polygons) as plain arrays (what the batch stores per plan)."""
        return self.t0, self.t1, self.z_lo, self.z_hi, self.polygons


def segments(t: np.ndarray, centre: np.ndarray, max_s: float, max_m: float) -> list[tuple[int, int]]:
    """Index ranges [a, b] (inclusive, consecutive ones share an index) covering 0..N-1."""
    n = len(t)
    if n == 1:
        return [(0, 0)]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centre[:, :2], axis=0), axis=1))])
    out, a = [], 0
    while a < n - 1:
        # the largest b with t[b] - t[a] <= max_s and s[b] - s[a] <= max_m (at least a + 1)
        # (the differences as the loop `while t[b+1] - t[a] <= max_s ...` would compute them)
        bt = a + int(np.searchsorted(t[a:] - t[a], max_s, side="right")) - 1
        bs = a + int(np.searchsorted(s[a:] - s[a], max_m, side="right")) - 1
        b = min(max(a + 1, min(bt, bs)), n - 1)
        out.append((a, b))
        a = b
    return out


_DIRECTIONS = np.array([[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]], float)


@nb.njit(cache=True)
def _hull_candidates_kernel(flat, starts, sizes, D, keep):
    """keep[p] = False for the points strictly inside their group's 8-direction extreme polygon
    (`_hull_candidates`), one pass per group without temporaries."""
    ext = np.empty((8, 2))
    ex = np.empty(8)
    ey = np.empty(8)
    L = np.empty(8)
    for g in range(starts.shape[0]):
        s0 = starts[g]
        n = sizes[g]
        if n <= 8:
            continue
        mag = 0.0
        for d in range(8):  # the first point of largest projection (np.argmax's choice)
            best = -np.inf
            arg = s0
            for q in range(s0, s0 + n):
                v = flat[q, 0] * D[d, 0] + flat[q, 1] * D[d, 1]
                if v > best:
                    best = v
                    arg = q
            ext[d, 0] = flat[arg, 0]
            ext[d, 1] = flat[arg, 1]
        nlive = 0
        for d in range(8):
            e = (d + 1) % 8
            ex[nlive] = ext[e, 0] - ext[d, 0]
            ey[nlive] = ext[e, 1] - ext[d, 1]
            L[nlive] = math.hypot(ex[nlive], ey[nlive])
            if L[nlive] > 0:  # edges between distinct extreme points only
                ext[nlive, 0] = ext[d, 0]
                ext[nlive, 1] = ext[d, 1]
                nlive += 1
        if nlive == 0:
            continue
        for q in range(s0, s0 + n):
            mag = max(mag, abs(flat[q, 0]), abs(flat[q, 1]))
        tol = 1e-9 * (1.0 + mag)
        for q in range(s0, s0 + n):
            inside = True
            for d in range(nlive):
                cr = ex[d] * (flat[q, 1] - ext[d, 1]) - ey[d] * (flat[q, 0] - ext[d, 0])
                if not cr > tol * L[d]:
                    inside = False
                    break
            if inside:
                keep[q] = False


@nb.njit(cache=True)
def _hull_chain_kernel(flat, starts, sizes, keep):
    """keep[p] = False for the kept points of each group that Andrew's monotone chain shows are no
    hull vertex: p lies more than tol = 1e-9 (1 + |coordinates|) metres on the inner side of a chord
    p0 -> c between two points of the group before and after it in (x, y) order, in the lower chain
    and again in the upper chain. Such a point is above a chord of the lower hull and below one of
    the upper hull, so it is no vertex; points within tol of a chord (near-collinear, rounding)
    stay. The survivors are a superset of the group's hull vertices (tested against shapely)."""
    for g in range(starts.shape[0]):
        s0 = starts[g]
        n = sizes[g]
        m = 0
        mag = 0.0
        for q in range(s0, s0 + n):
            if keep[q]:
                m += 1
                mag = max(mag, abs(flat[q, 0]), abs(flat[q, 1]))
        if m <= 3:
            continue
        tol = 1e-9 * (1.0 + mag)
        idx = np.empty(m, np.int64)
        xs = np.empty(m)
        j = 0
        for q in range(s0, s0 + n):
            if keep[q]:
                idx[j] = q
                xs[j] = flat[q, 0]
                j += 1
        order = idx[np.argsort(xs, kind="mergesort")]
        for a in range(1, m):  # ties in x ordered by y (insertion sort within runs of equal x)
            v = order[a]
            b = a - 1
            while b >= 0 and flat[order[b], 0] == flat[v, 0] and flat[order[b], 1] > flat[v, 1]:
                order[b + 1] = order[b]
                b -= 1
            order[b + 1] = v
        survives = np.zeros(n, np.bool_)
        stack = np.empty(m, np.int64)
        for sign in (1.0, -1.0):  # the lower chain (left turns), then the upper chain (right turns)
            top = 0
            for a in range(m):
                c = order[a]
                while top >= 2:
                    p0 = stack[top - 2]
                    p1 = stack[top - 1]
                    ux = flat[p1, 0] - flat[p0, 0]
                    uy = flat[p1, 1] - flat[p0, 1]
                    wx = flat[c, 0] - flat[p0, 0]
                    wy = flat[c, 1] - flat[p0, 1]
                    # sign * (u x w) = |w| x (signed distance of p1 from the chord, > 0 on the hull's side)
                    if sign * (ux * wy - uy * wx) < -tol * math.hypot(wx, wy):
                        top -= 1
                    else:
                        break
                stack[top] = c
                top += 1
            for a in range(top):
                survives[stack[a] - s0] = True
        for a in range(m):
            q = order[a]
            if not survives[q - s0]:
                keep[q] = False


def _hull_candidates(flat: np.ndarray, starts: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(P,) bool: the points of each group (flat[starts[g]:starts[g] + sizes[g]]) that may be convex
    hull vertices of their group. Akl-Toussaint: a point strictly inside the polygon of the group's
    extreme points in 8 directions (at more than 1e-9 of the coordinates' magnitude from every edge)
    is strictly inside the hull, so dropping it leaves the hull unchanged. Groups of <= 8 points keep
    all. Compiled (the per-group numpy form, `_hull_candidates_loop`, kept as its test oracle, cost
    ~10 numpy calls and (n, 8) temporaries per segment)."""
    keep = np.ones(len(flat), bool)
    if len(flat):
        _hull_candidates_kernel(np.ascontiguousarray(flat, float), np.asarray(starts, np.int64),
                                np.asarray(sizes, np.int64), _DIRECTIONS, keep)
    return keep


def _hull_superset(flat: np.ndarray, starts: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(P,) bool: a superset of each group's convex hull vertices, small enough that the convex
    hull itself (GEOS) costs little: `_hull_candidates` (O(n) octagon test), then the monotone
    chain over its survivors (`_hull_chain_kernel`). On one city tube (measured once, outside
    the repository's benchmarks) 21 % of the polygon vertices passed the octagon test and ~5 % the
    chain. The hull of the survivors is the hull of
    the group (it contains every vertex and lies inside the group's hull)."""
    keep = _hull_candidates(flat, starts, sizes)
    if len(flat):
        _hull_chain_kernel(np.ascontiguousarray(flat, float), np.asarray(starts, np.int64),
                           np.asarray(sizes, np.int64), keep)
    return keep


def _hull_candidates_loop(flat: np.ndarray, starts: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """`_hull_candidates` one group at a time: the plain form, kept as its test oracle."""
    keep = np.ones(len(flat), bool)
    for s0, n in zip(np.asarray(starts).tolist(), np.asarray(sizes).tolist()):
        q = flat[s0:s0 + n]
        if n <= 8:
            continue
        ext = q[np.argmax(q @ _DIRECTIONS.T, axis=0)]  # (8,2), counter-clockwise around the hull
        e1 = np.roll(ext, -1, axis=0)
        ex, ey = e1[:, 0] - ext[:, 0], e1[:, 1] - ext[:, 1]
        L = np.hypot(ex, ey)
        live = L > 0
        if not live.any():
            continue
        ext, ex, ey, L = ext[live], ex[live], ey[live], L[live]
        cr = ex[None] * (q[:, 1:2] - ext[None, :, 1]) - ey[None] * (q[:, 0:1] - ext[None, :, 0])
        tol = 1e-9 * (1.0 + float(np.abs(q).max()))
        keep[s0:s0 + n] = ~np.all(cr > tol * L[None], axis=1)
    return keep


@nb.njit(cache=True)
def _instants_kernel(centre, cov, L, vel, unit, c, v_min, max_pad, pts, vhalf, pad):
    """Per instant i: pts[i, j] = centre_xy + c L_i u_j (the k-gon, each coordinate the two products
    summed in that order, as the numpy form centre + c (L[..., 0] u_0 + L[..., 1] u_1) does), vhalf[i]
    = c sqrt(S_zz), pad[i] = min(c sigma_along / max(|v_xy|, v_min), max_pad) with sigma_along^2 =
    a^T S_xy a, a the horizontal unit velocity (0 below 1e-9 m/s). One pass, no (n, k, 2, 2)
    temporaries (the numpy form took ~0.3 ms of a 490-instant city tube)."""
    for i in range(centre.shape[0]):
        for j in range(unit.shape[0]):
            for r in range(2):
                pts[i, j, r] = centre[i, r] + c * (L[i, r, 0] * unit[j, 0] + L[i, r, 1] * unit[j, 1])
        vhalf[i] = c * math.sqrt(max(cov[i, 2, 2], 0.0))
        vx = vel[i, 0]
        vy = vel[i, 1]
        speed = math.sqrt(vx * vx + vy * vy)
        if speed > 1e-9:
            ax = vx / speed
            ay = vy / speed
        else:
            ax = 0.0
            ay = 0.0
        q = ax * (cov[i, 0, 0] * ax + cov[i, 0, 1] * ay) + ay * (cov[i, 1, 0] * ax + cov[i, 1, 1] * ay)
        pad[i] = min(c * math.sqrt(max(q, 0.0)) / max(speed, v_min), max_pad)


def _instants(t, centre, cov, c, cfg, margin, max_s, max_m):
    """Per instant, what both constructions need: (t, centre, margin, max_s, max_m, pts (n,k,2) the
    k-gon circumscribing the horizontal ellipse at scale c [m], vhalf (n,) its vertical half-height
    [m], pad (n,) the along-track time pad [s]); None for an empty tube."""
    t = np.asarray(t, float)
    centre = np.asarray(centre, float)
    cov = 0.5 * (np.asarray(cov, float) + np.swapaxes(np.asarray(cov, float), 1, 2))
    margin = cfg.margin_m if margin is None else float(margin)
    max_s = cfg.max_segment_s if max_s is None else float(max_s)
    max_m = cfg.max_segment_m if max_m is None else float(max_m)
    n = len(t)
    if n == 0:
        return None
    k = cfg.sides
    Sxy = cov[:, :2, :2] + np.eye(2) * 1e-12 * max(1.0, float(np.abs(cov).max()))
    L = np.linalg.cholesky(Sxy)
    ang = 2 * np.pi * (np.arange(k) + 0.5) / k
    unit = np.column_stack([np.cos(ang), np.sin(ang)]) / math.cos(math.pi / k)      # (k,2)
    vel = np.gradient(centre, t, axis=0) if n > 1 else np.zeros_like(centre)
    pts = np.empty((n, k, 2))
    vhalf = np.empty(n)
    pad = np.empty(n)
    _instants_kernel(np.ascontiguousarray(centre), np.ascontiguousarray(cov), np.ascontiguousarray(L),
                     np.ascontiguousarray(vel), unit, float(c), float(cfg.v_min), float(cfg.max_time_pad_s),
                     pts, vhalf, pad)
    return t, centre, margin, max_s, max_m, pts, vhalf, pad


def _empty_volumes() -> TubeVolumes:
    z = np.zeros(0)
    return TubeVolumes(z, z, z, z, [], np.zeros((0, 2), np.int64))


def tube_volumes(t, centre, cov, c: float, cfg: VolumeConfig = VolumeConfig(), margin: float | None = None,
                 max_s: float | None = None, max_m: float | None = None) -> TubeVolumes:
    """The volumes of a tube at ellipsoid scale c (see the module docstring); margin, max_s, max_m
    default to cfg's. All segments in one vectorized pass (points that cannot be hull vertices
    dropped first, `_hull_superset`); identical to `tube_volumes_reference` (tested)."""
    import shapely

    prepared = _instants(t, centre, cov, c, cfg, margin, max_s, max_m)
    if prepared is None:
        return _empty_volumes()
    t, centre, margin, max_s, max_m, pts, vhalf, pad = prepared
    k = cfg.sides
    seg = np.array(segments(t, centre, max_s, max_m), np.int64).reshape(-1, 2)
    a, b = seg[:, 0], seg[:, 1]
    cnt = b - a + 1
    inst = np.concatenate([np.arange(x, y + 1) for x, y in seg.tolist()])
    first = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    flat = pts[inst].reshape(-1, 2)
    owner = np.repeat(np.arange(len(seg)), cnt * k)
    keep = _hull_superset(flat, first * k, cnt * k)
    # a linestring through a group's points has the same hull as their multipoint, at a fraction of
    # the construction cost (one geometry, not one per point); every group keeps >= 2 points
    hull = shapely.convex_hull(shapely.linestrings(flat[keep], indices=owner[keep]))
    hull = shapely.segmentize(shapely.buffer(hull, margin, join_style="mitre"), cfg.max_edge_m)
    xy, ix = shapely.get_coordinates(shapely.get_exterior_ring(hull), return_index=True)
    polys = [np.asarray(p[:-1]) for p in np.split(xy, np.flatnonzero(np.diff(ix)) + 1)]
    zl = np.minimum.reduceat(centre[inst, 2] - vhalf[inst], first) - margin
    zh = np.maximum.reduceat(centre[inst, 2] + vhalf[inst], first) + margin
    p = np.maximum.reduceat(pad[inst], first) + cfg.clock_margin_s
    return TubeVolumes(t[a] - p, t[b] + p, zl, zh, polys, seg)


def tube_volumes_reference(t, centre, cov, c: float, cfg: VolumeConfig = VolumeConfig(), margin: float | None = None,
                 max_s: float | None = None, max_m: float | None = None) -> TubeVolumes:
    """`tube_volumes` one segment at a time, every polygon vertex handed to the convex hull: the
    plain construction, kept as the reference the fast one is tested against (identical output)."""
    import shapely

    prepared = _instants(t, centre, cov, c, cfg, margin, max_s, max_m)
    if prepared is None:
        return _empty_volumes()
    t, centre, margin, max_s, max_m, pts, vhalf, pad = prepared
    k = cfg.sides
    t0, t1, zl, zh, polys, idx = [], [], [], [], [], []
    for a, b in segments(t, centre, max_s, max_m):
        hull = shapely.multipoints(pts[a:b + 1].reshape(-1, 2)).convex_hull.buffer(margin, join_style="mitre")
        hull = shapely.segmentize(hull, cfg.max_edge_m)
        polys.append(np.asarray(shapely.get_coordinates(hull.exterior))[:-1])
        zl.append(float(np.min(centre[a:b + 1, 2] - vhalf[a:b + 1])) - margin)
        zh.append(float(np.max(centre[a:b + 1, 2] + vhalf[a:b + 1])) + margin)
        p = float(np.max(pad[a:b + 1])) + cfg.clock_margin_s
        t0.append(float(t[a]) - p)
        t1.append(float(t[b]) + p)
        idx.append((a, b))
    return TubeVolumes(np.array(t0), np.array(t1), np.array(zl), np.array(zh), polys, np.array(idx, np.int64))


def _time_pairs(t0: np.ndarray, t1: np.ndarray, max_pairs: int):
    """Index pairs (i, j), i != j, with overlapping [t0, t1] windows, each once; yielded in blocks."""
    order = np.argsort(t0, kind="stable")
    s0, s1 = t0[order], t1[order]
    hi = np.searchsorted(s0, s1, side="right")  # j in (i, hi_i) start no later than i ends
    lo = np.arange(len(s0)) + 1
    counts = np.maximum(hi - lo, 0)
    start = 0
    while start < len(s0):
        csum = np.cumsum(counts[start:])
        stop = start + max(1, int(np.searchsorted(csum, max_pairs, side="right")))
        c = counts[start:stop]
        if c.sum():
            i = np.repeat(np.arange(start, stop), c)
            offs = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
            j = lo[i] + offs
            yield order[i], order[j]
        start = stop


def candidate_pairs(owner, t0, t1, z_lo, z_hi, bbox, tol_t: float = 0.0, tol_z: float = 0.0, pad: float = 0.0,
                    max_pairs: int = 5_000_000):
    """Yield blocks (i, j) of volume index pairs of different owners whose time windows (widened by
    tol_t), altitude bands (tol_z) and bounding boxes bbox (V, 4) [x_min, y_min, x_max, y_max]
    (widened by pad, in the boxes' units) overlap. Each unordered pair at most once."""
    owner = np.asarray(owner)
    t0 = np.asarray(t0, float)
    t1 = np.asarray(t1, float) + tol_t
    z_lo = np.asarray(z_lo, float)
    z_hi = np.asarray(z_hi, float) + tol_z
    bb = np.asarray(bbox, float).reshape(-1, 4)
    lo_x, lo_y, hi_x, hi_y = bb[:, 0] - pad, bb[:, 1] - pad, bb[:, 2] + pad, bb[:, 3] + pad
    for i, j in _time_pairs(t0, t1, max_pairs):
        keep = owner[i] != owner[j]
        keep &= (z_lo[i] <= z_hi[j]) & (z_lo[j] <= z_hi[i])
        keep &= (lo_x[i] <= hi_x[j]) & (lo_x[j] <= hi_x[i]) & (lo_y[i] <= hi_y[j]) & (lo_y[j] <= hi_y[i])
        if keep.any():
            yield i[keep], j[keep]
