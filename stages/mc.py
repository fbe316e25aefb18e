"""Stage `mc`: Monte Carlo verification of the linear covariance (paper section 4.1).

The nonlinear stochastic closed loop X' = f(X, X_des(t), n) is integrated by Euler-Maruyama at the
nominal's fine step dt along the same desired trajectory (`nominal.ref_fine`, evaluated at the
start of each step): X += dt f(X, ref_i, xi / sqrt(dt)), xi ~ N(0, I) held constant over the
step. Because f is affine in the unit-intensity white noise n, this is the increment
dt f(X, ref, 0) + B_n sqrt(dt) xi -- the same noise-intensity convention as LC's B_n B_n^T. The
physics is `model_eval`, the one compiled f shared with the nominal and LC stages.

Initial state: X(0) = x_nominal(0) + S z, z ~ N(0, I), with S = V diag(sqrt(max(lambda, 0))) from
the eigendecomposition P0 = V diag(lambda) V^T. S S^T = P0 exactly for any PSD P0, singular ones
included (zero-variance states stay exactly nominal); a Cholesky factor would need jitter and
would perturb P0. Tiny negative eigenvalues (round-off of a PSD matrix) are clipped to zero.

Random numbers (`stages/rng.py`): every run r has its own xoshiro256++ stream keyed by (seed, r);
ziggurat normals (one 64-bit draw per normal in 99.3 % of the cases, versus a log, a sqrt and a
sin/cos per pair for Box-Muller, which would cost about as much as the model evaluation). Runs
are grouped in fixed-size chunks of CHUNK_RUNS; a run's trajectory depends only on (seed, r), and
a longer campaign with the same seed starts with the same runs.

Integration order: within a chunk the time loop is outside the run loop, so consecutive model
evaluations belong to different runs and the CPU overlaps their long sqrt/div latency chains
(a single run's step-to-step chain is latency-bound).

Accumulation (memory independent of the number of runs): at each output time (every
lc_substeps fine steps) each chunk sums over its runs the deviation d = X - x_nominal (a shift by
the nominal keeps the sums small, so the one-pass covariance formula loses no precision), the
upper triangle of d d^T, and d_i^3, d_i^4 (for the kurtosis-based standard error of the
variances). The sums over a chunk's runs are vectorized (reassociated, in an order fixed by the
compiled code). Chunks run in parallel (prange, dynamic schedule) in batches; their partial sums
are added to the running totals in chunk order, so a result depends only on (seed, runs) -- not
on the thread count, the batch size or the scheduling (bit for bit, for one compiled kernel). Memory: O(batch x K x n^2) for the partial sums
plus O(keep_samples x K), whatever `runs` is. Only the first `keep_samples` runs' positions are
kept (on the output grid).

Collision check: along every Euler-Maruyama step, the straight segment from the run's position
before the step to the one after it is tested against every obstacle the run has not yet entered
(and the position at t = 0); it meets the closed prism A z <= b when some point of it satisfies
every halfspace (Cyrus-Beck clipping). A wall thinner than one step is crossed, never jumped
over (testing the steps' ends only, a 1 mm wall that every run of a 40 m/s flight at dt = 0.1 s
crosses was entered by 0.02 % of the runs).
Pruning: l_j(B) = max_k (a_k . c_B - b_k) - r_B is a lower bound of the Euclidean distance of
the nominal positions of block B (within the sphere c_B, r_B, which also holds the next block's
first position) from obstacle j (unit outward normals), so a step whose two ends deviate from
their nominals by less than l_j(B) cannot meet j (both ends lie outside the same face); with
l_min(B) = min_j l_j(B) most steps cost two comparisons, and the others visit the obstacles in
ascending order of l_j and stop at the first one out of reach (so a step near a few buildings of
a large city costs those few).
The fraction of runs that ever entered each obstacle gets a Wilson 95 % score interval.

Whole flight, any building: a run that entered at least one obstacle at some fine step counts once
in `any_collision_count`, however many obstacles or steps (the event the verdict's budget is about).

Divergence rule (checked at every output time): a run has diverged when its state is non-finite
(or deviates by more than DIVERGED = 1e30 from the nominal in any state) or, when LC is given, when
its position deviates from the nominal by more than DIVERGE_SIGMA * sqrt(trace Sigma_LC(t)) +
DIVERGE_FLOOR [m], Sigma_LC the LC position covariance (sqrt(trace) >= the largest sigma in any
direction, so the radius is at least 10 sigma along every axis: a Gaussian run leaves it with a
probability ~1e-20; LC's known optimism of the quadrotor, variance ratio < 2, keeps that below
1e-9). The floor absorbs round-off where the covariance is ~0. A diverged run is stopped there,
counted once in `diverged_runs`, and contributes no later statistics; `n_valid[k]` counts the
runs that contribute at output time k (fewer than `runs` means the statistics are conditional on
not having diverged, which the verdict reports and which blocks SAFE).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numba as nb
import numpy as np

from .geometry import ObstacleSet, pack_halfspaces
from .lc import LCResult
from .models import VehicleModel
from .nominal import NominalResult
from .mc_kernels import DIVERGED, _add_in_order, mc_batch_kernel
from .rng import ZIG_FI, ZIG_KI, ZIG_WI

CHUNK_RUNS = 64  # runs per chunk: the unit of parallel work; fixes the summation order
STOP_BATCH_CHUNKS = 4  # with a stop rule, it is asked after every 4 chunks (256 runs): a fixed
# count, so where a campaign stops depends on (seed, runs, rule) only, never on the thread count
WILSON_Z = 1.959963984540054  # two-sided 95 %
DIVERGE_SIGMA = 10.0  # k: a position farther than k sqrt(trace Sigma_LC) + DIVERGE_FLOOR from the nominal has diverged
DIVERGE_FLOOR = 0.1  # [m]


LB_BLOCK = 50  # fine steps per distance-lower-bound block


def _block_spheres(pos: np.ndarray, block: int) -> tuple[np.ndarray, np.ndarray]:
    """Per block of `block` fine steps, a sphere (centre (B, 3), radius (B,)) [m] holding the
    block's nominal positions AND the next block's first one: a step i -> i + 1 (i in block
    i // block) has both ends inside its block's sphere, so the Monte Carlo's segment test can use
    that block's bounds for the whole step."""
    n_pts = pos.shape[0]
    n_blocks = (n_pts + block - 1) // block
    pad = n_blocks * block - n_pts
    pts = np.concatenate([pos, np.repeat(pos[-1:], pad, axis=0)]).reshape(n_blocks, block, 3)
    center = pts.mean(axis=1)
    nxt = pos[np.minimum((np.arange(n_blocks) + 1) * block, n_pts - 1)]
    radius = np.sqrt(np.maximum(((pts - center[:, None, :]) ** 2).sum(axis=2).max(axis=1),
                                ((nxt - center) ** 2).sum(axis=1)))
    return center, radius


def _obstacle_arrays(obstacles: ObstacleSet, pos_nominal: np.ndarray, block: int = LB_BLOCK):
    """Packed halfspaces (faces (F,3), b (F,), offsets (N+1,)) and, per block of `block` fine
    steps, a lower bound on the nominal's distance to each obstacle l (B, N) [m] and its row
    minimum (B,). The bound for a block is max_f(a_f . c - b_f) - r, with c, r the block's bounding
    sphere of nominal positions (a face's signed distance is 1-Lipschitz): valid at every fine
    step of the block, and O(B N) memory instead of O(steps N)."""
    hs = pack_halfspaces(obstacles)  # the one packing (shared with the scan and the planner)
    n_obs = hs.n
    n_pts = pos_nominal.shape[0]
    n_blocks = (n_pts + block - 1) // block
    if n_obs == 0:
        return (np.zeros((0, 3)), np.zeros(0), np.zeros(1, np.int64), np.zeros((n_blocks, 0)),
                np.full(n_blocks, np.inf))
    face_A, face_b, offsets = hs.A, hs.b, hs.offsets
    center, radius = _block_spheres(pos_nominal, block)
    lb = np.empty((n_blocks, n_obs))
    step = max(1, 4096 // max(1, face_A.shape[0] // n_obs))  # obstacles per slice (bounded temporaries)
    for j0 in range(0, n_obs, step):
        j1 = min(n_obs, j0 + step)
        f0, f1 = offsets[j0], offsets[j1]
        vals = center @ face_A[f0:f1].T - face_b[f0:f1]  # (B, faces of the slice)
        lb[:, j0:j1] = np.maximum.reduceat(vals, offsets[j0:j1] - f0, axis=1)
    lb -= radius[:, None]
    return face_A, face_b, offsets, np.ascontiguousarray(lb), lb.min(axis=1)


REACH_FACTOR = 2.0  # obstacles within REACH_FACTOR x the divergence radius (+ REACH_SLACK) of the nominal
REACH_SLACK = 10.0  # [m]


def reachable_obstacles(obstacles: ObstacleSet, pos_nominal: np.ndarray, div_r2: np.ndarray,
                        substeps: int, block: int = LB_BLOCK) -> np.ndarray | None:
    """Indices (ascending) of the obstacles a run that has not diverged can enter, or None (all of
    them: no finite divergence radius, or every obstacle qualifies).

    A run is stopped (diverged) as soon as its position is farther than r(t_k) = sqrt(div_r2[k])
    [m] from the nominal at an output time t_k, so until it is stopped it stays within r of the
    nominal at every output time; between two output times it would have to move more than
    (REACH_FACTOR - 1) r + REACH_SLACK beyond that within one output interval (a ~10-sigma
    excursion in a tenth of a second at the default 10-sigma divergence radius) to reach an
    obstacle farther than REACH_FACTOR r + REACH_SLACK from the nominal. Those obstacles are left
    out of the collision test (their count is 0). Per block of `block` fine steps: the nominal
    positions' bounding sphere grown by REACH_FACTOR x the largest r of the output times the block
    touches + REACH_SLACK, queried in the spatial index (`spatial.obstacle_index`)."""
    n_obs = len(obstacles)
    if n_obs == 0 or not np.all(np.isfinite(div_r2)):
        return None
    from .spatial import obstacle_index

    n_pts = pos_nominal.shape[0]
    n_blocks = (n_pts + block - 1) // block
    center, radius = _block_spheres(pos_nominal, block)
    r_div = np.sqrt(div_r2)
    k0 = np.minimum(np.arange(n_blocks) * block // substeps, len(r_div) - 1)
    k1 = np.minimum(((np.arange(n_blocks) + 1) * block - 1) // substeps + 1, len(r_div) - 1)
    win = np.array([r_div[a:b + 1].max() for a, b in zip(k0.tolist(), k1.tolist())])
    sel = obstacle_index(obstacles).boxes.near_points_any(center, radius + REACH_FACTOR * win + REACH_SLACK)
    return None if len(sel) == n_obs else sel


def initial_sqrt(P0: np.ndarray) -> np.ndarray:
    """S with S S^T = P0 for a symmetric PSD (possibly singular) P0: V diag(sqrt(max(lambda, 0)))."""
    P0 = np.asarray(P0, float)
    if P0.ndim != 2 or P0.shape[0] != P0.shape[1]:
        raise ValueError("P0 must be a square matrix")
    if np.any(np.abs(P0 - P0.T) > 1e-12 * max(float(np.abs(P0).max(initial=0.0)), 1e-300)):
        raise ValueError("P0 is not symmetric")
    lam, V = np.linalg.eigh(0.5 * (P0 + P0.T))
    scale = max(float(np.abs(lam).max(initial=0.0)), 1e-300)
    if lam.min(initial=0.0) < -1e-9 * scale:
        raise ValueError(f"P0 is not positive semi-definite (eigenvalue {lam.min():.3e})")
    return np.ascontiguousarray(V * np.sqrt(np.maximum(lam, 0.0))[None, :])


def wilson_interval(count: np.ndarray, n: int, z: float = WILSON_Z) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial proportion count/n (two-sided, z = 1.96 for 95 %)."""
    count = np.asarray(count, float)
    if n <= 0:
        return np.zeros_like(count), np.ones_like(count)
    ph = count / n
    den = 1.0 + z * z / n
    centre = (ph + z * z / (2 * n)) / den
    half = z / den * np.sqrt(ph * (1.0 - ph) / n + z * z / (4.0 * n * n))
    return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)


@dataclass(frozen=True)
class MCResult:
    """Monte Carlo statistics on the output grid.

    t (K+1,) [s]; mean (K+1, n) sample mean state; cov (K+1, n, n) sample covariance (divisor
    N-1) in the state's units squared; var_se (K+1, n) standard error of the diagonal of cov
    (from the sample kurtosis: Var(s^2) ~ (m4 - s^4 (N-3)/(N-1)) / N); kurtosis (K+1, n)
    m4 / m2^2 (3 for Gaussian); n_valid (K+1,) runs contributing at each time (== runs unless some
    diverged); runs, seed; samples_position (S, K+1, 3) [m] of runs 0..S-1; collision_count
    (N_obs,) runs whose position entered each obstacle at some fine step; collision_fraction,
    wilson_low, wilson_high (N_obs,) its fraction and Wilson 95 % interval; any_collision_count runs
    that entered any obstacle at some fine step of the whole flight (each run once); diverged_runs
    and divergence_rule (see the module docstring); obstacle_names;
    state_names; position_index; dt [s] the Euler-Maruyama step; compare_channels: the model's
    state names compared with LC (`VehicleModel.compare_channels`); runs_requested the runs asked
    for (== runs unless a stop rule ended the campaign early, then `stopped_early` says why);
    ground_count runs that went below the ground, z = ground_level [m] (the vehicle's radius),
    within ground_window [s] (None: the ground was not checked), also counted in any_collision_count.
    """

    t: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    var_se: np.ndarray
    kurtosis: np.ndarray
    n_valid: np.ndarray
    runs: int
    seed: int
    samples_position: np.ndarray
    collision_count: np.ndarray
    collision_fraction: np.ndarray
    wilson_low: np.ndarray
    wilson_high: np.ndarray
    obstacle_names: tuple[str, ...]
    state_names: tuple[str, ...]
    position_index: tuple[int, int, int]
    dt: float
    collision_check: str = "every fine step, along the step's segment"
    compare_channels: tuple[str, ...] = ()
    any_collision_count: int = 0
    diverged_runs: int = 0
    divergence_rule: str = "non-finite state"
    runs_requested: int = 0
    stopped_early: str = ""
    ground_count: int = 0
    ground_window: tuple[float, float] | None = None
    ground_level: float = 0.0

    @property
    def was_stopped(self) -> bool:
        """True when the campaign stopped before `runs_requested` runs (its `stop` rule held):
        every statistic is then over the first `runs` runs, which are exactly the first `runs` runs
        of the full campaign."""
        return bool(self.stopped_early)

    @property
    def n_diverged(self) -> int:
        """Runs that diverged (by `divergence_rule`; each counted once)."""
        return int(self.diverged_runs)

    @property
    def position_mean(self) -> np.ndarray:
        return self.mean[:, list(self.position_index)]

    @property
    def position_cov(self) -> np.ndarray:
        i = np.asarray(self.position_index)
        return self.cov[:, i[:, None], i[None, :]]


def run_monte_carlo(model: VehicleModel, params: np.ndarray, nominal: NominalResult, P0: np.ndarray,
                    obstacles: ObstacleSet, runs: int, seed: int, keep_samples: int,
                    progress: Callable[[int, int], None] | None = None, *,
                    prune: bool = True, batch_chunks: int | None = None, lc: LCResult | None = None,
                    diverge_sigma: float = DIVERGE_SIGMA,
                    stop: Callable[[int, int, int], str] | None = None,
                    ground_window=None) -> MCResult:
    """Monte Carlo of the nonlinear stochastic model along `nominal`'s desired trajectory.

    runs >= 2 runs of Euler-Maruyama at nominal.grid.dt from X(0) ~ N(nominal.x_fine[0], P0);
    statistics on the output grid; `progress(done, runs)` is called between batches of chunks.
    prune=False disables the collision-check pruning and batch_chunks sets how many chunks one
    parallel call integrates (neither changes any result; both for tests and benchmarks).
    lc (on the nominal's output grid) enables the k-sigma divergence rule, k = diverge_sigma;
    without it only non-finite runs count as diverged.
    stop(any_count, diverged, runs_done) -> reason (empty: go on) is asked after every
    STOP_BATCH_CHUNKS chunks; a non-empty reason ends the campaign there, and the result is over
    the runs done (`runs` < `runs_requested`, `stopped_early` the reason). The runs done are the
    first runs of the full campaign, bit for bit, so a rule that stops only once the remaining runs
    cannot change a decision leaves that decision as the full campaign would have made it.
    ground_window (t0, t1[, level]) [s, s, m] (`trajectory.GroundWindow`): a run below z = level
    (0 if absent) at a fine step in it has met the ground (`ground_count`, and once in `any_collision_count`); None: not checked.
    """
    if runs < 2:
        raise ValueError("Monte Carlo needs at least 2 runs")
    if seed < 0:
        raise ValueError("seed must be non-negative")
    g = nominal.grid
    n = model.n_state
    K = g.n_out
    x_fine = np.ascontiguousarray(nominal.x_fine, float)
    ref_fine = np.ascontiguousarray(nominal.ref_fine, float)
    params = np.ascontiguousarray(params, float)
    S0 = initial_sqrt(P0)
    pos_idx = np.asarray(model.position_index, np.int64)
    keep = int(min(max(keep_samples, 0), runs))
    samples = np.zeros((keep, K + 1, 3))
    ntri = n * (n + 1) // 2
    div_r2, rule = divergence_radius2(lc, K, diverge_sigma)
    sel = reachable_obstacles(obstacles, x_fine[:, pos_idx], div_r2, g.lc_substeps)
    kernel_obstacles = obstacles if sel is None else ObstacleSet(prisms=tuple(obstacles.prisms[i] for i in sel))
    face_A, face_b, obs_off, lb, lb_min = _obstacle_arrays(kernel_obstacles, x_fine[:, pos_idx])
    n_obs = len(kernel_obstacles)
    # per block, the obstacles in ascending order of their lower bound (`mc_kernels._check_segment` stops at
    # the first one the run's deviation provably cannot reach); a stable sort keeps ties in index order
    lb_order = np.ascontiguousarray(np.argsort(lb, axis=1, kind="stable").astype(np.int32))
    lb_sorted = np.ascontiguousarray(np.take_along_axis(lb, lb_order, axis=1))

    n_chunks = -(-runs // CHUNK_RUNS)
    if stop is not None:
        batch_chunks = STOP_BATCH_CHUNKS
    elif batch_chunks is None:
        batch_chunks = max(16, 8 * nb.get_num_threads())
    batch_chunks = max(1, min(int(batch_chunks), n_chunks))
    T1 = np.zeros((K + 1, n))
    T2 = np.zeros((K + 1, ntri))
    T3 = np.zeros((K + 1, n))
    T4 = np.zeros((K + 1, n))
    TV = np.zeros(K + 1, np.int64)
    TC = np.zeros(n_obs, np.int64)
    B1 = np.empty((batch_chunks, K + 1, n))
    B2 = np.empty((batch_chunks, K + 1, ntri))
    B3 = np.empty((batch_chunks, K + 1, n))
    B4 = np.empty((batch_chunks, K + 1, n))
    BV = np.empty((batch_chunks, K + 1), np.int64)
    BC = np.empty((batch_chunks, n_obs), np.int64)
    BA = np.empty(batch_chunks, np.int64)
    BD = np.empty(batch_chunks, np.int64)
    BG = np.empty(batch_chunks, np.int64)
    TA = TD = TG = 0
    g_z = 0.0
    if ground_window is None:
        g_lo, g_hi = 0, 0
    else:
        g_z = float(ground_window[2]) if len(ground_window) > 2 else 0.0  # GroundWindow.level [m]
        t_first = float(nominal.t[0])  # fine step i is at t_first + i dt
        g_lo = max(0, int(math.ceil((float(ground_window[0]) - t_first) / g.dt - 1e-9)))
        g_hi = min(x_fine.shape[0], int(math.floor((float(ground_window[1]) - t_first) / g.dt + 1e-9)) + 1)
    seed_u = np.uint64(seed)
    done, stopped = runs, ""
    for first in range(0, n_chunks, batch_chunks):
        nc = min(batch_chunks, n_chunks - first)
        for arr in (B1, B2, B3, B4, BV, BC, BA, BD, BG):
            arr.fill(0)
        # dynamic scheduling (one chunk at a time) balances threads slowed by other processes;
        # every chunk writes only its own slots, so the schedule cannot change a result
        with nb.parallel_chunksize(1):
            mc_batch_kernel(model.tag, params, x_fine, ref_fine, g.lc_substeps, g.dt, S0, seed_u,
                            first, nc, CHUNK_RUNS, runs, pos_idx, model.n_noise, ZIG_KI, ZIG_WI, ZIG_FI, face_A, face_b,
                            obs_off, lb_sorted, lb_order, lb_min, LB_BLOCK, prune, div_r2, samples, B1, B2, B3, B4, BV, BC,
                            BA, BD, g_lo, g_hi, g_z, BG)
        _add_in_order(T1, B1, nc)
        _add_in_order(T2, B2, nc)
        _add_in_order(T3, B3, nc)
        _add_in_order(T4, B4, nc)
        TV += BV[:nc].sum(axis=0)
        TC += BC[:nc].sum(axis=0)
        TA += int(BA[:nc].sum())
        TD += int(BD[:nc].sum())
        TG += int(BG[:nc].sum())
        if progress is not None:
            progress(min((first + nc) * CHUNK_RUNS, runs), runs)
        if stop is not None and first + nc < n_chunks:
            stopped = stop(TA, TD, (first + nc) * CHUNK_RUNS)
            if stopped:
                done = (first + nc) * CHUNK_RUNS
                if progress is not None:
                    progress(runs, runs)
                break
    samples = samples[:done]

    N = TV.astype(float)
    Nc = np.maximum(N, 2.0)[:, None]
    m = T1 / Nc  # mean deviation from the nominal
    iu = np.triu_indices(n)
    S2 = np.zeros((K + 1, n, n))
    S2[:, iu[0], iu[1]] = T2
    S2 = S2 + np.triu(S2, 1).transpose(0, 2, 1)
    cov = (S2 - Nc[:, :, None] * m[:, :, None] * m[:, None, :]) / (Nc[:, :, None] - 1.0)
    # central moments (divisor N) for the kurtosis
    e2 = np.diagonal(S2, axis1=1, axis2=2) / Nc
    m2 = e2 - m * m
    m4 = T4 / Nc - 4.0 * m * T3 / Nc + 6.0 * m * m * e2 - 3.0 * m ** 4
    with np.errstate(invalid="ignore", divide="ignore"):
        kurt = np.where(m2 > 0, m4 / (m2 * m2), 3.0)
    var = np.diagonal(cov, axis1=1, axis2=2)
    var_se = np.sqrt(np.maximum(m4 - var * var * (Nc - 3.0) / (Nc - 1.0), 0.0) / Nc)
    mean = x_fine[:: g.lc_substeps] + m
    if sel is None:
        count = TC
    else:  # the obstacles no run can reach were never entered
        count = np.zeros(len(obstacles), np.int64)
        count[sel] = TC
    frac = count / done
    lo, hi = wilson_interval(count, done)
    return MCResult(t=nominal.t.copy(), mean=mean, cov=cov, var_se=var_se, kurtosis=kurt, n_valid=TV,
                    runs=int(done), seed=int(seed), samples_position=samples, collision_count=count,
                    collision_fraction=frac, wilson_low=lo, wilson_high=hi,
                    obstacle_names=tuple(obstacles.names), state_names=tuple(model.state_names),
                    position_index=tuple(model.position_index), dt=float(g.dt),
                    compare_channels=tuple(model.compare_channels), any_collision_count=int(TA),
                    diverged_runs=int(TD), divergence_rule=rule, runs_requested=int(runs),
                    stopped_early=stopped, ground_count=int(TG),
                    ground_window=None if ground_window is None else (float(ground_window[0]), float(ground_window[1])),
                    ground_level=g_z)


def divergence_radius2(lc: LCResult | None, K: int, k_sigma: float = DIVERGE_SIGMA) -> tuple[np.ndarray, str]:
    """Squared divergence radius per output time (K+1,) [m^2] and the rule as text: (k sqrt(trace
    Sigma_LC(t)) + DIVERGE_FLOOR)^2 with LC, else +inf (only non-finite states diverge)."""
    if lc is None:
        return np.full(K + 1, np.inf), "non-finite state"
    k = float(k_sigma)
    if not (math.isfinite(k) and k > 0):
        raise ValueError(f"diverge_sigma must be positive and finite, got {k_sigma}")
    if lc.P.shape[0] != K + 1:
        raise ValueError("LC and the nominal are on different output grids")
    tr = np.trace(lc.position_cov, axis1=1, axis2=2)
    r = k * np.sqrt(np.maximum(tr, 0.0)) + DIVERGE_FLOOR
    return np.ascontiguousarray(r * r), (f"non-finite state, or position farther than {k:g} sqrt(trace Sigma_LC(t)) "
                                          f"+ {DIVERGE_FLOOR:g} m from the nominal")


# ---------------------------------------------------------------------------------------------
# MC versus LC
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MCvsLC:
    """Per-time, per-channel relative deviation of the MC variance from the LC variance.

    t (K+1,) [s]; channels (C,) state names; indices (C,) state indices; lc_var, mc_var (K+1, C)
    variances (state units squared); rel_dev (K+1, C) = (mc_var - lc_var) / lc_var (NaN where
    lc_var is ~0); ci_half (K+1, C) half-width of the 95 % sampling interval of rel_dev
    (1.96 var_se / lc_var, kurtosis-based; the Gaussian value would be 1.96 sqrt(2/(N-1)) mc/lc);
    settle_time [s]: only t >= settle_time enters the maxima; max_abs_dev (C,), t_max (C,) [s]
    where it occurs, ci_at_max (C,) the interval half-width there, inside_ci_at_max (C,) bool;
    frac_inside_ci (C,) fraction of the compared times where |rel_dev| <= ci_half; mean_offset
    (K+1, C) (MC mean - LC nominal) / sqrt(lc_var).
    """

    t: np.ndarray
    channels: tuple[str, ...]
    indices: tuple[int, ...]
    lc_var: np.ndarray
    mc_var: np.ndarray
    rel_dev: np.ndarray
    ci_half: np.ndarray
    settle_time: float
    max_abs_dev: np.ndarray
    t_max: np.ndarray
    ci_at_max: np.ndarray
    inside_ci_at_max: np.ndarray
    frac_inside_ci: np.ndarray
    mean_offset: np.ndarray

    def table(self) -> list[dict]:
        """One row per channel: the maxima as plain floats (for summaries and reports)."""
        return [{"channel": c, "max_abs_rel_dev": float(self.max_abs_dev[i]), "t_s": float(self.t_max[i]),
                 "ci95_half": float(self.ci_at_max[i]), "inside_ci": bool(self.inside_ci_at_max[i]),
                 "frac_inside_ci": float(self.frac_inside_ci[i])} for i, c in enumerate(self.channels)]


def default_channels(mc: MCResult) -> tuple[int, ...]:
    """State indices of the channels the vehicle model compares between MC and LC (position and
    velocity-like states: x, y, z and vx, vy, vz for the quadrotor, V, psi, gamma for the fixed-wing)."""
    return tuple(mc.state_names.index(c) for c in mc.compare_channels)


def compare_with_lc(mc: MCResult, lc: LCResult, indices: Sequence[int] | None = None,
                    settle_time: float = 2.0, nominal_mean: np.ndarray | None = None) -> MCvsLC:
    """Relative deviation (MC var - LC var) / LC var per output time and channel.

    indices default to `default_channels(mc)`. Times before `settle_time` [s] and
    times where the LC variance is below 1e-9 of the channel's maximum (e.g. exactly known initial
    states) are excluded from the maxima and get NaN deviations. nominal_mean (K+1, n), e.g.
    nominal.x, gives mean_offset; without it mean_offset is NaN.
    """
    if lc.P.shape[0] != mc.t.shape[0]:
        raise ValueError("MC and LC are on different output grids")
    idx = tuple(default_channels(mc) if indices is None else (int(i) for i in indices))
    ii = np.asarray(idx, int)
    lc_var = np.diagonal(lc.P, axis1=1, axis2=2)[:, ii]
    mc_var = np.diagonal(mc.cov, axis1=1, axis2=2)[:, ii]
    se = mc.var_se[:, ii]
    floor = 1e-9 * np.maximum(np.abs(lc_var).max(axis=0, initial=0.0), 1e-300)
    valid = lc_var > floor[None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.where(valid, (mc_var - lc_var) / np.where(valid, lc_var, 1.0), np.nan)
        ci = np.where(valid, WILSON_Z * se / np.where(valid, lc_var, 1.0), np.nan)
    use = valid & (mc.t >= settle_time - 1e-9)[:, None]
    C = len(idx)
    max_abs = np.full(C, np.nan)
    t_max = np.full(C, np.nan)
    ci_max = np.full(C, np.nan)
    inside = np.zeros(C, bool)
    frac = np.full(C, np.nan)
    for c in range(C):
        u = np.flatnonzero(use[:, c])
        if len(u) == 0:
            continue
        k = u[np.argmax(np.abs(rel[u, c]))]
        max_abs[c] = abs(rel[k, c])
        t_max[c] = mc.t[k]
        ci_max[c] = ci[k, c]
        inside[c] = bool(max_abs[c] <= ci_max[c])
        frac[c] = float(np.mean(np.abs(rel[u, c]) <= ci[u, c]))
    if nominal_mean is not None:
        with np.errstate(invalid="ignore", divide="ignore"):
            off = np.where(valid, (mc.mean[:, ii] - nominal_mean[:, ii]) / np.sqrt(np.where(valid, lc_var, 1.0)),
                           np.nan)
    else:
        off = np.full_like(rel, np.nan)
    return MCvsLC(t=mc.t, channels=tuple(mc.state_names[i] for i in idx), indices=idx, lc_var=lc_var,
                  mc_var=mc_var, rel_dev=rel, ci_half=ci, settle_time=float(settle_time), max_abs_dev=max_abs,
                  t_max=t_max, ci_at_max=ci_max, inside_ci_at_max=inside, frac_inside_ci=frac, mean_offset=off)
