"""Conversion of a validated scenario to the typed stage inputs (no I/O).

`prepare(scenario, yaml_text, source, seed)` -> `PreparedRun`: the vehicle model and its parameter
vector, the desired trajectory, the time grid, P0 and the obstacle set. The helpers are public
because the checks and the pipeline use them too. SI units, z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from sutm.stages.geometry import ObstacleSet, Prism, offset_polygons
from sutm.stages.models import MODELS, VehicleModel
from sutm.stages.models.dryden import mil_f_8785c_low_altitude
from sutm.stages.nominal import TimeGrid
from sutm.stages.trajectory import DesiredTrajectory, build_desired_trajectory, corner_times_from_speed, turn_radius

from .schema import GustsDirect, ScenarioFile
from .table import ObstacleTable, box_footprints, counter_clockwise, polygon_groups
from .vehicles import VEHICLES


def waypoints_3d(s: ScenarioFile) -> np.ndarray:
    """Plan waypoints as (N+1, 3) [m], z up."""
    wp = np.asarray(s.plan.waypoints, dtype=float)
    if wp.shape[1] == 2:
        wp = np.column_stack([wp, np.full(len(wp), float(s.plan.altitude))])
    return wp


def flight_altitude(s: ScenarioFile) -> float | None:
    """The plan's constant altitude z [m]: `plan.altitude`, or the common z of [x, y, z] waypoints
    that are all at one height; None for a plan that climbs or descends."""
    if s.plan.altitude is not None:
        return float(s.plan.altitude)
    z = np.asarray([w[2] for w in s.plan.waypoints], dtype=float)
    return float(z[0]) if len(z) and np.all(z == z[0]) else None


def corner_times(s: ScenarioFile) -> np.ndarray:
    """Time of each waypoint [s]: `plan.times`, or from `plan.speed` along the legs."""
    if s.plan.times is not None:
        return np.asarray(s.plan.times, dtype=float)
    return corner_times_from_speed(waypoints_3d(s), s.plan.speed)


def gust_parameters(s: ScenarioFile) -> tuple[np.ndarray, np.ndarray]:
    """(sigma (3,) [m/s], length (3,) [m]) per model channel: quadrotor x, y, z; fixed-wing u, v, w."""
    g = s.wind.gusts
    if isinstance(g, GustsDirect):
        return np.asarray(g.sigma), np.asarray(g.length)
    d = mil_f_8785c_low_altitude(g.mil_f_8785c.altitude, g.mil_f_8785c.w20)
    return VEHICLES[s.vehicle.type].mil_spec_channels(d)


def model_params(s: ScenarioFile) -> np.ndarray:
    """The vehicle model's flat parameter vector (SI)."""
    sigma, length = gust_parameters(s)
    return VEHICLES[s.vehicle.type].params(s.vehicle, sigma, length, s.wind.mean, s.wind.airspeed_floor)


def obstacle_set(s: ScenarioFile) -> ObstacleSet:
    """The scenario's obstacles as convex prisms, in file order (validated obstacles).

    Built in bulk from the obstacle columns (`table.ObstacleTable`): box footprints by one stacked
    matmul, bit-identical to `Prism.box`; polygons oriented counter-clockwise as `Prism.polygon`
    does (their convexity was checked by `checks`). Footprints are views of shared arrays."""
    tab = ObstacleTable.from_models(s.obstacles)
    r = vehicle_radius(s)
    key = ("obstacle_set", r)
    if key not in tab.cache:
        tab.cache[key] = _build_obstacle_set(tab, r)
    return tab.cache[key]


def vehicle_radius(s: ScenarioFile) -> float:
    """vehicle.radius [m]: the airframe's bounding radius about the position reference. Every
    obstacle of `obstacle_set` is grown by it and the ground is at z = radius (`ground_level`)."""
    return float(s.vehicle.radius)  # every vehicle schema has it (fields.VehicleBase)


def ground_level(s: ScenarioFile) -> float:
    """The height [m] (z up) below which the vehicle's position reference means ground contact:
    its radius (the airframe's lowest point then touches z = 0)."""
    return vehicle_radius(s)


def _build_obstacle_set(tab: ObstacleTable, grow: float = 0.0) -> ObstacleSet:
    """Prisms of the table, every face pushed out by `grow` >= 0 [m] (`Prism.grown`: boxes stay
    boxes with half sizes + grow, polygons get the mitred offset, z_min - grow and z_max + grow):
    the set of positions at which a vehicle of radius `grow` could touch the building lies inside."""
    n = len(tab)
    if n == 0:
        return ObstacleSet(prisms=())
    prisms: list = [None] * n
    base_a, top_a = (tab.base - grow, tab.top + grow) if grow > 0 else (tab.base, tab.top)
    base, top = base_a.tolist(), top_a.tolist()
    boxes = np.flatnonzero(tab.has_box)
    if len(boxes):
        size = tab.size[boxes] + 2.0 * grow if grow > 0 else tab.size[boxes]
        fp = box_footprints(tab.center[boxes], size, tab.yaw[boxes])
        zb, zt = base_a[boxes], top_a[boxes]
        ctr = np.column_stack([tab.center[boxes], 0.5 * (zb + zt)])
        half = np.column_stack([0.5 * size, 0.5 * (zt - zb)])
        yaw = tab.yaw[boxes].tolist()
        for q, i in enumerate(boxes.tolist()):
            prisms[i] = Prism(name=tab.names[i], footprint=fp[q], z_min=base[i], z_max=top[i], is_box=True,
                              box_center=ctr[q], box_half=half[q], box_yaw=yaw[q])
    polys = np.flatnonzero(~tab.has_box)
    for _, idx, V in polygon_groups(tab, polys):
        W = counter_clockwise(V)
        if grow > 0:
            W = offset_polygons(W, grow)
        for q, i in enumerate(idx.tolist()):
            prisms[i] = Prism(name=tab.names[i], footprint=W[q], z_min=base[i], z_max=top[i])
    return ObstacleSet(prisms=tuple(prisms))


def rest_flags(s: ScenarioFile) -> tuple[bool, bool]:
    """(start_at_rest, end_at_rest): the plan's, or the vehicle's default."""
    default = MODELS[s.vehicle.type].rest_default
    return (s.plan.start_at_rest if s.plan.start_at_rest is not None else default,
            s.plan.end_at_rest if s.plan.end_at_rest is not None else default)


def mean_speed(s: ScenarioFile) -> float:
    """The declared plan's mean ground speed [m/s]: its polyline length over its corner-time span."""
    wp, ct = waypoints_3d(s), corner_times(s)
    return float(np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1)) / (ct[-1] - ct[0]))


def corner_builder(s: ScenarioFile, speed: float):
    """The replanner's 2-D path -> desired trajectory at plan.altitude and `speed` [m/s]: fixed-wing
    fillet arcs of radius V^2 / (g tan max_bank) at every corner (`replan.FilletedBuilder`);
    quadrotor the plan's blend and rest conditions with every window widened so that |r_des''| <=
    vehicle.max_acceleration (`replan.AccelerationLimitedBuilder`)."""
    from sutm.stages.replan import AccelerationLimitedBuilder, FilletedBuilder

    alt = float(s.plan.altitude)
    if s.vehicle.type == "fixed_wing":
        return FilletedBuilder(altitude=alt, speed=speed, radius=turn_radius(speed, s.vehicle.max_bank, s.vehicle.gravity))
    start_rest, end_rest = rest_flags(s)
    return AccelerationLimitedBuilder(altitude=alt, speed=speed, blend_time=s.plan.blend_time, start_at_rest=start_rest,
                                      end_at_rest=end_rest, max_acceleration=float(s.vehicle.max_acceleration))


def desired_for(s: ScenarioFile) -> DesiredTrajectory:
    """The declared plan as a desired trajectory: blended corners (plan.corners 'blend'), or the
    replanner's (`corner_builder` at the plan's speed; 'planner', what <name>_replanned.yaml
    says): the trajectory `replan` flew and verified for the same waypoints and speed."""
    if s.plan.corners == "planner":
        return corner_builder(s, mean_speed(s))(waypoints_3d(s)[:, :2])
    start_rest, end_rest = rest_flags(s)
    return build_desired_trajectory(waypoints_3d(s), corner_times(s), s.plan.blend_time, start_rest, end_rest)


def initial_covariance(s: ScenarioFile, model: VehicleModel, params: np.ndarray, x0: np.ndarray,
                       ref0: np.ndarray) -> np.ndarray:
    """Diagonal P0 from initial.std (state units^2); optionally the gust filters' stationary covariance."""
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


def prepare(s: ScenarioFile, yaml_text: str, source: str, seed: int | None = None) -> PreparedRun:
    """All stage inputs of a validated scenario; `seed` overrides the scenario's."""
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
