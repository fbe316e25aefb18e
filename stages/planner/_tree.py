"""numba kernels of the informed RRT* core, part 1: the tree arrays, the spatial grid, prune and
cleanup (the AddNode loop and the informed sampling that use them are in `_kernels.py`).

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
