"""Loading at scale: the fast obstacle reader (pipeline/scenario/fast.py) against the general one.

The fast path must give exactly what the general reader (bounded pyyaml pass + pydantic + the
same cross-checks) gives: the same scenario, the same prisms bit for bit, and for a broken file
the same one-line error — on generated cities, on the bundled city, and on thousands of random
edits of the obstacle lines (odd numbers such as 1e5, 01, -0, +1.0, .5, names pyyaml reads as
bools or nulls, quoting, spacing, tabs, comments, duplicates, misplaced lines). Speed is measured
in bench/bench_large.py, not here.
"""

from __future__ import annotations

import re
import sys
from datetime import timedelta

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sutm.pipeline import scenario as sc
from sutm.pipeline.scenario import ScenarioError, ObstacleTable, fast, load_scenario
from sutm.pipeline.scenario.safe_yaml import decode
from tests.conftest import ROOT, SCENARIOS

sys.path.insert(0, str(ROOT))
from bench.citygen import city_yaml  # noqa: E402

CITY_TEXT = (SCENARIOS / "city.yaml").read_text()


def general(path):
    """The general reader only (what load_scenario did before the fast path)."""
    text = sc.read_text(path)
    return sc.parse_scenario(decode(text, str(path)), str(path)), text


def outcome(fn, path):
    try:
        s, _ = fn(path)
    except ScenarioError as exc:
        return "error", str(exc)
    return "ok", s


def same_scenario(a, b) -> None:
    assert len(a.obstacles) == len(b.obstacles)
    for x, y in zip(a.obstacles, b.obstacles):
        assert x == y, (x, y)
        assert type(x.top) is type(y.top) is float and type(x.base) is float
    ra = a.model_copy(update={"obstacles": []})
    rb = b.model_copy(update={"obstacles": []})
    assert ra == rb and a == b and b == a
    assert a.model_dump() == b.model_dump()
    pa, pb = sc.obstacle_set(a).prisms, sc.obstacle_set(b).prisms
    for p, q in zip(pa, pb):
        assert p.name == q.name and p.z_min == q.z_min and p.z_max == q.z_max and p.is_box == q.is_box
        assert np.array_equal(p.footprint, q.footprint)
        assert p.box_yaw == q.box_yaw
        if p.is_box:
            assert np.array_equal(p.box_center, q.box_center) and np.array_equal(p.box_half, q.box_half)


def check_same(path) -> tuple[str, object]:
    fa, fb = outcome(load_scenario, path), outcome(general, path)
    assert fa[0] == fb[0], (fa, fb)
    if fa[0] == "error":
        assert fa[1] == fb[1]
    else:
        same_scenario(fa[1], fb[1])
    return fa


@pytest.mark.parametrize("n", [2, 7, 20])
def test_generated_cities_take_the_fast_path_and_match(tmp_path, n):
    p = tmp_path / "c.yaml"
    p.write_text(city_yaml(n, n, runs=10))
    assert fast.split(p.read_text()) is not None
    kind, s = check_same(p)
    assert kind == "ok" and isinstance(s.obstacles, ObstacleTable) and len(s.obstacles) == n * n


def test_bundled_city_takes_the_fast_path_and_matches(tmp_path):
    assert fast.split(CITY_TEXT) is not None
    s, _ = load_scenario(SCENARIOS / "city.yaml")
    assert isinstance(s.obstacles, ObstacleTable)
    check_same(SCENARIOS / "city.yaml")


@pytest.mark.parametrize("overrides", [{"monte_carlo.runs": 200, "seed": 3}, {"monte_carlo.runs": -5},
                                       {"seed": "x"}, {"monte_carlo.runs": 10, "obstacles": []}])
def test_command_line_overrides_keep_the_fast_path_and_match_the_general_reader(tmp_path, overrides):
    """`sutm run CITY --mc-runs N` (overrides) reads a large city on the fast path (columns) with the
    same scenario, or the same one-line error, as the general reader given the same overrides."""
    p = tmp_path / "c.yaml"
    p.write_text(city_yaml(12, 12, runs=10))

    def general_with(path):
        text = sc.read_text(path)
        return sc.parse_scenario(sc._apply_overrides(decode(text, str(path)), overrides), str(path)), text

    fa, fb = outcome(lambda q: load_scenario(q, dict(overrides)), p), outcome(general_with, p)
    assert fa[0] == fb[0], (fa, fb)
    if fa[0] == "error":
        assert fa[1] == fb[1]
        return
    same_scenario(fa[1], fb[1])
    if "obstacles" not in overrides:
        assert isinstance(fa[1].obstacles, ObstacleTable)
        assert fa[1].monte_carlo.runs == overrides["monte_carlo.runs"] and fa[1].seed == overrides["seed"]


def test_consistency_errors_are_reported_by_the_fast_path(tmp_path):
    """top <= base, a duplicate name, a non-convex polygon and a start inside a building are
    cross-checks: the fast path words them exactly like the general one."""
    lines = CITY_TEXT.splitlines()
    k = next(i for i, ln in enumerate(lines) if "name: b05," in ln)
    cases = {
        "top": lines[k].replace("top: 25.0", "top: -1.0"),
        "dup": lines[k].replace("name: b05,", "name: b01,"),
        "dent": "  - {name: b05, polygon: [[300.0, 0.0], [310.0, 0.0], [302.0, 2.0], [300.0, 10.0]], top: 5.0}",
        "bow": "  - {name: b05, polygon: [[0.0, 0.0], [10.0, 10.0], [10.0, 0.0], [0.0, 10.0]], top: 5.0}",
        "start": "  - {name: b05, box: {center: [-180.0, 0.0], size: [4.0, 4.0]}, top: 50.0}",
        "thin": "  - {name: b05, box: {center: [150.0, 150.0], size: [0.0000001, 4.0]}, top: 50.0}",
        "sliver": "  - {name: b05, polygon: [[150.0, 150.0], [250.0, 150.0], [200.0, 150.000000001]], top: 50.0}",
    }
    for label, line in cases.items():
        text = "\n".join(lines[:k] + [line] + lines[k + 1:]) + "\n"
        p = tmp_path / f"{label}.yaml"
        p.write_text(text)
        assert fast.split(text) is not None, label
        kind, msg = check_same(p)
        assert kind == "error", label
        if label == "thin":
            assert "box.size: expected each side at least 0.001 m" in msg
        if label == "sliver":  # 5e-10 m thick: convex, and accepted as a building before
            assert "polygon: expected a footprint at least 0.001 m thick" in msg


ODD_NUMBERS = ["1e5", "1.0e5", "1.0e+5", "01", "-0", "+1.0", "1_0.0", ".5", "1.", "0x10", "1:30", ".inf",
               "-.inf", ".nan", "1e400", "9" * 30, "12345678901234567890.5", "-0.0", "0", "7", "2.50", "1e-3"]
ODD_NAMES = ["yes", "no", "on", "Off", "null", "Null", "~", "y", "n", "true", "'b1'", '"b1"', "b 1", "1b", "_x",
             "a-b.c", "é", "x" * 101, "<<", "=", "!x", "&a", "*a", "b#1", "b,1", "[b]", "{b}", "N", "nan"]


@st.composite
def edited_city(draw):
    lines = CITY_TEXT.splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.startswith("  - {name: b00"))
    last = max(i for i, ln in enumerate(lines) if ln.startswith("  - {name:"))
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(first, last))
        op = draw(st.sampled_from(["number", "name", "chars", "dup", "delete", "insert", "space", "move"]))
        ln = lines[i]
        if op == "number":
            nums = list(re.finditer(r"-?[0-9]+\.[0-9]+", ln))
            if nums:
                m = nums[draw(st.integers(0, len(nums) - 1))]
                lines[i] = ln[:m.start()] + draw(st.sampled_from(ODD_NUMBERS)) + ln[m.end():]
        elif op == "name":
            if "name: " in ln and "," in ln[ln.index("name: "):]:
                k0 = ln.index("name: ") + 6
                lines[i] = ln[:k0] + draw(st.sampled_from(ODD_NAMES)) + ln[ln.index(",", k0):]
        elif op == "chars":
            k = draw(st.integers(0, len(ln)))
            lines[i] = ln[:k] + draw(st.sampled_from(["", " ", "\t", ",", ":", "#", "{", "}", "[", "]", "- ", "  ",
                                                      "x", "0", "\r", ", yaw: 0.1", ", base: 1.0", " # c"])) \
                + ln[k + draw(st.integers(0, 3)):]
        elif op == "dup":
            lines.insert(i, ln)
        elif op == "delete":
            del lines[i]
        elif op == "insert":
            lines.insert(i, draw(st.sampled_from(["", "  # comment", "#x", "   ", "  - 5", "extra: 1", "  x: 1",
                                                  "obstacles:", "- {name: q, box: {center: [0.0, 900.0], "
                                                  "size: [1.0, 1.0]}, top: 5.0}"])))
        elif op == "space":
            lines[i] = ln.replace(", ", draw(st.sampled_from([",", ",  ", " , "])), 1)
        else:
            j = draw(st.integers(0, len(lines) - 1))
            lines.insert(j, lines.pop(i))
    return "\n".join(lines) + draw(st.sampled_from(["\n", "", "\n\n", "\nbeta: 0.99\n"]))


_counter = [0]


@settings(max_examples=150, deadline=timedelta(seconds=10),
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(edited_city())
def test_random_edits_give_the_same_outcome(tmp_path, text):
    _counter[0] += 1
    p = tmp_path / f"e{_counter[0]}.yaml"
    p.write_text(text)
    check_same(p)


@pytest.mark.slow
@settings(max_examples=2000, deadline=timedelta(seconds=10),
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(edited_city())
def test_random_edits_slow(tmp_path, text):
    _counter[0] += 1
    p = tmp_path / f"s{_counter[0]}.yaml"
    p.write_text(text)
    check_same(p)


def test_caps_are_raised_and_still_bounded():
    assert sc.MAX_OBSTACLES == 200_000 and sc.MAX_ITEMS > sc.MAX_OBSTACLES
    assert sc.MAX_FILE_BYTES == 64 * 2**20 and sc.MAX_NODES == 8_000_000


@st.composite
def near_degenerate_polygons(draw):
    k = draw(st.integers(3, 9))
    scale = draw(st.sampled_from([1e-6, 1e-3, 1.0, 50.0, 1e6]))
    off = draw(st.sampled_from([0.0, 1e3, 1e7 - 1e6]))
    if draw(st.booleans()):
        ang = sorted(draw(st.lists(st.floats(0, 2 * np.pi, exclude_max=True), min_size=k, max_size=k)))
        pts = [[off + scale * np.cos(a), off + scale * np.sin(a)] for a in ang]
    else:
        pts = draw(st.lists(st.lists(st.integers(-3, 3).map(float), min_size=2, max_size=2), min_size=k, max_size=k))
        pts = [[off + scale * x, off + scale * y] for x, y in pts]
    if draw(st.booleans()):   # nudge one vertex by a hair (near-collinear, near-repeated)
        i = draw(st.integers(0, k - 1))
        pts[i] = [pts[i][0] + draw(st.sampled_from([0.0, 1e-12, -1e-9, 1e-6])) * scale, pts[i][1]]
    if draw(st.booleans()):
        pts = pts[::-1]
    return np.array(pts)


@settings(max_examples=400, deadline=None)
@given(near_degenerate_polygons())
def test_clearly_convex_implies_the_one_by_one_checks_pass(V):
    from sutm.pipeline.scenario.table import clearly_convex
    from sutm.stages.geometry import convexity_problem

    if clearly_convex(V[None])[0]:
        assert sc._self_intersection(V) is None
        assert convexity_problem(V) is None
        assert not np.any(np.linalg.norm(np.roll(V, -1, axis=0) - V, axis=1) == 0)


# ---------------------------------------------------------------- replanned scenario of a large city (issue 19)

def test_replanned_scenario_of_a_large_city_keeps_the_obstacle_lines(tmp_path):
    """Above 1,000 buildings the replanned YAML re-reads only the rest of the file and writes the
    obstacle lines back verbatim: the result loads to the same buildings and the new plan."""
    from types import SimpleNamespace

    import yaml

    sys.path.insert(0, str(ROOT))
    from bench.citygen import street_y, write_city
    from sutm.pipeline.run import prepare, replanned_scenario_yaml

    path = write_city(tmp_path / "city.yaml", 32, 32)
    s, text = load_scenario(path)
    prep = prepare(s, text, str(path))
    y = street_y(32)
    wp = np.array([[-30.0, y, 40.0], [900.0, y + 2.0, 40.0], [1890.0, y, 40.0]])
    result = SimpleNamespace(final=SimpleNamespace(waypoints=wp, desired=SimpleNamespace(corner_times=np.array([0.0, 150.0, 320.0]))),
                             reason="converged", safe=True, length=1920.0)
    out = replanned_scenario_yaml(prep, result)
    lines = set(out.split("\n"))
    assert all(ln in lines for ln in text.split("\n") if ln.lstrip().startswith("- {name: "))  # verbatim
    (tmp_path / "r.yaml").write_text(out)
    s2, text2 = load_scenario(tmp_path / "r.yaml")
    assert isinstance(s2.obstacles, ObstacleTable) and s2.obstacles == s.obstacles
    assert s2.name == s.name + "_replanned" and s2.plan.waypoints == [[-30.0, y], [900.0, y + 2.0], [1890.0, y]]
    full = yaml.safe_load(out)  # the general reader agrees
    assert len(full["obstacles"]) == 32 * 32 and full["plan"]["altitude"] == 40.0
    assert fast.set_aside_obstacles("name: x\nobstacles:\n  - name: a\n    top: 3\n") is None  # block style: declined
