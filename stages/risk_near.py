"""The fast Rice entry bound for many buildings (split from risk.py, which has the exact bound
`rice_entry_bound` it equals to round-off): exact per-face terms only for the (time, building) pairs
where a proven cheap bound of the crossing rate exceeds `rate_eps`, that cheap bound elsewhere
(reported as `far`). Units: metres, seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np
from scipy.special import ndtr

from .risk import (FLUX_FLOOR, EntryBound, _moment_inputs, _neg_part_moments, obstacle_halfspaces,
                   rice_entry_bound, stack_halfspaces, stacked_instant_probability)


# ---------------------------------------------------------------------------------------------
# The same bound, fast: exact Rice terms only where a building is near, a proven bound elsewhere
# ---------------------------------------------------------------------------------------------
#
# For a fleet most (instant, building) pairs are far apart and `rice_entry_bound` spends nearly all
# its time proving that they contribute nothing. `rice_entry_bound_near` computes the same per-face
# Rice terms, but only for the pairs where a cheap bound of the entry rate is not already negligible.
#
# The cheap bound (Belyaev's surface form of the Rice formula). The expected number of entries into
# a closed prism B per unit time at t is  r(t) = int_{dB} E[(v . n_in)^+ | z] p_t(z) dS(z),  n_in the
# inward unit normal; the per-face terms of `rice_entry_bound` are an upper bound of the same r(t).
# For a Gaussian position z ~ N(m, S) with velocity v, Cov(z, v) = C, Cov(v) = W:
#   * E[v | z] = vbar + C^T S^-1 (z - m), |C^T S^-1 (z - m)| <= kappa rho(z), kappa^2 = tr(C^T S^-1 C),
#     rho(z) the Mahalanobis radius |S^-1/2 (z - m)|; Cov(v | z) = W - C^T S^-1 C <= W (Loewner), so
#     E[(v . n)^+ | z] <= sqrt(E[(v . n)^2 | z]) <= |vbar| + sqrt(tr W) + kappa rho(z);
#   * p_t(z) = (2 pi)^-3/2 det(S)^-1/2 exp(-rho^2 / 2), and on dB  rho(z) >= d = dist(m, AABB(B)) /
#     sqrt(lambda_max(S)) (the bounding box contains B);
#   * (a + kappa rho) exp(-rho^2/2) decreases in rho for rho >= 1, so for d >= 1
#       r(t) <= area(dB) (2 pi)^-3/2 det(S)^-1/2 (|vbar| + sqrt(tr W) + kappa d) exp(-d^2/2).
# Both this and the per-face terms bound the same r(t), so replacing the exact terms by the cheap bound
# at the pairs where the cheap bound is <= `rate_eps` keeps a valid whole-flight bound; those pairs add
# at most rate_eps * duration per building, and their share is reported (`far`). Pairs with d < 1, a
# singular S or a non-finite bound are always computed exactly. The initial term P(inside at t_0) is
# computed exactly for every building. Same units as `rice_entry_bound`.

RATE_EPS = 1e-18  # [1/s] cheap-bound rate below which a pair's exact Rice terms are not computed


def prism_surface_areas(prisms) -> np.ndarray:
    """(O,) surface area [m^2] of each geometry.Prism: two footprints plus the walls."""
    out = np.empty(len(prisms))
    for i, p in enumerate(prisms):
        v = np.asarray(p.footprint, float)
        w = np.roll(v, -1, axis=0)
        area = 0.5 * abs(float(np.sum(v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1])))
        perim = float(np.sum(np.hypot(*(w - v).T)))
        out[i] = 2.0 * area + perim * (float(p.z_max) - float(p.z_min))
    return out


def far_entry_rate_bound(center, cov, vel_mean, cov_pv, cov_vv, lo, hi, area, distance=None) -> np.ndarray:
    """(M, O) upper bound [1/s] of each building's entry rate per instant (the cheap bound in the
    section comment); +inf where it does not apply (d < 1, singular or non-finite moments).

    center (M,3) [m], cov (M,3,3) [m^2], vel_mean (M,3) [m/s], cov_pv (M,3,3) [m^2/s], cov_vv (M,3,3)
    [m^2/s^2]; lo, hi (O,3) [m] the buildings' axis-aligned bounding boxes; area (O,) [m^2];
    distance (M, O) [m], optional: a lower bound of the distance from each centre to each building
    used instead of the distance to its bounding box (e.g. max_k (a_k.m - b_k) over its unit-normal
    faces, which is <= the distance since a_k.z <= b_k on the building)."""
    m = np.asarray(center, float)
    S = np.asarray(cov, float)
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    C = np.asarray(cov_pv, float)
    W = np.asarray(cov_vv, float)
    lo = np.asarray(lo, float).reshape(-1, 3)
    hi = np.asarray(hi, float).reshape(-1, 3)
    M, O = len(m), len(lo)
    if M == 0 or O == 0:
        return np.zeros((M, O))
    sqrt_lmax, pref, a, kappa, ok = _instant_terms(S, C, W, np.asarray(vel_mean, float))
    dist = _distances(m, lo, hi, distance)
    out = np.empty((M, O))
    _far_bound_kernel(np.ascontiguousarray(dist), sqrt_lmax, np.asarray(area, float), pref, a, kappa, ok, out)
    return out


def _distances(m, lo, hi, distance):
    """(M, O) [m] >= 0: the given lower bounds of the centre-building distances, or the distances
    from each centre m (M,3) to each bounding box [lo, hi] (O,3)."""
    M, O = len(m), len(lo)
    if distance is None:
        gap = np.maximum(np.maximum(lo[None] - m[:, None], m[:, None] - hi[None]), 0.0)  # (M,O,3)
        return np.sqrt(np.sum(gap * gap, axis=2))
    dist = np.maximum(np.asarray(distance, float), 0.0)
    if dist.shape != (M, O):
        raise ValueError(f"distance must have shape {(M, O)}, got {dist.shape}")
    return np.ascontiguousarray(dist)


def _instant_terms(S, C, W, v):
    """Per instant the cheap bound's factors (section comment): (sqrt(lambda_max(S)), (2 pi)^-3/2
    det(S)^-1/2, |vbar| + sqrt(tr W), kappa, ok = S positive definite), S symmetrized (M,3,3)."""
    lam = np.linalg.eigvalsh(S)  # ascending
    M = len(S)
    out = np.empty((4, M))
    ok = np.empty(M, np.bool_)
    _instant_terms_kernel(np.ascontiguousarray(lam), np.ascontiguousarray(S), np.ascontiguousarray(C, float),
                          np.ascontiguousarray(W, float), np.ascontiguousarray(v, float), out, ok)
    return out[0], out[1], out[2], out[3], ok


@nb.njit(cache=True)
def _instant_terms_kernel(lam, S, C, W, v, out, ok):
    """`_instant_terms` per instant: det = prod(lambda) (1 where S is not positive definite), kappa^2 =
    tr(C^T S^-1 C) = tr(C^T adj(S) C) / det with adj(S) the symmetric adjugate."""
    for t in range(S.shape[0]):
        good = lam[t, 0] > 0.0
        ok[t] = good
        l0, l1, l2 = (lam[t, 0], lam[t, 1], lam[t, 2]) if good else (1.0, 1.0, 1.0)
        det = l0 * l1 * l2
        s00, s01, s02, s11, s12, s22 = S[t, 0, 0], S[t, 0, 1], S[t, 0, 2], S[t, 1, 1], S[t, 1, 2], S[t, 2, 2]
        adj = ((s11 * s22 - s12 * s12, s02 * s12 - s01 * s22, s01 * s12 - s02 * s11),
               (s02 * s12 - s01 * s22, s00 * s22 - s02 * s02, s01 * s02 - s00 * s12),
               (s01 * s12 - s02 * s11, s01 * s02 - s00 * s12, s00 * s11 - s01 * s01))
        k2 = 0.0
        for i in range(3):
            for j in range(3):
                k2 += C[t, i, j] * (adj[i][0] * C[t, 0, j] + adj[i][1] * C[t, 1, j] + adj[i][2] * C[t, 2, j])
        k2 /= det
        out[0, t] = math.sqrt(l2)
        out[1, t] = (2 * math.pi) ** -1.5 / math.sqrt(det)
        out[2, t] = (math.sqrt(v[t, 0] * v[t, 0] + v[t, 1] * v[t, 1] + v[t, 2] * v[t, 2])
                     + math.sqrt(max(W[t, 0, 0] + W[t, 1, 1] + W[t, 2, 2], 0.0)))
        out[3, t] = math.sqrt(max(k2, 0.0))


@nb.njit(cache=True, inline="always")
def _far_rate(dist, sqrt_lmax, area, pref, a, kappa, ok):
    """area pref (a + kappa d) exp(-d^2 / 2), d = dist / sqrt_lmax; +inf where ok is False, d < 1 or
    the value is not finite (one pair of `far_entry_rate_bound`)."""
    d = dist / sqrt_lmax
    h = -0.5 * d * d
    # exp underflows to exactly 0 below -745.2: skip the call (most pairs of a city are far)
    v = area * pref * (a + kappa * d) * (math.exp(h) if h > -746.0 else 0.0)
    return v if (ok and d >= 1.0 and math.isfinite(v)) else np.inf


@nb.njit(cache=True)
def _far_bound_kernel(dist, sqrt_lmax, area, pref, a, kappa, ok, out):
    """out[t, o] = `_far_rate` of every pair (the (M, O) part of far_entry_rate_bound, one pass
    without (M, O) temporaries)."""
    M, O = dist.shape
    for t in range(M):
        for o in range(O):
            out[t, o] = _far_rate(dist[t, o], sqrt_lmax[t], area[o], pref[t], a[t], kappa[t], ok[t])


@nb.njit(cache=True, inline="always")
def _ndtr(x):
    """Standard normal CDF, in scipy.special.ndtr's (cephes) form: 0.5 + 0.5 erf(x/sqrt 2) near 0,
    0.5 erfc(|x|/sqrt 2) (or 1 minus it) in the tails, so the tails keep their relative accuracy."""
    if math.isnan(x):
        return x
    t = x * 0.7071067811865476
    if abs(t) < 0.7071067811865476:
        return 0.5 + 0.5 * math.erf(t)
    y = 0.5 * math.erfc(abs(t))
    return 1.0 - y if t > 0 else y


@nb.njit(cache=True, inline="always")
def _neg_part(mu, sd):
    """(E[X^-], E[(X^-)^2]) for X ~ N(mu, sd^2): `risk._neg_part_moments` for one value."""
    if sd > 0:
        r = mu / sd
    else:
        r = -np.inf if mu < 0 else np.inf
    phi = math.exp(-0.5 * r * r) / math.sqrt(2 * math.pi) if math.isfinite(r) else 0.0
    cdf = _ndtr(-r)
    e1 = sd * phi - mu * cdf
    e2 = (mu * mu + sd * sd) * cdf - mu * sd * phi
    return max(e1, 0.0), max(e2, 0.0)


@nb.njit(cache=True)
def _pair_rate(m, S, v, C, W, A, b, f0, f1, gap, var, vs, dens, e2, flux):
    """The per-face Rice rate of `rice_entry_bound` [1/s] at one instant (m (3,), S, C, W (3,3), S and W
    symmetrized, v (3,)) and one obstacle (faces f0..f1-1 of A, b); `_rice_rate_pairs` for one pair,
    same formulas and cut-offs, ndtr as `_ndtr`. The remaining arguments are scratch of >= F floats."""
    F = f1 - f0
    top = 0.0
    for f in range(F):
        a0, a1, a2 = A[f0 + f, 0], A[f0 + f, 1], A[f0 + f, 2]
        gap[f] = b[f0 + f] - (a0 * m[0] + a1 * m[1] + a2 * m[2])
        q = 0.0
        c = 0.0
        w = 0.0
        for i in range(3):
            ai = A[f0 + f, i]
            q += ai * (S[i, 0] * a0 + S[i, 1] * a1 + S[i, 2] * a2)
            c += ai * (C[i, 0] * a0 + C[i, 1] * a1 + C[i, 2] * a2)
            w += ai * (W[i, 0] * a0 + W[i, 1] * a1 + W[i, 2] * a2)
        var[f] = q
        good = q > 1e-300
        vs[f] = q if good else 1.0
        dens[f] = math.exp(-0.5 * gap[f] * gap[f] / vs[f]) / math.sqrt(2 * math.pi * vs[f]) if good else 0.0
        e1 = 0.0
        e2[f] = 0.0
        if dens[f] > 0.0:
            mu_c = (a0 * v[0] + a1 * v[1] + a2 * v[2]) + c / vs[f] * gap[f]
            sd_c = math.sqrt(max(w - c * c / vs[f], 0.0))
            e1, e2[f] = _neg_part(mu_c, sd_c)
        flux[f] = e1 * dens[f]
        top = max(top, flux[f])
    total = 0.0
    for k in range(F):
        pA = 1.0
        if top > FLUX_FLOOR:  # P(the other faces hold | on face k), as the numpy form's rows
            zmin = np.inf
            ak0, ak1, ak2 = A[f0 + k, 0], A[f0 + k, 1], A[f0 + k, 2]
            sa0 = S[0, 0] * ak0 + S[0, 1] * ak1 + S[0, 2] * ak2
            sa1 = S[1, 0] * ak0 + S[1, 1] * ak1 + S[1, 2] * ak2
            sa2 = S[2, 0] * ak0 + S[2, 1] * ak1 + S[2, 2] * ak2
            for j in range(F):
                if j == k:
                    continue
                cjk = sa0 * A[f0 + j, 0] + sa1 * A[f0 + j, 1] + sa2 * A[f0 + j, 2]
                gj = gap[j] - cjk / vs[k] * gap[k]
                sj = math.sqrt(max(var[j] - cjk * cjk / vs[k], 0.0))
                z = gj / sj if sj > 0 else (np.inf if gj >= 0 else -np.inf)
                zmin = min(zmin, z)
            pA = _ndtr(zmin)
        total += min(flux[k], math.sqrt(e2[k] * pA) * dens[k])
    return total


@nb.njit(cache=True)
def _near_kernel(t, dist, sqrt_lmax, area, pref, a, kappa, ok, rate_eps, m, S, v, C, W, A, b, starts,
                 rate, integral, far):
    """rate[t, o]: the cheap bound where it is <= rate_eps, else the exact per-face rate (`_pair_rate`);
    integral[o], far[o]: the trapezoid integrals over t of rate and of its cheap-bound part. Returns
    the number of pairs computed exactly. One pass, no (M, O) temporaries."""
    M, O = dist.shape
    Fmax = 1
    for o in range(O):
        Fmax = max(Fmax, (starts[o + 1] if o + 1 < O else A.shape[0]) - starts[o])
    scratch = np.empty((6, Fmax))
    n_exact = 0
    for o in range(O):
        f0 = starts[o]
        f1 = starts[o + 1] if o + 1 < O else A.shape[0]
        prev = 0.0
        prev_cheap = 0.0
        acc = 0.0
        acc_far = 0.0
        for i in range(M):
            r = _far_rate(dist[i, o], sqrt_lmax[i], area[o], pref[i], a[i], kappa[i], ok[i])
            cheap = r
            if not r <= rate_eps:
                cheap = 0.0
                n_exact += 1
                r = _pair_rate(m[i], S[i], v[i], C[i], W[i], A, b, f0, f1, scratch[0], scratch[1], scratch[2],
                               scratch[3], scratch[4], scratch[5])
            rate[i, o] = r
            if i > 0:
                h = 0.5 * (t[i] - t[i - 1])
                acc += h * (r + prev)
                acc_far += h * (cheap + prev_cheap)
            prev = r
            prev_cheap = cheap
        integral[o] = acc
        far[o] = acc_far
    return n_exact


def _rice_rate_pairs(m, S, v, C, W, A, b):
    """The per-face Rice rate of `rice_entry_bound` (same formulas, same order of the cut-offs) for
    R (instant, obstacle) pairs: m (R,3), S (R,3,3) symmetrised, v (R,3), C (R,3,3), W (R,3,3)
    symmetrised, A (R,F,3), b (R,F) -> (R,) [1/s]. The vectorized numpy form, kept as the test oracle
    of the compiled per-pair `_pair_rate` that `rice_entry_bound_near` uses."""
    R, F, _ = A.shape
    gap = b - np.einsum("rfi,ri->rf", A, m)
    SA = np.einsum("rij,rfj->rfi", S, A)  # Sigma a_f
    var = np.sum(SA * A, axis=2)
    AA = (A[:, :, :, None] * A[:, :, None, :]).reshape(R, F, 9)
    cross = np.einsum("rfk,rk->rf", AA, C.reshape(R, 9))
    vv = np.einsum("rfk,rk->rf", AA, W.reshape(R, 9))
    ok = var > 1e-300
    vs = np.where(ok, var, 1.0)
    dens = np.where(ok, np.exp(-0.5 * gap * gap / vs) / np.sqrt(2 * math.pi * vs), 0.0)
    live = dens > 0.0
    e1 = np.zeros_like(dens)
    e2 = np.zeros_like(dens)
    mu_c = np.einsum("rfi,ri->rf", A, v)[live] + cross[live] / vs[live] * gap[live]
    sd_c = np.sqrt(np.maximum(vv[live] - cross[live] * cross[live] / vs[live], 0.0))
    e1[live], e2[live] = _neg_part_moments(mu_c, sd_c)
    flux = e1 * dens
    rows = np.flatnonzero(flux.max(axis=1) > FLUX_FLOOR)
    pA = np.ones_like(flux)
    if len(rows):
        SAr, gr, vr, varr = SA[rows], gap[rows], vs[rows], var[rows]
        cjk = np.einsum("rki,rji->rkj", SAr, A[rows])
        gap_j = gr[:, None, :] - cjk / vr[..., None] * gr[..., None]
        sd_j = np.sqrt(np.maximum(varr[:, None, :] - cjk * cjk / vr[..., None], 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            zj = np.where(sd_j > 0, gap_j / np.where(sd_j > 0, sd_j, 1.0), np.where(gap_j >= 0, np.inf, -np.inf))
        zj[:, np.arange(F), np.arange(F)] = np.inf
        pA[rows] = ndtr(zj.min(axis=2))
    flux = np.minimum(flux, np.sqrt(e2 * pA) * dens)
    return np.sum(flux, axis=1)


@dataclass(frozen=True)
class ObstacleRiskTables:
    """What `rice_entry_bound_near` needs of an obstacle set, built once (`risk_tables`):
    halfspaces, AABBs lo, hi (O,3) [m], surface areas (O,) [m^2] and the faces stacked."""

    halfspaces: list
    lo: np.ndarray
    hi: np.ndarray
    area: np.ndarray
    stacked: tuple = ()     # `risk.stack_halfspaces` of the halfspaces (empty without obstacles)


def risk_tables(prisms) -> ObstacleRiskTables:
    """ObstacleRiskTables of a sequence of geometry.Prism."""
    hs = obstacle_halfspaces(prisms)
    lo = np.array([[float(np.min(p.footprint[:, 0])), float(np.min(p.footprint[:, 1])), float(p.z_min)]
                   for p in prisms]).reshape(-1, 3)
    hi = np.array([[float(np.max(p.footprint[:, 0])), float(np.max(p.footprint[:, 1])), float(p.z_max)]
                   for p in prisms]).reshape(-1, 3)
    return ObstacleRiskTables(hs, lo, hi, prism_surface_areas(prisms), stack_halfspaces(hs) if hs else ())


@dataclass(frozen=True)
class NearEntryBound(EntryBound):
    """`rice_entry_bound_near`'s result: an EntryBound (its rate (M,O) [1/s] holds the cheap bound
    at the pairs not computed exactly) plus far (O,) the part of per_obstacle that comes from those
    pairs (<= rate_eps * duration each), n_exact (pairs computed exactly) and n_pairs (M * O)."""

    far: np.ndarray
    n_exact: int
    n_pairs: int


def rice_entry_bound_near(t, center, cov, vel_mean, cov_pv, cov_vv, tables: ObstacleRiskTables,
                          obstacle_names=None, rate_eps: float = RATE_EPS, distance=None) -> NearEntryBound:
    """`rice_entry_bound` with the exact per-face terms only at the pairs whose cheap bound exceeds
    rate_eps [1/s] (see the section comment); same inputs, plus the obstacle tables and optionally
    distance (M, O) [m], lower bounds of the centre-building distances (`far_entry_rate_bound`)."""
    t, m, S, v, C, W, M = _moment_inputs(t, center, cov, vel_mean, cov_pv, cov_vv)
    if not (rate_eps >= 0.0 and math.isfinite(rate_eps)):
        raise ValueError(f"rate_eps must be finite and >= 0, got {rate_eps}")
    hs = tables.halfspaces
    O = len(hs)
    names = tuple(obstacle_names) if obstacle_names is not None else tuple(f"obstacle{i}" for i in range(O))
    p0 = stacked_instant_probability(m[:1], S[:1], *tables.stacked)[0] if M and O else np.zeros(O)
    rate = np.zeros((M, O))
    integral = np.zeros(O)
    far = np.zeros(O)
    n_exact = 0
    if M and O:
        dist = _distances(m, tables.lo, tables.hi, distance)
        sqrt_lmax, pref, a, kappa, ok = _instant_terms(S, C, W, v)
        A, b, starts = tables.stacked
        n_exact = int(_near_kernel(t, dist, sqrt_lmax, np.asarray(tables.area, float), pref, a, kappa, ok,
                                   float(rate_eps), np.ascontiguousarray(m), np.ascontiguousarray(S),
                                   np.ascontiguousarray(v), np.ascontiguousarray(C), np.ascontiguousarray(W),
                                   A, b, starts, rate, integral, far))
    per = np.minimum(p0 + integral, 1.0)
    return NearEntryBound(per_obstacle=per, any=float(min(per.sum(), 1.0)), initial=p0, rate=rate,
                          obstacle_names=names, far=far, n_exact=n_exact, n_pairs=M * O)
