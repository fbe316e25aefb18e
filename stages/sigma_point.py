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


from .lc import LCResult
from .models import VehicleModel
from .nominal import NominalResult
from .sigma_kernels import sp_batch_kernel, sp_plan_kernel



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
