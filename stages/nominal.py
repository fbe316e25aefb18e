"""Stage `nominal`: noise-free simulation of the closed-loop vehicle along its desired trajectory.

RK4 at the scenario step dt [s] with the desired trajectory evaluated at each RK4 stage time
(t, t + dt/2, t + dt). The result keeps the full fine-grid trajectory because LC evaluates its
Jacobians at its own RK4 stage times, which lie on this grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from .models import VehicleModel, model_eval_inline
from .trajectory import DesiredTrajectory, reference_at


@dataclass(frozen=True)
class TimeGrid:
    """Fine step dt [s] (nominal, Monte Carlo) and output step = lc_substeps * dt [s] (LC, MC statistics)."""

    dt: float
    lc_substeps: int
    n_out: int  # number of output intervals K; output times are 0..K * lc_dt

    @property
    def lc_dt(self) -> float:
        return self.dt * self.lc_substeps

    @property
    def n_fine(self) -> int:
        return self.n_out * self.lc_substeps

    @property
    def t_out(self) -> np.ndarray:
        return np.arange(self.n_out + 1) * self.lc_dt

    @property
    def t_fine(self) -> np.ndarray:
        return np.arange(self.n_fine + 1) * self.dt

    @staticmethod
    def covering(duration: float, dt: float, lc_substeps: int) -> "TimeGrid":
        """Smallest grid whose output times reach `duration` [s]."""
        lc_dt = dt * lc_substeps
        return TimeGrid(dt=dt, lc_substeps=lc_substeps, n_out=max(1, int(np.ceil(duration / lc_dt - 1e-9))))


@dataclass(frozen=True)
class NominalResult:
    """Nominal trajectory: fine grid t_fine (M+1,) [s], x_fine (M+1, n_state), ref_fine (M+1, n_ref);
    the output grid is every `grid.lc_substeps`-th fine sample (properties t, x, ref)."""

    grid: TimeGrid
    t_fine: np.ndarray
    x_fine: np.ndarray
    ref_fine: np.ndarray

    @property
    def t(self) -> np.ndarray:
        return self.t_fine[:: self.grid.lc_substeps]

    @property
    def x(self) -> np.ndarray:
        return self.x_fine[:: self.grid.lc_substeps]

    @property
    def ref(self) -> np.ndarray:
        return self.ref_fine[:: self.grid.lc_substeps]


@nb.njit(cache=True)
def rk4_nominal_kernel(model_id, x0, traj_start, traj_vb, traj_ct, traj_dv, traj_w, traj_n, dt, p,
                       keep_every, n_noise, x_out, ref_out):
    """RK4 of xdot = f(x, ref(t), 0) from t = 0 with the desired trajectory evaluated at every stage
    time; every `keep_every`-th fine sample goes to x_out (K'+1, nx) and ref_out (K'+1, n_ref)."""
    nx = x0.shape[0]
    nref = ref_out.shape[1]
    m = (x_out.shape[0] - 1) * keep_every
    zero_n = np.zeros(n_noise)
    dummy = np.empty((1, 1))
    kst = np.empty((4, nx))  # the RK4 stage derivatives k1..k4
    xs = np.empty(nx)
    rr = np.empty((3, nref))  # the reference at t, t + dt/2, t + dt
    r0 = rr[0]
    r1 = rr[1]
    r2 = rr[2]
    x = x0.copy()
    reference_at(traj_start, traj_vb, traj_ct, traj_dv, traj_w, traj_n, 0.0, r0)
    x_out[0, :] = x
    ref_out[0, :] = r0
    for i in range(m):
        t = i * dt
        reference_at(traj_start, traj_vb, traj_ct, traj_dv, traj_w, traj_n, t + 0.5 * dt, r1)
        reference_at(traj_start, traj_vb, traj_ct, traj_dv, traj_w, traj_n, t + dt, r2)
        # one call site of the (inlined) model for the four stages: x + c_s dt k_{s-1}, c = 0, 1/2, 1/2, 1
        for s in range(4):
            if s == 0:
                for j in range(nx):
                    xs[j] = x[j]
            else:
                c = dt if s == 3 else 0.5 * dt
                for j in range(nx):
                    xs[j] = x[j] + c * kst[s - 1, j]
            ri = 0 if s == 0 else (2 if s == 3 else 1)
            # want_jac=None: no Jacobian, noise-free (a model may skip its gust terms when the gust state is 0)
            model_eval_inline(model_id, xs, rr[ri], zero_n, p, kst[s], None, dummy, dummy, dummy)
        for j in range(nx):
            x[j] += dt / 6.0 * (kst[0, j] + 2.0 * kst[1, j] + 2.0 * kst[2, j] + kst[3, j])
        for j in range(nref):
            r0[j] = r2[j]
        if (i + 1) % keep_every == 0:
            q = (i + 1) // keep_every
            for j in range(nx):
                x_out[q, j] = x[j]
            for j in range(nref):
                ref_out[q, j] = r2[j]


@nb.njit(cache=True, parallel=True)
def rk4_nominal_batch_kernel(model_id, x0, ts, tvb, tct, tdv, tw, tn, dt, p, keep_every, n_noise, x_out,
                             ref_out, n_keep):
    """Batched rk4_nominal_kernel over a leading plan axis (parallel over plans); plan b fills only
    its first n_keep[b] output rows (its own flight: the recursion is causal, so this prefix is
    what the padded run would give, without integrating the padding)."""
    for b in nb.prange(x0.shape[0]):
        m = n_keep[b]
        rk4_nominal_kernel(model_id, x0[b], ts[b], tvb[b], tct[b], tdv[b], tw[b], tn[b], dt, p[b],
                           keep_every, n_noise, x_out[b, :m], ref_out[b, :m])


def _traj_args(d: DesiredTrajectory):
    return (np.asarray(d.start, float), np.asarray(d.v_before, float), np.ascontiguousarray(d.corner_times, float),
            np.ascontiguousarray(d.dv, float), np.ascontiguousarray(d.widths, float), len(d.corner_times))


def simulate_nominal(model: VehicleModel, params: np.ndarray, desired: DesiredTrajectory,
                     grid: TimeGrid, x0: np.ndarray | None = None) -> NominalResult:
    """Noise-free closed-loop trajectory on `grid`; x0 defaults to the model's nominal initial state."""
    if x0 is None:
        x0 = model.initial_state(desired.sample(np.array([0.0]))[0], params)
    x_fine = np.empty((grid.n_fine + 1, model.n_state))
    ref_fine = np.empty((grid.n_fine + 1, model.n_ref))
    rk4_nominal_kernel(model.tag, np.asarray(x0, float), *_traj_args(desired), grid.dt,
                       np.ascontiguousarray(params, float), 1, model.n_noise, x_fine, ref_fine)
    return NominalResult(grid=grid, t_fine=grid.t_fine, x_fine=x_fine, ref_fine=ref_fine)


def simulate_nominal_batch(model: VehicleModel, params: np.ndarray, desired: list[DesiredTrajectory],
                           grid: TimeGrid, x0: np.ndarray, step: float | None = None,
                           n_out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Batched nominal for B plans on one grid: params (B, n_param), x0 (B, n_state).

    Returns (x, ref) sampled at the LC half steps only, (B, 2K+1, n_state) and (B, 2K+1, n_ref): what
    `propagate_covariance_batch` needs, without materializing B fine-grid trajectories.

    n_out (B,) ints <= grid.n_out: plan b is integrated over its own n_out[b] LC steps only (rows
    0..2 n_out[b] filled, bit-identical to the same rows of a full-length run; the rest NaN), so a
    group of plans of different durations costs the sum of their lengths, not B x the longest.

    step [s]: the RK4 step; None (default) is grid.dt, i.e. exactly the single-plan nominal. For
    screening many plans a coarser step that divides lc_dt / 2 (e.g. lc_dt / 2 itself) is 5x
    cheaper at the default grid: the nominal only feeds LC at the half steps, and its RK4 error
    there stays far below LC's own (tests/test_lc.py measures the difference of the position
    variances: <= 1e-6 relative on the benchmark's quadrotor plans at step = lc_dt / 2).
    """
    from .trajectory import pack_trajectories

    B = len(desired)
    half_dt = 0.5 * grid.lc_dt
    if step is None:
        h, keep = grid.dt, grid.lc_substeps // 2
    else:
        keep = int(round(half_dt / step))
        if not (step > 0 and keep >= 1 and abs(keep * step - half_dt) <= 1e-9 * half_dt):
            raise ValueError(f"nominal step must divide lc_dt / 2 = {half_dt:g} s (got {step!r})")
        h = half_dt / keep
    n_keep = half_step_rows(n_out, B, grid.n_out)
    x_half = np.empty((B, 2 * grid.n_out + 1, model.n_state))
    ref_half = np.empty((B, 2 * grid.n_out + 1, model.n_ref))
    rk4_nominal_batch_kernel(model.tag, np.ascontiguousarray(x0, float), *pack_trajectories(desired),
                             h, np.ascontiguousarray(params, float), keep, model.n_noise, x_half,
                             ref_half, n_keep)
    nan_tails(n_keep, x_half, ref_half)
    return x_half, ref_half


def half_step_rows(n_out, B: int, n_max: int) -> np.ndarray:
    """(B,) int64 half-step rows 2 n_out + 1 per plan, n_out checked in 0..n_max (default: all n_max).
    Part of the ragged batch layout that `simulate_nominal_batch` and `lc.propagate_covariance_batch`
    share (plan b's rows past its own end are NaN, `nan_tails`)."""
    if n_out is None:
        return np.full(B, 2 * n_max + 1, np.int64)
    n = np.asarray(n_out)
    if n.shape != (B,) or not np.issubdtype(n.dtype, np.integer) or np.any(n < 0) or np.any(n > n_max):
        raise ValueError(f"n_out must be {B} integers in 0..{n_max}")
    return 2 * n.astype(np.int64) + 1


def nan_tails(n_rows: np.ndarray, *arrays: np.ndarray) -> None:
    """arrays[k][b, n_rows[b]:] = NaN: the rows past each plan's end (never stale memory)."""
    for b, m in enumerate(np.asarray(n_rows).tolist()):
        for a in arrays:
            if m < a.shape[1]:
                a[b, m:] = np.nan
