"""Run a scenario through the stages and record every output.

load scenario -> nominal -> lc -> (mc) -> (tube, scan) -> (replan); data flows forward once. Stages
are pure functions in `sutm.stages`; this module owns I/O: it prepares the typed stage inputs,
times each stage, streams the outputs into the run's MCAP file and writes summary.json.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sutm.stages.checks import NumericalFault, check_finite
from sutm.stages.evaluate import PlanEvaluator
from sutm.stages.lc import LCResult
from sutm.stages.nominal import NominalResult
from sutm.stages.replan import LevelTrajectoryBuilder, ReplanProblem, ReplanSettings, replan

from . import record
from .mcap_io import RunWriter, json_bytes, write_bytes_new
from .runfile import one_line
from .scenario import ScenarioFile, corner_times, waypoints_3d
from .scenario.build import PreparedRun, desired_for, initial_covariance, prepare  # noqa: F401 - moved there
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
    progress: bool = False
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
    extra: dict = field(default_factory=dict)
    stage_seconds: dict = field(default_factory=dict)


def plan_evaluator(prep: PreparedRun) -> PlanEvaluator:
    """The run's plan evaluator: its vehicle, P0, time grid, beta and check interval."""
    return PlanEvaluator(model=prep.model, params=prep.params, P0=prep.P0, dt=prep.grid.dt,
                         lc_substeps=prep.grid.lc_substeps, beta=prep.scenario.beta, check_every=check_every(prep))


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

    t0 = time.perf_counter()
    nominal = ev.simulate(prep.desired, prep.grid)
    out.stage_seconds["nominal"] = time.perf_counter() - t0
    out.nominal = nominal
    record.nominal(writer, prep, nominal)

    t0 = time.perf_counter()
    lc = ev.propagate(nominal)
    out.stage_seconds["lc"] = time.perf_counter() - t0
    out.lc = lc
    record.lc(writer, prep, lc)
    record.scene_static(writer, prep, nominal)

    s = prep.scenario
    runs = s.monte_carlo.runs if options.mc_runs is None else options.mc_runs
    if runs >= 2 and not options.no_mc:
        from sutm.stages.mc import compare_with_lc, run_monte_carlo

        t0 = time.perf_counter()
        mcr = run_monte_carlo(prep.model, prep.params, nominal, prep.P0, prep.obstacles, runs, prep.seed,
                              s.monte_carlo.keep_samples, progress=_progress_bar("mc") if options.progress else None)
        out.stage_seconds["mc"] = time.perf_counter() - t0
        _check_finite("mc", mcr.t, mcr.cov, "the Monte Carlo covariance")
        comparison = compare_with_lc(mcr, lc)
        out.mc, out.mc_comparison = mcr, comparison
        record.mc(writer, prep, mcr, comparison)
        out.extra["monte_carlo"] = record.mc_summary(mcr, comparison)

    t0 = time.perf_counter()
    tube = ev.tube(nominal, lc)
    scan = ev.scan(tube, prep.obstacles)
    out.stage_seconds["tube+scan"] = time.perf_counter() - t0
    out.tube, out.scan = tube, scan
    record.tube_and_scan(writer, prep, tube, scan)
    out.extra["scan"] = record.scan_payload(scan)
    out.extra["verdict"] = "SAFE" if scan.safe else "UNSAFE"
    out.extra["declared_plan_verdict"] = out.extra["verdict"]

    if not scan.safe and s.planner.enabled and not options.no_replan:
        t0 = time.perf_counter()
        problem = replan_problem(prep, tube)
        try:
            result = replan(problem, ev, trajectory_builder(prep), prep.obstacles,
                            vertical_half_band=float(tube.semi_axes.max(initial=0.0)))
        except ValueError as exc:
            raise StageError("replan", str(exc)) from None
        out.stage_seconds["replan"] = time.perf_counter() - t0
        out.replan = result
        record.replan(writer, prep, result)
        out.extra["replan"] = replan_summary(result)
        if result.final is not None:
            out.extra["verdict"] = "SAFE" if result.safe else "UNSAFE"
            out.extra["scan_replanned"] = record.scan_payload(result.final.scan)
        else:
            out.extra["verdict"] = "UNSAFE"
    record.flight_scene(writer, prep, out)
    return out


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


def trajectory_builder(prep: PreparedRun) -> LevelTrajectoryBuilder:
    """2-D path -> desired trajectory at the declared altitude, at planner.speed (default: the
    declared plan's mean ground speed), with the declared blend and rest conditions."""
    s = prep.scenario
    if s.plan.altitude is None:
        raise StageError("replan", "replanning needs a constant-altitude plan ([x, y] waypoints with plan.altitude)")
    wp = waypoints_3d(s)
    length = float(np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1)))
    duration = float(corner_times(s)[-1] - corner_times(s)[0])
    speed = s.planner.speed or length / duration
    desired = prep.desired
    start_rest = bool(np.allclose(desired.v_before, 0.0))
    end_rest = bool(np.allclose(desired.v_before + desired.dv.sum(axis=0), 0.0))
    return LevelTrajectoryBuilder(altitude=float(s.plan.altitude), speed=float(speed), blend_time=s.plan.blend_time,
                                  start_at_rest=start_rest, end_at_rest=end_rest)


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


def _progress_bar(label: str):
    import sys

    def show(done: int, total: int) -> None:
        frac = done / max(total, 1)
        bar = "#" * int(30 * frac)
        sys.stderr.write(f"\r  {label} [{bar:<30}] {done}/{total} runs")
        if done >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show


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
            record.flight_scene(writer, prep, out)  # what the earlier stages produced
            writer.write("/sutm/error", 0.0, summary["error"], "sutm.Error")
            record.summary(writer, summary)
            writer.close()
            exc.failed_mcap = outset.keep_failed(f"{name}.mcap", f"{name}.failed.mcap")
            raise
        summary = summarize(prep, out, mcap_path)
        if out.mc is not None and options.figures:
            from .figures import plot_mc_vs_lc

            png = f"{name}_mc_vs_lc.png"
            plot_mc_vs_lc(outset.staged(png), out.nominal, out.lc, out.mc, out.mc_comparison,
                          f"{name}: LC vs Monte Carlo ({out.mc.runs} runs)")
            summary["mc_figure"] = str(outset.final(png))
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

    data = yaml.safe_load(prep.yaml_text)
    wp = result.final.waypoints
    data["name"] = f"{prep.scenario.name}_replanned"
    data["plan"] = {k: v for k, v in data["plan"].items()
                    if k in ("blend_time", "start_at_rest", "end_at_rest", "start_time")}
    if isinstance(data.get("buildings"), dict):  # issue 16: the GeoJSON path was relative to the source
        data["buildings"]["geojson"] = str((Path(prep.source).parent / data["buildings"]["geojson"]).resolve())
    data["plan"]["altitude"] = float(wp[0, 2])
    data["plan"]["waypoints"] = [[round(float(x), 4), round(float(y), 4)] for x, y in wp[:, :2]]
    lengths = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    data["plan"]["speed"] = float(np.sum(lengths) / (result.final.desired.corner_times[-1]
                                                      - result.final.desired.corner_times[0]))
    header = (f"# Replanned by sutm from {prep.source}: {result.reason}; verdict "
              f"{'SAFE' if result.safe else 'UNSAFE'}; length {result.length:.2f} m.\n")
    return header + yaml.safe_dump(data, sort_keys=False)
