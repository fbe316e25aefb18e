"""Chance-constrained replanning (Algorithm 3) and the whole city run."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tempfile
import time

import numpy as np

from bench.common import ROOT, prepared, row
from sutm.pipeline.run import plan_evaluator, replan_problem, trajectory_builder
from sutm.stages.planner import visibility_graph_shortest_path
from sutm.stages.replan import replan


def run(quick: bool = False) -> list[dict]:
    prep = prepared("paper_three_obstacles.yaml")
    ev = plan_evaluator(prep)
    build = trajectory_builder(prep)
    tube = ev.evaluate(prep.desired, prep.obstacles).tube
    base = replan_problem(prep)
    band = float(tube.semi_axes.max())

    def solve(problem):
        return replan(problem, ev, build, prep.obstacles, band)

    solve(base)  # warm
    seeds = range(3 if quick else 10)
    times, gaps, safe = [], [], []
    for seed in seeds:
        problem = dataclasses.replace(base, seed=seed)
        t0 = time.perf_counter()
        res = solve(problem)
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
    # the exact planner (planner.algorithm: visibility_graph) in the same loop: deterministic
    vg = dataclasses.replace(base, settings=dataclasses.replace(base.settings, algorithm="visibility_graph"))
    solve(vg)  # warm
    vt = []
    for _ in range(3 if quick else 5):
        t0 = time.perf_counter()
        res_vg = solve(vg)
        vt.append(time.perf_counter() - t0)
    it = res_vg.iterations[res_vg.chosen_iteration - 1]
    fps = [prep.obstacles.prisms[i].footprint for i in res_vg.planner_obstacles]
    (x0, x1), (y0, y1) = base.bounds
    _, opt_vg = visibility_graph_shortest_path(base.start, base.goal, fps, it.buffers, ((x0, y0), (x1, y1)))
    out.append(row("replan with the visibility-graph planner (Algorithm 3)", float(np.median(vt)), "s", "<= 1 s",
                   float(np.median(vt)) <= 1.0 and res_vg.safe, safe=res_vg.safe, length_m=res_vg.length,
                   rel_gap_to_optimum=res_vg.length / opt_vg - 1.0, outer_iterations=len(res_vg.iterations)))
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
