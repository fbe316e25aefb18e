"""Property-based tests: thousands of malformed and hostile scenario files.

Every input must end in exactly one of two ways: the scenario is accepted *and* its stage inputs
can be prepared (`prepare` runs, all arrays finite), or a `ScenarioError` whose text is one line
`FILE: FIELD: message` -- never another exception, never a hang. Inputs are generated from the
bundled scenarios (deep mutations at random paths: wrong types, NaN/inf, huge numbers and lists,
missing and unknown fields at any depth), from raw bytes and text, YAML bombs and deep nesting,
random footprints, starts and goals inside buildings, waypoints outside the planner bounds,
zero-length plans and fixed-wing plans that need V_des = 0 or +-90 deg pitch. Where the culprit
is known, the error must name it (the field is the mutated path, a prefix of it, or below it).

The default run is sized to finish in well under a minute; `-m slow` runs the same properties
with many more examples. A few checks run the real CLI in a subprocess (exit code 2, one stderr
line, no traceback).
"""

from __future__ import annotations

import copy
import re
import math
import os
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from sutm.pipeline import scenario as sc
from sutm.pipeline.cli import app
from sutm.pipeline.run import prepare
from sutm.pipeline.scenario import ScenarioError, load_scenario, parse_scenario
from sutm.stages.geometry import convexity_problem
from tests.conftest import ROOT, SCENARIOS

BUNDLED_TEXT = {p.name: p.read_text() for p in sorted(SCENARIOS.glob("*.yaml"))}
# the fuzzed copies are parsed as fuzz.yaml elsewhere: make files they reference (GeoJSON
# buildings, issue 16) absolute, as they are relative to the bundled scenario's folder
BUNDLED_TEXT = {n: re.sub(r"(geojson:\s*)([^,}\s]+)", lambda m: m.group(1) + str(SCENARIOS / m.group(2)), t)
                for n, t in BUNDLED_TEXT.items()}
BUNDLED = {name: yaml.safe_load(text) for name, text in BUNDLED_TEXT.items()}
NAMES = sorted(BUNDLED)

_COMMON = dict(deadline=timedelta(seconds=5), print_blob=True,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                      HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])


def fast(n: int):
    return settings(max_examples=n, **_COMMON)


def slow(n: int):
    return settings(max_examples=n, **_COMMON)


runner = CliRunner()


# --- oracles -------------------------------------------------------------------------------------

def _check_error(exc: ScenarioError, label: str) -> None:
    text = str(exc)
    assert "\n" not in text and "\r" not in text, repr(text)
    assert text.startswith(f"{label}: "), text
    assert exc.field and exc.message, text
    assert len(text) < 1200, text
    assert text == f"{exc.file}: {exc.field}: {exc.message}"


def _check_prepared(s, text: str, label: str) -> None:
    """An accepted scenario must yield finite stage inputs."""
    prep = prepare(s, text, label)
    assert np.all(np.isfinite(prep.params))
    assert np.all(np.isfinite(prep.P0))
    assert prep.grid.n_out >= 1
    ts = np.linspace(prep.desired.t_start, prep.desired.t_end, 7)
    assert np.all(np.isfinite(prep.desired.sample(ts)))
    assert len(prep.obstacles) == len(s.obstacles)


def outcome_of_data(data, label: str = "fuzz.yaml"):
    """parse_scenario on decoded data: returns the ScenarioError or None (accepted and prepared)."""
    try:
        s = parse_scenario(data, label)
    except ScenarioError as exc:
        _check_error(exc, label)
        return exc
    _check_prepared(s, yaml.safe_dump(data, allow_unicode=True) if isinstance(data, dict) else "", label)
    return None


def outcome_of_file(path: Path):
    """load_scenario on a file: returns the ScenarioError or None (accepted and prepared)."""
    try:
        s, text = load_scenario(path)
    except ScenarioError as exc:
        _check_error(exc, str(path))
        return exc
    _check_prepared(s, text, str(path))
    return None


def fmt(path) -> str:
    return sc._format_path(tuple(path))


def is_prefix(a: str, b: str) -> bool:
    """Field path a is b or an ancestor of b (component-wise)."""
    if a == "(top level)":
        return True
    return b == a or b.startswith(a + ".") or b.startswith(a + "[")


def related(field: str, path) -> bool:
    """The error names the mutated node, one of its ancestors, or something inside it."""
    p = fmt(path)
    return is_prefix(field, p) or is_prefix(p, field)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


_counter = [0]


def write(scratch: Path, content, suffix=".yaml") -> Path:
    _counter[0] += 1
    p = scratch / f"f{_counter[0]}{suffix}"
    if isinstance(content, bytes):
        p.write_bytes(content)
    else:
        p.write_text(content, encoding="utf-8")
    return p


def dump(data) -> str:
    return yaml.safe_dump(data, allow_unicode=True, sort_keys=False, width=10_000)


# --- tree helpers --------------------------------------------------------------------------------

def all_paths(obj, prefix=()):
    yield prefix, obj
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from all_paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from all_paths(v, prefix + (i,))


PATHS = {n: list(all_paths(d)) for n, d in BUNDLED.items()}


def is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def get(d, path):
    for k in path:
        d = d[k]
    return d


def put(d, path, value):
    get(d, path[:-1])[path[-1]] = value


# --- strategies ----------------------------------------------------------------------------------

SPECIAL_NUMBERS = [0, -0.0, -1, 1, 1e308, -1e308, 1e-308, 5e-324, -5e-324, math.nan, math.inf, -math.inf,
                   2**31, 2**53 + 1, 2**63, 2**64, -(2**63), 10**309, -(10**309), 10**400, 1e20, 0.5]
leafy = st.one_of(
    st.none(), st.booleans(), st.sampled_from(SPECIAL_NUMBERS),
    st.integers(min_value=-(10**400), max_value=10**400), st.integers(-5, 5),
    st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e3, 1e3),
    st.text(max_size=30), st.sampled_from(["", "1.5", "nan", ".inf", "yes", "quadrotor", "fixed_wing",
                                           "~", "null", "0x10", "1e400", "\n", "a/b", "../x", "é", "\x00"]),
)
hostile = st.recursive(
    leafy,
    lambda inner: st.one_of(st.lists(inner, max_size=6),
                            st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12,
)


def different_kind(orig):
    """Values of another kind than orig (a number for text, text for a number, ...)."""
    if is_number(orig):
        return st.one_of(st.text(max_size=10), st.lists(st.floats(allow_nan=False), max_size=3),
                         st.dictionaries(st.text(max_size=3), st.integers(), max_size=2), st.booleans())
    if isinstance(orig, str):
        return st.one_of(st.integers(), st.floats(), st.lists(st.text(max_size=3), max_size=3), st.booleans(),
                         st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))
    if isinstance(orig, bool):
        return st.one_of(st.integers(), st.text(max_size=5), st.floats(), st.lists(st.booleans(), max_size=2))
    if isinstance(orig, list):
        return st.one_of(st.integers(), st.floats(), st.text(max_size=5), st.booleans(),
                         st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))
    return st.one_of(st.integers(), st.floats(), st.text(max_size=5), st.booleans(),
                     st.lists(st.integers(), max_size=3))


@st.composite
def mutated(draw, max_mutations=4):
    """A bundled scenario with 1..max_mutations random deep mutations."""
    name = draw(st.sampled_from(NAMES))
    data = copy.deepcopy(BUNDLED[name])
    for _ in range(draw(st.integers(1, max_mutations))):
        paths = list(all_paths(data))
        path, node = draw(st.sampled_from(paths))
        op = draw(st.sampled_from(["replace", "kind", "delete", "add", "list", "scale"]))
        if op in ("replace", "kind") and path:
            put(data, path, draw(hostile if op == "replace" else different_kind(node)))
        elif op == "delete" and path:
            parent = get(data, path[:-1])
            del parent[path[-1]]
        elif op == "add" and isinstance(node, dict):
            node["zz" + draw(st.text(max_size=10))] = draw(hostile)
        elif op == "list" and isinstance(node, list):
            how = draw(st.sampled_from(["empty", "truncate", "dup", "append", "reverse", "repeat", "shuffle"]))
            if how == "empty":
                node.clear()
            elif how == "truncate" and node:
                del node[draw(st.integers(0, len(node) - 1)):]
            elif how == "dup" and node:
                i = draw(st.integers(0, len(node) - 1))
                node.insert(i, copy.deepcopy(node[i]))
            elif how == "append":
                node.append(draw(hostile))
            elif how == "reverse":
                node.reverse()
            elif how == "repeat" and node:
                node[:] = node * draw(st.sampled_from([2, 10, 300, 4000]))
            elif how == "shuffle" and len(node) > 1:
                node[:] = draw(st.permutations(node))
        elif op == "scale" and is_number(node) and path:
            try:
                put(data, path, node * draw(st.sampled_from([-1, 0, 1e-9, 1e3, 1e9, 1e300])))
            except OverflowError:  # a huge int times a float
                put(data, path, -node)
    return name, data


def numeric_leaves(name):
    return [p for p, v in PATHS[name] if is_number(v) and p]


# --- 1. deep mutations of the bundled scenarios --------------------------------------------------

def _prop_mutations(case, scratch):
    _, data = case
    outcome_of_data(data)
    try:
        text = dump(data)
    except (yaml.YAMLError, ValueError, TypeError, OverflowError):
        return
    outcome_of_file(write(scratch, text))


@fast(300)
@given(mutated())
def test_deep_mutations_are_accepted_or_named(scratch, case):
    _prop_mutations(case, scratch)


@pytest.mark.slow
@slow(5000)  # ~120 s of CI (8,000 took 197 s); hypothesis draws new cases every run
@given(mutated(max_mutations=8))
def test_deep_mutations_slow(scratch, case):
    _prop_mutations(case, scratch)


@st.composite
def leaf_replacement(draw, values):
    name = draw(st.sampled_from(NAMES))
    path = draw(st.sampled_from(numeric_leaves(name)))
    data = copy.deepcopy(BUNDLED[name])
    put(data, path, draw(values))
    return name, path, data


BAD_NUMBERS = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 10**400, -(10**400),
                                         2**64, 1e20, -1e20]),
                        st.floats(min_value=1e20, max_value=1e308), st.floats(max_value=-1e20, min_value=-1e308),
                        st.integers(min_value=10**20, max_value=10**400))


def _prop_bad_number(case):
    name, path, data = case
    exc = outcome_of_data(data)
    assert exc is not None, f"{name}: {fmt(path)} = {get(data, path)!r} was accepted"
    assert related(exc.field, path), f"{fmt(path)} mutated, error names {exc}"


@fast(300)
@given(leaf_replacement(BAD_NUMBERS))
def test_nan_inf_and_huge_numbers_are_rejected_naming_the_field(case):
    _prop_bad_number(case)


@pytest.mark.slow
@slow(4000)
@given(leaf_replacement(BAD_NUMBERS))
def test_nan_inf_and_huge_numbers_slow(case):
    _prop_bad_number(case)


@st.composite
def kind_replacement(draw):
    name = draw(st.sampled_from(NAMES))
    path, node = draw(st.sampled_from([pn for pn in PATHS[name] if pn[0]]))
    data = copy.deepcopy(BUNDLED[name])
    put(data, path, draw(different_kind(node)))
    return name, path, data


def _prop_kind(case):
    name, path, data = case
    exc = outcome_of_data(data)
    if exc is not None:
        assert related(exc.field, path), f"{fmt(path)} mutated, error names {exc}"


@fast(300)
@given(kind_replacement())
def test_wrong_types_are_named(case):
    _prop_kind(case)


@pytest.mark.slow
@slow(4000)
@given(kind_replacement())
def test_wrong_types_slow(case):
    _prop_kind(case)


@st.composite
def unknown_key(draw):
    name = draw(st.sampled_from(NAMES))
    path = draw(st.sampled_from([p for p, v in PATHS[name] if isinstance(v, dict)]))
    data = copy.deepcopy(BUNDLED[name])
    key = "zz" + draw(st.text(max_size=12))
    get(data, path)[key] = draw(hostile)
    return path + (key,), data


@fast(200)
@given(unknown_key())
def test_unknown_fields_at_any_depth_are_named(case):
    path, data = case
    exc = outcome_of_data(data)
    assert exc is not None
    assert exc.field == fmt(path), exc
    if path[:2] != ("initial", "std"):   # a free-form mapping: its values are checked before its keys
        assert "unknown" in exc.message, exc


@st.composite
def deleted_key(draw):
    name = draw(st.sampled_from(NAMES))
    path = draw(st.sampled_from([p for p, v in PATHS[name] if p and isinstance(get(BUNDLED[name], p[:-1]), dict)]))
    data = copy.deepcopy(BUNDLED[name])
    del get(data, path[:-1])[path[-1]]
    return path, data


@fast(200)
@given(deleted_key())
def test_missing_fields_at_any_depth_are_named(case):
    path, data = case
    exc = outcome_of_data(data)
    if exc is not None:
        assert is_prefix(fmt(path[:-1]) if path[:-1] else "(top level)", exc.field), exc


# --- 2. raw bytes, text, YAML syntax, bombs, nesting ---------------------------------------------

def _check_cli(path: Path) -> None:
    res = runner.invoke(app, ["validate", str(path)])
    assert res.exit_code in (0, 2), (res.exit_code, res.output)
    assert "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1, res.output


@fast(300)
@given(st.binary(max_size=400))
def test_random_bytes(scratch, raw):
    p = write(scratch, raw)
    assert outcome_of_file(p) is not None
    _check_cli(p)


YAML_BITS = st.sampled_from(["[", "]", "{", "}", ":", ": ", "- ", ",", "&a ", "*a", "&b ", "*b", "!!int ",
                             "!!float ", "!!binary ", "!!python/object:os.system ", "!!timestamp ", "? ", "|\n",
                             ">\n", "'", '"', "#", "\n", "\n  ", "\t", "---\n", "...\n", "<<: ", "%YAML 1.1\n",
                             "name", "vehicle", "plan", "waypoints", "type", "quadrotor", "1e999", ".nan",
                             "9" * 500, "2001-13-45", "~", "\x00", "\ufeff", "é", " "])


@fast(300)
@given(st.lists(YAML_BITS, max_size=40).map("".join))
def test_yaml_syntax_soup(scratch, text):
    p = write(scratch, text)
    outcome_of_file(p)
    _check_cli(p)


@st.composite
def spliced(draw):
    """A bundled scenario's text with a random edit: insert, delete, duplicate or swap lines."""
    text = BUNDLED_TEXT[draw(st.sampled_from(NAMES))]
    lines = text.splitlines(keepends=True)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["insert", "delete", "dup", "swap", "chars"]))
        i = draw(st.integers(0, len(lines) - 1))
        if op == "insert":
            lines.insert(i, draw(st.lists(YAML_BITS, max_size=8).map("".join)) + "\n")
        elif op == "delete":
            del lines[i]
        elif op == "dup":
            lines.insert(i, lines[i])
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        else:
            line = lines[i]
            k = draw(st.integers(0, len(line)))
            lines[i] = line[:k] + draw(st.text(max_size=6)) + line[k + draw(st.integers(0, 4)):]
        if not lines:
            lines = ["\n"]
    return "".join(lines)


def _prop_spliced(text, scratch):
    p = write(scratch, text)
    outcome_of_file(p)
    _check_cli(p)


@fast(300)
@given(spliced())
def test_text_edits_of_bundled_files(scratch, text):
    _prop_spliced(text, scratch)


@pytest.mark.slow
@slow(4000)
@given(spliced())
def test_text_edits_slow(scratch, text):
    _prop_spliced(text, scratch)


def bomb(breadth: int, depth: int, where: str) -> str:
    lines = [f"l0: &l0 [{', '.join(['lol'] * breadth)}]"]
    for i in range(1, depth):
        lines.append(f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * breadth)}]")
    body = "\n".join(lines)
    if where == "top":
        return body + "\n"
    nested = "".join("  " + ln + "\n" for ln in lines)
    return BUNDLED_TEXT["paper_quadrotor.yaml"].replace("description:", "extra:\n" + nested + "description:")


@fast(60)
@given(st.integers(2, 30), st.integers(2, 14), st.sampled_from(["top", "inside"]))
def test_yaml_bombs_are_rejected_fast(scratch, breadth, depth, where):
    p = write(scratch, bomb(breadth, depth, where))
    t0 = time.perf_counter()
    exc = outcome_of_file(p)
    assert exc is not None
    assert time.perf_counter() - t0 < 3.0
    if breadth ** depth > 10 * sc.MAX_NODES:
        assert "aliases" in exc.message, exc


@fast(60)
@given(st.integers(1, 5000), st.sampled_from(["flow_list", "flow_map", "block_map", "block_list"]))
def test_deep_nesting_is_rejected(scratch, depth, style):
    if style == "flow_list":
        body = "name: " + "[" * depth + "]" * depth
    elif style == "flow_map":
        body = "name: " + "{a: " * depth + "1" + "}" * depth
    elif style == "block_map":
        body = "".join(" " * i + "a:\n" for i in range(min(depth, 400))) + " " * min(depth, 400) + "1\n"
    else:
        body = "".join(" " * (2 * i) + "-\n" for i in range(min(depth, 300)))
    p = write(scratch, body)
    t0 = time.perf_counter()
    assert outcome_of_file(p) is not None
    assert time.perf_counter() - t0 < 3.0


def test_recursive_aliases_duplicate_keys_and_bad_literals(scratch):
    base = BUNDLED_TEXT["paper_quadrotor.yaml"]
    cases = {
        "recursive": (base + "\nextra: &x [1, *x]\n", "extra[1]", "recursive"),
        "recursive_map": (base.replace("gains: {k_q: 1.0, k_a: 1.0, lambda_q: 1.0}", "gains: &g {k_q: *g}"),
                          "vehicle.gains.k_q", "recursive"),
        "duplicate": (base.replace("  mass: 1.5\n", "  mass: 1.5\n  mass: 2.5\n"), "vehicle.mass", "once"),
        "huge_int": (base.replace("mass: 1.5", "mass: " + "7" * 5000), "vehicle.mass", "digits"),
        "huge_hex": (base.replace("mass: 1.5", "mass: 0x" + "f" * 5000), "vehicle.mass", "digits"),
        "bad_date": (base.replace("mass: 1.5", "mass: 2001-13-45"), "vehicle.mass", "decode"),
        "bad_tag": (base.replace("mass: 1.5", "mass: !!float abc"), "vehicle.mass", "decode"),
        "python": (base.replace("mass: 1.5", "mass: !!python/object/apply:os.system [ls]"), "vehicle.mass", "decode"),
        "nan": (base.replace("mass: 1.5", "mass: .nan"), "vehicle.mass", "finite"),
        "inf": (base.replace("mass: 1.5", "mass: -.inf"), "vehicle.mass", "finite"),
        "string": (base.replace("mass: 1.5", "mass: '1.5'"), "vehicle.mass", "number"),
    }
    for label, (text, field, needle) in cases.items():
        exc = outcome_of_file(write(scratch, text))
        assert exc is not None, label
        assert exc.field == field, (label, str(exc))
        assert needle in exc.message, (label, str(exc))


def test_file_level_problems(scratch):
    base = BUNDLED_TEXT["paper_quadrotor.yaml"]
    big = write(scratch, base + "\n#" + "x" * (sc.MAX_FILE_BYTES + 10))
    t0 = time.perf_counter()
    exc = outcome_of_file(big)
    assert exc.field == "(file)" and "MB" in exc.message and time.perf_counter() - t0 < 2.0
    assert outcome_of_file(write(scratch, b"\xff\xfe" + base.encode("utf-16-le"))).field == "(file)"
    assert outcome_of_file(write(scratch, "")).field == "(top level)"
    assert outcome_of_file(write(scratch, "- 1\n- 2\n")).field == "(top level)"
    assert outcome_of_file(write(scratch, "name: x\x00\n")).field == "(yaml)"
    assert outcome_of_file(write(scratch, base + "---\nname: y\n")).field == "(yaml)"
    assert outcome_of_file(scratch).field == "(file)"                # a directory
    assert outcome_of_file(scratch / "no such file.yaml").field == "(file)"
    # the field path of odd keys stays on one line and bounded
    d = copy.deepcopy(BUNDLED["paper_quadrotor.yaml"])
    d["vehicle"]["bad\nkey\x1b[31m" + "k" * 10_000] = 1
    exc = outcome_of_data(d)
    assert exc.field.startswith("vehicle[") and len(exc.field) < 200


# --- 3. huge lists -------------------------------------------------------------------------------

def test_huge_lists_are_capped_with_a_clear_message(scratch):
    base = BUNDLED["city.yaml"]
    d = copy.deepcopy(base)
    d["plan"]["waypoints"] = [[0.0, 0.0]] * 10**6            # shared rows: cheap to build, 10^6 long
    t0 = time.perf_counter()
    exc = outcome_of_data(d)
    assert exc.field == "plan.waypoints" and f"{sc.MAX_ITEMS:,}" in exc.message, exc
    d["plan"]["waypoints"] = [[float(i % 300) - 150.0, 0.0] for i in range(20_000)]
    exc = outcome_of_data(d)
    assert exc.field == "plan.waypoints" and f"at most {sc.MAX_WAYPOINTS}" in exc.message, exc
    d = copy.deepcopy(base)
    d["obstacles"][2]["polygon"] = [[math.cos(a) * 10 - 150, math.sin(a) * 10 - 30]
                                    for a in np.linspace(0, 2 * math.pi, 500, endpoint=False)]
    exc = outcome_of_data(d)
    assert exc.field == "obstacles[2].polygon" and "at most" in exc.message, exc
    d = copy.deepcopy(base)
    d["description"] = "x" * 10**6
    assert outcome_of_data(d).field == "description"
    d = copy.deepcopy(base)
    d["initial"]["std"] = {f"s{i}": 1.0 for i in range(1000)}
    assert outcome_of_data(d).field == "initial.std"
    nested = []
    for _ in range(10_000):
        nested = [nested]
    d = copy.deepcopy(base)
    d["plan"]["waypoints"] = nested
    assert "nesting" in outcome_of_data(d).message
    cyclic = []
    cyclic.append(cyclic)
    d["plan"]["waypoints"] = cyclic
    assert "nesting" in outcome_of_data(d).message
    assert time.perf_counter() - t0 < 20.0
    # the obstacle cap (200,000: a real list, validated item by item, so outside the timed part)
    d = copy.deepcopy(base)
    d["obstacles"] = d["obstacles"] * (sc.MAX_OBSTACLES // len(d["obstacles"]) + 1)
    exc = outcome_of_data(d)
    assert exc.field == "obstacles" and f"at most {sc.MAX_OBSTACLES}" in exc.message, exc
    # waypoints as a file: over the size cap, or (with aliases, 10^6 of them) over the item cap
    p = write(scratch, dump(base).replace("waypoints:\n  - - -180.0\n    - 0.0\n  - - 180.0\n    - 0.0\n",
                                          "waypoints: [" + ",".join(["[1,2]"] * (sc.MAX_FILE_BYTES // 6 + 1)) + "]\n"))
    assert outcome_of_file(p).field == "(file)"
    aliased = dump(base).replace("plan:\n", "w: &w [1.0, 2.0]\nplan:\n").replace(
        "waypoints:\n  - - -180.0\n    - 0.0\n  - - 180.0\n    - 0.0\n",
        "waypoints: [" + ",".join(["*w"] * 10**6) + "]\n")
    exc = outcome_of_file(write(scratch, aliased))
    assert exc.field == "plan.waypoints" and f"at most {sc.MAX_ITEMS:,} items" in exc.message, exc


# --- 4. geometry: footprints, start/goal inside buildings, bounds --------------------------------

def _no_replan_if_3d(d):
    """paper_quadrotor climbs and descends: with buildings it is only valid without replanning."""
    if len(d["plan"]["waypoints"][0]) == 3 and d.get("obstacles"):
        d.setdefault("planner", {})["enabled"] = False
    return d


def _with_obstacle(name, obstacle):
    d = copy.deepcopy(BUNDLED[name])
    d.setdefault("planner", {})
    if len(d["plan"]["waypoints"][0]) == 3:
        d["planner"]["enabled"] = False
    d.setdefault("obstacles", []).append(obstacle)
    return d, len(d["obstacles"]) - 1


coords = st.floats(-50, 50, allow_nan=False)


@st.composite
def polygons(draw):
    k = draw(st.integers(0, 12))
    if draw(st.booleans()):   # a convex polygon in some vertex order (often not the convex order)
        cx, cy = draw(coords), draw(coords)
        r = draw(st.floats(0.01, 40))
        angles = sorted(draw(st.lists(st.floats(0, 2 * math.pi, exclude_max=True), min_size=k, max_size=k)))
        pts = [[cx + r * math.cos(a), cy + r * math.sin(a)] for a in angles]
        if draw(st.booleans()):
            pts = draw(st.permutations(pts))
        if draw(st.booleans()):
            pts = pts[::-1]
    else:
        pts = draw(st.lists(st.lists(coords, min_size=2, max_size=2), min_size=k, max_size=k))
    return pts


def _simple_and_convex(pts) -> bool:
    """The footprint rule: simple, convex, and at least 1 mm thick (2 area / perimeter, computed
    here by shapely, independently of the reader)."""
    from shapely.geometry import Polygon

    v = np.asarray(pts, float)
    if not (len(v) >= 3 and sc._self_intersection(v) is None and convexity_problem(v) is None):
        return False
    poly = Polygon(v)
    return 2.0 * poly.area / poly.length >= 1e-3


def _prop_polygon(pts):
    d, k = _with_obstacle("paper_quadrotor.yaml", {"name": "fuzz", "polygon": pts, "base": 0.0, "top": 30.0})
    exc = outcome_of_data(d)
    ok = _simple_and_convex(pts)
    if exc is None:
        assert ok, f"accepted a footprint that is not simple and convex: {pts}"
    else:
        assert exc.field == f"obstacles[{k}].polygon" or exc.field in ("plan.waypoints[0]", "plan.waypoints[3]"), exc
        if exc.field.endswith("polygon"):
            assert not ok, f"rejected a convex footprint: {exc}"


@fast(400)
@given(polygons())
def test_footprints_self_intersecting_or_non_convex(pts):
    _prop_polygon(pts)


@pytest.mark.slow
@slow(5000)
@given(polygons())
def test_footprints_slow(pts):
    _prop_polygon(pts)


def test_known_bad_footprints():
    bowtie = [[0, 0], [10, 10], [10, 0], [0, 10]]
    star = [[10 * math.cos(4 * math.pi * i / 5) + 300, 10 * math.sin(4 * math.pi * i / 5)] for i in range(5)]
    dent = [[300, 0], [310, 0], [302, 2], [300, 10]]
    collinear = [[300, 0], [305, 0], [310, 0], [310, 10]]
    repeated = [[300, 0], [310, 0], [310, 0], [300, 10]]
    for pts, needle in ((bowtie, "self-intersecting"), (star, "self-intersecting"), (dent, "convex"),
                        (collinear, "convex"), (repeated, "equal"), ([[0, 0], [1, 1]], "at least 3")):
        d, k = _with_obstacle("paper_quadrotor.yaml", {"name": "x", "polygon": pts, "top": 5})
        exc = outcome_of_data(d)
        assert exc.field == f"obstacles[{k}].polygon" and needle in exc.message, exc


@st.composite
def building_on_endpoint(draw):
    name = draw(st.sampled_from(["paper_quadrotor.yaml", "city.yaml", "paper_three_obstacles.yaml"]))
    d = copy.deepcopy(BUNDLED[name])
    s = parse_scenario(copy.deepcopy(d), "x")
    pts = sc.waypoints_3d(s)
    which = draw(st.sampled_from([0, len(pts) - 1]))
    p = pts[which]
    size = [draw(st.floats(0.5, 30)), draw(st.floats(0.5, 30))]
    off = [draw(st.floats(-0.45, 0.45)) * size[0], draw(st.floats(-0.45, 0.45)) * size[1]]
    yaw = draw(st.floats(-math.pi, math.pi))
    c, sn = math.cos(yaw), math.sin(yaw)
    center = [float(p[0] - (c * off[0] - sn * off[1])), float(p[1] - (sn * off[0] + c * off[1]))]
    base = float(p[2]) - draw(st.floats(0, 50))
    top = float(p[2]) + draw(st.floats(0.01, 50))
    if draw(st.booleans()):
        ob = {"name": "trap", "box": {"center": center, "size": size, "yaw": yaw}, "base": base, "top": top}
    else:   # the same rectangle as a polygon, either winding
        corners = [[-size[0] / 2, -size[1] / 2], [size[0] / 2, -size[1] / 2], [size[0] / 2, size[1] / 2],
                   [-size[0] / 2, size[1] / 2]]
        poly = [[center[0] + c * x - sn * y, center[1] + sn * x + c * y] for x, y in corners]
        ob = {"name": "trap", "polygon": poly[::-1] if draw(st.booleans()) else poly, "base": base, "top": top}
    d.setdefault("obstacles", []).append(ob)
    return which, _no_replan_if_3d(d)


@fast(200)
@given(building_on_endpoint())
def test_start_or_goal_inside_a_building_is_rejected(case):
    which, d = case
    exc = outcome_of_data(d)
    assert exc is not None
    # the other endpoint may be inside too (a big building): then the start is reported first
    assert exc.field in (f"plan.waypoints[{which}]", "plan.waypoints[0]"), exc
    assert "outside every obstacle" in exc.message, exc


def test_roof_top_start_is_rejected_and_intermediate_waypoints_are_the_scans_job():
    """A start on a roof touches the building (its tube would too); 1 cm above it is outside."""
    d, _ = _with_obstacle("paper_quadrotor.yaml", {"name": "pad", "box": {"center": [0, 0], "size": [4, 4]},
                                                   "base": -5.0, "top": 0.0})
    exc = outcome_of_data(d)
    assert exc.field == "plan.waypoints[0]" and "on the roof of 'pad'" in exc.message, exc
    d["obstacles"][-1]["top"] = -0.01
    assert outcome_of_data(d) is None
    d, _ = _with_obstacle("paper_quadrotor.yaml", {"name": "mid", "box": {"center": [60, 0], "size": [4, 4]},
                                                   "top": 50.0})
    assert outcome_of_data(d) is None


@st.composite
def out_of_bounds(draw):
    d = copy.deepcopy(BUNDLED[draw(st.sampled_from(["city.yaml", "paper_three_obstacles.yaml"]))])
    (x0, x1), (y0, y1) = d["planner"]["bounds"]
    side = draw(st.sampled_from(["x0", "x1", "y0", "y1"]))
    m = draw(st.floats(1e-3, 300))
    t = draw(st.floats(0, 1))
    p = {"x0": [x0 - m, y0 + t * (y1 - y0)], "x1": [x1 + m, y0 + t * (y1 - y0)],
         "y0": [x0 + t * (x1 - x0), y0 - m], "y1": [x0 + t * (x1 - x0), y1 + m]}[side]
    wps = d["plan"]["waypoints"]
    i = draw(st.integers(0, len(wps)))
    if i == len(wps) or i == 0 or draw(st.booleans()):
        wps.insert(i, p)
    else:
        wps[i] = p
    return i, d


@fast(200)
@given(out_of_bounds())
def test_waypoints_outside_planner_bounds_are_rejected(case):
    i, d = case
    exc = outcome_of_data(d)
    assert exc is not None and exc.field == f"plan.waypoints[{i}]", exc
    assert "planner.bounds" in exc.message, exc


@st.composite
def zero_length(draw):
    name = draw(st.sampled_from(NAMES))
    d = copy.deepcopy(BUNDLED[name])
    wps = d["plan"]["waypoints"]
    if draw(st.booleans()):
        i = draw(st.integers(0, len(wps) - 1))
        wps.insert(i, copy.deepcopy(wps[i]))
        if d["plan"].get("times") is not None:
            d["plan"]["times"].insert(i, d["plan"]["times"][i])
        return i + 1, d
    wps[:] = [copy.deepcopy(wps[0])] * draw(st.integers(2, 5))
    d["plan"].pop("times", None)
    d["plan"]["speed"] = 5.0
    return 1, d


@fast(150)
@given(zero_length())
def test_zero_length_plans_and_legs_are_rejected(case):
    i, d = case
    exc = outcome_of_data(d)
    assert exc is not None and exc.field == f"plan.waypoints[{i}]" and "zero-length" in exc.message, exc


@st.composite
def planner_buffer(draw):
    name = draw(st.sampled_from(["paper_three_obstacles.yaml", "city.yaml"]))
    d = copy.deepcopy(BUNDLED[name])
    d["planner"]["initial_buffer"] = draw(st.one_of(st.floats(0, 200), st.sampled_from([0.0, 69.999, 70.0, 1e4])))
    return d


@settings(max_examples=60, **{**_COMMON, "deadline": None})  # the first example loads the planner's kernels
@given(planner_buffer())
def test_initial_buffer_that_swallows_start_or_goal_is_rejected(d):
    """Otherwise the planner raises ValueError at run time after the declared plan's stages. The
    message states the largest accepted buffer, and that buffer is accepted."""
    from sutm.stages.planner import InformedRRTStar
    from sutm.stages.replan import relevant_obstacles

    exc = outcome_of_data(d)
    if exc is not None:
        assert exc.field == "planner.initial_buffer", exc
        bound = float(exc.message.split("expected at most ")[1].split(" m")[0])
        assert 0 < bound < d["planner"]["initial_buffer"], exc
        d = copy.deepcopy(d)
        d["planner"]["initial_buffer"] = bound
        assert outcome_of_data(d) is None
    s = parse_scenario(d, "x")
    pts = sc.waypoints_3d(s)
    obstacles = sc.obstacle_set(s)
    idx = relevant_obstacles(obstacles, float(s.plan.altitude), 0.0)
    (x0, x1), (y0, y1) = s.planner.bounds
    planner = InformedRRTStar(pts[0, :2], pts[-1, :2], ((x0, y0), (x1, y1)),
                              [obstacles.prisms[i].footprint for i in idx],
                              np.full(len(idx), s.planner.initial_buffer), seed=0, step=s.planner.step)
    # the two rules agree: the replanner's clamp never lowers an accepted buffer at the altitude
    assert np.all(planner.max_buffers() >= s.planner.initial_buffer)


# --- 5. fixed-wing plans that need V_des = 0 or +-90 deg pitch -----------------------------------

FW = BUNDLED["paper_fixedwing.yaml"]


def _fw_3d(d):
    alt = d["plan"].pop("altitude")
    d["plan"]["waypoints"] = [[x, y, alt] for x, y in d["plan"]["waypoints"]]


@st.composite
def fixed_wing_singular(draw):
    d = copy.deepcopy(FW)
    kind = draw(st.sampled_from(["vertical", "windspeed", "reverse", "rest"]))
    n = len(d["plan"]["waypoints"])
    i = draw(st.integers(0, n - 2))
    if kind == "vertical":      # leg i -> i+1 straight up or down
        _fw_3d(d)
        w = d["plan"]["waypoints"]
        w[i + 1] = [w[i][0], w[i][1], w[i][2] + draw(st.sampled_from([-1, 1])) * draw(st.floats(5, 50))]
        return "vertical", i + 1, d
    if kind == "windspeed":     # the mean wind equals leg i's ground velocity: zero airspeed on it
        w, t = d["plan"]["waypoints"], d["plan"]["times"]
        v = [(w[i + 1][k] - w[i][k]) / (t[i + 1] - t[i]) for k in range(2)]
        d["plan"]["waypoints"] = [[0.0, 0.0], [v[0] * 10, v[1] * 10]]
        d["plan"]["times"] = [0.0, 10.0]
        d["wind"]["mean"] = [v[0], v[1], 0.0]
        return "windspeed", 1, d
    if kind == "reverse":       # fly back exactly the way it came at waypoint i+1: V = 0 mid-turn
        w, t = d["plan"]["waypoints"], d["plan"]["times"]
        d["plan"]["waypoints"] = w[: i + 2] + [list(w[i])]
        d["plan"]["times"] = t[: i + 2] + [2 * t[i + 1] - t[i]]
        return "reverse", i + 1, d
    field = draw(st.sampled_from(["start_at_rest", "end_at_rest"]))
    d["plan"][field] = True
    return "rest", field, d


@fast(150)
@given(fixed_wing_singular())
def test_fixed_wing_plans_needing_zero_airspeed_or_vertical_flight_are_rejected(case):
    kind, where, d = case
    exc = outcome_of_data(d)
    assert exc is not None, kind
    if kind == "rest":
        assert exc.field == f"plan.{where}" and "V_des = 0" in exc.message, exc
    elif kind == "vertical":
        # the steep leg, or the blended corner just before it
        assert exc.field in (f"plan.waypoints[{where}]", f"plan.waypoints[{where - 1}]"), exc
        assert "90 deg" in exc.message, exc
    else:
        assert exc.field == f"plan.waypoints[{where}]", exc
        assert "1 m/s" in exc.message, exc


@st.composite
def fixed_wing_random(draw):
    """Random fixed-wing plans: accepted ones must prepare (V > 0 at the start, finite trim)."""
    d = copy.deepcopy(FW)
    n = draw(st.integers(2, 8))
    pts = draw(st.lists(st.tuples(st.floats(-500, 500), st.floats(-500, 500), st.floats(20, 120)),
                        min_size=n, max_size=n))
    d["plan"].pop("altitude")
    d["plan"].pop("times")
    d["plan"]["waypoints"] = [list(p) for p in pts]
    d["plan"]["speed"] = draw(st.floats(0.5, 40))
    d["wind"]["mean"] = [draw(st.floats(-20, 20)), draw(st.floats(-20, 20)), draw(st.floats(-3, 3))]
    return d


@fast(200)
@given(fixed_wing_random())
def test_random_fixed_wing_plans(d):
    exc = outcome_of_data(d)
    if exc is not None:
        assert exc.field.startswith("plan"), exc


# --- 6. the real command line --------------------------------------------------------------------

def _hostile_files(scratch: Path) -> dict[str, Path]:
    base = BUNDLED_TEXT["city.yaml"]
    files = {
        "bomb": write(scratch, bomb(10, 9, "top")),
        "deep": write(scratch, "name: " + "[" * 3000 + "]" * 3000),
        "inside": write(scratch, base.replace("    - [180.0, 0.0]", "    - [-30.0, 21.75]")),
        "big": write(scratch, base + "#" * (sc.MAX_FILE_BYTES + 1)),
        "key": write(scratch, base.replace("  mass: 1.5\n", '  "evil\\nkey\\u001b[2J": 1\n  mass: 1.5\n')),
    }
    return files


def test_cli_validate_in_a_real_process_one_line_exit_2(scratch):
    files = _hostile_files(scratch)
    procs = {k: subprocess.Popen([sys.executable, "-m", "sutm.pipeline.cli", "validate", str(p)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(ROOT),
                                 env={**os.environ, "SUTM_DEBUG": ""})
             for k, p in files.items()}
    for k, proc in procs.items():
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, (k, proc.returncode, err)
        assert out == "", (k, out)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, (k, err)
        assert lines[0].startswith(f"sutm: error: {files[k]}: "), (k, err)


def test_cli_run_with_a_hostile_file_writes_nothing(scratch):
    p = _hostile_files(scratch)["inside"]
    out_dir = scratch / "run_out"
    proc = subprocess.run([sys.executable, "-m", "sutm.pipeline.cli", "run", str(p), "--out", str(out_dir)],
                          capture_output=True, text=True, cwd=str(ROOT), timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    assert "plan.waypoints[1]" in proc.stderr and "b23" in proc.stderr
    assert not out_dir.exists()


def test_bundled_scenarios_still_validate():
    for name, text in BUNDLED_TEXT.items():
        assert outcome_of_data(copy.deepcopy(BUNDLED[name]), name) is None


def test_a_key_with_a_final_newline_is_quoted_in_the_field_path():
    """The example hypothesis found: an unknown key 'zz\\n' was printed raw ('$' matched before its
    newline, so it passed for an identifier); it is now quoted like any odd key, so the one-line
    error stays one line and names the key exactly."""
    assert fmt(("zz\n",)) == "['zz\\n']" and fmt(("plan", "zz\n")) == "plan['zz\\n']"
    data = copy.deepcopy(BUNDLED[NAMES[0]])
    data["zz\n"] = 1
    exc = outcome_of_data(data)
    assert exc is not None and exc.field == "['zz\\n']" and "\n" not in str(exc)
