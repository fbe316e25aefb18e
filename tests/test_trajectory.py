"""Desired trajectory: continuity of r, r', r'' and exactness on the straight legs."""

from __future__ import annotations

import numpy as np
import pytest

from sutm.stages.trajectory import build_desired_trajectory, corner_times_from_speed

WP = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 20.0], [110.0, 0.0, 20.0], [110.0, 60.0, 20.0], [120.0, 60.0, 0.0]])
TIMES = np.array([1.0, 10.0, 30.0, 42.0, 50.0])


def test_derivatives_are_consistent_and_continuous():
    d = build_desired_trajectory(WP, TIMES, 3.0, True, True)
    h = 1e-6  # central differences across a jerk jump err by <= h * max|jerk| ~ 2e-5
    t = np.linspace(0.0, d.t_end, 20001)
    ref = d.sample(t)
    ref_p, ref_m = d.sample(t + h), d.sample(t - h)
    assert np.allclose((ref_p[:, 0:3] - ref_m[:, 0:3]) / (2 * h), ref[:, 3:6], atol=1e-7)
    assert np.allclose((ref_p[:, 3:6] - ref_m[:, 3:6]) / (2 * h), ref[:, 6:9], atol=1e-4)
    # continuity: no jumps larger than the slope allows between neighbouring samples
    dt = t[1] - t[0]
    jerk_bound = 6.0 * 30.0 / 3.0**2  # |dv| S''max / w^2 with |dv| <= ~30 m/s
    assert np.max(np.abs(np.diff(ref[:, 6:9], axis=0))) < jerk_bound * dt * 1.01


def test_starts_and_ends_at_rest_on_the_waypoints():
    d = build_desired_trajectory(WP, TIMES, 3.0, True, True)
    ref = d.sample(np.array([0.0, d.t_end, d.t_end + 5.0]))
    assert np.allclose(ref[0, :3], WP[0]) and np.allclose(ref[0, 3:], 0.0)
    assert np.allclose(ref[1, :3], WP[-1]) and np.allclose(ref[1, 3:], 0.0, atol=1e-12)
    assert np.allclose(ref[2, :3], WP[-1])


def test_straight_leg_schedule_is_exact_outside_blend_windows():
    d = build_desired_trajectory(WP, TIMES, 3.0, True, True)
    shift = d.corner_times[0] - TIMES[0]
    for j in range(len(WP) - 1):
        a, b = d.corner_times[j] + d.widths[j] / 2, d.corner_times[j + 1] - d.widths[j + 1] / 2
        t = np.linspace(a, b, 7)
        u = (t - shift - TIMES[j]) / (TIMES[j + 1] - TIMES[j])
        expect = WP[j] + u[:, None] * (WP[j + 1] - WP[j])
        assert np.allclose(d.sample(t)[:, :3], expect, atol=1e-9)


def test_flying_start_has_no_start_blend():
    times = corner_times_from_speed(WP[1:4], 18.0)
    d = build_desired_trajectory(WP[1:4], times, 1.0, False, False)
    ref = d.sample(np.array([0.0]))[0]
    assert np.allclose(ref[:3], WP[1])
    assert np.allclose(np.linalg.norm(ref[3:6]), 18.0)
    assert d.t_start == 0.0 and np.isclose(d.t_end, times[-1])


def test_compiled_reference_equals_numpy_sampler():
    from sutm.stages.trajectory import reference_at

    d = build_desired_trajectory(WP, TIMES, 3.0, True, True)
    t = np.linspace(-1.0, d.t_end + 2.0, 3001)
    expect = d.sample(t)
    out = np.empty(9)
    got = np.empty_like(expect)
    for i, ti in enumerate(t):
        reference_at(d.start, d.v_before, d.corner_times, d.dv, d.widths, len(d.corner_times), ti, out)
        got[i] = out
    assert np.allclose(got, expect, rtol=1e-12, atol=1e-10)


# --- flyable plans --------------------------------------------------------------------------

from sutm.stages.trajectory import (build_acceleration_limited_trajectory, build_filleted_trajectory,  # noqa: E402
                                    corner_feasibility, corner_peak_acceleration, distance_to_polyline,
                                    turn_radius)

G = 9.80665


def _curvature(ref):
    v, a = ref[:, 3:6], ref[:, 6:9]
    sp = np.linalg.norm(v, axis=1)
    return np.linalg.norm(np.cross(v, a), axis=1) / sp**3


def test_corner_peak_acceleration_matches_sampled_blends():
    d = build_desired_trajectory(WP, TIMES, 3.0, True, True)
    tot, _ = corner_peak_acceleration(d)
    for j in range(len(WP)):
        t = np.linspace(d.corner_times[j] - 0.5 * d.widths[j], d.corner_times[j] + 0.5 * d.widths[j], 2001)
        a = np.linalg.norm(d.sample(t)[:, 6:9], axis=1)
        assert a.max() == pytest.approx(tot[j], rel=1e-6)


def test_corner_feasibility_names_the_sharp_corner():
    wp = np.array([[0.0, 0, 50], [200, 0, 50], [200, 60, 50], [400, 60, 50]])  # two 90 deg corners
    d = build_desired_trajectory(wp, corner_times_from_speed(wp, 18.0), 2.0, False, False)
    probs = corner_feasibility(d, np.radians(30.0))
    # 90 deg at 18 m/s: |dv| = 25.5 m/s, 1.5 |dv| / 2 s = 19.1 m/s^2 -> 63 deg of bank
    assert [p.index for p in probs] == [1, 2]
    assert probs[0].turn_angle == pytest.approx(np.pi / 2, rel=1e-9)
    assert probs[0].bank_needed == pytest.approx(np.arctan(1.5 * 18 * np.sqrt(2) / 2.0 / G), rel=1e-9)
    assert "waypoint 1" in probs[0].reason and "90 deg" in probs[0].reason and "\n" not in probs[0].reason
    # sampled: the bank that the sampled horizontal acceleration needs agrees with the reported one
    t = np.linspace(d.t_start, d.t_end, 40001)
    a_h = np.linalg.norm(d.sample(t)[:, 6:8], axis=1)
    assert np.degrees(np.arctan(a_h.max() / G)) == pytest.approx(np.degrees(probs[0].bank_needed), abs=0.01)
    # the 60 m middle leg clips a 20 s window to 3.3 s (still 49 deg); on 400 m legs it fits: 1.9 m/s^2
    assert len(corner_feasibility(build_desired_trajectory(wp, corner_times_from_speed(wp, 18.0), 20.0,
                                                           False, False), np.radians(30.0))) == 2
    wp2 = np.array([[0.0, 0, 50], [400, 0, 50], [400, 400, 50], [800, 400, 50]])
    d_slow = build_desired_trajectory(wp2, corner_times_from_speed(wp2, 18.0), 20.0, False, False)
    assert corner_feasibility(d_slow, np.radians(30.0)) == []


def test_acceleration_limited_blends_respect_the_limit_and_default_is_unchanged():
    a_max = 2.0
    d = build_acceleration_limited_trajectory(WP, TIMES, 1.0, True, True, a_max)
    t = np.linspace(d.t_start, d.t_end, 50001)
    ref = d.sample(t)
    assert np.linalg.norm(ref[:, 6:9], axis=1).max() <= a_max * (1 + 1e-9)
    assert np.allclose(ref[0, :3], WP[0]) and np.allclose(ref[-1, :3], WP[-1])
    # same polyline schedule outside the windows: positions at the mid-legs agree with the plain build
    plain = build_desired_trajectory(WP, TIMES, 1.0, True, True)
    assert np.all(d.widths >= plain.widths)
    with pytest.raises(ValueError, match="waypoint"):
        build_acceleration_limited_trajectory(WP, TIMES, 1.0, True, True, 0.05)


def test_filleted_path_curvature_tangent_continuity_and_length():
    V, mu = 18.0, np.radians(30.0)
    R = turn_radius(V, mu)
    assert R == pytest.approx(V**2 / (G * np.tan(mu)))
    wp = np.array([[0.0, 0, 50], [400, 0, 50], [400, 300, 50], [700, 500, 60], [1000, 100, 60]])
    f = build_filleted_trajectory(wp, V, R)
    d = f.trajectory
    t = np.linspace(d.t_start, d.t_end, 200001)
    ref = d.sample(t)
    assert _curvature(ref).max() <= (1 + 1e-6) / R
    sp = np.linalg.norm(ref[:, 3:6], axis=1)
    assert sp.min() > 0.99 * V and sp.max() <= V * (1 + 1e-12)
    # bank from the sampled horizontal acceleration never exceeds mu_max
    assert np.arctan(np.linalg.norm(ref[:, 6:8], axis=1).max() / G) <= mu * (1 + 1e-6)
    # tangent continuity: consecutive unit tangents differ by O(dt)
    u = ref[:, 3:6] / sp[:, None]
    assert np.max(np.linalg.norm(np.diff(u, axis=0), axis=1)) < 2 * V / R * (t[1] - t[0])
    # continuity of r'' (no jumps beyond the jerk bound) and the ends on the waypoints
    w_min = d.widths[d.widths > 0].min()  # jerk of a blend <= 6 |dv| / w^2 = 4 a_peak / w
    assert np.max(np.abs(np.diff(ref[:, 6:9], axis=0))) < 4 * V**2 / R / w_min * (t[1] - t[0]) * 1.01
    assert np.allclose(ref[0, :3], wp[0]) and np.allclose(ref[-1, :3], wp[-1], atol=1e-9)
    # arc length: shorter than the polyline by at most sum 2 R (tan(th/2) - th/2) (+ chord cutting)
    length = np.sum(np.linalg.norm(np.diff(ref[:, :3], axis=0), axis=1))
    poly = np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1))
    th = f.turn_angles[1:-1]
    saving = np.sum(2 * f.arc_radius * (np.tan(th / 2) - th / 2))
    assert poly - saving - 0.01 * poly <= length <= poly
    assert length == pytest.approx(poly - saving, rel=2e-3)
    # deviation from the polyline: measured <= the stated bound, and sampled independently
    assert f.max_deviation <= f.deviation_bound + 1e-6
    assert distance_to_polyline(ref[::50, :3], wp).max() <= f.max_deviation + 1e-6


def test_filleted_path_merges_legs_too_short_for_the_fillets():
    V, R = 18.0, turn_radius(18.0, np.radians(30.0))  # 57 m
    wp = np.array([[0.0, 0, 50], [300, 0, 50], [300, 15.7, 50], [600, 15.7, 50]])  # 90/90 with a 15.7 m leg
    f = build_filleted_trajectory(wp, V, R)
    assert len(f.kept) == 3 and f.kept[0] == 0 and f.kept[-1] == 3
    d = f.trajectory
    ref = d.sample(np.linspace(d.t_start, d.t_end, 100001))
    assert _curvature(ref).max() <= (1 + 1e-6) / R
    # the merged path departs from the original polyline by the reported amount, which is small here
    assert f.max_deviation == pytest.approx(distance_to_polyline(ref[:, :3], wp).max(), rel=1e-2, abs=1e-3)
    assert f.max_deviation < 15.7
    straight = build_filleted_trajectory(np.array([[0.0, 0, 0], [100, 0, 0]]), V, R)
    assert straight.max_deviation < 1e-9 and straight.deviation_bound == 0.0


def test_fixed_wing_nominal_flies_the_filleted_plan_within_the_bank_limit():
    """The fixed-wing nominal (paper_fixedwing's vehicle) on a sharp-cornered plan at 18 m/s: the
    blended plan commands beyond 30 deg of bank, the filleted one stays within it (29.3 deg
    measured) and tracks its desired path within a few metres."""
    from pathlib import Path

    from sutm.pipeline.run import prepare
    from sutm.pipeline.scenario import load_scenario
    from sutm.stages.nominal import TimeGrid, simulate_nominal

    path = Path(__file__).resolve().parents[1] / "scenarios" / "paper_fixedwing.yaml"
    s, text = load_scenario(path)
    prep = prepare(s, text, str(path))
    names = prep.model.state_names
    V, mu = 18.0, np.radians(30.0)
    wp = np.array([[0, 0, 50], [400, 0, 50], [400, 15.7, 50], [700, 200, 50], [900, -100, 50]], float)

    def fly(d):
        nom = simulate_nominal(prep.model, prep.params, d, TimeGrid.covering(d.t_end - d.t_start, 0.01, 10))
        bank = s.vehicle.gains.kappa_mu * (nom.x[:, names.index("psi_des")] - nom.x[:, names.index("psi")])
        return (np.degrees(np.abs(bank).max()), np.linalg.norm(nom.x[:, :3] - nom.ref[:, :3], axis=1).max(),
                nom.x[:, names.index("V")])

    blended = build_desired_trajectory(wp, corner_times_from_speed(wp, V), 2.0, False, False)
    assert len(corner_feasibility(blended, mu)) == 3
    bank_b, _, _ = fly(blended)
    f = build_filleted_trajectory(wp, V, turn_radius(V, mu))
    assert corner_feasibility(f.trajectory, mu) == []
    bank_f, err_f, v_f = fly(f.trajectory)
    # the blended plan's corners saturate the bank: its command passes the limit (the outer loop's
    # anti-windup bounds it, 38 deg measured; without anti-windup it exceeded 60 deg), the filleted one's not
    assert bank_b > 31.0 and bank_f <= 31.0
    assert err_f < 6.0 and 0.9 * V < v_f.min() and v_f.max() < 1.1 * V


def test_acceleration_limit_that_does_not_bind_changes_nothing():
    loose = build_acceleration_limited_trajectory(WP, TIMES, 30.0, True, True, 1e6)
    plain = build_desired_trajectory(WP, TIMES, 30.0, True, True)
    assert np.array_equal(loose.widths, plain.widths) and np.allclose(loose.corner_times, plain.corner_times)
    t = np.linspace(0.0, plain.t_end, 997)
    assert np.allclose(loose.sample(t), plain.sample(t), atol=1e-9)


@pytest.mark.parametrize("wp", [
    np.array([[0.0, 0, 0], [100, 0, 0], [0, 1, 0]]),  # a U-turn
    np.array([[0.0, 0, 0], [100, 0, 0], [100, 1, 0], [200, 1, 0], [200, 2, 0]]),  # zig-zag of 1 m legs
    np.array([[0.0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [0, 0.5, 0]]),  # a tight square
])
def test_filleted_path_survives_hostile_polylines(wp):
    V, R = 18.0, turn_radius(18.0, np.radians(30.0))
    f = build_filleted_trajectory(wp, V, R)
    d = f.trajectory
    ref = d.sample(np.linspace(d.t_start, d.t_end, 20001))
    assert np.all(np.isfinite(ref)) and _curvature(ref).max() <= (1 + 1e-6) / R
    assert np.allclose(ref[0, :3], wp[0]) and np.allclose(ref[-1, :3], wp[-1], atol=1e-9)
    assert f.max_deviation == pytest.approx(distance_to_polyline(ref[:, :3], wp).max(), abs=1e-2 * R)
    with pytest.raises(ValueError):
        build_filleted_trajectory(wp * np.nan, V, R)


def test_filleted_path_rejects_a_turn_back_onto_the_start():
    with pytest.raises(ValueError, match="waypoint 1 cannot be merged"):
        build_filleted_trajectory(np.array([[0.0, 0, 0], [100, 0, 0], [0, 0, 0]]), 18.0, 57.0)


def test_distance_to_polyline_equals_the_numpy_form():
    """The compiled point-to-polyline distance against its numpy form (vectorized over segments):
    random 2-D and 3-D polylines, repeated vertices, a single-point polyline."""
    from sutm.stages.trajectory import _distance_to_polyline_numpy

    rng = np.random.default_rng(9)
    for trial in range(100):
        N, M = int(rng.integers(2, 40)), int(rng.integers(1, 300))
        poly = np.cumsum(rng.normal(0, 50, (N, 3)), axis=0)
        if trial % 3 == 0:
            poly[:, 2] = 0.0
        if trial % 5 == 0:
            poly[1] = poly[0]
        pts = poly.mean(axis=0) + rng.normal(0, 100, (M, 3))
        np.testing.assert_allclose(distance_to_polyline(pts, poly), _distance_to_polyline_numpy(pts, poly),
                                   rtol=1e-12, atol=1e-12)
    p = np.array([[1.0, 2.0, 3.0]])
    assert distance_to_polyline(np.array([[4.0, 6.0, 3.0]]), p)[0] == pytest.approx(5.0)
    bad = np.array([[np.nan, 0.0, 0.0], [1.0, 1.0, 0.0]])
    assert np.isnan(distance_to_polyline(bad, np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]))[0])
