"""Vehicle models: analytic Jacobians against central finite differences of the same f."""

from __future__ import annotations

import numpy as np
import pytest

from sutm.stages.models import FIXED_WING_MODEL, QUADROTOR_MODEL, fixedwing, quadrotor


def quad_params(mean_wind=(2.0, -1.0, 0.3)):
    return quadrotor.pack_params(1.5, 1.225, 0.1, 1.0, [1.0, 0.8, 1.2], [0.9, 1.0, 1.1], [1.0, 1.3, 0.7],
                                 [1.5, 1.2, 0.8], [100.0, 80.0, 20.0], mean_wind, 1.0)


def fw_params(mean_wind=(3.0, -1.0, 0.2)):
    return fixedwing.pack_params(2.0, 1.225, 0.5, 0.03, 0.05, 2.0, 2.0, 5.0, 2.0, 0.5, 0.4, [0.8, 0.7],
                                 [1.6, 1.4, 0.9], [220.0, 200.0, 60.0], mean_wind, 1.0)


def random_quad_state(rng):
    return np.concatenate([rng.normal(0, 20, 3), rng.normal(0, 4, 3), rng.normal(0, 0.5, 3)])


def random_fw_state(rng):
    V = rng.uniform(12, 25)
    psi = rng.uniform(-3, 3)
    return np.concatenate([rng.normal(0, 50, 3), [V, psi, rng.uniform(-0.3, 0.3), rng.uniform(1, 6),
                                                 V + rng.normal(0, 1), psi + rng.normal(0, 0.2)],
                           rng.normal(0, 0.3, 5)])


def random_fw_ref(rng, x):
    ref = rng.normal(0, 1, 9)
    ref[0:3] = x[0:3] + rng.normal(0, 3, 3)
    ref[3:5] = x[3] * np.array([np.cos(x[4]), np.sin(x[4])]) + rng.normal(0, 1, 2)
    return ref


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
        h = 1e-6
        a, b = n.copy(), n.copy()
        a[j] += h
        b[j] -= h
        B[:, j] = (model.f(x, ref, a, p) - model.f(x, ref, b, p)) / (2 * h)
    return A, B


@pytest.mark.parametrize("seed", range(12))
def test_quadrotor_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    p = quad_params()
    x = random_quad_state(rng)
    ref = rng.normal(0, 3, 9)
    n = rng.normal(0, 1, 3)
    A, B = QUADROTOR_MODEL.jacobians(x, ref, p, n)
    Af, Bf = central_differences(QUADROTOR_MODEL, x, ref, p, n)
    assert np.max(np.abs(A - Af)) <= 1e-6 * np.max(np.abs(Af))
    assert np.max(np.abs(B - Bf)) <= 1e-6 * np.max(np.abs(Bf))


@pytest.mark.parametrize("seed", range(12))
def test_fixed_wing_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(100 + seed)
    p = fw_params()
    x = random_fw_state(rng)
    ref = random_fw_ref(rng, x)
    n = rng.normal(0, 1, 3)
    A, B = FIXED_WING_MODEL.jacobians(x, ref, p, n)
    Af, Bf = central_differences(FIXED_WING_MODEL, x, ref, p, n)
    scale = np.max(np.abs(Af))
    assert np.max(np.abs(A - Af)) <= 1e-6 * scale, np.unravel_index(np.argmax(np.abs(A - Af)), A.shape)
    assert np.max(np.abs(B - Bf)) <= 1e-6 * np.max(np.abs(Bf))


def test_noise_enters_affinely():
    """Euler-Maruyama relies on f(x, n) = f(x, 0) + B n exactly."""
    rng = np.random.default_rng(5)
    for model, p, x in ((QUADROTOR_MODEL, quad_params(), random_quad_state(rng)),
                        (FIXED_WING_MODEL, fw_params(), random_fw_state(rng))):
        ref = rng.normal(0, 1, 9)
        n = rng.normal(0, 10, 3)
        _, B = model.jacobians(x, ref, p)
        lhs = model.f(x, ref, n, p)
        rhs = model.f(x, ref, np.zeros(3), p) + B @ n
        assert np.allclose(lhs, rhs, rtol=1e-12, atol=1e-12 * np.abs(lhs).max())


def test_quadrotor_hover_in_still_air_is_an_equilibrium():
    p = quad_params(mean_wind=(0, 0, 0))
    x = np.zeros(9)
    x[:3] = [1.0, 2.0, 3.0]
    ref = np.zeros(9)
    ref[:3] = x[:3]
    assert np.allclose(QUADROTOR_MODEL.f(x, ref, np.zeros(3), p), 0.0)


def test_fixed_wing_trim_is_an_equilibrium_of_the_longitudinal_and_speed_loops():
    """Level straight flight at the desired speed in still air: V', gamma', psi', T' vanish."""
    p = fw_params(mean_wind=(0, 0, 0))
    V, psi = 18.0, 0.3
    x = np.zeros(14)
    x[:3] = [0, 0, 60]
    x[3], x[4], x[6], x[7], x[8] = V, psi, fixedwing.trim_thrust(V, 0.0, p), V, psi
    ref = np.zeros(9)
    ref[:3] = x[:3]
    ref[3:5] = V * np.array([np.cos(psi), np.sin(psi)])
    xdot = FIXED_WING_MODEL.f(x, ref, np.zeros(3), p)
    assert np.allclose(xdot[3:9], 0.0, atol=1e-12)
    assert np.allclose(xdot[:3], [V * np.cos(psi), V * np.sin(psi), 0.0])


def _full_width_fixed_wing():
    """The fixed-wing `evaluate` as plain Python with every gradient over all 17 columns (bands
    [0, 17)): the same arithmetic without the banding, the oracle of the band test below."""
    import types

    ns = dict(vars(fixedwing))
    ns["GRAD_LO"] = (0,) * fixedwing.N_SLOT
    ns["GRAD_HI"] = (17,) * fixedwing.N_SLOT
    for name in ("_s1", "_s2", "_s3", "_a3", "evaluate"):
        ns[name] = types.FunctionType(getattr(fixedwing, name).py_func.__code__, ns, name)
    return ns["evaluate"]


def test_fixed_wing_gradient_bands_hold_every_structural_nonzero():
    """The banded forward mode (each intermediate's gradient over its column band) equals the
    full-width one exactly, and no intermediate of the full-width one has a nonzero outside its
    band, over states that reach every branch: clipped gamma_des argument, saturated bank and
    lateral commands, the airspeed band, the V floor and mean wind."""
    full = _full_width_fixed_wing()
    rng = np.random.default_rng(42)
    lo, hi = np.array(fixedwing.GRAD_LO), np.array(fixedwing.GRAD_HI)
    outside = np.arange(17)[None, :]
    outside = (outside < lo[:, None]) | (outside >= hi[:, None])
    for trial in range(300):
        p = fw_params(mean_wind=tuple(rng.normal(0, 4, 3)))
        x = random_fw_state(rng)
        ref = random_fw_ref(rng, x)
        kind = trial % 5
        if kind == 1:
            x[2] = ref[2] + rng.choice([-1, 1]) * rng.uniform(50, 500)  # gamma_des argument clipped
        elif kind == 2:
            x[8] = x[4] + rng.choice([-1, 1]) * rng.uniform(0.5, 3.0)  # bank saturated
        elif kind == 3:
            ref[6:8] = rng.normal(0, 30, 2)  # lateral acceleration commands saturated
            x[7] = x[3] + rng.normal(0, 10)  # V_des out of its band
        elif kind == 4:
            x[3] = rng.uniform(0.05, 3.0)  # near the airspeed floor
        n = rng.normal(0, 1, 3)
        G = np.full((fixedwing.N_SLOT, 17), np.nan)
        A, B = np.zeros((14, 14)), np.zeros((14, 3))
        xd = np.zeros(14)
        full(x, ref, n, p, xd, True, A, B, G)
        bad = np.nonzero(((G != 0.0) & outside).any(axis=1))[0]
        assert bad.size == 0, f"gradient rows {bad.tolist()} have nonzeros outside their band"
        Ab, Bb = FIXED_WING_MODEL.jacobians(x, ref, p, n)
        assert np.array_equal(Ab, A) and np.array_equal(Bb, B)
