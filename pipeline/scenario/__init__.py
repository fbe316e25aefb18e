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
from .fields import (MAX_COORD, MAX_DEPTH, MAX_DURATION, MAX_FILE_BYTES, MAX_INT_DIGITS,  # noqa: F401
                     MAX_ITEMS, MAX_NODES, MAX_OBSTACLES, MAX_POLYGON_VERTICES, MAX_SPEED, MAX_STEPS,
                     MAX_TIME, MAX_WAYPOINTS)
from .safe_yaml import check_tree, read_yaml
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
    try:
        scn = ScenarioFile.model_validate(data)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        field, message = explain(err)
        raise ScenarioError(label, field or format_path(err["loc"]), message) from None
    try:  # GeoJSON buildings -> convex obstacles, after the schema so field errors come first
        scn = add_geojson_buildings(scn, label, Obstacle)
    except UtmInputError as exc:
        raise ScenarioError(exc.file, exc.field, exc.message) from None
    check_consistency(scn, label)
    return _one_altitude_form(scn)


def load_scenario(path: str | Path, overrides: dict | None = None) -> tuple[ScenarioFile, str]:
    """Read, validate and cross-check a scenario file; returns (scenario, yaml text).

    `overrides` ({"seed": 5, "monte_carlo.runs": 100}: dotted field -> value, the CLI's options) are
    set in the decoded mapping before validation, so they obey exactly the file's rules."""
    p = Path(path)
    data, text = read_yaml(p)
    for dotted, value in (overrides or {}).items():
        node = data if isinstance(data, dict) else {}
        *parents, leaf = dotted.split(".")
        for key in parents:
            if not isinstance(node.get(key), dict):
                node[key] = {}
            node = node[key]
        node[leaf] = value
    return parse_scenario(data, str(p)), text
