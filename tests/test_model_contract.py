"""The contract every registered vehicle model must meet (parametrized over `MODELS`): a new model
gets these checks by being registered.

Analytic Jacobians against central finite differences, f affine in the noise, the Dryden
stationary variance of every gust channel = sigma^2, the nominal tracking a straight leg, and
self-consistent metadata (names, sizes, indices, the dispatch reaching the model's own f).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import scipy.linalg

from sutm.stages.models import MODELS, N_REF
from sutm.stages.nominal import TimeGrid, simulate_nominal
from sutm.stages.trajectory import build_desired_trajectory

ALL = sorted(MODELS.values(), key=lambda m: m.model_id)
IDS = [m.name for m in ALL]


def central_differences(model, x, ref, p, n):
    nx, nw = len(x), len(n)
    A = np.zeros((nx, nx))
    B = np.zeros((nx, nw))
    for j in range(nx):
        h = 1e-6 * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        A[:, j] = (model.f(xp, ref, n, p) - model.f(xm, ref, n, p)) / (2 * h)
    for j in range(nw):
        a, b = n.copy(), n.copy()
        a[j] += 1e-6
        b[j] -= 1e-6
        B[:, j] = (model.f(x, ref, a, p) - model.f(x, ref, b, p)) / 2e-6
    return A, B


@pytest.mark.parametrize("model", ALL, ids=IDS)
def test_metadata_is_consistent(model):
    n = model.n_state
    assert len(model.state_names) == len(model.state_units) == n == len(set(model.state_names))
    assert len(model.noise_names) == model.n_noise and model.n_ref == N_REF
    assert len(model.position_index) == 3 and len(set(model.position_index)) == 3
    assert [model.state_names[i] for i in model.position_index] == ["x", "y", "z"]
    if model.velocity_index is not None:
        assert len(set(model.velocity_index)) == 3
        assert set(model.velocity_index).isdisjoint(model.position_index)
    assert all(0 <= i < n for i in model.gust_index) and len(set(model.gust_index)) == len(model.gust_index)
    assert set(model.gust_index).isdisjoint(model.position_index)
    assert set(model.compare_channels) <= set(model.state_names)
    assert {"x", "y", "z"} <= set(model.compare_channels)
    assert MODELS[model.name] is model
    assert len({m.model_id for m in ALL}) == len(ALL)
    x, ref, p = model.example(np.random.default_rng(0))
    assert x.shape == (n,) and ref.shape == (N_REF,) and p.shape == (model.n_param,)
    C, sigma = model.gust_output(x, p)
    assert C.shape == (len(sigma), len(model.gust_index))


@pytest.mark.parametrize("model", ALL, ids=IDS)
def test_position_rate_rows_are_the_analytic_jacobians_and_for_a_velocity_state_its_selector(model):
    """risk.position_rate_jacobian (the Rice bounds' J) equals the position rows of the analytic
    df/dX entry for entry at random states; a model declaring velocity_index has r' = that state,
    so those rows are its selector (the shortcut), and f's position rows are the velocity."""
    from sutm.stages.risk import position_rate_jacobian

    rng = np.random.default_rng(5)
    xs, refs = [], []
    for _ in range(6):
        x, ref, p = model.example(rng)
        xs.append(x)
        refs.append(ref)
    J = position_rate_jacobian(model, np.array(xs), np.array(refs), p)
    rows = list(model.position_index)
    for x, ref, Jk in zip(xs, refs, J):
        A, _ = model.jacobians(x, ref, p)
        assert np.array_equal(Jk, A[rows])
        if model.velocity_index is not None:
            sel = np.zeros((3, model.n_state))
            sel[[0, 1, 2], list(model.velocity_index)] = 1.0
            assert np.array_equal(A[rows], sel)
            f = model.f(x, ref, rng.normal(0, 1, model.n_noise), p)
            assert np.array_equal(f[rows], x[list(model.velocity_index)])
    assert position_rate_jacobian(model, np.zeros((0, model.n_state)), np.zeros((0, N_REF)), p).shape == (0, 3, model.n_state)


@pytest.mark.parametrize("model", ALL, ids=IDS)
def test_dispatch_reaches_the_models_own_f(model):
    """model_eval's branch for this id calls this model's module (the one registry line)."""
    module = sys.modules[model.initial_state.__module__]
    rng = np.random.default_rng(1)
    x, ref, p = model.example(rng)
    nn = rng.normal(0, 1, model.n_noise)
    direct = np.empty(model.n_state)
    dummy = np.empty((1, 1))
    module.evaluate(x, ref, nn, p, direct, False, dummy, dummy, model.work())
    assert np.array_equal(model.f(x, ref, nn, p), direct)


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("model", ALL, ids=IDS)
def test_jacobians_match_central_differences(model, seed):
    rng = np.random.default_rng(1000 + seed)
    x, ref, p = model.example(rng)
    n = rng.normal(0, 1, model.n_noise)
    A, B = model.jacobians(x, ref, p, n)
    Af, Bf = central_differences(model, x, ref, p, n)
    assert A.shape == (model.n_state, model.n_state) and B.shape == (model.n_state, model.n_noise)
    err = np.abs(A - Af)
    assert err.max() <= 1e-6 * np.abs(Af).max(), np.unravel_index(np.argmax(err), A.shape)
    assert np.abs(B - Bf).max() <= 1e-6 * np.abs(Bf).max()


@pytest.mark.parametrize("model", ALL, ids=IDS)
def test_noise_enters_affinely(model):
    """Euler-Maruyama relies on f(x, n) = f(x, 0) + B n exactly."""
    rng = np.random.default_rng(7)
    for _ in range(5):
        x, ref, p = model.example(rng)
        n = rng.normal(0, 10, model.n_noise)
        _, B = model.jacobians(x, ref, p)
        lhs = model.f(x, ref, n, p)
        rhs = model.f(x, ref, np.zeros(model.n_noise), p) + B @ n
        assert np.allclose(lhs, rhs, rtol=1e-12, atol=1e-12 * np.abs(lhs).max())


@pytest.mark.parametrize("model", ALL, ids=IDS)
def test_dryden_stationary_variance_is_sigma_squared(model):
    """The gust block of (A, B) at a state (the filter poles frozen at its airspeed), its stationary
    Lyapunov covariance, and the channel outputs C eta: every channel's variance equals sigma^2."""
    rng = np.random.default_rng(3)
    for _ in range(3):
        x, ref, p = model.example(rng)
        A, B = model.jacobians(x, ref, p)
        g = np.asarray(model.gust_index)
        Ag, Bg = A[np.ix_(g, g)], B[g]
        S = scipy.linalg.solve_continuous_lyapunov(Ag, -Bg @ Bg.T)
        C, sigma = model.gust_output(x, p)
        var = np.diag(C @ S @ C.T)
        assert np.allclose(var, sigma ** 2, rtol=1e-10, atol=0.0)


@pytest.mark.parametrize("model", ALL, ids=IDS)
def test_nominal_tracks_a_straight_leg(model):
    """400 m straight and level at the model's typical speed (in the example's mean wind): in the
    cruise after the transient the tracking error is bounded (<= 5 m; a quadrotor without
    integral action keeps a constant drag offset in wind) and settled (it varies by <= 0.05 m)."""
    _, _, p = model.example(np.random.default_rng(11))
    v = model.typical_speed
    length = 400.0
    wp = np.array([[0.0, 0.0, 50.0], [length * 0.6, length * 0.8, 50.0]])
    desired = build_desired_trajectory(wp, [0.0, length / v], 2.0, model.rest_default, model.rest_default)
    grid = TimeGrid.covering(desired.t_end - desired.t_start, 0.01, 10)
    nom = simulate_nominal(model, p, desired, grid)
    assert np.all(np.isfinite(nom.x_fine))
    pos = nom.x_fine[:, list(model.position_index)]
    err = np.linalg.norm(pos - nom.ref_fine[:, 0:3], axis=1)
    t_end = nom.t_fine[-1]
    cruise = (nom.t_fine >= 0.6 * t_end) & (nom.t_fine <= 0.85 * t_end)
    assert err[cruise].max() <= 5.0, err[cruise].max()
    assert np.ptp(err[cruise]) <= 0.05, np.ptp(err[cruise])


def test_every_vehicle_schema_has_the_airframe_radius():
    """Every registered vehicle's scenario schema derives from fields.VehicleBase, so each has
    `radius` (the size the obstacles and the ground are grown by), default 0 (a point)."""
    from sutm.pipeline.scenario.fields import VehicleBase
    from sutm.pipeline.scenario.vehicles import VEHICLES

    for name, v in VEHICLES.items():
        assert issubclass(v.model, VehicleBase), name
        assert v.model.model_fields["radius"].default == 0.0
