"""Regression on stored MCAP outputs: every bundled scenario, re-run at the CI settings, must match
its reference in tests/reference/ (decoded, per-topic tolerances of sutm.pipeline.diff); a real
model change must fail naming topic and field, a round-off-sized one must pass. Also the diff tool
itself on small hand-made files (paths, kinds of difference, ignored keys, orientations, exit codes).

Regenerate the references deliberately: python scripts/regenerate_references.py
"""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import numpy as np
import pytest

from sutm.pipeline import diff as sdiff
from sutm.pipeline import diff_values as sdv
from sutm.pipeline.diff import diff_command, diff_runs, read_run
from sutm.pipeline.mcap_io import RunWriter

ROOT = Path(__file__).resolve().parents[1]


from tests.conftest import load_refgen  # noqa: E402

refgen = load_refgen()
REGEN = "python scripts/regenerate_references.py"


# ---------------------------------------------------------------------------------------------
# Stored references
# ---------------------------------------------------------------------------------------------

def test_every_bundled_scenario_has_a_reference_and_vice_versa():
    names = refgen.scenario_names()
    assert {"paper_quadrotor", "paper_fixedwing", "paper_three_obstacles", "city"} <= set(names)
    missing = [n for n in names if not refgen.reference_path(n).is_file()]
    assert not missing, f"no stored reference for {missing}: run `{REGEN} {' '.join(missing)}`"
    stale = sorted(p.stem for p in refgen.REFERENCE_DIR.glob("*.mcap") if p.stem not in names)
    assert not stale, f"references without a scenario: {stale} (delete them)"
    for n in names:
        assert refgen.reference_path(n).stat().st_size < 4_000_000


@pytest.mark.parametrize("name", refgen.scenario_names())
def test_run_matches_stored_reference(name, tmp_path):
    ref = refgen.reference_path(name)
    if not ref.is_file():
        pytest.fail(f"no stored reference {ref}: run `{REGEN} {name}`")
    fresh = refgen.ci_run(name, tmp_path, figures=False)
    result = diff_runs(fresh, ref, max_report=3)
    assert result.equal, (f"scenario {name} no longer reproduces tests/reference/{name}.mcap.\n{result.report()}\n"
                          f"If the change is intended: `{REGEN} {name}` and say why in the commit.")


def _scale_drag(factor: float):
    """mutate(ScenarioFile): the vehicle's drag (quadrotor C_D, fixed-wing C_D0) times factor; the
    recorded YAML text stays the original, so only computed numbers can reveal the change."""
    def mutate(s):
        v = s.vehicle
        key = "drag_coefficient" if v.type == "quadrotor" else "cd0"
        return s.model_copy(update={"vehicle": v.model_copy(update={key: getattr(v, key) * factor})})
    return mutate


@pytest.mark.parametrize("name", ["paper_quadrotor", "paper_fixedwing"])
def test_one_percent_drag_change_fails_naming_topic_and_field(name, tmp_path, capsys):
    ref = refgen.reference_path(name)
    changed = refgen.ci_run(name, tmp_path / "changed", mutate=_scale_drag(1.01), figures=False)
    assert diff_command(changed, ref, None, None, 1) == 1
    report = capsys.readouterr().out
    result = diff_runs(changed, ref)
    diff = result.different
    # the data topics that depend on the drag, with their fields in the report
    for topic in ("/sutm/nominal", "/sutm/lc", "/sutm/tube", "/sutm/mc/stats", "/scene/tube", "/tf"):
        assert topic in diff, report
        assert re.search(rf"^  (first|largest): +{re.escape(topic)}\[\d+\]\.\w+", report, re.M), report
    # format 3: /sutm/lc[block].P_upper[sample in the block][upper-triangle index]
    assert re.search(r"^  first: +/sutm/lc\[\d+\]\.P_upper\[\d+\]\[\d+\]: \S+ vs \S+ \(abs \S+, rel \S+\)$", report,
                     re.M), report
    assert re.search(r"^  first: +/sutm/nominal\[\d+\]\.state\[\d+\]\[\d+\]: ", report, re.M), report
    assert f"/sutm/lc: " in report and "first:" in report and "largest:" in report
    # the inputs as recorded did not change: only computed numbers differ
    assert "/sutm/scenario" not in diff and "attachment:scenario.yaml" not in diff
    # the change is ~1e-3..1e-2 relative: orders of magnitude above the tolerance
    assert diff["/sutm/lc"].largest.rel > 1e-4
    # restoring the parameter passes again
    restored = refgen.ci_run(name, tmp_path / "restored", mutate=_scale_drag(1.0), figures=False)
    assert diff_command(restored, ref, None, None, 1) == 0, capsys.readouterr().out


@pytest.mark.parametrize("name", ["paper_quadrotor", pytest.param("paper_three_obstacles", marks=pytest.mark.slow),
                                  pytest.param("city", marks=pytest.mark.slow)])
def test_round_off_sized_change_passes(name, tmp_path):
    """A 1e-12 relative change of the drag stands in for another machine's last-bit differences:
    it must stay inside the tolerances, through the MC, the tube orientations (eigenvector signs)
    and the replanner. (Measured: 1e-10 passes, 1e-9 is reported.)"""
    fresh = refgen.ci_run(name, tmp_path, mutate=_scale_drag(1 + 1e-12), figures=False)
    result = diff_runs(fresh, refgen.reference_path(name))
    assert result.equal, result.report()


# ---------------------------------------------------------------------------------------------
# The diff tool on hand-made files
# ---------------------------------------------------------------------------------------------

def _write(path: Path, messages: list[tuple[str, float, dict]], metadata: dict | None = None) -> Path:
    with RunWriter(path) as w:
        for topic, t, msg in messages:
            w.write(topic, t, msg)
        if metadata:
            w.metadata("scenario", metadata)
    return path


BASE = [
    ("/sutm/lc", 0.0, {"t": 0.0, "P": [1.0, 2.0, 0.0, 4.0], "position_sigma": [1.0, 1.0, 1.0]}),
    ("/sutm/lc", 0.1, {"t": 0.1, "P": [1.1, 2.2, 1e-13, 4.4], "position_sigma": [1.0, 1.0, 1.0]}),
    ("/sutm/scan", 0.1, {"c2": 16.2, "safe": True, "obstacles": [{"name": "b1", "first_violation_t": None}]}),
    ("/sutm/summary", 0.1, {"seed": 1, "stage_seconds": {"lc": 0.5}, "mcap": "/tmp/a/x.mcap", "figure": "/tmp/a/f.png",
                            "replan": {"seconds": 1.5, "length_m": 100.0}, "report_lines": [["replan", "1.5 s"]]}),
]


def _variant(changes: dict):
    msgs = json.loads(json.dumps(BASE))
    out = []
    for i, (topic, t, m) in enumerate(msgs):
        if i in changes:
            m = changes[i](m)
        out.append((topic, t, m))
    return out


def _set(path, value):
    def change(m):
        node = m
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
        return m
    return change


def test_identical_and_within_tolerance(tmp_path):
    a = _write(tmp_path / "a.mcap", BASE, {"name": "x", "seed": 1, "source": "here.yaml"})
    b = _write(tmp_path / "b.mcap", _variant({
        1: _set(["P", 0], 1.1 * (1 + 5e-10)),  # inside rtol 1e-9
        3: lambda m: dict(m, stage_seconds={"lc": 9.0}, mcap="/elsewhere/x.mcap", figure="/elsewhere/f.png",
                          replan={"seconds": 7.0, "length_m": 100.0}, report_lines=[["replan", "7.0 s"]]),
    }), {"name": "x", "seed": 1, "source": "/other/place.yaml"})
    r = diff_runs(a, b)
    assert r.equal, r.report()
    assert "EQUAL" in r.report()


def test_kinds_of_difference_and_paths(tmp_path):
    a = _write(tmp_path / "a.mcap", BASE)
    b = _write(tmp_path / "b.mcap", _variant({
        1: lambda m: dict(m, P=[1.1, 2.2 * (1 + 1e-6), 1e-13, 4.4], position_sigma=[1.0, 1.0]),
        2: lambda m: dict(m, safe=False, obstacles=[{"name": "b2", "first_violation_t": 3.0}]),
        3: lambda m: dict(m, replan={"seconds": 1.5, "length_m": 101.0}),
    }))
    r = diff_runs(a, b, max_report=5)
    assert not r.equal
    d = r.different
    lc = d["/sutm/lc"]
    paths = {x.path: x for x in lc.shown}
    assert "/sutm/lc[1].P[1]" in paths and paths["/sutm/lc[1].P[1]"].kind == "value"
    assert abs(paths["/sutm/lc[1].P[1]"].rel - 1e-6) < 1e-9
    assert paths["/sutm/lc[1].position_sigma"].kind == "length"
    scan = {x.path: x.kind for x in d["/sutm/scan"].shown}
    assert scan == {"/sutm/scan[0].safe": "bool", "/sutm/scan[0].obstacles[0].name": "string",
                    "/sutm/scan[0].obstacles[0].first_violation_t": "type"}  # null vs number
    assert [x.path for x in d["/sutm/summary"].shown] == ["/sutm/summary[0].replan.length_m"]
    c = _write(tmp_path / "c.mcap", _variant({3: lambda m: dict(m, mcap="/elsewhere/x.mcap", figure="/elsewhere/g.png")}))
    assert [x.path for x in diff_runs(c, a).different["/sutm/summary"].shown] == ["/sutm/summary[0].figure"]
    text = r.report()
    assert "/sutm/lc[1].P[1]: 2.2 vs 2.2000022 (abs 2.2e-06, rel 1e-06)" in text
    assert "null vs 3.0 (type)" in text and "true vs false (bool)" in text


def test_topic_sets_counts_log_times_and_keys(tmp_path):
    a = _write(tmp_path / "a.mcap", BASE + [("/sutm/extra", 0.0, {"k": 1})])
    msgs = _variant({0: lambda m: dict(m, new_key=1)})
    msgs[1] = (msgs[1][0], 0.1 + 1e-6, msgs[1][2])  # log time moved by 1 us
    msgs.append(("/sutm/lc", 0.2, BASE[1][2]))
    b = _write(tmp_path / "b.mcap", msgs)
    r = diff_runs(a, b, max_report=5)
    assert r.only_a == ["/sutm/extra"] and not r.only_b
    kinds = {x.path: x.kind for x in r.different["/sutm/lc"].shown}
    assert kinds["/sutm/lc"] == "count"
    assert kinds["/sutm/lc[0].new_key"] == "keys"
    assert kinds["/sutm/lc[1] log_time"] == "log_time"
    assert "only in a: /sutm/extra" in r.report()


def test_overrides_and_atol_near_zero(tmp_path):
    a = _write(tmp_path / "a.mcap", BASE)
    b = _write(tmp_path / "b.mcap", _variant({1: _set(["P", 2], 3e-13), 0: _set(["P", 0], 1.001)}))
    r = diff_runs(a, b)
    assert set(r.different) == {"/sutm/lc"}
    assert {x.path for x in r.different["/sutm/lc"].shown + [r.different["/sutm/lc"].largest]} == \
        {"/sutm/lc[0].P[0]"}  # 1e-13 vs 3e-13 is inside /sutm/lc's atol 1e-12
    assert diff_runs(a, b, rtol=1e-2).equal
    assert not diff_runs(a, b, rtol=1e-2, atol=0.0).equal  # 1e-13 vs 3e-13 counts without atol


def _tube(q, semi):
    return {"t": 0.0, "center": [0.0, 0.0, 0.0], "semi_axes": semi, "quat_wxyz": q, "cov": [0.0] * 9}


def _sphere_scene(q, semi):
    w, x, y, z = q
    sphere = {"pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": x, "y": y, "z": z, "w": w}},
              "size": {"x": 2 * semi[0], "y": 2 * semi[1], "z": 2 * semi[2]},
              "color": {"r": 1.0, "g": 0.0, "b": 0.0, "a": 1.0}}
    return {"deletions": [], "entities": [{"id": "tube", "spheres": [sphere]}]}


def test_orientations_compare_as_rotations(tmp_path):
    s = 0.5 ** 0.5
    q = [0.0, s, 0.0, s]  # w = 0: the sign is arbitrary
    qz = [np.cos(0.3), 0.0, 0.0, np.sin(0.3)]  # rotation about z by 0.6 rad
    a = _write(tmp_path / "a.mcap", [
        ("/sutm/tube", 0.0, _tube(q, [1.0, 2.0, 3.0])), ("/sutm/tube", 0.1, _tube([1.0, 0.0, 0.0, 0.0], [2.0, 2.0, 3.0])),
        ("/scene/tube", 0.0, _sphere_scene([1.0, 0.0, 0.0, 0.0], [2.0, 2.0, 3.0]))])
    b = _write(tmp_path / "b.mcap", [
        ("/sutm/tube", 0.0, _tube([-v for v in q], [1.0, 2.0, 3.0])),  # -q: the same rotation
        ("/sutm/tube", 0.1, _tube(qz, [2.0, 2.0, 3.0])),  # equal x/y semi-axes: the same ellipsoid
        ("/scene/tube", 0.0, _sphere_scene(qz, [2.0, 2.0, 3.0]))])
    r = diff_runs(a, b)
    assert r.equal, r.report()
    c = _write(tmp_path / "c.mcap", [
        ("/sutm/tube", 0.0, _tube([-v for v in q], [1.0, 2.0, 3.0])),
        ("/sutm/tube", 0.1, _tube(qz, [2.0, 2.1, 3.0])),  # distinct semi-axes: a different ellipsoid
        ("/scene/tube", 0.0, _sphere_scene(qz, [2.0, 2.1, 3.0]))])
    r = diff_runs(a, c, max_report=5)
    paths = {x.path for d in r.different.values() for x in d.shown}
    assert "/sutm/tube[1].quat_wxyz[0]" in paths and "/sutm/tube[1].semi_axes[1]" in paths
    assert not any(p.startswith("/sutm/tube[0]") for p in paths)
    assert "/scene/tube[0].entities[0].spheres[0].pose.orientation.w" in paths


def test_exit_codes_and_one_line_errors(tmp_path, capsys):
    a = _write(tmp_path / "a.mcap", BASE)
    assert diff_command(a, a, None, None, 1) == 0
    assert "EQUAL" in capsys.readouterr().out
    b = _write(tmp_path / "b.mcap", _variant({0: _set(["t"], 5.0)}))
    assert diff_command(a, b, None, None, 1) == 1
    assert "/sutm/lc[0].t: 0 vs 5" in capsys.readouterr().out

    text = tmp_path / "notes.txt"
    text.write_text("hello\n")
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(a.read_bytes()[:300])
    from mcap.writer import Writer
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="other")
        sid = w.register_schema(name="x", encoding="ros2msg", data=b"int32 a")
        cid = w.register_channel(topic="/x", message_encoding="cdr", schema_id=sid)
        w.add_message(channel_id=cid, log_time=0, publish_time=0, data=b"\0\0\0\0")
        w.finish()
    rng = np.random.default_rng(0)
    big = _write(tmp_path / "big.mcap", [("/sutm/lc", 0.1 * k, {"P": rng.standard_normal(20)}) for k in range(300)])
    corrupt = tmp_path / "corrupt.mcap"
    data = bytearray(big.read_bytes())
    data[len(data) // 2:len(data) // 2 + 8] = b"\xff" * 8  # inside the zstd chunk
    corrupt.write_bytes(bytes(data))
    for bad in (tmp_path / "missing.mcap", text, truncated, foreign, tmp_path, corrupt):
        for args in ((bad, a), (a, bad)):
            assert diff_command(*args, None, None, 1) == 2, (bad, capsys.readouterr())
            cap = capsys.readouterr()
            assert cap.out == ""
            lines = cap.err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("sutm: error: ") and "Traceback" not in cap.err, cap.err
    with pytest.raises(sdiff.DiffError, match="not a sutm run"):
        read_run(foreign)
    with pytest.raises(sdiff.DiffError, match="not an MCAP file"):
        read_run(text)


def test_tolerance_table():
    assert sdiff.tolerance_for("/sutm/lc").atol == 1e-12
    assert sdiff.tolerance_for("/sutm/mc/stats").rtol == 1e-9
    assert "seconds" in sdiff.tolerance_for("/sutm/replan/iteration").ignore
    assert {"stage_seconds", "report_lines"} <= sdiff.tolerance_for("/sutm/summary").ignore
    assert sdiff.tolerance_for("/sutm/summary").run_dir_paths
    assert sdiff.tolerance_for("/sutm/scenario").ignore == {"source"}
    assert sdiff.tolerance_for("/sutm/tube_final") == sdiff.tolerance_for("/sutm/tube")
    assert sdiff.tolerance_for("/something/new") == sdiff.TIGHT
    assert sdiff.tolerance_for("/sutm/lc", rtol=0.1, atol=0.2) == sdiff.Tolerance(0.1, 0.2, frozenset())


def test_metadata_numbers_compared_as_numbers():
    """Foxglove KeyValuePair values holding numbers as text follow the numeric tolerance."""
    sink_tol = sdiff.Tolerance(1e-9, 1e-9)
    td = sdiff.TopicDiff("/scene/x", 1, 1, sink_tol)
    sink = sdv._Sink(td, 5)
    kv = lambda v: {"key": "clearance_m", "value": v}  # noqa: E731
    sdv._compare(kv("3.070028383415173"), kv("3.070028383416169"), sink_tol, "m", [], sink)
    assert td.n_differences == 0
    sdv._compare(kv("3.07"), kv("3.08"), sink_tol, "m", [], sink)
    sdv._compare(kv("violated"), kv("clear"), sink_tol, "m", [], sink)
    assert td.n_differences == 2
