"""Space-time volumes that contain a probability tube: the unit of strategic deconfliction.

A tube (times t (M,) [s], centres (M,3) [m], position covariances (M,3,3) [m²], the β ellipsoid
(z − m)ᵀ Σ⁻¹ (z − m) ≤ c²) is cut into time segments. Each segment becomes one volume: a convex
horizontal polygon that contains the horizontal β-ellipse of every instant of the segment (the
projection of the ellipsoid onto x-y is the ellipse of the marginal covariance Σ_xy at the same
c), an altitude band [min(z − c σ_z), max(z + c σ_z)] and a time window [t_first, t_last] of its
instants. Consecutive segments share their boundary instant, so consecutive volumes overlap in
space and time. Frame: local, x east, y north, z up [m]; times relative to the plan's start [s].

Containment is by construction: the polygon is the intersection of k half-planes
u_jᵀx ≤ h(u_j) + margin, with h the support function of the union of the segment's ellipses,
h(u) = max_i (uᵀm_i + c·√(uᵀΣ_i u)), over k directions u_j evenly spaced in angle. Every
half-plane contains every ellipse (that is what the support function means), so their
intersection does; with k ≥ 8 evenly spaced directions it is a bounded convex k-gon, at most
1/cos(π/k) − 1 (2 % at k = 16, 0.5 % at k = 32) of the hull's local size larger than the convex
hull of the union. `margin` [m] pads polygon and altitude band (vehicle size, geodesy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TubeVolumes:
    """V volumes: t0, t1 (V,) [s]; z_lo, z_hi (V,) [m]; polygons: list of (K_v, 2) counter-clockwise
    convex vertices [m] (no repeated closing vertex)."""

    t0: np.ndarray
    t1: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray
    polygons: list

    def __len__(self) -> int:
        return int(self.t0.shape[0])


def support_polygon(center_xy: np.ndarray, cov_xy: np.ndarray, c: float, k: int = 32,
                    margin: float = 0.0) -> np.ndarray:
    """(k, 2) counter-clockwise vertices of the k-gon ∩_j {u_jᵀx ≤ h(u_j) + margin} that contains
    every ellipse {x : (x−m_i)ᵀ Σ_i⁻¹ (x−m_i) ≤ c²} of (M,2) centres and (M,2,2) covariances."""
    ang = 2 * np.pi * np.arange(k) / k
    u = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (k, 2)
    quad = np.einsum("ja,mab,jb->mj", u, cov_xy, u)  # uᵀΣu (M, k)
    h = np.max(center_xy @ u.T + c * np.sqrt(np.maximum(quad, 0.0)), axis=0) + margin  # (k,)
    # vertex j: the lines of directions j and j+1 meet
    u2, h2 = np.roll(u, -1, axis=0), np.roll(h, -1)
    det = u[:, 0] * u2[:, 1] - u[:, 1] * u2[:, 0]  # sin(2π/k) > 0
    x = (h * u2[:, 1] - h2 * u[:, 1]) / det
    y = (u[:, 0] * h2 - u2[:, 0] * h) / det
    return np.stack([x, y], axis=1)


def tube_volumes(t: np.ndarray, center: np.ndarray, cov: np.ndarray, c2: float, segment_s: float = 10.0,
                 margin: float = 1.0, k: int = 32) -> TubeVolumes:
    """Cut a tube into volumes of about `segment_s` [s]; see the module docstring."""
    t = np.asarray(t, float)
    M = len(t)
    if M == 0:
        return TubeVolumes(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), [])
    c = float(np.sqrt(c2))
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    sz = c * np.sqrt(np.maximum(cov[:, 2, 2], 0.0))
    zlo_i, zhi_i = center[:, 2] - sz, center[:, 2] + sz
    n_seg = max(1, int(np.ceil((t[-1] - t[0]) / segment_s - 1e-9)))
    edges = np.searchsorted(t, t[0] + segment_s * np.arange(n_seg + 1), side="left")
    edges[-1] = M - 1
    t0, t1, zl, zh, out = [], [], [], [], []
    for a, b in zip(edges[:-1], edges[1:]):
        b = max(int(b), int(a))
        sl = slice(int(a), b + 1)  # shares instant b with the next segment
        out.append(support_polygon(center[sl, :2], cov[sl, :2, :2], c, k, margin))
        t0.append(t[a])
        t1.append(t[b])
        zl.append(float(zlo_i[sl].min()) - margin)
        zh.append(float(zhi_i[sl].max()) + margin)
    return TubeVolumes(np.array(t0), np.array(t1), np.array(zl), np.array(zh), out)
