"""numba kernels of the collision scan, part 3: the tube scans (every checked time against every
candidate building, dense and index-driven) over the per-pair kernels of `faces.py` (exact c*^2
and clearance by face enumeration) and `certify.py` (their certificates).
"""

from __future__ import annotations

import numba
import numpy as np

from .faces import (TOL_REL, _prep_diag, _prep_offdiag, _prep, _local_center, _reg, _lb_face, _ub_face)
from .certify import (_pair_scales, _clearance_certified, _top3_bound, _pair_c2)

__all__ = ["TOL_REL"]  # re-exported for scan/__init__ and crosscheck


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
