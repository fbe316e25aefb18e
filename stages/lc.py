"""Stage `lc`: linear covariance propagation along the nominal trajectory (paper section 3.1).

Propagates the covariance of the Lyapunov differential equation P' = A P + P A^T + B_n B_n^T,
A = df/dX and B_n = df/dn at the nominal (noise-free) trajectory, in its discrete form
P+ = Phi P Phi^T + Q_d per output step lc_dt (`_lc_step`): a congruence plus a Gram matrix, so P
stays symmetric positive semidefinite by construction (RK4 on the differential equation does
not). A and B_n are evaluated exactly at t, t + h/2, t + h on the nominal's fine grid, as the
recursion reaches them (two Jacobians per step, the end one reused). A single plan runs serially
(parallel regions stall for a scheduler slice on a loaded machine); batches run in parallel over
plans. The products skip the zero pattern of A and of Phi (sparse for both models) and run
along contiguous rows (vectorized without reassociating any sum, so the result is independent of
the SIMD width). Units: P in the state's units squared (m^2 for the position block).
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numba as nb
import numpy as np

from .models import VehicleModel, model_eval
from .scratch import pad as _pad, unmanaged
from .nominal import NominalResult

# Cholesky factor L (lower) of the Gram matrix W = [[4, 2, -1], [2, 16, 2], [-1, 2, 4]] / 30 of the
# quadratic Lagrange basis on nodes 0, 1/2, 1 (W_ab = int_0^1 l_a l_b du): W = L L^T, L[a, k] = _W_Lak
_W_L00 = math.sqrt(4.0 / 30.0)
_W_L10 = (2.0 / 30.0) / _W_L00
_W_L20 = (-1.0 / 30.0) / _W_L00
_W_L11 = math.sqrt(16.0 / 30.0 - _W_L10 ** 2)
_W_L21 = (2.0 / 30.0 - _W_L20 * _W_L10) / _W_L11
_W_L22 = math.sqrt(4.0 / 30.0 - _W_L20 ** 2 - _W_L21 ** 2)
SPLIT_RATE = 0.5  # h * rate above which the step's transition is two RK4 half steps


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
def _linearize_at(model_id, x, ref, p, A, Bn, nz_cols, nz_count, xdot, zero_n, work, nt):
    """A = df/dX, B_n = df/dn and the nonzero columns of each row of A, into caller buffers.

    Returns a rate indicator [1/s]: max_i (|a_ii| + sum_j sqrt|a_ij a_ji|), a Gershgorin-type
    bound on the fast modes that does not depend on the states' units (diagonal scaling)."""
    n = len(nt)
    model_eval(model_id, x, ref, zero_n, p, xdot, True, A, Bn, work)
    rate = 0.0
    for r in range(n):
        c = 0
        row = 0.0
        for k in range(n):
            a = A[r, k]
            if a != 0.0:
                nz_cols[r, c] = k
                c += 1
                if k == r:
                    row += abs(a)
                else:
                    b = A[k, r]
                    if b != 0.0:
                        row += math.sqrt(abs(a * b))
        nz_count[r] = c
        rate = max(rate, row)
    return rate


@nb.njit(cache=True)
def _sp_mul(A, nz_cols, nz_count, X, out, rt, ct):
    """out = A X (X (n, m)) using the nonzero columns of each row of A; out must not alias X.

    Row-axpy order (out[i, :] += A[i, k] X[k, :] over the nonzero k in order): the innermost loop
    runs along contiguous rows, so LLVM vectorizes it without reassociating any sum (each
    out[i, j] still accumulates its terms in the order of k). rt, ct: size tags of out's rows and
    columns (see `lc_plan_kernel`)."""
    m = len(ct)
    for i in range(len(rt)):
        c = nz_count[i]
        for j in range(m):
            out[i, j] = 0.0
        for q in range(c):
            k = nz_cols[i, q]
            a = A[i, k]
            for j in range(m):
                out[i, j] += a * X[k, j]


@nb.njit(cache=True)
def _mul_sparse_right(A, B, out, nt, mt):
    """out = A B with B (n, m) mostly zero (B_n: the noise enters a few states): the zero entries
    of B are skipped; out must not alias A or B. nt, mt: size tags of n and m."""
    n = len(nt)
    m = len(mt)
    for i in range(n):
        for j in range(m):
            out[i, j] = 0.0
    for j in range(m):
        for k in range(n):
            b = B[k, j]
            if b != 0.0:
                for i in range(n):
                    out[i, j] += A[i, k] * b


@nb.njit(cache=True)
def _nz_pattern(A, cols, count, nt):
    """cols[r, :count[r]] = the nonzero columns of row r of A (n, n), n = len(nt)."""
    for r in range(len(nt)):
        c = 0
        for k in range(len(nt)):
            if A[r, k] != 0.0:
                cols[r, c] = k
                c += 1
        count[r] = c


@nb.njit(cache=True)
def _rk4_transition(Aa, ca, na, Am, cm, nm, Ab, cb, nbb, dt, Phi, K, T, nt):
    """Phi = classical RK4 of X' = A X, X(0) = I, over dt with A = Aa, Am, Ab at the start, the
    middle and the end: I + dt/6 (K1 + 2 K2 + 2 K3 + K4), K1 = Aa, K2 = Am (I + dt/2 K1),
    K3 = Am (I + dt/2 K2), K4 = Ab (I + dt K3)."""
    n = len(nt)
    _sp_mul(Am, cm, nm, Aa, T, nt, nt)
    for i in range(n):
        for j in range(n):
            K[i, j] = Am[i, j] + 0.5 * dt * T[i, j]
            Phi[i, j] = Aa[i, j] + 2.0 * K[i, j]
    _sp_mul(Am, cm, nm, K, T, nt, nt)
    for i in range(n):
        for j in range(n):
            K[i, j] = Am[i, j] + 0.5 * dt * T[i, j]
            Phi[i, j] += 2.0 * K[i, j]
    _sp_mul(Ab, cb, nbb, K, T, nt, nt)
    for i in range(n):
        for j in range(n):
            Phi[i, j] = (1.0 if i == j else 0.0) + dt / 6.0 * (Phi[i, j] + Ab[i, j] + dt * T[i, j])


@nb.njit(cache=True)
def _interp(A0, A1, A2, l0, l1, l2, out, nt):
    """out = l0 A0 + l1 A1 + l2 A2 (Lagrange interpolation weights)."""
    for i in range(len(nt)):
        for j in range(len(nt)):
            out[i, j] = l0 * A0[i, j] + l1 * A1[i, j] + l2 * A2[i, j]


@nb.njit(cache=True, inline="always")
def _lc_step(A0, c0, n0, B0, A1, c1, n1, B1, A2, c2, n2, B2, P, h, split, sq_scratch, cq, nq, nm_scratch, FT,
             nt, mt):
    """P <- Phi P Phi^T + Q_d over one step h (in place); see the module docstring.

    sq_scratch = (Phi, Phi1, Phi2, K, T, M, Aq, Q) (n, n) and nm_scratch = (G0, G1, Z, L1) (n, m):
    grouped so the call stays under CPython's 30-argument limit of a plain call (above it the
    call compiles as f(*args), which numba's inliner refuses). Inlined into the kernel with the
    per-sample helpers: a compiled call passes every array as its struct fields (~250 scalars
    here), measured 12 % of the quadrotor LC; inlining these three adds no compile time.

    Phi: classical RK4 of X' = A X over the step with A at t, t + h/2, t + h (A0, A1, A2); if
    `split` (fast modes, h * rate > SPLIT_RATE), the product of two RK4 half steps with A at t,
    t + h/4, t + h/2 and t + h/2, t + 3h/4, t + h, A at the quarter points being the quadratic
    interpolant of A0, A1, A2 (RK4's error in a mode e^{lambda h} is (lambda h)^5/120: 6e-4 at
    lambda h = 0.6, which would bias the variance balance of a fast, noise-driven state by 1e-3). Q_d = int Phi(t+h, s) B B^T Phi(t+h, s)^T ds with G(s) =
    Phi(t+h, s) B(s) replaced by its quadratic interpolant through G(t) = Phi B0,
    G(t+h/2) = Phi(t+h, t+h/2) B1, G(t+h) = B2: Q_d = h sum_ab W_ab G_a G_b^T, W the (positive
    definite) Gram matrix of the quadratic Lagrange basis, evaluated as h F F^T with F = G (L x I),
    W = L L^T. Phi P Phi^T is a congruence and Q_d a Gram matrix, so P stays symmetric positive
    semidefinite up to rounding.
    """
    Phi, Phi1, Phi2, K, T, M, Aq, Q = sq_scratch
    G0, G1, Z, L1 = nm_scratch
    n = len(nt)
    m = len(mt)
    if split:
        _interp(A0, A1, A2, 0.375, 0.75, -0.125, Aq, nt)  # A(t + h/4)
        _nz_pattern(Aq, cq, nq, nt)
        _rk4_transition(A0, c0, n0, Aq, cq, nq, A1, c1, n1, 0.5 * h, Phi1, K, T, nt)
        _interp(A0, A1, A2, -0.125, 0.75, 0.375, Aq, nt)  # A(t + 3h/4)
        _nz_pattern(Aq, cq, nq, nt)
        _rk4_transition(A1, c1, n1, Aq, cq, nq, A2, c2, n2, 0.5 * h, Phi2, K, T, nt)
        _nz_pattern(Phi2, cq, nq, nt)
        _sp_mul(Phi2, cq, nq, Phi1, Phi, nt, nt)
        _mul_sparse_right(Phi2, B1, G1, nt, mt)
    else:
        _rk4_transition(A0, c0, n0, A1, c1, n1, A2, c2, n2, h, Phi, K, T, nt)
        # G1 = Phi(t+h, t+h/2) B1: RK4 of Y' = A Y with step h/2 (A(t + 3h/4) interpolated)
        _interp(A0, A1, A2, -0.125, 0.75, 0.375, Aq, nt)
        _nz_pattern(Aq, cq, nq, nt)
        _sp_mul(A1, c1, n1, B1, L1, nt, mt)
        for i in range(n):
            for r in range(m):
                G1[i, r] = B1[i, r] + h / 12.0 * L1[i, r]
                Z[i, r] = B1[i, r] + 0.25 * h * L1[i, r]
        _sp_mul(Aq, cq, nq, Z, L1, nt, mt)
        for i in range(n):
            for r in range(m):
                G1[i, r] += h / 6.0 * L1[i, r]
                Z[i, r] = B1[i, r] + 0.25 * h * L1[i, r]
        _sp_mul(Aq, cq, nq, Z, L1, nt, mt)
        for i in range(n):
            for r in range(m):
                G1[i, r] += h / 6.0 * L1[i, r]
                Z[i, r] = B1[i, r] + 0.5 * h * L1[i, r]
        _sp_mul(A2, c2, n2, Z, L1, nt, mt)
        for i in range(n):
            for r in range(m):
                G1[i, r] += h / 12.0 * L1[i, r]
    _mul_sparse_right(Phi, B0, G0, nt, mt)
    # Q_d = h F F^T with F = [G0 G1 B2] (L x I), W = L L^T (Cholesky): a Gram matrix, accumulated
    # as the outer products of F's columns over their nonzero entries (the noise drives a few
    # states: the quadrotor's F has 3 nonzeros per column). FT[c, :] is column c of F.
    for i in range(n):
        for r in range(m):
            g0 = G0[i, r]
            g1 = G1[i, r]
            g2 = B2[i, r]
            FT[r, i] = _W_L00 * g0 + _W_L10 * g1 + _W_L20 * g2
            FT[m + r, i] = _W_L11 * g1 + _W_L21 * g2
            FT[2 * m + r, i] = _W_L22 * g2
        for j in range(i, n):
            Q[i, j] = 0.0
    for c in range(3 * m):
        for a in range(n):
            fa = FT[c, a]
            if fa != 0.0:
                for b in range(a, n):
                    fb = FT[c, b]
                    if fb != 0.0:
                        Q[a, b] += fa * fb
    # M = Phi P; then P = M Phi^T (upper triangle, mirrored) + Q_d, both over the nonzero columns
    # of Phi's rows (decoupled channels and the gust filters leave Phi sparse: 33 of 81 entries for
    # the quadrotor, 135 of 196 for the fixed-wing). Skipping exact zeros changes no sum.
    _nz_pattern(Phi, cq, nq, nt)
    _sp_mul(Phi, cq, nq, P, M, nt, nt)
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for q in range(nq[j]):
                k = cq[j, q]
                acc += M[i, k] * Phi[j, k]
            v = acc + h * Q[i, j]
            P[i, j] = v
            P[j, i] = v


@nb.njit(cache=True, inline="always")
def _sample(x_half, ref_half, i, xs, rs):
    """xs, rs = x_half[i], ref_half[i] by element (no view, so no reference count)."""
    for j in range(xs.shape[0]):
        xs[j] = x_half[i, j]
    for j in range(rs.shape[0]):
        rs[j] = ref_half[i, j]


@nb.njit(cache=True)
def lc_plan_kernel(model_id, x_half, ref_half, p, P0, h, pos_idx, nt, mt, work_rows, work_cols, P_out, full):
    """P+ = Phi P Phi^T + Q_d per output step h for one plan (`_lc_step`), with A, B_n linearized
    at the half-step samples (2K+1) as the recursion reaches them (t, t + h/2, t + h; the end one
    is the next start), into preallocated buffers: allocation-free inside the loop, nothing grows
    with the flight length. The Jacobian scratch shape comes from the model.

    nt, mt: size tags, tuples of n_state and n_noise zeros (`size_tags`). Their lengths are part
    of the numba type, so every helper is compiled for its model's sizes: loops of constant trip
    count that LLVM unrolls and vectorizes without runtime checks (measured in one process: the
    quadrotor LC x1.55, bit-identical). One kernel per model and cache entry, as the model tag
    already implies."""
    n = len(nt)
    m = len(mt)
    if P0.shape[0] != n or P0.shape[1] != n or x_half.shape[1] != n:
        raise ValueError("lc_plan_kernel: P0 and the states must have the model's n_state")
    K = (x_half.shape[0] - 1) // 2
    nr = ref_half.shape[1]
    np_ = p.shape[0]
    # Every array the per-step helpers take is a view of one float block and one int32 block
    # without a meminfo (`stages/scratch.py`): a compiled call increments and decrements the
    # reference count of each managed array it is passed (two atomic operations each), and the
    # helpers take ~100 arrays per step -- measured a third of the quadrotor LC's time. `fblock`
    # and `iblock` stay alive for the whole kernel. The parameters, P and the nominal samples are
    # copied into it for the same reason.
    nn = _pad(n * n)
    nm = _pad(n * m)
    fblock = np.empty(12 * nn + 7 * nm + _pad(3 * m * n) + _pad(work_rows * work_cols)
                      + 3 * _pad(n) + 2 * _pad(nr) + _pad(m) + _pad(np_))
    iblock = np.empty(4 * nn + 4 * _pad(n), dtype=np.int32)
    fo = 0
    P = unmanaged(fblock, fo, (n, n))
    A0 = unmanaged(fblock, fo + nn, (n, n))
    A1 = unmanaged(fblock, fo + 2 * nn, (n, n))
    A2 = unmanaged(fblock, fo + 3 * nn, (n, n))
    Phi = unmanaged(fblock, fo + 4 * nn, (n, n))
    Phi1 = unmanaged(fblock, fo + 5 * nn, (n, n))
    Phi2 = unmanaged(fblock, fo + 6 * nn, (n, n))
    Kb = unmanaged(fblock, fo + 7 * nn, (n, n))
    T = unmanaged(fblock, fo + 8 * nn, (n, n))
    M = unmanaged(fblock, fo + 9 * nn, (n, n))
    Aq = unmanaged(fblock, fo + 10 * nn, (n, n))
    Q = unmanaged(fblock, fo + 11 * nn, (n, n))
    fo += 12 * nn
    B0 = unmanaged(fblock, fo, (n, m))
    B1 = unmanaged(fblock, fo + nm, (n, m))
    B2 = unmanaged(fblock, fo + 2 * nm, (n, m))
    G0 = unmanaged(fblock, fo + 3 * nm, (n, m))
    G1 = unmanaged(fblock, fo + 4 * nm, (n, m))
    Z = unmanaged(fblock, fo + 5 * nm, (n, m))
    L1 = unmanaged(fblock, fo + 6 * nm, (n, m))
    fo += 7 * nm
    sq_scratch = (Phi, Phi1, Phi2, Kb, T, M, Aq, Q)
    nm_scratch = (G0, G1, Z, L1)
    FT = unmanaged(fblock, fo, (3 * m, n))
    fo += _pad(3 * m * n)
    work = unmanaged(fblock, fo, (work_rows, work_cols))
    fo += _pad(work_rows * work_cols)
    xdot = unmanaged(fblock, fo, (n,))
    xs1 = unmanaged(fblock, fo + _pad(n), (n,))
    xs2 = unmanaged(fblock, fo + 2 * _pad(n), (n,))
    fo += 3 * _pad(n)
    rs1 = unmanaged(fblock, fo, (nr,))
    rs2 = unmanaged(fblock, fo + _pad(nr), (nr,))
    fo += 2 * _pad(nr)
    zero_n = unmanaged(fblock, fo, (m,))
    fo += _pad(m)
    pu = unmanaged(fblock, fo, (np_,))
    for i in range(m):
        zero_n[i] = 0.0
    for i in range(np_):
        pu[i] = p[i]
    for i in range(n):
        for j in range(n):
            P[i, j] = P0[i, j]
    c0 = unmanaged(iblock, 0, (n, n))
    c1 = unmanaged(iblock, nn, (n, n))
    c2 = unmanaged(iblock, 2 * nn, (n, n))
    cq = unmanaged(iblock, 3 * nn, (n, n))
    n0 = unmanaged(iblock, 4 * nn, (n,))
    n1 = unmanaged(iblock, 4 * nn + _pad(n), (n,))
    n2 = unmanaged(iblock, 4 * nn + 2 * _pad(n), (n,))
    nq = unmanaged(iblock, 4 * nn + 3 * _pad(n), (n,))
    _sample(x_half, ref_half, 0, xs2, rs2)
    r0 = _linearize_at(model_id, xs2, rs2, pu, A0, B0, c0, n0, xdot, zero_n, work, nt)
    for k in range(K + 1):
        if full:
            for a in range(n):
                for b in range(n):
                    P_out[k, a, b] = P[a, b]
        else:
            for a in range(3):
                for b in range(3):
                    P_out[k, a, b] = P[pos_idx[a], pos_idx[b]]
        if k == K:
            break
        i0 = 2 * k
        _sample(x_half, ref_half, i0 + 1, xs1, rs1)
        _sample(x_half, ref_half, i0 + 2, xs2, rs2)
        r1 = _linearize_at(model_id, xs1, rs1, pu, A1, B1, c1, n1, xdot, zero_n, work, nt)
        r2 = _linearize_at(model_id, xs2, rs2, pu, A2, B2, c2, n2, xdot, zero_n, work, nt)
        split = h * max(r0, r1, r2) > SPLIT_RATE
        _lc_step(A0, c0, n0, B0, A1, c1, n1, B1, A2, c2, n2, B2, P, h, split, sq_scratch, cq, nq, nm_scratch,
                 FT, nt, mt)
        r0 = r2
        A0, A2 = A2, A0
        B0, B2 = B2, B0
        c0, c2 = c2, c0
        n0, n2 = n2, n0


@nb.njit(cache=True, parallel=True)
def lc_batch_kernel(model_id, x_half, ref_half, p, P0, h, pos_idx, nt, mt, work_rows, work_cols, P_out, full,
                    n_keep):
    """lc_plan_kernel per plan (parallel over plans), plan b over its first n_keep[b] half-step rows
    (K_b = (n_keep[b] - 1) / 2 LC steps: its own flight, bit-identical to a padded run's prefix)."""
    for b in nb.prange(x_half.shape[0]):
        m = n_keep[b]
        lc_plan_kernel(model_id, x_half[b, :m], ref_half[b, :m], p[b], P0[b], h, pos_idx, nt, mt, work_rows,
                       work_cols, P_out[b, :(m - 1) // 2 + 1], full)


def size_tags(model: VehicleModel) -> tuple[tuple, tuple]:
    """(n_state zeros, n_noise zeros): the LC kernels' size tags (their lengths are compile-time)."""
    return (0,) * model.n_state, (0,) * model.n_noise


def propagate_covariance(model: VehicleModel, params: np.ndarray, nominal: NominalResult,
                         P0: np.ndarray) -> LCResult:
    """LC along one nominal trajectory; P0 (n, n) initial covariance [state units^2]."""
    g = nominal.grid
    n = model.n_state
    half = g.lc_substeps // 2
    x_half = np.ascontiguousarray(nominal.x_fine[::half])
    ref_half = np.ascontiguousarray(nominal.ref_fine[::half])
    P = np.empty((g.n_out + 1, n, n))
    lc_plan_kernel(model.tag, x_half, ref_half, np.ascontiguousarray(params, float),
                   np.ascontiguousarray(P0, float), g.lc_dt, np.asarray(model.position_index, np.int64),
                   *size_tags(model), *model.jac_work_shape, P, True)
    return LCResult(t=nominal.t, P=P, position_index=model.position_index)


def propagate_covariance_batch(model: VehicleModel, params: np.ndarray, x_half: np.ndarray,
                               ref_half: np.ndarray, P0: np.ndarray, lc_dt: float,
                               position_only: bool = True, n_out: np.ndarray | None = None) -> np.ndarray:
    """LC for many plans at once (parallel over plans), from `simulate_nominal_batch` output.

    params (B, n_param), x_half (B, 2K+1, n) and ref_half (B, 2K+1, n_ref) at the LC half steps,
    P0 (B, n, n) -> P (B, K+1, 3, 3) position covariances [m^2] if position_only else (B, K+1, n, n).
    n_out (B,) ints <= K: plan b runs its own n_out[b] steps (rows 0..n_out[b] of P filled, the
    same as a full-length run's; the rest NaN), as simulate_nominal_batch's n_out.
    """
    from .nominal import half_step_rows, nan_tails

    B, m, n = x_half.shape
    K = (m - 1) // 2
    n_keep = half_step_rows(n_out, B, K)
    shape = (B, K + 1, 3, 3) if position_only else (B, K + 1, n, n)
    P = np.empty(shape)
    lc_batch_kernel(model.tag, np.ascontiguousarray(x_half), np.ascontiguousarray(ref_half),
                    np.ascontiguousarray(params, float), np.ascontiguousarray(P0, float), lc_dt,
                    np.asarray(model.position_index, np.int64), *size_tags(model), *model.jac_work_shape, P,
                    not position_only, n_keep)
    if n_out is not None:
        nan_tails((n_keep - 1) // 2 + 1, P)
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
