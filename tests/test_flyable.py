"""Plans the vehicle can fly (issue 12 item 4): the fixed-wing outer loop's anti-windup, the replan
builders (fillets for the fixed-wing, acceleration-limited blends for the quadrotor), the planner's
path-offset buffer floor, validation of declared fixed-wing corners, and the city_fw scenarios."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from sutm.pipeline.cli import app
from sutm.pipeline.run import prepare
from sutm.pipeline.scenario import load_scenario
from sutm.stages.models import FIXED_WING_MODEL, fixedwing
from sutm.stages.replan import AccelerationLimitedBuilder, FilletedBuilder, path_offsets, tracking_error
from sutm.stages.trajectory import (build_desired_trajectory, corner_feasibility, corner_peak_acceleration,
                                    corner_times_from_speed, turn_radius)
from tests.conftest import SCENARIOS
from tests.test_models import central_differences

runner = CliRunner()
MU_MAX = math.radians(30.0)
SQUARE = np.array([[0, 0, 50], [300, 0, 50], [300, 300, 50], [0, 300, 50]], float)  # two 90 deg corners
SHORT = np.array([[0, 0, 50], [400, 0, 50], [400, 15.7, 50], [700, 200, 50], [900, -100, 50]], float)


@pytest.fixture(scope="module")
def fw_prep():
    path = SCENARIOS / "paper_fixedwing.yaml"
    s, text = load_scenario(path)
    return prepare(s, text, str(path))


# --- model: anti-windup ------------------------------------------------------------------------

def saturated_state(rng, p):
    """A state and reference with every limiter active: bank command far beyond mu_max, a large
    position error (acceleration command beyond g tan mu_max) and V_des far outside its band."""
    V = rng.uniform(12, 20)
    psi = rng.uniform(-3, 3)
    x = np.concatenate([rng.normal(0, 50, 3), [V, psi, rng.uniform(-0.2, 0.2), rng.uniform(1, 6),
                                              V * rng.choice([0.4, 1.8]), psi + rng.choice([-1, 1]) * 0.9],
                        rng.normal(0, 0.3, 5)])
    ref = np.zeros(9)
    ref[0:3] = x[0:3] + rng.normal(0, 60, 3) * [1, 1, 0.05]
    ref[3:5] = V * np.array([math.cos(psi), math.sin(psi)])
    ref[6:8] = rng.normal(0, 3, 2)
    return x, ref


@pytest.mark.parametrize("seed", range(6))
def test_saturated_outer_loop_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(300 + seed)
    x, ref, p = FIXED_WING_MODEL.example(rng)
    x, ref = saturated_state(rng, p)
    kmu = p[fixedwing.P_KMU]
    assert abs(kmu * (x[8] - x[4])) > p[fixedwing.P_MUMAX]  # the bank saturation is active
    n = rng.normal(0, 1, 3)
    A, B = FIXED_WING_MODEL.jacobians(x, ref, p, n)
    Af, Bf = central_differences(FIXED_WING_MODEL, x, ref, p, n)
    assert np.max(np.abs(A - Af)) <= 1e-6 * np.max(np.abs(Af)), np.unravel_index(np.argmax(np.abs(A - Af)), A.shape)
    assert np.max(np.abs(B - Bf)) <= 1e-6 * np.max(np.abs(Bf))


def test_antiwindup_is_exactly_inactive_on_small_signals_and_active_beyond():
    """With small errors f equals the unlimited loop's f bit for bit; with a saturated bank psi_des
    is pulled back (psi_des' smaller than without anti-windup)."""
    rng = np.random.default_rng(7)
    x, ref, p = FIXED_WING_MODEL.example(rng)
    V, psi = 16.0, 0.3
    x[3], x[4], x[7], x[8] = V, psi, V + 0.3, psi + 0.05
    ref[0:3] = x[0:3] + [1.0, -0.5, 0.2]
    ref[3:6] = V * np.array([math.cos(psi), math.sin(psi), 0.0]) + p[fixedwing.P_WMX:fixedwing.P_WMZ + 1]
    ref[6:9] = [0.3, -0.2, 0.0]
    off = p.copy()
    off[[fixedwing.P_ALAT, fixedwing.P_ALON]] = 1e12
    off[[fixedwing.P_KAW, fixedwing.P_KAWV]] = 0.0
    n = np.zeros(3)
    assert np.array_equal(FIXED_WING_MODEL.f(x, ref, n, p), FIXED_WING_MODEL.f(x, ref, n, off))
    x[8] = psi + 2.0  # a heading error the bank cannot follow
    assert FIXED_WING_MODEL.f(x, ref, n, p)[8] < FIXED_WING_MODEL.f(x, ref, n, off)[8]
    x[8], x[7] = psi, 3.0 * V  # V_des far above the band
    assert FIXED_WING_MODEL.f(x, ref, n, p)[7] < FIXED_WING_MODEL.f(x, ref, n, off)[7] - 10.0


@pytest.mark.parametrize("V", [10.0, 14.0, 18.0])
@pytest.mark.parametrize("wp", [SQUARE, SHORT], ids=["square", "short_leg"])
def test_nominal_stays_bounded_on_sharp_corners(fw_prep, V, wp):
    """Blended (not filleted) plans whose corners need far more than 30 deg of bank: the nominal
    stays within one turn radius R = V^2 / (g tan 30 deg) of its desired path, its airspeed within
    +-40 % of the commanded one and its bank within the limit, and it settles on the path again
    (measured: at most 0.82 R, airspeed -31 %..+32 %). Without anti-windup V reached 1,273 m/s."""
    from sutm.stages.nominal import TimeGrid, simulate_nominal

    d = build_desired_trajectory(wp, corner_times_from_speed(wp, V), 2.0, False, False)
    assert corner_feasibility(d, MU_MAX)  # the corners are not flyable as declared
    nom = simulate_nominal(fw_prep.model, fw_prep.params, d, TimeGrid.covering(d.t_end + 40.0, 0.01, 10))
    err = np.linalg.norm(nom.x_fine[:, :3] - nom.ref_fine[:, :3], axis=1)
    airspeed = nom.x_fine[:, 3]
    R = turn_radius(V, MU_MAX)
    assert np.all(np.isfinite(nom.x_fine))
    assert err.max() <= R, (err.max(), R)
    assert 0.6 * V <= airspeed.min() and airspeed.max() <= 1.4 * V
    assert np.abs(fixedwing.bank_angle(nom.x_fine, fw_prep.params)).max() < MU_MAX
    assert err[-500:].max() < 0.05 * R  # back on the path after the last corner


# --- replan builders and buffers -----------------------------------------------------------------

def test_filleted_builder_respects_the_turn_radius():
    V = 18.0
    R = turn_radius(V, MU_MAX)
    path = np.array([[-180.0, 0.0], [-60.0, -8.0], [-20.0, 60.0], [180.0, 0.0]])
    d = FilletedBuilder(altitude=40.0, speed=V, radius=R)(path)
    assert corner_feasibility(d, MU_MAX) == []
    ref = d.sample(np.linspace(d.t_start, d.t_end, 20001))
    assert np.allclose(ref[:, 2], 40.0) and np.allclose(np.linalg.norm(ref[:, 3:5], axis=1).min(), V, rtol=0.02)
    assert np.allclose(ref[0, :2], path[0]) and np.allclose(ref[-1, :2], path[-1])


@pytest.mark.parametrize("V", [10.0, 18.0])
def test_filleted_plan_survives_being_written_with_rounded_waypoints(V):
    """The replanned YAML keeps 4 decimals of the fillet points and re-blends them with the declared
    blend_time: a nearly collinear planner vertex (a 1e-4 rad turn) must not leave a millimetre leg
    whose rounded direction needs a bank of 80 deg (found on city_fw_18); every corner of the
    re-read plan stays within max_bank."""
    R = turn_radius(V, MU_MAX)
    path = np.array([[-180.0, 0.0], [-100.0, -6.0], [-20.0, -12.0 + 1e-4 * 80.0], [40.0, -16.5], [180.0, 0.0]])
    d = FilletedBuilder(altitude=40.0, speed=V, radius=R)(path)
    legs = np.linalg.norm(np.diff(d.waypoints, axis=0), axis=1)
    assert legs.min() >= 0.999  # MIN_ARC_CHORD
    wp = np.round(d.waypoints, 4)
    again = build_desired_trajectory(wp, corner_times_from_speed(wp, V), 2.0, False, False)
    assert corner_feasibility(again, MU_MAX) == []


def test_acceleration_limited_builder_keeps_the_limit_and_slows_down_when_it_must():
    a_max = 2.0
    b = AccelerationLimitedBuilder(altitude=40.0, speed=6.0, blend_time=3.0, start_at_rest=True, end_at_rest=True,
                                   max_acceleration=a_max)
    long = np.array([[-180.0, 0.0], [0.0, -8.0], [180.0, 0.0]])
    d = b(long)
    tot, _ = corner_peak_acceleration(d)
    assert tot.max() <= a_max * (1 + 1e-9)
    assert b.speed_for(np.column_stack([long, np.full(3, 40.0)])) == 6.0
    short = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 6.0], [12.0, 6.0]])  # 6 m legs: cannot at 6 m/s
    d = b(short)
    ref = d.sample(np.linspace(d.t_start, d.t_end, 20001))
    assert np.linalg.norm(ref[:, 6:9], axis=1).max() <= a_max * (1 + 1e-6)
    assert np.linalg.norm(ref[:, 3:5], axis=1).max() < 6.0  # flown slower


def test_path_offsets_measure_the_departure_near_each_obstacle():
    """A nominal 3 m off the planned polyline along x in [40, 60] and on it elsewhere: the obstacle
    beside that stretch gets 3 m, one far away 0."""
    x = np.linspace(0.0, 100.0, 1001)
    y = np.where((x > 40) & (x < 60), 3.0, 0.0)
    nominal = SimpleNamespace(x=np.column_stack([x, y, np.zeros_like(x)]))
    check = SimpleNamespace(nominal=nominal)
    near = np.array([[45.0, 5.0], [55.0, 5.0], [55.0, 15.0], [45.0, 15.0]])
    far = near + [0.0, 100.0]
    off = path_offsets(check, np.array([[0.0, 0.0], [100.0, 0.0]]), [near, far[::-1]], np.array([1.0, 1.0]))
    assert off[0] == pytest.approx(3.0) and off[1] == 0.0
    nominal.x_fine, nominal.ref_fine = nominal.x, np.column_stack([x, np.zeros((len(x), 2))])
    assert tracking_error(check) == pytest.approx(3.0)


# --- validation ----------------------------------------------------------------------------------

def test_validation_rejects_a_sharp_fixed_wing_corner_naming_it(tmp_path):
    data = yaml.safe_load((SCENARIOS / "paper_fixedwing.yaml").read_text())
    data["plan"] = {"altitude": 60.0, "waypoints": [[0.0, 0.0], [300.0, 0.0], [300.0, 300.0]], "speed": 18.0,
                    "blend_time": 1.0}
    path = tmp_path / "sharp.yaml"
    path.write_text(yaml.safe_dump(data))
    res = runner.invoke(app, ["validate", str(path)])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"sutm: error: {path}: plan.waypoints[1]: expected a corner")
    # oracle: |dv| = 18 sqrt(2) m/s in a 1 s window peaks at 1.5 |dv| = 38.18 m/s^2: atan(38.18 / g) = 75.6 deg
    need = math.degrees(math.atan(1.5 * 18.0 * math.sqrt(2.0) / 9.80665))
    assert f"needs a bank of {need:.0f}°" in lines[0] and "(max_bank 30°)" in lines[0], lines[0]
    data["plan"]["blend_time"] = 12.0  # a wide enough blend flies it within 30 deg
    path.write_text(yaml.safe_dump(data))
    assert runner.invoke(app, ["validate", str(path)]).exit_code == 0


def test_paper_fixedwing_corners_are_within_the_bank_limit(fw_prep):
    bad = corner_feasibility(fw_prep.desired, fw_prep.scenario.vehicle.max_bank)
    assert bad == []


@pytest.mark.parametrize("speed", [10, 14, 18])
def test_city_fw_scenarios_validate(speed):
    res = runner.invoke(app, ["validate", str(SCENARIOS / f"city_fw_{speed}.yaml")])
    assert res.exit_code == 0 and ": OK (fixed_wing" in res.output, res.output


# --- the 3 speeds x 3 uncertainty settings matrix --------------------------------------------------

UNCERTAINTY = {"p0_zero": {}, "std_0.5": {"std": {"x": 0.5, "y": 0.5, "z": 0.5}},
               "stationary": {"stationary_gusts": True}}


@pytest.mark.slow
@pytest.mark.parametrize("initial", list(UNCERTAINTY), ids=list(UNCERTAINTY))
@pytest.mark.parametrize("speed", [10, 14, 18])
def test_city_fw_matrix_runs_without_fault_and_tracks_within_bound(tmp_path, speed, initial):
    data = yaml.safe_load((SCENARIOS / f"city_fw_{speed}.yaml").read_text())
    data["initial"] = UNCERTAINTY[initial]
    data["name"] = f"city_fw_{speed}_{initial}"
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "out"
    res = runner.invoke(app, ["run", str(path), "--out", str(out), "--mc-runs", "2000", "-q"])
    assert res.exit_code in (0, 4), res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["verdict"] != "ERROR"
    replanned = out / f"{data['name']}_replanned.yaml"
    if replanned.exists():
        # the repaired plan validates as a declared plan (its fillets within the bank limit) and its
        # nominal tracks its desired path within the planner's stated bound
        from sutm.stages.nominal import simulate_nominal
        from sutm.stages.replan import DEFAULTS

        s, text = load_scenario(replanned)
        prep = prepare(s, text, str(replanned))
        nom = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
        err = np.linalg.norm(nom.x_fine[:, :3] - nom.ref_fine[:, :3], axis=1).max()
        assert err <= DEFAULTS.tracking_bound, err


def test_offset_candidates_hold_every_footprint_the_nominal_comes_near():
    """Above 64 footprints `path_offsets` examines only the grid-index candidates: every footprint
    some nominal point comes within buffer + dev_max of (half-plane distance, brute force over all
    footprints, either winding) is among them."""
    from sutm.stages.replan import _offset_candidates

    rng = np.random.default_rng(12)
    for trial in range(10):
        n = int(rng.integers(65, 300))
        fps = []
        for _ in range(n):
            k = int(rng.integers(3, 9))
            c, r = rng.uniform(-800, 800, 2), rng.uniform(5, 25)
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            v = c + r * np.column_stack([np.cos(ang), np.sin(ang)])
            fps.append(v if trial % 2 else v[::-1])
        pos = np.column_stack([np.linspace(-800, 800, 400), rng.normal(0, 40, 400)])
        buffers = rng.uniform(0, 10, n)
        dev_max = float(rng.uniform(0, 5))
        cand = set(_offset_candidates(pos, fps, buffers, dev_max).tolist())
        for i, v in enumerate(fps):
            e = np.roll(v, -1, axis=0) - v
            nrm = np.stack([e[:, 1], -e[:, 0]], axis=1)
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
            nrm *= np.sign(np.sum(nrm * (v - v.mean(axis=0)), axis=1, keepdims=True))
            dist = np.max(pos @ nrm.T - np.sum(nrm * v, axis=1), axis=1)
            if np.any(dist <= buffers[i] + dev_max):
                assert i in cand, (trial, i)
