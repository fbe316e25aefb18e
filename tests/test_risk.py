"""Clopper-Pearson bounds, runs needed, and the LC Gaussian risk figure."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import binom

from sutm.stages.geometry import Prism
from sutm.stages.risk import (clopper_pearson_interval, cp_lower, cp_upper, decorrelation_window,
                              instant_probability, lc_risk, obstacle_halfspaces, runs_needed)

# (k, n, one-sided 95 % upper, one-sided 95 % lower, two-sided 95 % lower, two-sided 95 % upper),
# computed independently by 200-step bisection on scipy.stats.binom's CDF / survival function
# (the two-sided pair is what statsmodels' proportion_confint(method="beta") returns).
KNOWN = [
    (0, 3000, 0.000998079011996587, 0.0, 0.0, 0.0012288708038255118),
    (0, 10, 0.25886555089305224, 0.0, 0.0, 0.3084971078187608),
    (3, 100, 0.07571079374983009, 0.008225829107652686, 0.006229971538306393, 0.08517605297428005),
    (612, 10000, 0.06528823876063487, 0.05730228635246287, 0.056580357270024785, 0.06607717627225432),
    (95, 100000, 0.0011265443745495363, 0.0007956200290361056, 0.0007686726174969853, 0.0011612030076373387),
    (10, 10, 1.0, 0.7411344491069478, 0.6915028921812392, 1.0),
]


@pytest.mark.parametrize("k,n,up,lo,lo2,up2", KNOWN)
def test_clopper_pearson_known_values(k, n, up, lo, lo2, up2):
    assert cp_upper(k, n) == pytest.approx(up, rel=1e-9, abs=1e-15)
    assert cp_lower(k, n) == pytest.approx(lo, rel=1e-9, abs=1e-15)
    l2, u2 = clopper_pearson_interval(k, n)
    assert l2 == pytest.approx(lo2, rel=1e-9, abs=1e-15) and u2 == pytest.approx(up2, rel=1e-9, abs=1e-15)


def test_clopper_pearson_vectorized_and_defining_equation():
    k = np.array([0, 1, 5, 50, 199])
    n = np.array([200, 200, 200, 200, 200])
    u, lo = cp_upper(k, n), cp_lower(k, n)
    assert u.shape == (5,) and np.all(lo < k / n + 1e-15) and np.all(u > k / n)
    # the defining tail equations of the exact bounds
    assert np.allclose(binom.cdf(k, n, u), 0.05, rtol=1e-8)
    assert np.allclose(binom.sf(k[1:] - 1, n[1:], lo[1:]), 0.05, rtol=1e-8)
    assert cp_upper(0, 3000) == pytest.approx(1 - 0.05 ** (1 / 3000), rel=1e-12)


@pytest.mark.parametrize("k,n", [(-1, 10), (11, 10), (0, 0), (1.5, 10), (np.nan, 10)])
def test_clopper_pearson_rejects_bad_counts(k, n):
    with pytest.raises(ValueError):
        cp_upper(k, n)


def test_runs_needed_zero_and_k_events():
    # n >= ln(0.05)/ln(1 - p): 2994.2 -> 2995 for 1e-3 (the rounded 3/p rule says ~2,996)
    assert runs_needed(1e-3) == math.ceil(math.log(0.05) / math.log1p(-1e-3)) == 2995
    assert runs_needed(1e-4) == 29956
    for p, k in [(1e-3, 0), (1e-3, 3), (0.01, 10), (0.2, 1)]:
        n = runs_needed(p, k)
        assert cp_upper(k, n) <= p < cp_upper(k, n - 1)
    with pytest.raises(ValueError):
        runs_needed(0.0)


def _box(cx=0.0, cy=0.0, lx=10.0, ly=10.0, z0=0.0, z1=10.0):
    return Prism.box("b", (cx, cy), (lx, ly), z0, z1)


def test_instant_probability_single_face_is_exact_and_bounds_sampled_truth():
    # a huge box whose only relevant face is x >= 5: P(inside) = P(x >= 5) exactly
    big = Prism.box("big", (5.0 + 5e3, 0.0), (1e4, 1e4), -1e4, 1e4)
    m = np.array([[2.0, 0.0, 0.0], [5.0, 0.0, 0.0], [8.0, 0.0, 0.0]])
    S = np.broadcast_to(np.diag([4.0, 1.0, 1.0]), (3, 3, 3)).copy()
    p = instant_probability(m, S, obstacle_halfspaces([big]))[:, 0]
    from scipy.stats import norm
    assert np.allclose(p, norm.sf((5.0 - m[:, 0]) / 2.0), rtol=1e-12)
    # a small rotated box near a correlated Gaussian: the bound is >= the sampled probability
    rng = np.random.default_rng(3)
    pr = Prism.box("r", (2.0, 1.0), (3.0, 2.0), 0.0, 2.0, yaw=0.4)
    L = np.array([[1.0, 0, 0], [0.6, 0.8, 0], [0.1, -0.2, 0.7]])
    cov = L @ L.T
    mean = np.array([0.0, 0.0, 1.0])
    z = rng.multivariate_normal(mean, cov, 400_000)
    A, b = pr.halfspaces()
    truth = np.mean(np.all(z @ A.T <= b, axis=1))
    bound = instant_probability(mean[None], cov[None], [(A, b)])[0, 0]
    assert truth > 1e-3 and bound >= truth - 3 * math.sqrt(truth / 4e5)


def test_instant_probability_zero_covariance_and_shapes():
    pr = _box()
    m = np.array([[0.0, 0.0, 5.0], [20.0, 0.0, 5.0], [5.0, 0.0, 5.0]])  # inside, outside, on a face
    p = instant_probability(m, np.zeros((3, 3, 3)), obstacle_halfspaces([pr, _box(cx=100.0)]))
    assert p.shape == (3, 2)
    assert p[0, 0] == 1.0 and p[1, 0] == 0.0 and p[2, 0] == 1.0 and np.all(p[:, 1] == 0.0)
    with pytest.raises(ValueError):
        instant_probability(m[:, :2], np.zeros((3, 3, 3)), obstacle_halfspaces([pr]))
    with pytest.raises(ValueError):
        instant_probability(m * np.nan, np.zeros((3, 3, 3)), obstacle_halfspaces([pr]))


def test_instant_probability_blocks_do_not_change_results():
    rng = np.random.default_rng(0)
    M = 301
    m = rng.normal(0, 8, (M, 3))
    G = rng.normal(0, 1, (M, 3, 3))
    S = G @ np.swapaxes(G, 1, 2)
    hs = obstacle_halfspaces([_box(), _box(cx=12.0, lx=4.0), Prism.polygon("p", [[0, 20], [6, 22], [3, 27]], 0, 9)])
    assert np.array_equal(instant_probability(m, S, hs, block=7), instant_probability(m, S, hs))


def test_lc_risk_windows_and_union():
    t = np.arange(0.0, 10.0 + 1e-9, 0.5)  # 21 instants
    M = len(t)
    m = np.zeros((M, 3))
    m[:, 0] = 3.0  # 2 m outside the face x = 5 of a wide box
    S = np.broadcast_to(np.eye(3), (M, 3, 3)).copy()
    big = Prism.box("big", (5.0 + 5e3, 0.0), (1e4, 1e4), -1e4, 1e4)
    r = lc_risk(t, m, S, obstacle_halfspaces([big]), window_s=2.0, obstacle_names=["big"])
    p1 = r.per_instant[0, 0]
    assert r.windowed[0] == pytest.approx(6 * p1)  # windows [0,2),[2,4),...,[10,12): 6 windows
    assert r.union_instants[0] == pytest.approx(M * p1)
    assert r.any_windowed == pytest.approx(6 * p1) and r.table()[0]["obstacle"] == "big"
    with pytest.raises(ValueError):
        lc_risk(t, m, S, obstacle_halfspaces([big]), window_s=0.0)


def test_decorrelation_window():
    assert decorrelation_window([200.0, 200.0, 50.0], 10.0, floor=0.0) == pytest.approx(20.0)
    assert decorrelation_window([100.0], 0.0) == pytest.approx(100.0)  # floor 1 m/s
    with pytest.raises(ValueError):
        decorrelation_window([0.0], 5.0)


# --- whole-flight Rice bound ---------------------------------------------------------------

from sutm.stages.risk import rice_entry_bound, velocity_moments  # noqa: E402


def _harmonic_process(n_paths, t, sig, om, rng, m0):
    """z(t) = m0 + sum_c sig_c (xi_c cos(om_c t) + zeta_c sin(om_c t)): stationary Gaussian, smooth,
    Var z_c = sig_c^2, Cov(z_c, zdot_c) = 0, Var zdot_c = (sig_c om_c)^2."""
    xi = rng.standard_normal((n_paths, 1, 3))
    ze = rng.standard_normal((n_paths, 1, 3))
    ph = om[None, None, :] * t[None, :, None]
    return m0 + sig * (xi * np.cos(ph) + ze * np.sin(ph))


def _moments(t, sig, om, m0):
    M = len(t)
    S = np.broadcast_to(np.diag(sig**2), (M, 3, 3)).copy()
    W = np.broadcast_to(np.diag((sig * om) ** 2), (M, 3, 3)).copy()
    return np.broadcast_to(m0, (M, 3)).copy(), S, np.zeros((M, 3)), np.zeros((M, 3, 3)), W


@pytest.mark.parametrize("c", [1.5, 2.5, 3.5])
def test_rice_bound_half_space_matches_the_rice_formula_and_bounds_simulation(c):
    rng = np.random.default_rng(11)
    sig, om, m0 = np.array([1.0, 1.0, 1.0]), np.array([0.7, 0.3, 0.5]), np.zeros(3)
    t = np.linspace(0.0, 20.0, 2001)
    big = Prism.box("big", (c + 5e3, 0.0), (1e4, 1e4), -1e4, 1e4)  # {x >= c}
    eb = rice_entry_bound(t, *_moments(t, sig, om, m0), obstacle_halfspaces([big]))
    from scipy.stats import norm
    rice = norm.sf(c) + 20.0 * om[0] / (2 * np.pi) * np.exp(-0.5 * c * c)
    assert eb.per_obstacle[0] == pytest.approx(min(rice, 1.0), rel=1e-3)
    z = _harmonic_process(20000, t[::4], sig, om, rng, m0)
    ever = np.mean(np.any(z[:, :, 0] >= c, axis=1))
    assert eb.per_obstacle[0] >= ever


def test_rice_bound_small_prism_bounds_simulation():
    rng = np.random.default_rng(5)
    sig, om = np.array([1.5, 1.0, 0.5]), np.array([0.6, 0.9, 0.4])
    m0 = np.array([0.0, 0.0, 10.0])
    t = np.linspace(0.0, 30.0, 1501)
    pr = Prism.box("b", (3.0, 1.0), (2.0, 4.0), 0.0, 12.0, yaw=0.3)
    eb = rice_entry_bound(t, *_moments(t, sig, om, m0), obstacle_halfspaces([pr]), ["b"])
    z = _harmonic_process(20000, t[::3], sig, om, rng, m0)
    A, b = pr.halfspaces()
    ever = np.mean(np.any(np.all(z @ A.T <= b, axis=-1), axis=1))
    assert 0.005 < ever <= eb.per_obstacle[0] <= 5 * ever
    assert eb.any == pytest.approx(eb.per_obstacle[0]) and eb.rate.shape == (len(t), 1)


def test_velocity_moments_selects_the_velocity_block():
    rng = np.random.default_rng(1)
    G = rng.normal(size=(4, 6, 6))
    P = G @ np.swapaxes(G, 1, 2)
    J = np.zeros((4, 3, 6))
    J[:, :, 3:] = np.eye(3)
    cpv, cvv = velocity_moments(P, J)
    assert np.allclose(cpv, P[:, :3, 3:]) and np.allclose(cvv, P[:, 3:, 3:])


@pytest.mark.slow
def test_city_declared_plan_lc_bounds_against_monte_carlo():
    """city.yaml's declared plan (~6 % of runs enter b23): the Rice bound from LC is >= the Monte
    Carlo's 95 % Clopper-Pearson lower bound (measured 0.166 vs 0.061 at 10k runs), while the
    windowed per-instant estimate is not conservative here (0.023: LC's lateral variance is
    optimistic for this quadrotor, see the README)."""
    from pathlib import Path

    from sutm.pipeline.run import prepare, tube_and_scan
    from sutm.pipeline.scenario import gust_parameters, load_scenario
    from sutm.stages.lc import propagate_covariance
    from sutm.stages.mc import run_monte_carlo
    from sutm.stages.nominal import simulate_nominal

    path = Path(__file__).resolve().parents[1] / "scenarios" / "city.yaml"
    s, text = load_scenario(path)
    prep = prepare(s, text, str(path))
    nom = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    lc = propagate_covariance(prep.model, prep.params, nom, prep.P0)
    tube, _ = tube_and_scan(prep, nom, lc)
    idx = tube.index
    J = np.array([prep.model.jacobians(nom.x[i], nom.ref[i], prep.params)[0][:3] for i in idx])
    vel = np.gradient(nom.x[:, :3], nom.t, axis=0)[idx]
    cpv, cvv = velocity_moments(lc.P[idx], J, prep.model.position_index)
    hs = obstacle_halfspaces(prep.obstacles.prisms)
    names = prep.obstacles.names
    rice = rice_entry_bound(tube.t, tube.center, tube.cov, vel, cpv, cvv, hs, names)
    runs = 4000
    mc = run_monte_carlo(prep.model, prep.params, nom, prep.P0, prep.obstacles, runs, prep.seed, 0)
    b23 = names.index("b23")
    k = int(mc.collision_count[b23])
    assert k > 100  # a measurable rate
    assert rice.per_obstacle[b23] >= cp_lower(k, runs)
    assert rice.per_obstacle[b23] <= 10 * cp_upper(k, runs)  # conservative, not vacuous
    # every other building: MC saw (almost) nothing and the bound says so too
    others = np.delete(np.arange(len(names)), b23)
    assert np.all(rice.per_obstacle[others] < 1e-6) and mc.collision_count[others].sum() == 0
    _, L = gust_parameters(s)
    V = float(np.linalg.norm(nom.x[:, 3:6] - np.asarray(s.wind.mean), axis=1).mean())
    win = lc_risk(tube.t, tube.center, tube.cov, hs, decorrelation_window(L, V), names)
    assert win.windowed[b23] < k / runs < rice.per_obstacle[b23]


# --- the fast Rice bound: exact terms only near buildings, a proven bound elsewhere ----------------

from sutm.stages.risk_near import (far_entry_rate_bound, prism_surface_areas, rice_entry_bound_near,  # noqa: E402
                                   risk_tables)


def _joint(rng, scale_z=1.0, scale_v=1.0):
    G = rng.normal(size=(6, 6))
    J = G @ G.T / 6 + 0.05 * np.eye(6)
    D = np.diag([scale_z] * 3 + [scale_v] * 3)
    J = D @ J @ D
    return J[:3, :3], J[:3, 3:], J[3:, 3:]


def _true_entry_rate(m, S, vbar, C, W, prism, n=48):
    """Belyaev's surface form of the Rice formula by Gauss-Legendre quadrature over each face of a
    box: int_dB E[(v . n_in)^+ | z] p(z) dS, the Gaussian conditionals of (z, v) evaluated directly."""
    from scipy.stats import multivariate_normal, norm

    Si = np.linalg.inv(S)
    Wc = W - C.T @ Si @ C
    x, w = np.polynomial.legendre.leggauss(n)
    lo = np.r_[prism.footprint.min(axis=0), prism.z_min]
    hi = np.r_[prism.footprint.max(axis=0), prism.z_max]
    total = 0.0
    for ax in range(3):
        for side, val in ((-1.0, lo[ax]), (1.0, hi[ax])):
            u, v = [k for k in range(3) if k != ax]
            au = 0.5 * (hi[u] - lo[u]) * x + 0.5 * (hi[u] + lo[u])
            av = 0.5 * (hi[v] - lo[v]) * x + 0.5 * (hi[v] + lo[v])
            U, V = np.meshgrid(au, av, indexing="ij")
            Z = np.zeros(U.shape + (3,))
            Z[..., ax], Z[..., u], Z[..., v] = val, U, V
            n_in = np.zeros(3)
            n_in[ax] = -side
            mu = (vbar + (Z - m) @ Si @ C) @ n_in
            sd = math.sqrt(max(n_in @ Wc @ n_in, 0.0))
            eplus = sd * norm.pdf(mu / sd) + mu * norm.cdf(mu / sd)
            p = multivariate_normal(m, S).pdf(Z)
            jac = 0.25 * (hi[u] - lo[u]) * (hi[v] - lo[v])
            total += jac * np.einsum("i,j,ij->", w, w, eplus * p)
    return total


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_far_entry_rate_bound_bounds_the_true_entry_rate(seed):
    """The cheap bound is >= the entry rate integrated over the surface independently (quadrature of
    the Gaussian conditionals), at separations from just past d = 1 to far; +inf below d = 1."""
    rng = np.random.default_rng(seed)
    S, C, W = _joint(rng, 1.0, 2.0)
    vbar = rng.normal(0, 2, 3)
    lmax = np.linalg.eigvalsh(S)[-1]
    box = Prism.box("b", (0.0, 0.0), (6.0, 4.0), 0.0, 5.0)
    lo = np.r_[box.footprint.min(axis=0), box.z_min]
    hi = np.r_[box.footprint.max(axis=0), box.z_max]
    area = prism_surface_areas([box])
    assert area[0] == pytest.approx(2 * 24 + 20 * 5)
    checked = 0
    for d in (1.2, 2.0, 3.0, 5.0, 8.0):
        m = np.array([hi[0] + d * math.sqrt(lmax), 0.3, 2.0])  # d = dist / sqrt(lambda_max)
        bound = far_entry_rate_bound(m[None], S[None], vbar[None], C[None], W[None], lo[None], hi[None], area)[0, 0]
        truth = _true_entry_rate(m, S, vbar, C, W, box)
        assert np.isfinite(bound) and bound >= truth, (d, bound, truth)
        checked += truth > 1e-12
    assert checked >= 2  # not only vacuous comparisons
    m = np.array([hi[0] + 0.5 * math.sqrt(lmax), 0.0, 2.0])
    assert far_entry_rate_bound(m[None], S[None], vbar[None], C[None], W[None], lo[None], hi[None], area)[0, 0] == np.inf


def test_rice_entry_bound_near_equals_the_full_bound():
    """A flight past a row of buildings (near ones, far ones, one it flies through): the fast bound
    equals `rice_entry_bound` on the buildings that matter, to round-off; the far pairs add at most
    rate_eps x duration each and are reported; rate_eps = 0 skips only pairs whose bound is 0."""
    rng = np.random.default_rng(4)
    M = 400
    t = np.linspace(0.0, 60.0, M)
    m = np.column_stack([-150 + 5.0 * t, 2.0 * np.sin(t / 7), np.full(M, 30.0)])
    S = np.empty((M, 3, 3))
    C = np.empty((M, 3, 3))
    W = np.empty((M, 3, 3))
    for i in range(M):
        S[i], C[i], W[i] = _joint(rng, 0.4 + 0.01 * i, 0.8)
    v = np.tile([5.0, 0.0, 0.0], (M, 1))
    prisms = [Prism.box(f"b{k}", (-150 + 40 * k, 12.0 + 30 * (k % 3)), (20, 12), 0.0, 60.0, yaw=0.1 * k)
              for k in range(8)]
    prisms.append(Prism.polygon("tower", [[60, -8], [70, -3], [68, 6], [58, 4]], 0.0, 80.0))
    prisms.append(Prism.box("through", (0.0, 0.0), (4, 4), 0.0, 31.0))
    hs = obstacle_halfspaces(prisms)
    full = rice_entry_bound(t, m, S, v, C, W, hs)
    tabs = risk_tables(prisms)
    fast = rice_entry_bound_near(t, m, S, v, C, W, tabs)
    assert 0 < fast.n_exact < fast.n_pairs
    assert np.all(fast.far <= 1e-18 * 60.0 + 1e-300)
    big = full.per_obstacle > 1e-6
    assert big.sum() >= 2
    # relative agreement where the figure is not negligible, and within 1e-14 absolute everywhere (the
    # far pairs' exact terms, dropped, are below 1e-18/s x 60 s; the cheap bound takes their place)
    assert np.allclose(fast.per_obstacle[big], full.per_obstacle[big], rtol=1e-12, atol=0)
    assert np.all(np.abs(fast.per_obstacle - full.per_obstacle) <= 1e-14 + 1e-12 * full.per_obstacle)
    assert fast.any == pytest.approx(full.any, rel=1e-12, abs=1e-15)
    exact = rice_entry_bound_near(t, m, S, v, C, W, tabs, rate_eps=0.0)  # skips only pairs whose bound underflows to 0
    assert fast.n_exact < exact.n_exact <= exact.n_pairs and np.all(exact.far == 0.0)
    assert np.all(np.abs(exact.per_obstacle - full.per_obstacle) <= 1e-14 + 1e-12 * full.per_obstacle)


def test_compiled_pair_rate_equals_the_numpy_form():
    """The compiled per-pair Rice rate (`_pair_rate`, what rice_entry_bound_near runs) equals the
    vectorized numpy form to round-off: near pairs (the conditional face probabilities computed),
    far ones (cut off by FLUX_FLOOR), a degenerate covariance along a face, 5- to 12-face prisms."""
    from scipy.special import ndtr

    from sutm.stages.risk_near import _ndtr, _pair_rate, _rice_rate_pairs

    x = np.concatenate([np.linspace(-40, 40, 2001), [-np.inf, np.inf, 0.0, -0.70710678, 0.70710678]])
    # libm against cephes: ~5e-14 relative in the far tails; scipy flushes subnormals to 0
    assert np.allclose([_ndtr(v) for v in x], ndtr(x), rtol=1e-12, atol=1e-300)
    rng = np.random.default_rng(21)
    checked_near = 0
    for trial in range(200):
        F = [5, 6, 8, 12][trial % 4] if trial % 5 else 6
        if trial % 5:
            ang = np.sort(rng.uniform(0, 2 * np.pi, F - 2))
            fp = rng.uniform(-20, 20, 2) + rng.uniform(2, 15) * np.stack([np.cos(ang), np.sin(ang)], 1)
            prism = Prism.polygon("p", fp, 0.0, float(rng.uniform(5, 60)))
        else:
            prism = Prism.box("b", (0, 0), (10, 6), 0.0, 30.0)
        A, b = prism.halfspaces()
        S, C, W = _joint(rng, rng.uniform(0.1, 3), rng.uniform(0.1, 3))
        if trial % 17 == 0:  # singular along x
            S = np.diag([0.0, S[1, 1], S[2, 2]])
            C[0] = 0.0
        m = rng.normal(0, 1, 3) * rng.choice([2.0, 10.0, 60.0]) + np.r_[0, 0, 15]
        v = rng.normal(0, 3, 3)
        want = _rice_rate_pairs(m[None], S[None], v[None], C[None], W[None], A[None], b[None])[0]
        s = np.empty((6, len(b)))
        got = _pair_rate(m, S, v, C, W, np.ascontiguousarray(A), np.ascontiguousarray(b), 0, len(b), *s)
        # below ~1e-150 /s the two differ by more than round-off of the result: E[X^-] = sd phi(r) - mu
        # Phi(-r) cancels at large r, where libm's erfc and cephes' differ by ~5e-14 relative
        assert abs(got - want) <= 1e-11 * want + 1e-150, (trial, got, want)
        checked_near += want > 1e-6
    assert checked_near > 20


def test_instant_terms_equal_their_definitions():
    """sqrt(lambda_max), the Gaussian density prefactor, |vbar| + sqrt(tr W) and kappa = sqrt(tr(C^T
    S^-1 C)) of the compiled per-instant pass against numpy's eigvalsh, det and inv."""
    from sutm.stages.risk_near import _instant_terms

    rng = np.random.default_rng(5)
    S, C, W = map(np.array, zip(*[_joint(rng, rng.uniform(0.1, 3), rng.uniform(0.1, 3)) for _ in range(50)]))
    v = rng.normal(0, 3, (50, 3))
    S[7] = np.diag([0.0, 1.0, 2.0])  # not positive definite: ok False
    sl, pref, a, kappa, ok = _instant_terms(S, C, W, v)
    lam = np.linalg.eigvalsh(S)
    good = lam[:, 0] > 0
    assert np.array_equal(ok, good) and not ok[7]
    assert np.allclose(sl[good], np.sqrt(lam[good, 2]), rtol=1e-14)
    assert np.allclose(pref[good], (2 * np.pi) ** -1.5 / np.sqrt(np.linalg.det(S[good])), rtol=1e-12)
    assert np.allclose(a, np.linalg.norm(v, axis=1) + np.sqrt(np.trace(W, axis1=1, axis2=2)), rtol=1e-14)
    k2 = np.einsum("nji,njk,nki->n", C[good], np.linalg.inv(S[good]), C[good])
    assert np.allclose(kappa[good], np.sqrt(k2), rtol=1e-10)
