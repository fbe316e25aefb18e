"""LC propagation: exact on a linear system, converged at the default step, batched == single."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from sutm.stages.lc import propagate_covariance, propagate_covariance_batch, stacked_reference_rhs
from sutm.stages.models import QUADROTOR_MODEL, quadrotor
from sutm.stages.nominal import TimeGrid, simulate_nominal, simulate_nominal_batch
from sutm.stages.trajectory import build_desired_trajectory


def exact_lti_covariance(A, Q, P0, t):
    """P(t) = e^{At} P0 e^{A't} + int_0^t e^{As} Q e^{A's} ds via Van Loan's block exponential."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = Q
    M[n:, n:] = A.T
    E = scipy.linalg.expm(M * t)
    Phi = E[n:, n:].T
    Qd = Phi @ E[:n, n:]
    return Phi @ P0 @ Phi.T + Qd


def test_lc_equals_exact_covariance_on_a_linear_system():
    """Hovering quadrotor without drag: A and B_n constant (the drag is the only nonlinearity and
    the gust filter pole is fixed by the airspeed floor). RK4 at a fine step is exact to 1e-9."""
    p = quadrotor.pack_params(1.5, 1.225, 0.1, 0.0, [1.0, 0.7, 1.3], [0.8, 1.0, 0.5], [1.1, 0.9, 1.0],
                              [1.5, 1.5, 1.0], [100.0, 100.0, 20.0], [0, 0, 0], 2.0)
    hover = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 10.0 + 1e-9]])
    desired = build_desired_trajectory(hover, [0.0, 1e9], 1.0, True, True)
    grid = TimeGrid(dt=0.0025, lc_substeps=2, n_out=2000)  # 10 s at lc_dt = 5 ms
    nominal = simulate_nominal(QUADROTOR_MODEL, p, desired, grid)
    rng = np.random.default_rng(0)
    L = rng.normal(0, 0.3, (9, 9))
    P0 = L @ L.T
    lc = propagate_covariance(QUADROTOR_MODEL, p, nominal, P0)
    A, B = QUADROTOR_MODEL.jacobians(nominal.x[0], nominal.ref[0], p)
    for k in (200, 1000, 2000):
        exact = exact_lti_covariance(A, B @ B.T, P0, lc.t[k])
        assert np.max(np.abs(lc.P[k] - exact)) <= 1e-9 * np.max(np.abs(exact))


def reference_solve(prep):
    """Tight-tolerance solve (rtol 1e-10) of the stacked nominal + Lyapunov ODE with the desired
    trajectory evaluated exactly at every solver time: an independent discretization."""
    m, p, n = prep.model, prep.params, prep.model.n_state
    rhs = stacked_reference_rhs(m, p, prep.desired)
    x0 = m.initial_state(prep.desired.sample(np.array([0.0]))[0], p)
    t_out = prep.grid.t_out
    sol = solve_ivp(rhs, (0.0, t_out[-1]), np.concatenate([x0, prep.P0.ravel()]), method="DOP853",
                    rtol=1e-10, atol=1e-13, t_eval=t_out)
    assert sol.success
    return sol.y[:n].T, sol.y[n:].T.reshape(-1, n, n)


@pytest.mark.parametrize("which", ["quad_prep", "fw_prep"])
def test_lc_at_default_step_matches_tight_reference(which, request):
    prep = request.getfixturevalue(which)
    nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
    x_ref, P_ref = reference_solve(prep)
    assert np.max(np.abs(nominal.x - x_ref)) < 1e-6
    m = prep.model
    mask = lc.t >= 1.0  # position variances start at zero for the quadrotor
    # position and velocity(-like) variances: x y z and vx vy vz (quadrotor) or V psi gamma
    idx = [m.state_names.index(c) for c in m.compare_channels]
    var = np.diagonal(lc.P, axis1=1, axis2=2)[mask][:, idx]
    var_ref = np.diagonal(P_ref, axis1=1, axis2=2)[mask][:, idx]
    assert np.max(np.abs(var - var_ref) / var_ref) <= 1e-3
    assert min_eig_ratio(lc.P[1:]) >= -1e-12


def test_batched_lc_equals_plan_by_plan(quad_prep):
    prep = quad_prep
    m, grid = prep.model, prep.grid
    rng = np.random.default_rng(1)
    desired, params, x0s, P0s, singles = [], [], [], [], []
    for b in range(5):
        wp = prep.desired.waypoints + np.r_[0, rng.normal(0, 5), 0]
        wp[[0, -1], 2] = 0.0
        d = build_desired_trajectory(wp, prep.desired.corner_times, 2.0, True, True)
        p = prep.params.copy()
        p[quadrotor.P_SIG:quadrotor.P_SIG + 3] *= rng.uniform(0.5, 1.5)
        x0 = m.initial_state(d.sample(np.array([0.0]))[0], p)
        P0 = np.diag(rng.uniform(0, 0.1, 9))
        nom = simulate_nominal(m, p, d, grid, x0)
        singles.append((nom, propagate_covariance(m, p, nom, P0)))
        desired.append(d), params.append(p), x0s.append(x0), P0s.append(P0)
    x_half, ref_half = simulate_nominal_batch(m, np.array(params), desired, grid, np.array(x0s))
    P_pos = propagate_covariance_batch(m, np.array(params), x_half, ref_half, np.array(P0s), grid.lc_dt,
                                       position_only=True)
    P_full = propagate_covariance_batch(m, np.array(params), x_half, ref_half, np.array(P0s), grid.lc_dt,
                                        position_only=False)
    half = grid.lc_substeps // 2
    for b, (nom, lc) in enumerate(singles):
        assert np.array_equal(x_half[b], nom.x_fine[::half])
        assert np.array_equal(ref_half[b], nom.ref_fine[::half])
        assert np.array_equal(P_full[b], lc.P)
        assert np.array_equal(P_pos[b], lc.position_cov)

    # ragged lengths: each plan integrated over its own n_out steps only gives the same rows,
    # bit for bit, and NaN beyond them (never stale memory a caller could mistake for a flight)
    n_out = np.array([grid.n_out, 0, 1, grid.n_out // 3, grid.n_out - 1])
    xr, rr = simulate_nominal_batch(m, np.array(params), desired, grid, np.array(x0s), n_out=n_out)
    Pr = propagate_covariance_batch(m, np.array(params), xr, rr, np.array(P0s), grid.lc_dt,
                                    position_only=False, n_out=n_out)
    for b, k in enumerate(n_out):
        assert np.array_equal(xr[b, :2 * k + 1], x_half[b, :2 * k + 1])
        assert np.array_equal(rr[b, :2 * k + 1], ref_half[b, :2 * k + 1])
        assert np.array_equal(Pr[b, :k + 1], P_full[b, :k + 1])
        assert np.all(np.isnan(xr[b, 2 * k + 1:])) and np.all(np.isnan(rr[b, 2 * k + 1:])) and np.all(np.isnan(Pr[b, k + 1:]))
    for bad in (n_out[:4], n_out + 1, -n_out, n_out.astype(float)):
        with pytest.raises(ValueError, match="n_out"):
            simulate_nominal_batch(m, np.array(params), desired, grid, np.array(x0s), n_out=bad)


def test_coarse_batched_nominal_leaves_lc_within_1e_6(quad_prep):
    """The screening option `step = lc_dt / 2` of simulate_nominal_batch (RK4 at the LC half step
    instead of dt): the nominal at the half steps moves by < 1e-5 m and LC's position variances by
    <= 1e-6 relative (measured 2.7e-7); a step that does not divide lc_dt / 2 is refused."""
    prep = quad_prep
    m, g = prep.model, prep.grid
    rng = np.random.default_rng(3)
    desired, params, x0s = [], [], []
    for b in range(6):
        wp = prep.desired.waypoints.copy()
        wp[1:-1, 1] += rng.normal(0, 10)
        d = build_desired_trajectory(wp, prep.desired.corner_times, 2.0, True, True)
        p = prep.params.copy()
        p[quadrotor.P_SIG:quadrotor.P_SIG + 3] *= rng.uniform(0.5, 1.5)
        desired.append(d), params.append(p), x0s.append(m.initial_state(d.sample(np.array([0.0]))[0], p))
    params, x0s = np.array(params), np.array(x0s)
    P0 = np.repeat(prep.P0[None], len(desired), axis=0)
    xf, rf = simulate_nominal_batch(m, params, desired, g, x0s)
    xc, rc = simulate_nominal_batch(m, params, desired, g, x0s, step=g.lc_dt / 2)
    assert np.abs(rf - rc).max() <= 1e-9  # the reference is exact at any step (up to t = i h rounding)
    assert 0 < np.abs(xf[..., :3] - xc[..., :3]).max() <= 1e-5
    Pf = propagate_covariance_batch(m, params, xf, rf, P0, g.lc_dt)
    Pc = propagate_covariance_batch(m, params, xc, rc, P0, g.lc_dt)
    vf, vc = np.diagonal(Pf, axis1=2, axis2=3), np.diagonal(Pc, axis1=2, axis2=3)
    k = g.t_out >= 2.0
    assert np.abs(vc[:, k] / vf[:, k] - 1).max() <= 1e-6  # t >= 2 s: the exactly known start (0/0) left out
    with pytest.raises(ValueError, match="divide"):
        simulate_nominal_batch(m, params, desired, g, x0s, step=0.03)


def test_model_dispatch_is_resolved_at_compile_time():
    """A kernel typed with a model's tag gets that model's evaluate only (the cold start compiles
    what the run uses); an integer id still dispatches at run time (all models compiled)."""
    import numba
    from numba.core import types

    from sutm.stages.models import MODELS, _model_eval_overload, fixedwing, model_tag

    arr = types.float64[::1]
    for model in MODELS.values():
        tag_type = numba.typeof(model.tag)
        assert tag_type == types.UniTuple(types.int64, model.model_id + 2) and model.tag == model_tag(model.model_id)
        impl = _model_eval_overload(tag_type, *([arr] * 9))
        (cell,) = impl.__closure__
        module = quadrotor if model.name == "quadrotor" else fixedwing
        assert cell.cell_contents is module.evaluate
    assert _model_eval_overload(types.int64, *([arr] * 9)).__closure__ is None
    with pytest.raises(ValueError):
        model_tag(-5)


def test_covariance_is_symmetric_and_grows_from_zero(quad_prep):
    prep = quad_prep
    nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
    assert np.array_equal(lc.P, np.transpose(lc.P, (0, 2, 1)))
    assert np.all(lc.P[0] == 0.0)
    ev = np.linalg.eigvalsh(lc.position_cov)
    assert np.all(ev >= -1e-12 * ev.max())
    assert np.all(np.diagonal(lc.position_cov[-1]) > 1e-4)  # > (1 cm)^2 after 40 s of gusts


def rk4_lyapunov(model, params, nominal, P0):
    """Classical RK4 on P' = A P + P A^T + B B^T at the LC step (the scheme sutm used before the
    discrete form): the comparison that shows a test plan is one where positivity is at stake."""
    half = nominal.grid.lc_substeps // 2
    xh, rh = nominal.x_fine[::half], nominal.ref_fine[::half]
    h = nominal.grid.lc_dt
    J = [model.jacobians(xh[i], rh[i], params) for i in range(len(xh))]

    def F(i, P):
        A, B = J[i]
        return A @ P + P @ A.T + B @ B.T

    P, out = P0.copy(), [P0.copy()]
    for k in range((len(xh) - 1) // 2):
        i = 2 * k
        k1 = F(i, P)
        k2 = F(i + 1, P + h / 2 * k1)
        k3 = F(i + 1, P + h / 2 * k2)
        k4 = F(i + 2, P + h * k3)
        P = P + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(P)
    return np.array(out)


def min_eig_ratio(P):
    ev = np.linalg.eigvalsh(P)
    top = np.maximum(ev.max(axis=1), 1e-300)
    return (ev.min(axis=1) / top)[ev.max(axis=1) > 0].min()


@pytest.mark.parametrize("pos_std", [0.0, 0.5])
def test_lc_stays_positive_semidefinite_on_a_sharp_fixed_wing_corner(fw_prep, pos_std):
    """18 m/s through a 45 degree corner flown at the 30 degree bank limit, P0 = 0 or std 0.5 m on
    the position only: every P has min eigenvalue >= -1e-12 lambda_max, where RK4 on the Lyapunov
    equation goes negative."""
    m, p = fw_prep.model, fw_prep.params
    wp = np.array([[0.0, 0.0, 60.0], [270.0, 0.0, 60.0], [270.0 + 180.0 / 2 ** 0.5, 180.0 / 2 ** 0.5, 60.0]])
    desired = build_desired_trajectory(wp, [0.0, 15.0, 25.0], 4.0, False, False)
    grid = TimeGrid.covering(desired.t_end - desired.t_start, 0.01, 10)
    nominal = simulate_nominal(m, p, desired, grid)
    P0 = np.zeros((m.n_state, m.n_state))
    for i in m.position_index:
        P0[i, i] = pos_std ** 2
    lc = propagate_covariance(m, p, nominal, P0)
    assert np.array_equal(lc.P, np.transpose(lc.P, (0, 2, 1)))
    assert min_eig_ratio(lc.P[1:]) >= -1e-12
    assert min_eig_ratio(rk4_lyapunov(m, p, nominal, P0)[1:]) < -1e-6  # the plan is a hard one
    # and the two agree where both are meaningful: position variances
    old = rk4_lyapunov(m, p, nominal, P0)
    idx = list(m.position_index)
    var = np.diagonal(lc.P[:, idx][:, :, idx], axis1=1, axis2=2)[lc.t >= 1.0]
    var_old = np.diagonal(old[:, idx][:, :, idx], axis1=1, axis2=2)[lc.t >= 1.0]
    assert np.max(np.abs(var - var_old) / var_old) <= 1e-3


def test_lc_from_zero_covariance_is_positive_semidefinite(quad_prep):
    nominal = simulate_nominal(quad_prep.model, quad_prep.params, quad_prep.desired, quad_prep.grid)
    lc = propagate_covariance(quad_prep.model, quad_prep.params, nominal, np.zeros((9, 9)))
    assert min_eig_ratio(lc.P[1:]) >= -1e-12
