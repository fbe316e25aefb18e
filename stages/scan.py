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

The box method (`method="box"`) is the same enumeration written in numpy in the box frame (yaw
removed): the 27 patterns of each coordinate free / at its lower / at its upper face, using the
marginal covariance of the fixed coordinates. The OSQP path (`OsqpProjector`) solves QP (7)
iteratively; it is the independent cross-check.

Regularisation: every covariance is used as Sigma + eps*I with eps = 1e-12 * max(trace Sigma, 1) m^2,
so a zero covariance (known initial state) is a tiny sphere: c*^2 = 0 if the centre is inside or on
the prism, and a huge number otherwise. Feasibility tolerance 1e-9*(1 + rho + |m - ref|) m, with
rho the prism's bounding radius and ref its bounding-sphere centre.
"""

from __future__ import annotations

import functools
import io
import weakref
from contextlib import redirect_stdout
from dataclasses import dataclass

import numba
import numpy as np

from .geometry import ObstacleSet, Prism, chebyshev_radius
from .tube import TubeResult

REG_REL = 1e-12  # covariance regularisation: Sigma + REG_REL * max(trace, 1 m^2) * I
TOL_REL = 1e-9  # feasibility tolerance relative to the problem's length scale

__all__ = [
    "REG_REL",
    "regularize_cov",
    "mahalanobis_to_prism",
    "clearance_to_prism",
    "OsqpProjector",
    "PackedObstacles",
    "pack_obstacles",
    "ScanResult",
    "scan_tube",
]


def regularize_cov(cov: np.ndarray) -> np.ndarray:
    """(N,3,3) symmetrised Sigma + eps*I, eps = 1e-12*max(trace, 1) [m^2] per matrix."""
    S = np.asarray(cov, dtype=float)
    S = 0.5 * (S + np.swapaxes(S, -1, -2))
    tr = np.trace(S, axis1=-2, axis2=-1)
    eps = REG_REL * np.maximum(tr, 1.0)
    return S + eps[..., None, None] * np.eye(3)


# --------------------------------------------------------------------------------------------
# Obstacle packing: halfspaces and face tables of every prism, flattened for the kernels.
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def _true_faces(K: int) -> tuple[np.ndarray, np.ndarray]:
    """Active sets (local face indices, -1 padded) of the faces of a K-gon prism: 6K+2 of them."""
    top, bot = K, K + 1
    faces = [(k, -1, -1) for k in range(K + 2)]
    for k in range(K):
        k1 = (k + 1) % K
        faces += [(k, k1, -1), (k, top, -1), (k, bot, -1), (k, k1, top), (k, k1, bot)]
    f = np.array(faces, dtype=np.int64)
    f.setflags(write=False)
    z = (f >= 0).sum(1).astype(np.int64)
    z.setflags(write=False)
    return f, z


def _face_tables(A: np.ndarray, K: int, is_box: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Active sets for c*^2 (true faces) and for clearance (all independent plane intersections)."""
    f, fz = _true_faces(K)
    if is_box:
        return f, fz, f, fz  # a shrinking box keeps its face structure
    top, bot = K, K + 1
    allsets = [(k, -1, -1) for k in range(K + 2)]
    for k in range(K):
        allsets += [(k, top, -1), (k, bot, -1)]
    n = A[:K, :2]
    for i in range(K):
        for j in range(i + 1, K):
            if abs(n[i, 0] * n[j, 1] - n[i, 1] * n[j, 0]) > 1e-9:
                allsets += [(i, j, -1), (i, j, top), (i, j, bot)]
    a = np.array(allsets, dtype=np.int64)
    return f, fz, a, (a >= 0).sum(1).astype(np.int64)


def _kappa2(A: np.ndarray) -> float:
    """min over horizontal unit u of max over side normals n_k.u = cos(largest exterior angle / 2) > 0.

    Then max_k (n_k.x - b_k) >= kappa2 * |x - c| - max_k (b_k - n_k.c) for every x, c in the plane.
    """
    n = A[:-2, :2]
    cosang = np.clip(np.sum(n * np.roll(n, -1, axis=0), axis=1), -1.0, 1.0)
    return float(np.cos(0.5 * float(np.max(np.arccos(cosang)))))


@dataclass(frozen=True)
class PackedObstacles:
    """Flattened halfspaces and face tables of an ObstacleSet (built once, reused by the kernels).

    Per obstacle o: ref[o] bounding-sphere centre [m], rho[o] its radius [m], b relative to ref,
    cheb[o] Chebyshev radius [m]; for the cheap clearance bound: isbox, box yaw cos/sin, half
    sizes [m]; for polygons kappa2 (lbk), B_xy (lbb) [m] and z_min, z_max relative to ref [m].
    """

    n: int
    ref: np.ndarray
    rho: np.ndarray
    cheb: np.ndarray
    isbox: np.ndarray
    lbk: np.ndarray
    lbb: np.ndarray
    zlo: np.ndarray
    zhi: np.ndarray
    cyaw: np.ndarray
    syaw: np.ndarray
    half: np.ndarray
    A: np.ndarray
    b: np.ndarray
    foff: np.ndarray
    fsets: np.ndarray
    fsize: np.ndarray
    fsoff: np.ndarray
    asets: np.ndarray
    asize: np.ndarray
    asoff: np.ndarray
    max_faces: int


def pack_obstacles(obstacles: ObstacleSet | tuple[Prism, ...] | list[Prism]) -> PackedObstacles:
    """Pack prisms for the scan kernels (tens of us per prism; `scan_tube` caches it per ObstacleSet)."""
    prisms = obstacles.prisms if isinstance(obstacles, ObstacleSet) else tuple(obstacles)
    n = len(prisms)
    refs, rhos, chebs, isbox, lbk, lbb, zlo, zhi, cyaw, syaw, half = ([] for _ in range(11))
    As, bs, fs, fz, als, az = [], [], [], [], [], []
    foff, fsoff, asoff = [0], [0], [0]
    for p in prisms:
        A, b = p.halfspaces()
        c, rho = p.bounding_sphere()
        bl = b - A @ c
        f, fsz, a, asz = _face_tables(A, len(p.footprint), p.is_box)
        refs.append(c)
        rhos.append(rho)
        chebs.append(chebyshev_radius(p))
        isbox.append(bool(p.is_box))
        lbk.append(_kappa2(A))
        lbb.append(float(np.max(bl[:-2])))
        zlo.append(p.z_min - c[2])
        zhi.append(p.z_max - c[2])
        cyaw.append(np.cos(p.box_yaw) if p.is_box else 1.0)
        syaw.append(np.sin(p.box_yaw) if p.is_box else 0.0)
        half.append(p.box_half if p.is_box else np.zeros(3))
        As.append(A)
        bs.append(bl)
        fs.append(f)
        fz.append(fsz)
        als.append(a)
        az.append(asz)
        foff.append(foff[-1] + len(A))
        fsoff.append(fsoff[-1] + len(f))
        asoff.append(asoff[-1] + len(a))

    def cat(x, shape, dtype=float):
        return np.ascontiguousarray(np.concatenate(x)) if x else np.zeros(shape, dtype=dtype)

    return PackedObstacles(
        n=n,
        ref=np.array(refs, dtype=float).reshape(n, 3),
        rho=np.array(rhos, dtype=float),
        cheb=np.array(chebs, dtype=float),
        isbox=np.array(isbox, dtype=np.bool_),
        lbk=np.array(lbk, dtype=float),
        lbb=np.array(lbb, dtype=float),
        zlo=np.array(zlo, dtype=float),
        zhi=np.array(zhi, dtype=float),
        cyaw=np.array(cyaw, dtype=float),
        syaw=np.array(syaw, dtype=float),
        half=np.array(half, dtype=float).reshape(n, 3),
        A=cat(As, (0, 3)),
        b=cat(bs, (0,)),
        foff=np.array(foff, dtype=np.int64),
        fsets=cat(fs, (0, 3), np.int64),
        fsize=cat(fz, (0,), np.int64),
        fsoff=np.array(fsoff, dtype=np.int64),
        asets=cat(als, (0, 3), np.int64),
        asize=cat(az, (0,), np.int64),
        asoff=np.array(asoff, dtype=np.int64),
        max_faces=int(max((len(a) for a in As), default=0)),
    )


_PACK_CACHE: dict[int, tuple[weakref.ref, PackedObstacles]] = {}


def _packed(obstacles: ObstacleSet | Prism) -> PackedObstacles:
    """pack_obstacles of an ObstacleSet or a single Prism, cached by object identity.

    Both are frozen; the cache assumes their arrays are not mutated in place afterwards.
    """
    key = id(obstacles)
    hit = _PACK_CACHE.get(key)
    if hit is not None and hit[0]() is obstacles:
        return hit[1]
    packed = pack_obstacles((obstacles,) if isinstance(obstacles, Prism) else obstacles)
    try:
        ref = weakref.ref(obstacles, lambda _r, k=key: _PACK_CACHE.pop(k, None))
    except TypeError:
        return packed
    _PACK_CACHE[key] = (ref, packed)
    return packed


# --------------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _prep_diag(m, S, A, b, f0, nf, g, SA, H):
    """g_k = a_k.m - b_k, SA_k = S a_k and H_kk = a_k^T S a_k for the nf faces starting at row f0."""
    for k in range(nf):
        ax, ay, az = A[f0 + k, 0], A[f0 + k, 1], A[f0 + k, 2]
        g[k] = ax * m[0] + ay * m[1] + az * m[2] - b[f0 + k]
        s0 = S[0, 0] * ax + S[0, 1] * ay + S[0, 2] * az
        s1 = S[1, 0] * ax + S[1, 1] * ay + S[1, 2] * az
        s2 = S[2, 0] * ax + S[2, 1] * ay + S[2, 2] * az
        SA[k, 0], SA[k, 1], SA[k, 2] = s0, s1, s2
        H[k, k] = ax * s0 + ay * s1 + az * s2


@numba.njit(cache=True)
def _prep_offdiag(A, f0, nf, SA, H):
    """H_jk = a_j^T S a_k, j != k (after _prep_diag)."""
    for j in range(nf):
        ax, ay, az = A[f0 + j, 0], A[f0 + j, 1], A[f0 + j, 2]
        for k in range(j + 1, nf):
            h = ax * SA[k, 0] + ay * SA[k, 1] + az * SA[k, 2]
            H[j, k] = h
            H[k, j] = h


@numba.njit(cache=True)
def _prep(m, S, A, b, f0, nf, g, SA, H):
    """g_k = a_k.m - b_k, SA_k = S a_k, H_jk = a_j^T S a_k for the nf faces starting at row f0."""
    _prep_diag(m, S, A, b, f0, nf, g, SA, H)
    _prep_offdiag(A, f0, nf, SA, H)


@numba.njit(cache=True)
def _solve_set(k, i0, i1, i2, H, r0, r1, r2, y):
    """y = H[S,S]^{-1} r for the active set S = (i0, i1, i2)[:k] by Cholesky L; returns r^T y = |L^-1 r|^2,
    or -1 if H[S,S] is not (numerically) positive definite."""
    a00 = H[i0, i0]
    if a00 <= 0.0:
        return -1.0
    l00 = np.sqrt(a00)
    if k == 1:
        y[0] = r0 / a00
        return r0 * y[0]
    l10 = H[i1, i0] / l00
    p11 = H[i1, i1] - l10 * l10
    if p11 <= 1e-15 * H[i1, i1]:
        return -1.0
    l11 = np.sqrt(p11)
    w0 = r0 / l00
    w1 = (r1 - l10 * w0) / l11
    if k == 2:
        y[1] = w1 / l11
        y[0] = (w0 - l10 * y[1]) / l00
        return w0 * w0 + w1 * w1
    l20 = H[i2, i0] / l00
    l21 = (H[i2, i1] - l20 * l10) / l11
    p22 = H[i2, i2] - l20 * l20 - l21 * l21
    if p22 <= 1e-15 * H[i2, i2]:
        return -1.0
    l22 = np.sqrt(p22)
    w2 = (r2 - l20 * w0 - l21 * w1) / l22
    y[2] = w2 / l22
    y[1] = (w1 - l21 * y[2]) / l11
    y[0] = (w0 - l10 * y[1] - l20 * y[2]) / l00
    return w0 * w0 + w1 * w1 + w2 * w2


@numba.njit(cache=True)
def _c2_sets(g, H, nf, sets, size, s0, s1, d, check_vertices, tol, y):
    """Smallest feasible candidate value over active sets s0..s1 of P(d) = {A z <= b + d}."""
    best = np.inf
    for s in range(s0, s1):
        k = size[s]
        i0, i1, i2 = sets[s, 0], sets[s, 1], sets[s, 2]
        r0 = g[i0] - d
        r1 = g[i1] - d if k > 1 else 0.0
        r2 = g[i2] - d if k > 2 else 0.0
        val = _solve_set(k, i0, i1, i2, H, r0, r1, r2, y)
        if val < 0.0 or val >= best:
            continue
        if k == 3 and not check_vertices:
            best = val
            continue
        ok = True
        for j in range(nf):
            sl = g[j] - d - H[j, i0] * y[0]
            if k > 1:
                sl -= H[j, i1] * y[1]
            if k > 2:
                sl -= H[j, i2] * y[2]
            if sl > tol:
                ok = False
                break
        if ok:
            best = val
    return best


@numba.njit(cache=True)
def _clear_sets(g, H, nf, sets, size, s0, s1, c2, tol, y0, y1):
    """Smallest d whose candidate on set S has value c2 and lies in P(d), over sets s0..s1."""
    best = np.inf
    for s in range(s0, s1):
        k = size[s]
        i0, i1, i2 = sets[s, 0], sets[s, 1], sets[s, 2]
        r0 = g[i0]
        r1 = g[i1] if k > 1 else 0.0
        r2 = g[i2] if k > 2 else 0.0
        ga = _solve_set(k, i0, i1, i2, H, r0, r1, r2, y0)
        if ga < 0.0:
            continue
        al = _solve_set(k, i0, i1, i2, H, 1.0, 1.0, 1.0, y1)
        be = y0[0]
        if k > 1:
            be += y0[1]
        if k > 2:
            be += y0[2]
        # value(d) = ga - 2 be d + al d^2 = c2
        disc = be * be - al * (ga - c2)
        if disc < 0.0 or al <= 0.0:
            continue
        sq = np.sqrt(disc)
        q = be + sq if be >= 0.0 else be - sq
        if q == 0.0:
            da = db = be / al
        else:
            da = q / al
            db = (ga - c2) / q
            if da > db:
                da, db = db, da
        for it in range(2):
            dd = da if it == 0 else db
            if dd >= best:
                break
            ok = True
            for j in range(nf):
                sl = g[j] - dd - H[j, i0] * (y0[0] - dd * y1[0])
                if k > 1:
                    sl -= H[j, i1] * (y0[1] - dd * y1[1])
                if k > 2:
                    sl -= H[j, i2] * (y0[2] - dd * y1[2])
                if sl > tol:
                    ok = False
                    break
            if ok:
                best = dd
                break
    return best


@numba.njit(cache=True)
def _local_center(center, ref, o, m):
    m[0] = center[0] - ref[o, 0]
    m[1] = center[1] - ref[o, 1]
    m[2] = center[2] - ref[o, 2]
    return TOL_REL * (1.0 + max(abs(m[0]), abs(m[1]), abs(m[2])))


@numba.njit(cache=True)
def _pair_c2(o, m, S, tol, ref, rho, A, b, foff, fsets, fsize, fsoff, g, SA, H, y):
    f0 = foff[o]
    nf = foff[o + 1] - f0
    _prep(m, S, A, b, f0, nf, g, SA, H)
    inside = True
    for k in range(nf):
        if g[k] > 0.0:
            inside = False
            break
    if inside:
        return 0.0
    return _c2_sets(g, H, nf, fsets, fsize, fsoff[o], fsoff[o + 1], 0.0, False, tol + TOL_REL * rho[o], y)


@numba.njit(cache=True)
def _pair_clearance(o, c2, tol, rho, cheb, nf, g, H, fsets, fsize, fsoff, asets, asize, asoff, lbf, safe0, y0, y1):
    """Exact signed clearance d [m] of one (ellipsoid, obstacle) pair; g, H prepared.

    safe0: c*^2 of the prism itself >= c2, i.e. d >= 0; growing keeps the face structure, so the
    true-face table suffices. Otherwise all plane intersections and the Chebyshev case are checked.
    """
    tol = tol + TOL_REL * rho[o]
    if safe0 or lbf >= 0.0:
        return _clear_sets(g, H, nf, fsets, fsize, fsoff[o], fsoff[o + 1], c2, tol, y0, y1)
    r = cheb[o]
    if lbf <= -r + tol:
        # Does the ellipsoid reach the prism's Chebyshev set (deepest points)? Then d = -r.
        v = _c2_sets(g, H, nf, asets, asize, asoff[o], asoff[o + 1], -r + tol, True, tol, y0)
        if v <= c2:
            return -r
    d = _clear_sets(g, H, nf, asets, asize, asoff[o], asoff[o + 1], c2, tol, y0, y1)
    if not d > -r:  # also catches inf: no feasible root means the Chebyshev case
        d = -r
    return d


@numba.njit(cache=True)
def _reg(cov, t, S):
    tr = cov[t, 0, 0] + cov[t, 1, 1] + cov[t, 2, 2]
    eps = 1e-12 * max(tr, 1.0)
    for i in range(3):
        for j in range(3):
            S[i, j] = 0.5 * (cov[t, i, j] + cov[t, j, i])
        S[i, i] += eps


@numba.njit(cache=True)
def _lb_face(g, H, nf, c):
    lb = -np.inf
    for k in range(nf):
        v = g[k] - c * np.sqrt(H[k, k])
        if v > lb:
            lb = v
    return lb


@numba.njit(cache=True)
def _ub_face(g, H, nf, c):
    """min over faces k of max_j (a_j.z_k - b_j), z_k the point of the c-ellipsoid farthest along a_k."""
    ub = np.inf
    for k in range(nf):
        s = c / np.sqrt(H[k, k])
        v = -np.inf
        for j in range(nf):
            w = g[j] - s * H[j, k]
            if w > v:
                v = w
        if v < ub:
            ub = v
    return ub


@numba.njit(cache=True)
def _pairs_c2_kernel(center, cov, o_idx, max_faces, ref, rho, A, b, foff, fsets, fsize, fsoff):
    n = center.shape[0]
    out = np.empty(n)
    S = np.empty((3, 3))
    m = np.empty(3)
    g = np.empty(max_faces)
    SA = np.empty((max_faces, 3))
    H = np.empty((max_faces, max_faces))
    y = np.empty(3)
    for i in range(n):
        o = o_idx[i]
        _reg(cov, i, S)
        tol = _local_center(center[i], ref, o, m)
        out[i] = _pair_c2(o, m, S, tol, ref, rho, A, b, foff, fsets, fsize, fsoff, g, SA, H, y)
    return out


@numba.njit(cache=True)
def _pairs_clearance_kernel(
    center, cov, o_idx, c2, max_faces, ref, rho, cheb, A, b, foff, fsets, fsize, fsoff, asets, asize, asoff
):
    n = center.shape[0]
    out = np.empty(n)
    S = np.empty((3, 3))
    m = np.empty(3)
    g = np.empty(max_faces)
    SA = np.empty((max_faces, 3))
    H = np.empty((max_faces, max_faces))
    y0 = np.empty(3)
    y1 = np.empty(3)
    c = np.sqrt(c2)
    for i in range(n):
        o = o_idx[i]
        _reg(cov, i, S)
        tol = _local_center(center[i], ref, o, m)
        f0 = foff[o]
        nf = foff[o + 1] - f0
        _prep(m, S, A, b, f0, nf, g, SA, H)
        lbf = _lb_face(g, H, nf, c)
        safe0 = False
        if lbf < 0.0 and fsoff[o + 1] - fsoff[o] != asoff[o + 1] - asoff[o]:  # polygon: prism itself clear?
            inside = True
            for k in range(nf):
                if g[k] > 0.0:
                    inside = False
                    break
            if not inside:
                safe0 = _c2_sets(g, H, nf, fsets, fsize, fsoff[o], fsoff[o + 1], 0.0, False, tol + TOL_REL * rho[o], y0) >= c2
        out[i] = _pair_clearance(o, c2, tol, rho, cheb, nf, g, H, fsets, fsize, fsoff, asets, asize, asoff, lbf, safe0, y0, y1)
    return out


@numba.njit(cache=True)
def _scan_kernel(
    center, cov, radius, c2, max_faces, ref, rho, cheb, isbox, lbk, lbb, zlo, zhi, cyaw, syaw, half,
    A, b, foff, fsets, fsize, fsoff, asets, asize, asoff,
):  # fmt: skip
    """c*^2 of sphere-prefilter survivors (+inf elsewhere) and the pruned exact minimum clearance."""
    M = center.shape[0]
    N = ref.shape[0]
    c2star = np.full((M, N), np.inf)
    lba = np.empty((N, M))
    Sall = np.empty((M, 3, 3))
    S = np.empty((3, 3))
    m = np.empty(3)
    g = np.empty(max_faces)
    SA = np.empty((max_faces, 3))
    H = np.empty((max_faces, max_faces))
    y0 = np.empty(3)
    y1 = np.empty(3)
    c = np.sqrt(c2)
    n_exact = 0
    for t in range(M):
        _reg(cov, t, S)
        Sall[t] = S
        cx, cy, cz = center[t, 0], center[t, 1], center[t, 2]
        R = radius[t]
        for o in range(N):
            dx = cx - ref[o, 0]
            dy = cy - ref[o, 1]
            dz = cz - ref[o, 2]
            dxy2 = dx * dx + dy * dy
            D = np.sqrt(dxy2 + dz * dz)
            if isbox[o]:  # exact f(m) = max_k (a_k.m - b_k) in the box frame
                u = abs(cyaw[o] * dx + syaw[o] * dy) - half[o, 0]
                v = abs(syaw[o] * dx - cyaw[o] * dy) - half[o, 1]
                w = abs(dz) - half[o, 2]
                lba[o, t] = max(u, v, w) - R
            else:  # f(m) >= max(kappa2 |m - ref|_xy - B_xy, top, bottom)
                lba[o, t] = max(lbk[o] * np.sqrt(dxy2) - lbb[o], dz - zhi[o], zlo[o] - dz) - R
            if D <= R + rho[o] * (1.0 + 1e-12) + 1e-12:
                tol = _local_center(center[t], ref, o, m)
                c2star[t, o] = _pair_c2(o, m, S, tol, ref, rho, A, b, foff, fsets, fsize, fsoff, g, SA, H, y0)
                n_exact += 1
    # Clearance: d_o = min_t d_o(t). Lower bounds lba <= f(m) - R <= lbf <= d(t) (cheapest first;
    # for boxes lba = f(m) - R)
    # and the upper bound ub(t) >= d(t) (worst face extreme point of the ellipsoid) discard every
    # time that cannot attain the minimum; the rest get the exact clearance in increasing lbf order.
    dmin = np.empty(N)
    targ = np.empty(N, dtype=np.int64)
    cand_t = np.empty(M, dtype=np.int64)
    cand_lb = np.empty(M)
    n_clear = 0
    for o in range(N):
        f0 = foff[o]
        nf = foff[o + 1] - f0
        t0 = 0
        for t in range(1, M):
            if lba[o, t] < lba[o, t0]:
                t0 = t
        U = np.inf
        nc = 0
        for q in range(-1, M):
            t = t0 if q < 0 else q
            if q == t0 or lba[o, t] >= U:
                continue
            if not isbox[o]:
                mx = center[t, 0] - ref[o, 0]
                my = center[t, 1] - ref[o, 1]
                mz = center[t, 2] - ref[o, 2]
                fm = -np.inf
                for k in range(nf):
                    v = A[f0 + k, 0] * mx + A[f0 + k, 1] * my + A[f0 + k, 2] * mz - b[f0 + k]
                    if v > fm:
                        fm = v
                if fm - radius[t] >= U:
                    continue
            _local_center(center[t], ref, o, m)
            _prep_diag(m, Sall[t], A, b, f0, nf, g, SA, H)
            lbf = _lb_face(g, H, nf, c)
            if lbf >= U:
                continue
            _prep_offdiag(A, f0, nf, SA, H)
            ub = _ub_face(g, H, nf, c)
            if ub < U:
                U = ub
            cand_t[nc] = t
            cand_lb[nc] = lbf
            nc += 1
        order = np.argsort(cand_lb[:nc])
        best = np.inf
        bt = -1
        for q in range(nc):
            t = cand_t[order[q]]
            lbf = cand_lb[order[q]]
            if lbf >= best:
                break
            tol = _local_center(center[t], ref, o, m)
            S = Sall[t]
            _prep(m, S, A, b, f0, nf, g, SA, H)
            safe0 = c2star[t, o] >= c2  # +inf when the sphere prefilter dropped the pair
            d = _pair_clearance(o, c2, tol, rho, cheb, nf, g, H, fsets, fsize, fsoff, asets, asize, asoff, lbf, safe0, y0, y1)
            n_clear += 1
            if d < best:
                best = d
                bt = t
        dmin[o] = best
        targ[o] = bt
    return c2star, dmin, targ, n_exact, n_clear


# --------------------------------------------------------------------------------------------
# numpy box method (box frame, 27 patterns)
# --------------------------------------------------------------------------------------------

_PATTERNS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=float)
_SUBSETS = [(0,), (1,), (2,), (0, 1), (0, 2), (1, 2), (0, 1, 2)]
_PAT_SUBSET = np.array(
    [-1 if not np.any(p) else _SUBSETS.index(tuple(int(i) for i in np.flatnonzero(p))) for p in _PATTERNS]
)


def _box_c2_numpy(center: np.ndarray, cov: np.ndarray, prism: Prism) -> np.ndarray:
    """Exact c*^2 for a (rotated) box: box frame, 27 free/lower/upper patterns, batched in numpy."""
    cy, sy = np.cos(prism.box_yaw), np.sin(prism.box_yaw)
    R = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ml = (center - prism.box_center) @ R  # R^T (m - c)
    S = np.einsum("ji,njk,kl->nil", R, regularize_cov(cov), R)
    h = np.asarray(prism.box_half, dtype=float)
    n = len(ml)
    W = np.zeros((n, len(_SUBSETS), 3, 3))
    for s, F in enumerate(_SUBSETS):
        r, c = np.array(F)[:, None], np.array(F)[None, :]
        Ws = W[:, s]  # view
        Ws[:, r, c] = np.linalg.inv(S[:, r, c])
    pat = _PATTERNS[_PAT_SUBSET >= 0]  # (26,3)
    sub = _PAT_SUBSET[_PAT_SUBSET >= 0]
    mask = pat != 0
    y = (pat * h)[None] - ml[:, None, :]
    y = np.where(mask[None], y, 0.0)  # (n,26,3) displacement of the fixed coordinates
    u = np.einsum("npij,npj->npi", W[:, sub], y)  # Sigma_FF^{-1} y_F, padded
    val = np.sum(y * u, axis=2)
    z = ml[:, None, :] + np.einsum("nij,npj->npi", S, u)
    tol = TOL_REL * (1.0 + np.max(np.abs(ml), axis=1) + float(np.max(h)))
    feas = np.all(np.abs(z) <= h + tol[:, None, None], axis=2)
    out = np.min(np.where(feas, val, np.inf), axis=1)
    inside = np.all(np.abs(ml) <= h, axis=1)
    out[inside] = 0.0
    return out


# --------------------------------------------------------------------------------------------
# OSQP path
# --------------------------------------------------------------------------------------------


class _Null(io.TextIOBase):
    def write(self, s):  # noqa: D401 - swallow OSQP's polishing messages
        return len(s)


class OsqpProjector:
    """QP (7) for one prism with OSQP, set up once; `solve` updates q and P per ellipsoid.

    Coordinates relative to the prism's bounding-sphere centre; the objective is scaled by
    3/trace(Sigma^{-1}) (same minimiser). eps_abs = eps_rel = eps, polishing on. Centres inside the
    prism return 0 without a solve. OSQP writes polishing notes to Python's sys.stdout; `solve`
    swallows them by redirecting sys.stdout for the duration of the call (not thread-safe).
    """

    _PX_ROWS = (0, 0, 1, 0, 1, 2)
    _PX_COLS = (0, 1, 1, 2, 2, 2)

    def __init__(self, prism: Prism, eps: float = 1e-9, max_iter: int = 20000):
        import osqp
        import scipy.sparse as sp

        A, b = prism.halfspaces()
        self.prism = prism
        self.ref, _ = prism.bounding_sphere()
        self.A = A
        self.b = b - A @ self.ref
        P = sp.csc_matrix(
            (np.array([1.0, 0.0, 1.0, 0.0, 0.0, 1.0]), np.array([0, 0, 1, 0, 1, 2]), np.array([0, 1, 3, 6])),
            shape=(3, 3),
        )
        Ad = sp.csc_matrix(A)
        self._solver = osqp.OSQP()
        with redirect_stdout(_Null()):
            self._solver.setup(
                P,
                np.zeros(3),
                Ad,
                np.full(len(self.b), -np.inf),
                self.b,
                eps_abs=eps,
                eps_rel=eps,
                polishing=True,
                verbose=False,
                max_iter=max_iter,
            )

    def solve(self, center: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """c*^2 (N,), minimiser z (N,3) [m, world] and solved flags (N,) for centres (N,3), cov (N,3,3)."""
        center = np.atleast_2d(np.asarray(center, dtype=float))
        Q = np.linalg.inv(regularize_cov(np.asarray(cov, dtype=float).reshape(-1, 3, 3)))
        ml = center - self.ref
        n = len(ml)
        c2 = np.zeros(n)
        z = ml.copy()
        ok = np.ones(n, dtype=bool)
        inside = np.all(ml @ self.A.T <= self.b, axis=1)
        rows, cols = self._PX_ROWS, self._PX_COLS
        with redirect_stdout(_Null()):
            for i in np.flatnonzero(~inside):
                s = 3.0 / np.trace(Q[i])
                Ps = 2.0 * s * Q[i]
                self._solver.update(q=-Ps @ ml[i], Px=Ps[rows, cols])
                res = self._solver.solve(raise_error=False)
                if res.info.status_val != 1 or res.x is None or not np.all(np.isfinite(res.x)):
                    ok[i] = False
                    c2[i] = np.nan
                    continue
                z[i] = res.x
                dz = res.x - ml[i]
                c2[i] = float(dz @ Q[i] @ dz)
        return c2, z + self.ref, ok


# --------------------------------------------------------------------------------------------
# Public per-prism functions
# --------------------------------------------------------------------------------------------


def _as_batch(center, cov) -> tuple[np.ndarray, np.ndarray]:
    center = np.ascontiguousarray(np.atleast_2d(np.asarray(center, dtype=float)))
    cov = np.ascontiguousarray(np.asarray(cov, dtype=float).reshape(-1, 3, 3))
    if center.shape[1] != 3 or cov.shape[0] != center.shape[0]:
        raise ValueError(f"center (N,3) and cov (N,3,3) must match, got {center.shape} and {cov.shape}")
    return center, cov


def mahalanobis_to_prism(center, cov, prism: Prism, method: str = "exact") -> np.ndarray:
    """c*^2 (N,) = min over z in the prism of (z-m)^T Sigma^{-1} (z-m) for centres (N,3) [m], cov (N,3,3) [m^2].

    method: "exact" (face enumeration, numba; any prism), "box" (numpy box-frame 27 patterns;
    boxes only) or "osqp" (iterative QP, eps 1e-9 + polishing; NaN where OSQP fails).
    0 where the centre is inside or on the prism.
    """
    center, cov = _as_batch(center, cov)
    if method == "exact":
        pk = _packed(prism)
        return _pairs_c2_kernel(
            center, cov, np.zeros(len(center), dtype=np.int64), pk.max_faces,
            pk.ref, pk.rho, pk.A, pk.b, pk.foff, pk.fsets, pk.fsize, pk.fsoff,
        )  # fmt: skip
    if method == "box":
        if not prism.is_box:
            raise ValueError(f"method='box' needs a box, {prism.name!r} is a general prism")
        return _box_c2_numpy(center, cov, prism)
    if method == "osqp":
        return OsqpProjector(prism).solve(center, cov)[0]
    raise ValueError(f"unknown method {method!r}")


def clearance_to_prism(center, cov, prism: Prism, c2: float) -> np.ndarray:
    """Signed clearance d (N,) [m] per ellipsoid: the uniform face offset of eq. (11) at which c*^2 = c2.

    d > 0: every face may move out by d before the c2-ellipsoid touches; d < 0: faces must move in
    by |d|; d = -chebyshev_radius(prism) if the ellipsoid reaches the prism's deepest points.
    """
    center, cov = _as_batch(center, cov)
    if not c2 > 0.0:
        raise ValueError("c2 must be positive")
    pk = _packed(prism)
    return _pairs_clearance_kernel(
        center, cov, np.zeros(len(center), dtype=np.int64), float(c2), pk.max_faces,
        pk.ref, pk.rho, pk.cheb, pk.A, pk.b, pk.foff, pk.fsets, pk.fsize, pk.fsoff, pk.asets, pk.asize, pk.asoff,
    )  # fmt: skip


# --------------------------------------------------------------------------------------------
# Tube scan
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScanResult:
    """Outcome of scanning a tube (M checked times) against N obstacles.

    t (M,) [s]; c2 = c^2; names (N,); c2star (M,N) exact c*^2 where the bounding spheres meet,
    +inf where the prefilter proved them apart; violation (M,N) = c2star < c2;
    first_violation_t, last_violation_t (N,) [s], NaN if none; min_ratio (N,) min over t of
    c2star/c2 (inf if always prefiltered); clearance (N,) [m] min over t of the signed clearance d;
    clearance_t (N,) [s] the time attaining it; safe = no violation anywhere;
    n_exact, n_clearance: exact c*^2 / clearance evaluations done.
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


def scan_tube(tube: TubeResult, obstacles: ObstacleSet) -> ScanResult:
    """Scan every checked ellipsoid of `tube` against every obstacle (sphere prefilter, exact c*^2, clearance)."""
    pk = _packed(obstacles)
    center = np.ascontiguousarray(tube.center, dtype=float)
    cov = np.ascontiguousarray(tube.cov, dtype=float)
    M, N = len(center), pk.n
    tr = np.trace(cov, axis1=1, axis2=2)
    eps = REG_REL * np.maximum(tr, 1.0)
    radius = np.sqrt(np.max(tube.semi_axes, axis=1) ** 2 + tube.c2 * eps) if M else np.zeros(0)
    if N == 0 or M == 0:
        c2star = np.full((M, N), np.inf)
        dmin, targ, n_ex, n_cl = np.full(N, np.inf), np.full(N, -1), 0, 0
    else:
        c2star, dmin, targ, n_ex, n_cl = _scan_kernel(
            center, cov, radius, float(tube.c2), pk.max_faces, pk.ref, pk.rho, pk.cheb,
            pk.isbox, pk.lbk, pk.lbb, pk.zlo, pk.zhi, pk.cyaw, pk.syaw, pk.half,
            pk.A, pk.b, pk.foff, pk.fsets, pk.fsize, pk.fsoff, pk.asets, pk.asize, pk.asoff,
        )  # fmt: skip
    viol = c2star < tube.c2
    anyv = viol.any(axis=0)
    first = np.full(N, np.nan)
    last = np.full(N, np.nan)
    if M:
        first[anyv] = tube.t[np.argmax(viol[:, anyv], axis=0)]
        last[anyv] = tube.t[M - 1 - np.argmax(viol[::-1, anyv], axis=0)]
    min_ratio = (np.min(c2star, axis=0) / tube.c2) if M else np.full(N, np.inf)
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
    )
