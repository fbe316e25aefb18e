"""Compiled part of the sigma-point propagation (`sigma_point.py` has the method, its settings
and the Python API): the moments over the sigma points (`_moments`), the PSD square root
(`psd_sqrt`), and the per-plan and batched kernels. Split from sigma_point.py (656 lines) along
this seam; see that module's docstring for the method, units and the positivity argument.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numba.core import types
from numba.extending import overload

from .models import model_eval, model_tag
from .scratch import pad, unmanaged

# tag of the built-in 1-state test model x' = -a x - b x^3 + c n (the Gaussian-closure oracle)
SCALAR_CUBIC = model_tag(-1)


def _eval_jac(model, x, ref, zero_n, p, xdot, A, B, work):
    """f, df/dX, df/dn of the vehicle model (its tag), or of the built-in scalar test model
    (SCALAR_CUBIC); resolved at compile time (overload below), callable from Python too."""
    _eval_jac_py(model, x, ref, zero_n, p, xdot, A, B, work)


@overload(_eval_jac)
def _eval_jac_overload(model, x, ref, zero_n, p, xdot, A, B, work):
    if isinstance(model, types.UniTuple) and model.count == len(SCALAR_CUBIC):
        def cubic(model, x, ref, zero_n, p, xdot, A, B, work):
            xdot[0] = -p[0] * x[0] - p[1] * x[0] ** 3
            A[0, 0] = -p[0] - 3.0 * p[1] * x[0] * x[0]
            for q in range(B.shape[1]):
                B[0, q] = 0.0
            B[0, 0] = p[2]
        return cubic

    def vehicle(model, x, ref, zero_n, p, xdot, A, B, work):
        model_eval(model, x, ref, zero_n, p, xdot, True, A, B, work)
    return vehicle


@nb.njit(cache=True)
def _eval_jac_py(model, x, ref, zero_n, p, xdot, A, B, work):
    _eval_jac(model, x, ref, zero_n, p, xdot, A, B, work)


@nb.njit(cache=True)
def psd_sqrt(P, tol, S, d, perm):
    """S (n, n) with S S^T = P for a symmetric PSD P: pivoted Cholesky of D^-1/2 P D^-1/2 (D the
    diagonal), stopped at the first pivot <= tol; unused columns are zero. d, perm: scratch (n,).
    Never fails on a singular or slightly indefinite P (round-off negatives are clipped)."""
    n = P.shape[0]
    for i in range(n):
        perm[i] = i
        for j in range(n):
            S[i, j] = 0.0
    # scaled Schur-complement diagonal; S holds L of the scaled matrix in permuted rows first
    for i in range(n):
        d[i] = 1.0 if P[i, i] > 0.0 else 0.0
    for c in range(n):
        best = c
        for i in range(c + 1, n):
            if d[perm[i]] > d[perm[best]]:
                best = i
        if d[perm[best]] <= tol:
            break
        tmp = perm[c]
        perm[c] = perm[best]
        perm[best] = tmp
        pc = perm[c]
        piv = np.sqrt(d[pc])
        sc = np.sqrt(P[pc, pc])
        S[pc, c] = piv
        for r in range(c + 1, n):
            pr = perm[r]
            if P[pr, pr] <= 0.0:
                continue
            acc = P[pr, pc] / (np.sqrt(P[pr, pr]) * sc)
            for q in range(c):
                acc -= S[pr, q] * S[pc, q]
            v = acc / piv
            S[pr, c] = v
            d[pr] -= v * v
    # undo the scaling: rows of S times sqrt(P_ii)
    for i in range(n):
        s = np.sqrt(P[i, i]) if P[i, i] > 0.0 else 0.0
        for j in range(n):
            S[i, j] *= s


@nb.njit(cache=True)
def _moments(model_id, m, P, ref, p, s, w0, wi, nl, b_state, tol, fbar, Abar, Qbar, Pz, S, d, perm, X, xdot,
             A, Bn, zero_n, work, rows, Bs, Bbar):
    """E[f], E[df/dX], E[B_n B_n^T] over the sigma points of N(m, P) on the nonlinear states nl,
    into fbar, Abar, Qbar.

    Points: m, and m +- s Sz_c on the states nl (Sz Sz^T = P[nl, nl]; the other states, which f is
    affine in with constant coefficients, stay at their mean: their spread cannot change E[f] or
    E[df/dX]). Weights w0 on m, wi on the others (w0 < 0 when the spread is capped below sqrt(d)).
    E[B B^T] = E[B] E[B]^T + Cov(B), E[B] by the rule and Cov(B) as the positively weighted sum
    of (B_q - E[B])(B_q - E[B])^T (the centre's weight clipped at 0): PSD for any weights, exact
    for B affine in X (constant for the quadrotor). Bs (2d+1, n, nq), Bbar (n, nq): scratch."""
    n = m.shape[0]
    nq = Bn.shape[1]
    nd = nl.shape[0]
    for a in range(nd):
        for b in range(nd):
            Pz[a, b] = P[nl[a], nl[b]]
    psd_sqrt(Pz, tol, S, d, perm)
    for i in range(n):
        fbar[i] = 0.0
        for j in range(n):
            Abar[i, j] = 0.0
            Qbar[i, j] = 0.0
        for k in range(nq):
            Bbar[i, k] = 0.0
        rows[i] = 0
    # rank of S: trailing zero columns give points on the mean (their weight goes to the centre)
    rank = 0
    for c in range(nd):
        nz = False
        for i in range(nd):
            if S[i, c] != 0.0:
                nz = True
                break
        if nz:
            rank = c + 1
    wc = w0 + 2.0 * wi * (nd - rank)
    n_pts = 2 * rank + 1
    for q in range(n_pts):
        if q == 0:
            w = wc
            if w == 0.0:
                continue
            for i in range(n):
                X[i] = m[i]
        else:
            w = wi
            c = (q - 1) // 2
            sg = s if (q - 1) % 2 == 0 else -s
            for i in range(n):
                X[i] = m[i]
            for a in range(nd):
                X[nl[a]] += sg * S[a, c]
        _eval_jac(model_id, X, ref, zero_n, p, xdot, A, Bn, work)
        for i in range(n):
            fbar[i] += w * xdot[i]
            for j in range(n):
                Abar[i, j] += w * A[i, j]
        if b_state:
            for i in range(n):
                for k in range(nq):
                    b = Bn[i, k]
                    Bs[q, i, k] = b
                    Bbar[i, k] += w * b
                    if b != 0.0:
                        rows[i] = 1
    if not b_state:  # E[B B^T] = B B^T (B the same at every point)
        for i in range(n):
            for j in range(i, n):
                acc = 0.0
                for k in range(nq):
                    acc += Bn[i, k] * Bn[j, k]
                Qbar[i, j] = acc
                Qbar[j, i] = acc
        return
    nr = 0  # rows of B_n the noise reaches at some point (marked 1 in rows above), compacted
    for i in range(n):
        if rows[i] != 0:
            rows[nr] = i
            nr += 1
    for q in range(n_pts):
        w = (wc if wc > 0.0 else 0.0) if q == 0 else wi
        if w == 0.0:
            continue
        for a in range(nr):
            i = rows[a]
            for b in range(a, nr):
                j = rows[b]
                acc = 0.0
                for k in range(nq):
                    acc += (Bs[q, i, k] - Bbar[i, k]) * (Bs[q, j, k] - Bbar[j, k])
                Qbar[i, j] += w * acc
    for a in range(nr):
        i = rows[a]
        for b in range(a, nr):
            j = rows[b]
            acc = 0.0
            for k in range(nq):
                acc += Bbar[i, k] * Bbar[j, k]
            Qbar[i, j] += acc
    for i in range(n):
        for j in range(i + 1, n):
            Qbar[j, i] = Qbar[i, j]


@nb.njit(cache=True, inline="always")
def _matmul(A, B, out):
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.0
        for k in range(n):
            a = A[i, k]
            if a != 0.0:
                for j in range(n):
                    out[i, j] += a * B[k, j]


@nb.njit(cache=True, inline="always")
def _congruence(F, M, tmp, out, scale, accumulate):
    """out (+)= scale F M F^T, exactly symmetric (upper triangle mirrored)."""
    n = F.shape[0]
    _matmul(F, M, tmp)
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for k in range(n):
                acc += tmp[i, k] * F[j, k]
            if accumulate:
                out[i, j] += scale * acc
            else:
                out[i, j] = scale * acc
            out[j, i] = out[i, j]


@nb.njit(cache=True, inline="always")
def _lyap_stage(A, Q, P, P_in, c, h, T, out):
    """out = P_in + c h (A P + P A^T + Q), with T = A P (scratch): one n^3 product in row order
    (contiguous inner loop, zeros of A skipped), then the symmetric sum."""
    n = P.shape[0]
    _matmul(A, P, T)
    for i in range(n):
        for j in range(i, n):
            v = P_in[i, j] + c * h * (T[i, j] + T[j, i] + Q[i, j])
            out[i, j] = v
            out[j, i] = v


@nb.njit(cache=True)
def sp_plan_kernel(model_id, m0, ref_half, p, P0, h, s, w0, wi, nl, b_state, tol, pos_idx, n_noise, work_rows,
                   work_cols, m_out, P_out, full):
    """Sigma-point propagation of one plan from (m0, P0) with r_des at the half steps (2K+1, 9);
    m_out (K+1, n), P_out (K+1, n, n) if full else (K+1, 3, 3). Allocation-free inside the loop."""
    n = m0.shape[0]
    K = (ref_half.shape[0] - 1) // 2
    nq = n_noise
    nd = nl.shape[0]
    nr = ref_half.shape[1]
    npar = p.shape[0]
    # Scratch, state, parameters, the sigma-point state indices and the reference samples are
    # views of one block without a meminfo (`stages/scratch.py`): each step passes ~20 arrays to
    # each of 3 moment evaluations and 8 to each of their ~40 Jacobian calls, and a managed array
    # costs two atomic reference-count updates per call.
    nn = pad(n * n)
    fblock = np.empty(22 * nn + 12 * pad(n) + 2 * pad(nd * nd) + pad(nd) + pad((2 * nd + 1) * n * nq)
                      + 3 * pad(n * nq) + pad(nq) + pad(work_rows * work_cols) + 3 * pad(nr) + pad(npar))
    lblock = np.empty(pad(nd) + pad(n) + pad(nd), np.int64)
    o = 0
    P = unmanaged(fblock, o, (n, n))
    Ps = unmanaged(fblock, o + nn, (n, n))
    A1 = unmanaged(fblock, o + 2 * nn, (n, n))
    A2 = unmanaged(fblock, o + 3 * nn, (n, n))
    A3 = unmanaged(fblock, o + 4 * nn, (n, n))
    Q1 = unmanaged(fblock, o + 5 * nn, (n, n))
    Q2 = unmanaged(fblock, o + 6 * nn, (n, n))
    Q3 = unmanaged(fblock, o + 7 * nn, (n, n))
    A = unmanaged(fblock, o + 8 * nn, (n, n))
    K2 = unmanaged(fblock, o + 9 * nn, (n, n))
    K3 = unmanaged(fblock, o + 10 * nn, (n, n))
    T = unmanaged(fblock, o + 11 * nn, (n, n))
    Phi = unmanaged(fblock, o + 12 * nn, (n, n))
    Psi = unmanaged(fblock, o + 13 * nn, (n, n))
    M = unmanaged(fblock, o + 14 * nn, (n, n))
    Pn = unmanaged(fblock, o + 15 * nn, (n, n))
    o += 22 * nn
    m = unmanaged(fblock, o, (n,))
    ms = unmanaged(fblock, o + pad(n), (n,))
    f1 = unmanaged(fblock, o + 2 * pad(n), (n,))
    f2 = unmanaged(fblock, o + 3 * pad(n), (n,))
    f3 = unmanaged(fblock, o + 4 * pad(n), (n,))
    X = unmanaged(fblock, o + 5 * pad(n), (n,))
    xdot = unmanaged(fblock, o + 6 * pad(n), (n,))
    o += 12 * pad(n)
    Pz = unmanaged(fblock, o, (nd, nd))
    S = unmanaged(fblock, o + pad(nd * nd), (nd, nd))
    o += 2 * pad(nd * nd)
    d = unmanaged(fblock, o, (nd,))
    o += pad(nd)
    Bs = unmanaged(fblock, o, (2 * nd + 1, n, nq))
    o += pad((2 * nd + 1) * n * nq)
    Bbar = unmanaged(fblock, o, (n, nq))
    Bn = unmanaged(fblock, o + pad(n * nq), (n, nq))
    o += 3 * pad(n * nq)
    zero_n = unmanaged(fblock, o, (nq,))
    o += pad(nq)
    work = unmanaged(fblock, o, (work_rows, work_cols))
    o += pad(work_rows * work_cols)
    r0 = unmanaged(fblock, o, (nr,))
    r1 = unmanaged(fblock, o + pad(nr), (nr,))
    r2 = unmanaged(fblock, o + 2 * pad(nr), (nr,))
    o += 3 * pad(nr)
    pu = unmanaged(fblock, o, (npar,))
    perm = unmanaged(lblock, 0, (nd,))
    rows = unmanaged(lblock, pad(nd), (n,))
    nlu = unmanaged(lblock, pad(nd) + pad(n), (nd,))
    for i in range(nd):
        nlu[i] = nl[i]
    for i in range(npar):
        pu[i] = p[i]
    for i in range(nq):
        zero_n[i] = 0.0
    for i in range(n):
        m[i] = m0[i]
        for j in range(n):
            P[i, j] = P0[i, j]
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = v
            P[j, i] = v
    for k in range(K + 1):
        for i in range(n):
            m_out[k, i] = m[i]
        if full:
            P_out[k, :, :] = P
        else:
            for a in range(3):
                for b in range(3):
                    P_out[k, a, b] = P[pos_idx[a], pos_idx[b]]
        if k == K:
            break
        for j in range(nr):  # by element: no view, so no reference count
            r0[j] = ref_half[2 * k, j]
            r1[j] = ref_half[2 * k + 1, j]
            r2[j] = ref_half[2 * k + 2, j]
        # Kutta's third-order stages of the joint (m, P) system at t, t + h/2, t + h
        _moments(model_id, m, P, r0, pu, s, w0, wi, nlu, b_state, tol, f1, A1, Q1, Pz, S, d, perm, X, xdot, A, Bn,
                 zero_n, work, rows, Bs, Bbar)
        for i in range(n):
            ms[i] = m[i] + 0.5 * h * f1[i]
        _lyap_stage(A1, Q1, P, P, 0.5, h, T, Ps)
        _moments(model_id, ms, Ps, r1, pu, s, w0, wi, nlu, b_state, tol, f2, A2, Q2, Pz, S, d, perm, X, xdot, A, Bn,
                 zero_n, work, rows, Bs, Bbar)
        for i in range(n):
            ms[i] = m[i] - h * f1[i] + 2.0 * h * f2[i]
        _lyap_stage(A1, Q1, P, P, -1.0, h, T, Pn)
        _lyap_stage(A2, Q2, Ps, Pn, 2.0, h, T, M)
        _moments(model_id, ms, M, r2, pu, s, w0, wi, nlu, b_state, tol, f3, A3, Q3, Pz, S, d, perm, X, xdot, A, Bn,
                 zero_n, work, rows, Bs, Bbar)
        for i in range(n):
            m[i] += h / 6.0 * (f1[i] + 4.0 * f2[i] + f3[i])
        # RK4 transition matrix of Phi' = A(t) Phi with A sampled at t, t + h/2, t + h (as LC):
        # K1 = A1, K2 = A2 (I + h/2 K1), K3 = A2 (I + h/2 K2), K4 = A3 (I + h K3)
        _matmul(A2, A1, T)
        for i in range(n):
            for j in range(n):
                K2[i, j] = A2[i, j] + 0.5 * h * T[i, j]
        _matmul(A2, K2, T)
        for i in range(n):
            for j in range(n):
                K3[i, j] = A2[i, j] + 0.5 * h * T[i, j]
        _matmul(A3, K3, T)
        for i in range(n):
            for j in range(n):
                K4 = A3[i, j] + h * T[i, j]
                Phi[i, j] = (1.0 if i == j else 0.0) + h / 6.0 * (A1[i, j] + 2.0 * K2[i, j] + 2.0 * K3[i, j] + K4)
        # Heun transition from t + h/2 to t + h: I + h/4 (A2 + A3 (I + h/2 A2))
        _matmul(A3, A2, T)
        for i in range(n):
            for j in range(n):
                Psi[i, j] = (1.0 if i == j else 0.0) + 0.25 * h * (A2[i, j] + A3[i, j] + 0.5 * h * T[i, j])
        # P+ = Phi (P + h/6 Q1) Phi^T + 4 h/6 Psi Q2 Psi^T + h/6 Q3
        for i in range(n):
            for j in range(n):
                M[i, j] = P[i, j] + h / 6.0 * Q1[i, j]
        _congruence(Phi, M, T, Pn, 1.0, False)
        _congruence(Psi, Q2, T, Pn, 4.0 * h / 6.0, True)
        for i in range(n):
            for j in range(n):
                P[i, j] = Pn[i, j] + h / 6.0 * Q3[i, j]


@nb.njit(cache=True, parallel=True)
def sp_batch_kernel(model_id, m0, ref_half, p, P0, h, s, w0, wi, nl, b_state, tol, pos_idx, n_noise, work_rows,
                    work_cols, m_out, P_out, full):
    for b in nb.prange(m0.shape[0]):
        sp_plan_kernel(model_id, m0[b], ref_half[b], p[b], P0[b], h, s, w0, wi, nl, b_state, tol, pos_idx, n_noise,
                       work_rows, work_cols, m_out[b], P_out[b], full)


# ---------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------
