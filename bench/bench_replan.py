"""Chance-constrained replanning (Algorithm 3) and the whole city run."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tempfile
import time

import numpy as np

from bench.common import ROOT, prepared, row
from sutm.pipeline.run import replan_problem, tube_and_scan
from sutm.stages.lc import propagate_covariance
from sutm.stages.nominal import simulate_nominal
from sutm.stages.planner import visibility_graph_shortest_path
from sutm.stages.replan import replan


def run(quick: bool = False) -> list[dict]:
    prep = prepared("paper_three_obstacles.yaml")
    nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
    tube, _ = tube_and_scan(prep, nominal, lc)
    base = replan_problem(prep, tube)
    band = float(tube.semi_axes.max())
    replan(base, band)  # warm
    seeds = range(3 if quick else 10)
    times, gaps, safe = [], [], []
    for seed in seeds:
        problem = dataclasses.replace(base, seed=seed)
        t0 = time.perf_counter()
        res = replan(problem, band)
        times.append(time.perf_counter() - t0)
        it = res.iterations[res.chosen_iteration - 1]
        fps = [prep.obstacles.prisms[i].footprint for i in res.planner_obstacles]
        (x0, x1), (y0, y1) = base.bounds
        _, opt = visibility_graph_shortest_path(base.start, base.goal, fps, it.buffers, ((x0, y0), (x1, y1)))
        gaps.append(res.length / opt - 1.0)
        safe.append(res.safe and bool(np.all(res.final.scan.clearance > 0)))
    t_med = float(np.median(times))
    out = [row("replan paper_three_obstacles (Algorithm 3)", t_med, "s", "<= 1 s", t_med <= 1.0,
               seeds=len(times), times_s=times, paper_matlab_s=30.5),
           row("replan: final tube clear of every true obstacle", 100.0 * np.mean(safe), "% seeds", "100 %",
               bool(np.all(safe))),
           row("replan: length above vis-graph optimum (final buffers), worst seed", 100.0 * max(gaps), "%",
               "<= 2 %", max(gaps) <= 0.02, median_gap_percent=100.0 * float(np.median(gaps)))]
    # the whole user-facing command, warm compile cache, in a fresh process
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "sutm.pipeline.cli", "run", str(ROOT / "scenarios" / "city.yaml"),
               "--out", tmp, "-q"]
        subprocess.run(cmd, check=True, capture_output=True)  # warm the compile cache
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        t_city = time.perf_counter() - t0
    out.append(row("sutm run scenarios/city.yaml (all stages, 10k MC, fresh process)", t_city, "s", "<= 15 s",
                   t_city <= 15.0))
    return out
