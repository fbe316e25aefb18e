"""ASTM F3548-21 operational intent (InterUSS spelling) from a flight's beta-probability tube.

Pure: inputs are the tube (times t (N,) [s], centres (N,3) ENU [m], position covariances
(N,3,3) [m^2], beta), the local frame, the start time and the margins; output is the JSON
dict `{"volumes", "off_nominal_volumes", "priority", "sutm"}`.

Construction (all conservative; the local volumes are sutm.stages.volumes', shared with the
fleet conflict check of `sutm batch`, converted here to WGS84):
* per instant the horizontal projection of the 3-D beta ellipsoid (c^2 = chi2_3 quantile, the
  tube's) is the ellipse u^T S_xy^-1 u <= c^2; it lies inside the affine image of the regular
  k-gon circumscribing the unit circle (vertex radius 1/cos(pi/k)) under c*chol(S_xy);
* the flight is cut into segments (<= max_segment_s and <= max_segment_m of path); consecutive
  segments share their boundary instant, so they overlap in space and time. A segment's outline
  is the convex hull of its instants' polygons (it also contains every convex combination of
  consecutive ellipses, i.e. the motion between tube samples), buffered by `margin_m`
  (vehicle half-size + geodesy: ENU chord vs geodesic edge and polygon rounding), densified to
  edges <= max_edge_m (F3548 edges are geodesics; chord and geodesic differ by < 1 cm at 500 m);
* altitudes: min/max over the segment of the ellipsoidal height of z -/+ c*sqrt(S_zz) -/+ margin
  over the outline (the origin's ellipsoidal altitude and the Earth's curvature come in through
  the exact ENU -> WGS84 conversion; the height at fixed z grows with the distance from the
  origin, so the maximum is at a vertex and the minimum at the outline's point nearest the origin,
  up to the anisotropy of the curvature, covered by 1 cm more);
* times: the segment's instants widened by the along-track uncertainty over the ground speed,
  c*sigma_along/max(|v|, v_min), capped at max_time_pad_s, plus clock_margin_s; start rounded
  down and end up to the millisecond;
* off_nominal_volumes: the same construction at beta_off = 1 - (1 - beta)/100 with twice the margin.
If the vertex total would exceed OiMaxVertices (10,000) the segments are lengthened until it fits.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
from dataclasses import dataclass

import numpy as np
import shapely
import shapely.ops
from scipy.stats import chi2

from sutm.stages.volumes import VolumeConfig, tube_volumes

from .geodesy import LocalFrame

OI_MAX_VERTICES = 10_000          # uas_standards.astm.f3548.v21.constants.OiMaxVertices
ALT_SLACK_M = 0.01                # the curvature is not exactly radial (N-S and E-W radii differ)


@dataclass(frozen=True)
class IntentConfig:
    """Knobs of the volume construction (SI units)."""

    margin_m: float = 1.0          # vehicle half-size 0.5 m + geodesy/rounding 0.5 m
    sides: int = 16                # k of the circumscribed k-gons
    max_segment_s: float = 10.0
    max_segment_m: float = 40.0
    max_edge_m: float = 500.0
    v_min: float = 0.5             # ground speed floor of the time widening [m/s]
    max_time_pad_s: float = 30.0
    clock_margin_s: float = 1.0
    off_nominal_risk_factor: float = 0.01
    priority: int = 0

    def volume_config(self) -> VolumeConfig:
        """The geometric knobs, for the shared construction."""
        return VolumeConfig(margin_m=self.margin_m, sides=self.sides, max_segment_s=self.max_segment_s,
                            max_segment_m=self.max_segment_m, max_edge_m=self.max_edge_m, v_min=self.v_min,
                            max_time_pad_s=self.max_time_pad_s, clock_margin_s=self.clock_margin_s)


GEODESY_MARGIN_M = 0.5  # geodesy and rounding part of the margin [m]


def intent_config_for(vehicle_radius: float, base: IntentConfig = IntentConfig()) -> IntentConfig:
    """`base` with its margin at least the vehicle's radius + GEODESY_MARGIN_M [m] (the default
    1 m assumes a 0.5 m half-size): a larger airframe pads its volumes by its own size."""
    m = float(vehicle_radius) + GEODESY_MARGIN_M
    return dataclasses.replace(base, margin_m=m) if m > base.margin_m else base


def rfc3339(t: _dt.datetime, up: bool = False) -> str:
    """UTC time as RFC 3339 with milliseconds and 'Z', rounded down (or up)."""
    t = t.astimezone(_dt.timezone.utc)
    us = t.microsecond
    ms = us // 1000 + (1 if up and us % 1000 else 0)
    t = t.replace(microsecond=0) + _dt.timedelta(milliseconds=ms)
    return t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}Z"


def parse_rfc3339(s: str) -> _dt.datetime:
    """Timezone-aware datetime of an RFC 3339 string (ValueError otherwise)."""
    if not isinstance(s, str) or "T" not in s.upper() or not (s.endswith(("Z", "z")) or s[-6] in "+-"):
        raise ValueError("expected an RFC 3339 time with a zone, e.g. 2026-06-01T14:00:00Z")
    t = _dt.datetime.fromisoformat(s[:-1] + "+00:00" if s.endswith(("Z", "z")) else s)
    if t.tzinfo is None:
        raise ValueError("expected a time zone")
    return t


def _volumes(t, centre, cov, c, frame: LocalFrame, t0: _dt.datetime, cfg: IntentConfig,
             margin: float, max_s: float, max_m: float) -> tuple[list[dict], list[np.ndarray]]:
    """The local volumes of the tube (sutm.stages.volumes, the one construction) in WGS84."""
    local = tube_volumes(t, centre, cov, c, cfg.volume_config(), margin, max_s, max_m)
    vols = []
    for xy, z_lo, z_hi, ta, tb in zip(local.polygons, local.z_lo, local.z_hi, local.t0, local.t1):
        m = len(xy)
        # ellipsoidal height at fixed ENU z grows with the distance from the origin's vertical:
        # its maximum over the convex outline is at a vertex, its minimum at the point nearest
        # the origin (the origin itself when inside)
        near = np.asarray(shapely.get_coordinates(shapely.ops.nearest_points(shapely.Polygon(xy),
                                                                             shapely.Point(0.0, 0.0))[0]))[0]
        enu = np.concatenate([np.column_stack([xy, np.full(m, z_lo)]), np.column_stack([xy, np.full(m, z_hi)]),
                              [[near[0], near[1], z_lo]]])
        lat, lon, h = frame.to_geodetic(enu)
        ts = t0 + _dt.timedelta(seconds=float(ta))
        te = t0 + _dt.timedelta(seconds=float(tb))
        vols.append({
            "volume": {
                "outline_polygon": {"vertices": [{"lat": float(la), "lng": float(lo)}
                                                 for la, lo in zip(lat[:m], lon[:m])]},
                "altitude_lower": {"value": math.floor(float(min(h[:m].min(), h[2 * m]) - ALT_SLACK_M) * 1000) / 1000,
                                   "reference": "W84", "units": "M"},
                "altitude_upper": {"value": math.ceil(float(h[m:2 * m].max() + ALT_SLACK_M) * 1000) / 1000,
                                   "reference": "W84", "units": "M"},
            },
            "time_start": {"value": rfc3339(ts), "format": "RFC3339"},
            "time_end": {"value": rfc3339(te, up=True), "format": "RFC3339"},
        })
    return vols, list(local.polygons)


def _fit(t, centre, cov, c, frame, t0, cfg, margin):
    max_s, max_m = cfg.max_segment_s, cfg.max_segment_m
    while True:
        vols, outlines = _volumes(t, centre, cov, c, frame, t0, cfg, margin, max_s, max_m)
        if sum(len(o) for o in outlines) <= OI_MAX_VERTICES // 2 or len(vols) == 1:
            return vols, outlines
        max_s, max_m = max_s * 2, max_m * 2


def build_intent(t, centre, cov, beta: float, frame: LocalFrame, start_time: _dt.datetime,
                 cfg: IntentConfig = IntentConfig(), sutm: dict | None = None) -> dict:
    """Operational intent dict of the tube (see the module docstring). volumes and
    off_nominal_volumes each get at most half of OiMaxVertices, so the total stays within it."""
    t = np.asarray(t, float)
    centre = np.asarray(centre, float)
    cov = 0.5 * (np.asarray(cov, float) + np.swapaxes(np.asarray(cov, float), 1, 2))
    if t.ndim != 1 or centre.shape != (len(t), 3) or cov.shape != (len(t), 3, 3) or len(t) == 0:
        raise ValueError("expected t (N,), centres (N,3), covariances (N,3,3) with N >= 1")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(centre)) and np.all(np.isfinite(cov))):
        raise ValueError("tube values must be finite")
    if not 0 < beta < 1:
        raise ValueError(f"beta must lie in (0, 1) (got {beta})")
    if start_time.tzinfo is None:
        raise ValueError("start_time must be timezone-aware (UTC)")
    beta_off = 1.0 - (1.0 - beta) * cfg.off_nominal_risk_factor
    c = math.sqrt(chi2.ppf(beta, 3))
    c_off = math.sqrt(chi2.ppf(beta_off, 3))
    vols, outlines = _fit(t, centre, cov, c, frame, start_time, cfg, cfg.margin_m)
    off, _ = _fit(t, centre, cov, c_off, frame, start_time, cfg, 2 * cfg.margin_m)
    area = float(sum(shapely.Polygon(o).area for o in outlines))
    info = {
        "beta": float(beta), "c": c, "off_nominal_beta": beta_off, "off_nominal_c": c_off,
        "margin_m": cfg.margin_m, "off_nominal_margin_m": 2 * cfg.margin_m,
        "polygon_sides": cfg.sides, "max_edge_m": cfg.max_edge_m,
        "origin": {"lat": frame.lat, "lon": frame.lon, "alt": frame.alt, "alt_reference": "W84"},
        "start_time": rfc3339(start_time), "flight_seconds": float(t[-1] - t[0]),
        "volume_count": len(vols), "vertex_count": sum(len(v["volume"]["outline_polygon"]["vertices"])
                                                         for v in vols + off),
        "horizontal_area_m2": area,
        "construction": "convex hull of circumscribed beta-ellipse polygons per time segment, "
                        "buffered by the margin; altitude from z +- c*sigma_z; times widened by "
                        "c*sigma_along/ground speed",
    }
    info.update(sutm or {})
    return {"volumes": vols, "off_nominal_volumes": off, "priority": int(cfg.priority), "sutm": info}


def validate_intent(doc) -> str | None:
    """Why `doc` is not a valid F3548 intent (InterUSS types + the spec's constraints), or None."""
    from implicitdict import ImplicitDict
    from uas_standards.astm.f3548.v21.api import OperationalIntentDetails

    if not isinstance(doc, dict):
        return f"(top level): expected a JSON object (got {type(doc).__name__})"
    core = {k: doc[k] for k in ("volumes", "off_nominal_volumes", "priority") if k in doc}
    unknown = set(doc) - {"volumes", "off_nominal_volumes", "priority", "sutm"}
    if unknown:
        return f"{sorted(unknown)[0]}: unknown field (expected volumes, off_nominal_volumes, priority, sutm)"
    count = 0   # cheap bound before the typed parse (a hostile file may hold ~10^6 vertices)
    for key in ("volumes", "off_nominal_volumes"):
        for v in doc.get(key) or [] if isinstance(doc.get(key) or [], list) else []:
            try:
                count += len(v["volume"]["outline_polygon"]["vertices"])
            except (KeyError, TypeError):
                pass
    if count > OI_MAX_VERTICES:
        return f"(volumes): expected at most {OI_MAX_VERTICES:,} vertices in all (got {count:,})"
    try:
        ImplicitDict.parse(core, OperationalIntentDetails)
    except Exception as exc:  # noqa: BLE001 - the library raises ValueError/TypeError/KeyError
        return f"(types): not an F3548 OperationalIntentDetails ({str(exc).splitlines()[0][:160]})"
    total = 0
    for key in ("volumes", "off_nominal_volumes"):
        vols = doc.get(key) or []
        if not isinstance(vols, list):
            return f"{key}: expected a list"
        for i, v in enumerate(vols):
            f = f"{key}[{i}]"
            problem = _volume_problem(v, f)
            if problem:
                return problem
            poly = v["volume"].get("outline_polygon")
            total += len(poly["vertices"]) if poly else 0
    if not doc.get("volumes"):
        return "volumes: expected at least one volume"
    if total > OI_MAX_VERTICES:
        return f"(volumes): expected at most {OI_MAX_VERTICES:,} vertices in all (got {total:,})"
    return None


def _volume_problem(v, f: str) -> str | None:
    if not isinstance(v, dict) or not isinstance(v.get("volume"), dict):
        return f"{f}.volume: expected a Volume3D object"
    vol = v["volume"]
    if (vol.get("outline_polygon") is None) == (vol.get("outline_circle") is None):
        return f"{f}.volume: expected exactly one of outline_polygon and outline_circle"
    for side in ("altitude_lower", "altitude_upper"):
        a = vol.get(side)
        if not isinstance(a, dict) or a.get("reference") != "W84" or a.get("units") != "M":
            return f"{f}.volume.{side}: expected {{value, reference: W84, units: M}}"
        if not _finite(a.get("value")) or abs(a["value"]) > 1e5:
            return f"{f}.volume.{side}.value: expected a finite altitude within 100 km (got {a.get('value')!r})"
    if vol["altitude_lower"]["value"] >= vol["altitude_upper"]["value"]:
        return f"{f}.volume.altitude_upper: expected above altitude_lower"
    if vol.get("outline_polygon") is not None:
        verts = vol["outline_polygon"].get("vertices") if isinstance(vol["outline_polygon"], dict) else None
        if not isinstance(verts, list) or len(verts) < 3 or len(verts) > OI_MAX_VERTICES:
            return f"{f}.volume.outline_polygon.vertices: expected 3 to {OI_MAX_VERTICES:,} vertices"
        for j, p in enumerate(verts):
            if (not isinstance(p, dict) or not _finite(p.get("lat")) or not _finite(p.get("lng"))
                    or abs(p["lat"]) > 90 or abs(p["lng"]) > 180):
                return f"{f}.volume.outline_polygon.vertices[{j}]: expected {{lat in [-90, 90], lng in [-180, 180]}}"
        ll = [(p["lat"], p["lng"]) for p in verts]
        if len(set(ll)) != len(ll):
            return f"{f}.volume.outline_polygon.vertices: expected no repeated vertex (the last must not repeat the first)"
        lngs = [p["lng"] for p in verts]
        if max(lngs) - min(lngs) > 180.0:
            return (f"{f}.volume.outline_polygon.vertices: expected an outline that does not cross the antimeridian "
                    f"(longitudes from {min(lngs):g} to {max(lngs):g})")
        import shapely

        ring = shapely.Polygon([(p["lng"], p["lat"]) for p in verts])
        if not ring.is_valid or not ring.area > 0.0:
            return (f"{f}.volume.outline_polygon.vertices: expected a simple outline of positive area (edges that "
                    f"cross make the overlap test meaningless)")
    else:
        circ = vol["outline_circle"]
        ok = (isinstance(circ, dict) and isinstance(circ.get("center"), dict) and isinstance(circ.get("radius"), dict)
              and _finite(circ["center"].get("lat")) and _finite(circ["center"].get("lng"))
              and abs(circ["center"]["lat"]) <= 90 and abs(circ["center"]["lng"]) <= 180
              and _finite(circ["radius"].get("value")) and 0 < circ["radius"]["value"] <= 1e6
              and circ["radius"].get("units") == "M")
        if not ok:
            return f"{f}.volume.outline_circle: expected {{center {{lat, lng}}, radius {{value > 0, units: M}}}}"
    times = []
    for side in ("time_start", "time_end"):
        tv = v.get(side)
        if not isinstance(tv, dict) or tv.get("format") != "RFC3339" or not isinstance(tv.get("value"), str):
            return f"{f}.{side}: expected {{value: RFC 3339 string, format: RFC3339}}"
        if not tv["value"].endswith("Z"):
            return f"{f}.{side}.value: expected a UTC time ending in 'Z' (got {tv['value'][:40]!r})"
        try:
            times.append(parse_rfc3339(tv["value"]))
        except ValueError:
            return f"{f}.{side}.value: expected an RFC 3339 time (got {tv['value'][:40]!r})"
    if times[0] >= times[1]:
        return f"{f}.time_end: expected after time_start"
    return None


def _finite(x) -> bool:
    """A real number (not bool) that converts to a finite float (huge ints do not)."""
    if not isinstance(x, (int, float)) or isinstance(x, bool):
        return False
    try:
        return math.isfinite(float(x))
    except OverflowError:
        return False
