"""numba kernels of the informed RRT* core: tree arrays, spatial grid, AddNode loop, prune, cleanup.

Tree layout (all preallocated, capacity `cap`): X (cap,2) positions, parent (cap,) int64 (-1 none),
cost (cap,) cost-to-come (inf when not connected to the root), elen (cap,) length of the edge to the
parent, child lists as doubly linked sibling lists (chead, snext, sprev). Node 0 is the root
(start), node 1 the goal (a leaf that is never a parent and not in the grid). A node with
cost == inf other than the goal is *stranded* (its branch was cut off by a grown buffer).

Invariant kept by every operation: cost[c] == cost[parent[c]] + elen[c] for every connected
non-root node, elen[c] == |X[c] - X[parent[c]]|. Rewiring recomputes the costs of the whole
subtree from the edge lengths (no accumulated deltas).

Spatial grid: uniform buckets of side h over the bounds, singly linked lists (ghead per cell,
gnext per node); rebuilt on compaction and when the rewiring radius drifts away from h.

All functions avoid function-typed arguments so `cache=True` works.
"""

from __future__ import annotations

import time

import numba
import numpy as np

from .geometry2d import seg_collides_nb

# istate slots
I_N = 0  # number of nodes (incl. root and goal)
I_NSTR = 1  # stranded nodes (cost inf, index >= 2)
I_ITER = 2  # iterations done, total
I_HN = 3  # history rows used
I_NX = 4  # grid cells along x
I_NY = 5  # grid cells along y
I_NPRUNE = 6  # prunes done
I_NREWIRE = 7  # rewires done
I_NADOPT = 8  # stranded branches adopted
I_NREBUILD = 9  # grid rebuilds
I_NRECON = 10  # stranded nodes re-connected by adoptions
I_NPROP = 11  # descendant cost updates done by rewiring (work of the propagation)
I_SIZE = 12

# fstate slots
F_H = 0  # grid cell size [m]
F_CPRUNE = 1  # c_best at the last prune
F_CREC = 2  # last c_best written to the history
F_DELTA = 3  # last convergence delta of the current run (inf if not computable)
F_SIZE = 4

# float params
P_STEP = 0
P_GOALBIAS = 1
P_GOALR = 2
P_GAMMAF = 3
P_MUFREE = 4
P_PRUNEFRAC = 5
P_STRBIAS = 6
P_LOX = 7
P_LOY = 8
P_HIX = 9
P_HIY = 10
P_SX = 11
P_SY = 12
P_GX = 13
P_GY = 14
P_DEADLINE = 15  # perf_counter() value to stop at (inf: none)
P_TOFF = 16  # history time = perf_counter() + P_TOFF
P_TOL = 17  # convergence tolerance (< 0: off)
P_GRIDF = 18  # target grid cell side / rewiring radius
P_SIZE = 19

# int params
Q_MAXITER = 0
Q_INFORMED = 1
Q_PRUNE = 2
Q_MODE = 3  # 0 normal, 1 regrow until no stranded node, 2 regrow until one branch adopted
Q_NCONV = 4
Q_KSTART = 5  # iterations already done in this run (convergence ring index)
Q_MAXCELLS = 6
Q_RINFORMED = 7  # 1: gamma* from min(free measure, informed ellipse area) once solved; 0: free measure
Q_SIZE = 8

# return status
S_ITER = 0
S_TIME = 1
S_CONV = 2
S_FULL = 3
S_HFULL = 4
S_NOSTRANDED = 5
S_ADOPTED = 6

MAX_CELLS = 1 << 16


@numba.njit(cache=True)
def _now():
    with numba.objmode(t="float64"):
        t = time.perf_counter()
    return t


# ---- child lists --------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def _detach(c, parent, chead, snext, sprev):
    p = parent[c]
    if p < 0:
        return
    if sprev[c] >= 0:
        snext[sprev[c]] = snext[c]
    else:
        chead[p] = snext[c]
    if snext[c] >= 0:
        sprev[snext[c]] = sprev[c]
    parent[c] = -1
    snext[c] = -1
    sprev[c] = -1


@numba.njit(cache=True, inline="always")
def _attach(c, p, parent, chead, snext, sprev):
    parent[c] = p
    sprev[c] = -1
    h = chead[p]
    snext[c] = h
    if h >= 0:
        sprev[h] = c
    chead[p] = c


@numba.njit(cache=True)
def _propagate(v, cost, elen, chead, snext, stack):
    """cost[c] = cost[parent] + elen[c] over the subtree below v; returns (how many of those
    descendants, goal excluded, had cost inf before -- i.e. were stranded --, descendants visited)."""
    top = 0
    stack[top] = v
    top += 1
    newly = 0
    visited = 0
    while top > 0:
        top -= 1
        p = stack[top]
        cp = cost[p]
        c = chead[p]
        while c >= 0:
            if cost[c] == np.inf and c != 1:
                newly += 1
            cost[c] = cp + elen[c]
            stack[top] = c
            top += 1
            visited += 1
            c = snext[c]
    return newly, visited


@numba.njit(cache=True)
def _evert(s, X, parent, elen, chead, snext, sprev):
    """Make s the root of its (stranded) tree by reversing the parent links on its root path."""
    prev = -1
    cur = s
    while cur >= 0:
        nxt = parent[cur]
        _detach(cur, parent, chead, snext, sprev)
        if prev >= 0:
            _attach(cur, prev, parent, chead, snext, sprev)
            elen[cur] = np.hypot(X[cur, 0] - X[prev, 0], X[cur, 1] - X[prev, 1])
        prev = cur
        cur = nxt


# ---- spatial grid -------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def _cell_xy(x, y, lox, loy, h, nx, ny):
    cx = int((x - lox) / h)
    cy = int((y - loy) / h)
    if cx < 0:
        cx = 0
    elif cx >= nx:
        cx = nx - 1
    if cy < 0:
        cy = 0
    elif cy >= ny:
        cy = ny - 1
    return cx, cy


@numba.njit(cache=True)
def _grid_rebuild(n, X, ghead, gnext, istate, fstate, pf, h):
    lox = pf[P_LOX]
    loy = pf[P_LOY]
    w = pf[P_HIX] - lox
    hh = pf[P_HIY] - loy
    maxc = ghead.shape[0]
    if h <= 0.0:
        h = 1.0
    while True:
        nx = int(np.ceil(w / h))
        ny = int(np.ceil(hh / h))
        if nx < 1:
            nx = 1
        if ny < 1:
            ny = 1
        if nx * ny <= maxc:
            break
        h *= 1.25
    fstate[F_H] = h
    istate[I_NX] = nx
    istate[I_NY] = ny
    istate[I_NREBUILD] += 1
    for c in range(nx * ny):
        ghead[c] = -1
    for i in range(n):
        if i == 1:
            continue
        cx, cy = _cell_xy(X[i, 0], X[i, 1], lox, loy, h, nx, ny)
        c = cy * nx + cx
        gnext[i] = ghead[c]
        ghead[c] = i


@numba.njit(cache=True, inline="always")
def _grid_insert(i, X, ghead, gnext, lox, loy, h, nx, ny):
    cx, cy = _cell_xy(X[i, 0], X[i, 1], lox, loy, h, nx, ny)
    c = cy * nx + cx
    gnext[i] = ghead[c]
    ghead[c] = i


@numba.njit(cache=True)
def _nearest(qx, qy, X, cost, ghead, gnext, lox, loy, h, nx, ny):
    """Nearest node connected to the root (cost finite); ring search over grid cells."""
    cx, cy = _cell_xy(qx, qy, lox, loy, h, nx, ny)
    # distance from q to the border of its own cell (lower bound offset for ring r: (r-1)h + m)
    fx = qx - (lox + cx * h)
    fy = qy - (loy + cy * h)
    m = min(fx, h - fx, fy, h - fy)
    if m < 0.0:
        m = 0.0
    best = -1
    bd2 = np.inf
    rmax = max(cx, nx - 1 - cx, cy, ny - 1 - cy)
    for r in range(rmax + 1):
        if best >= 0 and r >= 1:
            lb = (r - 1) * h + m
            if lb * lb >= bd2:
                break
        y0 = cy - r
        y1 = cy + r
        for yy in range(max(y0, 0), min(y1, ny - 1) + 1):
            if yy == y0 or yy == y1:
                xs = 1
            else:
                xs = 2 * r if r > 0 else 1
            xx = cx - r
            while xx <= cx + r:
                if 0 <= xx < nx:
                    i = ghead[yy * nx + xx]
                    while i >= 0:
                        if cost[i] < np.inf:
                            dx = X[i, 0] - qx
                            dy = X[i, 1] - qy
                            d2 = dx * dx + dy * dy
                            if d2 < bd2:
                                bd2 = d2
                                best = i
                        i = gnext[i]
                xx += xs
    return best, bd2


@numba.njit(cache=True)
def _near(qx, qy, rad, X, ghead, gnext, lox, loy, h, nx, ny, out_i, out_d2):
    """All grid nodes (connected or stranded) within rad of q; returns the count."""
    r2 = rad * rad
    x0, y0 = _cell_xy(qx - rad, qy - rad, lox, loy, h, nx, ny)
    x1, y1 = _cell_xy(qx + rad, qy + rad, lox, loy, h, nx, ny)
    k = 0
    for yy in range(y0, y1 + 1):
        for xx in range(x0, x1 + 1):
            i = ghead[yy * nx + xx]
            while i >= 0:
                dx = X[i, 0] - qx
                dy = X[i, 1] - qy
                d2 = dx * dx + dy * dy
                if d2 <= r2:
                    out_i[k] = i
                    out_d2[k] = d2
                    k += 1
                i = gnext[i]
    return k


# ---- compaction (prune / cleanup) ---------------------------------------------------------


@numba.njit(cache=True)
def _compact(keep, X, parent, cost, elen, chead, snext, sprev, ghead, gnext, istate, fstate, pf, stack):
    """Drop nodes with keep False (0 and 1 must be kept); links to dropped parents become -1.

    Rebuilds child lists and the grid and recomputes every cost from the root. Returns the
    number of nodes removed.
    """
    n = istate[I_N]
    newidx = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        if keep[i]:
            newidx[i] = m
            m += 1
        else:
            newidx[i] = -1
    for i in range(n):
        j = newidx[i]
        if j < 0:
            continue
        p = parent[i]
        X[j, 0] = X[i, 0]
        X[j, 1] = X[i, 1]
        elen[j] = elen[i]
        parent[j] = newidx[p] if p >= 0 else -1
    for j in range(m):
        chead[j] = -1
        snext[j] = -1
        sprev[j] = -1
        cost[j] = np.inf
    for j in range(m):
        p = parent[j]
        if p >= 0:
            _attach(j, p, parent, chead, snext, sprev)
    cost[0] = 0.0
    _propagate(0, cost, elen, chead, snext, stack)  # returns (newly, visited); unused here
    nstr = 0
    for j in range(2, m):
        if cost[j] == np.inf:
            nstr += 1
    istate[I_N] = m
    istate[I_NSTR] = nstr
    _grid_rebuild(m, X, ghead, gnext, istate, fstate, pf, fstate[F_H])
    return n - m


@numba.njit(cache=True)
def _prune(cbest, X, parent, cost, elen, chead, snext, sprev, ghead, gnext, istate, fstate, pf, stack):
    """Remove nodes that cannot improve c_best: f_hat(q) = |start-q| + |q-goal| > c_best, unless
    a descendant can (so no kept node loses its ancestors). Returns the number removed."""
    n = istate[I_N]
    keep = np.zeros(n, dtype=np.bool_)
    sx = pf[P_SX]
    sy = pf[P_SY]
    gx = pf[P_GX]
    gy = pf[P_GY]
    lim = cbest * (1.0 + 1e-12)
    for i in range(n):
        if i > 1:
            fh = np.hypot(X[i, 0] - sx, X[i, 1] - sy) + np.hypot(X[i, 0] - gx, X[i, 1] - gy)
            if fh > lim:
                continue
        j = i
        while j >= 0 and not keep[j]:
            keep[j] = True
            j = parent[j]
    istate[I_NPRUNE] += 1
    return _compact(keep, X, parent, cost, elen, chead, snext, sprev, ghead, gnext, istate, fstate, pf, stack)


@numba.njit(cache=True)
def cleanup_nb(X, parent, cost, elen, chead, snext, sprev, ghead, gnext, istate, fstate, pf, stack, nrm, off, est, box):
    """CleanupNodes for the grown obstacles given as (nrm, off, est, box): delete nodes inside
    them, cut edges crossing them (the child's branch becomes stranded). Returns (deleted, cut)."""
    n = istate[I_N]
    keep = np.ones(n, dtype=np.bool_)
    deleted = 0
    for i in range(2, n):
        if seg_collides_nb(X[i, 0], X[i, 1], X[i, 0], X[i, 1], nrm, off, est, box):
            keep[i] = False
            deleted += 1
    cut = 0
    for i in range(1, n):
        p = parent[i]
        if not keep[i] or p < 0:
            continue
        if not keep[p] or seg_collides_nb(X[p, 0], X[p, 1], X[i, 0], X[i, 1], nrm, off, est, box):
            _detach(i, parent, chead, snext, sprev)
            cut += 1
    _compact(keep, X, parent, cost, elen, chead, snext, sprev, ghead, gnext, istate, fstate, pf, stack)
    return deleted, cut


@numba.njit(cache=True)
def prune_nb(X, parent, cost, elen, chead, snext, sprev, ghead, gnext, istate, fstate, pf, stack):
    return _prune(cost[1], X, parent, cost, elen, chead, snext, sprev, ghead, gnext, istate, fstate, pf, stack)


@numba.njit(cache=True)
def drop_stranded_nb(X, parent, cost, elen, chead, snext, sprev, ghead, gnext, istate, fstate, pf, stack):
    """Remove every stranded node (the goal is kept, detached if its branch goes)."""
    n = istate[I_N]
    keep = np.ones(n, dtype=np.bool_)
    for i in range(2, n):
        if cost[i] == np.inf:
            keep[i] = False
    return _compact(keep, X, parent, cost, elen, chead, snext, sprev, ghead, gnext, istate, fstate, pf, stack)


@numba.njit(cache=True)
def grid_rebuild_nb(X, ghead, gnext, istate, fstate, pf, h):
    _grid_rebuild(istate[I_N], X, ghead, gnext, istate, fstate, pf, h)


# ---- sampling -----------------------------------------------------------------------------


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
