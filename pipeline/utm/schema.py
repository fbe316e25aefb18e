"""Scenario fields of the geodetic frame, and their expansion into local waypoints and obstacles.

New fields: `origin: {lat, lon, alt}` (WGS84 degrees, metres above the ellipsoid at ground level;
defines the ENU frame x east, y north, z up), `buildings: {geojson: FILE, default_height: H}`
(FILE relative to the scenario file), `plan.start_time` (RFC 3339, UTC: the intent's clock) and
geodetic waypoints `{lat, lon}` (flown at plan.altitude) or `{lat, lon, alt}` (alt above the
ellipsoid), allowed only with an origin. `expand_geodetic` runs on the decoded YAML before the
scenario schema: it replaces geodetic waypoints by [x, y] / [x, y, z] and appends the GeoJSON
buildings' convex pieces to `obstacles`, so every later stage sees the local scenario it knows.
"""

from __future__ import annotations

import datetime as _dt
import math
import re
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator

from .geodesy import LocalFrame
from .geojson import MAX_DISTANCE, MAX_PIECES, GeoJSONError, as_obstacles, load_buildings
from .intent import _finite, parse_rfc3339

UtmInputError = GeoJSONError      # FILE: FIELD: message


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


class Origin(_Strict):
    """WGS84 origin of the local ENU frame."""

    lat: Annotated[float, Field(ge=-89.0, le=89.0)] = Field(description="latitude [deg]")
    lon: Annotated[float, Field(ge=-180.0, le=180.0)] = Field(description="longitude [deg]")
    alt: Annotated[float, Field(ge=-500.0, le=9000.0)] = Field(description="ground height above the WGS84 ellipsoid [m]")

    @property
    def frame(self) -> LocalFrame:
        return LocalFrame(self.lat, self.lon, self.alt)


class Buildings(_Strict):
    """Buildings from a GeoJSON FeatureCollection file."""

    geojson: Annotated[str, Field(min_length=1, max_length=4096)] = Field(description="file, relative to the scenario")
    default_height: Annotated[float, Field(gt=0.0, le=1000.0)] = Field(description="top when untagged [m]")


def coerce_start_time(v):
    """An unquoted YAML timestamp (`start_time: 2026-06-01T14:00:00Z`, which YAML reads as a
    datetime) as the RFC 3339 text it was written as; anything else unchanged."""
    if isinstance(v, _dt.datetime):
        if v.tzinfo is None or v.utcoffset() != _dt.timedelta(0):
            raise ValueError(f"expected a UTC time ending in Z (got {v.isoformat()!r})")
        text = v.replace(tzinfo=None).isoformat()
        return text + "Z"
    if isinstance(v, _dt.date):
        raise ValueError(f"expected a date and time in UTC such as 2026-06-01T14:00:00Z (got {v.isoformat()!r})")
    return v


def check_start_time(v: str | None) -> str | None:
    """RFC 3339 UTC ('Z' or +00:00) or None; ValueError otherwise."""
    if v is None:
        return v
    if not isinstance(v, str) or len(v) > 64:
        raise ValueError("expected an RFC 3339 UTC time string, e.g. 2026-06-01T14:00:00Z")
    try:
        t = parse_rfc3339(v)
    except ValueError:
        raise ValueError(f"expected an RFC 3339 UTC time, e.g. 2026-06-01T14:00:00Z (got {v!r})") from None
    if t.utcoffset() != _dt.timedelta(0):
        raise ValueError(f"expected a UTC time ending in Z (got {v!r})")
    return v


StartTime = Annotated[str, Field(max_length=64)]


class StartTimeMixin(BaseModel):
    """`plan.start_time` for the Plan model (field + validator)."""

    start_time: StartTime | None = Field(None, description="RFC 3339 UTC time of t = 0 (the intent's clock)")

    @field_validator("start_time", mode="before")
    @classmethod
    def _start_time_text(cls, v):
        return coerce_start_time(v)

    @field_validator("start_time")
    @classmethod
    def _start_time(cls, v):
        return check_start_time(v)


def start_datetime(value: str) -> _dt.datetime:
    return parse_rfc3339(value).astimezone(_dt.timezone.utc)


def _shown(v) -> str:
    s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def _key(parent: str, k) -> str:
    """parent.k, or parent['k'] for odd keys (the scenario loader's convention)."""
    if isinstance(k, str) and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", k) and len(k) <= 60:
        return f"{parent}.{k}"
    shown = repr(k)
    return f"{parent}[{shown[:40] + '...' if len(shown) > 40 else shown}]"


def _fail(label, field, msg):
    raise UtmInputError(label, field, msg)



def _origin(data: dict, label: str) -> Origin:
    o = data["origin"]
    if not isinstance(o, dict):
        _fail(label, "origin", f"expected a mapping {{lat, lon, alt}} (got {type(o).__name__})")
    extra = set(o) - {"lat", "lon", "alt"}
    if extra:
        _fail(label, _key("origin", sorted(extra, key=str)[0]), "unknown field (expected lat, lon, alt)")
    for key, lo, hi in (("lat", -89.0, 89.0), ("lon", -180.0, 180.0), ("alt", -500.0, 9000.0)):
        if key not in o:
            _fail(label, f"origin.{key}", "field required")
        if not _finite(o[key]) or not lo <= o[key] <= hi:
            _fail(label, f"origin.{key}", f"expected a finite number in [{lo:g}, {hi:g}] (got {_shown(o[key])})")
    return Origin(lat=float(o["lat"]), lon=float(o["lon"]), alt=float(o["alt"]))


def expand_geodetic(data: dict, label: str) -> dict:
    """Decoded scenario with geodetic waypoints made local (a new dict).
    Raises UtmInputError (one line) on bad geodetic input; data without these fields is returned as is."""
    plan = data.get("plan")
    wps = plan.get("waypoints") if isinstance(plan, dict) else None
    geo_idx = [i for i, w in enumerate(wps)] if isinstance(wps, list) else []
    geo_idx = [i for i in geo_idx if isinstance(wps[i], dict)]
    if "origin" not in data:
        if geo_idx:
            _fail(label, f"plan.waypoints[{geo_idx[0]}]", "geodetic waypoints {lat, lon} need a scenario 'origin'")
        if "buildings" in data:
            _fail(label, "buildings", "GeoJSON buildings need a scenario 'origin'")
        return data
    origin = _origin(data, label)
    frame = origin.frame
    if not isinstance(plan, dict) or plan.get("start_time") is None:
        _fail(label, "plan.start_time", "required when an origin is set (RFC 3339 UTC time of t = 0, "
                                        "the operational intent's clock)")
    out = dict(data)
    if geo_idx:
        new = list(wps)
        for i in geo_idx:
            w = wps[i]
            f = f"plan.waypoints[{i}]"
            extra = set(w) - {"lat", "lon", "alt"}
            if extra:
                _fail(label, _key(f, sorted(extra, key=str)[0]), "unknown field (expected lat, lon and optional alt)")
            for key, lo, hi in (("lat", -90.0, 90.0), ("lon", -180.0, 180.0), ("alt", -1000.0, 20000.0)):
                if key == "alt" and key not in w:
                    continue
                if key not in w:
                    _fail(label, f"{f}.{key}", "field required")
                if not _finite(w[key]) or not lo <= w[key] <= hi:
                    _fail(label, f"{f}.{key}", f"expected a finite number in [{lo:g}, {hi:g}] (got {_shown(w[key])})")
            p = frame.to_enu(float(w["lat"]), float(w["lon"]), float(w.get("alt", origin.alt)))
            if math.hypot(p[0], p[1]) > MAX_DISTANCE:
                _fail(label, f, f"expected within {MAX_DISTANCE / 1000:g} km of the origin "
                                f"(got {math.hypot(p[0], p[1]) / 1000:.4g} km)")
            new[i] = [float(p[0]), float(p[1]), float(p[2])] if "alt" in w else [float(p[0]), float(p[1])]
        out["plan"] = {**plan, "waypoints": new}
    return out


def add_geojson_buildings(scn, label: str, obstacle_cls):
    """The validated scenario with its GeoJSON buildings' convex pieces appended to `obstacles`
    (instances of obstacle_cls, the scenario's Obstacle model). Runs after the schema, so field
    errors are reported first and the external file is read only for an otherwise valid scenario."""
    b = getattr(scn, "buildings", None)
    if b is None:
        return scn
    path = Path(b.geojson)
    if not path.is_absolute():
        path = Path(label).parent / path
    try:
        pieces = load_buildings(path, scn.origin.frame, float(b.default_height), label=str(path))
    except GeoJSONError as exc:  # name the scenario (the file loaded) and the GeoJSON file in the field
        _fail(label, f"buildings.geojson[{exc.file}].{exc.field}".replace(".(", " ("), exc.message)
    if len(scn.obstacles) + len(pieces) > MAX_PIECES:
        _fail(label, f"buildings.geojson[{path}]", f"expected at most {MAX_PIECES:,} obstacles with the "
                                                   f"scenario's own (got {len(scn.obstacles) + len(pieces):,})")
    extra = [obstacle_cls.model_validate(d) for d in as_obstacles(pieces)]
    return scn.model_copy(update={"obstacles": list(scn.obstacles) + extra})
