"""Monte Carlo stage: RNG, Euler-Maruyama + accumulators against exact discrete covariances on
linear systems, MC vs LC on linear and nonlinear cases, collision fractions against closed forms,
determinism and memory."""

from __future__ import annotations

import math
import tracemalloc

import numba
import numpy as np
import pytest
from scipy import stats

from sutm.stages import mc, rng
from sutm.stages.geometry import ObstacleSet, Prism
from sutm.stages.lc import propagate_covariance
from sutm.stages.models import QUADROTOR_MODEL, quadrotor
from sutm.stages.nominal import TimeGrid, simulate_nominal
from sutm.stages.trajectory import build_desired_trajectory

NO_OBSTACLES = ObstacleSet()


def bonferroni_z(n_tests: int, family_alpha: float = 1e-3) -> float:
    """Two-sided critical |z| for n_tests tests at family-wise error rate family_alpha."""
    return float(stats.norm.isf(family_alpha / (2 * n_tests)))


def hover_params(drag=0.0, gains=(1.0, 1.0, 1.0), sigma=(1.5, 1.5, 1.0), length=(100.0, 100.0, 20.0),
                 floor=1.0):
    kq, ka, lam = gains
    return quadrotor.pack_params(1.5, 1.225, 0.1, drag, [kq] * 3, [ka] * 3, [lam] * 3, list(sigma),
                                 list(length), [0.0, 0.0, 0.0], floor)


def hover_nominal(p, dt, substeps, n_out, z=10.0):
    hover = np.array([[0.0, 0.0, z], [0.0, 0.0, z + 1e-9]])
    desired = build_desired_trajectory(hover, [0.0, 1e9], 1.0, True, True)
    return simulate_nominal(QUADROTOR_MODEL, p, desired, TimeGrid(dt=dt, lc_substeps=substeps, n_out=n_out))


def em_discrete_covariance(A, Q, P0, dt, steps):
    """Exact covariance after `steps` Euler-Maruyama steps of the linear SDE dx = A x dt + dW,
    E[dW dW'] = Q dt: P_{k+1} = F P_k F' + Q dt, F = I + A dt."""
    F = np.eye(A.shape[0]) + dt * A
    P = P0.copy()
    for _ in range(steps):
        P = F @ P @ F.T + Q * dt
    return P


def cov_z_scores(S, P, N, idx):
    """z-scores of sample covariance entries S[i, j] against the truth P for Gaussian data:
    Var(S_ij) = (P_ii P_jj + P_ij^2) / (N - 1); entries whose truth has zero variance are skipped."""
    z = []
    for a in idx:
        for b in idx:
            if b < a:
                continue
            v = (P[a, a] * P[b, b] + P[a, b] ** 2) / (N - 1)
            if v > 0:
                z.append((S[a, b] - P[a, b]) / math.sqrt(v))
    return np.array(z)


# ------------------------------------------------------------------------------------------
# random numbers
# ------------------------------------------------------------------------------------------

M64 = (1 << 64) - 1


def _ref_splitmix(x):
    x = (x + 0x9E3779B97F4A7C15) & M64
    z = x
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
    return x, z ^ (z >> 31)


def _ref_xoshiro(s):
    rotl = lambda x, k: ((x << k) | (x >> (64 - k))) & M64  # noqa: E731
    result = (rotl((s[0] + s[3]) & M64, 23) + s[0]) & M64
    t = (s[1] << 17) & M64
    s[2] ^= s[0]
    s[3] ^= s[1]
    s[1] ^= s[2]
    s[0] ^= s[3]
    s[2] ^= t
    s[3] = rotl(s[3], 45)
    return result


def test_xoshiro256pp_and_splitmix_seeding_match_reference():
    key = 0x0123456789ABCDEF
    st = np.empty(4, np.uint64)
    rng.seed_state(np.uint64(key), st)
    x, ref_state = key, []
    for _ in range(4):
        x, z = _ref_splitmix(x)
        ref_state.append(z)
    assert [int(v) for v in st] == ref_state
    out = np.empty(50, np.uint64)
    rng.fill_uint64(st, out)
    s = list(ref_state)
    assert [int(v) for v in out] == [_ref_xoshiro(s) for _ in range(50)]
    assert [int(v) for v in st] == s


def test_ziggurat_normals_moments_distribution_and_tail():
    # tables: numpy's ziggurat_constants.h values of the base layer
    assert abs(int(rng.ZIG_KI[0]) - 0x000EF33D8025EF6A) < 8 and rng.ZIG_KI[1] == 0
    assert rng.ZIG_WI[0] == pytest.approx(8.68362706080130616e-16, rel=1e-14)
    assert rng.ZIG_FI[0] == 1.0 and rng.ZIG_FI[255] == pytest.approx(math.exp(-0.5 * rng.ZIG_R ** 2))
    N = 2_000_000
    x = rng.normals(seed=11, index=3, count=N)
    assert np.all(np.isfinite(x))
    z = bonferroni_z(6)
    assert abs(x.mean()) < z / math.sqrt(N)
    assert abs(x.var() - 1.0) < z * math.sqrt(2.0 / N)
    assert abs(stats.skew(x)) < z * math.sqrt(6.0 / N)
    assert abs(stats.kurtosis(x)) < z * math.sqrt(24.0 / N)
    # the whole shape (incl. the wedges of the layers): 400 equiprobable bins
    edges = stats.norm.ppf(np.linspace(0, 1, 401))
    counts = np.histogram(x, edges)[0]
    assert stats.chisquare(counts).pvalue > 1e-4
    # the tail beyond the base layer (exponential-rejection branch)
    p_tail = 2 * stats.norm.sf(rng.ZIG_R)
    k = np.sum(np.abs(x) > rng.ZIG_R)
    assert abs(k - N * p_tail) < z * math.sqrt(N * p_tail)
    assert np.sum(x > 4.5) > 0 and np.sum(x < -4.5) > 0
    # the sign is independent of the magnitude
    assert abs(np.mean(x[np.abs(x) > 2.0] > 0) - 0.5) < z * 0.5 / math.sqrt(np.sum(np.abs(x) > 2.0))


def test_streams_are_reproducible_and_uncorrelated():
    N = 200_000
    a = rng.normals(5, 0, N)
    assert np.array_equal(a, rng.normals(5, 0, N))
    z = bonferroni_z(4)
    for other in (rng.normals(5, 1, N), rng.normals(6, 0, N)):
        assert abs(np.corrcoef(a, other)[0, 1]) < z / math.sqrt(N)
    assert abs(np.corrcoef(a[:-1], a[1:])[0, 1]) < z / math.sqrt(N)  # serial correlation
    assert abs(np.corrcoef(a[:-1] ** 2, a[1:] ** 2)[0, 1]) < z / math.sqrt(N)


def test_initial_sqrt_handles_singular_covariances():
    v = np.array([1.0, 2.0, 0.0, -1.0])
    P0 = np.outer(v, v) + np.diag([0.0, 0.5, 0.0, 0.0])  # rank 2
    S = mc.initial_sqrt(P0)
    assert np.allclose(S @ S.T, P0, atol=1e-12)
    assert np.all(S[2] == 0.0)
    with pytest.raises(ValueError):
        mc.initial_sqrt(np.diag([1.0, -0.1]))
    with pytest.raises(ValueError):
        mc.initial_sqrt(np.array([[1.0, 0.1], [0.0, 1.0]]))


def test_wilson_interval_matches_scipy():
    for k, n in ((0, 1000), (3, 1000), (500, 1000), (1000, 1000), (17, 40)):
        lo, hi = mc.wilson_interval(np.array([k]), n)
        ci = stats.binomtest(k, n).proportion_ci(0.95, method="wilson")
        assert lo[0] == pytest.approx(ci.low, abs=1e-9) and hi[0] == pytest.approx(ci.high, abs=1e-9)


# ------------------------------------------------------------------------------------------
# Euler-Maruyama and accumulators on linear systems
# ------------------------------------------------------------------------------------------

def test_ou_gust_filters_match_exact_em_covariance_and_lc():
    """Hovering, drag-free quadrotor with exactly known r, V0: V0 stays 0, so each gust filter
    state is an Ornstein-Uhlenbeck process eta' = -(V_floor / L_i) eta + n_i (rates 1, 0.5, 0.25
    1/s). MC covariance == exact EM covariance within sampling error (z-test, Bonferroni) and
    == LC within sampling error plus the (computed) EM discretization bias."""
    p = hover_params(length=(1.0, 2.0, 4.0), floor=1.0)
    dt, sub, K = 0.01, 10, 100  # 10 s
    nominal = hover_nominal(p, dt, sub, K)
    P0 = np.zeros((9, 9))
    P0[6, 6], P0[8, 8], P0[6, 8], P0[8, 6] = 0.3, 0.2, 0.1, 0.1  # eta_y starts known exactly
    N = 20000
    res = mc.run_monte_carlo(QUADROTOR_MODEL, p, nominal, P0, NO_OBSTACLES, N, seed=3, keep_samples=4)
    lc = propagate_covariance(QUADROTOR_MODEL, p, nominal, P0)
    A, B = QUADROTOR_MODEL.jacobians(nominal.x[0], nominal.ref[0], p)
    assert np.allclose(np.diag(A)[6:], [-1.0, -0.5, -0.25])
    eta = [6, 7, 8]
    times = (5, 20, 50, 100)
    z_crit = bonferroni_z(len(times) * 9)
    for k in times:
        exact = em_discrete_covariance(A, B @ B.T, P0, dt, k * sub)
        z = cov_z_scores(res.cov[k], exact, N, eta)
        assert np.all(np.abs(z) < z_crit), (k, z)
        zm = (res.mean[k, eta] - nominal.x[k, eta]) / np.sqrt(np.diag(exact)[eta] / N)
        assert np.all(np.abs(zm) < z_crit)
        # against the continuous-time LC: add the known EM bias to the tolerance
        for i in eta:
            se = exact[i, i] * math.sqrt(2.0 / (N - 1))
            assert abs(res.cov[k, i, i] - lc.P[k, i, i]) < z_crit * se + abs(exact[i, i] - lc.P[k, i, i])
        assert np.all(np.abs(res.cov[k, :6, :6]) < 1e-20)  # r, V0 stay nominal (up to EM vs RK4 round-off)
    assert res.n_diverged == 0 and np.all(res.n_valid == N)


def test_linear_tracking_dynamics_with_singular_p0_match_exact_em_covariance():
    """No gusts, no drag: r, V0 follow the linear closed loop x' = A x from X(0) ~ N(x0, P0) with a
    rank-deficient P0 (x and vx perfectly correlated, z known). The MC covariance of (r, V0) ==
    F^k P0 F^k' (F = I + A dt) within sampling error; the known channels stay exactly known."""
    p = hover_params(sigma=(0.0, 0.0, 0.0), gains=(1.0, 0.7, 1.3))
    dt, sub, K = 0.005, 20, 40  # 4 s
    nominal = hover_nominal(p, dt, sub, K)
    P0 = np.zeros((9, 9))
    v = np.zeros(9)
    v[0], v[3] = 0.8, -0.4
    P0 += np.outer(v, v)
    P0[1, 1], P0[4, 4], P0[1, 4], P0[4, 1] = 0.5, 0.2, 0.1, 0.1
    N = 20000
    res = mc.run_monte_carlo(QUADROTOR_MODEL, p, nominal, P0, NO_OBSTACLES, N, seed=4, keep_samples=0)
    lc = propagate_covariance(QUADROTOR_MODEL, p, nominal, P0)
    A, _ = QUADROTOR_MODEL.jacobians(nominal.x[0], nominal.ref[0], p)
    A6 = A[:6, :6]
    times = (1, 10, 20, 40)
    idx = [0, 1, 3, 4]
    z_crit = bonferroni_z(len(times) * 10)
    for k in times:
        exact = em_discrete_covariance(A6, np.zeros((6, 6)), P0[:6, :6], dt, k * sub)
        z = cov_z_scores(res.cov[k], exact, N, idx)
        assert np.all(np.abs(z) < z_crit), (k, z)
        # x and vx stay perfectly correlated (rank 1 block), z and vz exactly nominal
        c = res.cov[k]
        assert c[0, 3] ** 2 == pytest.approx(c[0, 0] * c[3, 3], rel=1e-8)
        assert c[2, 2] < 1e-20 and c[5, 5] < 1e-20
        # LC (continuous, exact here) differs from the EM covariance by the O(dt) bias only
        for i in idx:
            se = exact[i, i] * math.sqrt(2.0 / (N - 1))
            assert abs(c[i, i] - lc.P[k, i, i]) < z_crit * se + abs(exact[i, i] - lc.P[k, i, i])


def test_mc_lc_deviation_shrinks_with_gust_intensity(quad_prep):
    """Paper quadrotor with gust sigma scaled by 1, 0.5, 0.25 and common random numbers (same
    seed). The relative MC-LC variance deviation is nonlinear bias (quadratic drag: ~ sigma^2)
    plus sampling error; with common random numbers the sampling error is nearly the same at every
    scale, so subtracting the deviation of a near-linear run (sigma / 16) isolates the bias."""
    prep = quad_prep
    devs = {}
    for scale in (1.0, 0.5, 0.25, 1.0 / 16):
        p = prep.params.copy()
        p[quadrotor.P_SIG:quadrotor.P_SIG + 3] *= scale
        nominal = simulate_nominal(prep.model, p, prep.desired, prep.grid)
        lc = propagate_covariance(prep.model, p, nominal, prep.P0)
        res = mc.run_monte_carlo(prep.model, p, nominal, prep.P0, NO_OBSTACLES, 2000, seed=8, keep_samples=0)
        devs[scale] = mc.compare_with_lc(res, lc, indices=[0, 1, 2], settle_time=2.0)
    use = devs[1.0].t >= 2.0
    bias = {s: np.nanmax(np.abs(devs[s].rel_dev - devs[1.0 / 16].rel_dev)[use], axis=0) for s in (1.0, 0.5, 0.25)}
    raw = {s: devs[s].max_abs_dev for s in devs}
    assert np.all(raw[0.5] < 0.6 * raw[1.0]), raw
    assert np.all(bias[0.5] < 0.45 * bias[1.0]), bias  # ~ 0.25 for a sigma^2 law
    assert np.all(bias[0.25] < 0.45 * bias[0.5]), bias
    assert np.all(raw[0.25] < 0.15), raw


# ------------------------------------------------------------------------------------------
# collisions
# ------------------------------------------------------------------------------------------

def test_collision_fraction_matches_closed_form_for_a_static_gaussian():
    """No gains, no drag, no gusts, hovering desired: the position stays at its initial draw
    N(r0, diag(s^2)), so P(ever enters) = P(Gaussian in the prism) exactly."""
    p = hover_params(drag=0.0, gains=(0.0, 0.0, 0.0), sigma=(0.0, 0.0, 0.0))
    nominal = hover_nominal(p, 0.01, 10, 5)
    s = np.array([1.0, 2.0, 0.5])
    P0 = np.zeros((9, 9))
    P0[0, 0], P0[1, 1], P0[2, 2] = s ** 2
    u = np.array([math.cos(0.7), math.sin(0.7)])
    c = 1.3  # distance of the rotated half-plane-like box from the mean [m]
    cen = (c + 500.0) * u
    obstacles = ObstacleSet((
        Prism.box("halfspace_x", (500.5, 0.0), (1000.0, 1000.0), -500.0, 500.0),  # x >= 0.5
        Prism.box("small", (0.0, 1.5), (2.0, 3.0), 9.5, 10.2),  # |x|<=1, 0<=y<=3, -0.5<=z-10<=0.2
        Prism.box("rotated", cen, (1000.0, 1000.0), -500.0, 500.0, yaw=0.7),
        Prism.polygon("tri", [[-3.0, -3.0], [-1.0, -3.0], [-3.0, -1.0]], 0.0, 100.0),
        Prism.box("far", (200.0, 0.0), (5.0, 5.0), 0.0, 50.0),
    ))
    Phi = stats.norm.cdf
    sxy = math.sqrt(u[0] ** 2 * s[0] ** 2 + u[1] ** 2 * s[1] ** 2)
    # triangle x + y <= -4, x >= -3, y >= -3: numerical integral over x of P(-3 <= y <= -4 - x)
    xs = np.linspace(-3.0, -1.0, 20001)
    fx = stats.norm.pdf(xs, scale=s[0]) * (Phi((-4.0 - xs) / s[1]) - Phi(-3.0 / s[1]))
    p_tri = float(np.sum((fx[1:] + fx[:-1]) / 2 * np.diff(xs)))
    expected = np.array([
        1 - Phi(0.5 / s[0]),
        (Phi(1 / s[0]) - Phi(-1 / s[0])) * (Phi(3 / s[1]) - Phi(0)) * (Phi(0.2 / s[2]) - Phi(-0.5 / s[2])),
        1 - Phi(c / sxy),
        p_tri,
        0.0,
    ])
    N = 40000
    res = mc.run_monte_carlo(QUADROTOR_MODEL, p, nominal, P0, obstacles, N, seed=5, keep_samples=2)
    assert res.obstacle_names == ("halfspace_x", "small", "rotated", "tri", "far")
    assert np.allclose(res.samples_position[:, 0], res.samples_position[:, -1])  # static
    z_crit = bonferroni_z(4)
    for j in range(4):
        sd = math.sqrt(N * expected[j] * (1 - expected[j]))
        assert abs(res.collision_count[j] - N * expected[j]) < z_crit * sd, (j, res.collision_count[j] / N, expected[j])
        assert res.wilson_low[j] < res.collision_fraction[j] < res.wilson_high[j]
    assert res.collision_count[4] == 0 and res.wilson_low[4] == 0.0 and 0 < res.wilson_high[4] < 1e-3


def test_collision_pruning_is_exact(quad_prep):
    """The distance-bound pruning changes no count: obstacles just beside the quadrotor's path."""
    prep = quad_prep
    nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    obstacles = ObstacleSet((
        Prism.box("beside", (60.0, 0.9), (20.0, 1.0), 0.0, 40.0),
        Prism.box("below", (60.0, 0.0), (20.0, 20.0), 0.0, 19.6),
        Prism.polygon("tilted", [[30.0, -1.2], [40.0, -0.6], [40.0, -5.0], [30.0, -5.0]], 0.0, 40.0),
        Prism.box("far", (60.0, 50.0), (5.0, 5.0), 0.0, 40.0),
    ))
    kw = dict(runs=300, seed=9, keep_samples=0)
    a = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, obstacles, prune=True, **kw)
    b = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, obstacles, prune=False, **kw)
    assert np.array_equal(a.collision_count, b.collision_count)
    assert np.all(a.collision_count[:3] > 0) and np.all(a.collision_count[:3] < 300)
    assert a.collision_count[3] == 0
    assert np.array_equal(a.cov, b.cov)


def test_a_wall_thinner_than_a_step_is_crossed_not_jumped(quad_prep):
    """Every run flies through a 1 mm wall across the path, placed between two fine steps (a step
    is 5 cm here): every run enters it, as every run enters a 2 m thick one. Testing only the
    steps' ends, about 1 mm / 5 cm of the runs would have been counted."""
    prep = quad_prep
    nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    pos = nominal.x_fine[:, list(prep.model.position_index)]
    k = len(pos) // 2
    step = pos[k + 1] - pos[k]
    assert abs(step[0]) > 10 * max(abs(step[1]), abs(step[2])) and abs(step[0]) > 0.02  # cruising along x
    x_wall = float(pos[k, 0] + 0.5 * step[0])
    for thick in (0.001, 2.0):
        obstacles = ObstacleSet((Prism.box("wall", (x_wall, 0.0), (thick, 400.0), -100.0, 300.0),))
        for prune in (True, False):
            r = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, obstacles, runs=200, seed=4,
                                   keep_samples=0, prune=prune)
            assert r.collision_count[0] == 200 and r.any_collision_count == 200, (thick, prune)


def test_segment_test_matches_dense_sampling():
    """`mc_kernels._check_segment` (Cyrus-Beck) against a dense point test along random segments
    and random convex prisms (boxes, rotated boxes, triangles); grazing cases, where the closest
    sample's depth is within the sampling resolution, are left out."""
    from sutm.stages.geometry import pack_halfspaces
    from sutm.stages.mc_kernels import _check_segment

    rng = np.random.default_rng(5)
    checked = hits = 0
    for trial in range(400):
        kind = trial % 3
        cx, cy = rng.uniform(-3, 3, 2)
        if kind == 0:
            pr = Prism.box("o", (cx, cy), tuple(rng.uniform(0.05, 3.0, 2)), rng.uniform(-2, 0), rng.uniform(0.1, 3))
        elif kind == 1:
            ang = rng.uniform(0, np.pi)
            u, v = np.array([np.cos(ang), np.sin(ang)]), np.array([-np.sin(ang), np.cos(ang)])
            a, b = rng.uniform(0.01, 2.0, 2)
            fp = [np.array([cx, cy]) + sa * a * u + sb * b * v for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            pr = Prism.polygon("o", [list(p) for p in fp], -1.0, 1.0)
        else:
            fp = rng.uniform(-3, 3, (3, 2))
            e1, e2 = fp[1] - fp[0], fp[2] - fp[0]
            area2 = e1[0] * e2[1] - e1[1] * e2[0]
            if abs(area2) < 0.5:
                continue
            if area2 < 0:
                fp = fp[::-1]
            pr = Prism.polygon("o", fp.tolist(), -1.0, 1.0)
        hs = pack_halfspaces(ObstacleSet((pr,)))
        a, b = rng.uniform([-5, -5, -2], [5, 5, 2]), rng.uniform([-5, -5, -2], [5, 5, 2])
        ts = np.linspace(0.0, 1.0, 20001)
        pts = a[None] + ts[:, None] * (b - a)[None]
        depth = (pts @ hs.A.T - hs.b[None]).max(axis=1)  # <= 0: inside
        if abs(depth.min()) < 2e-3 * np.linalg.norm(b - a):
            continue  # grazing: the sampling cannot tell
        hit = np.zeros(1, np.bool_)
        _check_segment(a[0], a[1], a[2], b[0], b[1], b[2], 0.0, np.zeros(1), np.zeros(1, np.int32), hs.A, hs.b,
                       hs.offsets, hit, False)
        assert bool(hit[0]) == bool(depth.min() <= 0.0), (trial, a, b)
        checked += 1
        hits += int(hit[0])
    assert checked > 300 and hits >= 30 and checked - hits >= 30  # both outcomes well represented


# ------------------------------------------------------------------------------------------
# determinism, memory, interface
# ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def short_quad(quad_prep):
    """The paper quadrotor's first 8 s (cheap)."""
    prep = quad_prep
    g = prep.grid
    grid = TimeGrid(dt=g.dt, lc_substeps=g.lc_substeps, n_out=80)
    return prep, simulate_nominal(prep.model, prep.params, prep.desired, grid)


def _same(a: mc.MCResult, b: mc.MCResult) -> bool:
    return (np.array_equal(a.mean, b.mean) and np.array_equal(a.cov, b.cov)
            and np.array_equal(a.samples_position, b.samples_position)
            and np.array_equal(a.collision_count, b.collision_count) and np.array_equal(a.var_se, b.var_se)
            and a.any_collision_count == b.any_collision_count and a.diverged_runs == b.diverged_runs)


def test_deterministic_for_a_seed_regardless_of_threads_and_batching(short_quad):
    prep, nominal = short_quad
    obstacles = ObstacleSet((Prism.box("b", (3.0, 0.3), (2.0, 0.4), 0.0, 30.0),))
    kw = dict(runs=1000, seed=21, keep_samples=5)
    ref = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, obstacles, **kw)
    again = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, obstacles, batch_chunks=3, **kw)
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, obstacles, batch_chunks=1, **kw)
    finally:
        numba.set_num_threads(old)
    assert _same(ref, again) and _same(ref, one)
    other = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, obstacles, runs=1000, seed=22,
                               keep_samples=5)
    assert not np.array_equal(ref.cov, other.cov)
    # run r's trajectory depends only on (seed, r): a longer campaign starts with the same runs
    longer = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, obstacles, runs=1500, seed=21,
                                keep_samples=5)
    assert np.array_equal(ref.samples_position, longer.samples_position)


def test_stopped_campaign_is_the_full_campaigns_first_runs(short_quad):
    """A stop rule ends the campaign after a multiple of STOP_BATCH_CHUNKS chunks; the result is
    then, bit for bit, the campaign of that many runs (the first runs of the full one), with
    runs_requested and the rule's reason; a rule that never fires changes nothing."""
    prep, nominal = short_quad
    obstacles = ObstacleSet((Prism.box("b", (3.0, 0.3), (2.0, 0.4), 0.0, 30.0),))
    kw = dict(seed=21, keep_samples=300)
    seen = []

    def rule(any_count, diverged, done):
        seen.append((any_count, diverged, done))
        return "enough" if any_count > 0 else ""

    stopped = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, obstacles, runs=1000, stop=rule, **kw)
    step = mc.STOP_BATCH_CHUNKS * mc.CHUNK_RUNS
    assert [d for _, _, d in seen] == [step * (i + 1) for i in range(len(seen))]  # asked at fixed counts
    assert stopped.was_stopped and stopped.stopped_early == "enough" and stopped.runs_requested == 1000
    assert stopped.runs == seen[-1][2] < 1000 and stopped.any_collision_count == seen[-1][0] > 0
    prefix = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, obstacles, runs=stopped.runs, **kw)
    assert _same(stopped, prefix) and not prefix.was_stopped and prefix.runs_requested == prefix.runs
    assert stopped.samples_position.shape[0] == min(300, stopped.runs)
    assert np.array_equal(stopped.collision_fraction, prefix.collision_fraction)
    never = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, obstacles, runs=1000,
                               stop=lambda *a: "", **kw)
    full = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, obstacles, runs=1000, **kw)
    assert _same(never, full) and never.runs == 1000 and not never.was_stopped


def test_any_building_count_is_the_whole_flight_union(short_quad):
    """A run counts once in the any-building count, however many buildings and steps: a box split
    into two halves (their union is exactly the box) gives an any-count equal to the whole box's
    count, and max <= any <= sum of the per-building counts; deterministic per seed whatever the
    batching or thread count."""
    prep, nominal = short_quad
    whole = ObstacleSet((Prism.box("b", (3.0, 0.3), (2.0, 0.4), 0.0, 30.0),))
    halves = ObstacleSet((Prism.box("w", (2.5, 0.3), (1.0, 0.4), 0.0, 30.0),
                          Prism.box("e", (3.5, 0.3), (1.0, 0.4), 0.0, 30.0),
                          Prism.box("far", (3.0, 40.0), (2.0, 2.0), 0.0, 30.0)))
    kw = dict(runs=1000, seed=21, keep_samples=0)
    a = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, whole, **kw)
    b = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, halves, **kw)
    assert 0 < a.collision_count[0] < 1000 and a.any_collision_count == a.collision_count[0]
    assert b.any_collision_count == a.collision_count[0]
    c = b.collision_count
    assert c[2] == 0 and c[:2].max() <= b.any_collision_count <= c[:2].sum()
    assert c[:2].sum() > b.any_collision_count  # some runs entered both halves: counted once
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, halves, batch_chunks=1, **kw)
    finally:
        numba.set_num_threads(old)
    assert _same(b, one)


def test_k_sigma_divergence_rule(short_quad):
    """With LC, a run whose position leaves the nominal by more than k sqrt(trace Sigma_LC) + 0.1 m
    has diverged: at k = 10 none of 1,000 well-behaved runs does; at k = 0.5 many do, each counted
    once, n_valid falls by exactly that number, and every kept run that never diverged stayed
    within the radius at every output time."""
    prep, nominal = short_quad
    lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
    kw = dict(runs=1000, seed=4, keep_samples=200)
    ok = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, NO_OBSTACLES, lc=lc, **kw)
    assert ok.diverged_runs == 0 and np.all(ok.n_valid == 1000) and "10 sqrt(trace" in ok.divergence_rule
    tight = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, NO_OBSTACLES, lc=lc, diverge_sigma=0.5,
                               **kw)
    assert 0 < tight.diverged_runs < 1000 and tight.n_valid[-1] == 1000 - tight.diverged_runs
    r2, _ = mc.divergence_radius2(lc, nominal.grid.n_out, 0.5)
    pos = nominal.x[:, list(prep.model.position_index)]
    d2 = ((tight.samples_position - pos[None]) ** 2).sum(axis=2)
    dead = ~np.isfinite(d2).all(axis=1)
    assert np.all(d2[~dead] <= r2[None, :] * (1 + 1e-12))
    assert 0 < dead.sum() <= tight.diverged_runs
    # the statistics of the survivors are unchanged by the rule where nobody diverged yet
    assert np.array_equal(ok.cov[0], tight.cov[0])
    with pytest.raises(ValueError):
        mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, NO_OBSTACLES, lc=lc, diverge_sigma=0.0, **kw)


def test_memory_does_not_grow_with_runs(short_quad):
    prep, nominal = short_quad
    peaks = []
    for runs in (640, 6400):
        tracemalloc.start()
        mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, NO_OBSTACLES, runs, seed=1,
                           keep_samples=10, batch_chunks=4)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    assert peaks[1] < 1.05 * peaks[0] + 4096, peaks


def test_progress_callback_and_result_fields(short_quad):
    prep, nominal = short_quad
    calls = []
    res = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, NO_OBSTACLES, 1000, seed=2,
                             keep_samples=7, progress=lambda d, t: calls.append((d, t)), batch_chunks=4)
    done = [d for d, _ in calls]
    assert done == sorted(done) and done[-1] == 1000 and all(t == 1000 for _, t in calls) and len(calls) > 1
    K1 = nominal.grid.n_out + 1
    assert res.t.shape == (K1,) and res.mean.shape == (K1, 9) and res.cov.shape == (K1, 9, 9)
    assert res.samples_position.shape == (7, K1, 3)
    assert np.allclose(res.samples_position[:, 0], nominal.x[0, :3])
    assert np.allclose(res.cov, res.cov.transpose(0, 2, 1))
    assert res.runs == 1000 and res.seed == 2 and res.collision_count.shape == (0,)
    assert np.all(res.n_valid == 1000)
    # samples are real runs: their spread is of the order of the MC sigma
    sig = np.sqrt(np.diagonal(res.position_cov[-1]))
    spread = np.std(res.samples_position[:, -1], axis=0)
    assert np.all(spread < 5 * sig) and np.all(spread > 0.1 * sig)


def test_compare_with_lc_channels_and_definitions(short_quad, fw_prep):
    prep, nominal = short_quad
    lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
    res = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, NO_OBSTACLES, 500, seed=2, keep_samples=0)
    cmp = mc.compare_with_lc(res, lc, nominal_mean=nominal.x)
    assert cmp.channels == ("x", "y", "z", "vx", "vy", "vz")
    k = 50
    i = cmp.indices[1]
    assert cmp.rel_dev[k, 1] == pytest.approx((res.cov[k, i, i] - lc.P[k, i, i]) / lc.P[k, i, i])
    assert np.all(np.isnan(cmp.rel_dev[0]))  # P0 = 0: nothing to compare at t = 0
    # Gaussian-ish states: the kurtosis-based CI is close to the Gaussian 1.96 sqrt(2/(N-1))
    g = 1.96 * math.sqrt(2 / 499) * res.cov[k, i, i] / lc.P[k, i, i]
    assert 0.5 * g < cmp.ci_half[k, 1] < 2.0 * g
    assert len(cmp.table()) == 6
    fw = fw_prep
    g2 = TimeGrid(dt=fw.grid.dt, lc_substeps=fw.grid.lc_substeps, n_out=30)
    nom_fw = simulate_nominal(fw.model, fw.params, fw.desired, g2)
    res_fw = mc.run_monte_carlo(fw.model, fw.params, nom_fw, fw.P0, NO_OBSTACLES, 200, seed=1, keep_samples=2)
    lc_fw = propagate_covariance(fw.model, fw.params, nom_fw, fw.P0)
    cmp_fw = mc.compare_with_lc(res_fw, lc_fw, settle_time=1.0)
    assert cmp_fw.channels == ("x", "y", "z", "V", "psi", "gamma")
    assert np.all(np.isfinite(res_fw.cov)) and np.all(np.isfinite(cmp_fw.max_abs_dev))


def test_diverging_runs_are_dropped_and_counted():
    """Explicit Euler on the quadratic drag is unstable for |v| > 1 / (dt k_D): runs drawn with
    such speeds blow up; they stop contributing from the first output time where they are
    non-finite, the statistics of the others stay finite."""
    p = hover_params(drag=1.0, sigma=(0.0, 0.0, 0.0))
    nominal = hover_nominal(p, 0.01, 10, 20)
    P0 = np.zeros((9, 9))
    P0[3, 3] = 2000.0 ** 2  # 1 / (dt k_D) ~ 2450 m/s
    res = mc.run_monte_carlo(QUADROTOR_MODEL, p, nominal, P0, NO_OBSTACLES, 2000, seed=1, keep_samples=50)
    assert res.n_valid[0] == 2000 and 0 < res.n_diverged < 2000
    assert np.all(np.diff(res.n_valid) <= 0)
    assert np.all(np.isfinite(res.cov)) and np.all(np.isfinite(res.mean))
    dead = ~np.isfinite(res.samples_position[:, -1, 0])
    assert np.all(np.isfinite(res.samples_position[~dead]))


def test_rejects_bad_arguments(short_quad):
    prep, nominal = short_quad
    with pytest.raises(ValueError):
        mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, NO_OBSTACLES, 1, seed=1, keep_samples=0)
    with pytest.raises(ValueError):
        mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, NO_OBSTACLES, 10, seed=-1, keep_samples=0)


# ------------------------------------------------------------------------------------------
# heavier: the paper's validation at 10 000 runs
# ------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_paper_fixedwing_mc_agrees_with_lc(fw_prep):
    prep = fw_prep
    nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
    res = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, prep.obstacles, 10000, seed=prep.seed,
                             keep_samples=30)
    cmp = mc.compare_with_lc(res, lc, settle_time=2.0)
    assert np.all(cmp.max_abs_dev < 0.15), cmp.table()


@pytest.mark.slow
def test_paper_quadrotor_mc_runs_and_is_finite(quad_prep):
    prep = quad_prep
    nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    res = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, prep.obstacles, 10000, seed=prep.seed,
                             keep_samples=30)
    assert res.n_diverged == 0 and np.all(np.isfinite(res.cov))


def test_plot_mc_vs_lc_writes_a_png(short_quad, tmp_path):
    from sutm.pipeline.figures import plot_mc_vs_lc

    prep, nominal = short_quad
    lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
    res = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, NO_OBSTACLES, 300, seed=2, keep_samples=5)
    cmp = mc.compare_with_lc(res, lc, nominal_mean=nominal.x)
    out = plot_mc_vs_lc(tmp_path / "sub" / "mc_vs_lc.png", nominal, lc, res, cmp, "test")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert not list(out.parent.glob("*.tmp"))


def test_ground_count_within_the_window(quad_prep):
    """The paper quadrotor takes off from and lands on the ground (z = 0): with the whole flight as
    the ground window some runs go below z = 0 there and count (once, in the any count too); with
    take-off and landing left out (cruise at 20 m) none do; without a window nothing is counted."""
    from sutm.stages.trajectory import ground_window

    prep = quad_prep
    nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    kw = dict(runs=400, seed=2, keep_samples=0)
    empty = ObstacleSet(prisms=())
    whole = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, empty,
                               ground_window=(0.0, float(nominal.t[-1])), **kw)
    cruise = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, empty,
                                ground_window=ground_window(prep.desired), **kw)
    none = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, empty, **kw)
    assert 0 < whole.ground_count <= 400 and whole.any_collision_count == whole.ground_count
    assert cruise.ground_count == 0 and cruise.ground_window == (10.0, 30.0)
    assert none.ground_count == 0 and none.ground_window is None and _same(none, cruise)
