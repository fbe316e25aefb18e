"""The per-plan work of `sutm batch`, run inside worker processes (local or Dask).

`screen_chunk` takes a task — a chunk of plans plus the base scenarios they need — and returns one
result row per plan and the plan's space-time volumes for the fleet-level conflict check. A
worker process keeps what is expensive to rebuild across tasks: the compiled kernels (numba's
on-disk cache, loaded once per process) and each base scenario, validated once (its obstacle
models are reused by every plan flown against it, so a plan only validates its own fields).

A plan that fails — bad values, a numerical fault, anything — becomes an ERROR row with a one-line
message; the chunk goes on. Rows hold numbers only (units in the field names: _m, _s).
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from .inputs import BaseScenario, PlanSpec, plan_seed

_BASES: dict[str, object] = {}  # per process: base key -> validated ScenarioFile
_OBSTACLES: dict[str, object] = {}  # per process: base key -> its ObstacleSet (packed once by the scan)


@dataclass(frozen=True)
class ScreenOptions:
    """mc_runs: Monte Carlo runs per plan (0: screening only, the LC tube and scan);
    seed: batch seed (each plan's seed derives from it and the plan id); segment_s: length of
    the conflict volumes [s]; margin_m: their padding [m]."""

    mc_runs: int = 0
    seed: int = 0
    segment_s: float = 10.0
    margin_m: float = 1.0


@dataclass(frozen=True)
class ChunkTask:
    index: int
    plans: tuple[PlanSpec, ...]
    bases: tuple[BaseScenario, ...]
    options: ScreenOptions


def _scenario_for(spec: PlanSpec, bases: dict[str, BaseScenario], opts: ScreenOptions):
    """The validated ScenarioFile of one plan (ScenarioError on bad values)."""
    from ..scenario import ScenarioFile, parse_scenario

    seed = plan_seed(opts.seed, spec.id)
    if spec.base is None:
        data = dict(spec.data)
        data["seed"] = seed
        if opts.mc_runs is not None:
            data["monte_carlo"] = {**(data.get("monte_carlo") or {}), "runs": int(opts.mc_runs)}
        return parse_scenario(data, spec.source)
    base = _BASES.get(spec.base)
    if base is None:
        b = bases[spec.base]
        base = parse_scenario(copy.deepcopy(b.data), b.label)
        _BASES[spec.base] = base
    fields = {name: getattr(base, name) for name in ScenarioFile.model_fields}
    plan = {k: v for k, v in base.plan.model_dump().items()
            if k in ("blend_time", "start_at_rest", "end_at_rest") and v is not None}
    d = spec.data
    plan["waypoints"] = d["waypoints"]
    for k in ("speed", "times", "altitude", "blend_time"):
        if k in d:
            plan[k] = d[k]
    if "altitude" not in d and base.plan.altitude is not None and _is_2d(d["waypoints"]):
        plan["altitude"] = base.plan.altitude
    fields["plan"] = plan
    if "vehicle" in d:
        if not isinstance(d["vehicle"], dict):
            from ..scenario import ScenarioError

            raise ScenarioError(spec.source, "vehicle", f"expected a mapping of vehicle fields (got {type(d['vehicle']).__name__})")
        fields["vehicle"] = {**base.vehicle.model_dump(), **d["vehicle"]}
    fields["name"] = spec.id.replace(":", "_")
    fields["seed"] = seed
    fields["monte_carlo"] = {**base.monte_carlo.model_dump(), "runs": int(opts.mc_runs), "keep_samples": 0}
    return parse_scenario(fields, spec.source)


def _is_2d(wp) -> bool:
    return isinstance(wp, list) and bool(wp) and isinstance(wp[0], list) and len(wp[0]) == 2


def _error_row(spec: PlanSpec, stage: str, message: str, seconds: float) -> dict:
    return {"id": spec.id, "scenario": spec.source, "verdict": "ERROR",
            "verdict_reasons": [{"code": f"{stage}_error", "message": message}],
            "min_clearance_m": None, "critical_obstacle": None, "seconds": seconds,
            "error": {"stage": stage, "message": message}}


def screen_plan(spec: PlanSpec, bases: dict[str, BaseScenario], opts: ScreenOptions):
    """One plan → (row, volumes or None). Never raises for a bad plan."""
    from ..run import StageError, prepare, tube_and_scan, _check_finite, _check_psd
    from ..scenario import ScenarioError
    from sutm.stages.lc import propagate_covariance
    from sutm.stages.nominal import simulate_nominal
    from sutm.stages.volumes import tube_volumes

    t_start = time.perf_counter()
    try:
        s = _scenario_for(spec, bases, opts)
    except ScenarioError as exc:
        return _error_row(spec, "input", str(exc), time.perf_counter() - t_start), None
    try:
        prep = prepare(s, "", spec.source)
        if spec.base is not None and "obstacles" not in spec.data:  # every plan of a base shares its buildings
            prep = dataclasses.replace(prep, obstacles=_OBSTACLES.setdefault(spec.base, prep.obstacles))
        nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
        _check_finite("nominal", nominal.t_fine, nominal.x_fine, "the nominal state")
        lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
        _check_finite("lc", lc.t, lc.P, "the covariance")
        _check_psd(lc.t, lc.P)
        try:
            tube, scan = tube_and_scan(prep, nominal, lc)
        except ValueError as exc:
            raise StageError("tube", str(exc)) from None
        mc = None
        if opts.mc_runs >= 2:
            from sutm.stages.mc import run_monte_carlo

            mc = run_monte_carlo(prep.model, prep.params, nominal, prep.P0, prep.obstacles, int(opts.mc_runs),
                                 prep.seed, 0)
            _check_finite("mc", mc.t, mc.cov, "the Monte Carlo covariance")
        vols = tube_volumes(tube.t, tube.center, tube.cov, tube.c2, opts.segment_s, opts.margin_m)
    except StageError as exc:
        return _error_row(spec, exc.stage, str(exc), time.perf_counter() - t_start), None
    except Exception as exc:  # noqa: BLE001 - one bad plan never stops the fleet
        return _error_row(spec, "internal", f"{type(exc).__name__}: {exc}", time.perf_counter() - t_start), None
    row = _row(spec, prep, scan, mc)
    row["seconds"] = time.perf_counter() - t_start
    return row, vols


def _row(spec: PlanSpec, prep, scan, mc) -> dict:
    from .verdict import plan_verdict

    s = prep.scenario
    clear = np.where(np.isfinite(scan.clearance), scan.clearance, np.inf)
    k = int(np.argmin(clear)) if len(clear) else -1
    violations = [{"obstacle": scan.names[i], "first_t_s": float(scan.first_violation_t[i]),
                   "last_t_s": float(scan.last_violation_t[i]), "clearance_m": float(scan.clearance[i])}
                  for i in np.flatnonzero(np.isfinite(scan.first_violation_t))]
    wp = np.asarray(prep.desired.corner_times)
    verdict, reasons, verification = plan_verdict(scan, mc, s)
    return {
        "id": spec.id,
        "scenario": spec.source,
        "verdict": verdict,
        "verdict_reasons": reasons,
        "min_clearance_m": float(clear[k]) if k >= 0 and np.isfinite(clear[k]) else None,
        "critical_obstacle": scan.names[k] if k >= 0 and np.isfinite(clear[k]) else None,
        "critical_t_s": float(scan.clearance_t[k]) if k >= 0 and np.isfinite(clear[k]) else None,
        "violations": violations,
        "duration_s": float(wp[-1] - wp[0]),
        "seed": int(prep.seed),
        "start_time": spec.start_time,
        "verification": verification,
        "error": None,
    }


def screen_chunk(task: ChunkTask) -> tuple[int, list[dict], list, dict]:
    """Screen every plan of a task: (task index, rows, volumes per row (None for ERROR rows),
    worker stats {pid, peak_rss_mb})."""
    import os
    import resource

    bases = {b.key: b for b in task.bases}
    rows, vols = [], []
    for spec in task.plans:
        r, v = screen_plan(spec, bases, task.options)
        rows.append(r)
        vols.append(None if v is None else (v.t0, v.t1, v.z_lo, v.z_hi, v.polygons))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB
    return task.index, rows, vols, {"pid": os.getpid(), "peak_rss_mb": peak}
