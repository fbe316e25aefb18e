"""numba kernels of the collision scan, part 2: the certificates of c*^2 and d (issue 13).

Every c*^2 is returned as a bracket [lb, ub]:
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
Face enumeration itself is in `faces.py`.
"""

from __future__ import annotations

import numba
import numpy as np

from .faces import (TOL_REL, EPS, RND, GAP_REL, D_REL, FB_SWEEPS, _prep_diag, _prep, _solve_set,
    _local_center, _pair_clearance, _reg, _lb_face)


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
