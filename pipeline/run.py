"""Run a scenario through the stages and record every output.

load scenario -> nominal -> lc -> (mc) -> (tube, scan) -> (replan); data flows forward once. Stages
are pure functions in `sutm.stages`; this module owns I/O: it prepares the typed stage inputs,
times each stage, streams the outputs into the run's MCAP file and writes summary.json.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sutm.stages.checks import NumericalFault, check_finite
from sutm.stages.evaluate import FlightCheck, PlanEvaluator
from sutm.stages.lc import LCResult
from sutm.stages.sigma_point import SigmaPointSettings
from sutm.stages.nominal import NominalResult
from sutm.stages.replan import (AccelerationLimitedBuilder, FilletedBuilder, LevelTrajectoryBuilder,  # noqa: F401
                                ReplanProblem, ReplanSettings, replan)
from sutm.stages.trajectory import ground_window

from . import record
from .mcap_io import RunWriter, json_bytes, write_bytes_new
from .runfile import one_line
from .scenario import ScenarioFile, waypoints_3d
from .scenario.build import (PreparedRun, corner_builder, desired_for, ground_level, initial_covariance,  # noqa: F401
                             mean_speed, prepare)
from .summary import summarize


class StageError(Exception):
    """A fault inside a stage (exit code 3): names the stage and, in the message, the time and cause.
    Stages raise `sutm.stages.checks.NumericalFault`; `run_stages` turns it into this."""

    def __init__(self, stage: str, message: str):
        self.stage = stage
        super().__init__(f"stage {stage}: {message}")


@dataclass(frozen=True)
class RunOptions:
    out_dir: Path | None = None
    seed: int | None = None
    mc_runs: int | None = None
    no_mc: bool = False
    no_replan: bool = False
    progress: object | None = None  # a progress.StageProgress hook (start/end of each stage), None: silent
    figures: bool = True


@dataclass
class RunOutputs:
    """What a run produced, for the summary and the terminal table."""

    nominal: NominalResult | None = None
    lc: LCResult | None = None
    mc: object | None = None
    mc_comparison: object | None = None
    tube: object | None = None
    scan: object | None = None
    replan: object | None = None
    verification: object | None = None
    verification_mc: object | None = None  # the replanned plan's own Monte Carlo (on its output grid)
    # both propagations against one Monte Carlo (`propagation_comparison`): the declared plan's
    # and, with verification_mc, the replanned plan's
    methods: object | None = None
    verification_methods: object | None = None
    extra: dict = field(default_factory=dict)
    stage_seconds: dict = field(default_factory=dict)


def plan_evaluator(prep: PreparedRun) -> PlanEvaluator:
    """The run's plan evaluator: its vehicle, P0, time grid, beta and check interval."""
    pr = prep.scenario.propagation
    return PlanEvaluator(model=prep.model, params=prep.params, P0=prep.P0, dt=prep.grid.dt,
                         lc_substeps=prep.grid.lc_substeps, beta=prep.scenario.beta, check_every=check_every(prep),
                         propagation=pr.method, sigma_point=SigmaPointSettings(alpha=pr.alpha, kappa=pr.kappa))


def _check_finite(stage: str, t: np.ndarray, values: np.ndarray, what: str) -> None:
    """`checks.check_finite` with the pipeline's StageError (for stages outside the evaluator)."""
    try:
        check_finite(stage, t, values, what)
    except NumericalFault as exc:
        raise StageError(exc.stage, exc.message) from None


def run_stages(prep: PreparedRun, writer: RunWriter, options: RunOptions, out: RunOutputs) -> RunOutputs:
    """Run the stages in order, filling `out` as they finish (so a fault keeps what came before).
    A `NumericalFault` of any stage (the replanner's candidates included) becomes a StageError."""
    try:
        return _run_stages(prep, writer, options, out)
    except NumericalFault as exc:
        raise StageError(exc.stage, exc.message) from None


def _run_stages(prep: PreparedRun, writer: RunWriter, options: RunOptions, out: RunOutputs) -> RunOutputs:
    record.scenario(writer, prep)
    ev = plan_evaluator(prep)
    hook = _progress_hook(options)

    hook.start("nominal")
    t0 = time.perf_counter()
    nominal = ev.simulate(prep.desired, prep.grid)
    out.stage_seconds["nominal"] = time.perf_counter() - t0
    hook.end("nominal")
    out.nominal = nominal
    record.nominal(writer, prep, nominal)

    hook.start("lc")
    t0 = time.perf_counter()
    lc = ev.propagate(nominal)
    out.stage_seconds["lc"] = time.perf_counter() - t0
    hook.end("lc")
    out.lc = lc
    record.lc(writer, prep, lc)
    record.scene_static(writer, prep, nominal)

    s = prep.scenario
    runs = mc_runs(prep, options)
    if runs >= 2:
        from sutm.stages.mc import compare_with_lc, run_monte_carlo

        advance = hook.start("mc", runs, "runs")
        t0 = time.perf_counter()
        mcr = run_monte_carlo(prep.model, prep.params, nominal, prep.P0, prep.obstacles, runs, prep.seed,
                              s.monte_carlo.keep_samples, progress=advance, lc=lc,
                              ground_window=ground_window(prep.desired, ground_level(prep.scenario)))
        out.stage_seconds["mc"] = time.perf_counter() - t0
        hook.end("mc")
        _check_finite("mc", mcr.t, mcr.cov, "the Monte Carlo covariance")
        comparison = compare_with_lc(mcr, lc)
        out.mc, out.mc_comparison = mcr, comparison
        record.mc(writer, prep, mcr, comparison)
        out.extra["monte_carlo"] = record.mc_summary(mcr, comparison)
        out.methods = propagation_comparison(ev, nominal, lc, mcr)
        out.extra["propagation_comparison"] = record.propagation_comparison_payload(prep, out.methods, "declared")
        record.propagation_comparison(writer, float(mcr.t[-1]), out.extra["propagation_comparison"])

    hook.start("tube+scan")
    t0 = time.perf_counter()
    tube = ev.tube(nominal, lc)
    scan = ev.scan(tube, prep.obstacles)
    out.stage_seconds["tube+scan"] = time.perf_counter() - t0
    hook.end("tube+scan")
    out.tube, out.scan = tube, scan
    below = record.ground_of(tube, prep.desired, ground_level(s))  # the ground is an obstacle too (2-D replanning cannot help)
    record.tube_and_scan(writer, prep, tube, scan, ground=below)
    out.extra["scan"] = record.scan_payload(scan, below)
    out.extra["declared_plan_verdict"] = "SAFE" if out.extra["scan"]["safe"] else "UNSAFE"  # the declared plan's tube

    if not scan.safe and s.planner.enabled and not options.no_replan:
        t0 = time.perf_counter()
        problem = replan_problem(prep, tube)
        advance = hook.start("replan", problem.settings.outer_iterations, "iterations")
        result = _replan(prep, _counting(ev, advance, problem.settings.outer_iterations), tube, 1.0)
        out.stage_seconds["replan"] = time.perf_counter() - t0
        hook.end("replan")
        out.replan = result
        out.extra["replan"] = replan_summary(result)
        if result.final is not None:
            out.extra["scan_replanned"] = record.scan_payload(
                result.final.scan, record.ground_of(result.final.tube, result.final.desired, ground_level(s)))
        del result  # out.replan holds it; verify_stages may replace it by a later round's
    verify_stages(prep, ev, writer, options, out)
    if out.replan is not None:
        record.replan(writer, prep, out.replan)
    record.flight_scene(writer, prep, out)
    return out


def propagation_comparison(ev: PlanEvaluator, nominal: NominalResult, selected, mcr) -> dict:
    """Both propagations of one plan against its Monte Carlo, side by side: the selected one
    (`selected`, the evaluator's) and the other, computed here with the same evaluator settings
    (a few ms beside a Monte Carlo's seconds, so the comparison is always there).
    `sigma_point.compare_methods`'s dict plus "results" {method: LCResult/SigmaPointResult},
    "selected" (the evaluator's method) and "runs"."""
    from sutm.stages.sigma_point import SigmaPointResult, compare_methods

    other = "linear" if ev.propagation == "sigma_point" else "sigma_point"
    alt = dataclasses.replace(ev, propagation=other).propagate(nominal)
    results = {ev.propagation: selected, other: alt}
    if not isinstance(results["sigma_point"], SigmaPointResult):
        raise StageError("lc", "the sigma-point comparison got a linear result")
    r = compare_methods(mcr, results["linear"], results["sigma_point"], nominal.x)
    r["results"] = results
    r["selected"] = ev.propagation
    r["runs"] = int(mcr.runs)
    return r


def mc_runs(prep: PreparedRun, options: RunOptions) -> int:
    """Monte Carlo runs of this run: monte_carlo.runs or --mc-runs; 0 with --no-mc."""
    if options.no_mc:
        return 0
    return prep.scenario.monte_carlo.runs if options.mc_runs is None else options.mc_runs


def _replan(prep: PreparedRun, ev, declared_tube, scale: float, initial_buffers: np.ndarray | None = None):
    """Algorithm 3 on tubes of the position covariance times `scale` (1: the plain evaluator),
    starting from `initial_buffers` (N,) [m] if given (`replan.round_start_buffers`)."""
    from sutm.stages.verification import InflatedEvaluator

    evaluator = ev if scale == 1.0 else InflatedEvaluator(ev, scale)
    band = float(declared_tube.semi_axes.max(initial=0.0)) * float(np.sqrt(scale))
    try:
        return replan(replan_problem(prep), evaluator, trajectory_builder(prep), prep.obstacles,
                      vertical_half_band=band, declared_xy=waypoints_3d(prep.scenario)[:, :2],
                      initial_buffers=initial_buffers)
    except ValueError as exc:
        raise StageError("replan", str(exc)) from None


def verify_stages(prep: PreparedRun, ev: PlanEvaluator, writer: RunWriter, options: RunOptions,
                  out: RunOutputs) -> None:
    """Stage verification: the verdict on the plan it is about (the repaired plan if replanning
    produced one, else the declared), backed by that plan's own Monte Carlo (the declared plan's is
    reused, never run twice); then MC-in-the-loop rounds (`stages/verification.py`) while the
    repaired plan's tube is clear but its Monte Carlo rejects it, at most planner.verification_rounds.
    Every round is a message on /sutm/verification; the summary gets verdict, verdict_reasons,
    verification and verification_rounds."""
    from sutm.stages.replan import round_start_buffers
    from sutm.stages.verification import better, next_scale, verify_flight, wants_another_round, with_rice

    from .scenario.schema import risk_budget

    s = prep.scenario
    budget = risk_budget(s)
    runs = mc_runs(prep, options)
    hook = _progress_hook(options)
    fresh_mc = runs >= 2 and out.replan is not None and out.replan.final is not None  # else the declared MC is reused
    advance = hook.start("verify", runs if fresh_mc else None, "runs")
    progress = advance

    def kept(v, result):
        """v with its LC Rice figure: a round that ends the loop, or the plan finally kept (a
        round that another follows leaves it out: 1.9 s a round on the 10 km city)."""
        if v is None or result is None or result.final is None:
            return v
        f = result.final
        return with_rice(v, prep.model, prep.params, f.nominal, f.lc, f.tube, f.scan, prep.obstacles)

    def verify(result, may_stop: bool = False, scale: float = 1.0):
        """(verification, result with its final plan's TRUE tube and scan): a round's planner saw
        an inflated tube (scale > 1), the verdict and the recorded final tube are the plan's own;
        at scale 1 the planner's final tube is the plan's own and was scanned against every
        obstacle (`replan`'s rescan), so it is kept. may_stop: a round that another may follow;
        its Monte Carlo stops once another round is certain (`verification.round_decided`)."""
        if result is not None and result.final is not None:
            f = result.final
            tube, scan = f.tube, f.scan
            if scale != 1.0 or len(f.scan.names) != len(prep.obstacles):
                tube = ev.tube(f.nominal, f.lc)
                scan = ev.scan(tube, prep.obstacles)
                result = dataclasses.replace(result, final=FlightCheck(f.desired, f.nominal, f.lc, tube, scan),
                                             safe=bool(scan.safe))
            return verify_flight(prep.model, prep.params, prep.P0, f.nominal, f.lc, tube, scan, prep.obstacles,
                                 budget=budget, plan="replanned", runs=runs, seed=prep.seed,
                                 progress=progress, stop_when_decided=may_stop, rice=not may_stop,
                                 ground_window=ground_window(f.desired, ground_level(prep.scenario))), result
        return verify_flight(prep.model, prep.params, prep.P0, out.nominal, out.lc, out.tube, out.scan,
                             prep.obstacles, budget=budget, plan="declared", runs=runs, seed=prep.seed,
                             mc=out.mc, ground_window=ground_window(prep.desired, ground_level(prep.scenario))), result

    t0 = time.perf_counter()
    result, out.replan = out.replan, None  # held as `result` / `best_result` below, put back at the end
    last_round = s.planner.verification_rounds
    v, result = verify(result, may_stop=last_round > 0)
    if not wants_another_round(v):
        v = kept(v, result)
    scale = 1.0
    rounds = [_round_record(0, scale, result, v)]
    record.verification(writer, 0.0, rounds[0])
    best, best_result, best_round = v, result, 0
    # a declared plan whose tube is clear but whose Monte Carlo collides is planned around too (the
    # rounds then start from the planner's default buffers): the tube alone did not need a repair
    # (constant-altitude plans only, as any replanning; and only for runs that met a building or
    # diverged: a 2-D plan at the same altitude cannot take a flight away from the ground)
    declared_rounds = (result is None and s.planner.enabled and not options.no_replan and last_round > 0
                       and s.plan.altitude is not None and wants_another_round(v) and v.mc is not None
                       and (int(np.sum(v.mc.collision_count)) > 0 or int(v.mc.diverged_runs) > 0))
    if v.word == "SAFE" and not wants_another_round(v):
        stop = "verified SAFE"
    elif (result is None or result.final is None) and not declared_rounds:
        stop = "no repaired plan: the verdict is about the declared plan"
    elif not wants_another_round(v):
        stop = ("no Monte Carlo: nothing to plan around" if v.mc is None
                else "the Monte Carlo shows no collision to plan around")
    else:
        for r in range(1, s.planner.verification_rounds + 1):
            scale = next_scale(scale, v)
            # the round starts from the last round's settled buffers (from below: a larger tube)
            start = round_start_buffers(result, len(prep.obstacles)) if result is not None else None
            # only the best round's plan and Monte Carlo are kept: a 10 km flight's nominal, LC and
            # MC statistics are ~0.3 GB a round, and memory must not grow with the rounds
            v = result = None
            t1 = time.perf_counter()
            result = _replan(prep, ev, out.tube, scale, start)
            out.stage_seconds[f"replan round {r}"] = time.perf_counter() - t1
            if result.final is None or not result.safe:
                rounds.append(_round_record(r, scale, result, None))
                record.verification(writer, float(r), rounds[-1])
                stop = f"round {r}: no plan with a clear tube at covariance scale {scale:.3g}"
                break
            v, result = verify(result, may_stop=r < last_round, scale=scale)
            if not wants_another_round(v):
                v = kept(v, result)
            rounds.append(_round_record(r, scale, result, v))
            record.verification(writer, float(r), rounds[-1])
            if better(v, best):
                best, best_result, best_round = v, result, r
            if not wants_another_round(v):
                stop = (f"round {r}: verified SAFE" if v.word == "SAFE"
                        else f"round {r}: the Monte Carlo shows no collision to plan around")
                break
        else:
            stop = f"verification round limit ({s.planner.verification_rounds})"
    if best is not None and best.mc is not None and best.mc.was_stopped:
        # the plan returned had its Monte Carlo stopped early (a later round was planned but none
        # did better): its verdict rests on the full campaign, whose first runs are the ones done
        best, best_result = verify(best_result)
        rounds[best_round] = {**_round_record(best_round, rounds[best_round]["covariance_scale"], best_result, best),
                              "mc_completed": True}
        stop += f"; round {best_round}'s plan, the best, had its Monte Carlo completed"
    best = kept(best, best_result)
    out.stage_seconds["verification"] = time.perf_counter() - t0 - sum(
        sec for k, sec in out.stage_seconds.items() if k.startswith("replan round"))
    if best_result is not None:
        out.replan = best_result
        out.extra["replan"] = replan_summary(best_result)
        if best_result.final is not None:
            f = best_result.final
            out.extra["scan_replanned"] = record.scan_payload(f.scan, record.ground_of(f.tube, f.desired, ground_level(s)))
    hook.end("verify")
    out.verification = best
    if best is not None and best.mc is not None and best_result is not None and best_result.final is not None \
            and not best.mc_reused:
        out.verification_mc = best.mc  # the replanned plan's own Monte Carlo (its figure)
        f = best_result.final
        if best.mc.t.shape == f.lc.t.shape:
            out.verification_methods = propagation_comparison(ev, f.nominal, f.lc, best.mc)
            out.extra["propagation_comparison_replanned"] = record.propagation_comparison_payload(
                prep, out.verification_methods, "replanned")
            record.propagation_comparison(writer, float(best.mc.t[-1]), out.extra["propagation_comparison_replanned"])
    from .summary import verification_summary

    out.extra.update(verification_summary(best, rounds, stop))
    record.verification(writer, float(len(rounds)), {
        "final": True, "verdict": out.extra["verdict"], "verdict_reasons": out.extra["verdict_reasons"],
        "verification": out.extra["verification"], "verification_rounds": out.extra["verification_rounds"]})


def _round_record(r: int, scale: float, result, v) -> dict:
    """One verification round as plain JSON (for /sutm/verification and the summary)."""
    from .summary import verification_block

    d = {"round": r, "covariance_scale": float(scale)}
    if result is not None:
        d["replan"] = {"reason": result.reason, "tube_clear": bool(result.safe),
                       "length_m": float(result.length),
                       "outer_iterations": len(result.iterations),
                       "waypoints": result.final.waypoints.tolist() if result.final is not None else None}
    if v is not None:
        d.update(verification_block(v))
    else:
        d["verdict"] = None
    return d


def replan_problem(prep: PreparedRun, tube=None) -> ReplanProblem:
    """The replanning inputs from a scenario: declared start/goal and altitude, bounds, settings.
    (`tube` is unused; kept so existing callers keep working.)"""
    s = prep.scenario
    if s.plan.altitude is None:
        raise StageError("replan", "replanning needs a constant-altitude plan ([x, y] waypoints with plan.altitude)")
    wp = waypoints_3d(s)
    if s.planner.bounds is not None:
        (x0, x1), (y0, y1) = s.planner.bounds
    else:
        pts = np.vstack([wp[:, :2]] + [p.footprint for p in prep.obstacles.prisms])
        lo, hi = pts.min(axis=0) - 50.0, pts.max(axis=0) + 50.0
        (x0, y0), (x1, y1) = lo, hi
    return ReplanProblem(start=wp[0, :2], goal=wp[-1, :2], altitude=float(s.plan.altitude),
                         bounds=((float(x0), float(x1)), (float(y0), float(y1))),
                         settings=replan_settings(s), seed=prep.seed)


def replan_settings(s: ScenarioFile) -> ReplanSettings:
    """The scenario's planner.* fields over the ReplanSettings defaults (the buffer policy is not a
    scenario field)."""
    p = s.planner
    return ReplanSettings(algorithm=p.algorithm, initial_buffer=p.initial_buffer,
                          outer_iterations=p.outer_iterations, n_max=p.n_max, n_conv=p.n_conv, tol=p.tol, step=p.step)


def trajectory_builder(prep: PreparedRun):
    """2-D path -> desired trajectory at the declared altitude, at planner.speed (default: the
    declared plan's mean ground speed), with the replanner's corners (`scenario.build.corner_builder`:
    fixed-wing fillet arcs, quadrotor windows widened to vehicle.max_acceleration)."""
    s = prep.scenario
    if s.plan.altitude is None:
        raise StageError("replan", "replanning needs a constant-altitude plan ([x, y] waypoints with plan.altitude)")
    return corner_builder(s, float(s.planner.speed or mean_speed(s)))


def replan_summary(result) -> dict:
    d = {"safe": result.safe, "reason": result.reason, "outer_iterations": len(result.iterations),
         "length_m": result.length, "seconds": result.seconds,
         "buffers_m": [it.buffers.tolist() for it in result.iterations]}
    if result.final is not None:
        d["waypoints"] = result.final.waypoints.tolist()
    return d


def check_every(prep: PreparedRun) -> int:
    """The tube check interval in LC steps (scan.check_interval / lc_dt, at least 1)."""
    ci = prep.scenario.scan.check_interval
    return 1 if ci is None else max(1, int(round(ci / prep.grid.lc_dt)))


def tube_and_scan(prep: PreparedRun, nominal: NominalResult, lc: LCResult):
    """Stages tube and scan on one propagated flight (the run's evaluator)."""
    ev = plan_evaluator(prep)
    tube = ev.tube(nominal, lc)
    return tube, ev.scan(tube, prep.obstacles)


# --- progress: run_stages reports each stage's start and end to options.progress (pipeline/progress.py)
def _progress_hook(options: RunOptions):
    """The run's stage-progress hook (`progress.StageProgress`); a silent one when none is given."""
    from .progress import NULL

    return options.progress if options.progress is not None else NULL


def _counting(ev, advance, total: int):
    """The evaluator, counting the replanner's outer iterations (one `evaluate` each) for `advance`."""
    if advance is None:
        return ev
    from .progress import CountingEvaluator

    return CountingEvaluator(ev, lambda n: advance(min(n, total), total))


def default_out_dir(s: ScenarioFile) -> Path:
    return Path("runs") / s.name


def run(prep: PreparedRun, options: RunOptions) -> dict:
    """Run all stages and commit DIR's files as one set (`pipeline/output_set.py`); return the summary.

    The set: `<name>.mcap`, `summary.json`, `<name>_mc_vs_lc.png` (with Monte Carlo and figures),
    `<name>_replanned.yaml` (when a repaired plan exists). Until every file is complete and
    fsynced the earlier set stays current. A StageError keeps the partial MCAP as
    `DIR/<name>.failed.mcap` (exc.failed_mcap) and leaves the current set alone. OS errors while
    writing (disk full...) raise OutputWriteError: nothing is committed and no partial file stays.
    """
    from .output_set import OutputSet, OutputWriteError

    out_dir = Path(options.out_dir) if options.out_dir is not None else default_out_dir(prep.scenario)
    name = prep.scenario.name
    try:
        with OutputSet(out_dir) as outset:
            return _run_into(prep, options, outset, name)
    except OSError as exc:
        where = f" ({one_line(exc.filename, 200)})" if getattr(exc, "filename", None) else ""
        raise OutputWriteError(f"{one_line(out_dir, 300)}: cannot write the run's output: "
                               f"{one_line(exc.strerror or exc)}{where}; no output file was changed") from None


def _run_into(prep: PreparedRun, options: RunOptions, outset, name: str) -> dict:
    mcap_path = outset.final(f"{name}.mcap")
    with RunWriter(outset.staged(f"{name}.mcap"), staged=True) as writer:
        out = RunOutputs()
        try:
            run_stages(prep, writer, options, out)
        except StageError as exc:
            # keep what the earlier stages produced: a complete file that records the fault,
            # under a name that cannot be taken for the current run's
            summary = summarize(prep, out, outset.final(f"{name}.failed.mcap"))
            summary["verdict"] = "ERROR"
            summary["error"] = {"stage": exc.stage, "message": str(exc)}
            summary["verdict_reasons"] = [{"code": "stage_error", "message": f"a stage failed: {exc}"}]
            record.flight_scene(writer, prep, out)  # what the earlier stages produced
            writer.write("/sutm/error", 0.0, summary["error"], "sutm.Error")
            record.summary(writer, summary)
            writer.close()
            exc.failed_mcap = outset.keep_failed(f"{name}.mcap", f"{name}.failed.mcap")
            raise
        summary = summarize(prep, out, mcap_path)
        if options.figures and (out.mc is not None or getattr(out, "verification_mc", None) is not None):
            from .figures import write_figures  # the declared plan's and (with its MC) the replanned plan's

            hook = _progress_hook(options)
            hook.start("figures")
            summary.update(write_figures(outset, name, prep.model, out, prep.scenario.beta))
            hook.end("figures")
        if out.replan is not None and out.replan.final is not None:
            plan = f"{name}_replanned.yaml"
            write_bytes_new(outset.staged(plan), replanned_scenario_yaml(prep, out.replan).encode())
            summary["replanned_scenario"] = str(outset.final(plan))
        from .utm.record_intent import export_intent  # F3548 intent for runs with an origin

        intent_path = export_intent(writer, prep, out, outset)
        if intent_path is not None:
            summary["intent"] = intent_path
        record.summary(writer, summary)
    write_bytes_new(outset.staged("summary.json"), json_bytes(summary))
    outset.commit()
    return summary


def remove_stale_partials(out_dir: Path) -> None:
    """Delete what dead runs left for `out_dir` (staging siblings, old-version temporaries).

    Only safe under the directory's lock: `OutputSet` calls the same cleanup after locking."""
    from .output_set import OutputSet

    if Path(out_dir).is_dir():
        with OutputSet(out_dir):
            pass


def replanned_scenario_yaml(prep: PreparedRun, result) -> str:
    """The scenario with its plan replaced by the repaired one: runnable with `sutm run`."""
    import yaml

    data, block, placeholder = None, None, None
    if len(prep.obstacles) > 1000:  # a large city: re-read all but the obstacle lines, keep those verbatim
        from .scenario.fast import set_aside_obstacles

        sp = set_aside_obstacles(prep.yaml_text)
        if sp is not None:
            rest, block, placeholder = sp
            data = yaml.safe_load(rest)
            if not isinstance(data, dict) or data.get("obstacles") != placeholder:
                data = block = None
    if data is None:
        data = yaml.safe_load(prep.yaml_text)
    wp = result.final.waypoints
    data["name"] = f"{prep.scenario.name}_replanned"
    data["plan"] = {k: v for k, v in data["plan"].items()
                    if k in ("blend_time", "start_at_rest", "end_at_rest", "start_time")}
    if isinstance(data.get("buildings"), dict):  # issue 16: the GeoJSON path was relative to the source
        data["buildings"]["geojson"] = str((Path(prep.source).parent / data["buildings"]["geojson"]).resolve())
    data["plan"]["corners"] = "planner"  # the corners the verified trajectory flew (`desired_for`)
    data["plan"]["altitude"] = float(wp[0, 2])
    data["plan"]["waypoints"] = [[round(float(x), 4), round(float(y), 4)] for x, y in wp[:, :2]]
    lengths = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    data["plan"]["speed"] = float(np.sum(lengths) / (result.final.desired.corner_times[-1]
                                                      - result.final.desired.corner_times[0]))
    header = (f"# Replanned by sutm from {prep.source}: {result.reason}; tube "
              f"{'clear' if result.safe else 'NOT clear'}; length {result.length:.2f} m.\n")
    text = yaml.safe_dump(data, sort_keys=False)
    if block is not None:
        key = f"obstacles: {placeholder}\n"
        if text.count(key) != 1:
            raise RuntimeError("replanned scenario: the obstacle placeholder was not written once")
        text = text.replace(key, "obstacles:\n" + "\n".join(block) + "\n")
    return header + text
