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
again by bisection if that fails, so d is never optimistic. Details in `kernels.py`.

Package layout: `pack.py` (packing on top of `geometry.pack_halfspaces`), `kernels.py` (numba),
this module (public API), `crosscheck.py` (the numpy box method and the OSQP oracle -- cross-checks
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
from . import kernels as _k
from .crosscheck import OsqpProjector, _box_c2_numpy  # noqa: F401  (cross-checks, not in __all__)
from .kernels import TOL_REL  # noqa: F401
from .pack import REG_REL, PackedObstacles, _packed, pack_obstacles, regularize_cov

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
    return _k._pairs_c2_kernel(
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
    d, fb = _k._pairs_clearance_kernel(
        center, cov, np.zeros(len(center), dtype=np.int64), float(c2), pk.max_faces,
        pk.ref, pk.rho, pk.cheb, pk.A, pk.b, pk.foff, pk.fsets, pk.fsize, pk.fsoff, pk.asets, pk.asize, pk.asoff,
    )  # fmt: skip
    return (d, fb.astype(bool)) if return_fallbacks else d


# --------------------------------------------------------------------------------------------
# Tube scan
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScanResult:
    """Outcome of scanning a tube (M checked times) against N obstacles.

    t (M,) [s]; c2 = c^2; names (N,); c2star (M,N) exact c*^2 where the bounding spheres meet
    (the primal end of the certified bracket; its lower end where the bracket stayed open), +inf
    where the prefilter proved them apart; c2star_lower (M,N) the certified lower bound (weak
    duality, rounding margin subtracted); violation (M,N) = c2star_lower < c2: the verdict uses
    the lower bound; first_violation_t, last_violation_t (N,) [s], NaN if none; min_ratio (N,) the exact
    min over all checked times of c*^2/c2 (certified lower bound), prefiltered times included,
    for every obstacle whose bounding sphere the tube meets at least once; inf for an obstacle
    the prefilter proves apart at every time (then c*^2 > c2 throughout; the min is not computed); clearance (N,) [m] min over t of the certified signed clearance d;
    clearance_t (N,) [s] the time attaining it; safe = no violation anywhere;
    n_exact, n_clearance: exact c*^2 / clearance evaluations done; n_fallback: c*^2 certificates
    not closed by the enumeration (dual-ascent fallback run); n_uncertified: of those, gaps still
    open (their lower bound was used); n_clearance_fallback: clearances found again by bisection.
    """

    t: np.ndarray
    c2: float
    names: tuple[str, ...]
    c2star: np.ndarray
    violation: np.ndarray
    first_violation_t: np.ndarray
    last_violation_t: np.ndarray
    min_ratio: np.ndarray
    clearance: np.ndarray
    clearance_t: np.ndarray
    safe: bool
    n_exact: int
    n_clearance: int
    c2star_lower: np.ndarray | None = None
    n_fallback: int = 0
    n_uncertified: int = 0
    n_clearance_fallback: int = 0


def scan_tube(tube: TubeResult, obstacles: ObstacleSet) -> ScanResult:
    """Scan every checked ellipsoid of `tube` against every obstacle (sphere prefilter, certified c*^2, clearance)."""
    pk = _packed(obstacles)
    center = np.ascontiguousarray(tube.center, dtype=float)
    cov = np.ascontiguousarray(tube.cov, dtype=float)
    M, N = len(center), pk.n
    tr = np.trace(cov, axis1=1, axis2=2)
    eps = REG_REL * np.maximum(tr, 1.0)
    radius = np.sqrt(np.max(tube.semi_axes, axis=1) ** 2 + tube.c2 * eps) if M else np.zeros(0)
    if N == 0 or M == 0:
        c2star = np.full((M, N), np.inf)
        c2low = c2star.copy()
        c2min = np.full(N, np.inf)
        dmin, targ, n_ex, n_cl, n_fb, n_unc, n_dfb = np.full(N, np.inf), np.full(N, -1), 0, 0, 0, 0, 0
    else:
        c2star, c2low, c2min, dmin, targ, n_ex, n_cl, n_fb, n_unc, n_dfb = _k._scan_kernel(
            center, cov, radius, float(tube.c2), pk.max_faces, pk.ref, pk.rho, pk.cheb,
            pk.isbox, pk.lbk, pk.lbb, pk.zlo, pk.zhi, pk.cyaw, pk.syaw, pk.half,
            pk.A, pk.b, pk.foff, pk.fsets, pk.fsize, pk.fsoff, pk.asets, pk.asize, pk.asoff,
        )  # fmt: skip
    viol = c2low < tube.c2
    anyv = viol.any(axis=0)
    first = np.full(N, np.nan)
    last = np.full(N, np.nan)
    if M:
        first[anyv] = tube.t[np.argmax(viol[:, anyv], axis=0)]
        last[anyv] = tube.t[M - 1 - np.argmax(viol[::-1, anyv], axis=0)]
    min_ratio = c2min / tube.c2
    clear_t = np.where(targ >= 0, tube.t[np.maximum(targ, 0)] if M else np.nan, np.nan)
    return ScanResult(
        t=tube.t,
        c2=float(tube.c2),
        names=tuple(p.name for p in obstacles.prisms),
        c2star=c2star,
        violation=viol,
        first_violation_t=first,
        last_violation_t=last,
        min_ratio=min_ratio,
        clearance=dmin,
        clearance_t=clear_t,
        safe=not bool(anyv.any()),
        n_exact=int(n_ex),
        n_clearance=int(n_cl),
        c2star_lower=c2low,
        n_fallback=int(n_fb),
        n_uncertified=int(n_unc),
        n_clearance_fallback=int(n_dfb),
    )
