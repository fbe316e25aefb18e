"""Cross-check methods of the scan (NOT the verdict path): numpy box method and the OSQP oracle.

`_box_c2_numpy` is the face enumeration re-written in numpy in the box frame (27 patterns of each
coordinate free / at its lower / at its upper face, marginal covariance of the fixed ones);
`OsqpProjector` solves QP (7) iteratively. Tests and benchmarks compare the certified kernels
with them; neither carries a certificate.
"""

from __future__ import annotations

import io
from contextlib import redirect_stdout

import numpy as np

from ..geometry import Prism
from .kernels import TOL_REL
from .pack import regularize_cov

_PATTERNS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=float)
_SUBSETS = [(0,), (1,), (2,), (0, 1), (0, 2), (1, 2), (0, 1, 2)]
_PAT_SUBSET = np.array(
    [-1 if not np.any(p) else _SUBSETS.index(tuple(int(i) for i in np.flatnonzero(p))) for p in _PATTERNS]
)


def _box_c2_numpy(center: np.ndarray, cov: np.ndarray, prism: Prism) -> np.ndarray:
    """Exact c*^2 for a (rotated) box: box frame, 27 free/lower/upper patterns, batched in numpy."""
    cy, sy = np.cos(prism.box_yaw), np.sin(prism.box_yaw)
    R = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ml = (center - prism.box_center) @ R  # R^T (m - c)
    S = np.einsum("ji,njk,kl->nil", R, regularize_cov(cov), R)
    h = np.asarray(prism.box_half, dtype=float)
    n = len(ml)
    W = np.zeros((n, len(_SUBSETS), 3, 3))
    for s, F in enumerate(_SUBSETS):
        r, c = np.array(F)[:, None], np.array(F)[None, :]
        Ws = W[:, s]  # view
        Ws[:, r, c] = np.linalg.inv(S[:, r, c])
    pat = _PATTERNS[_PAT_SUBSET >= 0]  # (26,3)
    sub = _PAT_SUBSET[_PAT_SUBSET >= 0]
    mask = pat != 0
    y = (pat * h)[None] - ml[:, None, :]
    y = np.where(mask[None], y, 0.0)  # (n,26,3) displacement of the fixed coordinates
    u = np.einsum("npij,npj->npi", W[:, sub], y)  # Sigma_FF^{-1} y_F, padded
    val = np.sum(y * u, axis=2)
    z = ml[:, None, :] + np.einsum("nij,npj->npi", S, u)
    tol = TOL_REL * (1.0 + np.max(np.abs(ml), axis=1) + float(np.max(h)))
    feas = np.all(np.abs(z) <= h + tol[:, None, None], axis=2)
    out = np.min(np.where(feas, val, np.inf), axis=1)
    inside = np.all(np.abs(ml) <= h, axis=1)
    out[inside] = 0.0
    return out


# --------------------------------------------------------------------------------------------
# OSQP path
# --------------------------------------------------------------------------------------------


class _Null(io.TextIOBase):
    def write(self, s):  # noqa: D401 - swallow OSQP's polishing messages
        return len(s)


RETRY_ITER_FACTOR = 20  # an unconverged QP is solved once more, from where it stopped, with this many times max_iter


class OsqpProjector:
    """QP (7) for one prism with OSQP, set up once; `solve` updates q and P per ellipsoid.

    Coordinates relative to the prism's bounding-sphere centre; the objective is scaled by
    3/trace(Sigma^{-1}) (same minimiser). eps_abs = eps_rel = eps, polishing on; a QP that stops
    unconverged is continued (warm) with RETRY_ITER_FACTOR x max_iter before it counts as unsolved
    (NaN): seen on a 24-gon, Sigma of condition 44, 5,645 c^2 away. Centres inside the
    prism return 0 without a solve. OSQP writes polishing notes to Python's sys.stdout; `solve`
    swallows them by redirecting sys.stdout for the duration of the call (not thread-safe).
    """

    _PX_ROWS = (0, 0, 1, 0, 1, 2)
    _PX_COLS = (0, 1, 1, 2, 2, 2)

    def __init__(self, prism: Prism, eps: float = 1e-9, max_iter: int = 20000):
        import osqp
        import scipy.sparse as sp

        A, b = prism.halfspaces()
        self.prism = prism
        self.ref, _ = prism.bounding_sphere()
        self.A = A
        self.b = b - A @ self.ref
        P = sp.csc_matrix(
            (np.array([1.0, 0.0, 1.0, 0.0, 0.0, 1.0]), np.array([0, 0, 1, 0, 1, 2]), np.array([0, 1, 3, 6])),
            shape=(3, 3),
        )
        Ad = sp.csc_matrix(A)
        self.max_iter = int(max_iter)
        self._solver = osqp.OSQP()
        with redirect_stdout(_Null()):
            self._solver.setup(
                P,
                np.zeros(3),
                Ad,
                np.full(len(self.b), -np.inf),
                self.b,
                eps_abs=eps,
                eps_rel=eps,
                polishing=True,
                verbose=False,
                max_iter=max_iter,
            )

    def solve(self, center: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """c*^2 (N,), minimiser z (N,3) [m, world] and solved flags (N,) for centres (N,3), cov (N,3,3)."""
        center = np.atleast_2d(np.asarray(center, dtype=float))
        Q = np.linalg.inv(regularize_cov(np.asarray(cov, dtype=float).reshape(-1, 3, 3)))
        ml = center - self.ref
        n = len(ml)
        c2 = np.zeros(n)
        z = ml.copy()
        ok = np.ones(n, dtype=bool)
        inside = np.all(ml @ self.A.T <= self.b, axis=1)
        rows, cols = self._PX_ROWS, self._PX_COLS
        with redirect_stdout(_Null()):
            for i in np.flatnonzero(~inside):
                s = 3.0 / np.trace(Q[i])
                Ps = 2.0 * s * Q[i]
                self._solver.update(q=-Ps @ ml[i], Px=Ps[rows, cols])
                res = self._solver.solve(raise_error=False)
                if res.info.status_val != 1:  # ADMM can need more iterations (ill-conditioned Sigma, far)
                    self._solver.update_settings(max_iter=self.max_iter * RETRY_ITER_FACTOR)
                    res = self._solver.solve(raise_error=False)
                    self._solver.update_settings(max_iter=self.max_iter)
                if res.info.status_val != 1 or res.x is None or not np.all(np.isfinite(res.x)):
                    ok[i] = False
                    c2[i] = np.nan
                    continue
                z[i] = res.x
                dz = res.x - ml[i]
                c2[i] = float(dz @ Q[i] @ dz)
        return c2, z + self.ref, ok

