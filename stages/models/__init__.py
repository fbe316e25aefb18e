"""Vehicle models behind one interface shared by the nominal simulation, LC and Monte Carlo.

Each model module provides `evaluate(x, ref, n, p, xdot, want_jac, A, B)` (compiled): the state
derivative f(X, X_des(t), n, theta) and, on request, its analytic Jacobians A = df/dX and
B = df/dn. f is affine in the noise n, so Euler-Maruyama with n = xi / sqrt(dt) uses the very same
function. `model_eval` dispatches on an integer model id, because numba cannot cache kernels that
take functions as arguments; every compiled kernel in sutm calls `model_eval`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numba as nb
import numpy as np

from . import fixedwing, quadrotor

QUADROTOR = 0
FIXED_WING = 1
N_REF = 9  # reference vector: r_des (3) [m], r_des' (3) [m/s], r_des'' (3) [m/s^2]


JAC_WORK_SHAPE = (fixedwing.N_SLOT, 17)  # scratch for model_jac (the fixed-wing's gradient slots)


@nb.njit(cache=True, inline="always")
def model_eval(model_id, x, ref, n, p, xdot, want_jac, A, B):
    """Dispatch to the model's compiled f (and Jacobians if want_jac; then scratch is allocated)."""
    if model_id == QUADROTOR:
        quadrotor.evaluate(x, ref, n, p, xdot, want_jac, A, B, A)
    elif want_jac:
        fixedwing.evaluate(x, ref, n, p, xdot, True, A, B, np.empty(JAC_WORK_SHAPE))
    else:
        fixedwing.evaluate(x, ref, n, p, xdot, False, A, B, A)


@nb.njit(cache=True, inline="always")
def model_jac(model_id, x, ref, n, p, xdot, A, B, work):
    """f and its Jacobians with caller-provided scratch `work` (JAC_WORK_SHAPE): allocation-free."""
    if model_id == QUADROTOR:
        quadrotor.evaluate(x, ref, n, p, xdot, True, A, B, work)
    else:
        fixedwing.evaluate(x, ref, n, p, xdot, True, A, B, work)


@dataclass(frozen=True)
class VehicleModel:
    """Static description of a model: sizes, names, units and where position lives in X."""

    model_id: int
    name: str
    n_state: int
    n_noise: int
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    noise_names: tuple[str, ...]
    position_index: tuple[int, int, int]
    initial_state: Callable[[np.ndarray, np.ndarray], np.ndarray]

    def f(self, x, ref, n, p) -> np.ndarray:
        """f(X, ref, n) for one state (convenience, not for hot loops)."""
        xdot = np.empty(self.n_state)
        dummy = np.empty((1, 1))
        model_eval(self.model_id, np.ascontiguousarray(x, float), np.ascontiguousarray(ref, float),
                   np.ascontiguousarray(n, float), p, xdot, False, dummy, dummy)
        return xdot

    def jacobians(self, x, ref, p, n=None) -> tuple[np.ndarray, np.ndarray]:
        """Analytic (df/dX, df/dn) at (x, ref, n); n defaults to zero noise."""
        xdot = np.empty(self.n_state)
        A = np.empty((self.n_state, self.n_state))
        B = np.empty((self.n_state, self.n_noise))
        nn = np.zeros(self.n_noise) if n is None else np.ascontiguousarray(n, float)
        model_eval(self.model_id, np.ascontiguousarray(x, float), np.ascontiguousarray(ref, float),
                   nn, p, xdot, True, A, B)
        return A, B


QUADROTOR_MODEL = VehicleModel(
    QUADROTOR, "quadrotor", quadrotor.N_STATE, quadrotor.N_NOISE, quadrotor.STATE_NAMES,
    quadrotor.STATE_UNITS, quadrotor.NOISE_NAMES, quadrotor.POSITION, quadrotor.initial_state)
FIXED_WING_MODEL = VehicleModel(
    FIXED_WING, "fixed_wing", fixedwing.N_STATE, fixedwing.N_NOISE, fixedwing.STATE_NAMES,
    fixedwing.STATE_UNITS, fixedwing.NOISE_NAMES, fixedwing.POSITION, fixedwing.initial_state)
MODELS = {"quadrotor": QUADROTOR_MODEL, "fixed_wing": FIXED_WING_MODEL}
