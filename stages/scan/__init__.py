"""Collision scan of a probability tube against prism obstacles (paper sec. 3.2, QP (7); eqs. 9-11).

Core quantity, for an ellipsoid centre m [m], position covariance Sigma [m^2] and a convex prism
P = {z : A z <= b} (unit outward normals):

    c*^2 = min_{z in P} (z - m)^T Sigma^{-1} (z - m)            (dimensionless)

The beta-ellipsoid {(w-m)^T Sigma^{-1} (w-m) <= c^2} meets P iff c*^2 < c^2 (a violation; c*^2 = c^2
touches and counts as safe). The signed clearance (CompObsDist, Algorithm 3) is

    d = sup{ d : c*^2 of P(d) = {A z <= b + d} >= c^2 } = min_{z in E} max_k (a_k.z - b_k)   [m],

how far every face may move outward (d > 0) or must move inward (d < 0) before the tube touches.
d >= -r, r the Chebyshev radius: if E reaches the prism's deepest points no shrinking helps, d = -r.

Exact method (face enumeration). The minimiser lies in the relative interior of one face of P
(the solid, a facet, an edge or a vertex), and on that face's affine hull {A_S z = b_S} it is the
unconstrained minimiser
    y = (A_S Sigma A_S^T)^{-1} (A_S m - b_S),  z = m - Sigma A_S^T y,  value = (A_S m - b_S).y.
Every feasible candidate is an upper bound and the true face gives the optimum, so c*^2 is the
smallest value over the primal-feasible candidates: for a prism with K footprint edges 6K+2 faces
plus the solid (26 for a box). For P(d) each candidate value is a convex quadratic in d, so d is
the smallest root (value = c^2) whose candidate is feasible in P(d); shrinking may change the face
structure of a general polygon prism, so for a violating pair (d < 0) the clearance enumerates
all intersections of <= 3 independent planes (a box keeps its structure; growing keeps every
structure, so d >= 0 needs only the true faces). Both are batched in numba kernels.

Certified (issue 13): every exact c*^2 is a bracket [lower, upper] from a primal point and a
dual-feasible multiplier vector (weak duality), checked in the kernel with tolerances scaled to
the problem; unclosed gaps fall back to a dual ascent and are counted; the verdict and `c2star`
use the LOWER bound. Every clearance d is checked against the certified c*^2 of P(d) and found
again by bisection if that fails, so d is never optimistic. Details in `certify.py`.

Package layout: `pack.py` (packing on top of `geometry.pack_halfspaces`), the numba kernels in
`faces.py` (face enumeration), `certify.py` (certificates, per-pair kernels) and `kernels.py` (tube
scans), this module (public API), `crosscheck.py` (the numpy box method and the OSQP oracle -- cross-checks
for tests and benchmarks, not part of `__all__`).

Regularisation: every covariance is used as Sigma + eps*I with eps = 1e-12 * max(trace Sigma, 1) m^2,
so a zero covariance (known initial state) is a tiny sphere: c*^2 = 0 if the centre is inside or on
the prism, and a huge number otherwise. Feasibility tolerance 1e-9*(1 + rho + |m - ref|) m, with
rho the prism's bounding radius and ref its bounding-sphere centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import ObstacleSet, Prism
from ..tube import TubeResult
from . import certify as _cert
from . import kernels as _k
from .crosscheck import OsqpProjector, _box_c2_numpy  # noqa: F401  (cross-checks, not in __all__)
from .kernels import TOL_REL  # noqa: F401
from .bounds import tube_radius
from .pack import REG_REL, PackedObstacles, _packed, pack_obstacles, pack_prisms, regularize_cov, select

__all__ = [
    "REG_REL",
    "regularize_cov",
    "mahalanobis_to_prism",
    "mahalanobis_bounds",
    "clearance_to_prism",
    "PackedObstacles",
    "pack_obstacles",
    "ScanResult",
    "scan_tube",
]


def _as_batch(center, cov) -> tuple[np.ndarray, np.ndarray]:
    center = np.ascontiguousarray(np.atleast_2d(np.asarray(center, dtype=float)))
    cov = np.ascontiguousarray(np.asarray(cov, dtype=float).reshape(-1, 3, 3))
    if center.shape[1] != 3 or cov.shape[0] != center.shape[0]:
        raise ValueError(f"center (N,3) and cov (N,3,3) must match, got {center.shape} and {cov.shape}")
    return center, cov


def mahalanobis_bounds(center, cov, prism: Prism) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Certified bracket of c*^2 per ellipsoid: (lower (N,), upper (N,), status (N,) int).

    lower: weak-duality bound, rigorous up to float64 rounding (the margin is subtracted); upper:
    value of a primal point feasible to within the scaled tolerance; status 0 closed by the
    enumeration, 1 closed by the dual-ascent fallback, 2 not closed (lower is still valid).
    """
    center, cov = _as_batch(center, cov)
    pk = _packed(prism)
    return _cert._pairs_c2_kernel(
        center, cov, np.zeros(len(center), dtype=np.int64), pk.max_faces,
        pk.ref, pk.rho, pk.A, pk.b, pk.foff, pk.fsets, pk.fsize, pk.fsoff,
    )  # fmt: skip


def mahalanobis_to_prism(center, cov, prism: Prism, method: str = "exact") -> np.ndarray:
    """c*^2 (N,) = min over z in the prism of (z-m)^T Sigma^{-1} (z-m) for centres (N,3) [m], cov (N,3,3) [m^2].

    method: "exact" (certified face enumeration, numba; any prism; the upper end of the certified
    bracket where it closed, else its lower bound -- decisions use `mahalanobis_bounds`'s lower), or the cross-checks "box" (numpy box-frame 27 patterns; boxes
    only) and "osqp" (iterative QP, eps 1e-9 + polishing; NaN where OSQP fails).
    0 where the centre is inside or on the prism.
    """
    if method == "exact":
        lo, up, st = mahalanobis_bounds(center, cov, prism)
        return np.where(st < 2, up, lo)
    center, cov = _as_batch(center, cov)
    if method == "box":
        if not prism.is_box:
            raise ValueError(f"method='box' needs a box, {prism.name!r} is a general prism")
        return _box_c2_numpy(center, cov, prism)
    if method == "osqp":
        return OsqpProjector(prism).solve(center, cov)[0]
    raise ValueError(f"unknown method {method!r}")


def clearance_to_prism(center, cov, prism: Prism, c2: float, return_fallbacks: bool = False):
    """Signed clearance d (N,) [m] per ellipsoid: the uniform face offset of eq. (11) at which c*^2 = c2.

    d > 0: every face may move out by d before the c2-ellipsoid touches; d < 0: faces must move in
    by |d|; d = -chebyshev_radius(prism) if the ellipsoid reaches the prism's deepest points.
    Certified never optimistic: the certified lower bound of c*^2 of the grown prism at d is >=
    c2 (1 - 1e-8). With return_fallbacks also the (N,) flags of pairs that needed the bisection.
    """
    center, cov = _as_batch(center, cov)
    if not c2 > 0.0:
        raise ValueError("c2 must be positive")
    pk = _packed(prism)
    d, fb = _cert._pairs_clearance_kernel(
        center, cov, np.zeros(len(center), dtype=np.int64), float(c2), pk.max_faces,
        pk.ref, pk.rho, pk.cheb, pk.A, pk.b, pk.foff, pk.fsets, pk.fsize, pk.fsoff, pk.asets, pk.asize, pk.asoff,
    )  # fmt: skip
    return (d, fb.astype(bool)) if return_fallbacks else d


# --------------------------------------------------------------------------------------------
# Tube scan
# --------------------------------------------------------------------------------------------


SMALL_SET = 8  # at most this many obstacles: every one is a candidate (no index query; the kernel
# finds the far ones far, as it does for a candidate the index returns: the same result, tested)
NEAR = 150.0  # [m] per-obstacle results for obstacles whose bounding sphere comes this close to the tube's


@dataclass(frozen=True)
class ScanResult:
    """Outcome of scanning a tube (M checked times) against N obstacles.

    t (M,) [s]; c2 = c^2; names (N,). Per (time, obstacle) pair only where the bounding spheres of
    the ellipsoid and the obstacle meet, sorted by time then obstacle: pair_t (P,) time index,
    pair_obstacle (P,) obstacle index, pair_c2star (P,) exact c*^2 (the primal end of the certified
    bracket; its lower end where the bracket stayed open), pair_c2lower (P,) the certified lower
    bound (weak duality, rounding margin subtracted); a violation is pair_c2lower < c2 (the verdict
    uses the lower bound). Everywhere else the sphere prefilter proved c*^2 > c2. The dense (M,N)
    views `c2star`, `c2star_lower`, `violation` are built on demand (tests, small scans only).

    Per obstacle (N,): near = its bounding sphere comes within `near_distance` [m] of the bounding
    sphere of some checked ellipsoid (always true with near_distance = inf); the rest are more
    than near_distance from the tube at every checked time and get no per-obstacle results
    (min_ratio, clearance +inf, clearance_t, first/last_violation_t NaN). first_violation_t,
    last_violation_t [s], NaN if none; min_ratio the exact min over all checked times of
    c*^2/c2 (certified lower bound), prefiltered times included, for every obstacle whose bounding
    sphere the tube meets at least once; inf for an obstacle the prefilter proves apart at every
    time (then c*^2 > c2 throughout; the min is not computed); clearance [m] min over t of the
    certified signed clearance d (near obstacles); clearance_t [s] the time attaining it; safe = no
    violation anywhere; n_exact, n_clearance: exact c*^2 / clearance evaluations done; n_fallback:
    c*^2 certificates not closed by the enumeration (dual-ascent fallback run); n_uncertified: of
    those, gaps still open (their lower bound was used); n_clearance_fallback: clearances found
    again by bisection.
    """

    t: np.ndarray
    c2: float
    names: tuple[str, ...]
    pair_t: np.ndarray
    pair_obstacle: np.ndarray
    pair_c2star: np.ndarray
    pair_c2lower: np.ndarray
    first_violation_t: np.ndarray
    last_violation_t: np.ndarray
    min_ratio: np.ndarray
    clearance: np.ndarray
    clearance_t: np.ndarray
    safe: bool
    n_exact: int
    n_clearance: int
    near: np.ndarray
    near_distance: float = NEAR
    n_fallback: int = 0
    n_uncertified: int = 0
    n_clearance_fallback: int = 0

    def _dense(self, values: np.ndarray) -> np.ndarray:
        out = np.full((len(self.t), len(self.names)), np.inf)
        out[self.pair_t, self.pair_obstacle] = values
        return out

    @property
    def c2star(self) -> np.ndarray:
        """(M,N) c*^2 where the spheres meet, +inf elsewhere (dense; O(M N) memory)."""
        return self._dense(self.pair_c2star)

    @property
    def c2star_lower(self) -> np.ndarray:
        """(M,N) certified lower bound of c*^2, +inf where the prefilter proved the pair apart (dense)."""
        return self._dense(self.pair_c2lower)

    @property
    def violation(self) -> np.ndarray:
        """(M,N) bool: c2star_lower < c2 (dense)."""
        out = np.zeros((len(self.t), len(self.names)), dtype=bool)
        v = self.pair_c2lower < self.c2
        out[self.pair_t[v], self.pair_obstacle[v]] = True
        return out

    @property
    def violating(self) -> np.ndarray:
        """(M,) bool: the ellipsoid at that checked time violates some obstacle."""
        out = np.zeros(len(self.t), dtype=bool)
        out[self.pair_t[self.pair_c2lower < self.c2]] = True
        return out

    @property
    def near_index(self) -> np.ndarray:
        """Indices of the near obstacles (those with per-obstacle results), ascending."""
        return np.flatnonzero(self.near)


def _finish(tube: TubeResult, obstacles: ObstacleSet, N: int, pt, po, pc2, plo, c2min, dmin, targ, near,
            near_distance: float, counts) -> ScanResult:
    M = len(tube.t)
    order = np.lexsort((po, pt))
    pt, po, pc2, plo = pt[order], po[order], pc2[order], plo[order]
    v = plo < tube.c2
    first = np.full(N, np.nan)
    last = np.full(N, np.nan)
    if v.any():
        vt, vo = pt[v], po[v]
        first_t = np.full(N, M, dtype=np.int64)
        last_t = np.full(N, -1, dtype=np.int64)
        np.minimum.at(first_t, vo, vt)
        np.maximum.at(last_t, vo, vt)
        hit = last_t >= 0
        first[hit] = tube.t[first_t[hit]]
        last[hit] = tube.t[last_t[hit]]
    clear_t = np.full(N, np.nan)
    ok = targ >= 0
    clear_t[ok] = tube.t[targ[ok]]
    n_ex, n_cl, n_fb, n_unc, n_dfb = (int(x) for x in counts)
    return ScanResult(
        t=tube.t, c2=float(tube.c2), names=tuple(p.name for p in obstacles.prisms),
        pair_t=pt.astype(np.int64), pair_obstacle=po.astype(np.int64), pair_c2star=pc2, pair_c2lower=plo,
        first_violation_t=first, last_violation_t=last, min_ratio=c2min / tube.c2, clearance=dmin,
        clearance_t=clear_t, safe=not bool(v.any()), n_exact=n_ex, n_clearance=n_cl, near=near,
        near_distance=float(near_distance), n_fallback=n_fb, n_uncertified=n_unc, n_clearance_fallback=n_dfb,
    )


def scan_tube_dense(tube: TubeResult, obstacles: ObstacleSet) -> ScanResult:
    """The reference scan: every checked ellipsoid against every obstacle (O(M N) time and memory;
    `_scan_kernel`), every obstacle near. `scan_tube` must agree with it bit for bit on the near
    obstacles (tested); kept for the tests and the benchmark's before/after."""
    pk = _packed(obstacles)
    center = np.ascontiguousarray(tube.center, dtype=float)
    cov = np.ascontiguousarray(tube.cov, dtype=float)
    M, N = len(center), pk.n
    radius = tube_radius(tube)
    if N == 0 or M == 0:
        e = np.zeros(0, dtype=np.int64)
        return _finish(tube, obstacles, N, e, e, np.zeros(0), np.zeros(0), np.full(N, np.inf), np.full(N, np.inf),
                       np.full(N, -1), np.ones(N, dtype=bool), np.inf, (0, 0, 0, 0, 0))
    c2star, c2low, c2min, dmin, targ, n_ex, n_cl, n_fb, n_unc, n_dfb = _k._scan_kernel(
        center, cov, radius, float(tube.c2), pk.max_faces, pk.ref, pk.rho, pk.cheb,
        pk.isbox, pk.lbk, pk.lbb, pk.zlo, pk.zhi, pk.cyaw, pk.syaw, pk.half,
        pk.A, pk.b, pk.foff, pk.fsets, pk.fsize, pk.fsoff, pk.asets, pk.asize, pk.asoff,
    )  # fmt: skip
    pt, po = np.nonzero((c2low != np.inf) | (c2star != np.inf))
    return _finish(tube, obstacles, N, pt, po, c2star[pt, po], c2low[pt, po], c2min, dmin, targ,
                   np.ones(N, dtype=bool), np.inf, (n_ex, n_cl, n_fb, n_unc, n_dfb))


_BLOCK = 64  # checked times per block of the candidate query
_TIME_CELL = 50.0  # [m] grid cell of the index over the tube's centres


def _blocks(center: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounding spheres (centre (B,3), radius (B,)) [m] of consecutive blocks of _BLOCK ellipsoid spheres."""
    M = len(center)
    nb = -(-M // _BLOCK)
    pad = nb * _BLOCK - M
    c = np.concatenate([center, np.repeat(center[-1:], pad, axis=0)]).reshape(nb, _BLOCK, 3)
    r = np.concatenate([radius, np.repeat(radius[-1:], pad)]).reshape(nb, _BLOCK)
    bc = c.mean(axis=1)
    br = np.max(np.linalg.norm(c - bc[:, None, :], axis=2) + r, axis=1)
    return bc, br * (1.0 + 1e-9) + 1e-6


@dataclass(frozen=True)
class _TimeGrid:
    """A 2-D grid of the tube's centres (x-y cells of side `cell` [m]; keys ix * stride + iy)."""

    keys: np.ndarray
    start: np.ndarray
    items: np.ndarray
    x0: float
    y0: float
    cell: float
    stride: int

    @staticmethod
    def build(center: np.ndarray, cell: float) -> "_TimeGrid":
        x0, y0 = float(center[:, 0].min()), float(center[:, 1].min())
        ix = np.floor((center[:, 0] - x0) / cell).astype(np.int64)
        iy = np.floor((center[:, 1] - y0) / cell).astype(np.int64)
        stride = int(iy.max()) + 2
        key = ix * stride + iy
        order = np.argsort(key, kind="stable")
        keys, first = np.unique(key[order], return_index=True)
        return _TimeGrid(keys=keys, start=np.append(first, len(key)).astype(np.int64), items=order.astype(np.int64),
                         x0=x0, y0=y0, cell=float(cell), stride=stride)

    def within(self, center: np.ndarray, ref: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """CSR (toff (K+1,), tidx) of the checked times whose centre lies within reach_k [m] of ref_k,
        ascending per obstacle; reach_k = inf: every time."""
        M, K = len(center), len(ref)
        fin = np.isfinite(reach)
        if fin.all():
            return _k._times_within(self.keys, self.start, self.items, self.x0, self.y0, self.cell, self.stride,
                                    center, np.ascontiguousarray(ref), np.ascontiguousarray(reach))
        cnt = np.where(fin, 0, M)
        if fin.any():
            q = np.flatnonzero(fin)
            toff_f, tidx_f = _k._times_within(self.keys, self.start, self.items, self.x0, self.y0, self.cell,
                                              self.stride, center, np.ascontiguousarray(ref[q]),
                                              np.ascontiguousarray(reach[q]))
            cnt[q] = np.diff(toff_f)
        toff = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)
        tidx = np.empty(int(toff[-1]), dtype=np.int64)
        for j, k in enumerate(np.flatnonzero(fin)):
            tidx[toff[k]:toff[k + 1]] = tidx_f[toff_f[j]:toff_f[j + 1]]
        for k in np.flatnonzero(~fin):
            tidx[toff[k]:toff[k + 1]] = np.arange(M)
        return toff, tidx


def _span(center: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """(K,) an upper bound [m] of the distance from each ref (K,3) to the farthest tube centre."""
    lo, hi = center.min(axis=0), center.max(axis=0)
    mid = 0.5 * (lo + hi)
    return np.linalg.norm(ref - mid, axis=1) + 0.5 * float(np.linalg.norm(hi - lo)) + 1.0


def scan_tube(tube: TubeResult, obstacles: ObstacleSet, near: float = NEAR) -> ScanResult:
    """Scan the checked ellipsoids of `tube` against the obstacles (sphere prefilter, certified c*^2,
    clearance), touching only the obstacles within `near` [m] of the tube and, for each of them,
    only the checked times that can matter.

    Candidates come from the spatial index (`spatial.obstacle_index`): blocks of the tube's
    bounding spheres, grown by `near`, give the obstacles that may come near; for each, a grid
    over the tube's centres gives the times whose centre lies within a horizontal reach
    rho_o + R_max + near of its bounding-sphere centre, enlarged until the times left out (horizontal
    distance r_xy > reach, so the 3-D distance D > reach too) provably change nothing: (i) they
    are more than `near` away and apart from the bounding sphere; (ii) their cheap bound of c*^2,
    c2 ((D - rho)/R_max)^2, is >= the smallest c*^2 at a time the spheres meet, so the exact
    minimum never looks at them; (iii) their cheap clearance bound lba >= alpha_o r_xy - beta_o - R_max
    (box: max(|x'| - hx, |y'| - hy) >= r_xy / sqrt 2 - max(hx, hy); polygon: kappa2 r_xy - B_xy)
    exceeds the first clearance upper bound, so the clearance never looks at them. Then the kernel does, on
    those times, exactly what the reference scan (`scan_tube_dense`) does on all of them: the
    results are bit-identical on every near obstacle (tested). near = inf: every obstacle and time.
    Memory: O(M + pairs examined), never (M x N)."""
    from ..spatial import obstacle_index

    center = np.ascontiguousarray(tube.center, dtype=float)
    cov = np.ascontiguousarray(tube.cov, dtype=float)
    M, N = len(center), len(obstacles)
    if not near >= 0:
        raise ValueError(f"near must be >= 0 (got {near})")
    radius = tube_radius(tube)
    empty = np.zeros(0, dtype=np.int64)
    if N == 0 or M == 0:
        return _finish(tube, obstacles, N, empty, empty, np.zeros(0), np.zeros(0), np.full(N, np.inf),
                       np.full(N, np.inf), np.full(N, -1), np.zeros(N, dtype=bool), near, (0, 0, 0, 0, 0))
    c2 = float(tube.c2)
    if np.isfinite(near) and N > SMALL_SET:
        oi = obstacle_index(obstacles)
        bc, br = _blocks(center, radius)
        cand = oi.spheres.near_points_any(bc, br + near)
    else:
        cand = np.arange(N, dtype=np.int64)
    if len(cand) == N:
        pk = _packed(obstacles)
    else:
        pk = pack_prisms(obstacles.prisms[i] for i in cand)
    K = len(cand)
    R_max = float(radius.max())
    rho1 = pk.rho * (1.0 + 1e-12) + 1e-12
    scale = 1.0 + np.max(np.abs(pk.ref), axis=1) + pk.rho + R_max
    margin = 1e-7 * scale
    # clearance bound lba >= alpha r_xy - beta - R (see the docstring)
    alpha = np.where(pk.isbox, 1.0 / np.sqrt(2.0), pk.lbk) * (1.0 - 1e-9)
    beta = np.where(pk.isbox, np.max(pk.half[:, :2], axis=1), pk.lbb)
    reach = rho1 + R_max + near + margin
    tindex = _TimeGrid.build(center, _TIME_CELL) if np.isfinite(near) else None
    parts: list = []
    c2min = np.full(N, np.inf)
    dmin = np.full(N, np.inf)
    targ = np.full(N, -1, dtype=np.int64)
    near_flag = np.zeros(N, dtype=bool)
    counts = np.zeros(5, dtype=np.int64)
    todo = np.arange(K, dtype=np.int64)
    for _ in range(64):
        if len(todo) == 0:
            break
        sub = select(pk, todo) if len(todo) < K else pk
        toff, tidx = (tindex.within(center, sub.ref, reach[todo]) if tindex is not None
                      else (np.arange(len(todo) + 1, dtype=np.int64) * M, np.tile(np.arange(M, dtype=np.int64), len(todo))))
        (pc2, plo, nr, best0, cmin, dm, tg, ufirst, lbamin, *cnt) = _k._scan_sparse_kernel(
            center, cov, radius, c2, float(near), sub.max_faces, sub.ref, sub.rho, sub.cheb,
            sub.isbox, sub.lbk, sub.lbb, sub.zlo, sub.zhi, sub.cyaw, sub.syaw, sub.half,
            sub.A, sub.b, sub.foff, sub.fsets, sub.fsize, sub.fsoff, sub.asets, sub.asize, sub.asoff, toff, tidx,
        )  # fmt: skip
        r = reach[todo]
        need = np.zeros(len(todo))
        with np.errstate(over="ignore", invalid="ignore"):
            # (ii) times left out have lbs >= c2 (e_q / R_max)^2 (1 - 1e-12) with e_q ~ D - rho
            met = np.isfinite(best0)
            e_req = R_max * np.sqrt(best0 * (1.0 + 1e-9) / (c2 * (1.0 - 1e-12)))
            need = np.where(met, pk.rho[todo] + (e_req + 1e-12) / (1.0 - 1e-12) + margin[todo], need)
            # (iii) times left out have lba > max(U_first, min lba) (near obstacles only)
            target = np.maximum(ufirst, lbamin)
            need_cl = (target + beta[todo] + R_max + margin[todo]) / alpha[todo] + margin[todo]
            need = np.where(nr, np.maximum(need, need_cl), need)
            need = np.where(np.isnan(need), np.inf, need)
        done = (need <= r) | ~np.isfinite(r)
        counts += np.asarray(cnt, dtype=np.int64)  # work done, rejected passes included
        if done.any():
            idx = np.flatnonzero(done)
            gi = cand[todo[idx]]
            c2min[gi], dmin[gi], targ[gi], near_flag[gi] = cmin[idx], dm[idx], tg[idx], nr[idx]
            # pairs where the spheres meet, of the accepted obstacles
            owner = np.repeat(np.arange(len(todo)), np.diff(toff))
            keep = ((plo != np.inf) | (pc2 != np.inf)) & done[owner]  # met pairs (NaN kept: evaluate rejects it)
            parts.append((tidx[keep], cand[todo[owner[keep]]], pc2[keep], plo[keep]))
        grow = ~done
        # the next reach: what was found needed (times within it may change it once more)
        reach[todo[grow]] = np.maximum(need[grow] * 1.25, reach[todo[grow]] * 2.0)
        reach[todo[grow]] = np.where(reach[todo[grow]] > _span(center, pk.ref[todo[grow]]), np.inf,
                                     reach[todo[grow]])
        todo = todo[grow]
    if len(todo):
        raise RuntimeError("scan: the time windows did not settle")  # unreachable: a reach of inf is final
    if parts:
        pt, po, pc2, plo = (np.concatenate([p[i] for p in parts]) for i in range(4))
    else:
        pt, po, pc2, plo = empty, empty, np.zeros(0), np.zeros(0)
    return _finish(tube, obstacles, N, pt, po, pc2, plo, c2min, dmin, targ, near_flag, near, counts)
