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
import scipy.linalg

from sutm.stages.geometry import ObstacleSet
from sutm.stages.lc import LCResult, propagate_covariance
from sutm.stages.models import MODELS, VehicleModel
from sutm.stages.nominal import NominalResult, TimeGrid, simulate_nominal
from sutm.stages.replan import replan
from sutm.stages.trajectory import DesiredTrajectory, build_desired_trajectory

from . import record
from .mcap_io import RunWriter, write_json_atomic, write_text_atomic
from .scenario import ScenarioFile, corner_times, model_params, obstacle_set, waypoints_3d


class StageError(Exception):
    """A numerical fault inside a stage: names the stage, the time and the cause."""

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


@dataclass(frozen=True)
class PreparedRun:
    """Typed inputs of all stages, derived from a validated scenario."""

    scenario: ScenarioFile
    yaml_text: str
    source: str
    model: VehicleModel
    params: np.ndarray
    desired: DesiredTrajectory
    grid: TimeGrid
    P0: np.ndarray
    obstacles: ObstacleSet
    seed: int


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


def desired_for(s: ScenarioFile) -> DesiredTrajectory:
    rest = MODELS[s.vehicle.type].rest_default
    start_rest = s.plan.start_at_rest if s.plan.start_at_rest is not None else rest
    end_rest = s.plan.end_at_rest if s.plan.end_at_rest is not None else rest
    return build_desired_trajectory(waypoints_3d(s), corner_times(s), s.plan.blend_time, start_rest, end_rest)


def initial_covariance(s: ScenarioFile, model: VehicleModel, params: np.ndarray, x0: np.ndarray,
                       ref0: np.ndarray) -> np.ndarray:
    """Diagonal P0 from initial.std; optionally the gust filters' stationary covariance."""
    P0 = np.zeros((model.n_state, model.n_state))
    for name, std in s.initial.std.items():
        i = model.state_names.index(name)
        P0[i, i] = std * std
    if s.initial.stationary_gusts:
        idx = np.array(model.gust_index)
        A, B = model.jacobians(x0, ref0, params)
        Ag = A[np.ix_(idx, idx)]
        Bg = B[idx]
        P0[np.ix_(idx, idx)] = scipy.linalg.solve_continuous_lyapunov(Ag, -Bg @ Bg.T)
    return P0


def prepare(s: ScenarioFile, yaml_text: str, source: str, seed: int | None = None) -> PreparedRun:
    model = MODELS[s.vehicle.type]
    params = model_params(s)
    desired = desired_for(s)
    substeps = int(round(s.time.lc_dt / s.time.dt))
    grid = TimeGrid.covering(desired.t_end - desired.t_start, s.time.dt, substeps)
    ref0 = desired.sample(np.array([0.0]))[0]
    x0 = model.initial_state(ref0, params)
    P0 = initial_covariance(s, model, params, x0, ref0)
    return PreparedRun(scenario=s, yaml_text=yaml_text, source=source, model=model, params=params,
                       desired=desired, grid=grid, P0=P0, obstacles=obstacle_set(s),
                       seed=s.seed if seed is None else seed)


def _check_finite(stage: str, t: np.ndarray, values: np.ndarray, what: str) -> None:
    bad = ~np.all(np.isfinite(values.reshape(len(t), -1)), axis=1)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise StageError(stage, f"{what} became NaN/inf at t = {t[k]:.3f} s")


def _check_psd(t: np.ndarray, P: np.ndarray) -> None:
    """P is symmetric by construction. RK4 is not positivity-preserving: directions that P0 and
    B_n B_n^T leave (nearly) empty can show negative eigenvalues at the level of the truncation
    error (measured: 2e-4 of the largest eigenvalue in the fixed-wing's first step), so only a
    negative eigenvalue beyond 1e-3 of the largest counts as lost definiteness."""
    ev = np.linalg.eigvalsh(P)
    scale = np.maximum(np.abs(ev).max(axis=1), 1e-300)
    bad = ev.min(axis=1) < -1e-3 * scale
    if np.any(bad):
        k = int(np.argmax(bad))
        raise StageError("lc", f"covariance lost positive semi-definiteness at t = {t[k]:.3f} s "
                               f"(eigenvalue {ev[k].min():.3e})")


def run_stages(prep: PreparedRun, writer: RunWriter, options: RunOptions, out: RunOutputs) -> RunOutputs:
    """Run the stages in order, filling `out` as they finish (so a fault keeps what came before)."""
    record.scenario(writer, prep)

    t0 = time.perf_counter()
    nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    out.stage_seconds["nominal"] = time.perf_counter() - t0
    _check_finite("nominal", nominal.t_fine, nominal.x_fine, "the nominal state")
    out.nominal = nominal
    record.nominal(writer, prep, nominal)

    t0 = time.perf_counter()
    lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
    out.stage_seconds["lc"] = time.perf_counter() - t0
    _check_finite("lc", lc.t, lc.P, "the covariance")
    _check_psd(lc.t, lc.P)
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
    try:
        tube, scan = tube_and_scan(prep, nominal, lc)
    except ValueError as exc:
        raise StageError("tube", str(exc)) from None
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
            result = replan(problem, vertical_half_band=float(tube.semi_axes.max(initial=0.0)))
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
    return out


def replan_problem(prep: PreparedRun, tube) -> "ReplanProblem":
    """The replanning inputs from a scenario: declared start/goal and altitude, plan speed."""
    from sutm.stages.replan import ReplanProblem

    s = prep.scenario
    if s.plan.altitude is None:
        raise StageError("replan", "replanning needs a constant-altitude plan ([x, y] waypoints with plan.altitude)")
    wp = waypoints_3d(s)
    length = float(np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1)))
    duration = float(corner_times(s)[-1] - corner_times(s)[0])
    speed = s.planner.speed or length / duration
    if s.planner.bounds is not None:
        (x0, x1), (y0, y1) = s.planner.bounds
    else:
        pts = np.vstack([wp[:, :2]] + [p.footprint for p in prep.obstacles.prisms])
        lo, hi = pts.min(axis=0) - 50.0, pts.max(axis=0) + 50.0
        (x0, y0), (x1, y1) = lo, hi
    desired = prep.desired
    start_rest = bool(np.allclose(desired.v_before, 0.0))
    end_rest = bool(np.allclose(desired.v_before + desired.dv.sum(axis=0), 0.0))
    return ReplanProblem(
        model=prep.model, params=prep.params, P0=prep.P0, obstacles=prep.obstacles, start=wp[0, :2],
        goal=wp[-1, :2], altitude=float(s.plan.altitude), speed=float(speed), blend_time=s.plan.blend_time,
        start_at_rest=start_rest, end_at_rest=end_rest, dt=s.time.dt, lc_substeps=prep.grid.lc_substeps,
        beta=s.beta, check_every=check_every(prep), bounds=((x0, x1), (y0, y1)),
        initial_buffer=s.planner.initial_buffer, outer_iterations=s.planner.outer_iterations,
        n_max=s.planner.n_max, n_conv=s.planner.n_conv, tol=s.planner.tol, step=s.planner.step,
        seed=prep.seed)


def replan_summary(result) -> dict:
    d = {"safe": result.safe, "reason": result.reason, "outer_iterations": len(result.iterations),
         "length_m": result.length, "seconds": result.seconds,
         "buffers_m": [it.buffers.tolist() for it in result.iterations]}
    if result.final is not None:
        d["waypoints"] = result.final.waypoints.tolist()
    return d


def check_every(prep: PreparedRun) -> int:
    ci = prep.scenario.scan.check_interval
    return 1 if ci is None else max(1, int(round(ci / prep.grid.lc_dt)))


def tube_and_scan(prep: PreparedRun, nominal: NominalResult, lc: LCResult):
    """Stages tube and scan on one propagated flight."""
    from sutm.stages.scan import scan_tube
    from sutm.stages.tube import compute_tube

    pos = nominal.x[:, list(prep.model.position_index)]
    tube = compute_tube(lc.t, pos, lc.position_cov, prep.scenario.beta, check_every=check_every(prep))
    return tube, scan_tube(tube, prep.obstacles)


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


def summarize(prep: PreparedRun, out: RunOutputs, mcap_path: Path) -> dict:
    s = prep.scenario
    summary = {
        "scenario": s.name,
        "source": prep.source,
        "vehicle": s.vehicle.type,
        "seed": prep.seed,
        "mcap": str(mcap_path),
        "duration_s": float(prep.grid.t_out[-1]),
        "stage_seconds": {k: float(v) for k, v in out.stage_seconds.items()},
        "figures": {},
    }
    if out.nominal is not None:
        err = out.nominal.x[:, :3] - out.nominal.ref[:, :3]
        summary["figures"]["nominal_max_tracking_error_m"] = float(np.linalg.norm(err, axis=1).max())
    if out.lc is not None:
        sig = np.sqrt(np.maximum(np.diagonal(out.lc.position_cov, axis1=1, axis2=2), 0.0))
        summary["figures"]["final_position_sigma_m"] = dict(zip("xyz", map(float, sig[-1])))
        summary["figures"]["max_position_sigma_m"] = dict(zip("xyz", map(float, sig.max(axis=0))))
    summary.update(out.extra)
    summary["report_lines"] = report_lines(summary)
    return summary


def _finite(v) -> bool:
    return v is not None and bool(np.isfinite(v))


def report_lines(summary: dict) -> list[list[str]]:
    """Rows for the terminal table: MC check, then what the scan found, building by building."""
    rows = []
    mc = summary.get("monte_carlo")
    if mc:
        worst = max(mc["channels"], key=lambda c: c["max_abs_rel_dev"])
        rows.append(["MC runs", f"{mc['runs']} (seed {mc['seed']})"])
        rows.append(["MC vs LC worst variance dev.", f"{100 * worst['max_abs_rel_dev']:.1f} % in {worst['channel']} "
                     f"at t = {worst['t_max']:.1f} s (95 % CI +-{100 * worst['ci_half_at_max']:.1f} %)"])
        hit = [c for c in mc["collisions"] if c["count"] > 0]
        for c in hit:
            rows.append([f"MC runs entering {c['obstacle']}", f"{100 * c['fraction']:.3f} % "
                         f"(95 % CI {100 * c['wilson95'][0]:.3f}-{100 * c['wilson95'][1]:.3f} %)"])
    scan = summary.get("scan")
    if scan:
        bad = [o for o in scan["obstacles"] if _finite(o["first_violation_t"])]
        for o in bad:
            rows.append([f"UNSAFE near {o['name']}", f"tube enters it t = {o['first_violation_t']:.1f}-"
                         f"{o['last_violation_t']:.1f} s, min c*2/c2 = {o['min_ratio']:.3f}, "
                         f"needs {-o['clearance']:.2f} m more clearance"])
        finite = [o for o in scan["obstacles"] if _finite(o["clearance"])]
        if finite and not bad:
            o = min(finite, key=lambda o: o["clearance"])
            rows.append(["closest building", f"{o['name']}: tube clears it by {o['clearance']:.2f} m "
                         f"(t = {o['clearance_t']:.1f} s)"])
    rp = summary.get("replan")
    if rp:
        rows.append(["replan", f"{rp['outer_iterations']} outer iterations, {rp['seconds']:.2f} s: {rp['reason']}"])
        rows.append(["replanned length", f"{rp['length_m']:.1f} m ({len(rp.get('waypoints', []))} waypoints)"])
        fin = summary.get("scan_replanned")
        if fin:
            bad = [o for o in fin["obstacles"] if _finite(o["first_violation_t"])]
            for o in bad:
                rows.append([f"replanned UNSAFE near {o['name']}", f"t = {o['first_violation_t']:.1f}-"
                             f"{o['last_violation_t']:.1f} s, needs {-o['clearance']:.2f} m more clearance"])
            finite = [o for o in fin["obstacles"] if _finite(o["clearance"])]
            if finite and not bad:
                o = min(finite, key=lambda o: o["clearance"])
                rows.append(["replanned closest building", f"{o['name']}: clears it by {o['clearance']:.2f} m"])
        if "replanned_scenario" in summary:
            rows.append(["replanned scenario", summary["replanned_scenario"]])
    return rows


def default_out_dir(s: ScenarioFile) -> Path:
    return Path("runs") / s.name


def run(prep: PreparedRun, options: RunOptions) -> dict:
    """Run all stages, write DIR/<name>.mcap and DIR/summary.json atomically; return the summary."""
    out_dir = Path(options.out_dir) if options.out_dir is not None else default_out_dir(prep.scenario)
    mcap_path = out_dir / f"{prep.scenario.name}.mcap"
    remove_stale_partials(out_dir)
    with RunWriter(mcap_path) as writer:
        out = RunOutputs()
        try:
            run_stages(prep, writer, options, out)
        except StageError as exc:
            # keep what the earlier stages produced: a complete file that records the fault
            summary = summarize(prep, out, mcap_path)
            summary["verdict"] = "ERROR"
            summary["error"] = {"stage": exc.stage, "message": str(exc)}
            writer.write("/sutm/error", 0.0, summary["error"], "sutm.Error", {"type": "object"})
            record.summary(writer, summary)
            writer.close()
            write_json_atomic(out_dir / "summary.json", summary)
            raise
        summary = summarize(prep, out, mcap_path)
        if out.mc is not None and options.figures:
            from .figures import plot_mc_vs_lc

            png = plot_mc_vs_lc(out_dir / f"{prep.scenario.name}_mc_vs_lc.png", out.nominal, out.lc, out.mc,
                                out.mc_comparison, f"{prep.scenario.name}: LC vs Monte Carlo ({out.mc.runs} runs)")
            summary["mc_figure"] = str(png)
        if out.replan is not None and out.replan.final is not None:
            plan_path = out_dir / f"{prep.scenario.name}_replanned.yaml"
            write_text_atomic(plan_path, replanned_scenario_yaml(prep, out.replan))
            summary["replanned_scenario"] = str(plan_path)
        record.summary(writer, summary)
    write_json_atomic(out_dir / "summary.json", summary)
    return summary


def remove_stale_partials(out_dir: Path) -> None:
    """Delete temporary files left by runs that were killed (their process no longer exists)."""
    import os

    if not out_dir.is_dir():
        return
    for path in out_dir.glob(".*.partial"):
        parts = path.name.split(".")
        pid = next((int(p[3:]) for p in parts if p.startswith("pid") and p[3:].isdigit()), None)
        if pid is None:
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            path.unlink(missing_ok=True)
        except PermissionError:
            pass


def replanned_scenario_yaml(prep: PreparedRun, result) -> str:
    """The scenario with its plan replaced by the repaired one: runnable with `sutm run`."""
    import yaml

    data = yaml.safe_load(prep.yaml_text)
    wp = result.final.waypoints
    data["name"] = f"{prep.scenario.name}_replanned"
    data["plan"] = {k: v for k, v in data["plan"].items() if k in ("blend_time", "start_at_rest", "end_at_rest")}
    data["plan"]["altitude"] = float(wp[0, 2])
    data["plan"]["waypoints"] = [[round(float(x), 4), round(float(y), 4)] for x, y in wp[:, :2]]
    lengths = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    data["plan"]["speed"] = float(np.sum(lengths) / (result.final.desired.corner_times[-1]
                                                      - result.final.desired.corner_times[0]))
    header = (f"# Replanned by sutm from {prep.source}: {result.reason}; verdict "
              f"{'SAFE' if result.safe else 'UNSAFE'}; length {result.length:.2f} m.\n")
    return header + yaml.safe_dump(data, sort_keys=False)
