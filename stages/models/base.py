"""`VehicleModel`: the static description of a vehicle model that the rest of sutm reads instead of
guessing (sizes, names, units, where position/velocity/gust states live, LC-vs-MC channels, rest
defaults, the Jacobian's scratch shape). One instance per model module (`MODEL`), registered in
`stages/models/__init__.py`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

N_REF = 9  # reference vector of every model: r_des (3) [m], r_des' (3) [m/s], r_des'' (3) [m/s^2]
TAG_OFFSET = 2  # a model's compile-time tag is a tuple of id + TAG_OFFSET zeros (ids >= -1)


def model_tag(model_id: int) -> tuple:
    """The compile-time tag of model `model_id` (see `models.model_eval`): its numba type,
    UniTuple(int64, model_id + TAG_OFFSET), selects the model while a kernel is typed."""
    if model_id + TAG_OFFSET < 1:
        raise ValueError(f"model id {model_id} has no tag (ids >= {1 - TAG_OFFSET})")
    return (0,) * (model_id + TAG_OFFSET)


@dataclass(frozen=True)
class VehicleModel:
    """Everything about a model that is not its compiled f.

    model_id: the integer the compiled dispatch `model_eval` branches on; name: the scenario's
    `vehicle.type`; n_state, n_noise, n_param: sizes of X, n and the packed parameter vector;
    n_ref: length of the reference vector (N_REF); state_names/units, noise_names;
    position_index (3 state indices, world x, y, z [m]); velocity_index (3 state indices of the
    inertial velocity [m/s], or None when it is not a state); gust_index: the Dryden filter states
    (their stationary covariance is the `initial.stationary_gusts` option); compare_channels: the
    state names whose LC and MC variances are compared; rest_default: whether a plan starts and
    ends at rest unless the scenario says otherwise (a fixed-wing cannot); jac_work_shape: the
    scratch the Jacobian needs (caller-allocated in the kernels); initial_state(ref0, p): the
    nominal X(0) for a reference at t = 0; gust_output(x, p) -> (C, sigma): the gust velocities
    [m/s] as C @ X[gust_index] at state x and each channel's Dryden RMS sigma [m/s] (the contract
    test checks the stationary variance of every channel is sigma^2); example(rng) -> (x, ref, p):
    a random operating point inside the model's envelope (for the contract test); typical_speed:
    a representative cruise speed [m/s] (the contract test's straight leg).
    """

    model_id: int
    name: str
    n_state: int
    n_noise: int
    n_param: int
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    noise_names: tuple[str, ...]
    position_index: tuple[int, int, int]
    velocity_index: tuple[int, int, int] | None
    gust_index: tuple[int, ...]
    compare_channels: tuple[str, ...]
    rest_default: bool
    jac_work_shape: tuple[int, int]
    initial_state: Callable[[np.ndarray, np.ndarray], np.ndarray]
    gust_output: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
    example: Callable[[np.random.Generator], tuple[np.ndarray, np.ndarray, np.ndarray]]
    typical_speed: float
    n_ref: int = N_REF

    @property
    def tag(self) -> tuple:
        """The tag the compiled kernels take instead of the id: they then contain this model only."""
        return model_tag(self.model_id)

    def compare_indices(self) -> tuple[int, ...]:
        """State indices of `compare_channels`."""
        return tuple(self.state_names.index(c) for c in self.compare_channels)

    def work(self) -> np.ndarray:
        """Fresh Jacobian scratch of `jac_work_shape`."""
        return np.empty(self.jac_work_shape)

    def f(self, x, ref, n, p) -> np.ndarray:
        """f(X, ref, n) for one state (convenience, not for hot loops)."""
        from . import model_eval

        xdot = np.empty(self.n_state)
        dummy = np.empty((1, 1))
        model_eval(self.tag, np.ascontiguousarray(x, float), np.ascontiguousarray(ref, float),
                   np.ascontiguousarray(n, float), np.ascontiguousarray(p, float), xdot, False,
                   dummy, dummy, dummy)
        return xdot

    def jacobians(self, x, ref, p, n=None) -> tuple[np.ndarray, np.ndarray]:
        """Analytic (df/dX, df/dn) at (x, ref, n); n defaults to zero noise."""
        from . import model_eval

        xdot = np.empty(self.n_state)
        A = np.empty((self.n_state, self.n_state))
        B = np.empty((self.n_state, self.n_noise))
        nn = np.zeros(self.n_noise) if n is None else np.ascontiguousarray(n, float)
        model_eval(self.tag, np.ascontiguousarray(x, float), np.ascontiguousarray(ref, float),
                   nn, np.ascontiguousarray(p, float), xdot, True, A, B, self.work())
        return A, B
