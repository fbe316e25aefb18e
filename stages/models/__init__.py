"""Vehicle model registry: the models behind one interface shared by nominal, LC and Monte Carlo.

Each model module provides `MODEL` (a `VehicleModel`: sizes, names, indices, defaults) and the
compiled `evaluate(x, ref, n, p, xdot, want_jac, A, B, work)`: the state derivative
f(X, X_des(t), n, theta) and, on request, its analytic Jacobians A = df/dX and B = df/dn (work:
caller-provided scratch of MODEL.jac_work_shape). f is affine in the noise n, so Euler-Maruyama
with n = xi / sqrt(dt) uses the very same function.

Adding a vehicle (docs/adding-a-vehicle.md): a module here, its `MODEL` in `_REGISTERED`, and its
branch in `model_eval`. numba cannot cache kernels that take functions as arguments, so the
compiled kernels dispatch on the integer model id, and `model_eval` is the one place that lists
the models' `evaluate` functions (the contract test checks that every registered model reaches
its own).
"""

from __future__ import annotations

import numba as nb

from . import fixedwing, quadrotor
from .base import N_REF, VehicleModel

_REGISTERED = (quadrotor.MODEL, fixedwing.MODEL)


@nb.njit(cache=True, inline="always")
def model_eval(model_id, x, ref, n, p, xdot, want_jac, A, B, work):
    """Dispatch to the model's compiled f (and A, B if want_jac, using scratch `work`)."""
    if model_id == quadrotor.MODEL_ID:
        quadrotor.evaluate(x, ref, n, p, xdot, want_jac, A, B, work)
    elif model_id == fixedwing.MODEL_ID:
        fixedwing.evaluate(x, ref, n, p, xdot, want_jac, A, B, work)


def _registry(models) -> dict[str, VehicleModel]:
    """name -> model, checking that names and ids are unique and the metadata is self-consistent."""
    out: dict[str, VehicleModel] = {}
    ids = set()
    for m in models:
        if m.name in out or m.model_id in ids:
            raise ValueError(f"vehicle model {m.name!r} (id {m.model_id}) registered twice")
        n = m.n_state
        if len(m.state_names) != n or len(m.state_units) != n or len(set(m.state_names)) != n:
            raise ValueError(f"{m.name}: state names/units do not match n_state = {n}")
        if len(m.noise_names) != m.n_noise:
            raise ValueError(f"{m.name}: noise names do not match n_noise = {m.n_noise}")
        for what, idx in (("position", m.position_index), ("velocity", m.velocity_index or ()),
                          ("gust", m.gust_index)):
            if any(not 0 <= i < n for i in idx) or len(set(idx)) != len(idx):
                raise ValueError(f"{m.name}: {what} indices {idx} are not distinct states")
        if len(m.position_index) != 3 or (m.velocity_index is not None and len(m.velocity_index) != 3):
            raise ValueError(f"{m.name}: position/velocity need 3 indices")
        if any(c not in m.state_names for c in m.compare_channels):
            raise ValueError(f"{m.name}: compare channels {m.compare_channels} are not all states")
        out[m.name] = m
        ids.add(m.model_id)
    return out


MODELS: dict[str, VehicleModel] = _registry(_REGISTERED)

# backward-compatible names
QUADROTOR_MODEL = quadrotor.MODEL
FIXED_WING_MODEL = fixedwing.MODEL
QUADROTOR = quadrotor.MODEL_ID
FIXED_WING = fixedwing.MODEL_ID

__all__ = ["MODELS", "N_REF", "VehicleModel", "model_eval", "QUADROTOR_MODEL", "FIXED_WING_MODEL"]
