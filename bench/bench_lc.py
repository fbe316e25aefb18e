"""LC propagation speed against a naive solve_ivp (RK45, rtol 1e-6) of the same stacked ODE."""

from __future__ import annotations

import time

import numpy as np
from scipy.integrate import solve_ivp

from bench.common import median_seconds, prepared, row
from sutm.stages.lc import propagate_covariance, propagate_covariance_batch, stacked_reference_rhs
from sutm.stages.models import quadrotor
from sutm.stages.nominal import simulate_nominal, simulate_nominal_batch
from sutm.stages.trajectory import build_desired_trajectory


def naive_solve_ivp(prep, nominal):
    """What a first implementation does: the stacked [x; vec P] ODE through solve_ivp RK45."""
    rhs = stacked_reference_rhs(prep.model, prep.params, prep.desired)
    y0 = np.concatenate([nominal.x_fine[0], prep.P0.ravel()])
    return solve_ivp(rhs, (0.0, nominal.t[-1]), y0, method="RK45", rtol=1e-6, t_eval=nominal.t)


def batch_inputs(prep, n_plans, seed=0):
    """n_plans variations of the quadrotor plan (lateral offsets, gust levels), same duration."""
    rng = np.random.default_rng(seed)
    base = prep.desired
    desired = []
    params = np.repeat(prep.params[None], n_plans, axis=0)
    for b in range(n_plans):
        wp = base.waypoints.copy()
        wp[1:-1, 1] += rng.normal(0, 10)
        wp[1:-1, 2] += rng.uniform(-5, 5)
        d = build_desired_trajectory(wp, base.corner_times, 2.0, True, True)
        desired.append(d)
        params[b, quadrotor.P_SIG:quadrotor.P_SIG + 3] *= rng.uniform(0.5, 1.5)
    x0 = np.array([prep.model.initial_state(d.sample(np.array([0.0]))[0], params[b])
                   for b, d in enumerate(desired)])
    P0 = np.repeat(prep.P0[None], n_plans, axis=0)
    return desired, params, x0, P0


def run(quick: bool = False) -> list[dict]:
    out = []
    reps = 20 if quick else 200
    for scen, target_ms in (("paper_quadrotor.yaml", 1.0), ("paper_fixedwing.yaml", 3.0)):
        prep = prepared(scen)
        nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
        t_lc = median_seconds(lambda: propagate_covariance(prep.model, prep.params, nominal, prep.P0), reps, 3)
        t_nom = median_seconds(lambda: simulate_nominal(prep.model, prep.params, prep.desired, prep.grid),
                               max(5, reps // 10), 1)
        t0 = time.perf_counter()
        naive_solve_ivp(prep, nominal)
        t_naive = time.perf_counter() - t0
        label = prep.model.name
        out.append(row(f"lc {label} {prep.grid.t_out[-1]:.0f} s flight", t_lc * 1e3, "ms", f"<= {target_ms} ms",
                       t_lc * 1e3 <= target_ms, naive_solve_ivp_ms=t_naive * 1e3, speedup=t_naive / t_lc,
                       lc_dt=prep.grid.lc_dt, steps=prep.grid.n_out))
        out.append(row(f"naive solve_ivp RK45 {label}", t_naive * 1e3, "ms"))
        out.append(row(f"nominal {label} (RK4, dt {prep.grid.dt} s)", t_nom * 1e3, "ms"))
    prep = prepared("paper_quadrotor.yaml")
    n_plans = 500 if quick else 4000
    desired, params, x0, P0 = batch_inputs(prep, n_plans)
    g = prep.grid
    xh, rh = simulate_nominal_batch(prep.model, params[:8], desired[:8], g, x0[:8])  # compile/warm
    propagate_covariance_batch(prep.model, params[:8], xh, rh, P0[:8], g.lc_dt)
    t0, c0 = time.perf_counter(), time.process_time()
    xh, rh = simulate_nominal_batch(prep.model, params, desired, g, x0)
    t_nom, c_nom = time.perf_counter() - t0, time.process_time() - c0
    simulate_nominal_batch(prep.model, params[:8], desired[:8], g, x0[:8], step=g.lc_dt / 2)  # warm
    t0, c0 = time.perf_counter(), time.process_time()
    simulate_nominal_batch(prep.model, params, desired, g, x0, step=g.lc_dt / 2)
    t_nom2, c_nom2 = time.perf_counter() - t0, time.process_time() - c0
    c0 = time.process_time()
    t_lc = median_seconds(lambda: propagate_covariance_batch(prep.model, params, xh, rh, P0, g.lc_dt),
                          3 if quick else 5, warmup=0)
    c_lc = (time.process_time() - c0) / (3 if quick else 5)
    out.append(row("batched lc quadrotor plans", n_plans / t_lc, "plans/s", ">= 2000 plans/s", n_plans / t_lc >= 2000,
                   plans=n_plans, seconds=t_lc, cpu_ms_per_plan=c_lc / n_plans * 1e3))
    out.append(row("batched nominal (at dt, = single plan) + lc", n_plans / (t_lc + t_nom), "plans/s", plans=n_plans,
                   nominal_cpu_ms_per_plan=c_nom / n_plans * 1e3))
    out.append(row("batched nominal (RK4 at lc_dt/2, screening) + lc", n_plans / (t_lc + t_nom2), "plans/s",
                   ">= 2500 plans/s", n_plans / (t_lc + t_nom2) >= 2500, plans=n_plans,
                   nominal_cpu_ms_per_plan=c_nom2 / n_plans * 1e3, nominal_speedup=t_nom / t_nom2))
    return out
