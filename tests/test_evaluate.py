"""The plan-evaluation seam: same numbers as the stages called by hand, cheap rescans, and one
numerical-fault check (finite, PSD at one relative tolerance) for every plan it evaluates."""

from __future__ import annotations

import numpy as np
import pytest

from sutm.pipeline.run import plan_evaluator
from sutm.stages import evaluate as eval_mod
from sutm.stages.checks import PSD_REL_TOL, NumericalFault, check_finite, check_psd, psd_violation
from sutm.stages.geometry import ObstacleSet, Prism
from sutm.stages.lc import LCResult, propagate_covariance
from sutm.stages.nominal import simulate_nominal
from sutm.stages.scan import scan_tube
from sutm.stages.tube import compute_tube
from tests.conftest import prepared


@pytest.fixture(scope="module")
def three():
    prep = prepared("paper_three_obstacles.yaml")
    return prep, plan_evaluator(prep)


def test_evaluate_equals_the_stages_called_by_hand(three):
    prep, ev = three
    check = ev.evaluate(prep.desired, prep.obstacles)
    nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
    tube = compute_tube(lc.t, nominal.x[:, :3], lc.position_cov, prep.scenario.beta, check_every=ev.check_every)
    scan = scan_tube(tube, prep.obstacles)
    assert ev.grid_for(prep.desired) == prep.grid
    np.testing.assert_array_equal(check.nominal.x_fine, nominal.x_fine)
    np.testing.assert_array_equal(check.lc.P, lc.P)
    np.testing.assert_array_equal(check.tube.cov, tube.cov)
    np.testing.assert_array_equal(check.scan.c2star, scan.c2star)
    np.testing.assert_array_equal(check.scan.clearance, scan.clearance)
    assert check.waypoints is prep.desired.waypoints and not check.scan.safe


def test_rescan_reuses_the_flight_and_matches_a_full_evaluation(three):
    prep, ev = three
    only_middle = ObstacleSet(prisms=tuple(p for p in prep.obstacles.prisms if p.name == "middle"))
    check = ev.evaluate(prep.desired, only_middle)
    full = ev.rescan(check, prep.obstacles)
    assert full.tube is check.tube and full.lc is check.lc and full.nominal is check.nominal
    again = ev.evaluate(prep.desired, prep.obstacles)
    np.testing.assert_array_equal(full.scan.c2star, again.scan.c2star)
    np.testing.assert_array_equal(full.scan.clearance, again.scan.clearance)
    assert full.scan.names == again.scan.names and len(check.scan.names) == 1
    empty = ev.rescan(check, ObstacleSet())
    assert empty.scan.safe and empty.scan.c2star.shape == (len(check.tube), 0)


def test_nan_in_the_nominal_is_a_fault_naming_stage_and_time(three, monkeypatch):
    prep, ev = three
    real = eval_mod.simulate_nominal

    def nan_at_7s(*a, **k):
        nom = real(*a, **k)
        nom.x_fine[700:, 1] = np.inf
        return nom

    monkeypatch.setattr(eval_mod, "simulate_nominal", nan_at_7s)
    with pytest.raises(NumericalFault) as exc:
        ev.evaluate(prep.desired, prep.obstacles)
    assert exc.value.stage == "nominal" and exc.value.t == pytest.approx(7.0)
    assert exc.value.message == "the nominal state became NaN/inf at t = 7.000 s"


@pytest.mark.parametrize("neg, fault", [(-1e-6, True), (-1e-13, False)])
def test_position_block_psd_uses_one_relative_tolerance(three, monkeypatch, neg, fault):
    """A genuinely indefinite position covariance (-1e-6 of its largest eigenvalue) stops the run at
    that time; a rounding-level one (-1e-13 relative) passes and the tube clips it to PSD."""
    prep, ev = three
    real = eval_mod.propagate_covariance
    k0 = 150

    def perturbed(*a, **k):
        lc = real(*a, **k)
        P = lc.P.copy()
        for k in range(k0, len(P)):  # replace the position block's smallest direction u by neg * lambda_max
            w, V = np.linalg.eigh(P[k][:3, :3])
            u = np.zeros(len(P[k]))
            u[:3] = V[:, 0]
            proj = np.eye(len(u)) - np.outer(u, u)
            P[k] = proj @ P[k] @ proj + neg * w[-1] * np.outer(u, u)  # the full P keeps its other directions
        return LCResult(t=lc.t, P=P, position_index=lc.position_index)

    monkeypatch.setattr(eval_mod, "propagate_covariance", perturbed)
    if fault:
        with pytest.raises(NumericalFault) as exc:
            ev.evaluate(prep.desired, prep.obstacles)
        assert exc.value.stage == "lc" and exc.value.t == pytest.approx(prep.grid.t_out[k0])
        assert "position covariance lost positive semi-definiteness" in exc.value.message
    else:
        check = ev.evaluate(prep.desired, prep.obstacles)
        w = np.linalg.eigvalsh(check.tube.cov)
        assert np.all(w[:, 0] >= -1e-15 * w[:, -1])
        assert np.all(check.tube.semi_axes >= 0) and not np.isnan(check.scan.c2star).any()


def test_psd_violation_is_relative_to_the_largest_eigenvalue():
    w = np.array([[-1.0, -1.0, -1.0], [-1e-6, 0.5, 1.0], [-1e-12, 0.5, 1.0], [0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    want = [True, True, False, False, False]
    for scale in (1e-8, 1.0, 1e8):  # scale-free: m^2 or mm^2 give one verdict
        assert psd_violation(w * scale).tolist() == want
    assert PSD_REL_TOL == 1e-9
    assert psd_violation(np.array([[-2e-9, 1.0]])).tolist() == [True]
    assert psd_violation(np.array([[-0.5e-9, 1.0]])).tolist() == [False]


def test_check_helpers_raise_at_the_first_bad_time():
    t = np.arange(5) * 0.5
    P = np.repeat(np.eye(3)[None], 5, axis=0)
    check_psd("lc", t, P)
    P[3, 1, 1] = -1e-3
    with pytest.raises(NumericalFault) as exc:
        check_psd("lc", t, P)
    assert exc.value.t == 1.5 and "t = 1.500 s" in str(exc.value)
    x = np.zeros((5, 2))
    x[2, 1] = np.nan
    with pytest.raises(NumericalFault, match="became NaN/inf at t = 1.000 s"):
        check_finite("mc", t, x, "it")


def test_tube_clips_rounding_negatives_and_rejects_beyond_the_tolerance():
    rng = np.random.default_rng(1)
    V, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    for lam_max in (1e-4, 1.0, 1e6):
        tiny = (V * np.array([-1e-12 * lam_max, 0.3 * lam_max, lam_max])) @ V.T
        tube = compute_tube(np.zeros(1), np.zeros((1, 3)), tiny[None], 0.999)
        assert np.linalg.eigvalsh(tube.cov[0])[0] >= -1e-15 * lam_max
        assert tube.semi_axes[0, 0] == 0.0
        np.testing.assert_allclose(tube.cov[0], tiny, atol=1e-11 * lam_max)
        bad = (V * np.array([-1e-7 * lam_max, 0.3 * lam_max, lam_max])) @ V.T
        with pytest.raises(ValueError, match="not positive semidefinite"):
            compute_tube(np.zeros(1), np.zeros((1, 3)), bad[None], 0.999)
    # an exactly PSD matrix is stored unchanged (bit for bit)
    psd = (V * np.array([0.0, 0.3, 1.0])) @ V.T
    psd = 0.5 * (psd + psd.T)
    if np.linalg.eigvalsh(psd)[0] >= 0:
        np.testing.assert_array_equal(compute_tube(np.zeros(1), np.zeros((1, 3)), psd[None], 0.9).cov[0], psd)


def test_scan_of_a_clipped_tube_is_well_defined():
    """A rounding-level negative direction pointing at a building: the scan sees the clipped
    (degenerate) ellipsoid plus its regularisation, finite and the same as for the clipped matrix."""
    box = ObstacleSet(prisms=(Prism.box("b", (10.0, 0.0), (4.0, 4.0), 0.0, 100.0),))
    cov = np.diag([-1e-13, 1.0, 1.0])  # the x direction (towards the box) is empty
    t1 = compute_tube(np.zeros(1), np.array([[0.0, 0.0, 30.0]]), cov[None], 0.999)
    t2 = compute_tube(np.zeros(1), np.array([[0.0, 0.0, 30.0]]), np.diag([0.0, 1.0, 1.0])[None], 0.999)
    s1, s2 = scan_tube(t1, box), scan_tube(t2, box)
    assert np.isfinite(s1.c2star).all() and s1.safe
    np.testing.assert_allclose(s1.c2star, s2.c2star, rtol=1e-9)


def test_check_psd_fast_path_agrees_with_eigenvalues():
    """check_psd's Cholesky shortcut never passes what the eigenvalue criterion rejects (random
    matrices around the tolerance, zero and zero-diagonal ones included)."""
    rng = np.random.default_rng(7)
    for trial in range(300):
        n = int(rng.integers(2, 10))
        V, _ = np.linalg.qr(rng.normal(size=(n, n)))
        w = np.sort(rng.uniform(0.0, 1.0, n)) * 10.0 ** rng.uniform(-6, 6)
        w[0] = -w[-1] * 10.0 ** rng.uniform(-12, -6) * rng.choice([1.0, -1.0, 0.0])
        P = (V * w) @ V.T
        want = bool(psd_violation(np.linalg.eigvalsh(P)[None])[0])
        try:
            check_psd("lc", np.zeros(1), P[None])
            got = False
        except NumericalFault:
            got = True
        assert got == want, (trial, w[0] / w[-1])
    zero = np.zeros((1, 3, 3))
    check_psd("lc", np.zeros(1), zero)
    odd = zero.copy()
    odd[0, 0, 1] = odd[0, 1, 0] = 1e-3  # zero diagonal, nonzero off-diagonal: indefinite
    with pytest.raises(NumericalFault):
        check_psd("lc", np.zeros(1), odd)
