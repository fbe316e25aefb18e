"""Informed RRT* in the plane (Berning et al. 2020, sec. 3.3, Algorithms 1-3; Gammell et al. 2014).

Layout, OMPL-style:

* sampling space -- `SamplingSpace`: the bounds rectangle; once a solution of cost c_best exists,
  direct uniform sampling of the prolate ellipse (8) {q : |q-start| + |q-goal| <= c_best}
  intersected with the bounds (`sample_informed`).
* validity checker -- `geometry2d.ObstacleField`: buffered convex polygons, exact segment test.
* objective -- path length (`interface.path_length`), with the admissible heuristic
  f_hat(q) = |start-q| + |q-goal| used for informed sampling and pruning (in the kernels).

The hot loop (sample, nearest, steer, collision, choose parent, rewire, goal connection, prune)
runs in one numba kernel over preallocated arrays (see `_kernels`).

`InformedRRTStar` is stateful so Algorithm 3 can drive it through the `interface.Planner` protocol:
`solve` (= `run`, lines 5-12, with the N_conv/tol stopping rule), `set_buffers` (CleanupNodes on
growth), `repair` (= `regrow`, Regrow), `best_path`, `cost`, `tree_edges`, `max_buffers`.
`plan` is the one-shot wrapper returning a `PlanResult`.
"""

from __future__ import annotations

import time

import numpy as np

from . import _kernels as K
from . import _tree as T
from .geometry2d import ObstacleField, seg_collides_nb
from .informed import (CleanupReport, PlanResult, RegrowReport, RunReport, SamplingSpace, _param_floats,
                       ellipse_axes)
from .interface import SolveReport, Termination

_BIG = 1 << 62


_STATUS = {T.S_ITER: "max_iter", T.S_TIME: "time", T.S_CONV: "converged",
           T.S_NOSTRANDED: "reconnected", T.S_ADOPTED: "adopted"}


class InformedRRTStar:
    """Stateful informed RRT* on a 2D rectangle with buffered convex polygon obstacles.

    start, goal: (2,) [m]; bounds: ((xmin, ymin), (xmax, ymax)) [m]; footprints: convex polygons
    (K_i,2) [m] (or objects with `.footprint`); buffers: scalar or (N,) [m] (>= 0).

    Options: seed (numpy Generator seed; or pass rng=), step [m] max steer length (default
    `default_step`: 1/5 of the bounds' shorter side), goal_bias (probability of sampling the goal
    before a solution exists), goal_connect_radius [m] (every new node within it tries a direct
    collision-free edge to the goal; inf = always), gamma_factor (gamma = factor * gamma*, > 1 for
    the Karaman-Frazzoli guarantee), radius_measure ("free": gamma* from the free-space measure
    = bounds area minus the buffered obstacles; "informed": from min(free, ellipse area) once a
    solution exists), informed (sample only the ellipse once a solution exists, and drop new
    nodes outside it), prune (each time c_best improves by prune_threshold, drop nodes with
    f_hat > c_best whose subtree has no node with f_hat <= c_best), stranded_bias (during
    `regrow`, probability of steering toward a stranded node), grid_factor (spatial-hash cell side
    as a fraction of the rewiring radius; the grid is rebuilt when it drifts by 1.5x), capacity (initial node capacity;
    doubles when full), collision_eps [m] (extra growth of the buffered polygons in the
    planner's conservative test).

    Rewiring radius r = min(gamma * sqrt(log n / n), step), n = nodes connected to the root.
    """

    def __init__(self, start, goal, bounds, footprints, buffers=0.0, *, seed=0, rng=None, step=None,
                 goal_bias=0.05, goal_connect_radius=np.inf, gamma_factor=1.1, informed=True,
                 prune=True, prune_threshold=0.01, stranded_bias=0.25, radius_measure="free",
                 grid_factor=0.3, capacity=4096, collision_eps=1e-9):
        t0 = time.perf_counter()
        self.start = np.asarray(start, dtype=float).reshape(2).copy()
        self.goal = np.asarray(goal, dtype=float).reshape(2).copy()
        lo, hi = np.asarray(bounds, dtype=float).reshape(2, 2)
        if not np.all(hi > lo):
            raise ValueError("bounds must be ((xmin, ymin), (xmax, ymax)) with xmax > xmin, ymax > ymin")
        self.space = SamplingSpace(lo.copy(), hi.copy())
        if not self.space.contains(np.array([self.start, self.goal])).all():
            raise ValueError("start and goal must lie inside the bounds")
        self.field = ObstacleField(footprints, buffers, eps=collision_eps)
        self._check_endpoints(self.field.buffers)
        self.rng = np.random.default_rng(seed) if rng is None else rng
        self.step = float(step) if step is not None else self.default_step(lo, hi)
        if not self.step > 0:
            raise ValueError("step must be > 0")
        if gamma_factor <= 0:
            raise ValueError("gamma_factor must be > 0")

        pf = _param_floats(self.start, self.goal, lo, hi)
        pf[T.P_STEP] = self.step
        pf[T.P_GOALBIAS] = float(goal_bias)
        pf[T.P_GOALR] = float(goal_connect_radius)
        pf[T.P_GAMMAF] = float(gamma_factor)
        pf[T.P_PRUNEFRAC] = float(prune_threshold)
        pf[T.P_STRBIAS] = float(stranded_bias)
        pf[T.P_GRIDF] = float(grid_factor)
        self._pf = pf
        self._pi = np.zeros(T.Q_SIZE, dtype=np.int64)
        self._pi[T.Q_INFORMED] = int(bool(informed))
        self._pi[T.Q_PRUNE] = int(bool(prune))
        self._pi[T.Q_NCONV] = 1
        self._pi[T.Q_MAXCELLS] = T.MAX_CELLS
        if radius_measure not in ("free", "informed"):
            raise ValueError("radius_measure must be 'free' or 'informed'")
        self._pi[T.Q_RINFORMED] = int(radius_measure == "informed")
        self._update_obstacles()

        cap = max(int(capacity), 16)
        self._alloc(cap)
        self._ghead = np.empty(T.MAX_CELLS, dtype=np.int64)
        self._istate = np.zeros(T.I_SIZE, dtype=np.int64)
        self._fstate = np.zeros(T.F_SIZE)
        self._fstate[T.F_CPRUNE] = np.inf
        self._fstate[T.F_CREC] = np.inf
        self._X[0] = self.start
        self._X[1] = self.goal
        self._cost[0] = 0.0
        self._istate[T.I_N] = 2
        self._try_root_goal()
        T.grid_rebuild_nb(self._X, self._ghead, self._gnext, self._istate, self._fstate, self._pf, self.step)
        self._hist = np.zeros((256, 3))
        self._ring = np.zeros(1)
        self._elapsed = time.perf_counter() - t0
        if self.goal_connected:
            self._record()

    # -- setup helpers ----------------------------------------------------------------------
    @staticmethod
    def default_step(lo, hi) -> float:
        """Default steer length: 1/5 of the shorter side of the bounds [m] (60 m on 500 x 300 m)."""
        return 0.2 * float(np.min(np.asarray(hi) - np.asarray(lo)))

    def _check_endpoints(self, buffers):
        d = self.field.halfspace_distance(np.array([self.start, self.goal]))
        if d.size and np.any(d <= np.asarray(buffers)[None, :] + self.field.eps):
            bad = np.nonzero(np.any(d <= np.asarray(buffers)[None, :] + self.field.eps, axis=0))[0]
            raise ValueError(
                f"start or goal lies inside buffered obstacle(s) {bad.tolist()}; the largest buffers "
                f"keeping them outside are {np.min(d, axis=0)[bad].tolist()} m"
            )

    def _update_obstacles(self):
        self._nrm, self._off, self._est, self._box = self.field.kernel_arrays()
        area = self.space.area
        blocked = self.field.blocked_area(self.space.lo, self.space.hi)
        self.free_measure = max(area - blocked, 0.05 * area)
        self._pf[T.P_MUFREE] = self.free_measure

    def _try_root_goal(self):
        """The root is a node too: give the goal the direct edge start->goal if it is free and better."""
        d = float(np.hypot(*(self.goal - self.start)))
        if not d < self._cost[1] - 1e-10 or seg_collides_nb(
                self.start[0], self.start[1], self.goal[0], self.goal[1], self._nrm, self._off, self._est,
                self._box):
            return
        par, chead, snext, sprev = self._parent, self._chead, self._snext, self._sprev
        p = par[1]
        if p >= 0:  # detach the goal from its parent's child list
            if sprev[1] >= 0:
                snext[sprev[1]] = snext[1]
            else:
                chead[p] = snext[1]
            if snext[1] >= 0:
                sprev[snext[1]] = sprev[1]
        par[1] = 0
        sprev[1] = -1
        snext[1] = chead[0]
        if chead[0] >= 0:
            sprev[chead[0]] = 1
        chead[0] = 1
        self._elen[1] = d
        self._cost[1] = d

    def _alloc(self, cap):
        self._X = np.zeros((cap, 2))
        self._parent = np.full(cap, -1, dtype=np.int64)
        self._cost = np.full(cap, np.inf)
        self._elen = np.zeros(cap)
        self._chead = np.full(cap, -1, dtype=np.int64)
        self._snext = np.full(cap, -1, dtype=np.int64)
        self._sprev = np.full(cap, -1, dtype=np.int64)
        self._gnext = np.full(cap, -1, dtype=np.int64)
        self._near_i = np.zeros(cap, dtype=np.int64)
        self._near_d2 = np.zeros(cap)
        self._near_cc = np.zeros(cap, dtype=np.int8)
        self._stack = np.zeros(cap, dtype=np.int64)
        self._strand = np.zeros(cap, dtype=np.int64)

    def _grow_capacity(self):
        n = self._istate[T.I_N]
        old = (self._X, self._parent, self._cost, self._elen, self._chead, self._snext, self._sprev,
               self._gnext)
        self._alloc(2 * self._X.shape[0])
        for new, o in zip((self._X, self._parent, self._cost, self._elen, self._chead, self._snext,
                           self._sprev, self._gnext), old):
            new[:n] = o[:n]

    def _kernel(self, max_iter, mode, deadline, tol, nconv, kstart):
        pf, pi = self._pf, self._pi
        pi[T.Q_MAXITER] = max_iter
        pi[T.Q_MODE] = mode
        pi[T.Q_NCONV] = max(nconv, 1)
        pi[T.Q_KSTART] = kstart
        pf[T.P_DEADLINE] = deadline
        pf[T.P_TOL] = tol
        pf[T.P_TOFF] = self._elapsed - self._t_call
        return K.grow_nb(
            self.rng, pf, pi, self._istate, self._fstate,
            self._X, self._parent, self._cost, self._elen, self._chead, self._snext, self._sprev,
            self._ghead, self._gnext, self._nrm, self._off, self._est, self._box,
            self._hist, self._ring, self._near_i, self._near_d2, self._near_cc, self._stack,
            self._strand,
        )

    def _drive(self, max_iter, time_budget, mode, tol=None, n_conv=None):
        """Call the kernel until a stop reason other than 'arrays full'. Returns (status, iterations)."""
        self._t_call = time.perf_counter()
        deadline = self._t_call + time_budget if time_budget is not None else np.inf
        remaining = _BIG if max_iter is None else int(max_iter)
        use_tol = tol is not None
        if use_tol:
            n_conv = int(n_conv) if n_conv is not None else 100
            if n_conv < 1:
                raise ValueError("n_conv must be >= 1")
            self._ring = np.full(n_conv, np.inf)
            self._fstate[T.F_DELTA] = np.inf
        done = 0
        status = T.S_ITER
        while remaining > 0:
            status, it = self._kernel(remaining, mode, deadline, float(tol) if use_tol else -1.0,
                                      n_conv if use_tol else 1, done)
            done += it
            remaining -= it
            if status == T.S_FULL:
                self._grow_capacity()
            elif status == T.S_HFULL:
                self._hist = np.concatenate([self._hist, np.zeros_like(self._hist)])
            else:
                break
        self._elapsed += time.perf_counter() - self._t_call
        return status, done

    # -- Algorithm 3 interface --------------------------------------------------------------
    def run(self, max_iter=None, *, time_budget=None, tol=None, n_conv=None) -> RunReport:
        """Add nodes (Algorithm 2) until max_iter iterations, time_budget [s], or convergence.

        Convergence (Algorithm 3 lines 5-12): after iteration k > n_conv of this call,
        delta = |cost_k - cost_{k-n_conv}| / cost_{k-n_conv}; stop when delta <= tol (never while
        either cost is inf). delta starts at inf in every call. At least one limit is required.
        """
        if max_iter is None and time_budget is None and tol is None:
            raise ValueError("give max_iter, time_budget and/or tol")
        if max_iter is None and time_budget is None:
            max_iter = _BIG
        status, done = self._drive(max_iter, time_budget, 0, tol, n_conv)
        delta = float(self._fstate[T.F_DELTA]) if tol is not None else float("nan")
        return RunReport(done, _STATUS.get(status, str(status)), self.c_best, delta)

    def solve(self, stop: Termination) -> SolveReport:
        """`Planner.solve`: `run` with the termination condition's limits."""
        return self.run(stop.max_iter, time_budget=stop.time_budget, tol=stop.tol, n_conv=stop.n_conv)

    def repair(self) -> RegrowReport:
        """`Planner.repair` after `set_buffers`: `regrow` with its defaults."""
        return self.regrow()

    def set_buffers(self, buffers) -> CleanupReport:
        """Set every obstacle's buffer [m]. Where a buffer grows, CleanupNodes: nodes inside the
        grown buffered obstacle are deleted with their edges, edges crossing it are removed; the
        branches below become *stranded* (kept, cost inf) until `regrow`. Shrinking or unchanged
        buffers delete nothing (the tree stays valid). Raises ValueError if start or goal would be
        inside a buffered obstacle: clamp the buffers to [0, `max_buffers()`]."""
        t = time.perf_counter()
        new = np.broadcast_to(np.asarray(buffers, dtype=float), (self.field.n_obstacles,)).copy()
        if np.any(~np.isfinite(new)) or np.any(new < 0):
            raise ValueError("buffers must be finite and >= 0")
        self._check_endpoints(new)
        old = self.field.buffers.copy()
        grown = new > old
        c_before = self.c_best
        self.field.set_buffers(new)
        self._update_obstacles()
        deleted = cut = 0
        if grown.any():
            gi = np.nonzero(grown)[0]
            est = self.field.edge_start
            rows = np.concatenate([np.arange(est[i], est[i + 1]) for i in gi])
            sub_est = np.concatenate([[0], np.cumsum(np.diff(est)[gi])]).astype(np.int64)
            deleted, cut = T.cleanup_nb(
                self._X, self._parent, self._cost, self._elen, self._chead, self._snext, self._sprev,
                self._ghead, self._gnext, self._istate, self._fstate, self._pf, self._stack,
                np.ascontiguousarray(self._nrm[rows]), np.ascontiguousarray(self._off[rows]),
                sub_est, np.ascontiguousarray(self._box[gi]),
            )
            self._fstate[T.F_CPRUNE] = np.inf  # prune again against the (possibly new) c_best
        else:
            self._try_root_goal()  # shrinking may have freed the straight line
        self._elapsed += time.perf_counter() - t
        if self.c_best != self._fstate[T.F_CREC]:
            self._record()
        n = self._istate[T.I_N]
        par = self._parent[:n]
        branches = int(np.sum((par[2:] < 0) & ~np.isfinite(self._cost[2:n])))
        return CleanupReport(grown, int(deleted), int(cut), int(self._istate[T.I_NSTR]), branches,
                             c_before, self.c_best)

    def _record(self):
        hn = self._istate[T.I_HN]
        if hn >= len(self._hist) - 1:
            self._hist = np.concatenate([self._hist, np.zeros_like(self._hist)])
        self._hist[hn] = (self._istate[T.I_ITER], self._elapsed, self.c_best)
        self._istate[T.I_HN] = hn + 1
        self._fstate[T.F_CREC] = self.c_best

    def regrow(self, max_iter=None, *, time_budget=None, until="all") -> RegrowReport:
        """Regrow (Algorithm 3 line 22): grow the root tree (informed RRT*, with a bias toward
        stranded nodes) until every stranded branch has been re-attached -- a new root-tree node
        that sees a stranded node within the rewiring radius adopts it; the branch is re-rooted
        at that node (edges reversed on its path) and all its costs recomputed -- or, with
        until="any", until the first adoption (the paper's literal wording). When max_iter
        (default 20000) or time_budget [s] runs out, the stranded nodes still unconnected are
        deleted (the goal is never deleted; it then waits, unconnected, for `run`)."""
        if until not in ("all", "any"):
            raise ValueError("until must be 'all' or 'any'")
        n_str0 = int(self._istate[T.I_NSTR])
        ad0 = int(self._istate[T.I_NADOPT])
        rc0 = int(self._istate[T.I_NRECON])
        if n_str0 == 0:
            return RegrowReport(0, "nothing stranded", 0, 0, 0, self.goal_connected, self.c_best)
        if max_iter is None and time_budget is None:
            max_iter = 20000
        status, done = self._drive(max_iter, time_budget, 1 if until == "all" else 2)
        left = int(self._istate[T.I_NSTR])
        pruned = 0
        if left:
            t = time.perf_counter()
            pruned = int(T.drop_stranded_nb(
                self._X, self._parent, self._cost, self._elen, self._chead, self._snext, self._sprev,
                self._ghead, self._gnext, self._istate, self._fstate, self._pf, self._stack))
            self._elapsed += time.perf_counter() - t
        # (stranded nodes removed by informed pruning during regrowth are neither reconnected nor pruned here)
        reconnected = int(self._istate[T.I_NRECON]) - rc0
        return RegrowReport(done, _STATUS.get(status, str(status)), int(self._istate[T.I_NADOPT]) - ad0,
                            reconnected, pruned, self.goal_connected, self.c_best)

    # -- queries ----------------------------------------------------------------------------
    @property
    def c_best(self) -> float:
        return float(self._cost[1])

    @property
    def cost(self) -> float:
        """`Planner.cost`: length of the best path [m] (inf if none)."""
        return self.c_best

    @property
    def goal_connected(self) -> bool:
        return bool(np.isfinite(self._cost[1]))

    @property
    def iterations(self) -> int:
        return int(self._istate[T.I_ITER])

    @property
    def elapsed(self) -> float:
        return float(self._elapsed)

    @property
    def n_nodes(self) -> int:
        return int(self._istate[T.I_N])

    @property
    def n_stranded(self) -> int:
        return int(self._istate[T.I_NSTR])

    @property
    def buffers(self) -> np.ndarray:
        return self.field.buffers.copy()

    @property
    def history(self) -> np.ndarray:
        return self._hist[: self._istate[T.I_HN]].copy()

    @property
    def stats(self) -> dict:
        s = self._istate
        return {"nodes": int(s[T.I_N]), "stranded": int(s[T.I_NSTR]), "iterations": int(s[T.I_ITER]),
                "prunes": int(s[T.I_NPRUNE]), "rewires": int(s[T.I_NREWIRE]),
                "adoptions": int(s[T.I_NADOPT]), "grid_rebuilds": int(s[T.I_NREBUILD]),
                "reconnected": int(s[T.I_NRECON]), "propagated": int(s[T.I_NPROP]), "grid_cell": float(self._fstate[T.F_H])}

    def tree(self):
        """(nodes (M,2), parents (M,), costs (M,)) copies; node 0 start, node 1 goal."""
        n = self._istate[T.I_N]
        return self._X[:n].copy(), self._parent[:n].copy(), self._cost[:n].copy()

    def tree_edges(self) -> np.ndarray:
        """(E,2,2) segments parent->child of every edge (for the viewer)."""
        X, par, _ = self.tree()
        c = np.nonzero(par >= 0)[0]
        return np.stack([X[par[c]], X[c]], axis=1)

    def stranded_nodes(self) -> np.ndarray:
        n = self._istate[T.I_N]
        return np.nonzero(~np.isfinite(self._cost[:n]) & (np.arange(n) >= 2))[0]

    def best_path(self):
        """(P,2) current best path start -> goal, or None if the goal is not connected."""
        if not self.goal_connected:
            return None
        chain = [1]
        par = self._parent
        while chain[-1] != 0:
            chain.append(int(par[chain[-1]]))
        return self._X[np.array(chain[::-1])].copy()

    def buffered_polygons(self) -> list[np.ndarray]:
        return self.field.buffered_polygons()

    def max_buffers(self, margin: float = 1e-6) -> np.ndarray:
        """(N,) largest buffers [m] that keep start and goal outside every buffered obstacle
        (minus margin and the collision eps); `set_buffers` refuses anything larger."""
        d = self.field.halfspace_distance(np.array([self.start, self.goal]))
        return np.min(d, axis=0) - margin - self.field.eps if d.size else np.zeros(0)

    def ellipse(self):
        """The current informed subset (8) as (centre (2,), a, b, angle [rad]), or None if unsolved."""
        if not self.goal_connected:
            return None
        a, b = ellipse_axes(self.start, self.goal, self.c_best)
        d = self.goal - self.start
        return 0.5 * (self.start + self.goal), a, b, float(np.arctan2(d[1], d[0]))

    def result(self) -> PlanResult:
        X, par, cost = self.tree()
        p = self.best_path()
        return PlanResult(
            path=p if p is not None else np.zeros((0, 2)), cost=self.c_best, nodes=X, parents=par,
            costs=cost, iterations=self.iterations, history=self.history, elapsed=self.elapsed,
            stats=self.stats,
        )

    def check(self, tol=1e-9) -> list[str]:
        """Internal consistency problems (empty list if none): costs, child lists, grid, collisions."""
        n = self._istate[T.I_N]
        X, par, cost, elen = self._X[:n], self._parent[:n], self._cost[:n], self._elen[:n]
        out = []
        if par[0] != -1 or cost[0] != 0:
            out.append("root is not a root with cost 0")
        kids = {i: [] for i in range(n)}
        for i in range(1, n):
            if par[i] >= 0:
                kids[int(par[i])].append(i)
        for p in range(n):
            got, c = [], self._chead[p]
            while c >= 0:
                got.append(int(c))
                c = self._snext[c]
            if sorted(got) != sorted(kids[p]):
                out.append(f"child list of {p} disagrees with parents")
        conn = np.zeros(n, bool)
        conn[0] = True
        order, k = [0], 0
        while k < len(order):
            for c in kids[order[k]]:
                conn[c] = True
                order.append(c)
            k += 1
        if len(order) + sum(1 for i in range(n) if par[i] < 0 and i != 0) > n:
            out.append("cycle")
        for i in range(1, n):
            if conn[i]:
                want = cost[par[i]] + np.hypot(*(X[i] - X[par[i]]))
                if abs(cost[i] - want) > tol * max(1.0, abs(want)):
                    out.append(f"cost of {i} {cost[i]} != {want}")
                if abs(elen[i] - np.hypot(*(X[i] - X[par[i]]))) > tol:
                    out.append(f"elen of {i}")
            elif np.isfinite(cost[i]):
                out.append(f"node {i} unconnected but finite cost")
        if int(np.sum(~conn[2:])) != self._istate[T.I_NSTR]:
            out.append("stranded count")
        if self.field.points_inside(X).any():
            out.append("node inside a buffered obstacle")
        c = np.nonzero(par >= 0)[0]
        if len(c) and self.field.segments_collide(X[par[c]], X[c]).any():
            out.append("edge crosses a buffered obstacle")
        # grid: every node except the goal exactly once, in its cell
        seen = np.zeros(n, int)
        nx, ny, h = self._istate[T.I_NX], self._istate[T.I_NY], self._fstate[T.F_H]
        for cell in range(nx * ny):
            i = self._ghead[cell]
            while i >= 0:
                seen[i] += 1
                i = self._gnext[i]
        if seen[1] != 0 or np.any(seen[np.arange(n) != 1] != 1):
            out.append("grid membership")
        return out


def plan(start, goal, bounds, footprints, buffers=0.0, *, max_iter=None, time_budget=None, tol=None,
         n_conv=None, seed=0, **options) -> PlanResult:
    """One-shot informed RRT*: build an `InformedRRTStar` (options passed through) and run it.

    Budget: max_iter AddNode iterations and/or time_budget [s] and/or convergence tol/n_conv
    (default, if none given: 5000 iterations). History times count from the call.
    """
    t0 = time.perf_counter()
    planner = InformedRRTStar(start, goal, bounds, footprints, buffers, seed=seed, **options)
    planner._elapsed = time.perf_counter() - t0
    if max_iter is None and time_budget is None and tol is None:
        max_iter = 5000
    planner.run(max_iter, time_budget=time_budget, tol=tol, n_conv=n_conv)
    return planner.result()
