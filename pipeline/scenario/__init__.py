"""Scenario files: YAML schema, validation with one-line errors, and conversion to stage inputs.

Units are SI (m, s, kg, rad). World frame: x and y horizontal, z up (altitude above ground).
`load_scenario(path)` reads (bounded, `safe_yaml`), validates (strict pydantic schema, `schema`
and `vehicles/`) and cross-checks (`checks`) a file; every problem is a `ScenarioError` whose text
is one line `FILE: FIELD: what was expected (got VALUE)` (`errors`). `prepare` (`build`) turns
the validated scenario into the typed inputs of the stages.

A plan of [x, y, z] waypoints that are all at one height is returned in the equivalent form
[x, y] waypoints with `plan.altitude` (one representation of a constant-altitude plan downstream).
"""

from __future__ import annotations

from pathlib import Path

from pydantic import ValidationError

from .build import (PreparedRun, corner_times, desired_for, flight_altitude, gust_parameters,
                    initial_covariance, model_params, obstacle_set, prepare, rest_flags, waypoints_3d)
from .checks import ENDPOINT_MARGIN, _self_intersection, check_consistency, footprint_slack  # noqa: F401
from .errors import ScenarioError, _explain, _format_path, explain, format_path  # noqa: F401
from .fields import (MAX_ALIAS_NODES, MAX_COORD, MAX_DEPTH, MAX_DURATION, MAX_FILE_BYTES, MAX_INT_DIGITS,  # noqa: F401
                     MAX_ITEMS, MAX_NODES, MAX_OBSTACLES, MAX_POLYGON_VERTICES, MAX_SPEED, MAX_STEPS,
                     MAX_TIME, MAX_WAYPOINTS)
from . import fast
from .safe_yaml import _scan_yaml, check_tree, decode, read_text, read_yaml  # noqa: F401
from .table import ObstacleTable  # noqa: F401
from .schema import (OBSTACLE_NAME_PATTERN, BoxFootprint, FixedWingVehicle, GustsDirect,  # noqa: F401
                     GustsMilSpec, Obstacle, Plan, PlannerSettings, QuadrotorVehicle, ScenarioFile)
from .vehicles import VEHICLES  # noqa: F401


def _one_altitude_form(s: ScenarioFile) -> ScenarioFile:
    """[x, y, z] waypoints all at one height -> [x, y] waypoints with plan.altitude."""
    if s.plan.altitude is not None:
        return s
    alt = flight_altitude(s)
    if alt is None:
        return s
    plan = s.plan.model_copy(update={"waypoints": [[w[0], w[1]] for w in s.plan.waypoints], "altitude": alt})
    return s.model_copy(update={"plan": plan})


def _validate(data: dict, label: str) -> ScenarioFile:
    try:
        return ScenarioFile.model_validate(data)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        field, message = explain(err)
        raise ScenarioError(label, field or format_path(err["loc"]), message) from None


def parse_scenario(data: dict, label: str = "<scenario>") -> ScenarioFile:
    """Validate a decoded YAML mapping; raises ScenarioError (first problem only)."""
    if not isinstance(data, dict):
        raise ScenarioError(label, "(top level)", f"expected a mapping of fields (got a {type(data).__name__})")
    check_tree(data, label)
    from sutm.pipeline.utm.schema import UtmInputError, add_geojson_buildings, expand_geodetic

    try:  # geodetic waypoints -> local waypoints (needs the origin)
        data = expand_geodetic(data, label)
    except UtmInputError as exc:
        raise ScenarioError(exc.file, exc.field, exc.message) from None
    scn = _validate(data, label)
    try:  # GeoJSON buildings -> convex obstacles, after the schema so field errors come first
        scn = add_geojson_buildings(scn, label, Obstacle)
    except UtmInputError as exc:
        raise ScenarioError(exc.file, exc.field, exc.message) from None
    check_consistency(scn, label)
    return _one_altitude_form(scn)


def _apply_overrides(data, overrides: dict | None):
    """Set each dotted field ({"monte_carlo.runs": 100}) in the decoded mapping (in place)."""
    for dotted, value in (overrides or {}).items():
        node = data if isinstance(data, dict) else {}
        *parents, leaf = dotted.split(".")
        for key in parents:
            if not isinstance(node.get(key), dict):
                node[key] = {}
            node = node[key]
        node[leaf] = value
    return data


def _parse_fast(text: str, label: str, overrides: dict | None = None) -> ScenarioFile | None:
    """The scenario through `fast.split` (the obstacle block as columns), or None when the fast
    path declines (then the general reader decides). Exact: the obstacles it accepts pass every
    per-field rule, so the schema's first error, if any, is the rest's first error. `overrides`
    (fields outside the obstacle list) are set in the rest before validation, as the general
    reader sets them."""
    if any(d.split(".")[0] in ("obstacles", "origin", "buildings") for d in (overrides or {})):
        return None
    got = fast.split(text)
    if got is None:
        return None
    rest, table, nodes, placeholder = got
    try:
        total = _scan_yaml(rest)
        data = decode(rest, label)
        check_tree(data, label)
    except Exception:  # noqa: BLE001 - any problem in the rest: the general reader words it
        return None
    if not isinstance(data, dict) or data.get("obstacles") != placeholder or total + nodes > MAX_NODES:
        return None
    if "origin" in data or "buildings" in data:  # geodetic / GeoJSON: the general reader expands them
        return None
    data = _apply_overrides(data, overrides)
    scn = _validate({**data, "obstacles": []}, label).model_copy(update={"obstacles": table})
    check_consistency(scn, label)
    return _one_altitude_form(scn)


def load_scenario(path: str | Path, overrides: dict | None = None) -> tuple[ScenarioFile, str]:
    """Read, validate and cross-check a scenario file; returns (scenario, yaml text).

    A large obstacle list in the canonical one-line form is read by `fast` into an
    `ObstacleTable` (`scenario.obstacles` is then that read-only sequence of `Obstacle`); any
    other file goes through the general reader. Both give the same scenario and the same errors.
    `overrides` ({"seed": 5, "monte_carlo.runs": 100}: dotted field -> value, the CLI's options) are
    set in the decoded mapping before validation, so they obey exactly the file's rules (on either
    path: `sutm run CITY --mc-runs 200` of a 100,000-building city reads it as fast as without)."""
    p = Path(path)
    label = str(p)
    text = read_text(p)
    scn = _parse_fast(text, label, overrides)
    if scn is not None:
        return scn, text
    return parse_scenario(_apply_overrides(decode(text, label), overrides), label), text
