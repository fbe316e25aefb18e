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
from dataclasses import dataclass

import numba as nb
import numpy as np


@dataclass(frozen=True)
class PrismTables:
    """The stacked unit-normal faces of an obstacle set: A (F,3), b (F,) [m], face_first (O,),
    face_count (O,)."""

    A: np.ndarray
    b: np.ndarray
    face_first: np.ndarray
    face_count: np.ndarray

    def __len__(self) -> int:
        return int(self.face_first.shape[0])


def prism_tables(prisms) -> PrismTables:
    """PrismTables of a sequence of geometry.Prism (Prism.halfspaces: rows unit normals)."""
    hs = [p.halfspaces() for p in prisms]
    count = np.array([len(bb) for _, bb in hs], np.int64)
    return PrismTables(
        A=np.ascontiguousarray(np.concatenate([a for a, _ in hs]) if hs else np.zeros((0, 3)), float),
        b=np.ascontiguousarray(np.concatenate([bb for _, bb in hs]) if hs else np.zeros(0), float),
        face_first=(np.concatenate([[0], np.cumsum(count)[:-1]]) if hs else np.zeros(0)).astype(np.int64),
        face_count=count,
    )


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
def _bounds_kernel(A, b, face_first, face_count, center, cov, reg, c2, radius, sep, lb):
    """Per building: sep at every instant (one pass), then the support bound first at the instant
    of the smallest ball bound sep - r_t, then only where sep - r_t (a lower bound of the support
    bound, r_t >= the support term) is below the smallest support bound found so far."""
    O = face_first.shape[0]
    M = center.shape[0]
    for o in range(O):
        f0 = face_first[o]
        f1 = f0 + face_count[o]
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


def tube_bounds(center: np.ndarray, cov: np.ndarray, c2: float, reg: np.ndarray, radius: np.ndarray,
                tables: PrismTables):
    """(sep (M, O), lb (O,)) [m] of the module docstring. center (M,3) [m], cov (M,3,3) [m^2]
    symmetric PSD, c2 the ellipsoid scale c^2, reg (M,) [m^2] the regularization added to cov's
    diagonal, radius (M,) [m] a ball around each centre containing its ellipsoid (prunes times)."""
    center = np.ascontiguousarray(center, float)
    M, O = len(center), len(tables)
    sep = np.empty((M, O))
    lb = np.full(O, np.inf)
    if M and O:
        _bounds_kernel(tables.A, tables.b, tables.face_first, tables.face_count, center,
                       np.ascontiguousarray(cov, float), np.ascontiguousarray(reg, float), float(c2),
                       np.ascontiguousarray(radius, float), sep, lb)
    return sep, lb
