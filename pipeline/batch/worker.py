"""The per-plan work of `sutm batch`, run inside worker processes (local or Dask).

`screen_chunk` takes a task — a chunk of plans plus the base scenarios they need — and returns one
result row per plan, the plan's space-time volumes (local frame, for the fleet conflict check) and,
when the base scenario has an origin, its F3548 operational intent.

A worker process keeps what is expensive to rebuild across tasks (`_BaseContext`, one per base
scenario and vehicle override): the validated base scenario, its obstacle set (packed once by the
scan), its LC risk half-spaces and one `PlanEvaluator` (stages/evaluate.py). A plan against a base
validates only its own fields: the plan schema, then the cross-field checks against the base's
already-checked obstacles (`check_consistency(..., obstacles=)`), not the whole scenario again.

Per plan: evaluator -> nominal, LC, tube, scan (every numerical check of the pipeline: a
`NumericalFault` becomes an ERROR row naming the stage and the time); the LC risk figure (the
Rice-formula whole-flight entry bound, stages/risk.py: a bound for a Gaussian process with LC's
moments, not a verification); with `mc_runs` >= 2 the Monte Carlo; the verdict by
`stages.verdict.decide_verdict` (screening without a Monte Carlo is UNVERIFIED at best). A plan
that fails for any other reason is an ERROR row too; the chunk goes on. Rows hold plain numbers
(units in the field names: _m, _s).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from .inputs import BaseScenario, PlanSpec, plan_seed

_CONTEXTS: dict[tuple, "_BaseContext"] = {}  # per process: (base key, vehicle override) -> context


@dataclass(frozen=True)
class ScreenOptions:
    """mc_runs: Monte Carlo runs per plan (0: screening only); seed: batch seed (each plan's seed
    derives from it and the plan id); intents: build the F3548 intent of plans whose base has an
    origin; volumes: build each plan's space-time volumes (what the fleet conflict check reads; off
    with --no-conflicts)."""

    mc_runs: int = 0
    seed: int = 0
    intents: bool = True
    volumes: bool = True
    nominal_step: str = "exact"  # the batched nominal's RK4 step (pipeline/batch/fast.py): "exact" or "screening"


@dataclass(frozen=True)
class ChunkTask:
    index: int
    plans: tuple[PlanSpec, ...]
    bases: tuple[BaseScenario, ...]
    options: ScreenOptions


@dataclass(frozen=True)
class _BaseContext:
    scenario: object            # the validated base ScenarioFile (vehicle override applied)
    obstacles: object           # its ObstacleSet
    halfspaces: list
    evaluator: object           # PlanEvaluator of the base's vehicle, grid, beta, check interval
    risk: object = None         # stages.risk_near.ObstacleRiskTables of the obstacles (fast path)
    subsets: dict = dataclasses.field(default_factory=dict)  # obstacle index tuple -> ObstacleSet (LRU)


def _context(spec: PlanSpec, bases: dict[str, BaseScenario]) -> _BaseContext:
    """The cached context of the plan's base scenario (and vehicle override)."""
    import copy
    import json

    from ..scenario import parse_scenario

    vehicle = spec.data.get("vehicle")
    key = (spec.base, None if vehicle is None else json.dumps(vehicle, sort_keys=True, default=str))
    ctx = _CONTEXTS.get(key)
    if ctx is not None:
        return ctx
    b = bases[spec.base]
    data = copy.deepcopy(b.data)
    if vehicle is not None:
        if not isinstance(vehicle, dict):
            from ..scenario import ScenarioError

            raise ScenarioError(spec.source, "vehicle",
                                f"expected a mapping of vehicle fields (got {type(vehicle).__name__})")
        data["vehicle"] = {**(data.get("vehicle") or {}), **vehicle}
    ctx = _make_context(parse_scenario(data, b.label if vehicle is None else spec.source), b.label)
    if len(_CONTEXTS) >= 64:
        _CONTEXTS.pop(next(iter(_CONTEXTS)))
    _CONTEXTS[key] = ctx
    return ctx


def _plan_scenario(spec: PlanSpec, ctx: _BaseContext, seed: int, mc_runs: int):
    """The validated ScenarioFile of a plan against its base (ScenarioError on bad values)."""
    from pydantic import ValidationError

    from ..scenario import Plan, ScenarioError, _one_altitude_form, check_consistency, explain, format_path

    base = ctx.scenario
    plan = {k: v for k, v in base.plan.model_dump().items()
            if k in ("blend_time", "start_at_rest", "end_at_rest", "start_time") and v is not None}
    d = spec.data
    plan["waypoints"] = d["waypoints"]
    for k in ("speed", "times", "altitude", "blend_time"):
        if k in d:
            plan[k] = d[k]
    if "altitude" not in d and base.plan.altitude is not None and _is_2d(d["waypoints"]):
        plan["altitude"] = base.plan.altitude
    try:
        p = Plan.model_validate(plan)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        field, message = explain(err)
        where = field or format_path(err["loc"])
        raise ScenarioError(spec.source, where if where.startswith("plan") else f"plan.{where}", message) from None
    mc = base.monte_carlo.model_copy(update={"runs": int(mc_runs), "keep_samples": 0})
    s = base.model_copy(update={"plan": p, "seed": seed, "monte_carlo": mc})
    check_consistency(s, spec.source, obstacles=ctx.obstacles)
    return _one_altitude_form(s)


def _is_2d(wp) -> bool:
    return isinstance(wp, list) and bool(wp) and isinstance(wp[0], list) and len(wp[0]) == 2


def _error_row(spec: PlanSpec, stage: str, message: str, seconds: float, t: float | None = None) -> dict:
    return {"id": spec.id, "scenario": spec.source, "verdict": "ERROR",
            "verdict_reasons": [{"code": "stage_error", "message": f"a stage failed: {message}"}],
            "min_clearance_m": None, "critical_obstacle": None, "seconds": seconds,
            "error": {"stage": stage, "t_s": t, "message": message}}


def entry_bound(ev, check, halfspaces, names):
    """The Rice-formula whole-flight entry bound (stages/risk.py) of one evaluated flight: LC's
    position-velocity moments at the checked tube instants (the velocity states when the model has
    them, else the position rows of the model Jacobian)."""
    from sutm.stages.risk import position_rate_jacobian, rice_entry_bound, velocity_moments

    model, nom, lc, tube = ev.model, check.nominal, check.lc, check.tube
    idx = np.asarray(tube.index)
    P = lc.P[idx]
    J = position_rate_jacobian(model, nom.x[idx], nom.ref[idx], ev.params)
    if model.velocity_index is not None:
        vel = nom.x[idx][:, list(model.velocity_index)]
    else:
        vel = np.gradient(nom.x[:, list(model.position_index)], nom.t, axis=0)[idx]
    cpv, cvv = velocity_moments(P, J, model.position_index)
    return rice_entry_bound(tube.t, tube.center, tube.cov, vel, cpv, cvv, halfspaces, names)


def screen_plan(spec: PlanSpec, bases: dict[str, BaseScenario], opts: ScreenOptions):
    """One plan -> (row, volumes or None, intent dict or None). Never raises for a bad plan."""
    from ..scenario import ScenarioError, desired_for, initial_covariance, parse_scenario
    from sutm.stages.checks import NumericalFault

    t_start = time.perf_counter()
    seed = plan_seed(opts.seed, spec.id)
    try:
        if spec.base is None:
            data = dict(spec.data)
            data["seed"] = seed
            data["monte_carlo"] = {**(data.get("monte_carlo") or {}), "runs": int(opts.mc_runs), "keep_samples": 0}
            s = parse_scenario(data, spec.source)
            ctx = _make_context(s, spec.source)  # its own obstacles: not cached
        else:
            ctx = _context(spec, bases)
            s = _plan_scenario(spec, ctx, seed, opts.mc_runs)
    except ScenarioError as exc:
        return _error_row(spec, "input", str(exc), time.perf_counter() - t_start), None, None
    try:
        desired = desired_for(s)
        ev = ctx.evaluator
        ref0 = desired.sample(np.array([0.0]))[0]
        P0 = initial_covariance(s, ev.model, ev.params, ev.model.initial_state(ref0, ev.params), ref0)
        if not np.array_equal(P0, ev.P0):
            ev = dataclasses.replace(ev, P0=P0)
        check = ev.evaluate(desired, ctx.obstacles)
        bound = entry_bound(ev, check, ctx.halfspaces, ctx.obstacles.names)
        mc = None
        if opts.mc_runs >= 2:
            from sutm.stages.checks import check_finite
            from sutm.stages.mc import run_monte_carlo

            from sutm.stages.trajectory import ground_window

            from ..scenario.build import ground_level

            mc = run_monte_carlo(ev.model, ev.params, check.nominal, P0, ctx.obstacles, int(opts.mc_runs), seed, 0,
                                 lc=check.lc, ground_window=ground_window(desired, ground_level(s)))  # the k-sigma rule, as `sutm run`
            check_finite("mc", mc.t, mc.cov, "the Monte Carlo covariance")
        vols = plan_volumes(s, check.tube) if opts.volumes else None
        intent = _intent(s, spec, check.tube) if opts.intents else None
    except NumericalFault as exc:
        return _error_row(spec, exc.stage, exc.message, time.perf_counter() - t_start, exc.t), None, None
    except Exception as exc:  # noqa: BLE001 - one bad plan never stops the fleet
        return _error_row(spec, "internal", f"{type(exc).__name__}: {exc}", time.perf_counter() - t_start), None, None
    row = _row(spec, s, desired, check.scan, bound, mc, seed, tube=check.tube)
    row["seconds"] = time.perf_counter() - t_start
    return row, vols, intent


def _make_context(s, label: str) -> _BaseContext:
    """The evaluation context of a validated scenario: its obstacles, half-spaces and evaluator."""
    from ..run import plan_evaluator
    from ..scenario import prepare
    from sutm.stages.risk import obstacle_halfspaces
    from sutm.stages.risk_near import risk_tables

    prep = prepare(s, "", label)
    hs = obstacle_halfspaces(prep.obstacles.prisms)
    return _BaseContext(scenario=s, obstacles=prep.obstacles, halfspaces=hs, evaluator=plan_evaluator(prep),
                        risk=risk_tables(prep.obstacles.prisms))


def plan_volumes(s, tube):
    """The plan's space-time volumes for the fleet conflict check (`volumes.tube_volumes` at the
    tube's c), padded as its operational intent is: max(1 m, vehicle.radius + 0.5 m)."""
    from sutm.stages.volumes import tube_volumes

    from ..scenario.build import vehicle_radius
    from ..utm.intent import intent_config_for

    return tube_volumes(tube.t, tube.center, tube.cov, float(np.sqrt(tube.c2)),
                        intent_config_for(vehicle_radius(s)).volume_config())


def _intent(s, spec: PlanSpec, tube) -> dict | None:
    """The plan's F3548 operational intent (None without an origin in the base scenario)."""
    import datetime as _dt

    if getattr(s, "origin", None) is None:
        return None
    from ..scenario.build import vehicle_radius
    from ..utm.intent import build_intent, intent_config_for
    from ..utm.schema import start_datetime

    if spec.start_time is not None:
        t0 = _dt.datetime.fromtimestamp(spec.start_time, _dt.timezone.utc)
    else:
        t0 = start_datetime(s.plan.start_time)
    info = {"provenance": {"tool": "sutm batch", "plan_id": spec.id, "source": spec.source,
                           "method": "linear covariance (Berning et al. 2020) beta-tube"},
            "verdict": "screening (see results.jsonl)"}
    return build_intent(tube.t, tube.center, tube.cov, tube.beta, s.origin.frame, t0,
                        intent_config_for(vehicle_radius(s)), sutm=info)


def _row(spec: PlanSpec, s, desired, scan, bound, mc, seed: int, names=None, tube=None) -> dict:
    """The result row; `names` are the obstacles of `bound` (default: the scan's, the same set);
    `tube` (the scanned one) for the ground check (`tube.ground_violation`)."""
    from sutm.stages.verdict import decide_verdict
    from sutm.stages.verification import evidence

    from ..record import ground_of
    from ..scenario.build import ground_level
    from ..scenario.schema import risk_budget

    clear = np.where(np.isfinite(scan.clearance), scan.clearance, np.inf)
    k = int(np.argmin(clear)) if len(clear) else -1
    found = k >= 0 and bool(np.isfinite(clear[k]))
    # the same evidence as `sutm run`'s (verification.evidence): the ground, and the Monte Carlo's
    # whole-flight count of runs that met any building or the ground
    ev = evidence(scan, risk_budget(s), "declared", mc, ground=ground_of(tube, desired, ground_level(s)) if tube is not None else None)
    v = decide_verdict(ev)
    names = scan.names if names is None else names
    o = int(np.argmax(bound.per_obstacle)) if len(bound.per_obstacle) else -1
    wp = np.asarray(desired.corner_times)
    return {
        "id": spec.id,
        "scenario": spec.source,
        "verdict": v.verdict,
        "verdict_reasons": [{"code": c, "message": m} for c, m in v.reasons],
        "min_clearance_m": float(clear[k]) if found else None,
        "critical_obstacle": scan.names[k] if found else None,
        "critical_t_s": float(scan.clearance_t[k]) if found else None,
        "violations": [{"obstacle": x.obstacle, "first_t_s": x.t_first, "last_t_s": x.t_last} for x in ev.tube_violations],
        "lc_risk": {"entry_bound_any": float(bound.any),
                    "entry_bound_max_obstacle": names[o] if o >= 0 and bound.per_obstacle[o] > 0 else None,
                    "entry_bound_max": float(bound.per_obstacle[o]) if o >= 0 else 0.0,
                    "far_bound": float(np.sum(getattr(bound, "far", 0.0))),
                    "kind": "Rice whole-flight entry bound for a Gaussian process with LC's moments "
                            "(a screening figure: LC can underestimate the variance)"},
        "duration_s": float(wp[-1] - wp[0]),
        "seed": int(seed),
        "start_time": spec.start_time,
        "verification": v.verification if mc is not None else None,
        "error": None,
    }


def screen_chunk(task: ChunkTask) -> tuple[int, list[dict], list, dict]:
    """Screen every plan of a task: (task index, rows, (volumes or None, intent or None) per row
    (None for ERROR rows), worker stats {pid, peak_rss_mb})."""
    import os
    import resource

    import numba

    from .fast import screen_plans

    # one numba thread per task, as the local workers have (WORKER_ENV): a Dask worker runs
    # threads_per_worker tasks at once, and numba's own pool on top of them oversubscribes the cores
    # (the batched nominal and LC are parallel over plans; thread count never changes a result)
    numba.set_num_threads(1)
    bases = {b.key: b for b in task.bases}
    rows, extras = [], []
    for r, v, intent in screen_plans(list(task.plans), bases, task.options):
        rows.append(r)
        extras.append(None if v is None and intent is None else (None if v is None else v.as_row(), intent))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB
    return task.index, rows, extras, {"pid": os.getpid(), "peak_rss_mb": peak}
