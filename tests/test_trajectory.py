"""Desired trajectory: continuity of r, r', r'' and exactness on the straight legs."""

from __future__ import annotations

import numpy as np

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
