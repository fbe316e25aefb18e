"""Cheap per-building lower bounds of a tube's clearance, for screening many plans against a city.

For a tube of centres m_t (M,3) [m] and the scan's checked ellipsoids E_t = {z : (z - m_t)^T
S_t^-1 (z - m_t) <= c^2} (S_t the position covariance plus the scan's regularization reg_t I,
stages/scan REG_REL) and convex prisms with unit-normal faces a_k.z <= b_k, one compiled pass
gives per building o:
* sep[t, o] = max_k (a_k.m_t - b_k): a lower bound of the distance from m_t to the building
  (<= 0 inside it);
* lb[o] = min_t max_k (a_k.m_t - b_k - c sqrt(a_k^T S_t a_k)): a lower bound of the building's
  signed clearance from the tube. For z in E_t, a_k.z >= a_k.m_t - c sqrt(a_k^T S_t a_k) (the
  support function of the ellipsoid), and dist(z, building) >= max_k (a_k.z - b_k), so
  min_{z in E_t} max_k (a_k.z - b_k) >= max_k min_{z in E_t} (a_k.z - b_k). Tighter than the
  bounding-ball bound sep - r_t (r_t the largest semi-axis) wherever the ellipsoid is thin
  towards the building (on 200 plans of the city's day, measured once with a script outside the
  repository: 1.0 building per plan has lb below the smallest clearance, 1.8 with the ball bound).
The support term is rounded up (x (1 + 1e-9) + 1e-9 m). Units: metres. Frame: local, z up.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .pack import regularization


@nb.njit(cache=True)
def _support_gap(A, b, f0, f1, center, cov, reg, c2, t):
    """max_k (a_k.m_t - b_k - c sqrt(a_k^T S_t a_k)) over faces f0..f1-1 (the support term rounded up)."""
    x = center[t, 0]
    y = center[t, 1]
    z = center[t, 2]
    best = -np.inf
    for k in range(f0, f1):
        a0 = A[k, 0]
        a1 = A[k, 1]
        a2 = A[k, 2]
        q = (a0 * (cov[t, 0, 0] * a0 + cov[t, 0, 1] * a1 + cov[t, 0, 2] * a2)
             + a1 * (cov[t, 1, 0] * a0 + cov[t, 1, 1] * a1 + cov[t, 1, 2] * a2)
             + a2 * (cov[t, 2, 0] * a0 + cov[t, 2, 1] * a1 + cov[t, 2, 2] * a2))
        h = math.sqrt(c2 * (max(q, 0.0) + reg[t])) * (1.0 + 1e-9) + 1e-9
        g = a0 * x + a1 * y + a2 * z - b[k] - h
        if g > best:
            best = g
    return best


@nb.njit(cache=True)
def _bounds_kernel(A, b, starts, center, cov, reg, c2, radius, sep, lb):
    """Per building: sep at every instant (one pass), then the support bound first at the instant
    of the smallest ball bound sep - r_t, then only where sep - r_t (a lower bound of the support
    bound, r_t >= the support term) is below the smallest support bound found so far."""
    O = starts.shape[0]
    M = center.shape[0]
    for o in range(O):
        f0 = starts[o]
        f1 = starts[o + 1] if o + 1 < O else A.shape[0]
        best_ball = np.inf
        t_best = 0
        for t in range(M):
            x = center[t, 0]
            y = center[t, 1]
            z = center[t, 2]
            s = -np.inf
            for k in range(f0, f1):
                g = A[k, 0] * x + A[k, 1] * y + A[k, 2] * z - b[k]
                if g > s:
                    s = g
            sep[t, o] = s
            if s - radius[t] < best_ball:
                best_ball = s - radius[t]
                t_best = t
        lbo = _support_gap(A, b, f0, f1, center, cov, reg, c2, t_best)
        for t in range(M):
            if t != t_best and sep[t, o] - radius[t] < lbo:
                g = _support_gap(A, b, f0, f1, center, cov, reg, c2, t)
                if g < lbo:
                    lbo = g
        lb[o] = lbo


def tube_radius(tube) -> np.ndarray:
    """(M,) radius [m] of each checked ellipsoid's bounding sphere (regularized covariance) of a
    tube.TubeResult: sqrt(largest semi-axis^2 + c^2 eps)."""
    if not len(tube.t):
        return np.zeros(0)
    return np.sqrt(np.max(tube.semi_axes, axis=1) ** 2 + tube.c2 * regularization(tube.cov))


def tube_bounds(tube, A: np.ndarray, b: np.ndarray, starts: np.ndarray):
    """(sep (M, O), lb (O,)) [m] of the module docstring for a tube.TubeResult against obstacles
    whose unit-normal faces a_k.z <= b_k are stacked as `risk.stack_halfspaces` gives them: A (F,3),
    b (F,), obstacle o's faces from starts[o] (O,). The scan's own regularization and bounding
    spheres (rounded up), so lb never exceeds the certified scan's clearance."""
    center = np.ascontiguousarray(tube.center, float)
    starts = np.ascontiguousarray(starts, np.int64)
    M, O = len(center), len(starts)
    sep = np.empty((M, O))
    lb = np.full(O, np.inf)
    if M and O:
        cov = np.ascontiguousarray(tube.cov, float)
        radius = tube_radius(tube) * (1.0 + 1e-9) + 1e-9
        _bounds_kernel(np.ascontiguousarray(A, float), np.ascontiguousarray(b, float), starts, center, cov,
                       regularization(cov), float(tube.c2), radius, sep, lb)
    return sep, lb
