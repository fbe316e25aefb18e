"""Stage `replan`: chance-constrained replanning, the paper's Algorithm 3 (section 3.3).

A planner (informed RRT* by default) plans a 2-D path at the flight altitude around the
obstacles grown by per-obstacle buffers b_i [m]. Between outer iterations the best path becomes a smooth desired trajectory at
the plan's speed and altitude; nominal simulation, LC, the tube and the scan give the signed
clearance d_i of every obstacle (how far it may grow before the beta-tube touches it), and each
buffer is updated b_i <- b_i - d_i + margin when it must grow (d_i < margin), and relaxed by only
`shrink_factor` of that step when it may shrink: the path moves between outer iterations (a new
tree, a corner cut differently by the blend), and a damped shrink stops the buffers from
oscillating around the touching size. When the same path comes back unsafe (a growth that did not
reach it: the path passes that obstacle farther out than its buffer), the growing buffers are grown
from the path's own distance to the obstacle instead. A buffer released by a shrink while the path
went round its obstacle another way (clearance larger than the buffer), that must then grow again,
keeps its earlier growth as a floor: otherwise the loop cycles between routes. A buffer that grows deletes the tree nodes and edges
it swallows (CleanupNodes) and the tree regrows until the stranded branches reconnect or are
pruned (Regrow). The loop stops when the tube is clear of every true obstacle and no buffer moved
by more than `buffer_tol`, or when the tube is clear and the path is exactly the previous
iteration's after two successive shrink-only buffer updates (the planner's path moves in jumps: shrinking further only
cycles between a clear path and a too-close shortcut), or after M outer iterations. The final plan's tube is re-scanned
against every obstacle in 3-D, and reported UNSAFE if it is not clear: never otherwise.

Seams: the planner is any `planner.Planner` (`settings.algorithm`: informed RRT* or the exact
visibility graph); candidate plans are propagated and scanned by an `Evaluator`
(`evaluate.PlanEvaluator` in a run), so this module never imports nominal, LC, tube or scan.

Only obstacles whose vertical extent meets the altitude band widened by the tube's vertical
semi-axis enter the 2-D planner; the verification scans all of them.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Protocol

import numpy as np

from .geometry import ObstacleSet, Prism
from .planner import PLANNER_NAMES, Termination, make_planner, path_length
from .trajectory import (DesiredTrajectory, build_acceleration_limited_trajectory,
                         build_desired_trajectory, build_filleted_trajectory, corner_times_from_speed,
                         distance_to_polyline)

if TYPE_CHECKING:  # types only: replan reaches nominal/LC/tube/scan solely through the evaluator
    from .evaluate import FlightCheck
    from .scan import ScanResult
    from .tube import TubeResult


@dataclass(frozen=True)
class ReplanSettings:
    """Every replanning default, in ONE place (the scenario schema's planner.* defaults read these).

    algorithm: planner name (`planner.PLANNER_NAMES`); initial_buffer [m] every obstacle's first
    buffer; outer_iterations M of Algorithm 3; n_max inner iterations per outer iteration; n_conv
    and tol the inner convergence rule (relative cost change over n_conv iterations); step [m]
    RRT* steer length. Buffer policy: buffer_margin [m] clearance the update aims at, buffer_tol [m]
    the largest buffer move still counted as settled, shrink_factor the damping of a shrink; no buffer
    is smaller than the candidate's path offset near its obstacle (`path_offsets`: how far the nominal
    departs from the planned polyline there, fillets or blends plus tracking error). tracking_bound [m]: the largest nominal
    tracking error |r - r_des| accepted for the final plan (reported in `ReplanResult.info`).
    corridor [m]: the planning corridor's half-width around the declared plan (`corridor_for`):
    the planner samples in the declared plan's bounding box grown by it (within the bounds) and
    sees only the obstacles near that box; it doubles while no path is found, up to the bounds.
    250 m holds every bundled scenario's bounds, so there the corridor is the bounds themselves.
    outer_iterations = 12 is the value the scenario schema always had (every stored reference was
    recorded through the schema); the 8 that ReplanProblem and the README carried was never used by
    a run.
    """

    algorithm: str = "rrt_star"
    initial_buffer: float = 5.0
    outer_iterations: int = 12
    n_max: int = 3000
    n_conv: int = 300
    tol: float = 1e-3
    step: float = 25.0
    buffer_margin: float = 0.1
    buffer_tol: float = 0.1
    shrink_factor: float = 0.5
    tracking_bound: float = 5.0
    corridor: float = 250.0

    def __post_init__(self):
        if self.algorithm not in PLANNER_NAMES:
            raise ValueError(f"algorithm must be one of {', '.join(PLANNER_NAMES)} (got {self.algorithm!r})")
        if not (self.outer_iterations >= 1 and self.n_max >= 1 and self.n_conv >= 1):
            raise ValueError("outer_iterations, n_max and n_conv must be >= 1")
        if not (self.initial_buffer >= 0 and self.tol > 0 and self.step > 0 and self.buffer_tol >= 0
                and 0 < self.shrink_factor <= 1 and self.tracking_bound > 0 and self.corridor > 0):
            raise ValueError("initial_buffer >= 0, tol > 0, step > 0, buffer_tol >= 0, 0 < shrink_factor <= 1, "
                             "corridor > 0")


DEFAULTS = ReplanSettings()
STALL_ITERATIONS = 2  # successive shrink-only updates that left a clear path unchanged: converged


@dataclass(frozen=True)
class ReplanProblem:
    """Where to plan: start, goal (2,) [m], flight altitude z [m], bounds ((x_min, x_max), (y_min, y_max))
    [m] (the scenario's layout), settings, and the planner's seed."""

    start: np.ndarray
    goal: np.ndarray
    altitude: float
    bounds: tuple[tuple[float, float], tuple[float, float]]
    settings: ReplanSettings = DEFAULTS
    seed: int = 0


class Evaluator(Protocol):
    """What replan needs from `evaluate.PlanEvaluator` (a test may pass a fake)."""

    def evaluate(self, desired: DesiredTrajectory, obstacles: ObstacleSet) -> "FlightCheck": ...

    def rescan(self, check: "FlightCheck", obstacles: ObstacleSet) -> "FlightCheck": ...


@dataclass(frozen=True)
class LevelTrajectoryBuilder:
    """2-D path (P,2) [m] -> desired trajectory at constant altitude [m] and ground speed [m/s], blended
    over blend_time [s], starting/ending at rest as declared. Coincident consecutive points (the
    RRT* tree can hold them) are dropped: they would be zero-length legs."""

    altitude: float
    speed: float
    blend_time: float
    start_at_rest: bool
    end_at_rest: bool

    def __call__(self, path2d) -> DesiredTrajectory:
        path2d = np.asarray(path2d, float)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(path2d, axis=0), axis=1) > 1e-6])
        path2d = path2d[keep]
        wp = np.column_stack([path2d, np.full(len(path2d), self.altitude)])
        return build_desired_trajectory(wp, corner_times_from_speed(wp, self.speed), self.blend_time,
                                        self.start_at_rest, self.end_at_rest)


def _level_waypoints(path2d, altitude: float) -> np.ndarray:
    path2d = np.asarray(path2d, float)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(path2d, axis=0), axis=1) > 1e-6])
    path2d = path2d[keep]
    return np.column_stack([path2d, np.full(len(path2d), float(altitude))])


@dataclass(frozen=True)
class AccelerationLimitedBuilder:
    """Quadrotor: 2-D path -> blended trajectory whose commanded acceleration |r_des''| stays <=
    max_acceleration [m/s^2] (`trajectory.build_acceleration_limited_trajectory`: each corner's window
    widened to 1.5 |dv| / a_max). When a corner's window cannot fit in half of its legs at `speed`,
    the whole path is flown slower, at the largest speed at which every window fits (the windows
    needed grow with the speed and the room shrinks with it: need/room ~ speed^2)."""

    altitude: float
    speed: float
    blend_time: float
    start_at_rest: bool
    end_at_rest: bool
    max_acceleration: float

    def speed_for(self, wp: np.ndarray) -> float:
        """The flight speed [m/s]: `speed`, or slower so that every corner's window fits."""
        ct = corner_times_from_speed(wp, self.speed)
        base = build_desired_trajectory(wp, ct, self.blend_time, self.start_at_rest, self.end_at_rest)
        need = 1.5 * np.linalg.norm(base.dv, axis=1) / self.max_acceleration
        d = np.diff(ct)
        room = np.minimum(np.concatenate([[np.inf], d]), np.concatenate([d, [np.inf]]))
        ratio = float(np.max(need / room))
        return self.speed if ratio <= 1.0 else self.speed / np.sqrt(ratio) * (1.0 - 1e-9)

    def __call__(self, path2d) -> DesiredTrajectory:
        wp = _level_waypoints(path2d, self.altitude)
        ct = corner_times_from_speed(wp, self.speed_for(wp))
        return build_acceleration_limited_trajectory(wp, ct, self.blend_time, self.start_at_rest,
                                                     self.end_at_rest, self.max_acceleration)


@dataclass(frozen=True)
class FilletedBuilder:
    """Fixed-wing: 2-D path -> constant-speed trajectory whose every corner is a fillet arc of curvature
    <= 1/radius [1/m] (`trajectory.build_filleted_trajectory`, radius = turn_radius(V, max_bank)), legs
    too short for their fillets merged away. Never starts or ends at rest."""

    altitude: float
    speed: float
    radius: float

    def __call__(self, path2d) -> DesiredTrajectory:
        return build_filleted_trajectory(_level_waypoints(path2d, self.altitude), self.speed, self.radius).trajectory


def path_offsets(check: "FlightCheck", path2d, footprints, buffers) -> np.ndarray:
    """Per planner obstacle, how far [m] the candidate's nominal departs from the planned 2-D polyline
    where it matters for that obstacle: the largest distance dev(t) of the nominal from the polyline
    (fillets or blends plus tracking error) over the output times at which the nominal lies within
    buffer_i + dev(t) of footprint i (half-plane distance, a lower bound of the Euclidean one, so the
    set is never too small); 0 where the nominal never comes that close."""
    pos = check.nominal.x[:, 0:2]  # every registered model's states start x, y, z
    poly = np.column_stack([np.asarray(path2d, float), np.zeros(len(path2d))])
    dev = distance_to_polyline(np.column_stack([pos, np.zeros(len(pos))]), poly)
    out = np.zeros(len(footprints))
    for i in _offset_candidates(pos, footprints, buffers, float(dev.max(initial=0.0))):
        fp = footprints[i]
        v = np.asarray(fp, float)
        e = np.roll(v, -1, axis=0) - v
        n = np.stack([e[:, 1], -e[:, 0]], axis=1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        n *= np.sign(np.sum(n * (v - v.mean(axis=0)), axis=1, keepdims=True))  # outward, either winding
        dist = np.max(pos @ n.T - np.sum(n * v, axis=1), axis=1)
        near = dist <= buffers[i] + dev
        if np.any(near):
            out[i] = float(dev[near].max())
    return out


def _offset_candidates(pos: np.ndarray, footprints, buffers, dev_max: float) -> np.ndarray:
    """Indices of the footprints `path_offsets` must examine; for every other one no point of the
    nominal `pos` (P,2) comes within buffer_i + dev_max of it in half-plane distance (its offset is
    0). The half-plane distance max_k(n_k.p - c_k) of a point outside a convex polygon is >=
    kappa times its Euclidean distance, kappa = cos(largest exterior angle / 2), and the Euclidean
    distance is >= the distance to the footprint's bounding box: so a footprint whose box stays
    farther than (buffer_i + dev_max) / kappa_i from every point is skipped (grid index query)."""
    from .spatial import GridIndex

    n = len(footprints)
    if n <= 64 or len(pos) == 0:
        return np.arange(n)
    # every footprint at once (one concatenation; per polygon, vertex k's successor wraps to its first)
    counts = np.array([len(f) for f in footprints])
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    V = np.concatenate([np.asarray(f, float) for f in footprints])
    nxt = np.arange(len(V)) + 1
    nxt[first + counts - 1] = first
    lo = np.minimum.reduceat(V, first, axis=0)
    hi = np.maximum.reduceat(V, first, axis=0)
    e = V[nxt] - V
    t = e / np.linalg.norm(e, axis=1, keepdims=True)
    turn = np.arccos(np.clip(np.sum(t * t[nxt], axis=1), -1.0, 1.0))  # exterior angles
    kappa = np.cos(0.5 * np.maximum.reduceat(turn, first))
    reach = (np.asarray(buffers, float) + dev_max) / np.maximum(kappa, 1e-9) * (1.0 + 1e-9) + 1e-6
    z = np.zeros((n, 1))
    index = GridIndex.build(np.hstack([lo, z]), np.hstack([hi, z]))
    pts = np.column_stack([pos, np.zeros(len(pos))])
    pairs = index.spheres(pts, float(reach.max()))  # (point, footprint), then the per-footprint reach
    d = np.maximum(np.maximum(lo[pairs[:, 1]] - pos[pairs[:, 0]], pos[pairs[:, 0]] - hi[pairs[:, 1]]), 0.0)
    ok = np.hypot(d[:, 0], d[:, 1]) <= reach[pairs[:, 1]]
    return np.unique(pairs[ok, 1])


def _polyline_distances(path2d, footprints) -> np.ndarray:
    """(K,) Euclidean distance [m] from the 2-D polyline path2d (P,2) to each footprint (K_i,2)
    (0 where they meet; GEOS)."""
    import shapely

    line = shapely.linestrings(np.asarray(path2d, float))
    return np.asarray(shapely.distance(shapely.polygons([np.asarray(f, float) for f in footprints]), line), float)


def tracking_error(check: "FlightCheck") -> float:
    """Largest distance [m] between the nominal and its desired position over the flight (fine grid)."""
    nom = check.nominal
    return float(np.linalg.norm(nom.x_fine[:, 0:3] - nom.ref_fine[:, 0:3], axis=1).max(initial=0.0))


@dataclass(frozen=True)
class OuterIteration:
    """What one outer iteration of Algorithm 3 produced (for the MCAP and the viewer).

    tube, scan: this iteration's plan's beta-tube and its scan against the planner's obstacles
    (None when no path was found). check: the whole `FlightCheck` (with its nominal and LC) only
    while it can still become the returned plan (the last iteration's, the shortest clear one so
    far), None for the others: a 10 km flight's nominal and LC are ~0.1 GB per iteration, and
    memory must follow the flight, not flight x iterations x verification rounds.
    """

    m: int
    buffers: np.ndarray  # (N_planner,) buffers used by this iteration's inner loop [m]
    buffered_footprints: list
    path: np.ndarray  # (P, 2)
    cost: float
    tree_edges: np.ndarray  # (E, 2, 2)
    inner_iterations: int
    inner_reason: str
    check: "FlightCheck | None"
    clearance: np.ndarray  # (N_planner,) [m]
    seconds: float
    tube: "TubeResult | None" = None
    scan: "ScanResult | None" = None


def _release_checks(iterations: list[OuterIteration], *keep: "FlightCheck | None") -> None:
    """Drop the whole FlightCheck (nominal, LC) of every iteration whose check is none of `keep`
    (in place; tube and scan stay)."""
    for j, it in enumerate(iterations):
        if it.check is not None and not any(it.check is k for k in keep):
            iterations[j] = dataclasses.replace(it, check=None)


@dataclass(frozen=True)
class ReplanResult:
    """Final plan and the evolution that led to it.

    planner_obstacles: indices (into the scenario's obstacles) of those the 2-D planner saw.
    final: the final plan checked against ALL obstacles; safe is its verdict.
    """

    iterations: list[OuterIteration]
    planner_obstacles: np.ndarray
    final: "FlightCheck | None"
    safe: bool
    reason: str
    length: float
    chosen_iteration: int = 0  # m of the outer iteration whose path is the final plan
    seconds: float = 0.0
    info: dict = field(default_factory=dict)


def _footprint_holds(footprint: np.ndarray, point) -> bool:
    """`point` (x, y) [m] inside or on the convex footprint (either winding)."""
    v = np.asarray(footprint, float)
    e = np.roll(v, -1, axis=0) - v
    cross = e[:, 0] * (point[1] - v[:, 1]) - e[:, 1] * (point[0] - v[:, 0])
    return bool(np.all(cross >= 0) or np.all(cross <= 0))


def relevant_obstacles(obstacles: ObstacleSet, altitude: float, half_band: float) -> np.ndarray:
    """Indices of obstacles whose [z_min, z_max] meets [altitude - half_band, altitude + half_band]."""
    zlo, zhi = _z_extents(obstacles)
    return np.flatnonzero((zhi >= altitude - half_band) & (zlo <= altitude + half_band)).astype(int)


def _z_extents(obstacles: ObstacleSet) -> tuple[np.ndarray, np.ndarray]:
    prisms = obstacles.prisms
    return (np.fromiter((pr.z_min for pr in prisms), dtype=float, count=len(prisms)),
            np.fromiter((pr.z_max for pr in prisms), dtype=float, count=len(prisms)))


@dataclass(frozen=True)
class Corridor:
    """Where the 2-D planner works: sampling bounds ((x_min, x_max), (y_min, y_max)) [m] and the
    obstacles it may meet there (indices into the scenario's obstacles, ascending). whole: the
    bounds are the problem's own and every obstacle is a candidate (the corridor covers them)."""

    bounds: tuple[tuple[float, float], tuple[float, float]]
    candidates: np.ndarray | None
    width: float
    whole: bool


def corridor_for(p: ReplanProblem, declared_xy, obstacles: ObstacleSet, width: float, margin: float) -> Corridor:
    """The planning corridor of half-width `width` [m] around the declared 2-D plan `declared_xy`
    (P,2) [m]: the plan's bounding box grown by `width`, clipped to p.bounds; candidates are the
    obstacles whose footprint's bounding box meets that box grown by `margin` [m] (the tube's
    reach beyond the sampled path), found through the spatial index. When the box is the whole
    of p.bounds the corridor is `whole`: every obstacle is a candidate, as without a corridor."""
    from .spatial import obstacle_index

    xy = np.asarray(declared_xy, float).reshape(-1, 2)
    (x0, x1), (y0, y1) = p.bounds
    lo = np.maximum(xy.min(axis=0) - width, (x0, y0))
    hi = np.minimum(xy.max(axis=0) + width, (x1, y1))
    if lo[0] <= x0 and lo[1] <= y0 and hi[0] >= x1 and hi[1] >= y1:
        return Corridor(bounds=p.bounds, candidates=None, width=float(width), whole=True)
    bounds = ((float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1])))
    idx = obstacle_index(obstacles).boxes
    cand = np.unique(idx.segments_2d(lo[None], hi[None], margin)[:, 1]) if len(obstacles) else np.zeros(0, int)
    return Corridor(bounds=bounds, candidates=cand.astype(int), width=float(width), whole=False)


def replan(p: ReplanProblem, evaluator: Evaluator, build: Callable[[np.ndarray], DesiredTrajectory],
           obstacles: ObstacleSet, vertical_half_band: float, declared_xy=None,
           initial_buffers: np.ndarray | None = None) -> ReplanResult:
    """Algorithm 3. `evaluator` propagates and scans a desired trajectory (`evaluate.PlanEvaluator`),
    `build` turns a 2-D path into one (`LevelTrajectoryBuilder`), `obstacles` are ALL the scenario's
    obstacles, `vertical_half_band` [m] the tube's vertical semi-axis (from the declared plan's
    tube), used to decide which obstacles exist at the flight altitude. declared_xy (P,2) [m]: the
    declared plan, around which the planning corridor is laid (`corridor_for`; default: the
    segment start-goal). While the planner finds no path inside the corridor, its width doubles
    and Algorithm 3 starts again there (until the corridor is the whole of p.bounds); the result
    is that of the last corridor, and `info["corridors"]` lists the widths tried [m].

    initial_buffers (N,) [m] over ALL obstacles (NaN: settings.initial_buffer): the first outer
    iteration's buffers, e.g. an earlier run's settled buffers grown to a larger tube (a
    verification round, `round_start_buffers`). Only a start: the loop runs to the same
    convergence rule, and the plan it returns is checked as always."""
    t_start = time.perf_counter()
    cfg = p.settings
    xy = np.vstack([p.start, p.goal]) if declared_xy is None else np.asarray(declared_xy, float)
    margin = 2.0 * float(vertical_half_band) + cfg.initial_buffer + cfg.buffer_margin
    width = cfg.corridor
    tried = []
    while True:
        cor = corridor_for(p, xy, obstacles, width, margin)
        tried.append(cor.width if not cor.whole else float("inf"))
        res = _replan_in(p, cor, evaluator, build, obstacles, vertical_half_band, initial_buffers)
        if cor.whole or not res.reason.startswith("no path"):
            break
        width *= 2.0
    res.info["corridors"] = tried
    res.info["corridor_bounds"] = [list(b) for b in cor.bounds]
    return dataclasses.replace(res, seconds=time.perf_counter() - t_start)


def round_start_buffers(result: ReplanResult, n_obstacles: int) -> np.ndarray:
    """(N,) start buffers [m] for a replan on a larger tube than the one `result` was planned on
    (a verification round): the buffers of `result`'s returned iteration for the obstacles it
    planned around, NaN (the default start) for the others.

    A start from below: the larger tube contains the smaller one, so the settled buffers of the
    smaller tube are too small where the path runs close, and the loop reaches the touching size
    by exact growths (b - d + margin) instead of by damped shrinks from above, which the
    planner's path-to-path noise keeps oscillating (the city's buffer b23 scaled by sqrt(growth):
    8 outer iterations, at the limit in one run; from below: 2 and 3). Far obstacles keep their
    released (0) buffers instead of the default start, so the path does not go round every block
    of the corridor again. The 10 km city's rounds (scales 1.52, 2.30; measured once, in one session,
    with a script outside the repo): 5 and 12 outer iterations (converged) in 1.7-1.8 + 4.2-4.3 s,
    plans 10,000.8 and 10,000.4 m, against 11 and 12 (the second at the limit) in 4.6 + 5.3 s and
    10,000.2 / 10,132.5 m from the default start. `python -m bench large` shows the effect in its
    whole-run row (one round, 4.0 s of replanning over all rounds)."""
    out = np.full(n_obstacles, np.nan)
    it = next((it for it in result.iterations if it.m == result.chosen_iteration), None)
    if result.final is None or it is None or len(it.buffers) != len(result.planner_obstacles):
        return out
    out[np.asarray(result.planner_obstacles, int)] = it.buffers
    return out


def _replan_in(p: ReplanProblem, cor: Corridor, evaluator: Evaluator, build: Callable[[np.ndarray], DesiredTrajectory],
               obstacles: ObstacleSet, vertical_half_band: float,
               initial_buffers: np.ndarray | None = None) -> ReplanResult:
    """Algorithm 3 inside one corridor (see `replan`)."""
    t_start = time.perf_counter()
    cfg = p.settings
    idx = relevant_obstacles(obstacles, p.altitude, vertical_half_band)
    if cor.candidates is not None:
        idx = idx[np.isin(idx, cor.candidates)]
    # A building that enters the planner only through the tube's vertical extent (its roof just below
    # the altitude, or its base just above) and whose footprint holds the start or goal cannot be
    # planned around in 2-D: leave it to the final 3-D re-check against every obstacle, which
    # reports the plan UNSAFE if the tube really meets it (never a false SAFE).
    idx = np.array([i for i in idx if obstacles.prisms[i].z_min <= p.altitude <= obstacles.prisms[i].z_max
                    or not (_footprint_holds(obstacles.prisms[i].footprint, p.start)
                            or _footprint_holds(obstacles.prisms[i].footprint, p.goal))], dtype=int)
    prisms: tuple[Prism, ...] = tuple(obstacles.prisms[i] for i in idx)
    planner_set = ObstacleSet(prisms=prisms)
    (x0, x1), (y0, y1) = cor.bounds
    planner = make_planner(cfg.algorithm, p.start, p.goal, ((x0, y0), (x1, y1)), list(prisms),
                           np.zeros(len(prisms)), seed=p.seed, step=cfg.step)
    # an obstacle near the start or goal cannot take the full initial buffer (it would swallow them)
    start_b = np.full(len(prisms), cfg.initial_buffer)
    if initial_buffers is not None and len(idx):
        given = np.asarray(initial_buffers, float)[idx]
        start_b = np.where(np.isfinite(given), given, start_b)
    buffers = np.minimum(start_b, planner.max_buffers())
    planner.set_buffers(buffers)
    inner = Termination(max_iter=cfg.n_max, tol=cfg.tol, n_conv=cfg.n_conv)
    iterations: list[OuterIteration] = []
    reason = "outer iteration limit"
    last_check: FlightCheck | None = None
    best_safe: FlightCheck | None = None
    best_safe_len = np.inf
    best_safe_m = last_m = 0
    offsets: dict[int, float] = {}
    prev_path: np.ndarray | None = None
    stalled = 0
    grown_to = np.zeros(len(prisms))  # the largest buffer a growth has given each obstacle [m]
    floors = np.zeros(len(prisms))  # buffers no shrink may go below (set on a regrowth, see below) [m]
    released = np.zeros(len(prisms), bool)  # grown, then shrunk while the path went round it another way
    floored: list[list[int]] = []  # per outer iteration, the obstacles whose floor was set there
    for m in range(1, cfg.outer_iterations + 1):
        t0 = time.perf_counter()
        rep = planner.solve(inner)
        path = planner.best_path()
        if path is None:
            # no path yet around the current buffers: keep searching (up to 4x the budget)
            rep = planner.solve(Termination(max_iter=3 * cfg.n_max))
            path = planner.best_path()
        if path is None:
            iterations.append(OuterIteration(m, buffers.copy(), planner.buffered_polygons(), np.zeros((0, 2)),
                                             float("inf"), planner.tree_edges(), rep.iterations, rep.reason,
                                             None, np.full(len(prisms), np.nan), time.perf_counter() - t0))
            reason = "no path around the buffered obstacles"
            break
        check = evaluator.evaluate(build(np.asarray(path)), planner_set)
        last_check, last_m = check, m
        if check.scan.safe and planner.cost < best_safe_len:
            best_safe, best_safe_len, best_safe_m = check, float(planner.cost), m
        d = np.where(np.isfinite(check.scan.clearance), check.scan.clearance, np.inf)
        iterations.append(OuterIteration(m, buffers.copy(), planner.buffered_polygons(), np.asarray(path),
                                         float(planner.cost), planner.tree_edges(), rep.iterations, rep.reason,
                                         check, d, time.perf_counter() - t0, check.tube, check.scan))
        _release_checks(iterations, last_check, best_safe)
        step = cfg.buffer_margin - d
        step = np.where(step < 0.0, cfg.shrink_factor * step, step)
        # the flown path departs from the planned polyline by the fillets/blends and the tracking
        # error: a buffer below that lets the polyline pass closer than the nominal itself would
        # (a check without a nominal, e.g. a test's synthetic evaluator, has no offset to add)
        off = (path_offsets(check, path, [pr.footprint for pr in prisms], buffers)
               if getattr(check, "nominal", None) is not None else np.zeros(len(prisms)))
        offsets[m] = float(off.max(initial=0.0))
        new_buffers = np.clip(np.maximum(buffers + step, off), 0.0, planner.max_buffers())
        same = prev_path is not None and np.array_equal(np.asarray(path, dtype=float), prev_path)
        if same and not check.scan.safe:
            # The update b - d + margin assumes the path runs along the buffer's edge. Where it passes
            # farther out (a corner the flown trajectory cuts towards the building, a tree that found
            # no shorter way), the grown buffer does not reach the path: the same path comes back,
            # as unsafe, every iteration (the 10 km city ran into the outer limit so). Grow those
            # buffers from the path's own distance instead, so the path has to move.
            grow = np.flatnonzero(step > 0.0)
            if len(grow):
                reach = _polyline_distances(path, [prisms[i].footprint for i in grow]) + step[grow]
                new_buffers[grow] = np.minimum(np.maximum(new_buffers[grow], reach), planner.max_buffers()[grow])
        # A regrowth after a release: obstacle i's buffer was grown, then shrunk at an iteration whose
        # path passed i farther out than the buffer itself (d_i > b_i: the tube would have cleared i with
        # no buffer at all, so the path had gone round i another way and its clearance there says
        # nothing about the size i needs), and now the tube needs i grown again. Left alone, the
        # released buffer reopens the shortcut that touched i, the next path takes it, i grows again,
        # and the loop cycles between topologically different paths until the outer limit (the 10 km
        # city street). From such a regrowth on, i's buffer never shrinks below its earlier growth.
        # A damped shrink along a path that still runs by i (d_i <= b_i) is no release: convergence
        # onto the touching size goes on as before.
        regrow = (step > 0.0) & released & (buffers < grown_to - cfg.buffer_tol)
        floors[regrow] = np.maximum(floors[regrow], grown_to[regrow])
        released &= ~regrow
        floored.append([int(i) for i in np.flatnonzero(regrow)])
        new_buffers = np.minimum(np.maximum(new_buffers, floors), planner.max_buffers())
        released |= (step < 0.0) & (grown_to > 0.0) & (d > buffers) & (new_buffers < buffers)
        grown_to = np.maximum(grown_to, np.where(step > 0.0, new_buffers, 0.0))
        moved = np.abs(new_buffers - buffers)
        if check.scan.safe and np.all(moved <= cfg.buffer_tol):
            reason = "converged: tube clear and buffers settled"
            break
        # The planner's best path moves in jumps, not continuously with the buffers: when a shrink
        # leaves the path exactly as it was, the clearances stay the same and the damped shrink goes
        # on by the same step every iteration (not geometrically) until the tree finds a shortcut
        # that is too close, then grows back: a limit cycle (the 1,600-building city). A clear tube
        # whose path STALL_ITERATIONS successive shrink-only updates left unchanged is a fixed point.
        stalled = stalled + 1 if same and check.scan.safe and np.all(new_buffers <= buffers + cfg.buffer_tol) else 0
        if stalled >= STALL_ITERATIONS:
            reason = (f"converged: tube clear and the path unchanged by {STALL_ITERATIONS} successive buffer "
                      "updates (shrinks only)")
            break
        prev_path = np.array(path, dtype=float)
        if m == cfg.outer_iterations:
            break
        planner.set_buffers(new_buffers)
        if np.any(new_buffers > buffers):
            planner.repair()
        buffers = new_buffers

    final = None
    safe = False
    length = float("inf")
    chosen, chosen_m = last_check, last_m
    if last_check is not None and not last_check.scan.safe and best_safe is not None:
        chosen, chosen_m = best_safe, best_safe_m  # the last path touched an obstacle: fall back to the shortest clear one
        reason += "; returning the shortest clear plan of an earlier iteration"
    _release_checks(iterations, chosen)
    if chosen is not None:
        # the chosen plan's tube re-scanned against every obstacle, whatever the planner saw
        final = evaluator.rescan(chosen, obstacles)
        safe = bool(final.scan.safe)
        length = path_length(final.waypoints[:, :2])
        if not safe and reason.startswith("converged"):
            reason = "tube touches an obstacle outside the planner's altitude band"
    info: dict = {"tracking_bound_m": cfg.tracking_bound,
                  "path_offset_m": [offsets.get(it.m, float("nan")) for it in iterations],
                  "buffer_floors": {int(m): [int(idx[i]) for i in f] for m, f in enumerate(floored, 1) if f}}
    if final is not None and getattr(final, "nominal", None) is not None:
        err = tracking_error(final)
        info["max_tracking_error_m"] = err
        info["tracking_within_bound"] = bool(err <= cfg.tracking_bound)
        if not err <= cfg.tracking_bound:
            reason += f"; the final plan's nominal departs {err:.2f} m from its desired path (bound {cfg.tracking_bound:g} m)"
    return ReplanResult(iterations=iterations, planner_obstacles=idx, final=final, safe=safe, reason=reason,
                        length=length, chosen_iteration=chosen_m, seconds=time.perf_counter() - t_start, info=info)
