"""Determinism: one scenario and seed give the same numbers run after run, in-process and in a fresh
process (with a different numba thread count); the seed is recorded in the file; a different seed
changes only what randomness enters.

Where the seed enters (pipeline/run.py): the Monte Carlo (`run_monte_carlo(..., prep.seed)`: its
statistics, kept samples and collision counts: /sutm/mc/*, /scene/mc_samples and the summary's
`monte_carlo` section) and the replanner (`ReplanProblem(seed=prep.seed)` seeds the RRT* sampler:
/sutm/replan/*, /scene/replan and everything about the repaired plan, *_final topics and the
summary's replan/scan_replanned/verdict). The declared plan's nominal, LC, tube and scan, and
their scene topics, do not depend on it.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from sutm.pipeline.diff import diff_runs, read_run

ROOT = Path(__file__).resolve().parents[1]


from tests.conftest import load_refgen  # noqa: E402

refgen = load_refgen()

DECLARED_PLAN = ["/sutm/nominal", "/sutm/lc", "/sutm/tube", "/sutm/scan", "/scene/paths", "/scene/tube"]
# the scene of the plan the verdict is about (the replanned one, which depends on the seed) and the
# buildings annotated with its clearances and the Monte Carlo fractions (format 3)
VERDICT_PLAN = ["/tf", "/vehicle/pose", "/scene/ellipsoid", "/scene/obstacles"]
MC = ["/sutm/mc/stats", "/sutm/mc/samples", "/sutm/mc/summary", "/scene/mc_samples", "/sutm/verification",
      "/sutm/mc/propagation_comparison"]  # LC and sigma point against this Monte Carlo
REPLAN = ["/sutm/replan/iteration", "/sutm/replan/result", "/scene/replan", "/sutm/nominal_final",
          "/sutm/tube_final", "/sutm/scan_final", "/scene/tube_final", "/scene/paths_final"]
RECORDS_SEED = ["/sutm/scenario", "/sutm/summary", "metadata:scenario"]
EXACT = {"rtol": 0.0, "atol": 0.0}


@pytest.fixture(scope="module")
def quad(tmp_path_factory):
    """paper_quadrotor (seed 1 in the file) twice, and once with seed 2."""
    d = tmp_path_factory.mktemp("quad")
    return {"a": refgen.ci_run("paper_quadrotor", d / "a", figures=False),
            "b": refgen.ci_run("paper_quadrotor", d / "b", figures=False),
            "seed2": refgen.ci_run("paper_quadrotor", d / "seed2", seed=2, figures=False)}


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    """paper_three_obstacles (seed 3 in the file, replans) in-process."""
    d = tmp_path_factory.mktemp("three")
    return refgen.ci_run("paper_three_obstacles", d / "inproc", figures=False)


def _messages(path: Path, topic: str) -> list[dict]:
    return [json.loads(data) for _, data in read_run(path).topics[topic]]


def test_same_seed_identical_in_process(quad):
    ra, rb = read_run(quad["a"]), read_run(quad["b"])
    assert set(ra.topics) == set(rb.topics)
    for topic in ra.topics:
        if topic != "/sutm/summary":  # holds wall-clock seconds and the output paths
            assert ra.topics[topic] == rb.topics[topic], f"{topic}: not byte-identical run to run"
    result = diff_runs(ra, rb, **EXACT)
    assert result.equal, result.report()


def test_seed_is_recorded(quad):
    for key, seed in (("a", 1), ("seed2", 2)):
        run = read_run(quad[key])
        assert _messages(quad[key], "/sutm/scenario")[0]["seed"] == seed
        assert run.metadata["scenario"]["seed"] == str(seed)
        assert _messages(quad[key], "/sutm/mc/summary")[0]["seed"] == seed
        assert _messages(quad[key], "/sutm/summary")[0]["seed"] == seed
        assert "seed: 1" in _messages(quad[key], "/sutm/scenario")[0]["yaml"]  # the file's own seed stays


def test_other_seed_changes_only_the_monte_carlo(quad):
    result = diff_runs(quad["seed2"], quad["a"], max_report=1000, **EXACT)
    differ = set(result.different)
    assert set(MC) <= differ, result.report()
    # /scene/obstacles carries each building's Monte Carlo collision fraction as metadata
    assert differ <= set(MC) | set(RECORDS_SEED) | {"/scene/obstacles"}, result.report()
    ra, rb = read_run(quad["seed2"]), read_run(quad["a"])
    for topic in DECLARED_PLAN:
        assert ra.topics[topic] == rb.topics[topic], f"{topic} depends on the seed"
    assert [d.path for d in result.different["/sutm/scenario"].shown] == ["/sutm/scenario[0].seed"]
    assert result.different["metadata:scenario"].shown[0].path == "metadata:scenario.seed"
    for d in result.different["/sutm/summary"].shown:
        assert d.path == "/sutm/summary[0].seed" or d.path.startswith(
            ("/sutm/summary[0].monte_carlo.", "/sutm/summary[0].verification", "/sutm/summary[0].verdict_reasons",
             "/sutm/summary[0].propagation_comparison")), d.path


def test_fresh_process_same_numbers(three, tmp_path):
    """The CLI in a fresh interpreter, with one numba thread instead of the default, writes the same
    numbers as the in-process run (the MC sums chunks in a fixed order; the planner is seeded)."""
    yaml_path = tmp_path / "paper_three_obstacles.yaml"
    yaml_path.write_text(refgen.ci_yaml_text("paper_three_obstacles"))
    env = dict(os.environ, NUMBA_NUM_THREADS="1", PYTHONHASHSEED="123")
    proc = subprocess.run([sys.executable, "-m", "sutm.pipeline.cli", "run", str(yaml_path), "--out",
                           str(tmp_path / "out"), "-q"], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    fresh = tmp_path / "out" / "paper_three_obstacles.mcap"
    result = diff_runs(fresh, three, **EXACT)
    assert result.equal, result.report()
    ra, rb = read_run(fresh), read_run(three)
    volatile = {"/sutm/summary", "/sutm/replan/iteration", "/sutm/replan/result"}  # wall-clock `seconds`
    for topic in set(DECLARED_PLAN + MC + REPLAN + VERDICT_PLAN) - volatile:
        assert ra.topics[topic] == rb.topics[topic], f"{topic}: not byte-identical in a fresh process"


def ra_topics(path) -> list[str]:
    return list(read_run(path).topics)


def test_other_seed_also_replans_differently(three, tmp_path):
    other = refgen.ci_run("paper_three_obstacles", tmp_path, seed=4, figures=False)
    result = diff_runs(other, three, max_report=1000, **EXACT)
    differ = set(result.different)
    assert set(MC) <= differ and {"/sutm/replan/iteration", "/scene/replan"} <= differ, result.report()
    iterations = {t for t in set(ra_topics(other)) | set(ra_topics(three)) if t.startswith("/scene/replan/m")}
    assert differ <= set(MC) | set(REPLAN) | set(RECORDS_SEED) | set(VERDICT_PLAN) | iterations, result.report()
    ra, rb = read_run(other), read_run(three)
    for topic in DECLARED_PLAN:
        assert ra.topics[topic] == rb.topics[topic], f"{topic} depends on the seed"
