"""The fast screening path of `sutm batch`: the plans of a task screened together.

`screen_plans(specs, bases, opts)` gives, plan by plan, what `worker.screen_plan` (the reference
path: one plan through `PlanEvaluator.evaluate`) gives -- same verdict, same violations, same
critical building and clearance, same LC risk figure up to a proven, reported remainder -- at a
fraction of the cost. What changes, and why it does not change a row where it matters for safety:

* **Nominal + LC batched over the plans of a task** (`simulate_nominal_batch`,
  `propagate_covariance_batch`, one numba call each). The output arrays of a group have the
  longest plan's length, but each plan is integrated over its own length only (`n_out`; the
  rows after it are NaN): RK4 and the LC recursion are causal, so those rows are its own flight.
  The nominal's RK4 step is `nominal_step` (default "exact": the scenario's dt, bit-identical to
  the reference; "screening": lc_dt / 2, the documented screening step of
  `simulate_nominal_batch`, whose effect on the tube is orders of magnitude below LC's own error --
  tests/test_batch.py measures the clearance difference against the reference path).
* **The scan only against buildings that can matter.** For every building a certain lower bound of
  its signed clearance over the flight is cheap: with unit face normals a_k, every point z of the
  checked ellipsoid E_t satisfies a_k.z >= a_k.m_t - c sqrt(a_k^T S_t a_k) (its support function),
  so max_k (a_k.z - b_k) >= max_k (a_k.m_t - b_k - c sqrt(a_k^T S_t a_k)) (`stages.scan.bounds`,
  one compiled pass; S_t with the scan's regularization). The certified scan runs on the
  buildings whose bound is <= 2 m, then on any whose bound is below the
  smallest clearance found so far (plus a 1e-6 m rounding allowance), until no building left out
  can be the critical one. A building left out is >= 2 m clear at every instant: it can neither
  violate nor be the critical building, so verdict, violations, critical building and clearance are
  those of the full scan.
* **The Rice LC risk bound** by `stages.risk_near.rice_entry_bound_near`: exact per-face terms where a
  cheap bound of a building's entry rate exceeds 1e-18 /s, the cheap bound elsewhere (reported in
  the row as `lc_risk.far_bound`, <= 1e-18 /s x the flight per building).
* No per-plan object churn beyond the rows: the base scenario, obstacle tables and subsets of
  buildings are cached per worker process (`worker._BaseContext`).

Plans the fast path does not cover (a Monte Carlo per plan, sigma-point propagation, a plan that is
its own scenario file) go through `worker.screen_plan` unchanged. Units: SI (m, s).
"""

from __future__ import annotations

import time

import numpy as np

from .inputs import BaseScenario, PlanSpec, plan_seed

SCAN_FIRST_M = 2.0       # [m] clearance lower bound below which a building is scanned at once
SCAN_SLACK_M = 1e-6      # [m] allowance for the certified scan's rounding when excluding a building
SUBSET_CACHE = 4096      # building subsets kept per base context
NOMINAL_STEPS = ("screening", "exact")
GROUP = 32               # plans per batched nominal + LC call (bounds the padded arrays' memory)


def eligible(spec: PlanSpec, opts) -> bool:
    """Whether a plan can take the fast path (else worker.screen_plan)."""
    return spec.base is not None and int(opts.mc_runs) < 2


def clearance_bounds(tube, ctx):
    """(sep (M, O), lb (O,)) [m] of `tube` against ctx's buildings (`stages.scan.bounds.tube_bounds`
    on the faces ctx.risk has stacked): sep[t, o] a lower bound of the distance from centre t to
    building o, lb[o] a lower bound of its signed clearance from the ellipsoids the scan checks."""
    from sutm.stages.scan.bounds import tube_bounds

    if not ctx.risk.stacked:  # no buildings
        return np.empty((len(tube.t), 0)), np.empty(0)
    return tube_bounds(tube, *ctx.risk.stacked)


def _subset(ctx, idx: np.ndarray):
    from sutm.stages.geometry import ObstacleSet

    key = tuple(int(i) for i in idx)
    s = ctx.subsets.get(key)
    if s is None:
        if len(ctx.subsets) >= SUBSET_CACHE:
            ctx.subsets.pop(next(iter(ctx.subsets)))
        prisms = ctx.obstacles.prisms
        s = ObstacleSet(prisms=tuple(prisms[i] for i in key))
        ctx.subsets[key] = s
    return s


def scan_near(ev, tube, ctx, lb: np.ndarray | None = None):
    """The certified scan of `tube` against the buildings that can matter (see the module
    docstring): (ScanResult over the scanned subset, their indices in ctx.obstacles). lb: the
    tube's clearance lower bounds (`clearance_bounds`), if already computed."""
    M = len(tube.t)
    O = len(ctx.obstacles)
    if O == 0 or M == 0:
        return ev.scan(tube, ctx.obstacles), np.arange(O)
    if lb is None:
        lb = clearance_bounds(tube, ctx)[1]
    chosen = np.flatnonzero(lb <= SCAN_FIRST_M)
    while True:
        if len(chosen) == 0:  # nothing within SCAN_FIRST_M: scan the nearest by bound
            chosen = np.flatnonzero(lb <= lb.min())
        scan = ev.scan(tube, _subset(ctx, chosen))
        d = scan.clearance[np.isfinite(scan.clearance)]
        dmin = float(d.min()) if len(d) else np.inf
        rest = np.ones(O, bool)
        rest[chosen] = False
        more = np.flatnonzero(rest & (lb - SCAN_SLACK_M <= max(dmin, SCAN_FIRST_M)))
        if len(more) == 0 or len(chosen) == O:
            return scan, chosen
        chosen = np.union1d(chosen, more)


def _moments(model, params, t_out, x_out, ref_out, P_full, idx):
    """(vel_mean, cov_pv, cov_vv) at the tube instants idx, as worker.entry_bound forms them."""
    from sutm.stages.risk import position_rate_jacobian, velocity_moments

    P = P_full[idx]
    if model.velocity_index is not None:
        # J is the selector of the velocity states: P J^T and J P J^T are those blocks of P, exactly
        # (each entry one product by 1.0 plus products by 0.0 of finite numbers), without the products
        pi, vi = np.asarray(model.position_index), np.asarray(model.velocity_index)
        vel = x_out[idx][:, vi]
        return vel, P[:, pi[:, None], vi[None, :]], P[:, vi[:, None], vi[None, :]]
    else:
        J = position_rate_jacobian(model, x_out[idx], ref_out[idx], params)
        vel = np.gradient(x_out[:, list(model.position_index)], t_out, axis=0)[idx]
    cpv, cvv = velocity_moments(P, J, model.position_index)
    return vel, cpv, cvv


def _propagate_group(ev, desired: list, P0s: list, nominal_step: str):
    """Batched nominal + LC for plans of one evaluator: per plan (t_out (K+1,), x_out (K+1,n),
    ref_out (K+1,n_ref), P (K+1,n,n)) on its own grid (a prefix of the padded one)."""
    from sutm.stages.lc import propagate_covariance_batch
    from sutm.stages.nominal import simulate_nominal_batch

    model, params = ev.model, np.asarray(ev.params, float)
    grids = [ev.grid_for(d) for d in desired]
    g = max(grids, key=lambda x: x.n_out)
    B = len(desired)
    x0 = np.array([model.initial_state(d.sample(np.array([0.0]))[0], params) for d in desired])
    pp = np.repeat(params[None], B, axis=0)
    step = 0.5 * g.lc_dt if nominal_step == "screening" else None
    n_out = np.array([gb.n_out for gb in grids], np.int64)
    xh, rh = simulate_nominal_batch(model, pp, desired, g, x0, step=step, n_out=n_out)
    P = propagate_covariance_batch(model, pp, xh, rh, np.array(P0s, float), g.lc_dt, position_only=False,
                                   n_out=n_out)
    out = []
    for b, gb in enumerate(grids):
        K = gb.n_out
        out.append((gb.t_fine[::gb.lc_substeps], xh[b, :2 * K + 1:2], rh[b, :2 * K + 1:2], P[b, :K + 1]))
    return out


def screen_plans(specs: list[PlanSpec], bases: dict[str, BaseScenario], opts, nominal_step: str | None = None):
    """(row, volumes or None, intent or None) per plan, in order. Never raises for a bad plan.
    nominal_step: "exact" or "screening" (default: opts.nominal_step)."""
    from . import worker as W

    nominal_step = getattr(opts, "nominal_step", "exact") if nominal_step is None else nominal_step
    if nominal_step not in NOMINAL_STEPS:
        raise ValueError(f"nominal_step must be one of {NOMINAL_STEPS} (got {nominal_step!r})")
    results: list = [None] * len(specs)
    pending: dict[int, list] = {}  # id(ctx) -> [(k, spec, ctx, s, desired, P0, t_start)]
    for k, spec in enumerate(specs):
        if not eligible(spec, opts):
            results[k] = W.screen_plan(spec, bases, opts)
            continue
        got = _prepare(spec, bases, opts)
        if isinstance(got, tuple) and len(got) == 3:  # an ERROR row
            results[k] = got
            continue
        ctx = got[0]
        if ctx.evaluator.propagation != "linear":
            results[k] = W.screen_plan(spec, bases, opts)
            continue
        pending.setdefault(id(ctx), []).append((k, spec) + got)
    for group in pending.values():
        # longest first, so each batched call holds plans of similar length (less padding to allocate;
        # every plan's rows are its own flight whatever the grouping, so the results do not change)
        group.sort(key=lambda p: -p[4].t_end + p[4].t_start)
        for g0 in range(0, len(group), GROUP):
            part = group[g0:g0 + GROUP]
            ctx = part[0][2]
            t_batch = time.perf_counter()
            try:
                prop = _propagate_group(ctx.evaluator, [p[4] for p in part], [p[5] for p in part], nominal_step)
            except Exception:  # noqa: BLE001 - a fault the batch kernels cannot attribute: one by one
                for k, spec, *_ in part:
                    results[k] = W.screen_plan(spec, bases, opts)
                continue
            share = (time.perf_counter() - t_batch) / len(part)
            for (k, spec, ctx, s, desired, P0, t0), pr in zip(part, prop):
                results[k] = _finish(spec, ctx, s, desired, pr, opts, time.perf_counter() - t0 + share)
    return results


def _prepare(spec, bases, opts):
    """(ctx, scenario, desired, P0, t_start) or an ERROR row triple."""
    from ..scenario import ScenarioError, desired_for, initial_covariance
    from . import worker as W

    t_start = time.perf_counter()
    seed = plan_seed(opts.seed, spec.id)
    try:
        ctx = W._context(spec, bases)
        s = W._plan_scenario(spec, ctx, seed, opts.mc_runs)
    except ScenarioError as exc:
        return W._error_row(spec, "input", str(exc), time.perf_counter() - t_start), None, None
    try:
        desired = desired_for(s)
        ev = ctx.evaluator
        ref0 = desired.sample(np.array([0.0]))[0]
        P0 = initial_covariance(s, ev.model, ev.params, ev.model.initial_state(ref0, ev.params), ref0)
    except Exception as exc:  # noqa: BLE001
        return W._error_row(spec, "internal", f"{type(exc).__name__}: {exc}", time.perf_counter() - t_start), None, None
    return ctx, s, desired, P0, t_start


def _finish(spec, ctx, s, desired, prop, opts, elapsed_before: float):
    """Checks, tube, scan, risk, volumes and the row of one propagated plan."""
    from sutm.stages.checks import LC_FULL_REL_TOL, PSD_REL_TOL, NumericalFault, check_finite, check_psd
    from sutm.stages.risk_near import rice_entry_bound_near
    from sutm.stages.tube import compute_tube
    from . import worker as W

    t1 = time.perf_counter()
    seed = plan_seed(opts.seed, spec.id)
    ev = ctx.evaluator
    t_out, x_out, ref_out, P = prop
    try:
        check_finite("nominal", t_out, x_out, "the nominal state")
        check_finite("lc", t_out, P, "the covariance")
        pi = np.asarray(ev.model.position_index)
        pos_cov = P[:, pi[:, None], pi[None, :]]
        check_psd("lc", t_out, pos_cov, "the position covariance", PSD_REL_TOL)
        check_psd("lc", t_out, P, "the covariance", LC_FULL_REL_TOL)
        try:
            tube = compute_tube(t_out, x_out[:, list(ev.model.position_index)], pos_cov, ev.beta,
                                check_every=ev.check_every)
        except ValueError as exc:
            raise NumericalFault("tube", float("nan"), str(exc)) from None
        sep, lb = clearance_bounds(tube, ctx)
        scan, _chosen = scan_near(ev, tube, ctx, lb)
        vel, cpv, cvv = _moments(ev.model, ev.params, t_out, x_out, ref_out, P, np.asarray(tube.index))
        bound = rice_entry_bound_near(tube.t, tube.center, tube.cov, vel, cpv, cvv, ctx.risk, ctx.obstacles.names,
                                      distance=sep)
        vols = W.plan_volumes(s, tube) if opts.volumes else None
        intent = W._intent(s, spec, tube) if opts.intents else None
    except NumericalFault as exc:
        return W._error_row(spec, exc.stage, exc.message, elapsed_before + time.perf_counter() - t1, exc.t), None, None
    except Exception as exc:  # noqa: BLE001 - one bad plan never stops the fleet
        return (W._error_row(spec, "internal", f"{type(exc).__name__}: {exc}",
                             elapsed_before + time.perf_counter() - t1), None, None)
    row = W._row(spec, s, desired, scan, bound, None, seed, names=ctx.obstacles.names, tube=tube)
    row["lc_risk"]["far_bound"] = float(bound.far.sum())
    row["seconds"] = elapsed_before + time.perf_counter() - t1
    return row, vols, intent
