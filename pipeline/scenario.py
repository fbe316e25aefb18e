"""Scenario files: YAML schema, validation with one-line errors, and conversion to stage inputs.

Units are SI (m, s, kg, rad). World frame: x and y horizontal, z up (altitude above ground).
The schema is written with pydantic (strict types, unknown fields rejected, NaN/inf rejected)
so every error carries the dotted path of the offending field; `ScenarioError` turns it into
one line: `FILE: FIELD: what was expected (got VALUE)`.

Hostile input is bounded before it can cost much: the file is read only up to `MAX_FILE_BYTES`,
a pass over the YAML event stream (iterative, no recursion) rejects nesting deeper than
`MAX_DEPTH`, more than `MAX_NODES` values once aliases are expanded (YAML bombs), recursive
aliases, duplicate keys and integer literals too long to convert; a decoded mapping handed to
`parse_scenario` directly gets the same depth/size walk. Every number has a physically generous
range, so no accepted value overflows the stages (e.g. 1e308 is an error, not a run of NaNs).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, Literal, Union

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, ValidationError, field_validator

from sutm.stages.geometry import ObstacleSet, Prism, convexity_problem
from sutm.stages.geometry import self_intersection as _self_intersection  # noqa: F401 (tests use it)
from sutm.stages.models import MODELS
from sutm.stages.models.dryden import mil_f_8785c_low_altitude

# --- size limits (hostile or broken files must fail fast with a clear message) -------------------
MAX_FILE_BYTES = 4 * 1024 * 1024   # a 10,000-waypoint, 10,000-building scenario is well below 2 MB
MAX_DEPTH = 16                     # the schema nests at most 5 levels (obstacles[i].polygon[j][k])
MAX_NODES = 500_000                # YAML values after alias expansion (10,000 boxes ~ 100,000)
MAX_ITEMS = 20_000                 # entries of any one list or mapping (the schema's caps are lower)
MAX_INT_DIGITS = 400               # longest integer literal decoded (floats overflow at ~309 digits)
MAX_WAYPOINTS = 10_000
MAX_OBSTACLES = 10_000
MAX_POLYGON_VERTICES = 100
# --- physical ranges -----------------------------------------------------------------------------
MAX_COORD = 1e7          # |x|, |y|, |z| of any point [m] (10,000 km)
MAX_TIME = 1e7           # |plan.times| [s]
MAX_DURATION = 7200.0    # flight duration [s]
MAX_SPEED = 300.0        # any leg's ground speed [m/s]
MAX_STEPS = 2e7          # integration steps of the flight (duration / dt)

_MSG_LIMIT = 300
_FIELD_LIMIT = 160


def _one_line(text: str, limit: int) -> str:
    """Printable, single-line, bounded text (control characters escaped)."""
    s = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))
    return s if len(s) <= limit else s[: limit - 3] + "..."


class ScenarioError(Exception):
    """A scenario problem, reported as one line naming the file and field."""

    def __init__(self, file: str, field: str, message: str):
        file, field, message = _one_line(file, 500), _one_line(field, _FIELD_LIMIT), _one_line(message, _MSG_LIMIT)
        self.file, self.field, self.message = file, field, message
        super().__init__(f"{file}: {field}: {message}")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


def _num(ge=None, gt=None, le=None, lt=None):
    return Annotated[float, Field(ge=ge, gt=gt, le=le, lt=lt)]


Coord = _num(ge=-MAX_COORD, le=MAX_COORD)
Length = _num(gt=0, le=MAX_COORD)
Vec2 = Annotated[list[Coord], Field(min_length=2, max_length=2)]
Gain = _num(gt=0, le=1e3)
Speed = _num(gt=0, le=MAX_SPEED)
WindComponent = _num(ge=-100.0, le=100.0)


def _vec3(v, lo: float, hi: float, lo_open: bool, name: str):
    """Accept a scalar (broadcast to 3) or a list of 3 numbers, each in [lo, hi] ((lo, hi] if lo_open)."""
    if isinstance(v, bool) or not isinstance(v, (int, float, list, tuple)):
        raise ValueError(f"expected a number or a list of 3 numbers for {name}")
    if isinstance(v, (int, float)):
        v = [v, v, v]
    if len(v) != 3 or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in v):
        raise ValueError(f"expected a number or a list of 3 numbers for {name}")
    try:
        v = [float(a) for a in v]
    except OverflowError:
        raise ValueError(f"expected finite numbers for {name}") from None
    if not all(math.isfinite(a) for a in v):
        raise ValueError(f"expected finite numbers for {name}")
    if lo_open and not all(a > lo for a in v):
        raise ValueError(f"expected every {name} > {lo:g}")
    if not lo_open and not all(a >= lo for a in v):
        raise ValueError(f"expected every {name} >= {lo:g}")
    if not all(a <= hi for a in v):
        raise ValueError(f"expected every {name} <= {hi:g}")
    return v


class QuadrotorGains(_Strict):
    """Dynamic-extension controller gains (A3-A5), diagonal; scalar or per axis [1/s]."""

    k_q: list[float] = Field((1.0, 1.0, 1.0), description="K_q, error-to-sliding-variable gain [1/s]")
    k_a: list[float] = Field((1.0, 1.0, 1.0), description="K_a, velocity-error gain [1/s]")
    lambda_q: list[float] = Field((1.0, 1.0, 1.0), description="Lambda_q, sliding-variable gain [1/s]")

    @field_validator("k_q", "lambda_q", mode="before")
    @classmethod
    def _pos(cls, v):
        return _vec3(v, 0.0, 1e3, True, "gain")

    @field_validator("k_a", mode="before")
    @classmethod
    def _nonneg(cls, v):
        return _vec3(v, 0.0, 1e3, False, "gain")


class QuadrotorVehicle(_Strict):
    type: Literal["quadrotor"]
    mass: _num(gt=0, le=1e4) = Field(description="vehicle mass [kg]")
    air_density: _num(gt=0, le=10.0) = Field(1.225, description="air density rho [kg/m^3]")
    reference_area: _num(gt=0, le=1e3) = Field(description="drag reference area S [m^2]")
    drag_coefficient: _num(ge=0, le=100.0) = Field(description="drag coefficient C_D [-]")
    gains: QuadrotorGains = QuadrotorGains()


class FixedWingGains(_Strict):
    """Inner/outer-loop gains of appendix B."""

    kappa_mu: Gain = Field(1.0, description="bank per heading error, mu = kappa_mu (psi_des - psi) [-]")
    kappa_cl: Gain = Field(1.0, description="lift coefficient per flight-path error [1/rad]")
    kappa_t1: Gain = Field(5.0, description="thrust lag rate [1/s]")
    kappa_t2: Gain = Field(2.0, description="thrust per airspeed error [N s/m]")
    kappa_h: Gain = Field(0.3, description="altitude loop gain [1/s]")
    kappa_eta: Gain = Field(0.3, description="lateral position gain kappa [1/s]")
    lambda_f: Annotated[list[Gain], Field(min_length=2, max_length=2)] = Field(
        [0.5, 0.5], description="lateral loop Lambda_f diagonal [1/s]")


class FixedWingVehicle(_Strict):
    type: Literal["fixed_wing"]
    mass: _num(gt=0, le=1e4) = Field(description="vehicle mass [kg]")
    air_density: _num(gt=0, le=10.0) = Field(1.225, description="air density rho [kg/m^3]")
    wing_area: _num(gt=0, le=1e3) = Field(description="wing area S [m^2]")
    cd0: _num(ge=0, le=10.0) = Field(description="zero-lift drag coefficient C_D0 [-]")
    k_induced: _num(ge=0, le=10.0) = Field(description="drag-polar factor K in C_D = C_D0 + K C_L^2 [-]")
    gravity: _num(gt=0, le=100.0) = Field(9.80665, description="gravitational acceleration [m/s^2]")
    gains: FixedWingGains = FixedWingGains()


class GustsDirect(_Strict):
    """Dryden parameters given directly. Quadrotor: per inertial axis (x, y, z); fixed-wing: u, v, w."""

    sigma: list[float] = Field(description="gust RMS per channel [m/s], >= 0")
    length: list[float] = Field(description="scale length per channel [m], > 0")

    @field_validator("sigma", mode="before")
    @classmethod
    def _sig(cls, v):
        return _vec3(v, 0.0, 100.0, False, "sigma")

    @field_validator("length", mode="before")
    @classmethod
    def _len(cls, v):
        v = _vec3(v, 0.0, 1e5, True, "length")
        if min(v) < 0.01:  # (> 0 is checked first; shorter scales only make the filters absurdly stiff)
            raise ValueError("expected every length >= 0.01 m")
        return v


class MilSpec(_Strict):
    altitude: _num(ge=3.048, le=304.8) = Field(description="height above ground for the formulas [m] (10..1000 ft)")
    w20: _num(ge=0, le=100.0) = Field(description="mean wind speed at 20 ft (6.1 m) [m/s]")


class GustsMilSpec(_Strict):
    """Dryden parameters from the MIL-F-8785C low-altitude formulas (evaluated in feet)."""

    mil_f_8785c: MilSpec


def _gust_kind(v) -> str:
    if isinstance(v, dict):
        return "mil" if "mil_f_8785c" in v else "direct"
    return "mil" if isinstance(v, GustsMilSpec) else "direct"


def _number_or_list(v) -> str:
    return "list" if isinstance(v, (list, tuple)) else "number"


class Wind(_Strict):
    mean: Annotated[list[WindComponent], Field(min_length=3, max_length=3)] = Field(
        [0.0, 0.0, 0.0], description="mean wind velocity in the world frame [m/s]")
    gusts: Annotated[Union[Annotated[GustsDirect, Tag("direct")], Annotated[GustsMilSpec, Tag("mil")]],
                     Discriminator(_gust_kind)] = Field(description="Dryden gust parameters")
    airspeed_floor: _num(ge=1e-3, le=100.0) = Field(1.0, description="smooth floor of the Dryden airspeed [m/s]")


class Initial(_Strict):
    std: Annotated[dict[str, _num(ge=0, le=1e4)], Field(max_length=64)] = Field(
        default_factory=dict, description="initial standard deviation per state name (state units)")
    stationary_gusts: bool = Field(False, description="start the gust filters at their stationary covariance")


class Plan(_Strict):
    waypoints: Annotated[list[Annotated[list[Coord], Field(min_length=2, max_length=3)]],
                         Field(max_length=MAX_WAYPOINTS)] = Field(description="[x, y] or [x, y, z] per waypoint [m]")
    altitude: Coord | None = Field(None, description="flight altitude for 2-D waypoints [m]")
    times: Annotated[list[_num(ge=-MAX_TIME, le=MAX_TIME)], Field(max_length=MAX_WAYPOINTS)] | None = Field(
        None, description="time at each waypoint (corner) [s]")
    speed: Annotated[Union[Annotated[Speed, Tag("number")],
                           Annotated[Annotated[list[Speed], Field(max_length=MAX_WAYPOINTS)], Tag("list")]],
                     Discriminator(_number_or_list)] | None = Field(None, description="ground speed per leg [m/s]")
    blend_time: _num(ge=1e-3, le=3600.0) = Field(2.0, description="corner blend window [s]")
    start_at_rest: bool | None = Field(None, description="default: true for quadrotor, false for fixed-wing")
    end_at_rest: bool | None = Field(None, description="default: true for quadrotor, false for fixed-wing")


class BoxFootprint(_Strict):
    center: Vec2 = Field(description="footprint centre [x, y] [m]")
    size: Annotated[list[Length], Field(min_length=2, max_length=2)] = Field(description="footprint size [lx, ly] [m]")
    yaw: _num(ge=-2 * math.pi, le=2 * math.pi) = Field(0.0, description="rotation about +z [rad]")


OBSTACLE_NAME_PATTERN = r"^[^/\x00-\x1f\x7f]+$"


class Obstacle(_Strict):
    name: str = Field(min_length=1, max_length=100, pattern=OBSTACLE_NAME_PATTERN,
                      description="unique name; printable, no '/' (it names MCAP entities)")
    box: BoxFootprint | None = None
    polygon: Annotated[list[Vec2], Field(max_length=MAX_POLYGON_VERTICES)] | None = Field(
        None, description="convex footprint [[x, y], ...] [m]")
    base: Coord = Field(0.0, description="bottom height [m]")
    top: Coord = Field(description="top height [m]")


class TimeSettings(_Strict):
    dt: _num(gt=0, le=1.0) = Field(0.01, description="nominal and Monte Carlo integration step [s]")
    lc_dt: _num(gt=0, le=60.0) = Field(0.1, description="LC step and output interval [s], an even multiple of dt")


class MonteCarlo(_Strict):
    runs: Annotated[int, Field(ge=0, le=10_000_000)] = Field(1000, description="number of runs (0 skips)")
    keep_samples: Annotated[int, Field(ge=0, le=1000)] = Field(20, description="sample trajectories kept")


class ScanSettings(_Strict):
    check_interval: _num(gt=0, le=MAX_DURATION) | None = Field(
        None, description="tube check interval [s], multiple of lc_dt")


class PlannerSettings(_Strict):
    enabled: bool = True
    bounds: Annotated[list[Vec2], Field(min_length=2, max_length=2)] | None = Field(
        None, description="[[x_min, x_max], [y_min, y_max]] [m]")
    initial_buffer: _num(ge=0, le=1e4) = Field(5.0, description="starting buffer of every obstacle [m]")
    outer_iterations: Annotated[int, Field(ge=1, le=100)] = Field(12, description="M of Algorithm 3")
    n_max: Annotated[int, Field(ge=10, le=1_000_000)] = Field(3000, description="N_max inner iterations per outer iteration")
    n_conv: Annotated[int, Field(ge=1, le=1_000_000)] = Field(300, description="N_conv of Algorithm 3")
    tol: _num(gt=0, le=1.0) = Field(1e-3, description="relative cost-change tolerance of Algorithm 3")
    step: Length = Field(25.0, description="RRT steer distance [m]")
    speed: Speed | None = Field(None, description="ground speed of the replanned path [m/s]")


class ScenarioFile(_Strict):
    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$",
                      description="run name; letters, digits, _ . - (it names the output files, so no paths)")
    description: Annotated[str, Field(max_length=10_000)] = ""
    vehicle: Annotated[Union[QuadrotorVehicle, FixedWingVehicle], Field(discriminator="type")]
    wind: Wind
    initial: Initial = Initial()
    plan: Plan
    obstacles: Annotated[list[Obstacle], Field(max_length=MAX_OBSTACLES)] = Field(default_factory=list)
    beta: Annotated[float, Field(gt=0, lt=1)] = Field(0.999, description="probability level of the ellipsoids")
    time: TimeSettings = TimeSettings()
    monte_carlo: MonteCarlo = MonteCarlo()
    scan: ScanSettings = ScanSettings()
    planner: PlannerSettings = PlannerSettings()
    seed: Annotated[int, Field(ge=0, lt=2**63)] = 0


# --- error formatting ----------------------------------------------------------------------------

# union tags pydantic puts into error locations, by the field that carries the union
_TAGS = {"vehicle": {"quadrotor": QuadrotorVehicle, "fixed_wing": FixedWingVehicle},
         "gusts": {"direct": GustsDirect, "mil": GustsMilSpec},
         "speed": {"number": None, "list": None}}
_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _format_path(loc) -> str:
    """('plan', 'waypoints', 3, 0) -> 'plan.waypoints[3][0]'; odd keys shown as ['...']."""
    parts: list[str] = []
    prev = None
    for item in loc:
        if isinstance(prev, str) and prev in _TAGS and isinstance(item, str) and item in _TAGS[prev]:
            prev = None
            continue  # a union tag, not a field
        if item == "[key]":
            continue  # pydantic's marker for "the key of the previous item"
        if isinstance(item, int) and not isinstance(item, bool):
            parts.append(f"[{item}]")
        elif isinstance(item, str) and _IDENT.match(item) and len(item) <= 60:
            parts.append(("." if parts else "") + item)
        else:
            shown = repr(item)
            parts.append(f"[{shown[:40] + '...' if len(shown) > 40 else shown}]")
        prev = item
    return "".join(parts) or "(top level)"


def _unwrap_model(annotation):
    """The pydantic model inside an annotation (Optional/list/Annotated/Union), or None."""
    import typing

    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        m = _unwrap_model(arg)
        if m is not None:
            return m
    return None


def _allowed_fields(loc) -> list[str] | None:
    """Field names accepted at the mapping that holds loc[-1] (for 'unknown field' messages)."""
    model = ScenarioFile
    prev = None
    for item in loc[:-1]:
        if isinstance(item, int):
            prev = item
            continue
        if isinstance(prev, str) and prev in _TAGS and item in _TAGS[prev]:
            model = _TAGS[prev][item] or model
            prev = None
            continue
        f = model.model_fields.get(item) if isinstance(item, str) else None
        if f is None:
            return None
        model = _unwrap_model(f.annotation)
        if model is None:
            return None
        prev = item
    return list(model.model_fields)


def _shown(value) -> str:
    try:
        s = repr(value)
    except Exception:  # noqa: BLE001 - e.g. a recursive structure
        s = f"<{type(value).__name__}>"
    return s if len(s) <= 60 else s[:57] + "..."


def _explain(err: dict) -> tuple[str | None, str]:
    """(field override or None, message) for one pydantic error."""
    typ = err.get("type", "")
    ctx = err.get("ctx") or {}
    loc = err.get("loc", ())
    got = f" (got {_shown(err['input'])})" if "input" in err else ""
    if typ == "extra_forbidden":
        allowed = _allowed_fields(loc)
        return None, "unknown field" + (f" (expected one of: {', '.join(allowed)})" if allowed else "")
    if typ == "missing":
        return None, "required field is missing"
    if typ == "union_tag_not_found":
        return _format_path(tuple(loc) + (ctx.get("discriminator", "type").strip("'"),)), \
            "required field is missing (expected 'quadrotor' or 'fixed_wing')"
    if typ == "union_tag_invalid":
        return None, f"expected type to be one of {ctx.get('expected_tags', '')} (got {_shown(ctx.get('tag'))})"
    if typ in ("too_short", "too_long"):
        n = ctx.get("min_length" if typ == "too_short" else "max_length")
        what = "at least" if typ == "too_short" else "at most"
        unit = "characters" if isinstance(err.get("input"), str) else "items"
        actual = ctx.get("actual_length")
        if actual is None and hasattr(err.get("input"), "__len__"):
            actual = len(err["input"])
        return None, f"expected {what} {n} {unit} (got {actual})"
    if typ in ("string_too_short", "string_too_long"):
        n = ctx.get("min_length" if typ == "string_too_short" else "max_length")
        what = "at least" if typ == "string_too_short" else "at most"
        return None, f"expected {what} {n} characters (got {len(err.get('input', ''))})"
    if typ == "string_pattern_mismatch":
        if loc and loc[-1] == "name" and len(loc) == 1:
            return None, "expected letters, digits, _ . - only, starting with a letter or digit" + got
        if ctx.get("pattern") == OBSTACLE_NAME_PATTERN:
            return None, "expected printable characters without '/'" + got
        return None, f"expected text matching {ctx.get('pattern')}" + got
    bound = {"greater_than": ("gt", "greater than"), "greater_than_equal": ("ge", "greater than or equal to"),
             "less_than": ("lt", "less than"), "less_than_equal": ("le", "less than or equal to")}.get(typ)
    if bound and bound[0] in ctx:
        limit = ctx[bound[0]]
        shown = f"{limit:g}" if isinstance(limit, float) else str(limit)
        return None, f"expected {bound[1]} {shown}" + got
    if typ == "finite_number":
        return None, "expected a finite number" + got
    if typ in ("model_type", "model_attributes_type", "dict_type"):
        return None, "expected a mapping of fields" + got
    msg = str(err.get("msg", "invalid value"))
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    msg = msg.replace("Input should be", "expected").replace("Keys should be strings", "expected text keys")
    return None, msg + got


# --- reading YAML --------------------------------------------------------------------------------

_LOADER_BASE = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml when available (faster)


class _BadValue(yaml.constructor.ConstructorError):
    """A scalar the YAML constructor could not decode (e.g. an impossible date)."""


class _Loader(_LOADER_BASE):
    """Safe loader whose value-decoding failures (ValueError etc. from the constructors) become
    YAML errors carrying the node's position."""

    def construct_object(self, node, deep=False):
        try:
            return super().construct_object(node, deep)
        except yaml.YAMLError:
            raise
        except (ValueError, TypeError, KeyError, AttributeError, OverflowError, IndexError) as exc:
            raise _BadValue(None, None, f"{type(exc).__name__}: {exc}",
                            node.start_mark) from None


_RESOLVER = yaml.resolver.Resolver()
_INT_TAG = "tag:yaml.org,2002:int"


class _Fail(Exception):
    def __init__(self, path, message):
        self.path, self.message = path, message


def _scan_yaml(text: str, find: tuple[int, int] | None = None):
    """One pass over the YAML events (no recursion, no construction): depth, expanded size,
    recursive aliases, duplicate keys, integer literal length. Raises _Fail(path, message).
    With `find=(line, column)` (0-based), returns the path of the node starting there instead."""
    E = yaml.events
    stack: list[list] = []  # [kind 'map'|'seq', path, index-or-expect_key, keys{}, current key, anchor]
    anchor_size: dict[str, int] = {}
    open_anchors: set[str] = set()
    sizes: list[int] = []   # expanded node count per open collection
    total = 0
    aliases = False
    loader = _LOADER_BASE(text)
    try:
        while loader.check_event():
            ev = loader.get_event()
            if isinstance(ev, (E.StreamStartEvent, E.StreamEndEvent, E.DocumentStartEvent, E.DocumentEndEvent)):
                continue
            if isinstance(ev, E.CollectionEndEvent):
                frame = stack.pop()
                size = sizes.pop()
                if frame[5] is not None:
                    anchor_size[frame[5]] = size
                    open_anchors.discard(frame[5])
                if sizes:
                    sizes[-1] += size
                _after_node(stack)
                continue
            # a node starts: where is it?
            is_key = False
            if not stack:
                path = ()
            elif stack[-1][0] == "seq":
                path = stack[-1][1] + (stack[-1][2],)
                stack[-1][2] += 1
                if stack[-1][2] > MAX_ITEMS:
                    raise _Fail(stack[-1][1], f"expected at most {MAX_ITEMS:,} items (got more)")
            elif stack[-1][2]:  # mapping, expecting a key
                is_key = True
                path = stack[-1][1] + ("<key>",)
            else:
                path = stack[-1][1] + (stack[-1][4],)
            mark = ev.start_mark
            if find is not None and mark is not None and (mark.line, mark.column) == find and not is_key:
                return path
            if isinstance(ev, E.AliasEvent):
                aliases = True
                if ev.anchor in open_anchors:
                    raise _Fail(path, f"expected no recursive alias (*{ev.anchor} refers to a node that contains it)")
                size = anchor_size.get(ev.anchor, 1)
            elif isinstance(ev, E.ScalarEvent):
                size = 1
                tag = ev.tag
                if ev.implicit[0] and (tag is None or tag == "!"):
                    tag = _RESOLVER.resolve(yaml.ScalarNode, ev.value, (True, False))
                if tag in (_INT_TAG, "!!int") and len(ev.value) > MAX_INT_DIGITS:
                    raise _Fail(path, f"expected a number of at most {MAX_INT_DIGITS} digits "
                                      f"(got {len(ev.value)} characters)")
                if ev.anchor is not None:
                    anchor_size[ev.anchor] = 1
            else:  # collection start
                size = 1
                if len(stack) + 1 > MAX_DEPTH:
                    raise _Fail(path, f"expected at most {MAX_DEPTH} levels of nesting")
            total += size
            if total > MAX_NODES:
                raise _Fail(path, f"expected at most {MAX_NODES:,} values in the file" +
                            (" once YAML aliases are expanded (a YAML bomb?)" if aliases else ""))
            if is_key:
                frame = stack[-1]
                key = ev.value if isinstance(ev, E.ScalarEvent) else "?"
                if isinstance(ev, E.ScalarEvent) and key != "<<":
                    if key in frame[3]:
                        raise _Fail(frame[1] + (key,), f"expected each key once (duplicate; first at line {frame[3][key]})")
                    frame[3][key] = (mark.line + 1) if mark is not None else "?"
                    if len(frame[3]) > MAX_ITEMS:
                        raise _Fail(frame[1], f"expected at most {MAX_ITEMS:,} items (got more)")
                frame[4] = key
            if isinstance(ev, E.CollectionStartEvent):
                if ev.anchor is not None:
                    open_anchors.add(ev.anchor)
                kind = "map" if isinstance(ev, E.MappingStartEvent) else "seq"
                stack.append([kind, path, True if kind == "map" else 0, {}, None, ev.anchor])
                sizes.append(size)
                continue
            if sizes:
                sizes[-1] += size
            _after_node(stack)
    finally:
        loader.dispose()
    return None


def _after_node(stack) -> None:
    """A node just ended inside the top frame: a mapping alternates key / value."""
    if not stack or stack[-1][0] != "map":
        return
    stack[-1][2] = not stack[-1][2]


def _read_yaml(path: Path) -> tuple[dict, str]:
    label = str(path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ScenarioError(label, "(file)", "file not found") from None
    except IsADirectoryError:
        raise ScenarioError(label, "(file)", "expected a file (got a directory)") from None
    except OSError as exc:
        raise ScenarioError(label, "(file)", f"cannot read: {exc.strerror or exc}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ScenarioError(label, "(file)", f"expected a file of at most {MAX_FILE_BYTES // 2**20} MB "
                                             f"(got more than {MAX_FILE_BYTES:,} bytes)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(label, "(file)", f"expected UTF-8 text (got byte 0x{raw[exc.start]:02x} "
                                             f"at offset {exc.start})") from None
    try:
        _scan_yaml(text)
        data = yaml.load(text, Loader=_Loader)  # noqa: S506 - a safe loader
    except _Fail as exc:
        raise ScenarioError(label, _format_path(exc.path), exc.message) from None
    except yaml.reader.ReaderError as exc:
        raise ScenarioError(label, "(yaml)", f"expected printable text (got character #x{exc.character:x} "
                                             f"at offset {exc.position}: {exc.reason})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "an unknown position"
        problem = getattr(exc, "problem", None) or "syntax error"
        if isinstance(exc, yaml.constructor.ConstructorError) and mark is not None:
            try:
                found = _scan_yaml(text, (mark.line, mark.column))
            except Exception:  # noqa: BLE001 - best effort: fall back to the position
                found = None
            if found is not None:
                raise ScenarioError(label, _format_path(found),
                                    f"expected a value YAML can decode (got {problem} at {where})") from None
        raise ScenarioError(label, "(yaml)", f"malformed YAML at {where}: {problem}") from None
    except RecursionError:
        raise ScenarioError(label, "(yaml)", f"expected at most {MAX_DEPTH} levels of nesting") from None
    if not isinstance(data, dict):
        got = "an empty file" if data is None else f"a {type(data).__name__}"
        raise ScenarioError(label, "(top level)", f"expected a mapping of fields (got {got})")
    return data, text


def _check_tree(data, label: str) -> None:
    """Bounded walk of decoded data (iterative): depth, item counts, total size; catches cycles."""
    stack = [(data, 0, ())]
    count = 0
    while stack:
        obj, depth, path = stack.pop()
        count += 1
        if count > MAX_NODES:
            raise ScenarioError(label, _format_path(path), f"expected at most {MAX_NODES:,} values in all")
        if isinstance(obj, (dict, list, tuple)):
            if depth >= MAX_DEPTH:
                raise ScenarioError(label, _format_path(path), f"expected at most {MAX_DEPTH} levels of nesting")
            if len(obj) > MAX_ITEMS:
                raise ScenarioError(label, _format_path(path), f"expected at most {MAX_ITEMS:,} items (got {len(obj):,})")
            if isinstance(obj, dict):
                for k, v in obj.items():
                    stack.append((v, depth + 1, path + (k,)))
            else:
                for i, v in enumerate(obj):
                    stack.append((v, depth + 1, path + (i,)))


def parse_scenario(data: dict, label: str = "<scenario>") -> ScenarioFile:
    """Validate a decoded YAML mapping; raises ScenarioError (first problem only)."""
    if not isinstance(data, dict):
        raise ScenarioError(label, "(top level)", f"expected a mapping of fields (got a {type(data).__name__})")
    _check_tree(data, label)
    try:
        scn = ScenarioFile.model_validate(data)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        field, message = _explain(err)
        raise ScenarioError(label, field or _format_path(err["loc"]), message) from None
    check_consistency(scn, label)
    return scn


def load_scenario(path: str | Path) -> tuple[ScenarioFile, str]:
    """Read, validate and cross-check a scenario file; returns (scenario, yaml text)."""
    p = Path(path)
    data, text = _read_yaml(p)
    return parse_scenario(data, str(p)), text


def _inside(prism: Prism, p: np.ndarray) -> bool:
    """p (3,) strictly inside the footprint and base <= z < top (a roof-top start is outside)."""
    A, b = prism.halfspaces()
    K = len(prism.footprint)
    return bool(np.all(A[:K, :2] @ p[:2] < b[:K]) and prism.z_min <= p[2] < prism.z_max)


def _fmt(v) -> str:
    return "[" + ", ".join(f"{float(a):g}" for a in v) + "]"


def check_consistency(s: ScenarioFile, label: str) -> None:
    """Cross-field checks that the per-field schema cannot express."""
    def fail(field, msg):
        raise ScenarioError(label, field, msg)

    model = MODELS[s.vehicle.type]
    if s.vehicle.mass < 1e-3:  # (> 0 is the schema's message; below a gram the accelerations overflow)
        fail("vehicle.mass", f"expected at least 0.001 kg (got {s.vehicle.mass:g})")
    if s.monte_carlo.runs == 1:
        fail("monte_carlo.runs", "expected 0 (no Monte Carlo) or at least 2 runs (got 1)")
    wp = s.plan.waypoints
    if len(wp) < 2:
        fail("plan.waypoints", f"expected at least two waypoints (got {len(wp)})")
    dims = {len(w) for w in wp}
    if len(dims) != 1 or dims.pop() not in (2, 3):
        fail("plan.waypoints", "expected every waypoint as [x, y] or every one as [x, y, z]")
    for i, w in enumerate(wp):  # the schema already bounds them; kept for direct model construction
        if not all(math.isfinite(a) for a in w):
            fail(f"plan.waypoints[{i}]", "expected finite numbers")
        if any(abs(a) > MAX_COORD for a in w):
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
            fail("plan.times", f"expected one time per waypoint ({len(wp)}) (got {len(s.plan.times)})")
        dt_leg = np.diff(np.asarray(s.plan.times, float))
        if np.any(dt_leg <= 0):
            i = int(np.argmax(dt_leg <= 0))
            fail("plan.times", f"expected strictly increasing times (got {s.plan.times[i]:g} then "
                               f"{s.plan.times[i + 1]:g} s at waypoints {i} and {i + 1})")
        leg_speed = legs / dt_leg
        if np.any(leg_speed > MAX_SPEED):
            i = int(np.argmax(leg_speed > MAX_SPEED))
            fail(f"plan.times[{i + 1}]", f"expected a leg speed of at most {MAX_SPEED:g} m/s "
                                         f"(got {leg_speed[i]:.4g} m/s from waypoint {i} to {i + 1})")
    if isinstance(s.plan.speed, list) and len(s.plan.speed) != len(wp) - 1:
        fail("plan.speed", f"expected one speed per leg ({len(wp) - 1}) or a single number (got {len(s.plan.speed)})")
    ct = corner_times(s)
    duration = float(ct[-1] - ct[0])
    if not duration <= MAX_DURATION:
        fail("plan", f"expected a flight of at most 2 h (got {duration:.0f} s)")
    ratio = s.time.lc_dt / s.time.dt
    if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) % 2 != 0 or round(ratio) < 2:
        fail("time.lc_dt", f"expected an even multiple of time.dt ({s.time.dt:g} s) (got {s.time.lc_dt:g} s)")
    if duration / s.time.dt > MAX_STEPS:
        fail("time.dt", f"expected at most {MAX_STEPS:.0e} integration steps over the flight "
                        f"(got {duration / s.time.dt:.3g} for {duration:.0f} s at dt = {s.time.dt:g} s)")
    if s.scan.check_interval is not None:
        r = s.scan.check_interval / s.time.lc_dt
        if abs(r - round(r)) > 1e-9 * r or round(r) < 1:
            fail("scan.check_interval", f"expected a multiple of time.lc_dt ({s.time.lc_dt:g} s) "
                                        f"(got {s.scan.check_interval:g} s)")
    for name in s.initial.std:
        if name not in model.state_names:
            fail(_format_path(("initial", "std", name)),
                 f"unknown state (expected one of the {s.vehicle.type} states: {', '.join(model.state_names)})")
    names: dict[str, int] = {}
    for i, ob in enumerate(s.obstacles):
        where = f"obstacles[{i}]"
        if (ob.box is None) == (ob.polygon is None):
            fail(where, "expected exactly one of 'box' or 'polygon'")
        if not ob.top > ob.base:
            fail(f"{where}.top", f"expected top > base ({ob.base:g} m) (got {ob.top:g} m)")
        if ob.name in names:
            fail(f"{where}.name", f"expected a unique name ({ob.name!r} is also obstacles[{names[ob.name]}])")
        names[ob.name] = i
        if ob.polygon is not None:
            v = np.asarray(ob.polygon, float)
            if len(v) < 3:
                fail(f"{where}.polygon", f"expected a convex footprint of at least 3 vertices (got {len(v)})")
            e = np.linalg.norm(np.roll(v, -1, axis=0) - v, axis=1)
            if np.any(e == 0):
                k = int(np.argmax(e == 0))
                fail(f"{where}.polygon", f"expected a convex footprint; vertices {k} and {(k + 1) % len(v)} are equal")
            problem = convexity_problem(v)  # the one validator (names crossing edges)
            if problem:
                fail(f"{where}.polygon", f"expected a convex footprint; it {problem}")
    if s.obstacles:
        obstacles = obstacle_set(s)
        lo = np.array([p.footprint.min(axis=0) for p in obstacles.prisms])
        hi = np.array([p.footprint.max(axis=0) for p in obstacles.prisms])
        for i, which in ((0, "start"), (len(pts) - 1, "goal")):
            near = np.flatnonzero(np.all((lo < pts[i, :2]) & (pts[i, :2] < hi), axis=1))
            for prism in (obstacles.prisms[k] for k in near):
                if _inside(prism, pts[i]):
                    fail(f"plan.waypoints[{i}]", f"expected the {which} outside every obstacle (got "
                                                 f"{_fmt(pts[i])}, inside {prism.name!r} between z = "
                                                 f"{prism.z_min:g} and {prism.z_max:g} m)")
        if s.planner.enabled and s.plan.altitude is not None and s.planner.initial_buffer > 0:
            # the planner grows every obstacle at the flight altitude by initial_buffer; it needs
            # start and goal outside the grown footprints (halfspace distance > buffer)
            buf = s.planner.initial_buffer
            alt = float(s.plan.altitude)
            for i, which in ((0, "start"), (len(pts) - 1, "goal")):
                near = np.flatnonzero(np.all((lo - buf - 1.0 < pts[i, :2]) & (pts[i, :2] < hi + buf + 1.0), axis=1))
                for prism in (obstacles.prisms[k] for k in near):
                    if not prism.z_min <= alt <= prism.z_max:
                        continue
                    A, b = prism.halfspaces()
                    K = len(prism.footprint)
                    dist = float(np.max(A[:K, :2] @ pts[i, :2] - b[:K]))
                    if dist <= buf + 1e-6:
                        fail("planner.initial_buffer", f"expected less than {dist:.4g} m, the {which}'s distance "
                                                       f"to {prism.name!r} (got {buf:g} m: the planner's grown "
                                                       f"obstacle would contain the {which})")
    if s.vehicle.type == "fixed_wing":
        _check_fixed_wing(s, pts, ct, fail)
    if s.planner.bounds is not None:
        (x0, x1), (y0, y1) = s.planner.bounds
        if not (x1 > x0 and y1 > y0):
            fail("planner.bounds", f"expected [[x_min, x_max], [y_min, y_max]] with min < max "
                                   f"(got {_fmt(s.planner.bounds[0])}, {_fmt(s.planner.bounds[1])})")
        out = (pts[:, 0] < x0) | (pts[:, 0] > x1) | (pts[:, 1] < y0) | (pts[:, 1] > y1)
        if np.any(out):
            i = int(np.argmax(out))
            fail(f"plan.waypoints[{i}]", f"expected a waypoint inside planner.bounds "
                                         f"[[{x0:g}, {x1:g}], [{y0:g}, {y1:g}]] (got {_fmt(pts[i, :2])})")
    if s.planner.enabled and s.planner.speed is not None:
        straight = float(np.linalg.norm(pts[-1, :2] - pts[0, :2]))
        if straight / s.planner.speed > MAX_DURATION:
            fail("planner.speed", f"expected a speed that flies start to goal within 2 h "
                                  f"(got {s.planner.speed:g} m/s for {straight:.0f} m)")
        if straight / s.planner.speed / s.time.dt > MAX_STEPS:
            fail("planner.speed", f"expected at most {MAX_STEPS:.0e} integration steps for the replanned flight")


def _check_fixed_wing(s: ScenarioFile, pts: np.ndarray, ct: np.ndarray, fail) -> None:
    """The fixed-wing's controller divides by V_des and by cos(gamma): its desired air-relative
    velocity must stay >= 1 m/s and flatter than ~78 deg on every leg and through every blended corner."""
    if s.plan.start_at_rest:
        fail("plan.start_at_rest", "a fixed-wing cannot start or end at rest (V_des = 0)")
    if s.plan.end_at_rest:
        fail("plan.end_at_rest", "a fixed-wing cannot start or end at rest (V_des = 0)")
    v = np.diff(pts, axis=0) / np.diff(ct)[:, None]
    vair = v - np.asarray(s.wind.mean)
    horiz = np.linalg.norm(vair[:, :2], axis=1)
    speed = np.linalg.norm(vair, axis=1)
    if np.any(speed < 1.0):
        i = int(np.argmax(speed < 1.0))
        fail(f"plan.waypoints[{i + 1}]", f"expected a leg airspeed of at least 1 m/s for the fixed-wing "
                                         f"(V_des = 0; got {speed[i]:.3g} m/s)")
    if np.any(horiz < 0.2 * speed):
        i = int(np.argmax(horiz < 0.2 * speed))
        fail(f"plan.waypoints[{i + 1}]", "expected a fixed-wing leg flatter than ~78 deg (the controller is "
                                         f"singular at +-90 deg pitch; got {math.degrees(math.asin(min(1.0, abs(vair[i, 2]) / speed[i]))):.1f} deg)")
    if len(vair) >= 2:
        # inside corner j's window the desired velocity is (1 - S) v_{j-1} + S v_j, S in [0, 1]
        S = np.linspace(0.0, 1.0, 65)[None, :, None]
        blend = (1.0 - S) * vair[:-1, None, :] + S * vair[1:, None, :]  # (corners, 65, 3)
        bs = np.linalg.norm(blend, axis=2)
        bh = np.linalg.norm(blend[..., :2], axis=2)
        slow = bs.min(axis=1) < 1.0
        if np.any(slow):
            j = int(np.argmax(slow))
            fail(f"plan.waypoints[{j + 1}]", f"expected the fixed-wing's blended turn at this waypoint to keep "
                                             f"an airspeed of at least 1 m/s (V_des = 0 mid-turn; got "
                                             f"{bs[j].min():.3g} m/s: the plan reverses direction)")
        steep = np.any(bh < 0.2 * bs, axis=1)
        if np.any(steep):
            j = int(np.argmax(steep))
            fail(f"plan.waypoints[{j + 1}]", "expected the fixed-wing's blended turn at this waypoint flatter "
                                             "than ~78 deg (the controller is singular at +-90 deg pitch)")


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
