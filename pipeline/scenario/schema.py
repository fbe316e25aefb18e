"""The scenario file's schema (pydantic): one model per YAML mapping, strict types, SI units.

Units are SI (m, s, kg, rad); world frame x, y horizontal, z up. Per-field ranges live here; the
cross-field rules are in `checks.py`. The vehicle union is built from the registry in `vehicles/`.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Union

from pydantic import Discriminator, Field, Tag, field_serializer, field_validator

from .fields import (MAX_DURATION, MAX_OBSTACLES, MAX_POLYGON_VERTICES, MAX_TIME, MAX_WAYPOINTS,
                     Coord, Length, Speed, Strict, Vec2, WindComponent, num, vec3)
from .vehicles import VEHICLES, FixedWingVehicle, QuadrotorVehicle  # noqa: F401 - re-exported
from sutm.pipeline.utm.schema import Buildings, Origin, check_start_time, coerce_start_time
from sutm.stages.planner import PLANNER_NAMES
from sutm.stages.replan import DEFAULTS as _RP
from sutm.stages.verification import DEFAULT_VERIFICATION_ROUNDS

VehicleUnion = Annotated[Union[tuple(v.model for v in VEHICLES.values())], Field(discriminator="type")]


class GustsDirect(Strict):
    """Dryden parameters given directly. Quadrotor: per inertial axis (x, y, z); fixed-wing: u, v, w."""

    sigma: list[float] = Field(description="gust RMS per channel [m/s], >= 0")
    length: list[float] = Field(description="scale length per channel [m], > 0")

    @field_validator("sigma", mode="before")
    @classmethod
    def _sig(cls, v):
        return vec3(v, 0.0, 100.0, False, "sigma")

    @field_validator("length", mode="before")
    @classmethod
    def _len(cls, v):
        v = vec3(v, 0.0, 1e5, True, "length")
        if min(v) < 0.01:  # (> 0 is checked first; shorter scales only make the filters absurdly stiff)
            raise ValueError("expected every length >= 0.01 m")
        return v


class MilSpec(Strict):
    altitude: num(ge=3.048, le=304.8) = Field(description="height above ground for the formulas [m] (10..1000 ft)")
    w20: num(ge=0, le=100.0) = Field(description="mean wind speed at 20 ft (6.1 m) [m/s]")


class GustsMilSpec(Strict):
    """Dryden parameters from the MIL-F-8785C low-altitude formulas (evaluated in feet)."""

    mil_f_8785c: MilSpec


def _gust_kind(v) -> str:
    if isinstance(v, dict):
        return "mil" if "mil_f_8785c" in v else "direct"
    return "mil" if isinstance(v, GustsMilSpec) else "direct"


def _number_or_list(v) -> str:
    return "list" if isinstance(v, (list, tuple)) else "number"


class Wind(Strict):
    mean: Annotated[list[WindComponent], Field(min_length=3, max_length=3)] = Field(
        [0.0, 0.0, 0.0], description="mean wind velocity in the world frame [m/s]")
    gusts: Annotated[Union[Annotated[GustsDirect, Tag("direct")], Annotated[GustsMilSpec, Tag("mil")]],
                     Discriminator(_gust_kind)] = Field(description="Dryden gust parameters")
    airspeed_floor: num(ge=1e-3, le=100.0) = Field(1.0, description="smooth floor of the Dryden airspeed [m/s]")


class Initial(Strict):
    std: Annotated[dict[str, num(ge=0, le=1e4)], Field(max_length=64)] = Field(
        default_factory=dict, description="initial standard deviation per state name (state units)")
    stationary_gusts: bool = Field(False, description="start the gust filters at their stationary covariance")


class Plan(Strict):
    waypoints: Annotated[list[Annotated[list[Coord], Field(min_length=2, max_length=3)]],
                         Field(max_length=MAX_WAYPOINTS)] = Field(description="[x, y] or [x, y, z] per waypoint [m]")
    altitude: Coord | None = Field(None, description="flight altitude for 2-D waypoints [m]")
    times: Annotated[list[num(ge=-MAX_TIME, le=MAX_TIME)], Field(max_length=MAX_WAYPOINTS)] | None = Field(
        None, description="time at each waypoint (corner) [s]")
    speed: Annotated[Union[Annotated[Speed, Tag("number")],
                           Annotated[Annotated[list[Speed], Field(max_length=MAX_WAYPOINTS)], Tag("list")]],
                     Discriminator(_number_or_list)] | None = Field(None, description="ground speed per leg [m/s]")
    blend_time: num(ge=1e-3, le=3600.0) = Field(2.0, description="corner blend window [s]")
    corners: Literal["blend", "planner"] = Field(
        "blend", description="how corners are flown: 'blend' (blend_time windows, the paper's) or 'planner' (the "
        "replanner's: quadrotor windows widened to vehicle.max_acceleration, fixed-wing fillet arcs of its turn "
        "radius; what <name>_replanned.yaml says, so the file flies the trajectory that was verified)")
    start_at_rest: bool | None = Field(None, description="default: true for quadrotor, false for fixed-wing")
    end_at_rest: bool | None = Field(None, description="default: true for quadrotor, false for fixed-wing")
    start_time: Annotated[str, Field(max_length=64)] | None = Field(
        None, description="RFC 3339 UTC time of t = 0 (the operational intent's clock)")

    @field_validator("start_time", mode="before")
    @classmethod
    def _start_time_text(cls, v):
        return coerce_start_time(v)

    @field_validator("start_time")
    @classmethod
    def _start_time(cls, v):
        return check_start_time(v)


class BoxFootprint(Strict):
    center: Vec2 = Field(description="footprint centre [x, y] [m]")
    size: Annotated[list[Length], Field(min_length=2, max_length=2)] = Field(description="footprint size [lx, ly] [m]")
    yaw: num(ge=-2 * math.pi, le=2 * math.pi) = Field(0.0, description="rotation about +z [rad]")


# no "/", no C0/C1 controls, no line/paragraph separators, no bidi overrides or isolates
# no '/', control characters, line/paragraph separators, bidi controls, nor the invisible format
# characters (soft hyphen, zero-width space/joiners, LRM/RLM, word joiner, BOM) that let 'b\u200b01'
# pass for 'b01' in a verdict
OBSTACLE_NAME_PATTERN = (r"^[^/\x00-\x1f\x7f-\x9f\u00ad\u200b-\u200f\u2028\u2029\u202a-\u202e\u2060-\u2064"
                         r"\u2066-\u2069\ufeff]+$")


class Obstacle(Strict):
    name: str = Field(min_length=1, max_length=100, pattern=OBSTACLE_NAME_PATTERN,
                      description="unique name; printable, no '/' (it names MCAP entities)")
    box: BoxFootprint | None = None
    polygon: Annotated[list[Vec2], Field(max_length=MAX_POLYGON_VERTICES)] | None = Field(
        None, description="convex footprint [[x, y], ...] [m]")
    base: Coord = Field(0.0, description="bottom height [m]")
    top: Coord = Field(description="top height [m]")


class TimeSettings(Strict):
    dt: num(gt=0, le=1.0) = Field(0.01, description="nominal and Monte Carlo integration step [s]")
    lc_dt: num(gt=0, le=60.0) = Field(0.1, description="LC step and output interval [s], an even multiple of dt")


class MonteCarlo(Strict):
    runs: Annotated[int, Field(ge=0, le=10_000_000)] = Field(1000, description="number of runs (0 skips)")
    keep_samples: Annotated[int, Field(ge=0, le=1000)] = Field(20, description="sample trajectories kept")


class ScanSettings(Strict):
    check_interval: num(gt=0, le=MAX_DURATION) | None = Field(
        None, description="tube check interval [s], multiple of lc_dt")


class PlannerSettings(Strict):
    # every default comes from sutm.stages.replan.ReplanSettings (one place)
    enabled: bool = True
    algorithm: Literal[PLANNER_NAMES] = Field(_RP.algorithm, description="rrt_star (the paper's informed RRT*) or "
                                              "visibility_graph (exact, convex buffered footprints)")
    bounds: Annotated[list[Vec2], Field(min_length=2, max_length=2)] | None = Field(
        None, description="[[x_min, x_max], [y_min, y_max]] [m]")
    initial_buffer: num(ge=0, le=1e4) = Field(_RP.initial_buffer, description="starting buffer of every obstacle [m]")
    outer_iterations: Annotated[int, Field(ge=1, le=100)] = Field(_RP.outer_iterations, description="M of Algorithm 3")
    n_max: Annotated[int, Field(ge=10, le=1_000_000)] = Field(_RP.n_max, description="N_max inner iterations per outer iteration")
    n_conv: Annotated[int, Field(ge=1, le=1_000_000)] = Field(_RP.n_conv, description="N_conv of Algorithm 3")
    tol: num(gt=0, le=1.0) = Field(_RP.tol, description="relative cost-change tolerance of Algorithm 3")
    step: Length = Field(_RP.step, description="RRT steer distance [m]")
    speed: Speed | None = Field(None, description="ground speed of the replanned path [m/s]")
    verification_rounds: Annotated[int, Field(ge=0, le=10)] = Field(
        DEFAULT_VERIFICATION_ROUNDS, description="MC-in-the-loop rounds: Algorithm 3 runs again with an inflated "
        "covariance when the repaired plan's tube is clear but its Monte Carlo rejects it (0: never)")


MAX_RISK_BUDGET = 0.1  # the largest whole-flight collision budget a SAFE may be about [1]


class RiskSettings(Strict):
    max_collision_probability: num(gt=0, le=MAX_RISK_BUDGET) | None = Field(
        None, description="risk budget: probability per flight that the vehicle ever enters any building "
        f"[1] (default 1 - beta; at most {MAX_RISK_BUDGET:g}: a larger budget is no safety verdict)")


class Propagation(Strict):
    """How the covariance is propagated (issue 20): `linear` is the paper's LC (linearized at the
    nominal); `sigma_point` propagates mean and covariance together over sigma points
    (stages/sigma_point.py) and centres the tube on the propagated mean. alpha, kappa: the
    sigma-point spread alpha sqrt(n + kappa); alpha >= 1 and kappa >= 0 keep every weight >= 0
    for every vehicle (the defaults 1, 0 are the cubature rule)."""

    method: Literal["linear", "sigma_point"] = Field("linear", description="linear (LC, default) or sigma_point")
    alpha: num(ge=1.0, le=10.0) = Field(1.0, description="sigma-point spread factor [-]")
    kappa: num(ge=0.0, le=100.0) = Field(0.0, description="sigma-point spread offset [-]")


class ScenarioFile(Strict):
    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$",
                      description="run name; letters, digits, _ . - (it names the output files, so no paths)")
    description: Annotated[str, Field(max_length=10_000)] = ""
    vehicle: VehicleUnion
    wind: Wind
    initial: Initial = Initial()
    plan: Plan
    obstacles: Annotated[list[Obstacle], Field(max_length=MAX_OBSTACLES)] = Field(default_factory=list)
    beta: Annotated[float, Field(gt=0, lt=1)] = Field(0.999, description="probability level of the ellipsoids")
    time: TimeSettings = TimeSettings()
    monte_carlo: MonteCarlo = MonteCarlo()
    scan: ScanSettings = ScanSettings()
    planner: PlannerSettings = PlannerSettings()
    risk: RiskSettings = RiskSettings()
    propagation: Propagation = Propagation()
    seed: Annotated[int, Field(ge=0, lt=2**63)] = 0
    origin: Origin | None = None          # WGS84 origin of the local ENU frame (x east, y north, z up)
    buildings: Buildings | None = None    # GeoJSON buildings (appended to obstacles after parsing)

    @field_serializer("obstacles")
    def _obstacles_out(self, obstacles):
        """A list of mappings, whether `obstacles` is a list of models or a `table.ObstacleTable`."""
        return [ob.model_dump() for ob in obstacles]


def risk_budget(s: "ScenarioFile") -> float:
    """risk.max_collision_probability, default 1 - beta (per flight, any building)."""
    b = s.risk.max_collision_probability
    return float(1.0 - s.beta) if b is None else float(b)


# union tags pydantic puts into error locations, by the field that carries the union
UNION_TAGS = {"vehicle": {name: v.model for name, v in VEHICLES.items()},
              "gusts": {"direct": GustsDirect, "mil": GustsMilSpec},
              "speed": {"number": None, "list": None}}

