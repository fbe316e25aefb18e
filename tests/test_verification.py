"""The verified verdict: the Monte Carlo of the plan the verdict is about, the risk budget, the
codes, MC-in-the-loop rounds; never a false SAFE."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from sutm.pipeline.cli import app
from sutm.pipeline.run import RunOptions, plan_evaluator, prepare, run
from sutm.pipeline.runfile import read_run
from sutm.pipeline.scenario import load_scenario
from sutm.stages import mc as mc_mod
from sutm.stages.risk import cp_upper
from sutm.stages.verification import verify_flight
from tests.conftest import SCENARIOS, prepared

runner = CliRunner()
BUNDLED = sorted(SCENARIOS.glob("*.yaml"))  # scenarios other helpers add are covered too


def _prep_from(data: dict, tmp_path: Path, name: str = "case"):
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    s, text = load_scenario(path)
    return prepare(s, text, str(path)), path


def _summary(out_dir: Path) -> dict:
    return json.loads((out_dir / "summary.json").read_text())


def _codes(summary: dict) -> list[str]:
    return [r["code"] for r in summary["verdict_reasons"]]


def _assert_safe_is_backed(summary: dict, min_runs: int = 2) -> None:
    """The verdict rule, checked from the summary's own numbers with an independent bound."""
    if summary["verdict"] != "SAFE":
        return
    v = summary["verification"]
    n, k = v["runs"], v["collision_count"]
    assert n >= min_runs and v["diverged_runs"] == 0
    assert "tube_clear" in _codes(summary)
    assert v["upper95"] == pytest.approx(cp_upper(k, n), rel=1e-12) and v["upper95"] <= v["budget"]
    assert k / n <= v["budget"]
    final_scan = summary["scan_replanned"] if v["plan"] == "replanned" else summary["scan"]
    assert final_scan["safe"]


# ---------------------------------------------------------------------------------------------
# fast
# ---------------------------------------------------------------------------------------------


def test_no_mc_is_unverified_with_mc_not_run(tmp_path):
    res = runner.invoke(app, ["run", str(SCENARIOS / "paper_quadrotor.yaml"), "--out", str(tmp_path), "--no-mc",
                              "-q", "--fail-on-unsafe"])
    assert res.exit_code == 0, res.output
    s = _summary(tmp_path)
    assert s["verdict"] == "UNVERIFIED" and s["declared_plan_verdict"] == "SAFE"
    assert _codes(s)[:2] == ["tube_clear", "mc_not_run"]
    v = s["verification"]
    assert v["plan"] == "declared" and v["runs"] == 0 and v["upper95"] is None
    assert v["budget"] == pytest.approx(1e-3) and v["runs_needed"] == 2995
    # UNVERIFIED fails only when asked
    res = runner.invoke(app, ["run", str(SCENARIOS / "paper_quadrotor.yaml"), "--out", str(tmp_path), "--no-mc",
                              "-q", "--fail-on-unverified"])
    assert res.exit_code == 5, res.output
    # the MCAP carries the verdict on /sutm/verification (round 0 and the final message)
    contents = read_run(tmp_path / "paper_quadrotor.mcap")
    msgs = [json.loads(b) for _, b in contents.topics["/sutm/verification"]]
    assert msgs[0]["round"] == 0 and msgs[-1]["final"] and msgs[-1]["verdict"] == "UNVERIFIED"


def test_declared_mc_is_reused_and_too_few_runs_is_unverified(tmp_path):
    prep = prepared("paper_quadrotor.yaml")
    s = run(prep, RunOptions(out_dir=tmp_path, mc_runs=600, figures=False))
    v = s["verification"]
    assert v["plan"] == "declared" and v["mc_reused"] and v["runs"] == 600 and v["seed"] == prep.seed
    assert s["monte_carlo"]["runs"] == 600 and s["monte_carlo"]["any_collision_count"] == v["any_count"]
    assert s["verdict"] == "UNVERIFIED" and "mc_too_few_runs" in _codes(s)
    assert v["runs_needed"] == 2995 and v["upper95"] == pytest.approx(cp_upper(0, 600))
    assert set(v["variance_ratio"]) == {"x", "y", "z"}
    assert s["verification_rounds"]["rounds"] == 0


def test_risk_budget_field(tmp_path):
    data = yaml.safe_load((SCENARIOS / "paper_quadrotor.yaml").read_text())
    for bad in (0.0, 1.0, 0.9, 0.1000001, -0.1, "0.1", float("nan")):
        data["risk"] = {"max_collision_probability": bad}
        path = tmp_path / "bad.yaml"
        path.write_text(yaml.safe_dump(data))
        res = runner.invoke(app, ["validate", str(path)])
        assert res.exit_code == 2, (bad, res.output)
        assert "risk.max_collision_probability" in res.output and len(res.output.strip().splitlines()) == 1
    data["risk"] = {"max_collision_probability": 0.01}
    prep, _ = _prep_from(data, tmp_path)
    s = run(prep, RunOptions(out_dir=tmp_path / "out", mc_runs=400, figures=False))
    # 0 collisions in 400 runs: upper bound 0.746 % <= 1 %: SAFE at this budget (and only at it)
    assert s["verification"]["budget"] == 0.01
    if s["verification"]["collision_count"] == 0:
        assert s["verdict"] == "SAFE"
    _assert_safe_is_backed(s)


def test_diverged_runs_block_safe():
    """The same clear flight and Monte Carlo: SAFE with the standard rule, not SAFE (runs_diverged)
    when the divergence radius is made so tight that runs leave it."""
    prep = prepared("paper_quadrotor.yaml")
    ev = plan_evaluator(prep)
    check = ev.evaluate(prep.desired, prep.obstacles)
    assert check.scan.safe
    kw = dict(budget=1e-3, plan="declared", runs=3000, seed=5)
    args = (prep.model, prep.params, prep.P0, check.nominal, check.lc, check.tube, check.scan, prep.obstacles)
    good = verify_flight(*args, **kw)
    assert good.mc.diverged_runs == 0 and good.mc.any_collision_count == 0 and good.word == "SAFE"
    tight = mc_mod.run_monte_carlo(prep.model, prep.params, check.nominal, prep.P0, prep.obstacles, 3000, 5, 0,
                                   lc=check.lc, diverge_sigma=1.0)
    assert tight.diverged_runs > 0
    bad = verify_flight(*args, mc=tight, **kw)
    assert bad.word != "SAFE" and "runs_diverged" in bad.verdict.codes
    assert bad.verdict.verification["diverged_runs"] == tight.diverged_runs


def _beside_scenario(tmp_path: Path) -> dict:
    """A level street flight with one building placed 1.2 tube semi-axes beside the path: the
    beta-tube is clear by construction, the Monte Carlo enters the building often."""
    data = yaml.safe_load((SCENARIOS / "city.yaml").read_text())
    data["name"] = "beside"
    data["beta"] = 0.5
    data["risk"] = {"max_collision_probability": 1e-3}
    data["planner"]["enabled"] = False
    data["obstacles"] = [{"name": "far", "box": {"center": [0.0, 150.0], "size": [20.0, 20.0]}, "top": 80.0}]
    prep, _ = _prep_from(data, tmp_path, "probe")
    tube = plan_evaluator(prep).evaluate(prep.desired, prep.obstacles).tube
    gap = 1.2 * float(tube.semi_axes.max())
    data["obstacles"] = [{"name": "beside", "box": {"center": [0.0, gap + 10.0], "size": [300.0, 20.0]},
                          "top": 80.0}]
    return data


def test_clear_tube_but_monte_carlo_hits_is_never_safe(tmp_path):
    data = _beside_scenario(tmp_path)
    prep, _ = _prep_from(data, tmp_path)
    s = run(prep, RunOptions(out_dir=tmp_path / "out", mc_runs=2000, figures=False))
    assert s["scan"]["safe"] and s["declared_plan_verdict"] == "SAFE"  # the tube alone would say SAFE
    v = s["verification"]
    assert v["collision_probability"] > v["budget"] and s["verdict"] == "UNSAFE"
    assert "mc_lower_bound_exceeds_budget" in _codes(s)
    assert v["per_obstacle"]["beside"]["count"] == v["any_count"] > 0
    # the LC Rice figure is reported beside the MC's estimate. It is NOT a bound of the true risk
    # here: this quadrotor in strong gusts has an optimistic LC (measured: Rice 0.11 % against
    # an MC fraction above 0.4 %), which is why only the Monte Carlo verifies
    lr = v["lc_risk"]
    assert lr["method"] == "rice_entry_bound" and "not a verification" in lr["note"]
    assert lr["mc_any_fraction"] == pytest.approx(v["any_count"] / 2000)
    assert 0.0 < lr["any_building"] <= 1.0 and set(lr["per_obstacle"]) == {"beside"}


def _rounds_case(tmp_path: Path, rounds: int) -> dict:
    """paper_three_obstacles at beta = 0.9, budget 1e-3, 3,000 runs: the repaired plan's tube is
    clear but its Monte Carlo hits (MC-in-the-loop rounds); the run's summary."""
    data = yaml.safe_load((SCENARIOS / "paper_three_obstacles.yaml").read_text())
    data["name"] = "case"
    data["beta"] = 0.9
    data["risk"] = {"max_collision_probability": 1e-3}
    data["planner"]["verification_rounds"] = rounds
    prep, _ = _prep_from(data, tmp_path)
    return run(prep, RunOptions(out_dir=tmp_path / "out", mc_runs=3000, figures=False))


def test_mc_in_the_loop_rounds(tmp_path):
    """beta = 0.9 with a 1e-3 budget: the repaired plan's 90 % tube is clear but its Monte Carlo
    hits; each further round scales the planner's covariance by >= 1.25, every round is on
    /sutm/verification, the kept plan is the best round's, and a SAFE is backed."""
    s = _rounds_case(tmp_path, rounds=2)
    vr = s["verification_rounds"]
    hist = vr["history"]
    assert hist[0]["round"] == 0 and hist[0]["covariance_scale"] == 1.0
    assert hist[0]["verdict"] != "SAFE" and hist[0]["collision_probability"] > 0  # round 0 hits
    assert 1 <= vr["rounds"] <= 2 and len(hist) == vr["rounds"] + 1 and vr["stop_reason"]
    for a, b in zip(hist, hist[1:]):
        assert b["covariance_scale"] >= 1.25 * a["covariance_scale"] - 1e-12
    msgs = [json.loads(b) for _, b in read_run(tmp_path / "out" / "case.mcap").topics["/sutm/verification"]]
    assert [m.get("round") for m in msgs[:-1]] == [h["round"] for h in hist] and msgs[-1]["final"]
    # the LC Rice figure is computed for the round that ends the loop and the plan kept, not for a
    # round that another follows
    assert all(m["verification"]["lc_risk"] is None for m in msgs[:-2])
    assert msgs[-2]["verification"]["lc_risk"] is not None and msgs[-1]["verification"]["lc_risk"] is not None
    assert s["verification"]["plan"] == "replanned"
    _assert_safe_is_backed(s)
    # a round's Monte Carlo stops once another round is certain; never the last round's, never the
    # kept plan's (completed if it was stopped), and the verdict is over every requested run
    for h, nxt in zip(hist, hist[1:] + [None]):
        if h["mc_stopped_early"]:
            assert h["mc_runs"] < 3000 and nxt is not None and "another round" in h["mc_stopped_early"]
        else:
            assert h["mc_runs"] in (None, 3000)
    assert s["verification"]["runs"] == 3000 and "stopped_early" not in s["verification"]
    ups = [h["upper95"] for h in hist if h["verdict"] is not None]
    assert s["verification"]["upper95"] == pytest.approx(min(ups)) or s["verdict"] == "SAFE"
    # the repaired plan written out is the kept round's
    rp = yaml.safe_load((tmp_path / "out" / "case_replanned.yaml").read_text())
    assert np.allclose(np.asarray(rp["plan"]["waypoints"]), np.asarray(s["replan"]["waypoints"])[:, :2], atol=1e-3)


def test_round_stop_rule_fires_exactly_when_another_round_is_certain():
    """Brute force against the verdict itself: after `done` of N runs with a collisions and d
    diverged, `round_decided` fires iff EVERY completion of the campaign (the remaining runs
    adding any number of collisions or divergences) makes `wants_another_round` true -- so a
    stopped round's decision is the full campaign's. Completions are monotone in the counts, so the
    one with no further event is the decisive one; a few others are checked too."""
    from sutm.stages.verdict import VerdictEvidence, decide_verdict
    from sutm.stages.verification import Verification, round_decided, wants_another_round

    def wants(N, budget, a, d):
        ev = VerdictEvidence(tube_clear=True, budget=budget, plan="replanned", mc_ran=True, mc_runs=N,
                             mc_any_count=a, mc_obstacle_names=("b",), mc_obstacle_counts=(a,), mc_diverged=d)
        return wants_another_round(Verification("replanned", decide_verdict(ev), ev, mc=object(), comparison=None,
                                                mc_reused=False, rice=None))

    fired = 0
    for N in (300, 1000, 3000, 10_000):
        for budget in (1e-3, 1e-2, 0.05):
            rule = round_decided(N, budget)
            for done in sorted(x for x in {256, 512, N // 2, N - 1} if x < N):
                for a in range(0, 12):
                    for d in (0, 1):
                        if a + d > done:
                            continue
                        reason = rule(a, d, done)
                        rest = N - done
                        completions = {(a, d), (a + min(rest, 1), d), (a, d + min(rest, 1)), (a + rest // 2, d)}
                        every = all(wants(N, budget, A, D) for A, D in completions)
                        assert bool(reason) == wants(N, budget, a, d), (N, budget, done, a, d)
                        if reason:
                            fired += 1
                            assert every and f"of {N:,} runs" in reason
    assert fired > 50


def test_a_stopped_round_kept_as_the_best_has_its_monte_carlo_completed(tmp_path, monkeypatch):
    """When the plan kept is a round whose Monte Carlo stopped early (here forced: `better` never
    prefers a later round), its campaign is completed before the verdict: the verdict is over
    every requested run, and the round's record is the completed one."""
    from sutm.stages import verification as ver

    monkeypatch.setattr(ver, "better", lambda a, b: b is None)
    s = _rounds_case(tmp_path, rounds=1)
    hist = s["verification_rounds"]["history"]
    assert len(hist) == 2 and hist[1]["mc_runs"] == 3000 and not hist[1]["mc_stopped_early"]
    assert hist[0]["mc_runs"] == 3000 and not hist[0]["mc_stopped_early"]  # completed
    assert "completed" in s["verification_rounds"]["stop_reason"]
    v = s["verification"]
    assert v["runs"] == 3000 and "stopped_early" not in v and v["lc_risk"] is not None
    # the stopped campaign was a prefix of this one: the same seed, the first runs identical
    msgs = [json.loads(b) for _, b in read_run(tmp_path / "out" / "case.mcap").topics["/sutm/verification"]]
    first = msgs[0]["verification"]
    assert first["runs"] < 3000 and first["runs_requested"] == 3000 and first["stopped_early"]
    assert first["any_count"] <= v["any_count"]
    # the plan kept and written out is round 0's
    np.testing.assert_allclose(np.asarray(s["replan"]["waypoints"]), np.asarray(msgs[0]["replan"]["waypoints"]))
    _assert_safe_is_backed(s)


def test_no_mc_never_replans_for_verification(tmp_path):
    """A skipped Monte Carlo gives UNVERIFIED on the repaired plan, with no verification round."""
    res = runner.invoke(app, ["run", str(SCENARIOS / "paper_three_obstacles.yaml"), "--out", str(tmp_path),
                              "--no-mc", "-q"])
    assert res.exit_code == 0, res.output
    s = _summary(tmp_path)
    assert s["declared_plan_verdict"] == "UNSAFE" and s["replan"]["safe"]
    assert s["verdict"] == "UNVERIFIED" and "mc_not_run" in _codes(s) and s["verification"]["plan"] == "replanned"
    assert s["verification_rounds"]["rounds"] == 0


# ---------------------------------------------------------------------------------------------
# slow: every bundled scenario at >= 10,000 runs, and the repaired plan confirmed independently
# ---------------------------------------------------------------------------------------------

VERIFY_RUNS = 10_000


@pytest.mark.slow
@pytest.mark.parametrize("path", BUNDLED, ids=[p.stem for p in BUNDLED])
def test_bundled_safe_is_backed_by_a_10k_monte_carlo(path, tmp_path):
    s0, text = load_scenario(path)
    runs = max(VERIFY_RUNS, s0.monte_carlo.runs)
    res = runner.invoke(app, ["run", str(path), "--out", str(tmp_path / "a"), "--mc-runs", str(runs), "-q",
                              "--no-figures"])
    assert res.exit_code == 0, res.output
    s = _summary(tmp_path / "a")
    assert s["verdict"] in ("SAFE", "UNSAFE", "UNVERIFIED")
    _assert_safe_is_backed(s, VERIFY_RUNS)
    if s["verdict"] == "SAFE" and s["verification"]["plan"] == "replanned":
        # the repaired YAML, without replanning, with another seed: SAFE again
        repaired = Path(s["replanned_scenario"])
        res = runner.invoke(app, ["run", str(repaired), "--out", str(tmp_path / "b"), "--no-replan", "--seed",
                                  str(s["seed"] + 1000), "--mc-runs", str(runs), "-q", "--no-figures"])
        assert res.exit_code == 0, res.output
        s2 = _summary(tmp_path / "b")
        assert s2["verification"]["plan"] == "declared" and s2["seed"] == s["seed"] + 1000
        assert s2["verdict"] == "SAFE", s2["verdict_reasons"]
        _assert_safe_is_backed(s2, VERIFY_RUNS)


@pytest.mark.slow
def test_city_ends_safe_and_verified(tmp_path):
    """The main job: the declared city plan is UNSAFE, the final verdict SAFE on a 10k Monte Carlo
    of the repaired plan (possibly after MC-in-the-loop rounds)."""
    prep = prepared("city.yaml")
    s = run(prep, RunOptions(out_dir=tmp_path, figures=False))
    assert s["declared_plan_verdict"] == "UNSAFE"
    assert s["verdict"] == "SAFE", (s["verdict_reasons"], s["verification_rounds"])
    _assert_safe_is_backed(s, VERIFY_RUNS)


def test_rice_near_windows_equal_the_numpy_form():
    """The compiled near-window pass of the windowed Rice bound gives the numpy form's first / last
    near time and closest time per obstacle exactly (ties and never-near obstacles included)."""
    from sutm.stages.verification import _near_windows

    rng = np.random.default_rng(4)
    for trial in range(20):
        M, K = int(rng.integers(1, 400)), int(rng.integers(1, 300))
        center = np.cumsum(rng.normal(0, 3, (M, 3)), axis=0)
        if trial % 4 == 0:
            center = np.round(center)  # ties in the closest time
        c = rng.uniform(center.min(0) - 100, center.max(0) + 100, (K, 3))
        r = rng.uniform(1, 30, K)
        reach = rng.uniform(0, 60, M)
        gap = np.linalg.norm(center[:, None, :] - c[None], axis=2) - r[None]
        close = gap <= reach[:, None]
        any_ = close.any(axis=0)
        first = np.where(any_, np.argmax(close, axis=0), M)
        last = np.where(any_, M - 1 - np.argmax(close[::-1], axis=0), -1)
        near_t, when = _near_windows(center, c, r, reach)
        assert np.array_equal(near_t, np.column_stack([first, last]))
        assert np.array_equal(when, np.argmin(gap, axis=0).astype(float))


def test_windowed_rice_bound_equals_the_full_bound():
    """Above RICE_CHUNK obstacles the Rice bound goes by time windows around each obstacle batch;
    it equals the whole-flight `rice_entry_bound` to round-off (outside the windows every density
    is below ~1e-200), here with 90 buildings along a 60 s flight, a few of them close."""
    from types import SimpleNamespace

    from sutm.stages.geometry import ObstacleSet, Prism
    from sutm.stages.risk import obstacle_halfspaces, rice_entry_bound
    from sutm.stages.verification import RICE_CHUNK, _rice_windowed

    rng = np.random.default_rng(6)
    M = 600
    t = np.linspace(0.0, 60.0, M)
    m = np.column_stack([-150 + 5.0 * t, 2.0 * np.sin(t / 7), np.full(M, 30.0)])
    S = np.array([np.diag([0.5, 0.5, 0.2]) * (1 + 0.01 * i) for i in range(M)])
    C = 0.1 * S
    W = np.array([np.diag([0.6, 0.6, 0.3])] * M)
    v = np.tile([5.0, 0.0, 0.0], (M, 1))
    prisms = [Prism.box(f"b{k}", (-160 + 5.0 * k, (7.0 if k % 9 == 0 else 40.0) * (1 if k % 2 else -1)),
                        (3.0, 4.0), 0.0, 60.0, yaw=0.05 * k) for k in range(90)]
    assert len(prisms) > RICE_CHUNK
    hs = obstacle_halfspaces(prisms)
    obstacles = ObstacleSet(prisms=tuple(prisms))
    full = rice_entry_bound(t, m, S, v, C, W, hs, obstacles.names)
    win = _rice_windowed(SimpleNamespace(t=t, center=m, cov=S), v, C, W, hs, obstacles)
    assert full.per_obstacle.max() > 1e-6  # some buildings matter
    assert np.all(np.abs(win.per_obstacle - full.per_obstacle) <= 1e-150 + 1e-12 * full.per_obstacle)
    assert win.any == pytest.approx(full.any, rel=1e-12, abs=1e-150)


LOW_FLIGHT = """
name: low
vehicle: {type: quadrotor, mass: 1.5, air_density: 1.225, reference_area: 0.1, drag_coefficient: 1.0,
          gains: {k_q: 1.0, k_a: 1.0, lambda_q: 1.0}}
wind: {mean: [-4.0, 0.0, 0.0], gusts: {mil_f_8785c: {altitude: 40.0, w20: 12.0}}}
initial: {std: {x: 0.3, y: 0.3, z: 0.3}}
plan: {altitude: ALT, waypoints: [[-180.0, 0.0], [180.0, 0.0]], speed: 6.0, blend_time: 3.0}
obstacles: []
beta: 0.999
monte_carlo: {runs: 3000, keep_samples: 0}
seed: 0
"""


@pytest.mark.parametrize("altitude", [1.5, 30.0])
def test_the_ground_is_an_obstacle(tmp_path, altitude):
    """A FALSE SAFE found by an independent hunt: a level flight 1.5 m above the ground in gusts,
    no buildings, was SAFE while ~1 % of the runs went below z = 0. The ground is now an obstacle
    for the tube (its lowest point) and the Monte Carlo (a run below z = 0): UNSAFE, naming the
    ground. At 30 m nothing changes: SAFE with no ground count."""
    p = tmp_path / "low.yaml"
    p.write_text(LOW_FLIGHT.replace("ALT", str(altitude)))
    s0, text = load_scenario(p)
    s = run(prepare(s0, text, str(p)), RunOptions(out_dir=tmp_path / "out", figures=False))
    v = s["verification"]
    if altitude < 10:
        assert s["verdict"] == "UNSAFE" and s["declared_plan_verdict"] == "UNSAFE"
        assert "tube_violated" in _codes(s) and "ground" in dict((r["code"], r["message"])
                                                                for r in s["verdict_reasons"])["tube_violated"]
        assert v["per_obstacle"]["ground"]["count"] > 0 and v["collision_count"] >= v["per_obstacle"]["ground"]["count"]
        assert s["scan"]["ground_violation_s"][0] < s["scan"]["ground_violation_s"][1] and not s["scan"]["safe"]
        # the recorded scan says so too, so the viewer does not call the declared tube clear
        (_, raw), = read_run(tmp_path / "out" / "low.mcap").topics["/sutm/scan"]
        rec = json.loads(raw)
        assert rec["safe"] is False and rec["ground_violation_s"] == s["scan"]["ground_violation_s"]
    else:
        assert s["verdict"] == "SAFE" and "ground" not in v["per_obstacle"] and "ground_violation_s" not in s["scan"]
        _assert_safe_is_backed(s, 2995)


def test_ground_window_leaves_out_take_off_and_landing():
    from sutm.stages.trajectory import ground_window

    quad = prepared("paper_quadrotor.yaml")  # [0,0,0] -> climb -> cruise at 20 m -> land at [120,0,0]
    assert ground_window(quad.desired) == (10.0, 30.0, 0.0)
    city = prepared("city.yaml")  # level at 40 m: the whole flight
    assert ground_window(city.desired) == (city.desired.t_start, city.desired.t_end, 0.0)
    assert ground_window(quad.desired, 0.4).level == 0.4  # a vehicle of radius 0.4 m touches below z = 0.4 m
    with pytest.raises(ValueError):
        ground_window(quad.desired, -1.0)


def test_rice_batches_cover_each_near_obstacle_once():
    """`rice_batches` groups the obstacles that come near (hi >= lo) into batches of at most
    max_size, each obstacle in exactly one, in the given order; distant ones (hi < lo) in none.
    Joining is greedy on (time x obstacle) pairs: obstacles whose windows coincide share a batch,
    obstacles far apart in time get their own (a union window would cost more than a call)."""
    from sutm.stages.verification import rice_batches

    rng = np.random.default_rng(3)
    lo = rng.integers(0, 5000, 400)
    hi = lo + rng.integers(-50, 300, 400)
    order = np.argsort(lo, kind="stable")
    batches = rice_batches(lo, hi, order, max_size=7, call_cost=200)
    flat = np.concatenate(batches)
    assert sorted(flat.tolist()) == sorted(np.flatnonzero(hi >= lo).tolist())
    assert all(1 <= len(b) <= 7 for b in batches)
    pos = {int(k): i for i, k in enumerate(order)}
    assert [pos[int(k)] for k in flat] == sorted(pos[int(k)] for k in flat)  # the given order kept
    same = rice_batches(np.zeros(5, int), np.full(5, 100), np.arange(5), max_size=16, call_cost=200)
    assert [b.tolist() for b in same] == [[0, 1, 2, 3, 4]]
    apart = rice_batches(np.array([0, 10_000]), np.array([100, 10_100]), np.arange(2), call_cost=200)
    assert [b.tolist() for b in apart] == [[0], [1]]


def _wall_pass(tmp_path: Path, runs: int) -> Path:
    """A straight 300 m pass along a 200 m wall whose face is 3 % beyond the declared tube's
    largest lateral semi-axis: the tube is clear at every instant, but over the whole pass about
    0.5 % of the Monte Carlo runs touch the wall (LC also underestimates the lateral variance)."""
    base = {
        "name": "pass", "vehicle": {"type": "quadrotor", "mass": 1.5, "air_density": 1.225, "reference_area": 0.1,
                                    "drag_coefficient": 1.0, "gains": {"k_q": 1.0, "k_a": 1.0, "lambda_q": 1.0}},
        "wind": {"mean": [0.0, 0.0, 0.0], "gusts": {"mil_f_8785c": {"altitude": 40.0, "w20": 12.0}}},
        "initial": {"std": {"x": 0.3, "y": 0.3, "z": 0.3}},
        "plan": {"altitude": 40.0, "waypoints": [[-150.0, 0.0], [150.0, 0.0]], "speed": 6.0, "blend_time": 3.0},
        "obstacles": [], "beta": 0.999, "monte_carlo": {"runs": runs, "keep_samples": 0},
        "planner": {"enabled": True, "bounds": [[-200, 200], [-100, 100]]}, "seed": 3}
    prep, _ = _prep_from(base, tmp_path, "free")
    ev = plan_evaluator(prep)
    nom = ev.simulate(prep.desired)
    tube = ev.tube(nom, ev.propagate(nom))
    face = 1.03 * float((np.sqrt(tube.c2) * np.sqrt(tube.cov[:, 1, 1])).max())
    base["obstacles"] = [{"name": "wall", "box": {"center": [0.0, face + 5.0], "size": [200.0, 10.0]},
                          "base": 0.0, "top": 80.0}]
    p = tmp_path / "pass.yaml"
    p.write_text(yaml.safe_dump(base, sort_keys=False))
    return p


def test_a_clear_declared_tube_with_colliding_runs_is_planned_around(tmp_path):
    """The declared plan's tube is clear but its Monte Carlo collides (here: UNSAFE, the lower
    bound above the budget). With replanning enabled the MC-in-the-loop rounds now start from the
    declared plan too (before, only after a replanning, so such a plan stayed as it was): round 1
    plans around the wall on a tube of twice the covariance, its runs stay clear, and that plan is
    the one the verdict is about. With --no-replan the declared plan is the verdict's, unrepaired."""
    p = _wall_pass(tmp_path, 2000)
    s0, text = load_scenario(p)
    s = run(prepare(s0, text, str(p)), RunOptions(out_dir=tmp_path / "out", figures=False))
    assert s["scan"]["safe"] and s["declared_plan_verdict"] == "SAFE"  # the declared tube alone is clear
    hist = s["verification_rounds"]["history"]
    assert hist[0]["round"] == 0 and hist[0]["verdict"] == "UNSAFE" and hist[0]["collision_probability"] > 0.001
    assert len(hist) >= 2 and hist[1]["covariance_scale"] > 1.0 and hist[1]["length_m"] is not None
    assert s["verification"]["plan"] == "replanned" and s["verdict"] != "UNSAFE"
    assert s["verification"]["collision_count"] < 0.001 * 2000
    assert s["scan_replanned"]["safe"] and (tmp_path / "out" / "pass_replanned.yaml").exists()
    fixed = run(prepare(s0, text, str(p)), RunOptions(out_dir=tmp_path / "fixed", figures=False, no_replan=True))
    assert fixed["verdict"] == "UNSAFE" and fixed["verification"]["plan"] == "declared"
    assert fixed["verification_rounds"]["rounds"] == 0


def test_a_flight_that_only_meets_the_ground_is_not_planned_around(tmp_path):
    """Rounds from the declared plan only for runs that met a building (or diverged): a 2-D plan
    at the same altitude cannot take a flight away from the ground, so a low flight over an empty
    field with replanning enabled is left as it is (UNSAFE on the ground), with no rounds."""
    p = tmp_path / "low.yaml"
    p.write_text(LOW_FLIGHT.replace("ALT", "1.5").replace("obstacles: []", "obstacles: []\nplanner: {enabled: true}"))
    s0, text = load_scenario(p)
    s = run(prepare(s0, text, str(p)), RunOptions(out_dir=tmp_path / "out", figures=False, mc_runs=400))
    assert s["verdict"] == "UNSAFE" and s["verification_rounds"]["rounds"] == 0
