"""Stage `lc`: linear covariance propagation along the nominal trajectory (paper section 3.1).

Solves the Lyapunov differential equation P' = A P + P A^T + B_n B_n^T, A = df/dX and
B_n = df/dn at the nominal (noise-free) trajectory, with classical RK4 at the output step lc_dt.
The RK4 stage times t, t + h/2, t + h lie on the nominal's fine grid, so A and B_n are evaluated
exactly there (two Jacobian evaluations per step, the end one reused). A P is formed with the
zero pattern of A skipped (A is sparse for both models) and A P + P A^T = M + M^T keeps P exactly
symmetric. Units: P in the state's units squared (m^2 for the position block).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from .models import VehicleModel, model_eval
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
def _linearize(model_id, x, ref, p, A, Bn, Q, nz_cols, nz_count, xdot, zero_n):
    model_eval(model_id, x, ref, zero_n, p, xdot, True, A, Bn)
    n = A.shape[0]
    for i in range(n):
        c = 0
        for k in range(n):
            if A[i, k] != 0.0:
                nz_cols[i, c] = k
                c += 1
        nz_count[i] = c
        for j in range(n):
            acc = 0.0
            for r in range(Bn.shape[1]):
                acc += Bn[i, r] * Bn[j, r]
            Q[i, j] = acc


@nb.njit(cache=True)
def lc_rk4_kernel(model_id, x_fine, ref_fine, p, P0, substeps, h, pos_idx, P_out, full):
    """RK4 of the Lyapunov ODE; writes P_out (K+1, n, n) if full else (K+1, 3, 3) position block."""
    n = P0.shape[0]
    nw = 3
    K = (x_fine.shape[0] - 1) // substeps
    half = substeps // 2
    xdot = np.empty(n)
    zero_n = np.zeros(nw)
    A0 = np.empty((n, n))
    A1 = np.empty((n, n))
    A2 = np.empty((n, n))
    Bn = np.empty((n, nw))
    Q0 = np.empty((n, n))
    Q1 = np.empty((n, n))
    Q2 = np.empty((n, n))
    c0 = np.empty((n, n), dtype=np.int64)
    c1 = np.empty((n, n), dtype=np.int64)
    c2 = np.empty((n, n), dtype=np.int64)
    n0 = np.empty(n, dtype=np.int64)
    n1 = np.empty(n, dtype=np.int64)
    n2 = np.empty(n, dtype=np.int64)
    k1 = np.empty((n, n))
    k2 = np.empty((n, n))
    k3 = np.empty((n, n))
    k4 = np.empty((n, n))
    Ps = np.empty((n, n))
    P = P0.copy()
    _linearize(model_id, x_fine[0], ref_fine[0], p, A0, Bn, Q0, c0, n0, xdot, zero_n)
    for k in range(K + 1):
        if full:
            P_out[k, :, :] = P
        else:
            for a in range(3):
                for b in range(3):
                    P_out[k, a, b] = P[pos_idx[a], pos_idx[b]]
        if k == K:
            break
        i0 = k * substeps
        _linearize(model_id, x_fine[i0 + half], ref_fine[i0 + half], p, A1, Bn, Q1, c1, n1, xdot, zero_n)
        _linearize(model_id, x_fine[i0 + substeps], ref_fine[i0 + substeps], p, A2, Bn, Q2, c2, n2, xdot, zero_n)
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
        # the end-of-step linearization is the next step's start
        A0, A2 = A2, A0
        Q0, Q2 = Q2, Q0
        c0, c2 = c2, c0
        n0, n2 = n2, n0


@nb.njit(cache=True, parallel=True)
def lc_rk4_batch_kernel(model_id, x_fine, ref_fine, p, P0, substeps, h, pos_idx, P_out, full):
    for b in nb.prange(x_fine.shape[0]):
        lc_rk4_kernel(model_id, x_fine[b], ref_fine[b], p[b], P0[b], substeps, h, pos_idx, P_out[b], full)


def propagate_covariance(model: VehicleModel, params: np.ndarray, nominal: NominalResult,
                         P0: np.ndarray) -> LCResult:
    """LC along one nominal trajectory; P0 (n, n) initial covariance."""
    g = nominal.grid
    n = model.n_state
    P = np.empty((g.n_out + 1, n, n))
    lc_rk4_kernel(model.model_id, nominal.x_fine, nominal.ref_fine, params, np.asarray(P0, float),
                  g.lc_substeps, g.lc_dt, np.asarray(model.position_index, np.int64), P, True)
    return LCResult(t=nominal.t, P=P, position_index=model.position_index)


def propagate_covariance_batch(model: VehicleModel, params: np.ndarray, x_fine: np.ndarray,
                               ref_fine: np.ndarray, P0: np.ndarray, lc_substeps: int, dt: float,
                               position_only: bool = True) -> np.ndarray:
    """LC for many plans at once (parallel over plans).

    params (B, n_param), x_fine (B, M+1, n), ref_fine (B, M+1, 9), P0 (B, n, n) ->
    P (B, K+1, 3, 3) position covariances [m^2] if position_only else (B, K+1, n, n).
    """
    B, m1, n = x_fine.shape
    K = (m1 - 1) // lc_substeps
    shape = (B, K + 1, 3, 3) if position_only else (B, K + 1, n, n)
    P = np.empty(shape)
    lc_rk4_batch_kernel(model.model_id, np.ascontiguousarray(x_fine), np.ascontiguousarray(ref_fine),
                        np.ascontiguousarray(params), np.ascontiguousarray(P0), lc_substeps,
                        dt * lc_substeps, np.asarray(model.position_index, np.int64), P, not position_only)
    return P
