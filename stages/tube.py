"""Probability tube: the beta-confidence ellipsoids of the position along a trajectory (paper eq. 6).

At each checked time the vehicle lies, with probability beta, inside
    E(t) = {w in R^3 : (w - m(t))^T Sigma(t)^{-1} (w - m(t)) <= c^2},
where c^2 is the beta-quantile of the chi-square distribution with 3 degrees of freedom.
Units: metres, seconds; covariances in m^2.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from .checks import PSD_REL_TOL, psd_violation


def beta_c2(beta: float, dof: int = 3) -> float:
    """c^2 such that a chi-square(dof) variable is <= c^2 with probability beta (16.2662 for 0.999, 3)."""
    return _beta_c2(float(beta), dof)


@functools.lru_cache(maxsize=256)
def _beta_c2(beta: float, dof) -> float:
    """beta_c2, memoized (scipy's ppf costs ~0.2 ms a call, paid per plan by batch screening)."""
    if not 0.0 < beta < 1.0:
        raise ValueError(f"beta must lie in (0, 1), got {beta}")
    if int(dof) != dof or dof < 1:
        raise ValueError(f"dof must be a positive integer, got {dof}")
    return float(chi2.ppf(beta, int(dof)))


@dataclass(frozen=True)
class TubeResult:
    """The checked ellipsoids of a trajectory, M of them.

    t (M,) [s]; center (M,3) [m]; cov (M,3,3) [m^2] symmetrised position covariance (PSD: see
    compute_tube); semi_axes (M,3) [m] = c*sqrt(eigenvalues), ascending; rotation (M,3,3) eigenvector columns
    (det +1), so the ellipsoid is center + rotation @ diag(semi_axes) @ unit ball; c2 = c^2; beta;
    index (M,) the sample indices of the input trajectory that were kept. quat_wxyz (M,4): the
    rotation as a unit quaternion (w >= 0), computed on first use (only the recording and the
    viewer need it; batch screening never does).
    """

    t: np.ndarray
    center: np.ndarray
    cov: np.ndarray
    semi_axes: np.ndarray
    rotation: np.ndarray
    c2: float
    beta: float
    index: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @functools.cached_property
    def quat_wxyz(self) -> np.ndarray:
        return rotation_to_quat_wxyz(self.rotation)


def rotation_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (...,4) [w,x,y,z], w >= 0, of proper rotation matrices R (...,3,3)."""
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = m00 + m11 + m22
    # Shepperd: pick the largest of 4 candidates for numerical stability.
    cand = np.stack([tr, m00, m11, m22], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((R.shape[0], 4))
    s = np.sqrt(np.maximum(1.0 + 2.0 * cand[np.arange(len(k)), k] - tr, 0.0)) * 2.0  # = 4*|q_k|
    r21_12 = R[:, 2, 1] - R[:, 1, 2]
    r02_20 = R[:, 0, 2] - R[:, 2, 0]
    r10_01 = R[:, 1, 0] - R[:, 0, 1]
    r01_10 = R[:, 0, 1] + R[:, 1, 0]
    r02p20 = R[:, 0, 2] + R[:, 2, 0]
    r12_21 = R[:, 1, 2] + R[:, 2, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        q0 = np.stack([0.25 * s, r21_12 / s, r02_20 / s, r10_01 / s], axis=1)
        q1 = np.stack([r21_12 / s, 0.25 * s, r01_10 / s, r02p20 / s], axis=1)
        q2 = np.stack([r02_20 / s, r01_10 / s, 0.25 * s, r12_21 / s], axis=1)
        q3 = np.stack([r10_01 / s, r02p20 / s, r12_21 / s, 0.25 * s], axis=1)
    q = np.choose(k[:, None], [q0, q1, q2, q3])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1.0
    return q.reshape(shape + (4,))


def covering_indices(mean: np.ndarray, cov: np.ndarray, c2: float, check_every: int) -> np.ndarray:
    """The samples a tube checks: every `check_every`-th and the last, plus every sample between
    two consecutive checked ones whose ellipsoids do not cover the straight segment between their
    centres (|m_b - m_a| > r_a + r_b, r the smallest semi-axis c sqrt(lambda_min)).

    Why: a coarse `scan.check_interval` at speed puts checked ellipsoids tens of metres apart, and a
    wall between two of them was never tested (a 1 mm wall across a 40 m/s flight checked every
    4 s came out clear). Where consecutive balls of radius r_a, r_b cover the segment, an obstacle
    that crosses it meets one of the two ellipsoids; elsewhere the check falls back to every
    sample there (the propagation's own resolution, the paper's). With check_every = 1 this is
    every sample, unchanged."""
    n = mean.shape[0]
    idx = np.arange(0, n, check_every)
    if idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    if check_every == 1 or len(idx) < 2:
        return idx
    lam = np.linalg.eigvalsh(0.5 * (cov[idx] + np.swapaxes(cov[idx], 1, 2)))[:, 0]
    r = np.sqrt(c2 * np.maximum(lam, 0.0))
    gap = np.linalg.norm(np.diff(mean[idx], axis=0), axis=1) > r[:-1] + r[1:]
    if not np.any(gap):
        return idx
    fill = [np.arange(idx[j] + 1, idx[j + 1]) for j in np.flatnonzero(gap)]
    return np.unique(np.concatenate([idx, *fill]))


def compute_tube(
    t: np.ndarray,
    position_mean: np.ndarray,
    position_cov: np.ndarray,
    beta: float,
    check_every: int = 1,
) -> TubeResult:
    """beta-ellipsoids at every `check_every`-th sample (the last sample always included), and at
    every sample between two checked ones that leave a gap (`covering_indices`).

    t (N,) [s], position_mean (N,3) [m], position_cov (N,3,3) [m^2]. A zero covariance (t=0 with
    a known initial state) gives semi-axes 0 and the identity rotation. Rounding-level negative
    eigenvalues (>= -PSD_REL_TOL * largest |eigenvalue|, `checks.psd_violation`) are clipped to 0,
    in the semi-axes and in the stored `cov` (rebuilt from the clipped eigenvalues, so the scan sees
    a PSD matrix); more negative ones raise ValueError.
    """
    t = np.asarray(t, dtype=float)
    mean = np.asarray(position_mean, dtype=float)
    cov = np.asarray(position_cov, dtype=float)
    n = t.shape[0] if t.ndim == 1 else -1
    if t.ndim != 1 or n < 1:
        raise ValueError("t must be a non-empty 1-D array")
    if mean.shape != (n, 3):
        raise ValueError(f"position_mean must have shape ({n}, 3), got {mean.shape}")
    if cov.shape != (n, 3, 3):
        raise ValueError(f"position_cov must have shape ({n}, 3, 3), got {cov.shape}")
    if int(check_every) != check_every or check_every < 1:
        raise ValueError(f"check_every must be a positive integer, got {check_every}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise ValueError("tube inputs must be finite")
    c2 = beta_c2(beta, 3)

    idx = covering_indices(mean, cov, c2, int(check_every))
    S = cov[idx]
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    w, V = np.linalg.eigh(S)  # ascending eigenvalues, orthonormal eigenvector columns
    bad = np.flatnonzero(psd_violation(w, PSD_REL_TOL))
    if len(bad):
        raise ValueError(f"position_cov[{idx[bad[0]]}] is not positive semidefinite (eigenvalue {w[bad[0], 0]:.3g} m^2, "
                         f"largest {np.abs(w[bad[0]]).max():.3g} m^2)")
    neg = np.flatnonzero(w[:, 0] < 0.0)
    w = np.maximum(w, 0.0)
    if len(neg):  # rounding-level negatives: store the clipped (exactly PSD) matrix the scan will use
        S[neg] = np.einsum("nij,nj,nkj->nik", V[neg], w[neg], V[neg])
        S[neg] = 0.5 * (S[neg] + np.swapaxes(S[neg], 1, 2))
    V = V.copy()
    flip = np.linalg.det(V) < 0
    V[flip, :, 2] *= -1.0
    semi = np.sqrt(c2) * np.sqrt(w)
    return TubeResult(
        t=t[idx].copy(),
        center=mean[idx].copy(),
        cov=S,
        semi_axes=semi,
        rotation=V,
        c2=c2,
        beta=float(beta),
        index=idx,
    )


def ground_violation(tube: TubeResult, window) -> tuple[float, float] | None:
    """(first, last) checked time [s] within `window` (`trajectory.GroundWindow`: t0, t1 [s] and
    the ground level [m], 0 if absent) at which the beta-ellipsoid reaches below the ground (its
    lowest point, centre_z - c sqrt(Sigma_zz), below the level; z up), or None. The ground is the
    one obstacle no scenario lists."""
    t = np.asarray(tube.t, float)
    level = float(window[2]) if len(window) > 2 else 0.0
    low = tube.center[:, 2] - np.sqrt(tube.c2 * np.maximum(tube.cov[:, 2, 2], 0.0))
    bad = np.flatnonzero((low < level) & (t >= window[0] - 1e-9) & (t <= window[1] + 1e-9))
    if not len(bad):
        return None
    return float(t[bad[0]]), float(t[bad[-1]])
