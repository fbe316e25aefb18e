"""Stage `replan`: chance-constrained replanning, the paper's Algorithm 3 (section 3.3).

Informed RRT* plans a 2-D path at the flight altitude around the obstacles grown by per-obstacle
buffers b_i [m]. Between outer iterations the best path becomes a smooth desired trajectory at
the plan's speed and altitude; nominal simulation, LC, the tube and the scan give the signed
clearance d_i of every obstacle (how far it may grow before the beta-tube touches it), and each
buffer is updated b_i <- b_i - d_i + margin when it must grow (d_i < margin), and relaxed by only
`shrink_factor` of that step when it may shrink: the path moves between outer iterations (a new
tree, a corner cut differently by the blend), and a damped shrink stops the buffers from
oscillating around the touching size. A buffer that grows deletes the tree nodes and edges
it swallows (CleanupNodes) and the tree regrows until the stranded branches reconnect or are
pruned (Regrow). The loop stops when the tube is clear of every true obstacle and no buffer moved
by more than `buffer_tol`, or after M outer iterations. The final plan is re-verified by the same
scan, against every obstacle in 3-D, and reported UNSAFE if it is not clear: never otherwise.

Only obstacles whose vertical extent meets the altitude band widened by the tube's vertical
semi-axis enter the 2-D planner; the verification scans all of them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .geometry import ObstacleSet, Prism
from .lc import LCResult, propagate_covariance
from .models import VehicleModel
from .nominal import NominalResult, TimeGrid, simulate_nominal
from .planner import InformedRRTStar
from .scan import ScanResult, scan_tube
from .trajectory import DesiredTrajectory, build_desired_trajectory, corner_times_from_speed
from .tube import TubeResult, compute_tube


@dataclass(frozen=True)
class ReplanProblem:
    """Everything the replanner needs. Positions [m], speed [m/s], times [s]; z up."""

    model: VehicleModel
    params: np.ndarray
    P0: np.ndarray
    obstacles: ObstacleSet
    start: np.ndarray  # (2,)
    goal: np.ndarray  # (2,)
    altitude: float
    speed: float
    blend_time: float
    start_at_rest: bool
    end_at_rest: bool
    dt: float
    lc_substeps: int
    beta: float
    check_every: int
    bounds: tuple[tuple[float, float], tuple[float, float]]  # ((x_min, y_min), (x_max, y_max))
    initial_buffer: float = 5.0
    outer_iterations: int = 8
    n_max: int = 3000
    n_conv: int = 300
    tol: float = 1e-3
    step: float = 25.0
    buffer_margin: float = 0.1
    buffer_tol: float = 0.1
    shrink_factor: float = 0.5
    seed: int = 0


@dataclass(frozen=True)
class FlightCheck:
    """One propagated and scanned candidate plan."""

    waypoints: np.ndarray  # (P, 3)
    desired: DesiredTrajectory
    nominal: NominalResult
    lc: LCResult
    tube: TubeResult
    scan: ScanResult  # against the planner's obstacles (index map below)


@dataclass(frozen=True)
class OuterIteration:
    """What one outer iteration of Algorithm 3 produced (for the MCAP and the viewer)."""

    m: int
    buffers: np.ndarray  # (N_planner,) buffers used by this iteration's inner loop [m]
    buffered_footprints: list
    path: np.ndarray  # (P, 2)
    cost: float
    tree_edges: np.ndarray  # (E, 2, 2)
    inner_iterations: int
    inner_reason: str
    check: FlightCheck | None
    clearance: np.ndarray  # (N_planner,) [m]
    seconds: float


@dataclass(frozen=True)
class ReplanResult:
    """Final plan and the evolution that led to it.

    planner_obstacles: indices (into the scenario's obstacles) of those the 2-D planner saw.
    final: the final plan checked against ALL obstacles; safe is its verdict.
    """

    iterations: list[OuterIteration]
    planner_obstacles: np.ndarray
    final: FlightCheck | None
    safe: bool
    reason: str
    length: float
    chosen_iteration: int = 0  # m of the outer iteration whose path is the final plan
    seconds: float = 0.0
    info: dict = field(default_factory=dict)


def _grid_for(duration: float, p: ReplanProblem) -> TimeGrid:
    return TimeGrid.covering(duration, p.dt, p.lc_substeps)


def check_path(path2d: np.ndarray, p: ReplanProblem, obstacles: ObstacleSet) -> FlightCheck:
    """Turn a 2-D path into a desired trajectory at the plan's altitude and speed; propagate; scan."""
    path2d = np.asarray(path2d, float)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(path2d, axis=0), axis=1) > 1e-6])
    path2d = path2d[keep]  # the tree can hold coincident consecutive nodes: zero-length legs
    wp = np.column_stack([path2d, np.full(len(path2d), p.altitude)])
    desired = build_desired_trajectory(wp, corner_times_from_speed(wp, p.speed), p.blend_time,
                                       p.start_at_rest, p.end_at_rest)
    grid = _grid_for(desired.t_end - desired.t_start, p)
    nominal = simulate_nominal(p.model, p.params, desired, grid)
    lc = propagate_covariance(p.model, p.params, nominal, p.P0)
    pos = nominal.x[:, list(p.model.position_index)]
    tube = compute_tube(lc.t, pos, lc.position_cov, p.beta, check_every=p.check_every)
    return FlightCheck(wp, desired, nominal, lc, tube, scan_tube(tube, obstacles))


def relevant_obstacles(obstacles: ObstacleSet, altitude: float, half_band: float) -> np.ndarray:
    """Indices of obstacles whose [z_min, z_max] meets [altitude - half_band, altitude + half_band]."""
    return np.array([i for i, pr in enumerate(obstacles.prisms)
                     if pr.z_max >= altitude - half_band and pr.z_min <= altitude + half_band], dtype=int)


def replan(p: ReplanProblem, vertical_half_band: float) -> ReplanResult:
    """Algorithm 3. `vertical_half_band` [m]: the tube's vertical semi-axis (from the declared
    plan's tube), used to decide which obstacles exist at the flight altitude."""
    t_start = time.perf_counter()
    idx = relevant_obstacles(p.obstacles, p.altitude, vertical_half_band)
    prisms: tuple[Prism, ...] = tuple(p.obstacles.prisms[i] for i in idx)
    planner_set = ObstacleSet(prisms=prisms)
    (x0, x1), (y0, y1) = p.bounds
    planner = InformedRRTStar(p.start, p.goal, ((x0, y0), (x1, y1)), [pr.footprint for pr in prisms],
                              np.zeros(len(prisms)), seed=p.seed, step=p.step)
    # an obstacle near the start or goal cannot take the full initial buffer (it would swallow them)
    buffers = np.minimum(p.initial_buffer, planner.max_buffers())
    planner.set_buffers(buffers)
    iterations: list[OuterIteration] = []
    reason = "outer iteration limit"
    last_check: FlightCheck | None = None
    best_safe: FlightCheck | None = None
    best_safe_len = np.inf
    best_safe_m = last_m = 0
    for m in range(1, p.outer_iterations + 1):
        t0 = time.perf_counter()
        rep = planner.run(max_iter=p.n_max, tol=p.tol, n_conv=p.n_conv)
        path = planner.best_path()
        if path is None:
            # no path yet around the current buffers: keep searching (up to 4x the budget)
            rep = planner.run(max_iter=3 * p.n_max)
            path = planner.best_path()
        if path is None:
            iterations.append(OuterIteration(m, buffers.copy(), planner.buffered_polygons(), np.zeros((0, 2)),
                                             float("inf"), planner.tree_edges(), rep.iterations, rep.reason,
                                             None, np.full(len(prisms), np.nan), time.perf_counter() - t0))
            reason = "no path around the buffered obstacles"
            break
        check = check_path(np.asarray(path), p, planner_set)
        last_check, last_m = check, m
        if check.scan.safe and planner.c_best < best_safe_len:
            best_safe, best_safe_len, best_safe_m = check, float(planner.c_best), m
        d = np.where(np.isfinite(check.scan.clearance), check.scan.clearance, np.inf)
        iterations.append(OuterIteration(m, buffers.copy(), planner.buffered_polygons(), np.asarray(path),
                                         float(planner.c_best), planner.tree_edges(), rep.iterations, rep.reason,
                                         check, d, time.perf_counter() - t0))
        step = p.buffer_margin - d
        step = np.where(step < 0.0, p.shrink_factor * step, step)
        new_buffers = np.clip(buffers + step, 0.0, planner.max_buffers())
        moved = np.abs(new_buffers - buffers)
        if check.scan.safe and np.all(moved <= p.buffer_tol):
            reason = "converged: tube clear and buffers settled"
            break
        if m == p.outer_iterations:
            break
        planner.set_buffers(new_buffers)
        if np.any(new_buffers > buffers):
            planner.regrow()
        buffers = new_buffers

    final = None
    safe = False
    length = float("inf")
    chosen, chosen_m = last_check, last_m
    if last_check is not None and not last_check.scan.safe and best_safe is not None:
        chosen, chosen_m = best_safe, best_safe_m  # the last path touched an obstacle: fall back to the shortest clear one
        reason += "; returning the shortest clear plan of an earlier iteration"
    if chosen is not None:
        # the final plan re-verified against every obstacle, whatever the planner saw
        final = check_path(chosen.waypoints[:, :2], p, p.obstacles)
        safe = bool(final.scan.safe)
        length = float(np.sum(np.linalg.norm(np.diff(final.waypoints[:, :2], axis=0), axis=1)))
        if not safe and reason.startswith("converged"):
            reason = "tube touches an obstacle outside the planner's altitude band"
    return ReplanResult(iterations=iterations, planner_obstacles=idx, final=final, safe=safe, reason=reason,
                        length=length, chosen_iteration=chosen_m, seconds=time.perf_counter() - t_start)
