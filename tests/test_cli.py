"""The command line's input handling (issue 14 points 5-7): overrides obey the file's rules, option
errors are one line, --out is checked, the work budget, signals from the first instruction, names."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from sutm.pipeline import budget
from sutm.pipeline.cli import main
from sutm.pipeline.scenario import ScenarioError, load_scenario
from tests.conftest import SCENARIOS

CITY = SCENARIOS / "city.yaml"
ENTRY = [sys.executable, "-m", "sutm.pipeline.entry"]


def _one_line_error(capsys, argv, code=2, needle=""):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == code, err
    assert err.count("\n") == 1 and err.startswith("sutm: error: ") and needle in err, err
    return err


@pytest.mark.parametrize("option, value, needle", [
    ("--seed", "18446744073709551616", "--seed (seed): expected less than 9223372036854775808"),
    ("--seed", "9223372036854775808", "--seed (seed): expected less than"),
    ("--seed", "-1", "--seed (seed): expected greater than or equal to 0"),
    ("--seed", "1.5", "--seed: expected an integer"),
    ("--mc-runs", "1", "--mc-runs (monte_carlo.runs): expected 0 (no Monte Carlo) or at least 2 runs (got 1)"),
    ("--mc-runs", "-1", "--mc-runs (monte_carlo.runs): expected greater than or equal to 0"),
    ("--mc-runs", "1180591620717411303424", "--mc-runs (monte_carlo.runs): expected less than or equal to"),
    ("--mc-runs", "ten", "--mc-runs: expected an integer"),
])
def test_overrides_are_validated_by_the_files_rules_before_anything_runs(capsys, tmp_path, option, value, needle):
    out = tmp_path / "out"
    _one_line_error(capsys, ["run", str(CITY), "--out", str(out), option, value], needle=needle)
    assert not out.exists()  # rejected before any stage ran or any file was written


def test_the_same_value_in_the_file_gives_the_same_rule(tmp_path):
    data = yaml.safe_load(CITY.read_text())
    data["monte_carlo"]["runs"] = 1
    p = tmp_path / "one.yaml"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(ScenarioError, match="monte_carlo.runs: expected 0 .* at least 2 runs"):
        load_scenario(p)
    s, _ = load_scenario(CITY, {"seed": 5, "monte_carlo.runs": 3})
    assert s.seed == 5 and s.monte_carlo.runs == 3


@pytest.mark.parametrize("argv, needle", [
    (["run", str(CITY), "--port", "x"], "--port"),
    (["run", str(CITY), "--port", "70000"], "--port"),
    (["run", str(CITY), "--bogus"], "--bogus"),
    (["view", "x.mcap", "--port", "-3"], "--port"),
    (["diff", "a.mcap"], "Missing argument"),
])
def test_bad_option_values_are_one_line_not_a_box(capsys, argv, needle):
    _one_line_error(capsys, argv, needle=needle)


def test_out_at_a_file_a_device_or_below_a_file_is_exit_2(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    for out, needle in ((f, "got a regular file"), (Path("/dev/null"), "device"), (f / "sub", "a parent is a file")):
        _one_line_error(capsys, ["run", str(CITY), "--out", str(out), "--no-mc", "-q"], needle=f"--out: expected a directory")
    assert f.read_text() == "x"


def test_out_holding_foreign_files_is_refused_and_left_alone(capsys, tmp_path):
    (tmp_path / "thesis.tex").write_text("mine")
    _one_line_error(capsys, ["run", str(CITY), "--out", str(tmp_path), "--no-mc", "-q"], needle="thesis.tex")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["thesis.tex"]


def test_out_at_the_current_directory_is_refused(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for out in (".", str(tmp_path.parent)):
        _one_line_error(capsys, ["run", str(CITY), "--out", out, "--no-mc", "-q"], needle="other than the current one")


def _variant(tmp_path, name="v", **changes) -> Path:
    data = yaml.safe_load(CITY.read_text())
    for dotted, value in changes.items():
        node = data
        *parents, leaf = dotted.split("__")
        for k in parents:
            node = node.setdefault(k, {})
        node[leaf] = value
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(data, allow_unicode=True))
    return p


def test_unbounded_work_is_rejected_at_validation_naming_the_field(capsys, tmp_path):
    # a 2-hour flight at dt = 0.00036 s (2e7 steps): the case
    p = _variant(tmp_path, plan__speed=0.05, time__dt=0.00036, time__lc_dt=0.0036, scan__check_interval=0.036)
    t0 = time.perf_counter()
    for cmd in ("validate", "run"):
        _one_line_error(capsys, [cmd, str(p), "--out", str(tmp_path / "o")] if cmd == "run" else [cmd, str(p)],
                        needle="time.dt: expected at most 2,000,000 steps")
    assert time.perf_counter() - t0 < 10
    assert not (tmp_path / "o").exists()


def test_budget_caps_and_the_estimate(tmp_path):
    s, _ = load_scenario(CITY)
    w = budget.check(s, "city")
    assert w.fine_steps == pytest.approx(w.duration / s.time.dt, abs=2) and w.states == 9
    assert w.mc_run_steps == s.monte_carlo.runs * w.fine_steps
    assert not w.worth_a_note()
    s2, _ = load_scenario(_variant(tmp_path, plan__speed=0.5), {"monte_carlo.runs": 10_000_000})
    with pytest.raises(ScenarioError, match="monte_carlo.runs: expected at most .* run-steps"):
        budget.check(s2, "x")
    s3, _ = load_scenario(_variant(tmp_path, "n", plan__speed=0.5), {"monte_carlo.runs": 50_000})
    w3 = budget.check(s3, "x")
    assert w3.worth_a_note() and "estimated" in w3.describe()


def test_the_scan_budget_counts_the_obstacles_near_the_plan_not_the_city(tmp_path, monkeypatch):
    """near_obstacles: a superset of the footprints within near_width of the declared plan (shapely's
    exact polygon-to-polyline distance), a small part of a grid city; the cap's message names the
    field and the width; without replanning the width is the scan's near distance alone."""
    import shapely

    from bench.citygen import write_city

    path = write_city(tmp_path / "grid.yaml", 40, 40, flight_length=1500.0, runs=100, replan=True)
    s, _ = load_scenario(path)
    width = budget.near_width(s)
    assert width == pytest.approx(400.0)
    n = budget.near_obstacles(s)
    line = shapely.LineString(np.asarray(s.plan.waypoints, float)[:, :2])
    fps = [np.asarray(o.polygon, float) if o.polygon is not None else None for o in s.obstacles]
    exact = np.array([shapely.Polygon(fp).distance(line) if fp is not None
                      else shapely.Polygon(_box_corners(o.box)).distance(line) for fp, o in zip(fps, s.obstacles)])
    assert int(np.sum(exact <= width)) <= n <= int(np.sum(exact <= width + 30.0))  # a superset, not much more
    assert n < 0.5 * len(s.obstacles)
    w = budget.check(s, "grid")
    assert w.scan_pairs == n * (int(w.duration / (s.scan.check_interval or s.time.lc_dt)) + 1)
    s_noreplan = s.model_copy(update={"planner": s.planner.model_copy(update={"enabled": False})})
    assert budget.near_width(s_noreplan) == pytest.approx(150.0) and budget.near_obstacles(s_noreplan) < n
    monkeypatch.setattr(budget, "MAX_SCAN_PAIRS", w.scan_pairs - 1)
    with pytest.raises(ScenarioError, match=r"scan.check_interval: expected at most .* near-obstacle pairs .* within 400 m"):
        budget.check(s, "grid")


def _box_corners(box):
    cx, cy = box.center
    hx, hy = 0.5 * box.size[0], 0.5 * box.size[1]
    c, sn = np.cos(box.yaw), np.sin(box.yaw)
    return [(cx + c * x - sn * y, cy + sn * x + c * y) for x, y in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]


def test_a_large_run_prints_its_estimate_before_starting(capsys, tmp_path):
    p = _variant(tmp_path, "big", plan__speed=0.5, monte_carlo__runs=50_000)
    # --out /dev/null stops the run right after the note, before any stage
    main(["run", str(p), "--out", "/dev/null"])
    err = capsys.readouterr().err
    assert "sutm: note:" in err and "estimated" in err and "MB of MCAP" in err


@pytest.mark.parametrize("bad", ["b\x85x", "b\u2028x", "b\u2029x", "b\u202ex", "b\u2066x", "b\u2069x", "b\x1bx"])
def test_names_with_control_or_bidi_characters_are_rejected_and_escaped(capsys, tmp_path, bad):
    data = yaml.safe_load(CITY.read_text())
    data["obstacles"][0]["name"] = bad
    p = tmp_path / "names.yaml"
    p.write_text(yaml.safe_dump(data))  # non-printables as YAML escapes, so they reach the schema
    assert yaml.safe_load(p.read_text())["obstacles"][0]["name"] == bad
    err = _one_line_error(capsys, ["validate", str(p)], needle="obstacles[0].name")
    assert bad[1] not in err  # printed escaped, never raw


def test_sigterm_right_after_start_exits_130_with_one_line(tmp_path):
    proc = subprocess.Popen(ENTRY + ["run", str(CITY), "--out", str(tmp_path / "o"), "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    time.sleep(0.3)  # inside the imports of numpy/scipy/numba
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.decode().strip().count("\n") == 0 and b"interrupted" in err


def test_viewer_warns_beyond_loopback_and_prints_the_real_address(capsys):
    from sutm.viewer.app import check_address, is_loopback, listen_url, serve_app

    assert is_loopback("127.0.0.1") and is_loopback("::1") and not is_loopback("0.0.0.0")
    assert listen_url("::", 8) == "http://[::]:8"
    app = serve_app(Path(__file__).parent / "reference" / "city.mcap", host="0.0.0.0", port=0, verbose=False)
    try:
        err = capsys.readouterr().err
        assert "warning: listening on 0.0.0.0" in err
        assert app.server.get_port() > 0
    finally:
        app.close()
        app.server.stop()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        from sutm.viewer.mcap_reader import ViewerError

        with pytest.raises(ViewerError, match=f"port {taken} .* is taken"):
            check_address("127.0.0.1", taken)
        assert check_address("127.0.0.1", 0)[1] not in (0, taken)
