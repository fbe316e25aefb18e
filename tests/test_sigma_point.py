"""Sigma-point (statistically linearized) propagation: square root on singular matrices, weights,
the linear limit against LC, a scalar nonlinear ODE against solve_ivp of its Gaussian-closure
moment equations, positivity on every step, batch = single, and MC agreement (slow)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sutm.pipeline.run import prepare
from sutm.pipeline.scenario import load_scenario
from sutm.stages import sigma_kernels as spk
from sutm.stages import sigma_point as spm
from sutm.stages.geometry import ObstacleSet
from sutm.stages.lc import propagate_covariance
from sutm.stages.models import QUADROTOR_MODEL, fixedwing, quadrotor
from sutm.stages.nominal import TimeGrid, simulate_nominal, simulate_nominal_batch
from sutm.stages.sigma_kernels import psd_sqrt
from sutm.stages.sigma_point import (SigmaPointSettings, compare_methods, propagate_sigma_point,
                                     propagate_sigma_point_batch)
from sutm.stages.trajectory import build_desired_trajectory

ROOT = Path(__file__).resolve().parents[1]


def prepared(name):
    path = ROOT / "scenarios" / name
    s, text = load_scenario(path)
    return prepare(s, text, str(path))


def _sqrt(P, tol=1e-12):
    n = P.shape[0]
    S = np.empty((n, n))
    psd_sqrt(np.ascontiguousarray(P), tol, S, np.empty(n), np.empty(n, np.int64))
    return S


# ------------------------------------------------------------------------------------------
# square root and weights
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("rank", [0, 1, 3, 7, 9])
def test_psd_sqrt_reproduces_singular_and_badly_scaled_matrices(rank):
    rng = np.random.default_rng(rank)
    n = 9
    G = rng.standard_normal((n, rank))
    scale = 10.0 ** rng.uniform(-4, 3, n)  # mixed units (rad^2 next to N^2)
    P = (scale[:, None] * G) @ (scale[:, None] * G).T
    S = _sqrt(P)
    err = np.abs(S @ S.T - P).max()
    assert np.all(np.isfinite(S))
    assert err <= 1e-10 * max(np.abs(P).max(), 1e-300) + 1e-300
    # at most `rank` nonzero columns: a singular P collapses its sigma points onto the mean
    assert np.count_nonzero(np.abs(S).max(axis=0) > 0) <= rank


def test_psd_sqrt_survives_round_off_negatives():
    rng = np.random.default_rng(5)
    G = rng.standard_normal((6, 3))
    P = G @ G.T
    w, V = np.linalg.eigh(P)
    w[:3] = -1e-15 * w.max()  # indefinite at the round-off level
    P = (V * w) @ V.T
    S = _sqrt(P)
    assert np.all(np.isfinite(S))
    assert np.abs(S @ S.T - np.clip(P, None, None)).max() <= 1e-9 * np.abs(P).max()


def test_weights_default_cubature_capped_at_three_sigma_and_rejection_of_bad_rules():
    # d = 6 (the quadrotor's nonlinear states): the cubature rule, +- sqrt(6) sigma, weights 1/12
    s, w0, wi = SigmaPointSettings().weights(6)
    assert s == pytest.approx(np.sqrt(6)) and w0 == 0.0 and wi == pytest.approx(1 / 12)
    # d = 13 (the fixed-wing's): held at 3 sigma, the centre takes 1 - 13/9 < 0; moments 0, 1 exact
    s, w0, wi = SigmaPointSettings().weights(13)
    assert s == 3.0 and w0 == pytest.approx(1 - 13 / 9) and w0 + 2 * 13 * wi == pytest.approx(1.0)
    assert 2 * wi * s * s == pytest.approx(1.0)  # unit variance along every axis
    for n in (9, 14):
        s, w0, wi = SigmaPointSettings(max_spread=10.0).weights(n)
        assert s == pytest.approx(np.sqrt(n)) and w0 == 0.0 and wi == pytest.approx(1 / (2 * n))
        s, w0, wi = SigmaPointSettings(kappa=2.0, max_spread=10.0).weights(n)
        assert w0 > 0 and w0 + 2 * n * wi == pytest.approx(1.0)
        with pytest.raises(ValueError, match="weights must be >= 0"):
            SigmaPointSettings(alpha=1e-3).weights(n)
    with pytest.raises(ValueError):
        SigmaPointSettings(alpha=float("nan")).weights(9)
    with pytest.raises(ValueError):
        SigmaPointSettings(rank_tol=0.0).weights(9)
    with pytest.raises(ValueError, match="max_spread"):
        SigmaPointSettings(max_spread=1.0).weights(9)


def test_nonlinear_states_are_the_ones_the_jacobians_depend_on():
    """Quadrotor: positions enter f only through the linear controller (constant columns of A);
    fixed-wing: everything but the thrust (the guidance rotates the position error by psi_des)."""
    assert spm.nonlinear_states(QUADROTOR_MODEL) == (3, 4, 5, 6, 7, 8)
    assert spm.nonlinear_states(fixedwing.MODEL) == tuple(i for i in range(14) if i != 6)
    # the claim behind it: df/dX does not change when a linear state moves, anywhere
    rng = np.random.default_rng(3)
    for _ in range(20):
        x, ref, p = QUADROTOR_MODEL.example(rng)
        A0, _ = QUADROTOR_MODEL.jacobians(x, ref, p)
        x2 = x.copy()
        x2[:3] += rng.normal(0, 50, 3)
        assert np.array_equal(QUADROTOR_MODEL.jacobians(x2, ref, p)[0], A0)
    assert np.array_equal(SigmaPointSettings(subspace=False).states(QUADROTOR_MODEL), np.arange(9))
    # the quadrotor's noise drives the gust filters directly (B constant), the fixed-wing's is rotated
    assert not spm.noise_depends_on_state(QUADROTOR_MODEL) and spm.noise_depends_on_state(fixedwing.MODEL)
    rng = np.random.default_rng(4)
    x, ref, p = QUADROTOR_MODEL.example(rng)
    G = rng.standard_normal((9, 9))
    P = G @ G.T * 0.3
    f1, A1, Q1 = _rule_moments(QUADROTOR_MODEL, x, P, ref, p, b_state=True)
    f0, A0, Q0 = _rule_moments(QUADROTOR_MODEL, x, P, ref, p, b_state=False)
    assert np.array_equal(f1, f0) and np.array_equal(A1, A0) and np.allclose(Q1, Q0, rtol=0, atol=1e-14)
    assert np.array_equal(Q0, QUADROTOR_MODEL.jacobians(x, ref, p)[1] @ QUADROTOR_MODEL.jacobians(x, ref, p)[1].T)


# ------------------------------------------------------------------------------------------
# independent oracles
# ------------------------------------------------------------------------------------------

def _run_scalar(a, b, c, m0, P0, h, K):
    ref = np.zeros((2 * K + 1, 9))
    mo = np.empty((K + 1, 1))
    Po = np.empty((K + 1, 1, 1))
    s, w0, wi = SigmaPointSettings().weights(1)
    spk.sp_plan_kernel(spk.SCALAR_CUBIC, np.array([m0]), ref, np.array([a, b, c]), np.array([[P0]]), h,
                       s, w0, wi, np.zeros(1, np.int64), False, 1e-12, np.zeros(3, np.int64), 1, 1, 1, mo, Po, True)
    return mo[:, 0], Po[:, 0, 0]


@pytest.mark.parametrize("a,b,c,m0,P0", [(0.5, 1.0, 0.8, 1.5, 0.2), (-0.3, 2.0, 1.0, 0.0, 0.0),
                                         (1.0, 0.5, 0.0, -2.0, 0.5)])
def test_scalar_cubic_matches_gaussian_closure_moment_odes(a, b, c, m0, P0):
    """x' = -a x - b x^3 + c n: for X ~ N(m, P), E[x^3] = m^3 + 3 m P and E[f'] = -a - 3 b (m^2 + P),
    so the closure is m' = -a m - b (m^3 + 3 m P), P' = 2 (-a - 3 b (m^2 + P)) P + c^2, solved here
    by DOP853 at rtol 1e-11 (the degree-3 cubature rule is exact on these moments)."""
    h, K = 0.01, 500

    def rhs(t, y):
        m, P = y
        return [-a * m - b * (m ** 3 + 3 * m * P), 2 * (-a - 3 * b * (m * m + P)) * P + c * c]

    t = np.arange(K + 1) * h
    ref = solve_ivp(rhs, (0, t[-1]), [m0, P0], method="DOP853", rtol=1e-11, atol=1e-13, t_eval=t)
    m, P = _run_scalar(a, b, c, m0, P0, h, K)
    assert np.abs(m - ref.y[0]).max() <= 5e-5 * max(1.0, np.abs(ref.y[0]).max())
    assert np.abs(P - ref.y[1]).max() <= 5e-5 * max(ref.y[1].max(), 1e-3)
    # convergence: halving the step cuts the error by >= 6 (third order: Kutta's stages)
    m2, P2 = _run_scalar(a, b, c, m0, P0, h / 2, 2 * K)
    e1 = np.abs(P - ref.y[1]).max() + np.abs(m - ref.y[0]).max()
    e2 = np.abs(P2[::2] - ref.y[1]).max() + np.abs(m2[::2] - ref.y[0]).max()
    assert e2 <= e1 / 6 + 1e-13


def _rule_moments(model, m, P, ref, p, settings=SigmaPointSettings(), b_state=True):
    n, nq = model.n_state, model.n_noise
    nl = settings.states(model)
    d = len(nl)
    s, w0, wi = settings.weights(d)
    out = np.zeros(n), np.zeros((n, n)), np.zeros((n, n))
    spk._moments(model.tag, m, P, ref, p, s, w0, wi, nl, b_state, 1e-12, *out, np.empty((d, d)), np.empty((d, d)),
                 np.empty(d), np.empty(d, np.int64), np.empty(n), np.empty(n), np.empty((n, n)), np.empty((n, nq)),
                 np.zeros(nq), model.work(), np.empty(n, np.int64), np.empty((2 * d + 1, n, nq)), np.empty((n, nq)))
    return out


def test_fixedwing_moments_against_gaussian_sampling_with_psd_noise():
    """At a point of paper_fixedwing's flight (w0 = 1 - 13/9 < 0, B state-dependent): E[f],
    E[df/dX] and E[B B^T] of the rule against 40,000 samples of N(m, P); E[B B^T] PSD."""
    prep = prepared("paper_fixedwing.yaml")
    nom = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    sp = propagate_sigma_point(prep.model, prep.params, nom, prep.P0)
    k = 150
    m, P = sp.x[k].copy(), sp.P[k].copy()
    ref = nom.ref_fine[k * prep.grid.lc_substeps]
    f, A, Q = _rule_moments(prep.model, m, P, ref, prep.params)
    rng = np.random.default_rng(0)
    w, V = np.linalg.eigh(P)
    Z = rng.standard_normal((20_000, 14))
    X = m + np.concatenate([Z, -Z]) @ (V * np.sqrt(np.maximum(w, 0))).T
    F, AA, QQ = [], [], []
    for x in X:
        F.append(prep.model.f(x, ref, np.zeros(3), prep.params))
        a, b = prep.model.jacobians(x, ref, prep.params)
        AA.append(a)
        QQ.append(b @ b.T)
    Fm, Am, Qm = np.mean(F, 0), np.mean(AA, 0), np.mean(QQ, 0)
    sd = np.sqrt(np.diag(P))
    # in the units of the covariance flow: (E[A] P)_ij / sqrt(P_ii P_jj)
    flow, flow_ref = A @ P / np.outer(sd, sd).clip(1e-300), Am @ P / np.outer(sd, sd).clip(1e-300)
    assert np.abs(flow - flow_ref).max() <= 0.05 * np.abs(flow_ref).max()
    assert np.abs(f - Fm).max() <= 0.02 * np.abs(Fm).max()
    assert np.abs(Q - Qm).max() <= 0.02 * np.abs(Qm).max()
    assert np.linalg.eigvalsh(Q).min() >= -1e-12 * np.abs(Q).max()


def test_linear_quadrotor_equals_lc_and_mean_stays_nominal():
    """Without drag and with a frozen gust field (L huge) the quadrotor is linear: the sigma-point
    result must be LC's, whatever the spread of the points."""
    p = quadrotor.pack_params(1.5, 1.225, 0.1, 0.0, [1.0] * 3, [1.0] * 3, [1.0] * 3, [1.5, 1.5, 1.0],
                              [1e9] * 3, [0.0, 0.0, 0.0], 1.0)
    wp = np.array([[0, 0, 0], [10, 0, 20], [110, 0, 20.0]])
    desired = build_desired_trajectory(wp, [1.0, 10.0, 30.0], 2.0, True, True)
    grid = TimeGrid.covering(desired.t_end - desired.t_start, 0.01, 10)
    nom = simulate_nominal(QUADROTOR_MODEL, p, desired, grid)
    P0 = np.diag([0.5, 0.5, 0.2, 0.1, 0.1, 0.1, 1.0, 0.0, 2.0]) ** 2
    lc = propagate_covariance(QUADROTOR_MODEL, p, nom, P0)
    for settings in (SigmaPointSettings(), SigmaPointSettings(kappa=3.0)):
        sp = propagate_sigma_point(QUADROTOR_MODEL, p, nom, P0, settings)
        vs, vl = np.diagonal(sp.P, axis1=1, axis2=2), np.diagonal(lc.P, axis1=1, axis2=2)
        assert np.abs(vs - vl).max(axis=0)[:6] == pytest.approx(0, abs=1e-4 * vl.max())
        assert np.abs(sp.P - lc.P).max() <= 2e-4 * np.abs(lc.P).max()
        assert np.abs(sp.x - nom.x).max() <= 1e-3


@pytest.mark.parametrize("name,sig", [
    ("paper_quadrotor.yaml", list(range(quadrotor.P_SIG, quadrotor.P_SIG + 3))),
    # the fixed-wing's parameter vector also carries the gust coefficients derived from sigma
    # (pack_params): scale those with it
    ("paper_fixedwing.yaml", list(range(fixedwing.P_SU, fixedwing.P_SW + 1))
     + [fixedwing.P_CU, fixedwing.P_CV1, fixedwing.P_CV2, fixedwing.P_CW1, fixedwing.P_CW2])])
def test_small_gusts_recover_lc(name, sig):
    """Gusts scaled by 1e-3: the nonlinearity is invisible on the scale of P, so sigma-point = LC
    (to the two integrators' truncation levels) and the mean = the nominal."""
    prep = prepared(name)
    p = prep.params.copy()
    p[sig] *= 1e-3
    nom = simulate_nominal(prep.model, p, prep.desired, prep.grid)
    P0 = prep.P0 * 1e-6
    sp = propagate_sigma_point(prep.model, p, nom, P0)
    lc = propagate_covariance(prep.model, p, nom, P0)
    k = nom.t >= 2.0
    vs = np.diagonal(sp.position_cov, axis1=1, axis2=2)[k]
    vl = np.diagonal(lc.position_cov, axis1=1, axis2=2)[k]
    assert np.abs(vs / vl - 1).max() <= 1e-3
    assert np.abs(sp.x[:, :3] - nom.x[:, :3]).max() <= 2e-3


# ------------------------------------------------------------------------------------------
# positivity, batch, inputs
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name,stationary", [("paper_quadrotor.yaml", False), ("paper_fixedwing.yaml", False),
                                             ("paper_fixedwing.yaml", True)])
def test_positive_semidefinite_on_every_step(name, stationary):
    prep = prepared(name)
    nom = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    P0 = prep.P0.copy()
    if stationary:
        idx = [i for i, s in enumerate(prep.model.state_names) if s.startswith("eta")]
        P0[np.ix_(idx, idx)] = np.eye(len(idx)) * 0.5
    else:
        P0[:] = 0.0  # everything exactly known at t = 0: all points on the mean
    sp = propagate_sigma_point(prep.model, prep.params, nom, P0)
    assert np.all(np.isfinite(sp.P)) and np.all(np.isfinite(sp.x))
    assert np.array_equal(sp.P, sp.P.transpose(0, 2, 1))
    ev = np.linalg.eigvalsh(sp.P)
    assert np.all(ev.min(axis=1) >= -1e-12 * np.maximum(ev.max(axis=1), 0.0))
    assert np.array_equal(sp.t, nom.t) and sp.P.shape == (len(nom.t), prep.model.n_state, prep.model.n_state)
    assert sp.position_cov.shape == (len(nom.t), 3, 3)


def test_batch_equals_single_plans():
    prep = prepared("paper_quadrotor.yaml")
    g = prep.grid
    desired, params = [], []
    for b, dy in enumerate((0.0, 7.0, -12.0)):
        wp = prep.desired.waypoints.copy()
        wp[1:-1, 1] += dy
        desired.append(build_desired_trajectory(wp, prep.desired.corner_times, 2.0, True, True))
        p = prep.params.copy()
        p[quadrotor.P_SIG:quadrotor.P_SIG + 3] *= 0.6 + 0.4 * b
        params.append(p)
    params = np.array(params)
    x0 = np.array([prep.model.initial_state(d.sample(np.array([0.0]))[0], params[b])
                   for b, d in enumerate(desired)])
    P0 = np.repeat((np.eye(9) * 0.01)[None], 3, axis=0)
    _, rh = simulate_nominal_batch(prep.model, params, desired, g, x0)
    mb, Pb = propagate_sigma_point_batch(prep.model, params, x0, rh, P0, g.lc_dt)
    mf, Pf = propagate_sigma_point_batch(prep.model, params, x0, rh, P0, g.lc_dt, position_only=False)
    for b in range(3):
        nom = simulate_nominal(prep.model, params[b], desired[b], g)
        sp = propagate_sigma_point(prep.model, params[b], nom, P0[b])
        assert np.array_equal(mb[b], sp.x) and np.array_equal(Pb[b], sp.position_cov)
        assert np.array_equal(Pf[b], sp.P)
    assert not np.allclose(Pb[0], Pb[2])


def test_rejects_bad_P0():
    prep = prepared("paper_quadrotor.yaml")
    nom = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    with pytest.raises(ValueError, match="P0"):
        propagate_sigma_point(prep.model, prep.params, nom, np.eye(4))
    bad = np.eye(9)
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="P0"):
        propagate_sigma_point(prep.model, prep.params, nom, bad)


# ------------------------------------------------------------------------------------------
# against the Monte Carlo (10,000 runs)
# ------------------------------------------------------------------------------------------

def _compare(name, runs=10_000):
    from sutm.stages.mc import run_monte_carlo

    prep = prepared(name)
    nom = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    lc = propagate_covariance(prep.model, prep.params, nom, prep.P0)
    sp = propagate_sigma_point(prep.model, prep.params, nom, prep.P0)
    mc = run_monte_carlo(prep.model, prep.params, nom, prep.P0, ObstacleSet(), runs, prep.seed, 0)
    return compare_methods(mc, lc, sp, nom.x)


def _excess(c):
    """|rel dev| minus the MC's 95 % half-width, position channels, t >= 2 s (NaN where LC var ~ 0)."""
    use = c.t >= 2.0 - 1e-9
    return c.t[use], (np.abs(c.rel_dev) - c.ci_half)[use][:, :3]



def test_compare_methods_side_by_side_table():
    r = _compare("paper_quadrotor.yaml", runs=200)
    rows = r["table"]
    assert [row["channel"] for row in rows] == ["x", "y", "z", "vx", "vy", "vz"]
    for i, row in enumerate(rows):
        assert row["linear_max_abs_rel_dev"] == float(r["linear"].max_abs_dev[i])
        assert row["sigma_point_max_abs_rel_dev"] == float(r["sigma_point"].max_abs_dev[i])
        assert row["sigma_point_t_s"] >= 2.0 and row["sigma_point_ci95_half"] > 0
    # the sigma-point comparison measures the MC mean against the propagated mean, not the nominal
    assert not np.allclose(r["sigma_point"].mean_offset[50:], r["linear"].mean_offset[50:], equal_nan=True)

@pytest.mark.slow
def test_city_sigma_point_within_8_percent_of_mc_where_lc_is_not():
    r = _compare("city.yaml")
    t, ex = _excess(r["sigma_point"])
    assert np.nanmax(ex) <= 0.08, np.nanmax(ex, axis=0)
    _, ex_lc = _excess(r["linear"])
    assert np.nanmax(ex_lc[:, 1]) > 0.15  # LC's y: 24 % (so the comparison can fail)


@pytest.mark.slow
def test_paper_quadrotor_sigma_point_within_8_percent_of_mc():
    """Issue 20's done-when (10k runs, seed 1): every position variance within 8 % of the MC beyond
    its 95 % CI for t >= 2 s. Measured: x 2.7 %, y 7.9 %, z 7.8 % (max |dev| 7.2 / 12.3 / 11.9 %,
    y in cruise, z at the final hover); LC 93 / 150 / 30 %. With the points over all 9 states (the
    previous rule, +- 3 sigma) y was 15 %: the position directions add nothing to E[f], E[df/dX]
    (f is affine in them) and only pushed the points out to where |V_q| changes sign. What is left
    is the Gaussian closure: with exact Gaussian expectations (a 729-point Gauss-Hermite product on
    the 6 nonlinear states) the excess is x 2.7 %, y 5.6 %, z 8.9 % (README)."""
    r = _compare("paper_quadrotor.yaml")
    t, ex = _excess(r["sigma_point"])
    _, ex_lc = _excess(r["linear"])
    assert np.nanmax(ex) <= 0.08, np.nanmax(ex, axis=0)
    assert np.all(np.nanmax(ex_lc, axis=0) > 0.25)  # LC fails all three, so the test can fail
    sp_max = r["sigma_point"].max_abs_dev[:3]
    lc_max = r["linear"].max_abs_dev[:3]
    assert np.all(sp_max <= 0.4 * lc_max), (sp_max, lc_max)


@pytest.mark.slow
def test_paper_fixedwing_sigma_point_no_worse_than_lc():
    """Issue 20: on the fixed-wing the sigma point is no worse than LC, <= 5 % beyond the MC's CI.
    Measured (10k runs): max excess LC 5.5 % (y), sigma point 4.7 % (y; x 4.1 %). With the
    uncapped cubature rule (points at +- sqrt(13) = 3.6 sigma, where the bank, lift and acceleration
    limits act) x was 6.8 %; with points over all 14 states at +- sqrt(14) sigma 7.6 %."""
    r = _compare("paper_fixedwing.yaml")
    _, ex_sp = _excess(r["sigma_point"])
    _, ex_lc = _excess(r["linear"])
    assert np.nanmax(ex_sp) <= 0.05, np.nanmax(ex_sp, axis=0)
    assert np.nanmax(ex_sp) <= np.nanmax(ex_lc)
    assert np.nanmax(r["sigma_point"].max_abs_dev[:3]) <= np.nanmax(r["linear"].max_abs_dev[:3])


# ------------------------------------------------------------------------------------------
# wiring: scenario `propagation:` block -> PlanEvaluator (issue 20)
# ------------------------------------------------------------------------------------------

def _scenario_dict(name):
    import yaml

    return yaml.safe_load((ROOT / "scenarios" / name).read_text())


def test_propagation_block_defaults_and_one_line_errors():
    from sutm.pipeline.scenario import ScenarioError, parse_scenario

    d = _scenario_dict("paper_quadrotor.yaml")
    s = parse_scenario(d, "x.yaml")
    assert (s.propagation.method, s.propagation.alpha, s.propagation.kappa) == ("linear", 1.0, 0.0)
    d["propagation"] = {"method": "sigma_point", "alpha": 1.5, "kappa": 2.0}
    s = parse_scenario(d, "x.yaml")
    assert (s.propagation.method, s.propagation.alpha, s.propagation.kappa) == ("sigma_point", 1.5, 2.0)
    for bad, where in (({"method": "unscented"}, "propagation.method"), ({"alpha": 0.5}, "propagation.alpha"),
                       ({"kappa": -1.0}, "propagation.kappa"), ({"beta": 2.0}, "propagation")):
        d["propagation"] = bad
        with pytest.raises(ScenarioError) as exc:
            parse_scenario(d, "x.yaml")
        msg = str(exc.value)
        assert where in msg and "\n" not in msg.strip(), msg


def test_evaluator_selects_sigma_point_and_centres_the_tube_on_the_propagated_mean():
    from dataclasses import replace

    from sutm.pipeline.run import plan_evaluator
    from sutm.stages.evaluate import PlanEvaluator
    from sutm.stages.lc import LCResult

    prep = prepared("paper_quadrotor.yaml")
    ev_lin = plan_evaluator(prep)
    assert ev_lin.propagation == "linear"
    s = prep.scenario.model_copy(update={"propagation": prep.scenario.propagation.model_copy(
        update={"method": "sigma_point", "kappa": 1.0})})
    ev_sp = plan_evaluator(replace(prep, scenario=s))
    assert ev_sp.propagation == "sigma_point" and ev_sp.sigma_point == SigmaPointSettings(alpha=1.0, kappa=1.0)
    obstacles = prep.obstacles
    c_lin = ev_lin.evaluate(prep.desired, obstacles)
    c_sp = ev_sp.evaluate(prep.desired, obstacles)
    assert isinstance(c_lin.lc, LCResult) and not isinstance(c_lin.lc, spm.SigmaPointResult)
    assert isinstance(c_sp.lc, spm.SigmaPointResult)
    direct = propagate_sigma_point(prep.model, prep.params, c_sp.nominal, prep.P0, SigmaPointSettings(kappa=1.0))
    assert np.array_equal(c_sp.lc.P, direct.P) and np.array_equal(c_sp.lc.x, direct.x)
    k = c_sp.tube.index
    assert np.array_equal(c_sp.tube.center, direct.position_mean[k])
    assert np.array_equal(c_lin.tube.center, c_lin.nominal.x[k][:, :3])
    # the propagated mean separates from the nominal in gusts (the mean drag is not the drag of the mean)
    assert np.abs(c_sp.tube.center - c_lin.tube.center).max() > 1e-3
    # and the sigma-point tube is the larger one (LC is optimistic for this quadrotor)
    assert c_sp.tube.semi_axes[-50:].max() > c_lin.tube.semi_axes[-50:].max()
    with pytest.raises(ValueError, match="propagation"):
        PlanEvaluator(prep.model, prep.params, prep.P0, 0.01, 10, 0.999, propagation="unscented")
    with pytest.raises(ValueError, match="weights"):
        PlanEvaluator(prep.model, prep.params, prep.P0, 0.01, 10, 0.999, propagation="sigma_point",
                      sigma_point=SigmaPointSettings(alpha=0.5))


# ------------------------------------------------------------------------------------------
# both methods against the run's Monte Carlo: summary.json and the MCAP (issue 20)
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["linear", "sigma_point"])
def test_run_reports_both_propagations_against_its_monte_carlo(tmp_path, method):
    """Whichever method the scenario selects, the run computes the other too and writes one table:
    summary.json `propagation_comparison` == the MCAP's /sutm/mc/propagation_comparison ==
    compare_methods on the same Monte Carlo (recomputed here from the stages)."""
    import json

    from sutm.pipeline import report, runfile
    from sutm.pipeline import run as run_module
    from sutm.pipeline.scenario import load_scenario
    from sutm.stages.mc import run_monte_carlo

    path = ROOT / "scenarios" / "paper_quadrotor.yaml"
    s, text = load_scenario(path, {"monte_carlo.runs": 200, "propagation.method": method})
    prep = run_module.prepare(s, text, str(path))
    summary = run_module.run(prep, run_module.RunOptions(out_dir=tmp_path, figures=False))
    pc = summary["propagation_comparison"]
    assert pc["selected"] == method and pc["plan"] == "declared" and pc["runs"] == 200
    assert json.loads((tmp_path / "summary.json").read_text())["propagation_comparison"] == pc
    msgs = runfile.read_run(tmp_path / "paper_quadrotor.mcap").topics[runfile.TOPIC_MC_PROPAGATION]
    assert len(msgs) == 1 and json.loads(msgs[0][1]) == pc
    # the same numbers from the stages
    nom = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    lc = propagate_covariance(prep.model, prep.params, nom, prep.P0)
    sp = propagate_sigma_point(prep.model, prep.params, nom, prep.P0)
    mc = run_monte_carlo(prep.model, prep.params, nom, prep.P0, prep.obstacles, 200, prep.seed,
                         s.monte_carlo.keep_samples, lc=lc if method == "linear" else sp)
    ref = compare_methods(mc, lc, sp, nom.x)["table"]
    assert [c["channel"] for c in pc["channels"]] == ["x", "y", "z", "vx", "vy", "vz"]
    assert [c["kind"] for c in pc["channels"]] == ["position"] * 3 + ["velocity"] * 3
    for row, r in zip(pc["channels"], ref):
        for m in ("linear", "sigma_point"):
            assert row[f"{m}_max_abs_rel_dev"] == pytest.approx(r[f"{m}_max_abs_rel_dev"], rel=1e-12)
            assert row[f"{m}_excess_over_ci"] <= row[f"{m}_max_abs_rel_dev"]
    # LC's optimism on this quadrotor shows in the table (so the two columns are not one)
    assert pc["channels"][1]["linear_max_abs_rel_dev"] > 2 * pc["channels"][1]["sigma_point_max_abs_rel_dev"]
    assert any(r[0].startswith("MC vs propagation") and "sigma point" in r[1] and "LC" in r[1]
               for r in report.report_lines(summary))


def test_city_run_compares_both_methods_on_the_repaired_plan_too(tmp_path):
    """city with sigma_point selected: the declared plan's MC and the repaired plan's verification
    MC each get the side-by-side table (summary and two messages on the topic, plan named)."""
    import json

    from sutm.pipeline import runfile
    from sutm.pipeline import run as run_module
    from sutm.pipeline.scenario import load_scenario

    path = ROOT / "scenarios" / "city.yaml"
    s, text = load_scenario(path, {"monte_carlo.runs": 200, "propagation.method": "sigma_point"})
    summary = run_module.run(run_module.prepare(s, text, str(path)),
                             run_module.RunOptions(out_dir=tmp_path, figures=False))
    a, b = summary["propagation_comparison"], summary["propagation_comparison_replanned"]
    assert (a["plan"], b["plan"]) == ("declared", "replanned") and a["selected"] == b["selected"] == "sigma_point"
    msgs = runfile.read_run(tmp_path / "city.mcap").topics[runfile.TOPIC_MC_PROPAGATION]
    assert [json.loads(m[1]) for m in msgs] == [a, b]
    # LC's y optimism on the city plan (24 % at 10k runs) against the sigma point's few per cent
    for pc in (a, b):
        y = pc["channels"][1]
        assert y["channel"] == "y" and y["linear_max_abs_rel_dev"] > y["sigma_point_max_abs_rel_dev"]
