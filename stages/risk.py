"""Risk arithmetic: exact binomial bounds for Monte Carlo counts, and a fast Gaussian risk figure
from linear covariance alone.

Clopper-Pearson. For k events in n independent runs the one-sided 95 % upper bound U solves
P(X <= k; n, U) = 0.05, i.e. U = Beta.ppf(0.95, k + 1, n - k) (U = 1 for k = n), and the lower bound
L solves P(X >= k; n, L) = 0.05, L = Beta.ppf(0.05, k, n - k + 1) (L = 0 for k = 0). Each one-sided
statement holds with >= 95 % confidence whatever the true p (exact, conservative). With k = 0,
U = 1 - 0.05^(1/n) ~ 3/n: certifying p <= 1e-3 needs n >= ln(0.05)/ln(1 - 1e-3) = 2,995.7 -> 2,996.
`clopper_pearson_interval` is the two-sided interval (alpha/2 on each side, statsmodels'
proportion_confint(method="beta")).

LC risk figure. For a Gaussian position z ~ N(m, Sigma) and a convex prism {A z <= b} (unit-normal
rows a_k), inside implies a_k^T z <= b_k for every face, so
    P(inside) <= min_k P(a_k^T z <= b_k) = Phi(min_k (b_k - a_k^T m) / sqrt(a_k^T Sigma a_k))
(Phi is monotone, so one Phi per instant and obstacle). It is a valid upper bound per instant
*if* the position is Gaussian with LC's covariance; LC is optimistic for a slow quadrotor in strong
gusts (README, "LC versus Monte Carlo"), so it screens, it does not verify. Whole flight: the event
"enters at some time" is bounded rigorously on the checked grid by the union bound over instants
(`union_instants`, very conservative because neighbouring instants are almost the same event), and
estimated by the sum over decorrelated windows of the largest per-instant probability in each
window (`windowed`). See `decorrelation_window` for the window rule. Units: metres, seconds, m^2.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr
from scipy.stats import beta as beta_dist

CONFIDENCE = 0.95


def _counts(k, n) -> tuple[np.ndarray, np.ndarray]:
    k = np.asarray(k)
    n = np.asarray(n)
    kf, nf = np.broadcast_arrays(k.astype(float), n.astype(float))
    if np.any(~np.isfinite(kf)) or np.any(~np.isfinite(nf)):
        raise ValueError("counts must be finite")
    if np.any(kf != np.round(kf)) or np.any(nf != np.round(nf)):
        raise ValueError("counts must be integers")
    if np.any(nf < 1) or np.any(kf < 0) or np.any(kf > nf):
        raise ValueError("need 0 <= k <= n and n >= 1")
    return kf, nf


def _conf(confidence: float) -> float:
    c = float(confidence)
    if not 0.0 < c < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    return c


def cp_upper(k, n, confidence: float = CONFIDENCE):
    """One-sided Clopper-Pearson upper bound of p for k events in n runs (vectorized; float or array)."""
    kf, nf = _counts(k, n)
    c = _conf(confidence)
    with np.errstate(invalid="ignore"):
        u = beta_dist.ppf(c, kf + 1.0, np.maximum(nf - kf, 1e-300))
    u = np.where(kf >= nf, 1.0, u)
    return float(u) if u.ndim == 0 else u


def cp_lower(k, n, confidence: float = CONFIDENCE):
    """One-sided Clopper-Pearson lower bound of p for k events in n runs (vectorized)."""
    kf, nf = _counts(k, n)
    c = _conf(confidence)
    with np.errstate(invalid="ignore"):
        lo = beta_dist.ppf(1.0 - c, np.maximum(kf, 1e-300), nf - kf + 1.0)
    lo = np.where(kf <= 0, 0.0, lo)
    return float(lo) if lo.ndim == 0 else lo


def clopper_pearson_interval(k, n, confidence: float = CONFIDENCE):
    """Two-sided exact interval (lower, upper), (1 - confidence)/2 in each tail."""
    c = 1.0 - 0.5 * (1.0 - _conf(confidence))
    return cp_lower(k, n, c), cp_upper(k, n, c)


@functools.lru_cache(maxsize=1024)  # pure; the verdict asks it for the same budget for every plan of a fleet
def runs_needed(p_budget: float, k: int = 0, confidence: float = CONFIDENCE) -> int:
    """Smallest n with cp_upper(k, n) <= p_budget: the runs needed to certify the budget when k
    events are seen (k = 0: ceil(ln(1 - confidence) / ln(1 - p_budget)))."""
    p = float(p_budget)
    if not 0.0 < p < 1.0:
        raise ValueError(f"p_budget must lie in (0, 1), got {p_budget}")
    c = _conf(confidence)
    k = int(k)
    if k < 0:
        raise ValueError("k must be >= 0")
    if k == 0:
        n = max(1, math.ceil(math.log(1.0 - c) / math.log1p(-p)))
        while n > 1 and cp_upper(0, n - 1, c) <= p:  # guard against round-off in the closed form
            n -= 1
        while cp_upper(0, n, c) > p:
            n += 1
        return n
    lo = k + 1
    hi = max(lo, int(2 * (k + 3) / p))
    while cp_upper(k, hi, c) > p:
        hi *= 2
    while lo < hi:  # cp_upper(k, n) decreases in n
        mid = (lo + hi) // 2
        if cp_upper(k, mid, c) <= p:
            hi = mid
        else:
            lo = mid + 1
    return lo


# ---------------------------------------------------------------------------------------------
# Gaussian risk from LC
# ---------------------------------------------------------------------------------------------


def obstacle_halfspaces(prisms) -> list[tuple[np.ndarray, np.ndarray]]:
    """(A (K,3), b (K,)) of each geometry.Prism (through Prism.halfspaces; rows unit normals)."""
    return [p.halfspaces() for p in prisms]


def instant_probability(center: np.ndarray, cov: np.ndarray, halfspaces, block: int = 2048) -> np.ndarray:
    """Upper bound of P(position inside obstacle) per instant and obstacle, (M, O).

    center (M,3) [m], cov (M,3,3) [m^2], halfspaces: list of (A (K,3) unit-normal rows, b (K,)).
    A face with zero variance along its normal counts as certain (Phi(+-inf)); a point exactly on
    such a face counts as inside (conservative). Memory is bounded by processing `block` instants
    at a time.
    """
    m = np.asarray(center, float)
    S = np.asarray(cov, float)
    M = m.shape[0]
    if m.shape != (M, 3) or S.shape != (M, 3, 3):
        raise ValueError(f"center must be (M,3) and cov (M,3,3), got {m.shape} and {S.shape}")
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(S))):
        raise ValueError("tube inputs must be finite")
    O = len(halfspaces)
    if O == 0 or M == 0:
        return np.zeros((M, O))
    return stacked_instant_probability(m, S, *stack_halfspaces(halfspaces), block)


def stack_halfspaces(halfspaces) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A (F,3), b (F,), starts (O,)) of a list of (A (K,3), b (K,)): the faces of every obstacle
    stacked, obstacle o's from starts[o] (ValueError if an obstacle has no face or A and b disagree)."""
    A = np.concatenate([np.asarray(a, float).reshape(-1, 3) for a, _ in halfspaces])
    b = np.concatenate([np.asarray(bb, float).reshape(-1) for _, bb in halfspaces])
    sizes = np.array([np.asarray(bb).size for _, bb in halfspaces])
    if len(A) != len(b) or np.any(sizes < 1):
        raise ValueError("every obstacle needs A (K,3) and b (K,) with K >= 1")
    return A, b, np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)


def stacked_instant_probability(m: np.ndarray, S: np.ndarray, A: np.ndarray, b: np.ndarray, starts: np.ndarray,
                                block: int = 2048) -> np.ndarray:
    """`instant_probability` on checked inputs and faces already stacked (`stack_halfspaces`)."""
    M, O = len(m), len(starts)
    out = np.zeros((M, O))
    if O == 0 or M == 0:
        return out
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    for i0 in range(0, M, block):
        i1 = min(M, i0 + block)
        gap = b[None, :] - m[i0:i1] @ A.T  # (B, F) [m], >= 0 when the mean satisfies the face
        var = np.einsum("fi,mij,fj->mf", A, S[i0:i1], A)
        sd = np.sqrt(np.maximum(var, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(sd > 0.0, gap / np.where(sd > 0.0, sd, 1.0), np.where(gap >= 0.0, np.inf, -np.inf))
        zmin = np.minimum.reduceat(z, starts, axis=1)  # (B, O)
        out[i0:i1] = ndtr(zmin)
    return out


def decorrelation_window(gust_length, speed: float, floor: float = 1.0) -> float:
    """Window [s] after which the position errors are treated as decorrelated: the longest gust
    correlation time L/V over the channels (Dryden: the gust autocorrelation decays as exp(-V tau/L)),
    V the airspeed [m/s] (floored at `floor` m/s, as the Dryden filter's own floor does)."""
    L = np.asarray(gust_length, float)
    if L.size == 0 or np.any(~np.isfinite(L)) or np.any(L <= 0.0):
        raise ValueError("gust lengths must be positive and finite")
    V = math.hypot(float(speed), float(floor))
    return float(L.max() / V)


@dataclass(frozen=True)
class LCRisk:
    """LC-only risk figures of one flight.

    t (M,) [s]; per_instant (M, O) per-instant upper bound per obstacle; any_instant (M,) union over
    obstacles (clipped to 1); window_s [s]; union_instants (O,) sum over instants (rigorous on the
    checked grid for a Gaussian position); windowed (O,) sum over windows of the per-window maximum
    (the estimate); any_union_instants, any_windowed the same for any building; obstacle_names.
    """

    t: np.ndarray
    per_instant: np.ndarray
    any_instant: np.ndarray
    window_s: float
    union_instants: np.ndarray
    windowed: np.ndarray
    any_union_instants: float
    any_windowed: float
    obstacle_names: tuple[str, ...]

    def table(self) -> list[dict]:
        """One row per obstacle with a non-zero figure (plain floats)."""
        return [{"obstacle": n, "max_instant": float(self.per_instant[:, i].max(initial=0.0)),
                 "windowed": float(self.windowed[i]), "union_instants": float(self.union_instants[i])}
                for i, n in enumerate(self.obstacle_names) if self.windowed[i] > 0.0]


def _window_sum(t: np.ndarray, p: np.ndarray, window_s: float) -> np.ndarray:
    """Sum over windows [t0 + j w, t0 + (j+1) w) of max p in the window; p (M, O) -> (O,)."""
    if len(t) == 0:
        return np.zeros(p.shape[1])
    j = np.floor((t - t[0]) / window_s + 1e-9).astype(np.int64)
    starts = np.flatnonzero(np.r_[True, j[1:] != j[:-1]])
    return np.maximum.reduceat(p, starts, axis=0).sum(axis=0)


def lc_risk(t: np.ndarray, center: np.ndarray, cov: np.ndarray, halfspaces, window_s: float,
            obstacle_names=None) -> LCRisk:
    """Per-instant and whole-flight Gaussian risk figures from the tube arrays (t sorted, [s])."""
    t = np.asarray(t, float)
    if t.ndim != 1 or np.any(~np.isfinite(t)) or np.any(np.diff(t) < 0):
        raise ValueError("t must be a finite, non-decreasing 1-D array")
    w = float(window_s)
    if not (math.isfinite(w) and w > 0.0):
        raise ValueError(f"window_s must be positive and finite, got {window_s}")
    p = instant_probability(center, cov, halfspaces)
    if p.shape[0] != len(t):
        raise ValueError("t and center have different lengths")
    names = tuple(obstacle_names) if obstacle_names is not None else tuple(f"obstacle{i}" for i in range(p.shape[1]))
    if len(names) != p.shape[1]:
        raise ValueError("one name per obstacle")
    p_any = np.minimum(p.sum(axis=1), 1.0)
    return LCRisk(t=t, per_instant=p, any_instant=p_any, window_s=w,
                  union_instants=np.minimum(p.sum(axis=0), 1.0),
                  windowed=np.minimum(_window_sum(t, p, w), 1.0),
                  any_union_instants=float(min(p_any.sum(), 1.0)),
                  any_windowed=float(min(_window_sum(t, p_any[:, None], w)[0], 1.0)),
                  obstacle_names=names)


# ---------------------------------------------------------------------------------------------
# Whole-flight bound by the Rice formula (expected number of entries)
# ---------------------------------------------------------------------------------------------
#
# A run that is ever inside a prism during [t_0, t_end] is inside at t_0 or enters it through some
# face k: h_k = a_k^T z - b_k crosses 0 downwards while the other faces hold. Hence
#   P(ever inside) <= P(inside at t_0) + sum_k E[N_k],
#   E[N_k] = int E[(-hdot_k)^+ 1{a_j^T z <= b_j, j != k} | h_k = 0] p_{h_k}(0) dt       (Rice)
#          <= int min(E[(-hdot_k)^+ | .], sqrt(E[((-hdot_k)^+)^2 | .] min_j P(a_j^T z <= b_j | .))) p dt
# (1_A <= 1, and Cauchy-Schwarz), all Gaussian conditionals of (z, zdot) with LC's joint position-velocity moments.
# Rigorous for a Gaussian process with a differentiable position, up to the time quadrature
# (trapezoid on the output grid); as optimistic as LC's covariance is.


FLUX_FLOOR = 1e-200  # [1/s] crossing densities below this are dropped (their integral is < 1e-190)


def position_rate_jacobian(model, x: np.ndarray, ref: np.ndarray, params: np.ndarray) -> np.ndarray:
    """(M, 3, n) position rows of the state Jacobian, d(r')/dX, at states x (M, n) with references
    ref (M, n_ref): what `velocity_moments` takes as J. With a velocity state (`model.velocity_index`,
    the inertial velocity: r' is that state) the rows are its selector, which is what the analytic
    Jacobian gives there entry for entry, without M compiled calls (0.3 s a verification of a 10 km
    flight); else the model's analytic Jacobian at each state."""
    x = np.asarray(x, float)
    M = len(x)
    if model.velocity_index is not None:
        J = np.zeros((M, 3, model.n_state))
        J[:, [0, 1, 2], list(model.velocity_index)] = 1.0
        return J
    rows = list(model.position_index)
    if M == 0:
        return np.zeros((0, 3, model.n_state))
    return np.array([model.jacobians(x[i], ref[i], params)[0][rows] for i in range(M)])


def velocity_moments(P: np.ndarray, J: np.ndarray, position_index=(0, 1, 2)) -> tuple[np.ndarray, np.ndarray]:
    """(cov_pv (M,3,3) = Cov(dr, dr'), cov_vv (M,3,3) = Cov(dr')) for dr' = J dx: P (M,n,n) the LC
    covariance, J (M,3,n) the position rows of the state Jacobian A (for the quadrotor the selector of
    vx, vy, vz). [m^2/s], [m^2/s^2]."""
    P = np.asarray(P, float)
    J = np.asarray(J, float)
    i = np.asarray(position_index)
    PJ = P @ np.swapaxes(J, 1, 2)  # (M, n, 3)
    return PJ[:, i, :], J @ PJ


def _neg_part_moments(mu: np.ndarray, sd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(E[X^-], E[(X^-)^2]) for X ~ N(mu, sd^2), X^- = max(-X, 0) (sd = 0 allowed):
    sd phi(r) - mu Phi(-r) and (mu^2 + sd^2) Phi(-r) - mu sd phi(r), r = mu/sd."""
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(sd > 0, mu / np.where(sd > 0, sd, 1.0), np.where(mu < 0, -np.inf, np.inf))
        phi = np.where(np.isfinite(r), np.exp(-0.5 * r * r) / math.sqrt(2 * math.pi), 0.0)
        cdf = ndtr(-r)
        e1 = sd * phi - mu * cdf
        e2 = (mu * mu + sd * sd) * cdf - mu * sd * phi
    return np.maximum(e1, 0.0), np.maximum(e2, 0.0)


def _moment_inputs(t, center, cov, vel_mean, cov_pv, cov_vv):
    """The Rice bounds' inputs as float arrays, shape- and finiteness-checked (ValueError), the two
    covariances symmetrized: (t, m, S, v, C, W, M)."""
    t = np.asarray(t, float)
    m = np.asarray(center, float)
    S = np.asarray(cov, float)
    v = np.asarray(vel_mean, float)
    C = np.asarray(cov_pv, float)
    W = np.asarray(cov_vv, float)
    M = len(t)
    for name, arr, shp in (("center", m, (M, 3)), ("cov", S, (M, 3, 3)), ("vel_mean", v, (M, 3)),
                           ("cov_pv", C, (M, 3, 3)), ("cov_vv", W, (M, 3, 3))):
        if arr.shape != shp:
            raise ValueError(f"{name} must have shape {shp}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite")
    if t.ndim != 1 or np.any(np.diff(t) < 0) or not np.all(np.isfinite(t)):
        raise ValueError("t must be a finite, non-decreasing 1-D array")
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    W = 0.5 * (W + np.swapaxes(W, 1, 2))
    return t, m, S, v, C, W, M


@dataclass(frozen=True)
class EntryBound:
    """Rice-formula upper bound of P(ever inside) over the flight: per_obstacle (O,), any (union over
    obstacles, clipped to 1), initial (O,) the per-instant bound at t_0, rate (M, O) the entry-rate
    integrand [1/s], obstacle_names."""

    per_obstacle: np.ndarray
    any: float
    initial: np.ndarray
    rate: np.ndarray
    obstacle_names: tuple[str, ...]


def rice_entry_bound(t, center, cov, vel_mean, cov_pv, cov_vv, halfspaces, obstacle_names=None) -> EntryBound:
    """Whole-flight Gaussian bound of P(ever inside) per obstacle (see the section comment).

    t (M,) [s]; center (M,3) [m]; cov (M,3,3) [m^2]; vel_mean (M,3) [m/s] mean velocity; cov_pv
    (M,3,3) Cov(position, velocity); cov_vv (M,3,3) velocity covariance. Faces with zero position
    variance along their normal contribute no crossing density (a deterministic coordinate crosses
    only if the mean does, which the initial term and the mean's own clearance show).
    """
    t, m, S, v, C, W, M = _moment_inputs(t, center, cov, vel_mean, cov_pv, cov_vv)
    O = len(halfspaces)
    names = tuple(obstacle_names) if obstacle_names is not None else tuple(f"obstacle{i}" for i in range(O))
    rate = np.zeros((M, O))
    p0 = instant_probability(m[:1], S[:1], halfspaces)[0] if M else np.zeros(O)
    groups: dict[int, list[int]] = {}
    for o, (_, b) in enumerate(halfspaces):
        groups.setdefault(np.asarray(b).size, []).append(o)
    for F, members in groups.items():  # obstacles with the same face count, batched (axis g)
        A = np.stack([np.asarray(halfspaces[o][0], float).reshape(F, 3) for o in members])  # (G,F,3)
        b = np.stack([np.asarray(halfspaces[o][1], float).reshape(F) for o in members])  # (G,F)
        G = len(members)
        A2 = A.reshape(G * F, 3)
        AA = (A2[:, :, None] * A2[:, None, :]).reshape(G * F, 9)  # a a^T, flattened: quadratic forms by matmul
        gap = b[None] - (m @ A2.T).reshape(M, G, F)  # (M,G,F): b - a^T m
        SA = np.swapaxes(S @ A2.T, 1, 2).reshape(M, G, F, 3)  # Sigma a_f
        var = np.sum(SA * A[None], axis=3)
        cross = (C.reshape(M, 9) @ AA.T).reshape(M, G, F)  # Cov(a^T z, a^T zdot)
        vv = (W.reshape(M, 9) @ AA.T).reshape(M, G, F)
        ok = var > 1e-300
        vs = np.where(ok, var, 1.0)
        dens = np.where(ok, np.exp(-0.5 * gap * gap / vs) / np.sqrt(2 * math.pi * vs), 0.0)
        live = dens > 0.0  # elsewhere the density underflowed: the face contributes exactly 0
        e1 = np.zeros_like(dens)
        e2 = np.zeros_like(dens)
        mu_c = (v @ A2.T).reshape(M, G, F)[live] + cross[live] / vs[live] * gap[live]  # E[hdot_k | h_k = 0]
        sd_c = np.sqrt(np.maximum(vv[live] - cross[live] * cross[live] / vs[live], 0.0))
        e1[live], e2[live] = _neg_part_moments(mu_c, sd_c)
        flux = e1 * dens  # the Rice crossing density of the face's plane, without the other faces
        rows = np.nonzero(flux.max(axis=2) > FLUX_FLOOR)  # (instant, obstacle) pairs that matter
        mi, gi = rows
        # other faces j given a_k^T z = b_k: mean a_j^T m + (a_j^T S a_k / a_k^T S a_k) gap_k
        SAr, gr, vr, varr = SA[mi, gi], gap[mi, gi], vs[mi, gi], var[mi, gi]  # (R,F,3), (R,F) ...
        cjk = np.einsum("rki,rji->rkj", SAr, A[gi])
        gap_j = gr[:, None, :] - cjk / vr[..., None] * gr[..., None]  # b_j - E[a_j^T z | h_k = 0]
        sd_j = np.sqrt(np.maximum(varr[:, None, :] - cjk * cjk / vr[..., None], 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            zj = np.where(sd_j > 0, gap_j / np.where(sd_j > 0, sd_j, 1.0), np.where(gap_j >= 0, np.inf, -np.inf))
        zj[:, np.arange(F), np.arange(F)] = np.inf  # exclude j = k
        pA = np.ones_like(flux)
        pA[mi, gi] = ndtr(zj.min(axis=2))
        # E[hdot^- 1_A | h = 0] <= min(E[hdot^-], sqrt(E[(hdot^-)^2] P(A | h = 0)))
        flux = np.minimum(flux, np.sqrt(e2 * pA) * dens)
        rate[:, members] = np.sum(flux, axis=2)
    dt = np.diff(t)[:, None]
    integral = np.sum(0.5 * dt * (rate[1:] + rate[:-1]), axis=0) if M > 1 else np.zeros(O)
    per = np.minimum(p0 + integral, 1.0)
    return EntryBound(per_obstacle=per, any=float(min(per.sum(), 1.0)), initial=p0, rate=rate,
                      obstacle_names=names)
