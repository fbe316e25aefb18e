"""Replanning (Algorithm 3) end to end: safe result, honest verdict, runnable repaired plan."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from sutm.pipeline.cli import app
from sutm.pipeline.run import RunOptions, prepare, replan_problem, run, tube_and_scan
from sutm.pipeline.scenario import load_scenario
from sutm.stages import replan as replan_mod
from sutm.stages.lc import propagate_covariance
from sutm.stages.nominal import simulate_nominal
from sutm.stages.planner import ObstacleField
from tests.conftest import SCENARIOS, prepared

runner = CliRunner()


@pytest.fixture(scope="module")
def three():
    prep = prepared("paper_three_obstacles.yaml")
    nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
    tube, scan = tube_and_scan(prep, nominal, lc)
    return prep, tube, scan


def test_declared_straight_plan_is_unsafe(three):
    _, _, scan = three
    assert not scan.safe
    assert np.all(scan.clearance < 0)  # it flies through all three buildings


def test_replan_returns_a_clear_plan_that_avoids_the_buffered_footprints(three):
    prep, tube, _ = three
    problem = replan_problem(prep, tube)
    result = replan_mod.replan(problem, float(tube.semi_axes.max()))
    assert result.safe and result.final.scan.safe
    assert np.all(result.final.scan.clearance > 0)
    # it went around: longer than the straight line, and the planner's last buffers hold
    assert result.length > 400.0
    it = result.iterations[-1]
    field = ObstacleField([np.asarray(f) for f in it.buffered_footprints])
    path = result.final.waypoints[:, :2]
    assert not np.any(field.segments_collide(path[:-1], path[1:]))
    # buffers were resized from the initial 10 m by the covariance tube
    assert not np.allclose(result.iterations[-1].buffers, 10.0)


def test_final_verdict_is_honest_when_the_planner_missed_an_obstacle(three, monkeypatch):
    """Hide the middle building from the 2-D planner: the final 3-D re-verification must find it."""
    prep, tube, _ = three
    real = replan_mod.relevant_obstacles

    def without_middle(obstacles, altitude, band):
        idx = real(obstacles, altitude, band)
        return idx[[obstacles.prisms[i].name != "middle" for i in idx]]

    monkeypatch.setattr(replan_mod, "relevant_obstacles", without_middle)
    result = replan_mod.replan(replan_problem(prep, tube), float(tube.semi_axes.max()))
    assert not result.safe
    assert not result.final.scan.safe
    names = list(result.final.scan.names)
    assert result.final.scan.clearance[names.index("middle")] < 0


def test_replanned_scenario_file_runs_and_is_safe(tmp_path):
    prep = prepared("paper_three_obstacles.yaml")
    summary = run(prep, RunOptions(out_dir=tmp_path, mc_runs=0))
    assert summary["declared_plan_verdict"] == "UNSAFE" and summary["verdict"] == "SAFE"
    repaired = tmp_path / "paper_three_obstacles_replanned.yaml"
    s, text = load_scenario(repaired)
    prep2 = prepare(s, text, str(repaired))
    summary2 = run(prep2, RunOptions(out_dir=tmp_path / "again", mc_runs=0))
    assert summary2["declared_plan_verdict"] == "SAFE"


def test_fail_on_unsafe_exit_code(tmp_path):
    res = runner.invoke(app, ["run", str(SCENARIOS / "paper_three_obstacles.yaml"), "--out", str(tmp_path),
                              "--no-mc", "--no-replan", "--fail-on-unsafe"])
    assert res.exit_code == 4, res.output
    assert "UNSAFE near middle" in res.output
    res = runner.invoke(app, ["run", str(SCENARIOS / "paper_three_obstacles.yaml"), "--out", str(tmp_path),
                              "--no-mc", "--fail-on-unsafe", "-q"])
    assert res.exit_code == 0, res.output
