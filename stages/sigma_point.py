"""Stage `sigma_point`: statistically linearized (sigma-point) propagation of mean and covariance.

Why: LC linearizes f at the nominal. For the quadrotor the gusts act through quadratic drag, so
where the airspeed is small against the gusts LC is optimistic (README, "LC versus Monte Carlo").
Here the mean m(t) and covariance P(t) of X are propagated together under a Gaussian closure,

    m' = E[f(X, r_des(t), 0)],   P' = E[df/dX] P + P E[df/dX]^T + E[B_n B_n^T],   X ~ N(m, P),

the controller's reference r_des(t) (the nominal's `ref`) being the input. For a Gaussian X,
E[f(X)(X - m)^T] = E[df/dX] P (Stein's lemma), so this is the exact moment equation of the
Gaussian closure; only the expectations are approximated, by a sigma-point rule over the points
m, m +- s Sz_c of N(m, P) spread along the d states f is nonlinear in (`nonlinear_states`; Sz
Sz^T = P[nl, nl]; the other states stay at their mean: f is affine in them with constant
coefficients, so their spread cannot change E[f] or E[df/dX], and spreading over them only
pushed the points out: +- 3 sigma at n = 9 instead of +- 2.45 sigma at d = 6 for the quadrotor,
measured 15 % -> 8 % on y against the Monte Carlo, README). This reuses the analytic Jacobians of
the models (statistical linearization). Not the regression form E[f (X - m)^T] over the same
points (f only, 5-20x cheaper per point): a degree-3 rule is exact for E[df/dX] when f has
degree <= 4 but for E[f (X - m)^T] only when f has degree <= 2 (on x' = -b x^3 the regression
form's P' is off by 2 b P^2). Not the unscented transform of the flow either (the points pushed
through each RK4 step and recombined, plus Q_d): measured 26-32 % off the quadrotor's Monte Carlo
where this method is 3-8 % (README). Not a fifth-degree rule (2 d^2 + 1 points, negative weights
for d > 4): 12x the cost, no better (z 9.0 % vs 7.8 %). What is left is the closure itself: with
exact Gaussian expectations the quadrotor is 2.7 / 5.6 / 8.9 % off beyond the MC's CI. Cost: 2d
Jacobians per stage (+ the centre when its weight is not 0), three stages per step; for the
fixed-wing (1.1 us per Jacobian) they are 70 % of the time.

Rule: spread s = min(alpha sqrt(d + kappa), max_spread), weights w_0 = 1 - d / s^2 on m and
1 / (2 s^2) on the others (alpha^2 (d + kappa) >= d is required). The default alpha = 1,
kappa = 0 is the third-degree spherical-radial cubature rule (w_0 = 0, 2d points at +- sqrt(d) Sz_c,
weights 1/2d): exact for polynomials of degree 3 in X, positive weights. max_spread = 3 holds the
fixed-wing's (d = 13, sqrt(13) = 3.6) at 3 sigma, w_0 = 1 - 13/9: there the uncapped points
sampled the bank, lift and acceleration limits (x 6.8 % off the MC vs 4.1 %). The standard
alpha = 1e-3 would put a weight of about -1e6 on the centre point at n = 9 or 14, so an
expectation of a non-polynomial f (|v| v drag, asin) can come out with the wrong sign. beta of
the unscented transform does not enter: it only weights the centre when a covariance is rebuilt
from propagated points, which this method never does. E[B B^T] = E[B] E[B]^T + Cov(B), the
covariance with positive weights only: PSD whatever w_0, exact for B affine in X; B B^T at one
point when B does not depend on X (`noise_depends_on_state`, the quadrotor).

Square root: pivoted Cholesky of the diagonally scaled (correlation) matrix, stopping at pivots
below rank_tol: unit-free, allocation-free, and a singular P (P0 = 0, gust filters started at
rest, directions B_n B_n^T never reaches) gives zero columns, i.e. points collapsing on the mean,
which is the correct zero spread. Tiny negative pivots from round-off are dropped the same way.

Time stepping: at the output step h = lc_dt with r_des at t, t + h/2, t + h (the nominal's half
steps), Kutta's third-order stages of the joint (m, P) system give three sets of moments
(A_1, Q_1 at t; A_2, Q_2 at t + h/2; A_3, Q_3 at t + h); the mean takes Kutta's combination
m+ = m + h/6 (f_1 + 4 f_2 + f_3). Three stages, not RK4's four, because the sigma-point moments
(2d Jacobians) are the whole cost; not two: a Heun step measured 9 % discretization error on the
fixed-wing (Kutta's: 0.3 %, both against lc_dt/5). Reusing the end-point moments as the next
step's first stage (2 Jacobian stages + f alone at Kutta's third) was measured 17 % faster on the
fixed-wing, but it breaks Kutta's order conditions (second order; the scalar closure test fails).
The covariance update is written in a positivity-preserving form,

    P+ = Phi P Phi^T + h/6 (Phi Q_1 Phi^T + 4 Psi Q_2 Psi^T + Q_3),

Phi the RK4 transition matrix over the step of Phi' = A(t) Phi with A sampled at t, t + h/2,
t + h (what LC's RK4 does), Psi that from t + h/2 to t + h (Heun): Simpson's rule on the
convolution integral, a sum of congruences of PSD matrices with positive weights, so P stays PSD
up to round-off (tested: min eig >= -1e-12 lambda_max on every step), unlike RK4 on the Lyapunov
equation. Phi is fourth order for a given A(t), the mean third order. Units: m in state units,
P in state units squared.

The tube built on this result must be centred on the propagated mean `x`, not on the nominal: for
the quadrotor in gusts the mean drag differs from the drag of the mean and the two separate.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numba as nb
import numpy as np

from numba.core import types
from numba.extending import overload

from .lc import LCResult
from .models import VehicleModel, model_eval, model_tag
from .nominal import NominalResult
from .scratch import pad, unmanaged

# tag of the built-in 1-state test model x' = -a x - b x^3 + c n (the Gaussian-closure oracle)
SCALAR_CUBIC = model_tag(-1)


MAX_SPREAD = 3.0  # default cap on the spread [standard deviations]


@dataclass(frozen=True)
class SigmaPointSettings:
    """Sigma-point rule on the d states f is nonlinear in (`nonlinear_states`): spread
    s = min(alpha sqrt(d + kappa), max_spread) standard deviations, weights 1 / (2 s^2) on the 2d
    points m +- s Sz_c and 1 - d / s^2 on the mean.

    Defaults alpha = 1, kappa = 0, max_spread = 3: the cubature rule on that subspace (2d points
    at +- sqrt(d) sigma, equal weights 1/2d, centre 0) where sqrt(d) <= 3 (quadrotor: d = 6,
    +- 2.45 sigma); for larger d (fixed-wing: d = 13, sqrt(13) = 3.6) the points are held at 3 sigma
    and the centre takes the (negative) remainder 1 - d/9, so the average never samples f where a
    Gaussian has < 0.3 % of its mass and the models' limits (bank, lift, acceleration) dominate.
    alpha^2 (d + kappa) >= d is required (the uncapped rule's weights >= 0); max_spread in [sqrt(3), 10].
    subspace=False spreads the points over all n states (the plain cubature rule, for comparison).
    rank_tol: pivots of the scaled (correlation) matrix below it end the square root (directions
    treated as exactly known).
    """

    alpha: float = 1.0
    kappa: float = 0.0
    max_spread: float = MAX_SPREAD
    rank_tol: float = 1e-12
    subspace: bool = True

    def weights(self, d: int) -> tuple[float, float, float]:
        """(spread s, centre weight w0, point weight wi) for a d-dimensional rule."""
        if not (np.isfinite(self.alpha) and np.isfinite(self.kappa) and self.alpha > 0):
            raise ValueError(f"sigma-point alpha must be finite and > 0 (got {self.alpha}), kappa finite")
        s2 = self.alpha ** 2 * (d + self.kappa)
        if s2 < d * (1.0 - 1e-12):
            raise ValueError(f"sigma-point weights must be >= 0: need alpha^2 (n + kappa) >= n = {d} "
                             f"(got {s2:.6g})")
        if not (np.sqrt(3.0) - 1e-12 <= self.max_spread <= 10.0):
            raise ValueError(f"sigma-point max_spread must be in [sqrt(3), 10] standard deviations "
                             f"(got {self.max_spread})")
        if not (0.0 < self.rank_tol < 1e-3):
            raise ValueError(f"sigma-point rank_tol must be in (0, 1e-3) (got {self.rank_tol})")
        s2 = min(s2, self.max_spread ** 2)
        w0 = 1.0 - d / s2
        return float(np.sqrt(s2)), float(w0 if abs(w0) > 1e-12 else 0.0), float(0.5 / s2)

    def states(self, model: VehicleModel) -> np.ndarray:
        """Indices of the states the points are spread over (int64)."""
        idx = nonlinear_states(model) if self.subspace else tuple(range(model.n_state))
        return np.asarray(idx, np.int64)


@functools.lru_cache(maxsize=None)
def nonlinear_states(model: VehicleModel, trials: int = 64, seed: int = 0) -> tuple[int, ...]:
    """The states X_j that df/dX or df/dn depend on, found on `trials` random operating points of
    the model's envelope (`model.example`): X_j is moved by (1 + |X_j|) x U(0.1, 1) and any bit of
    A = df/dX or B = df/dn that changes marks it. A state none of them depends on enters f affinely
    with constant coefficients (f = a(X_nl) + M X_lin, since every second derivative involving it
    is zero), so the Gaussian expectations of f, df/dX and B B^T need the points only along the
    others: quadrotor (vx, vy, vz, eta_x, eta_y, eta_z) (positions enter only through the linear
    controller), fixed-wing all but the thrust T."""
    rng = np.random.default_rng(seed)
    n = model.n_state
    dep = np.zeros(n, bool)
    for _ in range(trials):
        x, ref, p = model.example(rng)
        A0, B0 = model.jacobians(x, ref, p)
        for j in np.flatnonzero(~dep):
            x2 = x.copy()
            x2[j] += (1.0 + abs(x[j])) * rng.uniform(0.1, 1.0) * rng.choice((-1.0, 1.0))
            A1, B1 = model.jacobians(x2, ref, p)
            if not (np.array_equal(A1, A0) and np.array_equal(B1, B0)):
                dep[j] = True
        if dep.all():
            break
    if not dep.any():  # a linear model: one direction is enough (and exact)
        dep[0] = True
    return tuple(int(j) for j in np.flatnonzero(dep))


@functools.lru_cache(maxsize=None)
def noise_depends_on_state(model: VehicleModel, trials: int = 64, seed: int = 1) -> bool:
    """Whether B = df/dn changes with X (same random-perturbation test as `nonlinear_states`).
    When it does not (the quadrotor: the noise drives the gust filters directly), E[B B^T] is
    B B^T at any point and `_moments` skips its accumulation."""
    rng = np.random.default_rng(seed)
    for _ in range(trials):
        x, ref, p = model.example(rng)
        _, B0 = model.jacobians(x, ref, p)
        for j in range(model.n_state):
            x2 = x.copy()
            x2[j] += (1.0 + abs(x[j])) * rng.uniform(0.1, 1.0) * rng.choice((-1.0, 1.0))
            if not np.array_equal(model.jacobians(x2, ref, p)[1], B0):
                return True
    return False


@dataclass(frozen=True)
class SigmaPointResult(LCResult):
    """Propagated mean and covariance on the LC output grid: an LCResult (t (K+1,) [s], P (K+1, n, n)
    [state units^2], position_index, position_cov) plus x (K+1, n), the propagated mean E[X]
    (centre the tube here, not on the nominal). compare_with_lc accepts it as it is."""

    x: np.ndarray = None

    @property
    def position_mean(self) -> np.ndarray:
        """(K+1, 3) propagated mean position [m]."""
        return self.x[:, list(self.position_index)]


# ---------------------------------------------------------------------------------------------
# compiled kernels
# ---------------------------------------------------------------------------------------------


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


def _check_P0(P0: np.ndarray, n: int) -> np.ndarray:
    P0 = np.ascontiguousarray(P0, float)
    if P0.shape[-2:] != (n, n) or not np.all(np.isfinite(P0)):
        raise ValueError(f"P0 must be a finite ({n}, {n}) covariance (got shape {P0.shape})")
    return P0


def propagate_sigma_point(model: VehicleModel, params: np.ndarray, nominal: NominalResult, P0: np.ndarray,
                          settings: SigmaPointSettings = SigmaPointSettings()) -> SigmaPointResult:
    """Mean and covariance of X along the nominal's reference, from X(0) ~ N(nominal.x[0], P0).

    Output on the LC grid (nominal.t, step lc_dt). The returned mean `x` is where the tube must be
    centred (it differs from nominal.x wherever f is nonlinear on the scale of P).
    """
    g = nominal.grid
    n = model.n_state
    P0 = _check_P0(P0, n)
    nl = settings.states(model)
    s, w0, wi = settings.weights(len(nl))
    half = g.lc_substeps // 2
    ref_half = np.ascontiguousarray(nominal.ref_fine[::half], float)
    m = np.empty((g.n_out + 1, n))
    P = np.empty((g.n_out + 1, n, n))
    sp_plan_kernel(model.tag, np.ascontiguousarray(nominal.x_fine[0], float), ref_half,
                   np.ascontiguousarray(params, float), P0, g.lc_dt, s, w0, wi, nl, noise_depends_on_state(model),
                   settings.rank_tol,
                   np.asarray(model.position_index, np.int64), model.n_noise, *model.jac_work_shape, m, P, True)
    return SigmaPointResult(t=nominal.t, x=m, P=P, position_index=model.position_index)


def propagate_sigma_point_batch(model: VehicleModel, params: np.ndarray, x0: np.ndarray, ref_half: np.ndarray,
                                P0: np.ndarray, lc_dt: float, settings: SigmaPointSettings = SigmaPointSettings(),
                                position_only: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Sigma-point propagation of many plans at once (parallel over plans).

    params (B, n_param), x0 (B, n) initial means, ref_half (B, 2K+1, 9) the reference at the LC
    half steps (`simulate_nominal_batch`'s second output), P0 (B, n, n) -> (mean (B, K+1, n),
    P (B, K+1, 3, 3) position covariance [m^2] if position_only else (B, K+1, n, n)).
    """
    ref_half = np.ascontiguousarray(ref_half, float)
    B, mh, _ = ref_half.shape
    K = (mh - 1) // 2
    n = model.n_state
    P0 = _check_P0(P0, n)
    nl = settings.states(model)
    s, w0, wi = settings.weights(len(nl))
    m = np.empty((B, K + 1, n))
    P = np.empty((B, K + 1, 3, 3) if position_only else (B, K + 1, n, n))
    # one plan at a time per thread (dynamic schedule): a thread slowed by another process does
    # not hold back a static share of the plans; each plan writes only its own slots
    with nb.parallel_chunksize(1):
        sp_batch_kernel(model.tag, np.ascontiguousarray(x0, float), ref_half, np.ascontiguousarray(params, float),
                        P0, lc_dt, s, w0, wi, nl, noise_depends_on_state(model), settings.rank_tol,
                        np.asarray(model.position_index, np.int64),
                        model.n_noise, *model.jac_work_shape, m, P, not position_only)
    return m, P


def compare_methods(mc, lc, sp: SigmaPointResult, nominal_mean: np.ndarray | None = None,
                    settle_time: float = 2.0) -> dict:
    """LC and sigma-point against the same Monte Carlo, side by side.

    Returns {"linear": MCvsLC, "sigma_point": MCvsLC, "table": rows}; one row per channel
    (position and velocity-like, `default_channels`) with max |rel dev| [-] of each method over
    t >= settle_time, the time [s] and the MC's 95 % half-width there.
    """
    from .mc import compare_with_lc

    c_lc = compare_with_lc(mc, lc, settle_time=settle_time, nominal_mean=nominal_mean)
    c_sp = compare_with_lc(mc, sp, settle_time=settle_time, nominal_mean=sp.x)
    rows = []
    for i, ch in enumerate(c_lc.channels):
        rows.append({"channel": ch,
                     "linear_max_abs_rel_dev": float(c_lc.max_abs_dev[i]), "linear_t_s": float(c_lc.t_max[i]),
                     "linear_ci95_half": float(c_lc.ci_at_max[i]),
                     "sigma_point_max_abs_rel_dev": float(c_sp.max_abs_dev[i]),
                     "sigma_point_t_s": float(c_sp.t_max[i]), "sigma_point_ci95_half": float(c_sp.ci_at_max[i])})
    return {"linear": c_lc, "sigma_point": c_sp, "table": rows}
