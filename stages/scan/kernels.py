"""numba kernels of the collision scan: exact c*^2 and clearance by face enumeration, certified.

Core quantity, for an ellipsoid centre m [m], position covariance Sigma [m^2] and a convex prism
P = {z : A z <= b} (unit outward normals):

    c*^2 = min_{z in P} (z - m)^T Sigma^{-1} (z - m)            (dimensionless)

Exact method (face enumeration). The minimiser lies in the relative interior of one face of P,
and on that face's affine hull {A_S z = b_S} it is the unconstrained minimiser
    y = (A_S Sigma A_S^T)^{-1} (A_S m - b_S),  z = m - Sigma A_S^T y,  value = (A_S m - b_S).y.
The clearance d (CompObsDist, Algorithm 3) of P(d) = {A z <= b + d} solves a quadratic in d per
candidate face (see `_clear_sets`).

Certificates (issue 13). Every c*^2 is returned as a bracket [lb, ub]:
  ub  the value of a candidate that is feasible to within tol + its own rounding (RND times the
      magnitudes summed in its slack, so the test scales with ||Sigma||, the multipliers and the
      coordinates -- all local to the obstacle's bounding-sphere centre);
  lb  weak duality: in whitened coordinates min 1/2|w|^2 s.t. G w <= h (G = A L, h = b - A m) has
      dual value -1/2|G^T lam|^2 - lam.h for every lam >= 0, i.e. c*^2 >= 2 lam.g - lam^T H lam with
      g = A m - b, H = A Sigma A^T; optimised over the scale of lam this is (lam.g)^2/(lam^T H lam).
      Every candidate's clipped multipliers give one; the largest, minus a rounding margin
      (RND per unit of the magnitudes of g, the coordinates and sum |Sigma_ij|), is lb.
If ub - lb > GAP_REL ub the pair falls back to projected Gauss-Seidel ascent on the dual over
all faces (counted); the verdict always uses lb, so a gap can only make a pair look less safe.
A clearance d is accepted when the certified lb of c*^2 of P(d) is >= c^2 (1 - D_REL); otherwise
it is found again by bisection on that certified predicate (counted), so d is never optimistic.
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


# --------------------------------------------------------------------------------------------
# Certificates: weak-duality lower bounds, scaled feasibility, fallbacks
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _pair_scales(center, ref, o, rho, S):
    """(X, Sabs): coordinate scale [m] (|centre| + |ref| + rho, bounds the rounding of a.m - b) and
    sum |Sigma_ij| [m^2] (bounds the rounding of a_i^T Sigma a_j) of one pair."""
    X = max(abs(center[0]), abs(center[1]), abs(center[2])) + max(abs(ref[o, 0]), abs(ref[o, 1]), abs(ref[o, 2]))
    sabs = 0.0
    for i in range(3):
        for j in range(3):
            sabs += abs(S[i, j])
    return X + rho[o], sabs


@numba.njit(cache=True)
def _dual_finish(p, q, e, s, Sabs):
    """(raw, rigorous) weak-duality bound max_{t>=0} 2 t p - t^2 q = p^2/q of multipliers lam >= 0 with
    p = lam.(g - d), q = lam^T H lam, e = lam.(|g| + |d| + X), s = sum lam; rigorous subtracts the
    rounding of p (RND e per unit t) and of q (RND s^2 Sabs per unit t^2)."""
    if not (p > 0.0 and q > 0.0):
        return 0.0, 0.0
    t = p / q
    raw = p * t
    rig = raw * (1.0 - RND) - RND * (2.0 * t * e + t * t * s * s * Sabs)
    return raw, max(rig, 0.0)


@numba.njit(cache=True)
def _dual_set(k, i0, i1, i2, y, g, d, H, X, Sabs):
    """Weak-duality bound (raw, rigorous) from the multipliers max(y, 0) of active set (i0, i1, i2)[:k]."""
    l0 = max(y[0], 0.0)
    l1 = max(y[1], 0.0) if k > 1 else 0.0
    l2 = max(y[2], 0.0) if k > 2 else 0.0
    ad = abs(d) + X
    p = l0 * (g[i0] - d)
    e = l0 * (abs(g[i0]) + ad)
    q = l0 * l0 * H[i0, i0]
    if k > 1:
        p += l1 * (g[i1] - d)
        e += l1 * (abs(g[i1]) + ad)
        q += l1 * l1 * H[i1, i1] + 2.0 * l0 * l1 * H[i0, i1]
    if k > 2:
        p += l2 * (g[i2] - d)
        e += l2 * (abs(g[i2]) + ad)
        q += l2 * l2 * H[i2, i2] + 2.0 * (l0 * H[i0, i2] + l1 * H[i1, i2]) * l2
    return _dual_finish(p, q, e, l0 + l1 + l2, Sabs)


@numba.njit(cache=True)
def _c2_bounds(g, H, nf, sets, size, s0, s1, d, check_vertices, tol, X, Sabs, y, yb):
    """Bounds on c*^2 of P(d) = {A z <= b + d} from the candidates of active sets s0..s1.

    ub: smallest value of a candidate that is feasible to within tol + its rounding (RND times the
    magnitudes summed in its slack; scales with ||Sigma|| and the multipliers); lb: the largest
    weak-duality bound (rigorous, with its raw value lbr) of the candidates' clipped multipliers,
    valid whether or not the candidate is feasible. Returns (lb, lbr, ub, s_best) with the
    multipliers of s_best in yb."""
    ub = np.inf
    lb = 0.0
    lbr = 0.0
    sb = -1
    for s in range(s0, s1):
        k = size[s]
        i0, i1, i2 = sets[s, 0], sets[s, 1], sets[s, 2]
        r0 = g[i0] - d
        r1 = g[i1] - d if k > 1 else 0.0
        r2 = g[i2] - d if k > 2 else 0.0
        val = _solve_set(k, i0, i1, i2, H, r0, r1, r2, y)
        if val < 0.0:
            continue
        # the set's dual bound never exceeds its own value (weak duality on its affine hull)
        raw, rig = _dual_set(k, i0, i1, i2, y, g, d, H, X, Sabs) if val > lb else (0.0, 0.0)
        if rig > lb:
            lb = rig
            lbr = raw
            sb = s
            yb[0] = y[0]
            yb[1] = y[1] if k > 1 else 0.0
            yb[2] = y[2] if k > 2 else 0.0
        if val >= ub:
            continue
        if k == 3 and not check_vertices:
            ub = val
            continue
        ok = True
        for j in range(nf):
            h0 = H[j, i0] * y[0]
            sl = g[j] - d - h0
            err = abs(g[j]) + abs(d) + abs(h0)
            if k > 1:
                h1 = H[j, i1] * y[1]
                sl -= h1
                err += abs(h1)
            if k > 2:
                h2 = H[j, i2] * y[2]
                sl -= h2
                err += abs(h2)
            if sl > tol + RND * err:
                ok = False
                break
        if ok:
            ub = val
    return lb, lbr, ub, sb


@numba.njit(cache=True)
def _c2_certified(g, H, nf, sets, size, s0, s1, d, check_vertices, tol, X, Sabs, y, yb, lam, hl):
    """Certified c*^2 of P(d): (lb, ub, status). The verdict uses lb (rigorous lower bound).

    status 0: the enumeration closed the gap (ub - lb_raw <= GAP_REL ub); 1: it did not and the
    fallback (projected Gauss-Seidel ascent on the dual max_{lam>=0} 2 lam.(g-d) - lam^T H lam over
    all faces, from the best candidate's multipliers, every iterate a valid bound) closed it; 2: not
    closed even so -- lb is still a valid, conservative lower bound."""
    inside = True
    for k in range(nf):
        if g[k] - d > 0.0:
            inside = False
            break
    if inside:
        return 0.0, 0.0, 0
    lb, lbr, ub, sb = _c2_bounds(g, H, nf, sets, size, s0, s1, d, check_vertices, tol, X, Sabs, y, yb)
    if ub - lbr <= GAP_REL * ub:
        return lb, max(ub, lb), 0
    for j in range(nf):
        lam[j] = 0.0
    if sb >= 0:
        for i in range(size[sb]):
            lam[sets[sb, i]] = max(yb[i], 0.0)
    for j in range(nf):
        acc = 0.0
        for i in range(nf):
            acc += H[j, i] * lam[i]
        hl[j] = acc
    ad = abs(d) + X
    for sweep in range(FB_SWEEPS):
        for j in range(nf):
            hjj = H[j, j]
            if not hjj > 0.0:
                continue
            new = lam[j] + (g[j] - d - hl[j]) / hjj
            if new < 0.0:
                new = 0.0
            delta = new - lam[j]
            if delta != 0.0:
                lam[j] = new
                for i in range(nf):
                    hl[i] += H[i, j] * delta
        if sweep % 4 == 3 or sweep == FB_SWEEPS - 1:
            for j in range(nf):  # refresh H lam (drift of the incremental updates)
                acc = 0.0
                for i in range(nf):
                    acc += H[j, i] * lam[i]
                hl[j] = acc
            p = 0.0
            q = 0.0
            e = 0.0
            s = 0.0
            for j in range(nf):
                p += lam[j] * (g[j] - d)
                q += lam[j] * hl[j]
                e += lam[j] * (abs(g[j]) + ad)
                s += lam[j]
            raw, rig = _dual_finish(p, q, e, s, Sabs)
            if rig > lb:
                lb = rig
                lbr = raw
            if p > 0.0 and q > 0.0:  # primal point z = m - t Sigma A^T lam, value t^2 q
                t = p / q
                ok = True
                for j in range(nf):
                    sl = g[j] - d - t * hl[j]
                    if sl > tol + RND * (abs(g[j]) + abs(d) + abs(t * hl[j])):
                        ok = False
                        break
                if ok and t * t * q < ub:
                    ub = t * t * q
            if ub - lbr <= GAP_REL * ub:
                return lb, max(ub, lb), 1
    return lb, max(ub, lb), 2


@numba.njit(cache=True)
def _d_ok(dd, c2, tol, X, Sabs, nf, g, H, fsets, fsize, f_s0, f_s1, asets, asize, a_s0, a_s1, y, yb, lam, hl):
    """Is the clearance dd [m] certified, i.e. the rigorous lower bound of c*^2 of P(dd) >= c2 (1 - D_REL)?
    Growing (dd >= 0) keeps the true faces; shrinking a polygon needs every plane intersection."""
    if dd >= 0.0 or (f_s1 - f_s0) == (a_s1 - a_s0):
        lb, ub, st = _c2_certified(g, H, nf, fsets, fsize, f_s0, f_s1, dd, False, tol, X, Sabs, y, yb, lam, hl)
    else:
        lb, ub, st = _c2_certified(g, H, nf, asets, asize, a_s0, a_s1, dd, True, tol, X, Sabs, y, yb, lam, hl)
    return lb >= c2 * (1.0 - D_REL)


@numba.njit(cache=True)
def _clearance_certified(
    o, c2, tol, X, Sabs, rho, cheb, nf, g, H, fsets, fsize, fsoff, asets, asize, asoff, lbf, safe0, y0, y1, yb, lam, hl
):  # fmt: skip
    """Signed clearance d [m] that is never optimistic, and 1 if the fallback was needed.

    The closed-form root (`_pair_clearance`) is accepted only if the certified c*^2 of P(d) is >= c2
    (to D_REL); otherwise bisection on d in [lo, d] with that certified test as the predicate, lo
    a certified point (-r, the Chebyshev floor, is one by definition; 0 if P itself is certified clear)."""
    sel = np.empty(2, dtype=np.int64)
    d = _pair_clearance(o, c2, tol, rho, cheb, nf, g, H, fsets, fsize, fsoff, asets, asize, asoff, lbf, safe0, y0, y1, sel)
    r = cheb[o]
    if d <= -r:
        return -r, 0
    if sel[0] >= 0 and np.isfinite(d):  # cheap certificate: the root's own multipliers at P(d)
        tb = fsets if sel[1] == 0 else asets
        tz = fsize if sel[1] == 0 else asize
        k = tz[sel[0]]
        i0, i1, i2 = tb[sel[0], 0], tb[sel[0], 1], tb[sel[0], 2]
        if _solve_set(k, i0, i1, i2, H, g[i0], g[i1] if k > 1 else 0.0, g[i2] if k > 2 else 0.0, y0) >= 0.0 and \
                _solve_set(k, i0, i1, i2, H, 1.0, 1.0, 1.0, y1) >= 0.0:
            for i in range(k):
                y0[i] -= d * y1[i]
            if _dual_set(k, i0, i1, i2, y0, g, d, H, X, Sabs)[1] >= c2 * (1.0 - D_REL):
                return d, 0
    tol2 = tol + TOL_REL * rho[o]
    fs0, fs1, as0, as1 = fsoff[o], fsoff[o + 1], asoff[o], asoff[o + 1]
    if np.isfinite(d) and _d_ok(d, c2, tol2, X, Sabs, nf, g, H, fsets, fsize, fs0, fs1, asets, asize, as0, as1, y0, yb, lam, hl):
        return d, 0
    lo = -r
    if _d_ok(0.0, c2, tol2, X, Sabs, nf, g, H, fsets, fsize, fs0, fs1, asets, asize, as0, as1, y0, yb, lam, hl):
        lo = 0.0
    hi = d
    if not np.isfinite(hi) or hi <= lo:
        hi = max(lo, 0.0) + max(1.0, rho[o])
        while hi < 1e15 and _d_ok(hi, c2, tol2, X, Sabs, nf, g, H, fsets, fsize, fs0, fs1, asets, asize, as0, as1, y0, yb, lam, hl):
            lo = hi
            hi *= 2.0
    for it in range(200):
        if hi - lo <= 4.0 * EPS * (abs(lo) + abs(hi)) + 1e-300:
            break
        mid = 0.5 * (lo + hi)
        if _d_ok(mid, c2, tol2, X, Sabs, nf, g, H, fsets, fsize, fs0, fs1, asets, asize, as0, as1, y0, yb, lam, hl):
            lo = mid
        else:
            hi = mid
    return lo, 1


@numba.njit(cache=True)
def _top3_bound(g, H, SA, A, f0, nf, X, Sabs, y):
    """Cheap rigorous lower bound of c*^2 (after _prep_diag): the weak-duality bounds of the active
    sets formed by the (up to) three faces of largest g_k / sqrt(H_kk) -- exact when the minimiser
    lies on one of those faces, edges or their vertex."""
    i0 = i1 = i2 = -1
    v0 = v1 = v2 = 0.0
    for k in range(nf):
        if g[k] > 0.0 and H[k, k] > 0.0:
            v = g[k] * g[k] / H[k, k]
            if v > v0:
                i2, v2, i1, v1, i0, v0 = i1, v1, i0, v0, k, v
            elif v > v1:
                i2, v2, i1, v1 = i1, v1, k, v
            elif v > v2:
                i2, v2 = k, v
    if i0 < 0:
        return 0.0
    y[0] = g[i0] / H[i0, i0]
    best = _dual_set(1, i0, 0, 0, y, g, 0.0, H, X, Sabs)[1]
    idx = (i0, i1, i2)
    for k in (2, 3):
        if idx[k - 1] < 0:
            break
        for a in range(k):  # off-diagonal entries of the chosen faces
            for c in range(a + 1, k):
                ia, ic = idx[a], idx[c]
                h = A[f0 + ia, 0] * SA[ic, 0] + A[f0 + ia, 1] * SA[ic, 1] + A[f0 + ia, 2] * SA[ic, 2]
                H[ia, ic] = h
                H[ic, ia] = h
        r2 = g[i2] if k > 2 else 0.0
        if _solve_set(k, i0, i1, i2, H, g[i0], g[i1], r2, y) >= 0.0:
            v = _dual_set(k, i0, i1, i2, y, g, 0.0, H, X, Sabs)[1]
            if v > best:
                best = v
    return best


@numba.njit(cache=True)
def _pair_c2(o, m, S, tol, X, Sabs, rho, A, b, foff, fsets, fsize, fsoff, g, SA, H, y, yb, lam, hl):
    """Certified (lb, ub, status) of c*^2 for one pair (centre m local to obstacle o)."""
    f0 = foff[o]
    nf = foff[o + 1] - f0
    _prep(m, S, A, b, f0, nf, g, SA, H)
    return _c2_certified(g, H, nf, fsets, fsize, fsoff[o], fsoff[o + 1], 0.0, False, tol + TOL_REL * rho[o], X, Sabs,
                         y, yb, lam, hl)


@numba.njit(cache=True)
def _pairs_c2_kernel(center, cov, o_idx, max_faces, ref, rho, A, b, foff, fsets, fsize, fsoff):
    """Certified lower bound, upper bound and status of c*^2 for each (centre, cov, obstacle o_idx)."""
    n = center.shape[0]
    lo = np.empty(n)
    up = np.empty(n)
    st = np.empty(n, dtype=np.int64)
    S = np.empty((3, 3))
    m = np.empty(3)
    g = np.empty(max_faces)
    SA = np.empty((max_faces, 3))
    H = np.empty((max_faces, max_faces))
    lam = np.empty(max_faces)
    hl = np.empty(max_faces)
    y = np.empty(3)
    yb = np.empty(3)
    for i in range(n):
        o = o_idx[i]
        _reg(cov, i, S)
        tol = _local_center(center[i], ref, o, m)
        X, Sabs = _pair_scales(center[i], ref, o, rho, S)
        lo[i], up[i], st[i] = _pair_c2(o, m, S, tol, X, Sabs, rho, A, b, foff, fsets, fsize, fsoff, g, SA, H, y, yb, lam, hl)
    return lo, up, st


@numba.njit(cache=True)
def _pairs_clearance_kernel(
    center, cov, o_idx, c2, max_faces, ref, rho, cheb, A, b, foff, fsets, fsize, fsoff, asets, asize, asoff
):  # fmt: skip
    """Certified (never optimistic) signed clearance and fallback flag for each pair."""
    n = center.shape[0]
    out = np.empty(n)
    fb = np.empty(n, dtype=np.int64)
    S = np.empty((3, 3))
    m = np.empty(3)
    g = np.empty(max_faces)
    SA = np.empty((max_faces, 3))
    H = np.empty((max_faces, max_faces))
    lam = np.empty(max_faces)
    hl = np.empty(max_faces)
    y0 = np.empty(3)
    y1 = np.empty(3)
    yb = np.empty(3)
    c = np.sqrt(c2)
    for i in range(n):
        o = o_idx[i]
        _reg(cov, i, S)
        tol = _local_center(center[i], ref, o, m)
        X, Sabs = _pair_scales(center[i], ref, o, rho, S)
        f0 = foff[o]
        nf = foff[o + 1] - f0
        _prep(m, S, A, b, f0, nf, g, SA, H)
        lbf = _lb_face(g, H, nf, c)
        safe0 = False
        if lbf < 0.0 and fsoff[o + 1] - fsoff[o] != asoff[o + 1] - asoff[o]:  # polygon: prism itself clear?
            lb0, ub0, st0 = _c2_certified(g, H, nf, fsets, fsize, fsoff[o], fsoff[o + 1], 0.0, False,
                                          tol + TOL_REL * rho[o], X, Sabs, y0, yb, lam, hl)
            safe0 = lb0 >= c2
        out[i], fb[i] = _clearance_certified(o, c2, tol, X, Sabs, rho, cheb, nf, g, H, fsets, fsize, fsoff, asets, asize,
                                             asoff, lbf, safe0, y0, y1, yb, lam, hl)
    return out, fb


@numba.njit(cache=True)
def _scan_kernel(
    center, cov, radius, c2, max_faces, ref, rho, cheb, isbox, lbk, lbb, zlo, zhi, cyaw, syaw, half,
    A, b, foff, fsets, fsize, fsoff, asets, asize, asoff,
):  # fmt: skip
    """c*^2 (certified estimate, and its certified lower bound; +inf where the sphere prefilter proved
    the pair apart), the exact minimum over t of c*^2 per obstacle (prefiltered times included), the pruned
    certified minimum clearance, and counts (exact, clearance, c*^2 fallbacks, uncertified, d fallbacks)."""
    M = center.shape[0]
    N = ref.shape[0]
    c2star = np.full((M, N), np.inf)
    c2low = np.full((M, N), np.inf)
    lba = np.empty((N, M))
    lbs = np.full((N, M), np.inf)
    Sall = np.empty((M, 3, 3))
    S = np.empty((3, 3))
    m = np.empty(3)
    g = np.empty(max_faces)
    SA = np.empty((max_faces, 3))
    H = np.empty((max_faces, max_faces))
    lam = np.empty(max_faces)
    hl = np.empty(max_faces)
    y0 = np.empty(3)
    y1 = np.empty(3)
    yb = np.empty(3)
    c = np.sqrt(c2)
    n_exact = 0
    n_fb = 0
    n_unc = 0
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
                X, Sabs = _pair_scales(center[t], ref, o, rho, S)
                lo_, up_, st_ = _pair_c2(o, m, S, tol, X, Sabs, rho, A, b, foff, fsets, fsize, fsoff, g, SA, H, y0, yb, lam, hl)
                c2star[t, o] = up_ if st_ < 2 else lo_
                c2low[t, o] = lo_
                n_exact += 1
                if st_ > 0:
                    n_fb += 1
                if st_ > 1:
                    n_unc += 1
            else:  # f(m) >= lba + R and Sigma <= (R/c)^2 I: c*^2 >= max_k g_k^2 / H_kk >= c2 ((lba + R) / R)^2
                e = max(lba[o, t] + R, D - rho[o]) * (1.0 - 1e-12) - 1e-12
                if e > 0.0:
                    lbs[o, t] = c2 * (e / R) ** 2 * (1.0 - 1e-12)
                else:
                    lbs[o, t] = 0.0
    # min over t of c*^2 per obstacle the spheres meet at least once, prefiltered times included:
    # exact wherever a time's cheap bound (sphere, then the three worst faces) could beat the minimum
    c2min = np.empty(N)
    cand_t = np.empty(M, dtype=np.int64)
    cand_lb = np.empty(M)
    for o in range(N):
        best = np.inf
        for t in range(M):
            if c2low[t, o] < best:
                best = c2low[t, o]
        if best == np.inf:  # spheres apart at every time: c*^2 > c2 throughout, min not computed
            c2min[o] = np.inf
            continue
        nc = 0
        for t in range(M):
            if lbs[o, t] < best:
                cand_t[nc] = t
                cand_lb[nc] = lbs[o, t]
                nc += 1
        order = np.argsort(cand_lb[:nc])
        f0 = foff[o]
        nf = foff[o + 1] - f0
        for q in range(nc):
            if cand_lb[order[q]] >= best:
                break
            t = cand_t[order[q]]
            tol = _local_center(center[t], ref, o, m)
            _prep_diag(m, Sall[t], A, b, f0, nf, g, SA, H)
            X, Sabs = _pair_scales(center[t], ref, o, rho, Sall[t])
            if _top3_bound(g, H, SA, A, f0, nf, X, Sabs, y0) >= best:
                continue
            lo_, up_, st_ = _pair_c2(o, m, Sall[t], tol, X, Sabs, rho, A, b, foff, fsets, fsize, fsoff, g, SA, H, y0, yb, lam, hl)
            n_exact += 1
            if st_ > 0:
                n_fb += 1
            if st_ > 1:
                n_unc += 1
            if lo_ < best:
                best = lo_
        c2min[o] = best
    # Clearance: d_o = min_t d_o(t). Lower bounds lba <= f(m) - R <= lbf <= d(t) (cheapest first;
    # for boxes lba = f(m) - R)
    # and the upper bound ub(t) >= d(t) (worst face extreme point of the ellipsoid) discard every
    # time that cannot attain the minimum; the rest get the certified clearance in increasing lbf order.
    dmin = np.empty(N)
    targ = np.empty(N, dtype=np.int64)
    n_clear = 0
    n_dfb = 0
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
            X, Sabs = _pair_scales(center[t], ref, o, rho, S)
            _prep(m, S, A, b, f0, nf, g, SA, H)
            safe0 = c2low[t, o] >= c2  # certified lower bound; +inf when the sphere prefilter dropped the pair
            d, fb = _clearance_certified(o, c2, tol, X, Sabs, rho, cheb, nf, g, H, fsets, fsize, fsoff, asets, asize,
                                         asoff, lbf, safe0, y0, y1, yb, lam, hl)
            n_clear += 1
            n_dfb += fb
            if d < best:
                best = d
                bt = t
        dmin[o] = best
        targ[o] = bt
    return c2star, c2low, c2min, dmin, targ, n_exact, n_clear, n_fb, n_unc, n_dfb


@numba.njit(cache=True)
def _scan_sparse_kernel(
    center, cov, radius, c2, near_gap, max_faces, ref, rho, cheb, isbox, lbk, lbb, zlo, zhi, cyaw, syaw, half,
    A, b, foff, fsets, fsize, fsoff, asets, asize, asoff, toff, tidx,
):  # fmt: skip
    """`_scan_kernel` restricted to given times per obstacle: obstacle o (local index) is examined at
    the checked times tidx[toff[o]:toff[o+1]] (ascending) only, with the very same per-pair
    computations, in the same order, as `_scan_kernel` over all times. The caller chooses the times
    so that every time left out provably changes nothing (`scan_tube`): then c*^2, c2min and the
    clearance are bit-identical to `_scan_kernel`'s.

    Returns, aligned with tidx: c2star, c2low (+inf where the sphere prefilter proved the pair apart)
    and, per obstacle: near (some time with D - R - rho(1+1e-12) - 1e-12 <= near_gap, D the distance
    of the centres of the two bounding spheres, R the ellipsoid's), best0 (min c2low over the times
    the spheres meet, +inf if none), c2min, dmin, targ (the time index attaining dmin, -1 if none),
    ufirst (the first clearance upper bound U, at the time of smallest cheap bound lba), lbamin
    (that smallest lba); then the counts (exact, clearance, c*^2 fallbacks, uncertified, d
    fallbacks). c2min, dmin are +inf (targ -1) for an obstacle that is not near."""
    M = center.shape[0]
    K = ref.shape[0]
    P = tidx.shape[0]
    c2star = np.full(P, np.inf)
    c2low = np.full(P, np.inf)
    lba = np.empty(P)
    lbs = np.full(P, np.inf)
    near = np.zeros(K, dtype=np.bool_)
    best0 = np.full(K, np.inf)
    c2min = np.full(K, np.inf)
    dmin = np.full(K, np.inf)
    targ = np.full(K, -1, dtype=np.int64)
    ufirst = np.full(K, np.inf)
    lbamin = np.full(K, np.inf)
    Sall = np.empty((M, 3, 3))
    S = np.empty((3, 3))
    m = np.empty(3)
    g = np.empty(max_faces)
    SA = np.empty((max_faces, 3))
    H = np.empty((max_faces, max_faces))
    lam = np.empty(max_faces)
    hl = np.empty(max_faces)
    y0 = np.empty(3)
    y1 = np.empty(3)
    yb = np.empty(3)
    c = np.sqrt(c2)
    n_exact = 0
    n_fb = 0
    n_unc = 0
    n_clear = 0
    n_dfb = 0
    for t in range(M):
        _reg(cov, t, S)
        Sall[t] = S
    nmax = 0
    for o in range(K):
        if toff[o + 1] - toff[o] > nmax:
            nmax = toff[o + 1] - toff[o]
    cand_t = np.empty(nmax, dtype=np.int64)
    cand_lb = np.empty(nmax)
    for o in range(K):
        s0 = toff[o]
        s1 = toff[o + 1]
        # -- the sphere prefilter, the exact c*^2 where the spheres meet, the cheap bounds
        for p in range(s0, s1):
            t = tidx[p]
            S = Sall[t]
            cx, cy, cz = center[t, 0], center[t, 1], center[t, 2]
            R = radius[t]
            dx = cx - ref[o, 0]
            dy = cy - ref[o, 1]
            dz = cz - ref[o, 2]
            dxy2 = dx * dx + dy * dy
            D = np.sqrt(dxy2 + dz * dz)
            if isbox[o]:
                u = abs(cyaw[o] * dx + syaw[o] * dy) - half[o, 0]
                v = abs(syaw[o] * dx - cyaw[o] * dy) - half[o, 1]
                w = abs(dz) - half[o, 2]
                lba[p] = max(u, v, w) - R
            else:
                lba[p] = max(lbk[o] * np.sqrt(dxy2) - lbb[o], dz - zhi[o], zlo[o] - dz) - R
            if D - R - (rho[o] * (1.0 + 1e-12) + 1e-12) <= near_gap:
                near[o] = True
            if D <= R + rho[o] * (1.0 + 1e-12) + 1e-12:
                tol = _local_center(center[t], ref, o, m)
                X, Sabs = _pair_scales(center[t], ref, o, rho, S)
                lo_, up_, st_ = _pair_c2(o, m, S, tol, X, Sabs, rho, A, b, foff, fsets, fsize, fsoff, g, SA, H, y0, yb, lam, hl)
                c2star[p] = up_ if st_ < 2 else lo_
                c2low[p] = lo_
                n_exact += 1
                if st_ > 0:
                    n_fb += 1
                if st_ > 1:
                    n_unc += 1
            else:
                e = max(lba[p] + R, D - rho[o]) * (1.0 - 1e-12) - 1e-12
                if e > 0.0:
                    lbs[p] = c2 * (e / R) ** 2 * (1.0 - 1e-12)
                else:
                    lbs[p] = 0.0
        if not near[o] or s1 == s0:
            continue
        f0 = foff[o]
        nf = foff[o + 1] - f0
        # -- min over t of c*^2 (as _scan_kernel)
        best = np.inf
        for p in range(s0, s1):
            if c2low[p] < best:
                best = c2low[p]
        best0[o] = best
        if best < np.inf:
            nc = 0
            for p in range(s0, s1):
                if lbs[p] < best:
                    cand_t[nc] = tidx[p]
                    cand_lb[nc] = lbs[p]
                    nc += 1
            order = np.argsort(cand_lb[:nc])
            for q in range(nc):
                if cand_lb[order[q]] >= best:
                    break
                t = cand_t[order[q]]
                tol = _local_center(center[t], ref, o, m)
                _prep_diag(m, Sall[t], A, b, f0, nf, g, SA, H)
                X, Sabs = _pair_scales(center[t], ref, o, rho, Sall[t])
                if _top3_bound(g, H, SA, A, f0, nf, X, Sabs, y0) >= best:
                    continue
                lo_, up_, st_ = _pair_c2(o, m, Sall[t], tol, X, Sabs, rho, A, b, foff, fsets, fsize, fsoff, g, SA, H, y0, yb, lam, hl)
                n_exact += 1
                if st_ > 0:
                    n_fb += 1
                if st_ > 1:
                    n_unc += 1
                if lo_ < best:
                    best = lo_
        c2min[o] = best
        # -- clearance (as _scan_kernel; the positions p0 .. of this obstacle's times)
        p0 = s0
        for p in range(s0 + 1, s1):
            if lba[p] < lba[p0]:
                p0 = p
        lbamin[o] = lba[p0]
        U = np.inf
        nc = 0
        for qq in range(-1, s1 - s0):
            p = p0 if qq < 0 else s0 + qq
            if qq >= 0 and p == p0:
                continue
            if lba[p] >= U:
                continue
            t = tidx[p]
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
            if qq < 0:
                ufirst[o] = U
            cand_t[nc] = p
            cand_lb[nc] = lbf
            nc += 1
        order = np.argsort(cand_lb[:nc])
        bestd = np.inf
        bt = -1
        for q in range(nc):
            p = cand_t[order[q]]
            t = tidx[p]
            lbf = cand_lb[order[q]]
            if lbf >= bestd:
                break
            tol = _local_center(center[t], ref, o, m)
            S = Sall[t]
            X, Sabs = _pair_scales(center[t], ref, o, rho, S)
            _prep(m, S, A, b, f0, nf, g, SA, H)
            safe0 = c2low[p] >= c2
            d, fb = _clearance_certified(o, c2, tol, X, Sabs, rho, cheb, nf, g, H, fsets, fsize, fsoff, asets, asize,
                                         asoff, lbf, safe0, y0, y1, yb, lam, hl)
            n_clear += 1
            n_dfb += fb
            if d < bestd:
                bestd = d
                bt = t
        dmin[o] = bestd
        targ[o] = bt
    return (c2star, c2low, near, best0, c2min, dmin, targ, ufirst, lbamin,
            n_exact, n_clear, n_fb, n_unc, n_dfb)


@numba.njit(cache=True)
def _times_within(keys, start, items, x0, y0, cell, stride, center, ref, reach):
    """CSR (toff (K+1,), tidx) of the checked times t with |center[t] - ref[k]|_xy <= reach[k] [m] (horizontal
    distance), ascending
    per obstacle k, from a grid of the tube's centres: cell side `cell` [m], origin (x0, y0), occupied
    cell keys ix * stride + iy ascending, `items[start[c]:start[c+1]]` the times in cell c."""
    K = ref.shape[0]
    C = keys.shape[0]
    gx1 = keys[C - 1] // stride
    counts = np.zeros(K, dtype=np.int64)
    for pas in range(2):
        if pas == 1:
            toff = np.zeros(K + 1, dtype=np.int64)
            for k in range(K):
                toff[k + 1] = toff[k] + counts[k]
            tidx = np.empty(toff[K], dtype=np.int64)
        for k in range(K):
            r = reach[k]
            ix0 = max(int(np.floor((ref[k, 0] - r - x0) / cell)) - 1, 0)
            ix1 = min(int(np.floor((ref[k, 0] + r - x0) / cell)) + 1, gx1)
            iy0 = max(int(np.floor((ref[k, 1] - r - y0) / cell)) - 1, 0)
            iy1 = min(int(np.floor((ref[k, 1] + r - y0) / cell)) + 1, stride - 2)
            n = 0
            for ix in range(ix0, ix1 + 1):
                if iy1 < iy0:
                    break
                lo = np.searchsorted(keys, ix * stride + iy0)
                hi = np.searchsorted(keys, ix * stride + iy1, side="right")
                for ci in range(lo, hi):
                    for q in range(start[ci], start[ci + 1]):
                        t = items[q]
                        dx = center[t, 0] - ref[k, 0]
                        dy = center[t, 1] - ref[k, 1]
                        if np.sqrt(dx * dx + dy * dy) <= r:
                            if pas == 1:
                                tidx[toff[k] + n] = t
                            n += 1
            if pas == 0:
                counts[k] = n
            else:
                tidx[toff[k]:toff[k + 1]] = np.sort(tidx[toff[k]:toff[k + 1]])
    return toff, tidx
