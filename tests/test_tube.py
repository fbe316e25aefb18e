"""Tests of stages/tube.py: chi-square level, eigen-decomposition, quaternions, P = 0."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from sutm.stages.tube import TubeResult, beta_c2, compute_tube, rotation_to_quat_wxyz


def random_covs(rng, n, lo=0.01, hi=4.0):
    R = Rotation.random(n, random_state=int(rng.integers(2**31))).as_matrix()
    s2 = np.exp(rng.uniform(np.log(lo), np.log(hi), (n, 3)))
    return np.einsum("nij,nj,nkj->nik", R, s2, R)


def test_beta_c2_values():
    assert beta_c2(0.999) == pytest.approx(16.2662, abs=1e-4)
    assert beta_c2(0.999, dof=3) == pytest.approx(chi2.ppf(0.999, 3), rel=1e-12)
    assert beta_c2(0.5, dof=3) == pytest.approx(2.365974, abs=1e-6)
    assert beta_c2(0.9, dof=2) == pytest.approx(-2 * np.log(0.1), rel=1e-10)  # chi2(2) is exponential


@pytest.mark.parametrize("beta", [0.0, 1.0, -0.1, 1.5])
def test_beta_c2_rejects_bad_beta(beta):
    with pytest.raises(ValueError):
        beta_c2(beta)


def test_tube_decomposition_and_subsampling():
    rng = np.random.default_rng(0)
    n = 23
    t = np.linspace(0.0, 2.2, n)
    mean = np.cumsum(rng.normal(size=(n, 3)) * 0.01, axis=0)  # slow: the checked ellipsoids overlap
    cov = random_covs(rng, n)
    tube = compute_tube(t, mean, cov, 0.999, check_every=5)
    assert isinstance(tube, TubeResult)
    np.testing.assert_array_equal(tube.index, [0, 5, 10, 15, 20, 22])  # last sample always checked
    np.testing.assert_allclose(tube.t, t[tube.index])
    np.testing.assert_allclose(tube.center, mean[tube.index])
    c2 = beta_c2(0.999)
    assert tube.c2 == pytest.approx(c2)
    assert tube.beta == 0.999
    assert np.all(np.diff(tube.semi_axes, axis=1) >= 0)  # ascending
    R = tube.rotation
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    # R diag(a^2) R^T = c^2 Sigma
    recon = np.einsum("nij,nj,nkj->nik", R, tube.semi_axes**2, R)
    np.testing.assert_allclose(recon, c2 * cov[tube.index], rtol=1e-10, atol=1e-12)
    # quaternion describes the same rotation, w >= 0
    Rq = Rotation.from_quat(tube.quat_wxyz, scalar_first=True).as_matrix()
    np.testing.assert_allclose(Rq, R, atol=1e-12)
    assert np.all(tube.quat_wxyz[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(tube.quat_wxyz, axis=1), 1.0, atol=1e-14)


def test_a_coarse_check_interval_is_filled_where_the_tube_would_have_gaps():
    """check_every > 1 keeps the stride where consecutive checked ellipsoids cover the segment
    between their centres (|dm| <= r_a + r_b, r the smallest semi-axis) and checks every sample
    where they do not; then a 1 mm wall across a 40 m/s flight checked every 4 s is found."""
    from sutm.stages.geometry import ObstacleSet, Prism
    from sutm.stages.scan import scan_tube

    t = np.arange(0.0, 20.0 + 1e-9, 0.1)
    sig = 0.3
    cov = np.broadcast_to(sig**2 * np.eye(3), (len(t), 3, 3)).copy()
    r = np.sqrt(beta_c2(0.999)) * sig
    slow = np.c_[0.5 * t, np.zeros_like(t), 20.0 + 0 * t]  # 5 cm a sample: 40 samples = 2 m < 2 r
    assert 2.0 < 2 * r
    np.testing.assert_array_equal(compute_tube(t, slow, cov, 0.999, check_every=40).index, np.arange(0, len(t), 40))
    fast = np.c_[40.0 * t, np.zeros_like(t), 20.0 + 0 * t]
    # a slow start, then fast: only the fast part is filled
    mixed = np.where((t < 10.0)[:, None], slow, fast - fast[100] + slow[100])
    idx = compute_tube(t, mixed, cov, 0.999, check_every=40).index
    assert set(np.arange(0, 100, 40)) <= set(idx) and set(range(100, len(t))) <= set(idx)
    assert not set(range(1, 40)) & set(idx)
    tube = compute_tube(t, fast, cov, 0.999, check_every=40)
    np.testing.assert_array_equal(tube.index, np.arange(len(t)))
    wall = ObstacleSet((Prism.box("wall", (18.123 + 40.0 * 0.05, 0.0), (0.001, 300.0), 0.0, 100.0),))
    assert not scan_tube(tube, wall).safe


def test_tube_every_sample_by_default_and_single_sample():
    rng = np.random.default_rng(1)
    tube = compute_tube(np.arange(4.0), rng.normal(size=(4, 3)), random_covs(rng, 4), 0.9)
    np.testing.assert_array_equal(tube.index, np.arange(4))
    one = compute_tube(np.zeros(1), np.zeros((1, 3)), np.eye(3)[None], 0.9, check_every=10)
    np.testing.assert_array_equal(one.index, [0])


def test_zero_covariance_is_handled():
    n = 5
    cov = np.zeros((n, 3, 3))
    cov[1:] = np.diag([1.0, 2.0, 3.0])
    cov[2, 0, 0] = -1e-18  # round-off below zero
    tube = compute_tube(np.arange(n, dtype=float), np.zeros((n, 3)), cov, 0.999)
    np.testing.assert_array_equal(tube.semi_axes[0], 0.0)
    assert np.all(np.isfinite(tube.semi_axes)) and np.all(tube.semi_axes >= 0)
    np.testing.assert_allclose(np.linalg.det(tube.rotation), 1.0)
    assert np.all(np.isfinite(tube.quat_wxyz))
    np.testing.assert_allclose(tube.semi_axes[1], np.sqrt(tube.c2 * np.array([1.0, 2.0, 3.0])))


def test_quaternion_conversion_matches_scipy():
    R = Rotation.random(500, random_state=3)
    q = rotation_to_quat_wxyz(R.as_matrix())
    ref = R.as_quat(scalar_first=True)
    ref[ref[:, 0] < 0] *= -1
    np.testing.assert_allclose(q, ref, atol=1e-12)
    # near-180-degree rotations (trace ~ -1) are the hard branch
    R180 = Rotation.from_rotvec(np.pi * np.eye(3)).as_matrix()
    np.testing.assert_allclose(Rotation.from_quat(rotation_to_quat_wxyz(R180), scalar_first=True).as_matrix(), R180, atol=1e-12)


def test_ellipsoid_holds_probability_beta():
    rng = np.random.default_rng(4)
    cov = random_covs(rng, 1)[0]
    tube = compute_tube(np.zeros(1), np.zeros((1, 3)), cov[None], 0.9)
    x = rng.multivariate_normal(np.zeros(3), cov, size=40000)
    # inside test via the tube's own axes: |diag(1/a) R^T x| <= 1
    u = (x @ tube.rotation[0]) / tube.semi_axes[0]
    frac = np.mean(np.sum(u * u, axis=1) <= 1.0)
    assert abs(frac - 0.9) < 0.006


@pytest.mark.parametrize(
    "args",
    [
        (np.zeros(3), np.zeros((2, 3)), np.zeros((3, 3, 3)), 0.9, 1),
        (np.zeros(3), np.zeros((3, 3)), np.zeros((3, 2, 2)), 0.9, 1),
        (np.zeros(3), np.zeros((3, 3)), np.zeros((3, 3, 3)), 0.9, 0),
        (np.zeros(3), np.full((3, 3), np.nan), np.zeros((3, 3, 3)), 0.9, 1),
        (np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3)), 0.9, 1),
        (np.zeros(1), np.zeros((1, 3)), -np.eye(3)[None], 0.9, 1),  # not positive semidefinite
    ],
)
def test_bad_inputs_raise(args):
    with pytest.raises(ValueError):
        compute_tube(*args)
