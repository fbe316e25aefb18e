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
from sutm.stages.trajectory import DesiredTrajectory, build_desired_trajectory

from . import record
from .mcap_io import RunWriter, write_json_atomic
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
    extra: dict = field(default_factory=dict)
    stage_seconds: dict = field(default_factory=dict)


def desired_for(s: ScenarioFile) -> DesiredTrajectory:
    start_rest = s.plan.start_at_rest if s.plan.start_at_rest is not None else s.vehicle.type == "quadrotor"
    end_rest = s.plan.end_at_rest if s.plan.end_at_rest is not None else s.vehicle.type == "quadrotor"
    return build_desired_trajectory(waypoints_3d(s), corner_times(s), s.plan.blend_time, start_rest, end_rest)


def initial_covariance(s: ScenarioFile, model: VehicleModel, params: np.ndarray, x0: np.ndarray,
                       ref0: np.ndarray) -> np.ndarray:
    """Diagonal P0 from initial.std; optionally the gust filters' stationary covariance."""
    P0 = np.zeros((model.n_state, model.n_state))
    for name, std in s.initial.std.items():
        i = model.state_names.index(name)
        P0[i, i] = std * std
    if s.initial.stationary_gusts:
        idx = np.array([i for i, n in enumerate(model.state_names) if n.startswith("eta")])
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


def run_stages(prep: PreparedRun, writer: RunWriter, options: RunOptions) -> RunOutputs:
    out = RunOutputs()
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
    return out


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
    return summary


def default_out_dir(s: ScenarioFile) -> Path:
    return Path("runs") / s.name


def run(prep: PreparedRun, options: RunOptions) -> dict:
    """Run all stages, write DIR/<name>.mcap and DIR/summary.json atomically; return the summary."""
    out_dir = Path(options.out_dir) if options.out_dir is not None else default_out_dir(prep.scenario)
    mcap_path = out_dir / f"{prep.scenario.name}.mcap"
    with RunWriter(mcap_path) as writer:
        out = run_stages(prep, writer, options)
        summary = summarize(prep, out, mcap_path)
        record.summary(writer, summary)
    write_json_atomic(out_dir / "summary.json", summary)
    return summary
