"""Scenario files: YAML schema, validation with one-line errors, and conversion to stage inputs.

Units are SI (m, s, kg, rad). World frame: x and y horizontal, z up (altitude above ground).
The schema is written with pydantic (strict types, unknown fields rejected, NaN/inf rejected)
so every error carries the dotted path of the offending field; `ScenarioError` turns it into
one line: `FILE: FIELD: what was expected (got VALUE)`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal, Union

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from sutm.stages.geometry import ObstacleSet, Prism, convexity_problem
from sutm.stages.models import MODELS
from sutm.stages.models.dryden import mil_f_8785c_low_altitude


class ScenarioError(Exception):
    """A scenario problem, reported as one line naming the file and field."""

    def __init__(self, file: str, field: str, message: str):
        self.file, self.field, self.message = file, field, message
        super().__init__(f"{file}: {field}: {message}")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


PosFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec2 = Annotated[list[float], Field(min_length=2, max_length=2)]
PosVec2 = Annotated[list[PosFloat], Field(min_length=2, max_length=2)]


def _vec3(v, positive: bool, name: str):
    """Accept a scalar (broadcast to 3) or a list of 3 numbers."""
    if isinstance(v, bool):
        raise ValueError(f"{name} must be a number or a list of 3 numbers")
    if isinstance(v, (int, float)):
        v = [v, v, v]
    if not isinstance(v, (list, tuple)) or len(v) != 3 or not all(
            isinstance(a, (int, float)) and not isinstance(a, bool) for a in v):
        raise ValueError(f"{name} must be a number or a list of 3 numbers")
    v = [float(a) for a in v]
    if not all(math.isfinite(a) for a in v):
        raise ValueError(f"{name} must be finite")
    if positive and not all(a > 0 for a in v):
        raise ValueError(f"{name} must be > 0")
    if not positive and not all(a >= 0 for a in v):
        raise ValueError(f"{name} must be >= 0")
    return v


class QuadrotorGains(_Strict):
    """Dynamic-extension controller gains (A3-A5), diagonal; scalar or per axis [1/s]."""

    k_q: Vec3 = Field((1.0, 1.0, 1.0), description="K_q, error-to-sliding-variable gain [1/s]")
    k_a: Vec3 = Field((1.0, 1.0, 1.0), description="K_a, velocity-error gain [1/s]")
    lambda_q: Vec3 = Field((1.0, 1.0, 1.0), description="Lambda_q, sliding-variable gain [1/s]")

    @field_validator("k_q", "lambda_q", mode="before")
    @classmethod
    def _pos(cls, v):
        return _vec3(v, True, "gain")

    @field_validator("k_a", mode="before")
    @classmethod
    def _nonneg(cls, v):
        return _vec3(v, False, "gain")


class QuadrotorVehicle(_Strict):
    type: Literal["quadrotor"]
    mass: PosFloat = Field(description="vehicle mass [kg]")
    air_density: PosFloat = Field(1.225, description="air density rho [kg/m^3]")
    reference_area: PosFloat = Field(description="drag reference area S [m^2]")
    drag_coefficient: NonNegFloat = Field(description="drag coefficient C_D [-]")
    gains: QuadrotorGains = QuadrotorGains()


class FixedWingGains(_Strict):
    """Inner/outer-loop gains of appendix B."""

    kappa_mu: PosFloat = Field(1.0, description="bank per heading error, mu = kappa_mu (psi_des - psi) [-]")
    kappa_cl: PosFloat = Field(1.0, description="lift coefficient per flight-path error [1/rad]")
    kappa_t1: PosFloat = Field(5.0, description="thrust lag rate [1/s]")
    kappa_t2: PosFloat = Field(2.0, description="thrust per airspeed error [N s/m]")
    kappa_h: PosFloat = Field(0.3, description="altitude loop gain [1/s]")
    kappa_eta: PosFloat = Field(0.3, description="lateral position gain kappa [1/s]")
    lambda_f: PosVec2 = Field([0.5, 0.5], description="lateral loop Lambda_f diagonal [1/s]")


class FixedWingVehicle(_Strict):
    type: Literal["fixed_wing"]
    mass: PosFloat = Field(description="vehicle mass [kg]")
    air_density: PosFloat = Field(1.225, description="air density rho [kg/m^3]")
    wing_area: PosFloat = Field(description="wing area S [m^2]")
    cd0: NonNegFloat = Field(description="zero-lift drag coefficient C_D0 [-]")
    k_induced: NonNegFloat = Field(description="drag-polar factor K in C_D = C_D0 + K C_L^2 [-]")
    gravity: PosFloat = Field(9.80665, description="gravitational acceleration [m/s^2]")
    gains: FixedWingGains = FixedWingGains()


class GustsDirect(_Strict):
    """Dryden parameters given directly. Quadrotor: per inertial axis (x, y, z); fixed-wing: u, v, w."""

    sigma: Vec3 = Field(description="gust RMS per channel [m/s], >= 0")
    length: Vec3 = Field(description="scale length per channel [m], > 0")

    @field_validator("sigma", mode="before")
    @classmethod
    def _sig(cls, v):
        return _vec3(v, False, "sigma")

    @field_validator("length", mode="before")
    @classmethod
    def _len(cls, v):
        return _vec3(v, True, "length")


class MilSpec(_Strict):
    altitude: Annotated[float, Field(ge=3.048, le=304.8)] = Field(
        description="height above ground for the formulas [m] (10..1000 ft)")
    w20: NonNegFloat = Field(description="mean wind speed at 20 ft (6.1 m) [m/s]")


class GustsMilSpec(_Strict):
    """Dryden parameters from the MIL-F-8785C low-altitude formulas (evaluated in feet)."""

    mil_f_8785c: MilSpec


class Wind(_Strict):
    mean: Vec3 = Field([0.0, 0.0, 0.0], description="mean wind velocity in the world frame [m/s]")
    gusts: Union[GustsDirect, GustsMilSpec] = Field(description="Dryden gust parameters")
    airspeed_floor: PosFloat = Field(1.0, description="smooth floor of the Dryden airspeed [m/s]")


class Initial(_Strict):
    std: dict[str, NonNegFloat] = Field(default_factory=dict,
                                        description="initial standard deviation per state name (state units)")
    stationary_gusts: bool = Field(False, description="start the gust filters at their stationary covariance")


class Plan(_Strict):
    waypoints: list[list[float]] = Field(description="[x, y] or [x, y, z] per waypoint [m]")
    altitude: float | None = Field(None, description="flight altitude for 2-D waypoints [m]")
    times: list[float] | None = Field(None, description="time at each waypoint (corner) [s]")
    speed: Union[PosFloat, list[PosFloat], None] = Field(None, description="ground speed per leg [m/s]")
    blend_time: PosFloat = Field(2.0, description="corner blend window [s]")
    start_at_rest: bool | None = Field(None, description="default: true for quadrotor, false for fixed-wing")
    end_at_rest: bool | None = Field(None, description="default: true for quadrotor, false for fixed-wing")


class BoxFootprint(_Strict):
    center: Vec2 = Field(description="footprint centre [x, y] [m]")
    size: PosVec2 = Field(description="footprint size [lx, ly] [m]")
    yaw: float = Field(0.0, description="rotation about +z [rad]")


class Obstacle(_Strict):
    name: str = Field(min_length=1)
    box: BoxFootprint | None = None
    polygon: list[Vec2] | None = Field(None, description="convex footprint [[x, y], ...] [m]")
    base: float = Field(0.0, description="bottom height [m]")
    top: float = Field(description="top height [m]")


class TimeSettings(_Strict):
    dt: PosFloat = Field(0.01, description="nominal and Monte Carlo integration step [s]")
    lc_dt: PosFloat = Field(0.1, description="LC step and output interval [s], an even multiple of dt")


class MonteCarlo(_Strict):
    runs: Annotated[int, Field(ge=0, le=10_000_000)] = Field(1000, description="number of runs (0 skips)")
    keep_samples: Annotated[int, Field(ge=0, le=1000)] = Field(20, description="sample trajectories kept")


class ScanSettings(_Strict):
    check_interval: PosFloat | None = Field(None, description="tube check interval [s], multiple of lc_dt")


class PlannerSettings(_Strict):
    enabled: bool = True
    bounds: Annotated[list[Vec2], Field(min_length=2, max_length=2)] | None = Field(
        None, description="[[x_min, x_max], [y_min, y_max]] [m]")
    initial_buffer: NonNegFloat = Field(5.0, description="starting buffer of every obstacle [m]")
    outer_iterations: Annotated[int, Field(ge=1, le=100)] = Field(12, description="M of Algorithm 3")
    n_max: Annotated[int, Field(ge=10)] = Field(3000, description="N_max inner iterations per outer iteration")
    n_conv: Annotated[int, Field(ge=1)] = Field(300, description="N_conv of Algorithm 3")
    tol: PosFloat = Field(1e-3, description="relative cost-change tolerance of Algorithm 3")
    step: PosFloat = Field(25.0, description="RRT steer distance [m]")
    speed: PosFloat | None = Field(None, description="ground speed of the replanned path [m/s]")


class ScenarioFile(_Strict):
    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$",
                      description="run name; letters, digits, _ . - (it names the output files, so no paths)")
    description: str = ""
    vehicle: Annotated[Union[QuadrotorVehicle, FixedWingVehicle], Field(discriminator="type")]
    wind: Wind
    initial: Initial = Initial()
    plan: Plan
    obstacles: list[Obstacle] = Field(default_factory=list)
    beta: Annotated[float, Field(gt=0, lt=1)] = Field(0.999, description="probability level of the ellipsoids")
    time: TimeSettings = TimeSettings()
    monte_carlo: MonteCarlo = MonteCarlo()
    scan: ScanSettings = ScanSettings()
    planner: PlannerSettings = PlannerSettings()
    seed: Annotated[int, Field(ge=0, lt=2**63)] = 0


def _format_loc(loc) -> str:
    parts: list[str] = []
    for item in loc:
        if isinstance(item, int):
            parts.append(f"[{item}]")
        elif item in ("quadrotor", "fixed_wing", "GustsDirect", "GustsMilSpec") or "[" in str(item):
            continue  # union tags
        else:
            parts.append(("." if parts else "") + str(item))
    return "".join(parts) or "(top level)"


def _explain(err: dict, model: type[BaseModel] | None) -> str:
    typ = err.get("type", "")
    if typ == "extra_forbidden":
        return "unknown field"
    if typ == "missing":
        return "required field is missing"
    msg = err.get("msg", "invalid value")
    msg = msg.replace("Input should be", "expected").replace("Value error, ", "expected: ")
    if "input" in err and typ not in ("missing",):
        shown = repr(err["input"])
        if len(shown) > 60:
            shown = shown[:57] + "..."
        msg += f" (got {shown})"
    return msg


def _read_yaml(path: Path) -> dict:
    label = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(label, "(file)", "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(label, "(file)", f"cannot read: {exc}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "somewhere"
        problem = getattr(exc, "problem", None) or "syntax error"
        raise ScenarioError(label, "(yaml)", f"malformed YAML at {where}: {problem}") from None
    if not isinstance(data, dict):
        raise ScenarioError(label, "(top level)", f"expected a mapping of fields, got {type(data).__name__}")
    return data


def parse_scenario(data: dict, label: str = "<scenario>") -> ScenarioFile:
    """Validate a decoded YAML mapping; raises ScenarioError (first problem only)."""
    try:
        scn = ScenarioFile.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        # prefer an error that is not a union-branch mismatch
        err = errors[0]
        raise ScenarioError(label, _format_loc(err["loc"]), _explain(err, None)) from None
    check_consistency(scn, label)
    return scn


def load_scenario(path: str | Path) -> tuple[ScenarioFile, str]:
    """Read, validate and cross-check a scenario file; returns (scenario, yaml text)."""
    p = Path(path)
    data = _read_yaml(p)
    return parse_scenario(data, str(p)), p.read_text(encoding="utf-8")


def check_consistency(s: ScenarioFile, label: str) -> None:
    """Cross-field checks that the per-field schema cannot express."""
    def fail(field, msg):
        raise ScenarioError(label, field, msg)

    model = MODELS[s.vehicle.type]
    wp = s.plan.waypoints
    if len(wp) < 2:
        fail("plan.waypoints", f"expected at least two waypoints (got {len(wp)})")
    dims = {len(w) for w in wp}
    if len(dims) != 1 or dims.pop() not in (2, 3):
        fail("plan.waypoints", "expected every waypoint as [x, y] or every one as [x, y, z]")
    for i, w in enumerate(wp):
        if not all(math.isfinite(a) for a in w):
            fail(f"plan.waypoints[{i}]", "expected finite numbers")
        if any(abs(a) > 1e7 for a in w):
            fail(f"plan.waypoints[{i}]", "expected coordinates within 10,000 km")
    if len(wp[0]) == 2 and s.plan.altitude is None:
        fail("plan.altitude", "required when waypoints are [x, y]")
    if len(wp[0]) == 3 and s.plan.altitude is not None:
        fail("plan.altitude", "must be absent when waypoints are [x, y, z]")
    if (s.plan.times is None) == (s.plan.speed is None):
        fail("plan", "expected exactly one of 'times' or 'speed'")
    pts = waypoints_3d(s)
    legs = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    if np.any(legs <= 1e-6):
        i = int(np.argmax(legs <= 1e-6))
        fail(f"plan.waypoints[{i + 1}]", "expected a waypoint different from the previous one (zero-length leg)")
    if s.plan.times is not None:
        if len(s.plan.times) != len(wp):
            fail("plan.times", f"expected one time per waypoint ({len(wp)}), got {len(s.plan.times)}")
        if np.any(np.diff(s.plan.times) <= 0):
            fail("plan.times", "expected strictly increasing times")
    if isinstance(s.plan.speed, list) and len(s.plan.speed) != len(wp) - 1:
        fail("plan.speed", f"expected one speed per leg ({len(wp) - 1}) or a single number")
    duration = float(corner_times(s)[-1] - corner_times(s)[0])
    if duration > 7200:
        fail("plan", f"expected a flight of at most 2 h (got {duration:.0f} s)")
    ratio = s.time.lc_dt / s.time.dt
    if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) % 2 != 0 or round(ratio) < 2:
        fail("time.lc_dt", f"expected an even multiple of time.dt ({s.time.dt} s), got {s.time.lc_dt} s")
    if duration / s.time.dt > 2e7:
        fail("time.dt", "expected at most 2e7 integration steps over the flight")
    if s.scan.check_interval is not None:
        r = s.scan.check_interval / s.time.lc_dt
        if abs(r - round(r)) > 1e-9 * r or round(r) < 1:
            fail("scan.check_interval", f"expected a multiple of time.lc_dt ({s.time.lc_dt} s)")
    for name in s.initial.std:
        if name not in model.state_names:
            fail(f"initial.std.{name}", f"unknown state; {s.vehicle.type} states are {', '.join(model.state_names)}")
    names = set()
    for i, ob in enumerate(s.obstacles):
        where = f"obstacles[{i}]"
        if (ob.box is None) == (ob.polygon is None):
            fail(where, "expected exactly one of 'box' or 'polygon'")
        if not ob.top > ob.base:
            fail(f"{where}.top", f"expected top > base ({ob.base} m), got {ob.top} m")
        if ob.name in names:
            fail(f"{where}.name", f"expected a unique name, {ob.name!r} is used twice")
        names.add(ob.name)
        if ob.polygon is not None:
            problem = convexity_problem(np.asarray(ob.polygon, float))
            if problem:
                fail(f"{where}.polygon", f"expected a convex footprint; it {problem}")
    if s.vehicle.type == "fixed_wing":
        if s.plan.start_at_rest or s.plan.end_at_rest:
            fail("plan.start_at_rest", "a fixed-wing cannot start or end at rest (V_des = 0)")
        v = np.diff(pts, axis=0) / np.diff(corner_times(s))[:, None]
        vair = v - np.asarray(s.wind.mean)
        horiz = np.linalg.norm(vair[:, :2], axis=1)
        speed = np.linalg.norm(vair, axis=1)
        if np.any(speed < 1.0):
            i = int(np.argmax(speed < 1.0))
            fail(f"plan.waypoints[{i + 1}]", "expected a leg airspeed of at least 1 m/s for the fixed-wing (V_des = 0)")
        if np.any(horiz < 0.2 * speed):
            i = int(np.argmax(horiz < 0.2 * speed))
            fail(f"plan.waypoints[{i + 1}]", "expected a fixed-wing leg flatter than ~78 deg (the controller is singular at +-90 deg pitch)")
    if s.planner.bounds is not None:
        (x0, x1), (y0, y1) = s.planner.bounds
        if not (x1 > x0 and y1 > y0):
            fail("planner.bounds", "expected [[x_min, x_max], [y_min, y_max]] with min < max")


def waypoints_3d(s: ScenarioFile) -> np.ndarray:
    """Plan waypoints as (N+1, 3) [m], z up."""
    wp = np.asarray(s.plan.waypoints, dtype=float)
    if wp.shape[1] == 2:
        wp = np.column_stack([wp, np.full(len(wp), float(s.plan.altitude))])
    return wp


def corner_times(s: ScenarioFile) -> np.ndarray:
    from sutm.stages.trajectory import corner_times_from_speed

    if s.plan.times is not None:
        return np.asarray(s.plan.times, dtype=float)
    return corner_times_from_speed(waypoints_3d(s), s.plan.speed)


def gust_parameters(s: ScenarioFile) -> tuple[np.ndarray, np.ndarray]:
    """(sigma (3,), length (3,)) per model channel: quadrotor x, y, z; fixed-wing u, v, w."""
    g = s.wind.gusts
    if isinstance(g, GustsDirect):
        return np.asarray(g.sigma), np.asarray(g.length)
    d = mil_f_8785c_low_altitude(g.mil_f_8785c.altitude, g.mil_f_8785c.w20)
    if s.vehicle.type == "quadrotor":
        # the longitudinal (first-order) channel replicated on the inertial axes: horizontal axes
        # take the u parameters, the vertical axis the w parameters
        return (np.array([d["sigma_u"], d["sigma_u"], d["sigma_w"]]),
                np.array([d["L_u"], d["L_u"], d["L_w"]]))
    return (np.array([d["sigma_u"], d["sigma_v"], d["sigma_w"]]),
            np.array([d["L_u"], d["L_v"], d["L_w"]]))


def model_params(s: ScenarioFile) -> np.ndarray:
    from sutm.stages.models import fixedwing, quadrotor

    sigma, length = gust_parameters(s)
    v = s.vehicle
    if isinstance(v, QuadrotorVehicle):
        return quadrotor.pack_params(v.mass, v.air_density, v.reference_area, v.drag_coefficient,
                                     v.gains.k_q, v.gains.k_a, v.gains.lambda_q, sigma, length,
                                     s.wind.mean, s.wind.airspeed_floor)
    g = v.gains
    return fixedwing.pack_params(v.mass, v.air_density, v.wing_area, v.cd0, v.k_induced, g.kappa_mu,
                                 g.kappa_cl, g.kappa_t1, g.kappa_t2, g.kappa_h, g.kappa_eta, g.lambda_f,
                                 sigma, length, s.wind.mean, s.wind.airspeed_floor, v.gravity)


def obstacle_set(s: ScenarioFile) -> ObstacleSet:
    prisms = []
    for ob in s.obstacles:
        if ob.box is not None:
            prisms.append(Prism.box(ob.name, ob.box.center, ob.box.size, ob.base, ob.top, ob.box.yaw))
        else:
            prisms.append(Prism.polygon(ob.name, ob.polygon, ob.base, ob.top))
    return ObstacleSet(prisms=tuple(prisms))
