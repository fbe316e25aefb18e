"""Sigma-point propagation speed, with LC's rows measured in the same run beside it.

Single-plan rows: median wall time (the target) and, as `cpu_ms`, the minimum thread CPU time
over the same repeats (less sensitive to the other processes on a shared machine)."""

from __future__ import annotations

import time

import numpy as np

from bench.bench_lc import batch_inputs
from bench.common import median_seconds, prepared, row
from sutm.stages.lc import propagate_covariance, propagate_covariance_batch
from sutm.stages.nominal import simulate_nominal, simulate_nominal_batch
from sutm.stages.sigma_point import propagate_sigma_point, propagate_sigma_point_batch


def _cpu_min(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.thread_time()
        fn()
        ts.append(time.thread_time() - t0)
    return float(np.min(ts))


def run(quick: bool = False) -> list[dict]:
    out = []
    reps = 10 if quick else 60
    for scen, target_ms in (("paper_quadrotor.yaml", 15.0), ("paper_fixedwing.yaml", 40.0)):
        prep = prepared(scen)
        nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
        t_sp = median_seconds(lambda: propagate_sigma_point(prep.model, prep.params, nominal, prep.P0), reps, 2)
        t_lc = median_seconds(lambda: propagate_covariance(prep.model, prep.params, nominal, prep.P0), reps, 2)
        c_sp = _cpu_min(lambda: propagate_sigma_point(prep.model, prep.params, nominal, prep.P0), reps)
        c_lc = _cpu_min(lambda: propagate_covariance(prep.model, prep.params, nominal, prep.P0), reps)
        label = f"{prep.model.name} {prep.grid.t_out[-1]:.0f} s flight"
        out.append(row(f"sigma-point {label}", t_sp * 1e3, "ms", f"<= {target_ms:g} ms", t_sp * 1e3 <= target_ms,
                       lc_ms=t_lc * 1e3, ratio_to_lc=t_sp / t_lc, steps=prep.grid.n_out, cpu_ms=c_sp * 1e3))
        out.append(row(f"lc {label} (same run)", t_lc * 1e3, "ms", cpu_ms=c_lc * 1e3))
    prep = prepared("paper_quadrotor.yaml")
    n_plans = 100 if quick else 1000
    desired, params, x0, P0 = batch_inputs(prep, n_plans)
    g = prep.grid
    xh, rh = simulate_nominal_batch(prep.model, params[:4], desired[:4], g, x0[:4])  # compile/warm
    propagate_sigma_point_batch(prep.model, params[:4], x0[:4], rh, P0[:4], g.lc_dt)
    t0 = time.perf_counter()
    xh, rh = simulate_nominal_batch(prep.model, params, desired, g, x0)
    t_nom = time.perf_counter() - t0
    t_sp = median_seconds(lambda: propagate_sigma_point_batch(prep.model, params, x0, rh, P0, g.lc_dt),
                          2 if quick else 3, warmup=0)
    t_lc = median_seconds(lambda: propagate_covariance_batch(prep.model, params, xh, rh, P0, g.lc_dt),
                          2 if quick else 3, warmup=1)
    out.append(row("batched sigma-point quadrotor plans", n_plans / t_sp, "plans/s", ">= 200 plans/s",
                   n_plans / t_sp >= 200, plans=n_plans, seconds=t_sp, nominal_seconds=t_nom))
    out.append(row("batched lc quadrotor plans (same run)", n_plans / t_lc, "plans/s", plans=n_plans))
    return out
