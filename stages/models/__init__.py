"""Vehicle model registry: the models behind one interface shared by nominal, LC and Monte Carlo.

Each model module provides `MODEL` (a `VehicleModel`: sizes, names, indices, defaults) and the
compiled `evaluate(x, ref, n, p, xdot, want_jac, A, B, work)`: the state derivative
f(X, X_des(t), n, theta) and, on request, its analytic Jacobians A = df/dX and B = df/dn (work:
caller-provided scratch of MODEL.jac_work_shape). f is affine in the noise n, so Euler-Maruyama
with n = xi / sqrt(dt) uses the very same function.

Adding a vehicle (docs/adding-a-vehicle.md): a module here and its `MODEL` in `_REGISTERED`.

Compile-time dispatch. numba cannot cache kernels that take functions as arguments, so the
kernels take the model's *tag* (`VehicleModel.tag`, `model_tag(id)`): a tuple of zeros whose
length, id + TAG_OFFSET, is part of its numba type. `model_eval` is an `@overload` that reads that
length while typing and returns only that model's `evaluate`: a kernel compiled for a quadrotor
contains no fixed-wing code (the cold start compiles only what the run uses), and each model gets
its own cached specialization. An integer model id is still accepted (one runtime branch per
registered model, all compiled), for callers not yet passing the tag.
"""

from __future__ import annotations

import numba as nb
from numba.core import types
from numba.extending import overload

from . import fixedwing, quadrotor
from .base import N_REF, TAG_OFFSET, VehicleModel, model_tag

_REGISTERED = (quadrotor.MODEL, fixedwing.MODEL)
_EVALUATE = {quadrotor.MODEL_ID: quadrotor.evaluate, fixedwing.MODEL_ID: fixedwing.evaluate}


def model_eval(model, x, ref, n, p, xdot, want_jac, A, B, work):
    """f (and A = df/dX, B = df/dn if want_jac, using scratch `work`) of the model `model` (its tag
    or its integer id). Compiled code resolves it through the overload below; from Python it
    runs the compiled twin (`VehicleModel.f`/`jacobians` are the convenient forms)."""
    _model_eval_py(model, x, ref, n, p, xdot, want_jac, A, B, work)


def model_eval_inline(model, x, ref, n, p, xdot, want_jac, A, B, work):
    """`model_eval`, inlined into the calling kernel's IR (numba `inline="always"`).

    For the hot loops that evaluate f once per run per step (the Monte Carlo, the nominal): a
    compiled call passes ~10 arrays (a struct and reference-count updates each) and keeps
    `want_jac` a runtime value, which measured 2.5x the Monte Carlo's cost per run-step; inlined,
    the call disappears and the Jacobian branch folds away. Inlining costs compile time at every
    call site, so each such kernel has exactly one call site and LC and the sigma point (whose
    per-step cost is the matrix algebra, not the call) keep `model_eval`."""
    _model_eval_py(model, x, ref, n, p, xdot, want_jac, A, B, work)


def _model_eval_impl(model):
    """The compiled body for `model`'s numba type: its tag (that model's `evaluate` only) or an
    integer id (one runtime branch per registered model)."""
    if isinstance(model, types.UniTuple) and model.count - TAG_OFFSET in _EVALUATE:
        ev = _EVALUATE[model.count - TAG_OFFSET]

        def impl(model, x, ref, n, p, xdot, want_jac, A, B, work):
            ev(x, ref, n, p, xdot, want_jac, A, B, work)
        return impl
    if isinstance(model, types.Integer):
        def impl_id(model, x, ref, n, p, xdot, want_jac, A, B, work):
            if model == quadrotor.MODEL_ID:
                quadrotor.evaluate(x, ref, n, p, xdot, want_jac, A, B, work)
            elif model == fixedwing.MODEL_ID:
                fixedwing.evaluate(x, ref, n, p, xdot, want_jac, A, B, work)
        return impl_id
    return None


@overload(model_eval)
def _model_eval_overload(model, x, ref, n, p, xdot, want_jac, A, B, work):
    return _model_eval_impl(model)


@overload(model_eval_inline, inline="always")
def _model_eval_inline_overload(model, x, ref, n, p, xdot, want_jac, A, B, work):
    return _model_eval_impl(model)


@nb.njit(cache=True)
def _model_eval_py(model, x, ref, n, p, xdot, want_jac, A, B, work):
    model_eval(model, x, ref, n, p, xdot, want_jac, A, B, work)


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

__all__ = ["MODELS", "N_REF", "TAG_OFFSET", "VehicleModel", "model_eval", "model_eval_inline", "model_tag", "QUADROTOR_MODEL", "FIXED_WING_MODEL"]
