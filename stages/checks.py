"""Numerical-fault checks shared by every stage: finiteness and positive semi-definiteness.

A stage output that is NaN/inf, or a covariance that is genuinely indefinite, makes every later
number meaningless, so it must stop the run with the stage and the time it happened
(`NumericalFault`; the pipeline maps it to exit code 3). Rounding-level negative eigenvalues of
a covariance are not faults: a matrix counts as positive semi-definite when its smallest
eigenvalue is >= -PSD_REL_TOL * (largest |eigenvalue|), ONE tolerance used by the evaluator and by
the tube (which clips what passes to exactly PSD, so the scan always sees a PSD matrix plus its
tiny regularisation).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

PSD_REL_TOL = 1e-9  # smallest eigenvalue may be >= -PSD_REL_TOL * max |eigenvalue| (rounding level)

# The full LC covariance is PSD by construction (discrete P+ = Phi P Phi^T + Q_d, stages/lc.py):
# the same relative tolerance as the position block applies to it.
LC_FULL_REL_TOL = PSD_REL_TOL


class NumericalFault(Exception):
    """A numerical fault in stage `stage` at simulation time `t` [s] (nan if unknown): `what` happened."""

    def __init__(self, stage: str, t: float, what: str):
        self.stage = str(stage)
        self.t = float(t)
        self.what = str(what)
        super().__init__(self.message)

    @property
    def message(self) -> str:
        """`what` with the time, e.g. 'the covariance became NaN/inf at t = 3.100 s'."""
        return f"{self.what} at t = {self.t:.3f} s" if np.isfinite(self.t) else self.what


def first_nonfinite(values: np.ndarray) -> int:
    """Index of the first row (leading axis) holding a NaN/inf, or -1."""
    v = np.asarray(values)
    bad = ~np.all(np.isfinite(v.reshape(v.shape[0], -1)), axis=1) if v.shape[0] else np.zeros(0, bool)
    return int(np.argmax(bad)) if bad.any() else -1


def check_finite(stage: str, t: np.ndarray, values: np.ndarray, what: str) -> None:
    """Raise NumericalFault(stage, t[k], f"{what} became NaN/inf") at the first non-finite row k."""
    k = first_nonfinite(values)
    if k >= 0:
        raise NumericalFault(stage, float(np.asarray(t)[k]), f"{what} became NaN/inf")


def psd_violation(eigenvalues: np.ndarray, rel_tol: float = PSD_REL_TOL) -> np.ndarray:
    """(N,) bool: matrices whose ascending eigenvalues (N, n) have min < -rel_tol * max |eigenvalue|.

    Relative to the matrix's own largest eigenvalue, so it is scale-free (m^2 or mm^2 alike) and a
    zero matrix passes; an all-negative matrix (e.g. -I) fails."""
    w = np.asarray(eigenvalues, dtype=float)
    scale = np.abs(w).max(axis=-1) if w.shape[-1] else np.zeros(w.shape[:-1])
    return w[..., 0] < -rel_tol * scale


def check_psd(stage: str, t: np.ndarray, P: np.ndarray, what: str = "the covariance",
              rel_tol: float = PSD_REL_TOL) -> None:
    """Raise NumericalFault at the first time whose symmetric matrix P[k] (N, n, n) is indefinite
    beyond `rel_tol` (see `psd_violation`). P must be finite (check that first)."""
    P = np.asarray(P, dtype=float)
    if P.shape[0] == 0:
        return
    if P.ndim == 3 and P.shape[1] == P.shape[2] and bool(_psd_fast_kernel(np.ascontiguousarray(P), float(rel_tol))):
        return  # the kernel symmetrizes as it reads: no (N, n, n) temporaries on the common path
    S = 0.5 * (P + np.swapaxes(P, -1, -2))
    w = np.linalg.eigvalsh(S)
    bad = psd_violation(w, rel_tol)
    if bad.any():
        k = int(np.argmax(bad))
        raise NumericalFault(stage, float(np.asarray(t)[k]),
                             f"{what} lost positive semi-definiteness (eigenvalue {w[k, 0]:.3e}, "
                             f"largest {np.abs(w[k]).max():.3e})")


@nb.njit(cache=True)
def _psd_fast_kernel(S, rel_tol):
    """True if the symmetric part (S + S^T)/2 of every S[k] (formed as read) certainly passes
    `psd_violation`; False means: decide exactly with eigvalsh. Sound: diag <= lambda_max, so a
    Cholesky factor of the matrix + rel_tol*max(diag)*I proves lambda_min > -rel_tol*max(diag) >=
    -rel_tol*max|eigenvalue|; a symmetric matrix with a zero diagonal is PSD only if it is zero.
    Unpivoted Cholesky in a scratch (lower triangle, row by row), False at the first non-positive
    (or NaN) pivot. `python -m bench kernels` times it against the batched LAPACK form it replaced
    (16,700 9x9 matrices: 3.0 vs 13.2 ms; check_psd had been ~40 % of a 10 km plan's evaluation)."""
    N, n, _ = S.shape
    L = np.empty((n, n))
    for k in range(N):
        d = -np.inf
        for i in range(n):
            d = max(d, S[k, i, i])
        if not d > 0.0:
            if d < 0.0 or d != d:
                return False
            for i in range(n):
                for j in range(n):
                    if 0.5 * (S[k, i, j] + S[k, j, i]) != 0.0:
                        return False
            continue
        shift = rel_tol * d
        for i in range(n):
            for j in range(i + 1):
                acc = 0.5 * (S[k, i, j] + S[k, j, i]) + (shift if i == j else 0.0)
                for q in range(j):
                    acc -= L[i, q] * L[j, q]
                if i == j:
                    if not acc > 0.0:
                        return False
                    L[i, i] = math.sqrt(acc)
                else:
                    L[i, j] = acc / L[j, j]
    return True
