"""Planner core: informed RRT* time-to-near-optimal on the paper's three-obstacle geometry.

Fixed 10 m buffers, start (-200,0), goal (200,0), bounds x in [-250,250], y in [-150,150]; the
exact optimum (447.50 m) comes from the visibility graph. For each seed the planner's own history
gives the time since `plan()` was called (setup included) at which c_best first was within
1 % / 5 % of the optimum; the figures are medians over the seeds (unreached counts as inf).
Reference: OMPL's C++ InformedRRT* needs 27 ms (1 %) and 2 ms (5 %) here.
"""

from __future__ import annotations

import numpy as np

from bench.common import row

START = (-200.0, 0.0)
GOAL = (200.0, 0.0)
BOUNDS = ((-250.0, -150.0), (250.0, 150.0))
BOXES = [(-130, -90, -60, 40), (-20, 20, -40, 80), (70, 110, -80, 30)]


def _box(x0, x1, y0, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def _series(plan, fps, opt, seeds, max_iter, budget, **kw):
    out = {"t5": [], "t1": [], "i5": [], "i1": [], "t_first": [], "gap": [], "us_it": []}
    for seed in seeds:
        r = plan(START, GOAL, BOUNDS, fps, 10.0, max_iter=max_iter, time_budget=budget, seed=seed, **kw)
        out["t5"].append(r.time_to(1.05 * opt))
        out["t1"].append(r.time_to(1.01 * opt))
        out["i5"].append(r.iterations_to(1.05 * opt))
        out["i1"].append(r.iterations_to(1.01 * opt))
        out["t_first"].append(r.history[0, 1] if len(r.history) else np.inf)
        out["gap"].append(r.cost / opt - 1.0)
        out["us_it"].append(r.elapsed / max(r.iterations, 1) * 1e6)
    return {k: np.asarray(v, float) for k, v in out.items()}


def run(quick: bool = False) -> list[dict]:
    from sutm.stages.planner import plan, visibility_graph_shortest_path, warmup

    fps = [_box(*b) for b in BOXES]
    warmup()
    plan(START, GOAL, BOUNDS, fps, 10.0, max_iter=2000, seed=123)  # warm caches
    _, opt = visibility_graph_shortest_path(START, GOAL, fps, 10.0, BOUNDS)
    n_seeds = 5 if quick else 20
    seeds = range(n_seeds)
    max_iter = 20000
    budget = 0.5
    s = _series(plan, fps, opt, seeds, max_iter, budget)
    t5 = float(np.median(s["t5"])) * 1e3
    t1 = float(np.median(s["t1"])) * 1e3
    common = {"seeds": n_seeds, "optimum_m": opt, "step_m": 60.0}
    rows = [
        row("planner: median time to within 5 % of optimum", t5, "ms", "<= 10 ms", t5 <= 10.0,
            ompl_reference_ms=2.0, max_ms=float(np.max(s["t5"]) * 1e3),
            median_iterations=float(np.median(s["i5"])), reached=int(np.sum(np.isfinite(s["t5"]))), **common),
        row("planner: median time to within 1 % of optimum", t1, "ms", "<= 60 ms", t1 <= 60.0,
            ompl_reference_ms=27.0, max_ms=float(np.max(s["t1"]) * 1e3),
            median_iterations=float(np.median(s["i1"])), reached=int(np.sum(np.isfinite(s["t1"]))), **common),
        row("planner: median time to first solution", float(np.median(s["t_first"])) * 1e3, "ms", "", None,
            **common),
        row(f"planner: median gap to optimum after {max_iter} iterations", float(np.median(s["gap"])) * 100,
            "%", "", None, max_pct=float(np.max(s["gap"]) * 100), **common),
        row("planner: median time per iteration", float(np.median(s["us_it"])), "us", "", None,
            iterations=max_iter, **common),
    ]
    # reference variant: goal reached only from nodes within one step (no long direct goal edges)
    v = _series(plan, fps, opt, seeds, max_iter, budget, goal_connect_radius=60.0)
    rows.append(row("planner (goal_connect_radius = step): median time to within 1 %",
                    float(np.median(v["t1"])) * 1e3, "ms", "", None,
                    median_iterations=float(np.median(v["i1"])),
                    time_to_5pct_ms=float(np.median(v["t5"])) * 1e3, **common))
    # the exact planner (planner.algorithm: visibility_graph): one solve around the same buffers
    import time

    from sutm.stages.planner import VisibilityGraphPlanner

    vg = VisibilityGraphPlanner(START, GOAL, BOUNDS, fps, 10.0)
    vts = []
    for _ in range(5 if quick else 20):
        t0 = time.perf_counter()
        vg.solve()
        vts.append(time.perf_counter() - t0)
    rows.append(row("planner: visibility-graph planner, exact solve", float(np.median(vts)) * 1e3, "ms", "", None,
                    cost_m=vg.cost, rel_gap=vg.cost / opt - 1.0, **common))
    return rows


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2, default=float))
