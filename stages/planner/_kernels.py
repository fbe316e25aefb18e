"""numba kernels of the informed RRT* core, part 2: informed sampling and the AddNode loop (`grow_nb`)
over the tree and grid of `_tree.py` (the layout and the invariant are described there).

All functions avoid function-typed arguments so `cache=True` works.
"""

from __future__ import annotations

import numba
import numpy as np

from .geometry2d import seg_collides_nb
from ._tree import (_now, _detach, _attach, _propagate, _evert, _grid_rebuild, _grid_insert, _nearest, _near,
                    _prune, I_N, I_NSTR, I_ITER, I_HN, I_NX, I_NY, I_NREWIRE, I_NADOPT, I_NRECON, I_NPROP,
                    F_H, F_CPRUNE, F_CREC, F_DELTA, P_STEP, P_GOALBIAS, P_GOALR, P_GAMMAF, P_MUFREE,
                    P_PRUNEFRAC, P_STRBIAS, P_LOX, P_LOY, P_HIX, P_HIY, P_SX, P_SY, P_GX, P_GY, P_DEADLINE,
                    P_TOFF, P_TOL, P_GRIDF, Q_MAXITER, Q_INFORMED, Q_PRUNE, Q_MODE, Q_NCONV, Q_KSTART,
                    Q_RINFORMED, S_ITER, S_TIME, S_CONV, S_FULL, S_HFULL, S_NOSTRANDED, S_ADOPTED)


@numba.njit(cache=True, inline="always")
def _ellipse_point(rng, sx, sy, gx, gy, cbest):
    """Uniform point in {q : |q-s| + |q-g| <= cbest} (direct sampling, Gammell et al.)."""
    cx = 0.5 * (sx + gx)
    cy = 0.5 * (sy + gy)
    dmin = np.hypot(gx - sx, gy - sy)
    a = 0.5 * cbest
    bb = cbest * cbest - dmin * dmin
    b = 0.5 * np.sqrt(bb) if bb > 0.0 else 0.0
    if dmin > 0.0:
        ux = (gx - sx) / dmin
        uy = (gy - sy) / dmin
    else:
        ux = 1.0
        uy = 0.0
    rr = np.sqrt(rng.random())
    ph = 2.0 * np.pi * rng.random()
    ex = a * rr * np.cos(ph)
    ey = b * rr * np.sin(ph)
    return cx + ux * ex - uy * ey, cy + uy * ex + ux * ey


@numba.njit(cache=True)
def _informed_sample(rng, pf, cbest, ell_first):
    """Uniform in (ellipse of cbest) intersected with bounds, by rejection from the smaller set."""
    sx = pf[P_SX]
    sy = pf[P_SY]
    gx = pf[P_GX]
    gy = pf[P_GY]
    lox = pf[P_LOX]
    loy = pf[P_LOY]
    hix = pf[P_HIX]
    hiy = pf[P_HIY]
    for _ in range(10000):
        if ell_first:
            x, y = _ellipse_point(rng, sx, sy, gx, gy, cbest)
            if lox <= x <= hix and loy <= y <= hiy:
                return x, y
        else:
            x = lox + (hix - lox) * rng.random()
            y = loy + (hiy - loy) * rng.random()
            if np.hypot(x - sx, y - sy) + np.hypot(x - gx, y - gy) <= cbest:
                return x, y
    return x, y


@numba.njit(cache=True)
def sample_informed_nb(rng, pf, cbest, n, ell_first):
    out = np.empty((n, 2))
    for i in range(n):
        x, y = _informed_sample(rng, pf, cbest, ell_first)
        out[i, 0] = x
        out[i, 1] = y
    return out


# ---- main loop ----------------------------------------------------------------------------


@numba.njit(cache=True)
def grow_nb(
    rng, pf, pi, istate, fstate,
    X, parent, cost, elen, chead, snext, sprev, ghead, gnext,
    nrm, off, est, box,
    hist, ring, near_i, near_d2, near_cc, stack, strand,
):
    """Run AddNode (Algorithm 2, with RRT* choose-parent and rewiring) up to pi[Q_MAXITER] times.

    Returns (status, iterations done in this call).
    """
    cap = X.shape[0]
    hcap = hist.shape[0]
    step = pf[P_STEP]
    goal_bias = pf[P_GOALBIAS]
    goal_r = pf[P_GOALR]
    gamma_f = pf[P_GAMMAF]
    mu_free = pf[P_MUFREE]
    prune_frac = pf[P_PRUNEFRAC]
    str_bias = pf[P_STRBIAS]
    lox = pf[P_LOX]
    loy = pf[P_LOY]
    hix = pf[P_HIX]
    hiy = pf[P_HIY]
    sx = pf[P_SX]
    sy = pf[P_SY]
    gx = pf[P_GX]
    gy = pf[P_GY]
    deadline = pf[P_DEADLINE]
    toff = pf[P_TOFF]
    tol = pf[P_TOL]
    gridf = pf[P_GRIDF]
    max_iter = pi[Q_MAXITER]
    informed = pi[Q_INFORMED] != 0
    do_prune = pi[Q_PRUNE] != 0
    mode = pi[Q_MODE]
    nconv = pi[Q_NCONV]
    kstart = pi[Q_KSTART]
    r_informed = pi[Q_RINFORMED] != 0
    dmin = np.hypot(gx - sx, gy - sy)
    bounds_area = (hix - lox) * (hiy - loy)
    # gamma* = 2 (1 + 1/d)^(1/d) (mu / zeta_d)^(1/d), d = 2, zeta_2 = pi
    gstar_coef = 2.0 * np.sqrt(1.5) / np.sqrt(np.pi)

    # stranded list for biased regrowth sampling
    nstrand = 0
    if mode != 0:
        for i in range(2, istate[I_N]):
            if cost[i] == np.inf:
                strand[nstrand] = i
                nstrand += 1
    adopted_any = False

    status = S_ITER
    it = 0
    last_c = -1.0
    gamma = 0.0
    ell_first = True
    while it < max_iter:
        if deadline < np.inf and (it & 31) == 0:
            if _now() >= deadline:
                status = S_TIME
                break
        n = istate[I_N]
        if n >= cap - 1:
            status = S_FULL
            break
        if istate[I_HN] >= hcap - 1:
            status = S_HFULL
            break
        it += 1
        istate[I_ITER] += 1
        cbest = cost[1]
        if cbest != last_c:
            mu = mu_free
            ell_first = True
            if informed and cbest < np.inf:
                bb = cbest * cbest - dmin * dmin
                ell_area = np.pi * 0.25 * cbest * np.sqrt(bb if bb > 0.0 else 0.0)
                if r_informed and ell_area < mu:
                    mu = ell_area
                ell_first = ell_area <= bounds_area
            gamma = gamma_f * gstar_coef * np.sqrt(mu)
            last_c = cbest
        h = fstate[F_H]
        nx = istate[I_NX]
        ny = istate[I_NY]

        # -- sample
        from_strand = False
        xr = 0.0
        yr = 0.0
        if mode != 0 and nstrand > 0 and rng.random() < str_bias:
            while nstrand > 0:
                k = int(rng.random() * nstrand)
                if k >= nstrand:
                    k = nstrand - 1
                j = strand[k]
                if cost[j] == np.inf:
                    xr = X[j, 0]
                    yr = X[j, 1]
                    from_strand = True
                    break
                nstrand -= 1
                strand[k] = strand[nstrand]
        if not from_strand:
            if informed and cbest < np.inf:
                xr, yr = _informed_sample(rng, pf, cbest, ell_first)
            elif cbest == np.inf and rng.random() < goal_bias:
                xr = gx
                yr = gy
            else:
                xr = lox + (hix - lox) * rng.random()
                yr = loy + (hiy - loy) * rng.random()

        # -- nearest, steer
        inear, d2 = _nearest(xr, yr, X, cost, ghead, gnext, lox, loy, h, nx, ny)
        if inear < 0 or d2 == 0.0:
            pass
        else:
            d = np.sqrt(d2)
            ax = X[inear, 0]
            ay = X[inear, 1]
            if d > step:
                xn = ax + (xr - ax) * (step / d)
                yn = ay + (yr - ay) * (step / d)
                d = step
            else:
                xn = xr
                yn = yr
            ok = True
            if informed and cbest < np.inf and not from_strand:
                if np.hypot(xn - sx, yn - sy) + np.hypot(xn - gx, yn - gy) > cbest:
                    ok = False
            if ok and not seg_collides_nb(ax, ay, xn, yn, nrm, off, est, box):
                ntree = n - 1 - istate[I_NSTR]
                if ntree < 2:
                    ntree = 2
                rad = gamma * np.sqrt(np.log(ntree) / ntree)
                if rad > step:
                    rad = step
                cnt = _near(xn, yn, rad, X, ghead, gnext, lox, loy, h, nx, ny, near_i, near_d2)
                # choose parent (lines 7-17, with the collision check on (x_near, x_new))
                imin = inear
                cmin = cost[inear] + d
                for q in range(cnt):
                    j = near_i[q]
                    if j == inear:
                        near_cc[q] = 2
                        continue
                    near_cc[q] = 0
                    cj = cost[j]
                    if cj == np.inf:
                        continue
                    c = cj + np.sqrt(near_d2[q])
                    if c < cmin:
                        if seg_collides_nb(X[j, 0], X[j, 1], xn, yn, nrm, off, est, box):
                            near_cc[q] = 1
                        else:
                            near_cc[q] = 2
                            imin = j
                            cmin = c
                i = n
                X[i, 0] = xn
                X[i, 1] = yn
                chead[i] = -1
                _attach(i, imin, parent, chead, snext, sprev)
                elen[i] = np.hypot(xn - X[imin, 0], yn - X[imin, 1])
                cost[i] = cost[imin] + elen[i]
                cmin = cost[i]
                _grid_insert(i, X, ghead, gnext, lox, loy, h, nx, ny)
                istate[I_N] = n + 1
                # rewire (and adopt stranded nodes: their cost is inf)
                for q in range(cnt):
                    j = near_i[q]
                    if j == imin:
                        continue
                    dj = np.sqrt(near_d2[q])
                    c = cmin + dj
                    cj = cost[j]
                    if c < cj - 1e-10:
                        if near_cc[q] == 1:
                            continue
                        if near_cc[q] == 0:
                            if seg_collides_nb(X[j, 0], X[j, 1], xn, yn, nrm, off, est, box):
                                continue
                        if cj == np.inf:
                            _evert(j, X, parent, elen, chead, snext, sprev)
                            istate[I_NADOPT] += 1
                            adopted_any = True
                        else:
                            _detach(j, parent, chead, snext, sprev)
                            istate[I_NREWIRE] += 1
                        _attach(j, i, parent, chead, snext, sprev)
                        elen[j] = np.hypot(X[j, 0] - xn, X[j, 1] - yn)
                        cost[j] = cmin + elen[j]
                        newly, visited = _propagate(j, cost, elen, chead, snext, stack)
                        istate[I_NPROP] += visited
                        if cj == np.inf:
                            istate[I_NSTR] -= 1 + newly
                            istate[I_NRECON] += 1 + newly
                # goal connection
                dg = np.hypot(gx - xn, gy - yn)
                cg = cmin + dg
                if dg <= goal_r and cg < cost[1] - 1e-10:
                    if not seg_collides_nb(xn, yn, gx, gy, nrm, off, est, box):
                        _detach(1, parent, chead, snext, sprev)
                        _attach(1, i, parent, chead, snext, sprev)
                        elen[1] = dg
                        cost[1] = cg
                # keep the grid cell near the rewiring radius
                hr = h / (gridf * rad)
                if hr > 1.5 or hr < 0.5:
                    _grid_rebuild(istate[I_N], X, ghead, gnext, istate, fstate, pf, gridf * rad)

        # -- bookkeeping: history, prune, convergence, regrow stop
        cnow = cost[1]
        if cnow != fstate[F_CREC]:
            hn = istate[I_HN]
            hist[hn, 0] = istate[I_ITER]
            hist[hn, 1] = _now() + toff
            hist[hn, 2] = cnow
            istate[I_HN] = hn + 1
            fstate[F_CREC] = cnow
        if do_prune and cnow < np.inf and cnow < (1.0 - prune_frac) * fstate[F_CPRUNE]:
            _prune(cnow, X, parent, cost, elen, chead, snext, sprev, ghead, gnext, istate, fstate, pf, stack)
            fstate[F_CPRUNE] = cnow
            if mode != 0:  # indices moved: rebuild the stranded list
                nstrand = 0
                for j in range(2, istate[I_N]):
                    if cost[j] == np.inf:
                        strand[nstrand] = j
                        nstrand += 1
        if tol >= 0.0:
            k = kstart + it
            slot = k % nconv
            if k > nconv:
                old = ring[slot]
                fstate[F_DELTA] = np.inf
                if old < np.inf and cnow < np.inf:
                    delta = abs(cnow - old) / old
                    fstate[F_DELTA] = delta
                    if delta <= tol:
                        ring[slot] = cnow
                        status = S_CONV
                        break
            ring[slot] = cnow
        if mode == 1 and istate[I_NSTR] == 0:
            status = S_NOSTRANDED
            break
        if mode == 2 and (adopted_any or istate[I_NSTR] == 0):
            status = S_ADOPTED
            break
    return status, it
