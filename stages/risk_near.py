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
    lam = np.linalg.eigvalsh(S)  # ascending
    ok = lam[:, 0] > 0.0
    lam_safe = np.where(ok[:, None], lam, 1.0)
    det = np.prod(lam_safe, axis=1)
    # kappa^2 = tr(C^T S^-1 C) = tr(C^T adj(S) C) / det(S), adj(S) the (symmetric) adjugate
    s00, s01, s02, s11, s12, s22 = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2], S[:, 1, 1], S[:, 1, 2], S[:, 2, 2]
    adj = np.empty_like(S)
    adj[:, 0, 0] = s11 * s22 - s12 * s12
    adj[:, 1, 1] = s00 * s22 - s02 * s02
    adj[:, 2, 2] = s00 * s11 - s01 * s01
    adj[:, 0, 1] = adj[:, 1, 0] = s02 * s12 - s01 * s22
    adj[:, 0, 2] = adj[:, 2, 0] = s01 * s12 - s02 * s11
    adj[:, 1, 2] = adj[:, 2, 1] = s01 * s02 - s00 * s12
    k2 = np.sum(C * (adj @ C), axis=(1, 2)) / det  # tr(C^T adj C)
    kappa = np.sqrt(np.maximum(k2, 0.0))
    a = np.linalg.norm(np.asarray(vel_mean, float), axis=1) + np.sqrt(np.maximum(np.trace(W, axis1=1, axis2=2), 0.0))
    pref = (2 * math.pi) ** -1.5 / np.sqrt(det)
    if distance is None:
        gap = np.maximum(np.maximum(lo[None] - m[:, None], m[:, None] - hi[None]), 0.0)  # (M,O,3)
        dist = np.sqrt(np.sum(gap * gap, axis=2))
    else:
        dist = np.maximum(np.asarray(distance, float), 0.0)
        if dist.shape != (M, O):
            raise ValueError(f"distance must have shape {(M, O)}, got {dist.shape}")
    out = np.empty((M, O))
    _far_bound_kernel(np.ascontiguousarray(dist), np.sqrt(lam_safe[:, 2]), np.asarray(area, float), pref, a,
                      kappa, ok, out)
    return out


@nb.njit(cache=True)
def _far_bound_kernel(dist, sqrt_lmax, area, pref, a, kappa, ok, out):
    """out[t, o] = area_o pref_t (a_t + kappa_t d) exp(-d^2 / 2), d = dist[t, o] / sqrt_lmax_t; +inf
    where ok_t is False, d < 1 or the value is not finite (the (M, O) part of far_entry_rate_bound,
    one pass without (M, O) temporaries)."""
    M, O = dist.shape
    for t in range(M):
        for o in range(O):
            d = dist[t, o] / sqrt_lmax[t]
            h = -0.5 * d * d
            # exp underflows to exactly 0 below -745.2: skip the call (most pairs of a city are far)
            v = area[o] * pref[t] * (a[t] + kappa[t] * d) * (math.exp(h) if h > -746.0 else 0.0)
            out[t, o] = v if (ok[t] and d >= 1.0 and math.isfinite(v)) else np.inf


def _stack_faces(halfspaces):
    """Per face count F: (obstacle indices, A (G,F,3), b (G,F)) -- computed once per obstacle set."""
    groups: dict[int, list[int]] = {}
    for o, (_, b) in enumerate(halfspaces):
        groups.setdefault(np.asarray(b).size, []).append(o)
    out = {}
    for F, members in groups.items():
        A = np.stack([np.asarray(halfspaces[o][0], float).reshape(F, 3) for o in members])
        b = np.stack([np.asarray(halfspaces[o][1], float).reshape(F) for o in members])
        out[F] = (np.asarray(members, np.int64), A, b)
    return out


def _rice_rate_pairs(m, S, v, C, W, A, b):
    """The per-face Rice rate of `rice_entry_bound` (same formulas, same order of the cut-offs) for
    R (instant, obstacle) pairs: m (R,3), S (R,3,3) symmetrised, v (R,3), C (R,3,3), W (R,3,3)
    symmetrised, A (R,F,3), b (R,F) -> (R,) [1/s]."""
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
    halfspaces, the faces stacked per face count, AABBs lo, hi (O,3) [m], surface areas (O,) [m^2]."""

    halfspaces: list
    faces: dict
    lo: np.ndarray
    hi: np.ndarray
    area: np.ndarray
    face_count: np.ndarray  # (O,) faces of each obstacle (its key in `faces`)
    group_pos: np.ndarray   # (O,) its row in that group's stacked A, b
    stacked: tuple = ()     # `risk.stack_halfspaces` of the halfspaces (empty without obstacles)


def risk_tables(prisms) -> ObstacleRiskTables:
    """ObstacleRiskTables of a sequence of geometry.Prism."""
    hs = obstacle_halfspaces(prisms)
    lo = np.array([[float(np.min(p.footprint[:, 0])), float(np.min(p.footprint[:, 1])), float(p.z_min)]
                   for p in prisms]).reshape(-1, 3)
    hi = np.array([[float(np.max(p.footprint[:, 0])), float(np.max(p.footprint[:, 1])), float(p.z_max)]
                   for p in prisms]).reshape(-1, 3)
    faces = _stack_faces(hs)
    fc = np.zeros(len(hs), np.int64)
    gp = np.zeros(len(hs), np.int64)
    for F, (members, _, _) in faces.items():
        fc[members] = F
        gp[members] = np.arange(len(members))
    return ObstacleRiskTables(hs, faces, lo, hi, prism_surface_areas(prisms), fc, gp,
                              stack_halfspaces(hs) if hs else ())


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
    cheap = far_entry_rate_bound(m, S, v, C, W, tables.lo, tables.hi, tables.area, distance)
    exact = ~(cheap <= rate_eps)
    rate = np.where(exact, 0.0, cheap)
    n_exact = int(exact.sum())
    if n_exact:
        ei, eo = np.nonzero(exact)
        fc = tables.face_count[eo]
        for F, (members, A, b) in tables.faces.items():
            sel = fc == F
            if not sel.any():
                continue
            mi, o = ei[sel], eo[sel]
            gi = tables.group_pos[o]
            rate[mi, o] = _rice_rate_pairs(m[mi], S[mi], v[mi], C[mi], W[mi], A[gi], b[gi])
    dt = np.diff(t)[:, None]
    if M > 1:
        integral = np.sum(0.5 * dt * (rate[1:] + rate[:-1]), axis=0)
        cheap_part = np.where(exact, 0.0, rate)
        far = np.sum(0.5 * dt * (cheap_part[1:] + cheap_part[:-1]), axis=0)
    else:
        integral = far = np.zeros(O)
    per = np.minimum(p0 + integral, 1.0)
    return NearEntryBound(per_obstacle=per, any=float(min(per.sum(), 1.0)), initial=p0, rate=rate,
                          obstacle_names=names, far=far, n_exact=n_exact, n_pairs=M * O)
