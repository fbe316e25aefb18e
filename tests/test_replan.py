"""Replanning (Algorithm 3) end to end: safe result, honest verdict, runnable repaired plan."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from sutm.pipeline.cli import app
from sutm.pipeline.run import RunOptions, plan_evaluator, prepare, replan_problem, run, trajectory_builder
from sutm.pipeline.scenario import load_scenario
from sutm.stages import replan as replan_mod
from sutm.stages.planner import ObstacleField
from tests.conftest import SCENARIOS, prepared

runner = CliRunner()


@pytest.fixture(scope="module")
def three():
    prep = prepared("paper_three_obstacles.yaml")
    check = plan_evaluator(prep).evaluate(prep.desired, prep.obstacles)
    return prep, check.tube, check.scan


def replan_run(prep, tube):
    return replan_mod.replan(replan_problem(prep), plan_evaluator(prep), trajectory_builder(prep), prep.obstacles,
                             float(tube.semi_axes.max()))


def test_declared_straight_plan_is_unsafe(three):
    _, _, scan = three
    assert not scan.safe
    assert np.all(scan.clearance < 0)  # it flies through all three buildings


def test_replan_returns_a_clear_plan_that_avoids_the_buffered_footprints(three):
    prep, tube, _ = three
    result = replan_run(prep, tube)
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
    # the final verdict is the chosen iteration's own tube, re-scanned against every obstacle
    chosen = result.iterations[result.chosen_iteration - 1].check
    assert result.final.tube is chosen.tube and result.final.nominal is chosen.nominal
    np.testing.assert_array_equal(result.final.scan.c2star, chosen.scan.c2star)  # all 3 were the planner's


def test_final_verdict_is_honest_when_the_planner_missed_an_obstacle(three, monkeypatch):
    """Hide the middle building from the 2-D planner: the final 3-D re-verification must find it."""
    prep, tube, _ = three
    real = replan_mod.relevant_obstacles

    def without_middle(obstacles, altitude, band):
        idx = real(obstacles, altitude, band)
        return idx[[obstacles.prisms[i].name != "middle" for i in idx]]

    monkeypatch.setattr(replan_mod, "relevant_obstacles", without_middle)
    result = replan_run(prep, tube)
    assert not result.safe
    assert not result.final.scan.safe
    names = list(result.final.scan.names)
    assert result.final.scan.clearance[names.index("middle")] < 0


def test_replanned_scenario_file_runs_and_is_safe(tmp_path):
    prep = prepared("paper_three_obstacles.yaml")
    summary = run(prep, RunOptions(out_dir=tmp_path, mc_runs=0))
    # the repaired plan's tube is clear; without a Monte Carlo the verdict is honestly UNVERIFIED
    assert summary["declared_plan_verdict"] == "UNSAFE" and summary["replan"]["safe"]
    assert summary["verdict"] == "UNVERIFIED" and summary["verification"]["plan"] == "replanned"
    repaired = tmp_path / "paper_three_obstacles_replanned.yaml"
    s, text = load_scenario(repaired)
    prep2 = prepare(s, text, str(repaired))
    summary2 = run(prep2, RunOptions(out_dir=tmp_path / "again", mc_runs=0))
    assert summary2["declared_plan_verdict"] == "SAFE"


def test_fail_on_unsafe_exit_code(tmp_path):
    res = runner.invoke(app, ["run", str(SCENARIOS / "paper_three_obstacles.yaml"), "--out", str(tmp_path),
                              "--no-mc", "--no-replan", "--fail-on-unsafe"])
    assert res.exit_code == 4, res.output
    assert re.search(r"declared plan +UNSAFE near [^\n]*\bmiddle\b", res.output), res.output
    res = runner.invoke(app, ["run", str(SCENARIOS / "paper_three_obstacles.yaml"), "--out", str(tmp_path),
                              "--no-mc", "--fail-on-unsafe", "-q"])
    assert res.exit_code == 0, res.output


def test_replan_imports_none_of_the_propagation_stages():
    """replan reaches nominal, LC, tube and scan only through the evaluator it is given: importing it
    (in a fresh interpreter) loads none of them, not even transitively."""
    import subprocess
    import sys

    code = ("import sys, sutm.stages.replan; "
            "print(sorted(m for m in sys.modules if m.split('.')[-1] in "
            "('nominal', 'lc', 'tube', 'scan', 'evaluate', 'mc') and m.startswith('sutm.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


def test_visibility_graph_planner_ends_safe_at_the_exact_optimum_of_its_final_buffers(tmp_path):
    """`planner.algorithm: visibility_graph` on paper_three_obstacles: SAFE, and the replanned length
    equals the visibility-graph optimum around the chosen iteration's buffers (1e-6 relative)."""
    from sutm.stages.planner import visibility_graph_shortest_path

    data = yaml.safe_load((SCENARIOS / "paper_three_obstacles.yaml").read_text())
    data["planner"]["algorithm"] = "visibility_graph"
    path = tmp_path / "vg.yaml"
    path.write_text(yaml.safe_dump(data))
    res = runner.invoke(app, ["run", str(path), "--out", str(tmp_path / "out"), "--no-mc", "-q"])
    assert res.exit_code == 0, res.output
    summary = __import__("json").loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["declared_plan_verdict"] == "UNSAFE" and summary["replan"]["safe"]
    assert summary["verdict"] == "UNVERIFIED"  # --no-mc
    rp = summary["replan"]
    assert rp["reason"].startswith("converged")
    s, _ = load_scenario(path)
    prep = prepare(s, path.read_text(), str(path))
    (x0, x1), (y0, y1) = s.planner.bounds
    chosen_buffers = rp["buffers_m"][-1]  # converged: the last iteration is the chosen one
    fps = [p.footprint for p in prep.obstacles.prisms]  # all three are at the flight altitude
    _, opt = visibility_graph_shortest_path((-200.0, 0.0), (200.0, 0.0), fps, chosen_buffers, ((x0, y0), (x1, y1)))
    assert rp["length_m"] == pytest.approx(opt, rel=1e-6)
    assert opt > 400.0 * 1.02  # it went around, well above the straight line
    # the recorded plan's waypoints are the optimum's vertices
    wp = np.asarray(rp["waypoints"])[:, :2]
    assert np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1)) == pytest.approx(opt, rel=1e-6)


def test_unknown_planner_algorithm_is_a_one_line_error(tmp_path):
    data = yaml.safe_load((SCENARIOS / "paper_three_obstacles.yaml").read_text())
    data["planner"]["algorithm"] = "a_star"
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    res = runner.invoke(app, ["validate", str(path)])
    assert res.exit_code == 2, res.output
    line = res.output.strip()
    assert "\n" not in line and "planner.algorithm" in line and "rrt_star" in line, line


def test_schema_defaults_are_the_replan_settings_defaults():
    """One place for every planner default: the schema reads ReplanSettings."""
    from sutm.pipeline.scenario import PlannerSettings
    from sutm.stages.replan import DEFAULTS, ReplanSettings

    schema = PlannerSettings()
    for name in ("algorithm", "initial_buffer", "outer_iterations", "n_max", "n_conv", "tol", "step"):
        assert getattr(schema, name) == getattr(DEFAULTS, name), name
    assert DEFAULTS == ReplanSettings() and DEFAULTS.outer_iterations == 12
    assert replan_mod.ReplanProblem(np.zeros(2), np.ones(2), 0.0, ((0, 1), (0, 1))).settings == DEFAULTS


# --- Algorithm 3 driven by a FAKE evaluator: the loop's logic without any propagation -----------

from dataclasses import dataclass as _dataclass  # noqa: E402

from sutm.stages.geometry import ObstacleSet, Prism  # noqa: E402
from sutm.stages.replan import LevelTrajectoryBuilder, ReplanProblem, ReplanSettings  # noqa: E402

FAKE_BOXES = [("west", (-110.0, -10.0), (40.0, 100.0)), ("middle", (0.0, 20.0), (40.0, 120.0)),
              ("east", (90.0, -25.0), (40.0, 110.0))]
FAKE_BUILD = LevelTrajectoryBuilder(altitude=30.0, speed=5.0, blend_time=2.0, start_at_rest=True, end_at_rest=True)


@_dataclass(frozen=True)
class FakeScan:
    names: tuple
    clearance: np.ndarray

    @property
    def safe(self) -> bool:
        return bool(np.all(self.clearance >= 0.0))


@_dataclass(frozen=True)
class FakeCheck:
    desired: object
    scan: FakeScan
    tube: object = None

    @property
    def waypoints(self):
        return self.desired.waypoints


class FakeEvaluator:
    """Synthetic clearances: d_i = (min half-space distance of the densely sampled 2-D path to
    footprint i) - radius, i.e. a tube of constant radius; `script(call, d)` may override them;
    obstacles named in `hidden_violations` are always violated (seen only by the final rescan)."""

    def __init__(self, radius=3.0, script=None, hidden_violations=()):
        self.radius, self.script, self.hidden = radius, script, set(hidden_violations)
        self.calls, self.rescans = 0, 0

    def _clearance(self, desired, obstacles):
        wp = desired.waypoints[:, :2]
        pts = np.vstack([np.linspace(a, b, max(2, int(np.linalg.norm(b - a) / 0.25)))
                         for a, b in zip(wp[:-1], wp[1:])])
        if not len(obstacles):
            return np.zeros(0)
        d = ObstacleField([p.footprint for p in obstacles.prisms]).halfspace_distance(pts).min(axis=0) - self.radius
        return np.array([-1.0 if p.name in self.hidden else di for p, di in zip(obstacles.prisms, d)])

    def evaluate(self, desired, obstacles):
        self.calls += 1
        d = self._clearance(desired, obstacles)
        if self.script is not None:
            d = self.script(self.calls, d)
        return FakeCheck(desired, FakeScan(tuple(obstacles.names), d))

    def rescan(self, check, obstacles):
        self.rescans += 1
        planner_d = dict(zip(check.scan.names, check.scan.clearance))  # keep the check's own verdicts
        d = self._clearance(check.desired, obstacles)
        d = np.array([planner_d.get(n, di) for n, di in zip(obstacles.names, d)])
        return FakeCheck(check.desired, FakeScan(tuple(obstacles.names), d))


def fake_obstacles(extra=()):
    prisms = [Prism.box(n, c, s, 0.0, 100.0) for n, c, s in FAKE_BOXES] + list(extra)
    return ObstacleSet(prisms=tuple(prisms))


def fake_replan(evaluator, algorithm="visibility_graph", obstacles=None, **settings):
    settings = {"initial_buffer": 10.0, **settings}
    cfg = ReplanSettings(algorithm=algorithm, step=60.0, **settings)
    p = ReplanProblem(start=np.array([-200.0, 0.0]), goal=np.array([200.0, 0.0]), altitude=30.0,
                      bounds=((-250.0, 250.0), (-150.0, 150.0)), settings=cfg, seed=3)
    return replan_mod.replan(p, evaluator, FAKE_BUILD, obstacles or fake_obstacles(), vertical_half_band=2.0)


def expected_next(buffers, d, cfg):
    step = cfg.buffer_margin - d
    return buffers + np.where(step < 0.0, cfg.shrink_factor * step, step)


@pytest.mark.parametrize("algorithm", ["visibility_graph", "rrt_star"])
def test_fake_evaluator_buffer_updates_and_convergence(algorithm):
    ev = FakeEvaluator(radius=3.0)
    res = fake_replan(ev, algorithm)
    cfg = ReplanSettings()
    assert res.safe and res.reason.startswith("converged"), res.reason
    assert ev.calls == len(res.iterations) and ev.rescans == 1
    for a, b in zip(res.iterations[:-1], res.iterations[1:]):
        want = np.clip(expected_next(a.buffers, a.clearance, cfg), 0.0, None)
        np.testing.assert_allclose(b.buffers, want, atol=1e-9)
    last = res.iterations[-1]
    assert np.all(last.clearance >= 0.0)
    assert np.all(np.abs(np.clip(expected_next(last.buffers, last.clearance, cfg), 0, None) - last.buffers)
                  <= cfg.buffer_tol)
    assert np.any(last.buffers > 0) and np.any(last.clearance < 1.0)  # it had to go around something
    if algorithm == "visibility_graph":
        # the exact path hugs its buffered footprints: those buffers settle at radius + margin
        hugged = last.clearance < 1.0
        assert np.all(np.abs(last.buffers[hugged] - (3.0 + cfg.buffer_margin)) <= 2 * cfg.buffer_tol + 0.05)
        from sutm.stages.planner import visibility_graph_shortest_path

        _, opt = visibility_graph_shortest_path((-200, 0), (200, 0), [p.footprint for p in fake_obstacles().prisms],
                                                last.buffers, ((-250, -150), (250, 150)))
        assert res.length == pytest.approx(opt, rel=1e-9)


def test_fake_evaluator_falls_back_to_the_shortest_clear_plan():
    """Clear for the first two candidates (clearance 5 m: the buffers shrink, the path shortens),
    violated ever after: the result is the shorter clear one, and it is SAFE after the rescan."""
    ev = FakeEvaluator(script=lambda call, d: np.full_like(d, 5.0) if call <= 2 else np.full_like(d, -0.5))
    res = fake_replan(ev, outer_iterations=5)
    assert len(res.iterations) == 5 and "shortest clear plan" in res.reason
    lengths = {it.m: it.cost for it in res.iterations if it.scan is not None and it.scan.safe}
    assert set(lengths) == {1, 2}
    assert lengths[2] < lengths[1]
    assert res.chosen_iteration == 2 and res.safe
    np.testing.assert_array_equal(res.final.waypoints, res.iterations[1].check.waypoints)
    # only the returned plan's iteration keeps its whole check (nominal, LC); every one its tube and scan
    assert [it.check is not None for it in res.iterations] == [False, True, False, False, False]
    assert all(it.scan is not None for it in res.iterations)
    assert res.length == pytest.approx(lengths[2], rel=1e-12)


def test_fake_evaluator_never_clear_is_honestly_unsafe():
    ev = FakeEvaluator(script=lambda call, d: np.full_like(d, -0.5))
    res = fake_replan(ev, outer_iterations=4)
    assert not res.safe and res.final is not None and not res.final.scan.safe
    assert res.chosen_iteration == 4 and res.reason == "outer iteration limit"
    # every iteration grew every buffer by margin - d = 0.6 m (clipped at the start/goal limit)
    for a, b in zip(res.iterations[:-1], res.iterations[1:]):
        assert np.all(b.buffers <= a.buffers + 0.6 + 1e-9) and np.all(b.buffers >= a.buffers)


def test_fake_evaluator_obstacle_outside_the_band_makes_it_unsafe():
    """An obstacle above the flight band is not given to the planner; the final rescan of ALL obstacles
    finds it violated: UNSAFE, never a false SAFE."""
    high = Prism.box("high", (0.0, -60.0), (30.0, 30.0), 80.0, 120.0)
    ev = FakeEvaluator(hidden_violations=("high",))
    res = fake_replan(ev, obstacles=fake_obstacles([high]))
    assert list(res.planner_obstacles) == [0, 1, 2]
    assert all(len(it.clearance) == 3 for it in res.iterations)
    assert not res.safe and res.reason == "tube touches an obstacle outside the planner's altitude band"
    assert res.final.scan.names[3] == "high" and res.final.scan.clearance[3] < 0


def test_fake_evaluator_no_path_is_unsafe_without_a_plan():
    wall = Prism.box("wall", (0.0, 0.0), (20.0, 1000.0), 0.0, 100.0)  # spans the bounds: no way around
    ev = FakeEvaluator()
    res = fake_replan(ev, obstacles=ObstacleSet(prisms=(wall,)))
    assert res.final is None and not res.safe and res.reason == "no path around the buffered obstacles"
    assert ev.calls == 0


def test_start_above_a_low_roof_inside_the_tube_band_is_not_a_fault(tmp_path):
    """A pad whose roof is just below the flight altitude, under the start: it meets the tube's
    vertical band, so the 2-D planner would see a footprint holding its own start (formerly exit 3,
    'start or goal lies inside buffered obstacle(s)'). It is left to the final 3-D re-check, which
    gives an honest verdict on the plan, never a fault."""
    data = yaml.safe_load((SCENARIOS / "paper_three_obstacles.yaml").read_text())
    start = data["plan"]["waypoints"][0]
    alt = float(data["plan"]["altitude"])
    data["obstacles"].append({"name": "pad", "box": {"center": [start[0], start[1]], "size": [6.0, 6.0]},
                              "base": 0.0, "top": alt - 0.5})
    path = tmp_path / "pad.yaml"
    path.write_text(yaml.safe_dump(data))
    res = CliRunner().invoke(app, ["run", str(path), "--out", str(tmp_path / "o"), "--no-mc", "-q"])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["verdict"] in ("UNSAFE", "UNVERIFIED")
    assert summary["declared_plan_verdict"] == "UNSAFE"


# ---------------------------------------------------------------- planning corridor (issue 19)

def _corridor_problem(width, bounds=((-250.0, 250.0), (-600.0, 600.0))):
    cfg = ReplanSettings(algorithm="visibility_graph", initial_buffer=10.0, step=60.0, corridor=width)
    return ReplanProblem(start=np.array([-200.0, 0.0]), goal=np.array([200.0, 0.0]), altitude=30.0,
                         bounds=bounds, settings=cfg, seed=3)


def test_corridor_bounds_and_candidates():
    far = [Prism.box(f"far{k}", (0.0, 300.0 + 40.0 * k), (20.0, 20.0), 0.0, 100.0) for k in range(5)]
    obs = fake_obstacles(far)
    p = _corridor_problem(80.0)
    cor = replan_mod.corridor_for(p, np.array([[-200.0, 0.0], [200.0, 0.0]]), obs, 80.0, margin=5.0)
    assert not cor.whole and cor.bounds == ((-250.0, 250.0), (-80.0, 80.0))  # clipped to the bounds in x
    names = {obs.prisms[i].name for i in cor.candidates}
    assert names == {n for n, _, _ in FAKE_BOXES}  # the street's buildings, none of the far ones
    # brute force: exactly the footprints whose bounding box meets the corridor grown by the margin
    for i, pr in enumerate(obs.prisms):
        lo, hi = pr.footprint.min(axis=0), pr.footprint.max(axis=0)
        meets = np.all(lo <= np.array([250.0, 85.0])) and np.all(hi >= np.array([-250.0, -85.0]))
        assert meets == (i in set(cor.candidates.tolist()))
    whole = replan_mod.corridor_for(p, np.array([[-200.0, 0.0], [200.0, 0.0]]), obs, 700.0, margin=5.0)
    assert whole.whole and whole.bounds == p.bounds and whole.candidates is None


def test_replan_grows_the_corridor_until_a_path_exists():
    """A wall across the street, 260 m long: no path in the 40 m corridor, nor in the 80 m one;
    the 160 m one goes round its end. The planner never sees the far buildings."""
    wall = Prism.box("wall", (0.0, 0.0), (20.0, 260.0), 0.0, 100.0)
    far = [Prism.box(f"far{k}", (0.0, 450.0 + 30.0 * k), (10.0, 10.0), 0.0, 100.0) for k in range(3)]
    obs = ObstacleSet(prisms=(wall, *far))
    ev = FakeEvaluator(radius=3.0)
    res = replan_mod.replan(_corridor_problem(40.0), ev, FAKE_BUILD, obs, vertical_half_band=2.0)
    assert res.info["corridors"] == [40.0, 80.0, 160.0]
    assert res.safe and res.reason.startswith("converged"), res.reason
    assert [obs.prisms[i].name for i in res.planner_obstacles] == ["wall"]
    (x0, x1), (y0, y1) = res.info["corridor_bounds"]
    path = res.iterations[-1].path
    assert np.all((path[:, 0] >= x0) & (path[:, 0] <= x1) & (path[:, 1] >= y0) & (path[:, 1] <= y1))
    assert np.abs(path[:, 1]).max() > 130.0  # round the wall's end
    assert len(res.final.scan.names) == len(obs)  # the final check saw every building


def test_replan_outer_loop_stops_when_shrinks_leave_the_path_unchanged():
    """The limit cycle of issue 19: the path does not move while the buffers shrink by a constant
    step each iteration (the clearances stay at 0.56 m, more than the margin, so the damped shrink
    never falls below buffer_tol and the old rule never settles). Two shrink-only updates that leave
    a clear tube's path unchanged end the loop."""
    obs = ObstacleSet(prisms=(Prism.box("north", (0.0, 80.0), (60.0, 40.0), 0.0, 100.0),
                              Prism.box("south", (0.0, -80.0), (60.0, 40.0), 0.0, 100.0)))
    ev = FakeEvaluator(radius=3.0, script=lambda call, d: np.full(len(d), 0.56))
    res = fake_replan(ev, "visibility_graph", obstacles=obs)
    assert res.safe and res.reason == ("converged: tube clear and the path unchanged by 2 successive buffer "
                                       "updates (shrinks only)"), res.reason
    assert len(res.iterations) == 3
    paths = [it.path for it in res.iterations]
    assert np.array_equal(paths[0], paths[1]) and np.array_equal(paths[1], paths[2])
    moved = np.abs(res.iterations[2].buffers - res.iterations[1].buffers)
    assert np.all(moved > ReplanSettings().buffer_tol)  # the old rule alone would go on to the limit


def test_a_growth_that_leaves_an_unsafe_path_unchanged_is_grown_from_the_path():
    """Issue 19's wasted iterations: the tube keeps touching a tower that the planned path passes
    farther out than the tower's buffer (its course is set by the wall's buffer), so b - d + margin
    does not reach the path and the same unsafe path came back every iteration. Once the same unsafe
    path repeats, the growing buffers are grown from the path's own distance (+ the step): the next
    path has to move, and no unsafe path is planned three times in a row."""
    from sutm.stages.replan import _polyline_distances

    obs = ObstacleSet(prisms=(Prism.box("wall", (0.0, -20.0), (20.0, 120.0), 0.0, 100.0),
                              Prism.box("tower", (0.0, 75.0), (10.0, 10.0), 0.0, 100.0)))
    # the tower is reported 0.5 m inside the tube whatever the path (a cut corner, a gust-wide tube);
    # the wall exactly at the margin, so its buffer and the path stay put while the tower's grows
    ev = FakeEvaluator(radius=3.0, script=lambda call, d: np.array([ReplanSettings().buffer_margin, -0.5]))
    res = fake_replan(ev, "visibility_graph", obstacles=obs, outer_iterations=8)
    its = res.iterations
    cfg = ReplanSettings()
    p0 = _polyline_distances(its[0].path, [obs.prisms[1].footprint])[0]
    assert p0 > its[0].buffers[1] + cfg.buffer_margin + 0.5  # the path is not tight on the tower's buffer
    repeats = 0
    for a, b, c in zip(its, its[1:], its[2:]):
        if np.array_equal(a.path, b.path):
            repeats += 1
            reach = _polyline_distances(b.path, [obs.prisms[1].footprint])[0] + cfg.buffer_margin + 0.5
            assert c.buffers[1] >= min(reach, 1e300) - 1e-9
            assert not np.array_equal(b.path, c.path)
    assert repeats >= 1
    assert not res.safe  # never clear: honestly UNSAFE at the limit


def test_a_buffer_released_by_another_route_is_not_released_again_after_a_regrowth():
    """Issue 19's limit cycle between topologically different paths (the 10 km city street): the
    south route touches tower S, S grows; the north route is now shorter and touches tower T, while
    S, which that route passes far out (d_S > b_S), shrinks back to 0; so the south route returns
    and touches S again, and so on: without the rule every path is unsafe to the outer limit, and
    the plan is honestly UNSAFE (checked when the rule was written). With the rule, a buffer
    that needs to grow again after such a release keeps its earlier growth as a floor: the loop
    settles on a clear route within a few iterations."""
    obs = ObstacleSet(prisms=(Prism.box("centre", (0.0, 0.0), (80.0, 40.0), 0.0, 100.0),
                              Prism.box("T", (0.0, 23.0), (10.0, 6.0), 0.0, 100.0),
                              Prism.box("S", (0.0, -23.5), (10.0, 7.0), 0.0, 100.0)))
    ev = FakeEvaluator(radius=3.0)
    res = fake_replan(ev, "visibility_graph", obstacles=obs, initial_buffer=0.0)
    its = res.iterations
    assert res.safe and res.reason.startswith("converged"), res.reason
    assert len(its) <= 7
    north = [bool(np.max(it.path[:, 1]) > 10.0) for it in its]
    assert north[:4] == [False, True, False, True]  # the cycle starts as described (south first)
    assert not any(it.scan.safe for it in its[:4])
    floors = res.info["buffer_floors"]
    assert sorted(j for f in floors.values() for j in f) == [1, 2]  # T and S, each floored once
    cfg = ReplanSettings()
    for it, nxt in zip(its, its[1:]):  # once floored, never below the floor
        for m, f in floors.items():
            if it.m >= m:
                assert np.all(nxt.buffers[f] >= 3.0 + cfg.buffer_margin - 1e-9)


def test_a_round_starts_from_the_last_rounds_settled_buffers():
    """`round_start_buffers`: the returned iteration's buffers on the obstacles planned around, NaN
    elsewhere (and all NaN without a plan); `replan(initial_buffers=...)` starts there (NaN: the
    default), converges by the same rule, and from the settled buffers of a smaller tube reaches
    the larger tube's plan in fewer outer iterations than from the default start."""
    small = fake_replan(FakeEvaluator(radius=3.0))
    assert small.safe and small.reason.startswith("converged")
    n = len(fake_obstacles())
    start = replan_mod.round_start_buffers(small, n)
    chosen = next(it for it in small.iterations if it.m == small.chosen_iteration)
    np.testing.assert_allclose(start[small.planner_obstacles], chosen.buffers)
    assert np.all(np.isnan(np.delete(start, small.planner_obstacles)))
    assert np.all(np.isnan(replan_mod.round_start_buffers(dataclasses.replace(small, final=None), n)))
    # a tube of twice the radius: from the settled buffers against from the default start
    cold = fake_replan(FakeEvaluator(radius=6.0))
    warm = replan_mod.replan(*_fake_args(FakeEvaluator(radius=6.0)), vertical_half_band=2.0, initial_buffers=start)
    np.testing.assert_allclose(warm.iterations[0].buffers, start[warm.planner_obstacles])  # none near start/goal
    assert cold.safe and warm.safe and warm.reason.startswith("converged")
    assert len(warm.iterations) < len(cold.iterations)
    assert warm.length == pytest.approx(cold.length, rel=0.02)
    # NaN entries take settings.initial_buffer
    part = np.full(n, np.nan)
    part[warm.planner_obstacles[0]] = 1.5
    res = replan_mod.replan(*_fake_args(FakeEvaluator(radius=6.0)), vertical_half_band=2.0, initial_buffers=part)
    b0 = res.iterations[0].buffers
    assert b0[0] == pytest.approx(1.5) and np.all(b0[1:] <= 10.0 + 1e-12) and np.any(b0[1:] == 10.0)


def _fake_args(evaluator, **settings):
    settings = {"initial_buffer": 10.0, **settings}
    cfg = ReplanSettings(algorithm="visibility_graph", step=60.0, **settings)
    p = ReplanProblem(start=np.array([-200.0, 0.0]), goal=np.array([200.0, 0.0]), altitude=30.0,
                      bounds=((-250.0, 250.0), (-150.0, 150.0)), settings=cfg, seed=3)
    return p, evaluator, FAKE_BUILD, fake_obstacles()


@pytest.mark.parametrize("name", ["city.yaml", "city_fw_14.yaml"])
def test_the_replanned_file_flies_the_verified_trajectory(tmp_path, name):
    """<name>_replanned.yaml says plan.corners: planner, so reading it back builds the very desired
    trajectory the replanner flew and the verification checked (fixed-wing fillet arcs, quadrotor
    windows widened to max_acceleration), not a blended one (5.8 cm apart on city_fw_14's corners)."""
    res = runner.invoke(app, ["run", str(SCENARIOS / name), "--out", str(tmp_path), "--mc-runs", "0", "-q",
                              "--no-figures"])
    assert res.exit_code == 0, res.output
    stem = name[:-5]
    path = tmp_path / f"{stem}_replanned.yaml"
    s, text = load_scenario(path)
    assert s.plan.corners == "planner"
    again = prepare(s, text, str(path))
    s0, t0 = load_scenario(SCENARIOS / name)
    verified = trajectory_builder(prepare(s0, t0, name))(np.asarray(s.plan.waypoints, float))
    tt = np.linspace(verified.t_start, verified.t_end, 4000)
    assert np.abs(verified.sample(tt) - again.desired.sample(tt)).max() < 1e-9
    summary = json.loads((tmp_path / "summary.json").read_text())
    np.testing.assert_allclose(np.asarray(summary["replan"]["waypoints"])[:, :2], s.plan.waypoints, atol=1e-4)


def test_planner_corners_need_a_level_plan_at_one_speed():
    d = yaml.safe_load((SCENARIOS / "paper_quadrotor.yaml").read_text())  # 3-D waypoints, times
    d["plan"]["corners"] = "planner"
    from sutm.pipeline.scenario import ScenarioError, parse_scenario

    with pytest.raises(ScenarioError) as exc:
        parse_scenario(d, "x.yaml")
    assert exc.value.field == "plan.corners"
