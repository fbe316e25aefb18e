"""Validation catches, before any stage runs, the inputs the stages could only fail on later
(issue 13 item 4): start/goal on, in or touching a building, an initial buffer that would swallow
them, and climbing plans that the 2-D replanner cannot repair.

The oracles here are independent of `checks.py`: Euclidean point-to-polygon distances from
segment projections, and point-in-polygon on the planner's own mitred buffered polygon
(`buffered_polygon`, a different code path from the half-plane slack the checks use).
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from sutm.pipeline.cli import app
from sutm.pipeline.scenario import ScenarioError, parse_scenario, waypoints_3d
from sutm.stages.planner.geometry2d import ObstacleField, buffered_polygon
from tests.conftest import SCENARIOS

runner = CliRunner()
BUNDLED = {p.name: yaml.safe_load(p.read_text()) for p in sorted(SCENARIOS.glob("*.yaml"))}


def outcome(data) -> ScenarioError | None:
    try:
        parse_scenario(copy.deepcopy(data), "v.yaml")
    except ScenarioError as exc:
        return exc
    return None


def three(buffer=10.0):
    d = copy.deepcopy(BUNDLED["paper_three_obstacles.yaml"])  # start (-200, 0), goal (200, 0), z = 30 m
    d["planner"]["initial_buffer"] = buffer
    return d


def add(d, **ob):
    d.setdefault("obstacles", []).append({"name": "trap", **ob})
    return d


# --- independent geometry ------------------------------------------------------------------------

def seg_dist(p, V) -> float:
    """Euclidean distance from p (2,) to the boundary of polygon V (K,2)."""
    a, b = V, np.roll(V, -1, axis=0)
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=1) / np.sum(ab * ab, axis=1), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))


def in_convex(p, V, tol=0.0) -> bool:
    """p inside or on the convex polygon V (either winding), edges moved out by tol."""
    a, b = V, np.roll(V, -1, axis=0)
    cross = (b[:, 0] - a[:, 0]) * (p[1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (p[0] - a[:, 0])
    cross = cross / np.linalg.norm(b - a, axis=1)
    return bool(np.all(cross >= -tol) or np.all(cross <= tol))


def footprint_of(ob) -> np.ndarray:
    if "polygon" in ob:
        return np.asarray(ob["polygon"], float)
    bx = ob["box"]
    hx, hy = bx["size"][0] / 2, bx["size"][1] / 2
    c, s = math.cos(bx.get("yaw", 0.0)), math.sin(bx.get("yaw", 0.0))
    loc = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return loc @ np.array([[c, -s], [s, c]]).T + np.asarray(bx["center"], float)


def ccw(V):
    x, y = V[:, 0], V[:, 1]
    return V if np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0 else V[::-1]


# --- fixed cases ---------------------------------------------------------------------------------

def test_start_on_a_wall_with_zero_buffer_is_rejected_naming_building_and_distance():
    d = add(three(0.0), box={"center": [-210.0, 0.0], "size": [20.0, 10.0]}, top=50.0)  # east wall at x = -200
    exc = outcome(d)
    assert exc.field == "plan.waypoints[0]", exc
    assert "on a wall of 'trap'" in exc.message and "distance 0 m" in exc.message, exc


def test_start_at_a_corner_and_goal_inside_are_rejected():
    d = add(three(0.0), box={"center": [-205.0, 5.0], "size": [10.0, 10.0]}, top=50.0)  # corner at (-200, 0)
    exc = outcome(d)
    assert exc.field == "plan.waypoints[0]" and "'trap'" in exc.message, exc
    d = add(three(0.0), box={"center": [201.0, 0.0], "size": [10.0, 10.0]}, top=50.0)
    exc = outcome(d)
    assert exc.field == "plan.waypoints[1]" and "4 m inside 'trap'" in exc.message, exc


@pytest.mark.parametrize("top, ok", [(30.0, False), (29.99, True), (30.01, False)])
def test_roof_at_the_flight_altitude(top, ok):
    d = add(three(0.0), box={"center": [-200.0, 0.0], "size": [8.0, 8.0]}, top=top)
    exc = outcome(d)
    if ok:   # 1 cm under the start: outside; the planner may still see it in the tube's band (capped buffer)
        assert exc is None, exc
    else:
        assert exc.field == "plan.waypoints[0]", exc
        assert ("on the roof of 'trap'" if top == 30.0 else "inside 'trap'") in exc.message, exc


def test_bottom_face_at_the_flight_altitude_is_touching():
    d = add(three(0.0), box={"center": [-200.0, 0.0], "size": [8.0, 8.0]}, base=30.0, top=60.0)
    exc = outcome(d)
    assert exc.field == "plan.waypoints[0]" and "on the bottom of 'trap'" in exc.message, exc


def test_initial_buffer_message_states_the_real_bound_and_that_bound_is_accepted():
    d = add(three(10.0), box={"center": [-210.0, 0.0], "size": [16.8, 100.0]}, top=50.0)  # wall at x = -201.6
    exc = outcome(d)
    assert exc.field == "planner.initial_buffer", exc
    assert "expected at most 1.599 m" in exc.message and "start is 1.6 m from 'trap'" in exc.message, exc
    assert "(got 10 m)" in exc.message, exc
    d["planner"]["initial_buffer"] = 1.599
    assert outcome(d) is None
    d["planner"]["initial_buffer"] = 1.6
    assert outcome(d).field == "planner.initial_buffer"
    d["planner"]["enabled"] = False   # no replanning: no buffer to fit
    d["planner"]["initial_buffer"] = 10.0
    assert outcome(d) is None


def test_buildings_not_meeting_the_altitude_do_not_bound_the_buffer():
    d = add(three(10.0), box={"center": [-210.0, 0.0], "size": [16.0, 100.0]}, top=20.0)  # 10 m below z = 30
    assert outcome(d) is None
    d = add(three(10.0), box={"center": [-210.0, 0.0], "size": [16.0, 100.0]}, base=40.0, top=60.0)
    assert outcome(d) is None


def test_climbing_plan_with_buildings_needs_planner_disabled():
    d = three()
    del d["plan"]["altitude"]
    d["plan"]["waypoints"] = [[-200.0, 0.0, 0.0], [-150.0, 0.0, 30.0], [200.0, 0.0, 30.0]]
    exc = outcome(d)
    assert exc.field == "plan.waypoints" and "planner.enabled: false" in exc.message, exc
    d["planner"]["enabled"] = False
    assert outcome(d) is None
    # no buildings: nothing can be unsafe, nothing to replan (the bundled ascent-cruise-descent)
    assert outcome(BUNDLED["paper_quadrotor.yaml"]) is None


def test_3d_waypoints_at_one_height_are_that_altitude():
    flat = three()
    d = copy.deepcopy(flat)
    del d["plan"]["altitude"]
    d["plan"]["waypoints"] = [[-200.0, 0.0, 30.0], [200.0, 0.0, 30.0]]
    a, b = parse_scenario(flat, "a"), parse_scenario(d, "b")
    assert b.plan == a.plan and b == a
    np.testing.assert_array_equal(waypoints_3d(a), waypoints_3d(b))


def test_cli_validate_rejects_each_case_with_one_line_exit_2(tmp_path):
    cases = {
        "wall": add(three(0.0), box={"center": [-210.0, 0.0], "size": [20.0, 10.0]}, top=50.0),
        "roof": add(three(0.0), box={"center": [200.0, 0.0], "size": [8.0, 8.0]}, top=30.0),
        "buffer": add(three(10.0), box={"center": [-210.0, 0.0], "size": [16.8, 100.0]}, top=50.0),
    }
    climb = three()
    del climb["plan"]["altitude"]
    climb["plan"]["waypoints"] = [[-200.0, 0.0, 0.0], [200.0, 0.0, 30.0]]
    cases["climb"] = climb
    for name, data in cases.items():
        path = tmp_path / f"{name}.yaml"
        path.write_text(yaml.safe_dump(data))
        res = runner.invoke(app, ["validate", str(path)])
        assert res.exit_code == 2, (name, res.output)
        lines = res.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"sutm: error: {path}: "), (name, res.output)
        assert "Traceback" not in res.output


def test_bundled_scenarios_validate_ok():
    for path in sorted(SCENARIOS.glob("*.yaml")):
        res = runner.invoke(app, ["validate", str(path)])
        assert res.exit_code == 0 and ": OK (" in res.output, res.output


# --- fuzz: random buildings on, at and near the start or goal -----------------------------------

@st.composite
def trap(draw):
    """A building placed relative to the start or goal: a wall, a corner or an inner point at a
    drawn signed distance, its roof or bottom at, above or below the flight altitude."""
    name = draw(st.sampled_from(["paper_three_obstacles.yaml", "city.yaml"]))
    d = copy.deepcopy(BUNDLED[name])
    s = parse_scenario(copy.deepcopy(d), "x")
    d["planner"]["initial_buffer"] = draw(st.sampled_from([0.0, 0.5, 3.0, 10.0]) | st.floats(0, 20))
    pts = waypoints_3d(s)
    which = draw(st.sampled_from([0, len(pts) - 1]))
    p, alt = pts[which, :2], float(pts[which, 2])
    kind = draw(st.sampled_from(["box", "rotated", "polygon"]))
    yaw = 0.0 if kind == "box" else draw(st.floats(-math.pi, math.pi))
    if kind == "polygon":
        k = draw(st.integers(3, 9))
        r = draw(st.floats(1.0, 30.0))
        V = np.array([[r * math.cos(yaw + 2 * math.pi * i / k), r * math.sin(yaw + 2 * math.pi * i / k)]
                      for i in range(k)])
    else:
        hx, hy = draw(st.floats(0.5, 30)), draw(st.floats(0.5, 30))
        c, sn = math.cos(yaw), math.sin(yaw)
        V = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]) @ np.array([[c, -sn], [sn, c]]).T
    K = len(V)
    i = draw(st.integers(0, K - 1))
    feature = draw(st.sampled_from(["edge", "vertex", "centre"]))
    if feature == "edge":
        t = draw(st.floats(0, 1))
        q = V[i] + t * (V[(i + 1) % K] - V[i])
        e = V[(i + 1) % K] - V[i]
        u = np.array([e[1], -e[0]]) / np.linalg.norm(e)
    elif feature == "vertex":
        q = V[i]
        u = q / np.linalg.norm(q)
    else:
        q, u = np.zeros(2), np.array([1.0, 0.0])
    dist = draw(st.sampled_from([0.0, 1e-7, -1e-7, 1e-4]) | st.floats(-3, 25))
    shift = p - q - dist * u                     # the feature lands `dist` from the endpoint
    vert = draw(st.sampled_from(["through", "roof_at", "roof_below", "roof_above", "bottom_at", "above"]))
    h = draw(st.floats(0.01, 40))   # height of the building
    small = draw(st.sampled_from([1e-7, 1e-3, 0.5]))
    top = {"through": alt + h / 2, "roof_at": alt, "roof_below": alt - small, "roof_above": alt + small,
           "bottom_at": alt + h, "above": alt + small + h}[vert]
    base = top - h
    if kind == "polygon":
        ob = {"name": "trap", "polygon": (V + shift).tolist(), "base": base, "top": top}
    else:
        ob = {"name": "trap", "box": {"center": shift.tolist(), "size": [2 * hx, 2 * hy], "yaw": yaw},
              "base": base, "top": top}
    d["obstacles"].append(ob)
    return d


def _check_trap(d):
    exc = outcome(d)
    s_pts = [np.asarray(d["plan"]["waypoints"][0], float), np.asarray(d["plan"]["waypoints"][-1], float)]
    alt = float(d["plan"]["altitude"])
    buf = float(d["planner"]["initial_buffer"])
    obs = [(ob["name"], ccw(footprint_of(ob)), float(ob.get("base", 0.0)), float(ob["top"])) for ob in d["obstacles"]]
    if exc is None:
        for p in s_pts:
            for name, V, base, top in obs:
                if base <= alt <= top:   # strictly outside, and outside the planner's grown footprint
                    assert not in_convex(p, V) and seg_dist(p, V) > buf, (name, p, buf)
                    assert not in_convex(p, buffered_polygon(V, buf)), (name, p, buf)
        # the two rules agree: the replanner's clamp (InformedRRTStar.max_buffers: half-plane distance
        # - 1e-6 m - eps) never lowers an accepted buffer of a building that meets the altitude
        meet = [V for _, V, base, top in obs if base <= alt <= top]
        if meet:
            field = ObstacleField(meet)
            assert np.all(field.halfspace_distance(np.array(s_pts)) - 1e-6 - field.eps >= buf)
        return
    text = str(exc)
    assert "\n" not in text and text == f"v.yaml: {exc.field}: {exc.message}", text
    names = [n for n, *_ in obs if f"'{n}'" in exc.message]
    assert names, exc
    n_last = len(d["plan"]["waypoints"]) - 1
    assert exc.field in ("plan.waypoints[0]", f"plan.waypoints[{n_last}]", "planner.initial_buffer"), exc
    if exc.field == "planner.initial_buffer":
        assert "expected at most" in exc.message and " m from " in exc.message, exc
        # justified: some endpoint lies in the planner's grown footprint of a building at the altitude
        assert any(base <= alt <= top and in_convex(p, buffered_polygon(V, buf), tol=_AT_MARGIN)
                   for p in s_pts for _, V, base, top in obs), exc
    else:
        assert "outside every obstacle" in exc.message and "distance" in exc.message, exc
        p = s_pts[0 if exc.field.endswith("[0]") else 1]
        assert any(base - _AT_MARGIN <= alt <= top + _AT_MARGIN and in_convex(p, V, tol=_AT_MARGIN)
                   for _, V, base, top in obs), exc


# The validator rejects an endpoint within ENDPOINT_MARGIN (1e-5 m) of a building; this oracle
# recomputes that distance its own way, so at exactly the margin the two round differently (a start
# drawn 1e-5 m from a rotated box's wall: the validator's distance 1e-05 m, the oracle's a few ulps
# above). The oracle's tolerance is the margin plus a rounding allowance far below any distance drawn.
_AT_MARGIN = 1e-5 + 1e-9
_SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow])  # first example loads kernels


@settings(max_examples=400, **_SETTINGS)
@given(trap())
def test_random_buildings_at_start_or_goal(d):
    _check_trap(d)


@pytest.mark.slow
@settings(max_examples=2000, **_SETTINGS)
@given(trap())
def test_random_buildings_at_start_or_goal_slow(d):
    _check_trap(d)
