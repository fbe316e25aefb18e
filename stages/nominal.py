"""Stage `nominal`: noise-free simulation of the closed-loop vehicle along its desired trajectory.

RK4 at the scenario step dt [s] with the desired trajectory evaluated at each RK4 stage time
(t, t + dt/2, t + dt). The result keeps the full fine-grid trajectory because LC evaluates its
Jacobians at its own RK4 stage times, which lie on this grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from .models import VehicleModel, model_eval
from .trajectory import DesiredTrajectory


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
    """Nominal trajectory: fine grid t_fine (M+1,) [s], x_fine (M+1, n_state), ref_fine (M+1, 9);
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
def rk4_nominal_kernel(model_id, x0, ref_half, dt, p, x_out):
    """RK4 of xdot = f(x, ref, 0); ref_half (2M+1, 9) at half steps; writes x_out (M+1, nx)."""
    nx = x0.shape[0]
    m = x_out.shape[0] - 1
    zero_n = np.zeros(3)
    dummy = np.empty((1, 1))
    k1 = np.empty(nx)
    k2 = np.empty(nx)
    k3 = np.empty(nx)
    k4 = np.empty(nx)
    xs = np.empty(nx)
    x = x0.copy()
    x_out[0, :] = x
    for i in range(m):
        model_eval(model_id, x, ref_half[2 * i], zero_n, p, k1, False, dummy, dummy)
        for j in range(nx):
            xs[j] = x[j] + 0.5 * dt * k1[j]
        model_eval(model_id, xs, ref_half[2 * i + 1], zero_n, p, k2, False, dummy, dummy)
        for j in range(nx):
            xs[j] = x[j] + 0.5 * dt * k2[j]
        model_eval(model_id, xs, ref_half[2 * i + 1], zero_n, p, k3, False, dummy, dummy)
        for j in range(nx):
            xs[j] = x[j] + dt * k3[j]
        model_eval(model_id, xs, ref_half[2 * i + 2], zero_n, p, k4, False, dummy, dummy)
        for j in range(nx):
            x[j] += dt / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
        x_out[i + 1, :] = x


@nb.njit(cache=True, parallel=True)
def rk4_nominal_batch_kernel(model_id, x0, ref_half, dt, p, x_out):
    """Batched rk4_nominal_kernel over a leading plan axis (parallel over plans)."""
    for b in nb.prange(x0.shape[0]):
        rk4_nominal_kernel(model_id, x0[b], ref_half[b], dt, p[b], x_out[b])


def simulate_nominal(model: VehicleModel, params: np.ndarray, desired: DesiredTrajectory,
                     grid: TimeGrid, x0: np.ndarray | None = None) -> NominalResult:
    """Noise-free closed-loop trajectory on `grid`; x0 defaults to the model's nominal initial state."""
    t_half = np.arange(2 * grid.n_fine + 1) * (0.5 * grid.dt)
    ref_half = desired.sample(t_half)
    if x0 is None:
        x0 = model.initial_state(ref_half[0], params)
    x_fine = np.empty((grid.n_fine + 1, model.n_state))
    rk4_nominal_kernel(model.model_id, np.asarray(x0, float), ref_half, grid.dt, params, x_fine)
    return NominalResult(grid=grid, t_fine=t_half[::2], x_fine=x_fine, ref_fine=ref_half[::2])


def simulate_nominal_batch(model: VehicleModel, params: np.ndarray, refs_half: np.ndarray,
                           grid: TimeGrid, x0: np.ndarray) -> np.ndarray:
    """Batched nominal: params (B, n_param), refs_half (B, 2M+1, 9), x0 (B, n_state) -> x_fine (B, M+1, n_state)."""
    B = refs_half.shape[0]
    x_fine = np.empty((B, grid.n_fine + 1, model.n_state))
    rk4_nominal_batch_kernel(model.model_id, np.ascontiguousarray(x0, float), np.ascontiguousarray(refs_half),
                             grid.dt, np.ascontiguousarray(params), x_fine)
    return x_fine
