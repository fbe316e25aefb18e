"""Stage `lc`: linear covariance propagation along the nominal trajectory (paper section 3.1).

Solves the Lyapunov differential equation P' = A P + P A^T + B_n B_n^T, A = df/dX and
B_n = df/dn at the nominal (noise-free) trajectory, with classical RK4 at the output step lc_dt.
The RK4 stage times t, t + h/2, t + h lie on the nominal's fine grid, so A and B_n are evaluated
exactly there, as the recursion reaches them (two Jacobians per step, the end one reused). A
single plan runs serially (parallel regions stall for a scheduler slice on a loaded machine);
batches run in parallel over plans. A P is formed with the
zero pattern of A skipped (A is sparse for both models) and A P + P A^T = M + M^T keeps P exactly
symmetric. Units: P in the state's units squared (m^2 for the position block).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from .models import JAC_WORK_SHAPE, VehicleModel, model_jac
from .nominal import NominalResult


@dataclass(frozen=True)
class LCResult:
    """Covariance history: t (K+1,) [s], P (K+1, n, n) state covariance on the output grid."""

    t: np.ndarray
    P: np.ndarray
    position_index: tuple[int, int, int]

    @property
    def position_cov(self) -> np.ndarray:
        """(K+1, 3, 3) position covariance [m^2]."""
        i = np.asarray(self.position_index)
        return self.P[:, i[:, None], i[None, :]]


@nb.njit(cache=True, inline="always")
def _lyap_rhs(A, Q, P, out, nz_cols, nz_count):
    """out = A P + P A^T + Q using the nonzero columns of each row of A."""
    n = P.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.0
        for q in range(nz_count[i]):
            k = nz_cols[i, q]
            a = A[i, k]
            for j in range(n):
                out[i, j] += a * P[k, j]
    for i in range(n):
        for j in range(i, n):
            s = out[i, j] + out[j, i] + Q[i, j]
            out[i, j] = s
            out[j, i] = s


@nb.njit(cache=True, inline="always")
def _linearize_at(model_id, x, ref, p, A, Q, nz_cols, nz_count, xdot, zero_n, Bn, work):
    """A = df/dX, Q = B_n B_n^T and the nonzero columns of each row of A, into caller buffers."""
    n = A.shape[0]
    model_jac(model_id, x, ref, zero_n, p, xdot, A, Bn, work)
    for r in range(n):
        c = 0
        for k in range(n):
            if A[r, k] != 0.0:
                nz_cols[r, c] = k
                c += 1
        nz_count[r] = c
        for j in range(r, n):
            acc = 0.0
            for q in range(Bn.shape[1]):
                acc += Bn[r, q] * Bn[j, q]
            Q[r, j] = acc
            Q[j, r] = acc


@nb.njit(cache=True)
def lc_plan_kernel(model_id, x_half, ref_half, p, P0, h, pos_idx, P_out, full):
    """RK4 of P' = A P + P A^T + Q for one plan, with A, Q linearized at the half-step samples
    (2K+1) as the recursion reaches them (t, t + h/2, t + h; the end one is the next start), into
    preallocated buffers: allocation-free inside the loop, nothing grows with the flight length."""
    n = P0.shape[0]
    K = (x_half.shape[0] - 1) // 2
    k1 = np.empty((n, n))
    k2 = np.empty((n, n))
    k3 = np.empty((n, n))
    k4 = np.empty((n, n))
    Ps = np.empty((n, n))
    P = P0.copy()
    xdot = np.empty(n)
    zero_n = np.zeros(3)
    Bn = np.empty((n, 3))
    work = np.empty(JAC_WORK_SHAPE)
    A0 = np.empty((n, n))
    A1 = np.empty((n, n))
    A2 = np.empty((n, n))
    Q0 = np.empty((n, n))
    Q1 = np.empty((n, n))
    Q2 = np.empty((n, n))
    c0 = np.empty((n, n), dtype=np.int32)
    c1 = np.empty((n, n), dtype=np.int32)
    c2 = np.empty((n, n), dtype=np.int32)
    n0 = np.empty(n, dtype=np.int32)
    n1 = np.empty(n, dtype=np.int32)
    n2 = np.empty(n, dtype=np.int32)
    _linearize_at(model_id, x_half[0], ref_half[0], p, A0, Q0, c0, n0, xdot, zero_n, Bn, work)
    for k in range(K + 1):
        if full:
            P_out[k, :, :] = P
        else:
            for a in range(3):
                for b in range(3):
                    P_out[k, a, b] = P[pos_idx[a], pos_idx[b]]
        if k == K:
            break
        i0 = 2 * k
        _linearize_at(model_id, x_half[i0 + 1], ref_half[i0 + 1], p, A1, Q1, c1, n1, xdot, zero_n, Bn, work)
        _linearize_at(model_id, x_half[i0 + 2], ref_half[i0 + 2], p, A2, Q2, c2, n2, xdot, zero_n, Bn, work)
        _lyap_rhs(A0, Q0, P, k1, c0, n0)
        for a in range(n):
            for b in range(n):
                Ps[a, b] = P[a, b] + 0.5 * h * k1[a, b]
        _lyap_rhs(A1, Q1, Ps, k2, c1, n1)
        for a in range(n):
            for b in range(n):
                Ps[a, b] = P[a, b] + 0.5 * h * k2[a, b]
        _lyap_rhs(A1, Q1, Ps, k3, c1, n1)
        for a in range(n):
            for b in range(n):
                Ps[a, b] = P[a, b] + h * k3[a, b]
        _lyap_rhs(A2, Q2, Ps, k4, c2, n2)
        for a in range(n):
            for b in range(n):
                P[a, b] += h / 6.0 * (k1[a, b] + 2.0 * k2[a, b] + 2.0 * k3[a, b] + k4[a, b])
        A0, A2 = A2, A0
        Q0, Q2 = Q2, Q0
        c0, c2 = c2, c0
        n0, n2 = n2, n0


@nb.njit(cache=True, parallel=True)
def lc_batch_kernel(model_id, x_half, ref_half, p, P0, h, pos_idx, P_out, full):
    for b in nb.prange(x_half.shape[0]):
        lc_plan_kernel(model_id, x_half[b], ref_half[b], p[b], P0[b], h, pos_idx, P_out[b], full)


def propagate_covariance(model: VehicleModel, params: np.ndarray, nominal: NominalResult,
                         P0: np.ndarray) -> LCResult:
    """LC along one nominal trajectory; P0 (n, n) initial covariance [state units^2]."""
    g = nominal.grid
    n = model.n_state
    half = g.lc_substeps // 2
    x_half = np.ascontiguousarray(nominal.x_fine[::half])
    ref_half = np.ascontiguousarray(nominal.ref_fine[::half])
    P = np.empty((g.n_out + 1, n, n))
    lc_plan_kernel(model.model_id, x_half, ref_half, params, np.asarray(P0, float), g.lc_dt,
                   np.asarray(model.position_index, np.int64), P, True)
    return LCResult(t=nominal.t, P=P, position_index=model.position_index)


def propagate_covariance_batch(model: VehicleModel, params: np.ndarray, x_half: np.ndarray,
                               ref_half: np.ndarray, P0: np.ndarray, lc_dt: float,
                               position_only: bool = True) -> np.ndarray:
    """LC for many plans at once (parallel over plans), from `simulate_nominal_batch` output.

    params (B, n_param), x_half (B, 2K+1, n) and ref_half (B, 2K+1, 9) at the LC half steps,
    P0 (B, n, n) -> P (B, K+1, 3, 3) position covariances [m^2] if position_only else (B, K+1, n, n).
    """
    B, m, n = x_half.shape
    K = (m - 1) // 2
    shape = (B, K + 1, 3, 3) if position_only else (B, K + 1, n, n)
    P = np.empty(shape)
    lc_batch_kernel(model.model_id, np.ascontiguousarray(x_half), np.ascontiguousarray(ref_half),
                    np.ascontiguousarray(params, float), np.ascontiguousarray(P0, float), lc_dt,
                    np.asarray(model.position_index, np.int64), P, not position_only)
    return P


def stacked_reference_rhs(model: VehicleModel, params: np.ndarray, desired):
    """d/dt [X; vec P] of the nominal and the Lyapunov equation together, with the desired
    trajectory evaluated exactly at any t: the plain formulation an off-the-shelf ODE solver
    integrates. Used as the independent reference in the tests and as the naive baseline in the
    benchmark; not for production (one Python call per solver stage)."""
    n = model.n_state
    zero = np.zeros(model.n_noise)

    def rhs(t, y):
        x = y[:n]
        P = y[n:].reshape(n, n)
        ref = desired.sample(np.array([t]))[0]
        A, B = model.jacobians(x, ref, params)
        return np.concatenate([model.f(x, ref, zero, params), (A @ P + P @ A.T + B @ B.T).ravel()])

    return rhs
