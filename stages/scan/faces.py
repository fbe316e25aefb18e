"""numba kernels of the collision scan, part 1: exact c*^2 and clearance by face enumeration.

Core quantity, for an ellipsoid centre m [m], position covariance Sigma [m^2] and a convex prism
P = {z : A z <= b} (unit outward normals):

    c*^2 = min_{z in P} (z - m)^T Sigma^{-1} (z - m)            (dimensionless)

Exact method (face enumeration). The minimiser lies in the relative interior of one face of P,
and on that face's affine hull {A_S z = b_S} it is the unconstrained minimiser
    y = (A_S Sigma A_S^T)^{-1} (A_S m - b_S),  z = m - Sigma A_S^T y,  value = (A_S m - b_S).y.
The clearance d (CompObsDist, Algorithm 3) of P(d) = {A z <= b + d} solves a quadratic in d per
candidate face (see `_clear_sets`). The certificates are in `certify.py`, and the tube kernels that
use both are in `kernels.py` (one file of 1,037 lines before, split along these seams).
"""

from __future__ import annotations

import numba
import numpy as np

TOL_REL = 1e-9  # feasibility tolerance relative to the problem's length scale
EPS = 2.220446049250313e-16
RND = 16.0 * EPS  # rounding allowance per unit magnitude in certificate margins and slack tests
GAP_REL = 1e-9  # c*^2 certificate closed when ub - lb_raw <= GAP_REL * ub
D_REL = 1e-8  # clearance d certified when lb of c*^2 of P(d) >= c^2 (1 - D_REL)
FB_SWEEPS = 400  # Gauss-Seidel sweeps of the dual fallback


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
def _clear_sets(g, H, nf, sets, size, s0, s1, c2, tol, y0, y1, sel):
    """Smallest d whose candidate on set S has value c2 and lies in P(d), over sets s0..s1 (its set in sel[0])."""
    best = np.inf
    sel[0] = -1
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
                sel[0] = s
                break
    return best


@numba.njit(cache=True)
def _local_center(center, ref, o, m):
    m[0] = center[0] - ref[o, 0]
    m[1] = center[1] - ref[o, 1]
    m[2] = center[2] - ref[o, 2]
    return TOL_REL * (1.0 + max(abs(m[0]), abs(m[1]), abs(m[2])))


@numba.njit(cache=True)
def _pair_clearance(o, c2, tol, rho, cheb, nf, g, H, fsets, fsize, fsoff, asets, asize, asoff, lbf, safe0, y0, y1, sel):
    """Exact signed clearance d [m] of one (ellipsoid, obstacle) pair; g, H prepared.

    safe0: c*^2 of the prism itself >= c2, i.e. d >= 0; growing keeps the face structure, so the
    true-face table suffices. Otherwise all plane intersections and the Chebyshev case are checked.
    """
    tol = tol + TOL_REL * rho[o]
    sel[0] = -1
    sel[1] = 0
    if safe0 or lbf >= 0.0:
        return _clear_sets(g, H, nf, fsets, fsize, fsoff[o], fsoff[o + 1], c2, tol, y0, y1, sel)
    r = cheb[o]
    if lbf <= -r + tol:
        # Does the ellipsoid reach the prism's Chebyshev set (deepest points)? Then d = -r.
        v = _c2_sets(g, H, nf, asets, asize, asoff[o], asoff[o + 1], -r + tol, True, tol, y0)
        if v <= c2:
            return -r
    sel[1] = 1
    d = _clear_sets(g, H, nf, asets, asize, asoff[o], asoff[o + 1], c2, tol, y0, y1, sel)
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
