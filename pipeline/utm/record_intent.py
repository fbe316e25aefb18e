"""Write a run's operational intent (DIR/<name>_intent.json) and its MCAP topics.

Topics (log time 0 unless stated):
  /scene/intent   foxglove.SceneUpdate: the intent's volumes as translucent prisms, local ENU frame
                  `world` (nominal blue-green, off-nominal outlines orange)
  /map/intent     foxglove.GeoJSON: the volumes (Polygons, lon/lat) and the plan (LineString) for
                  Foxglove's Map panel
  /vehicle/fix    foxglove.LocationFix at every tube time (log time = t): the nominal position
                  (WGS84 lat/lon, ellipsoidal altitude) and its ENU position covariance [m^2]
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sutm.pipeline import foxglove as fg

from .intent import IntentConfig, build_intent, intent_config_for
from .schema import start_datetime

GEOJSON_SCHEMA = {"title": "foxglove.GeoJSON", "type": "object", "properties": {"geojson": {"type": "string"}}}
LOCATION_FIX_SCHEMA = {
    "title": "foxglove.LocationFix", "type": "object",
    "properties": {"timestamp": fg._TIME, "frame_id": {"type": "string"},
                   "latitude": {"type": "number"}, "longitude": {"type": "number"}, "altitude": {"type": "number"},
                   "position_covariance": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
                   "position_covariance_type": {"title": "foxglove.PositionCovarianceType",
                                                "oneOf": [{"title": "UNKNOWN", "const": 0},
                                                          {"title": "APPROXIMATED", "const": 1},
                                                          {"title": "DIAGONAL_KNOWN", "const": 2},
                                                          {"title": "KNOWN", "const": 3}]}}}


def final_tube(out):
    """(tube, which) of the plan the run ends with: the replanned one if any, else the declared."""
    rp = getattr(out, "replan", None)
    if rp is not None and getattr(rp, "final", None) is not None:
        return rp.final.tube, "replanned"
    return getattr(out, "tube", None), "declared"


def intent_for_run(prep, out, cfg: IntentConfig = IntentConfig()) -> dict | None:
    """The intent dict of a run with an origin (None without an origin or a tube)."""
    s = prep.scenario
    if getattr(s, "origin", None) is None:
        return None
    tube, which = final_tube(out)
    if tube is None or len(tube) == 0:
        return None
    verdict = out.extra.get("verdict", "UNVERIFIED")
    info = {"provenance": {"tool": "sutm", "scenario": s.name, "source": str(prep.source), "seed": int(prep.seed),
                           "plan": which, "method": "linear covariance (Berning et al. 2020) beta-tube"},
            "verdict": verdict,
            "risk_budget": {"per_instant_outside_volumes": 1.0 - float(tube.beta),
                            "note": "per instant and per the LC Gaussian; whole-flight risk: see the Monte Carlo"}}
    mc = out.extra.get("monte_carlo")
    if mc is not None:
        info["monte_carlo_runs"] = mc.get("runs")
    from ..scenario.build import vehicle_radius

    return build_intent(tube.t, tube.center, tube.cov, tube.beta, s.origin.frame,
                        start_datetime(s.plan.start_time), intent_config_for(vehicle_radius(s), cfg), info)


def _local_outline(frame, vol):
    v = vol["volume"]
    lat = np.array([p["lat"] for p in v["outline_polygon"]["vertices"]])
    lng = np.array([p["lng"] for p in v["outline_polygon"]["vertices"]])
    lo = frame.to_enu(lat, lng, np.full(len(lat), v["altitude_lower"]["value"]))
    hi = frame.to_enu(lat, lng, np.full(len(lat), v["altitude_upper"]["value"]))
    return lo[:, :2], float(lo[:, 2].min()), float(hi[:, 2].max())


def scene_payload(frame, intent: dict) -> dict:
    """foxglove.SceneUpdate of the volumes (local frame)."""
    ents = []
    for key, rgba in (("volumes", (0.1, 0.7, 0.6, 0.18)), ("off_nominal_volumes", (1.0, 0.55, 0.1, 0.9))):
        for i, vol in enumerate(intent[key]):
            xy, z0, z1 = _local_outline(frame, vol)
            loop = np.vstack([np.column_stack([xy, np.full(len(xy), z1)]), [[xy[0, 0], xy[0, 1], z1]]])
            if key == "volumes":
                ents.append(fg.entity(0.0, f"intent/{i}", triangles=[fg.prism_triangles(xy, z0, z1, rgba)],
                                      lines=[fg.line(loop, (0.1, 0.7, 0.6, 0.9), 1.5)]))
            else:
                ents.append(fg.entity(0.0, f"intent_off_nominal/{i}", lines=[fg.line(loop, rgba, 1.0)]))
    return fg.scene_update(ents)


def geojson_payload(frame, intent: dict, centre: np.ndarray) -> dict:
    """foxglove.GeoJSON message: volumes as Polygons and the plan as a LineString (lon/lat)."""
    feats = []
    for key in ("volumes", "off_nominal_volumes"):
        for i, vol in enumerate(intent[key]):
            v = vol["volume"]
            ring = [[p["lng"], p["lat"]] for p in v["outline_polygon"]["vertices"]]
            feats.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring + [ring[0]]]},
                          "properties": {"kind": key, "index": i, "time_start": vol["time_start"]["value"],
                                         "time_end": vol["time_end"]["value"],
                                         "altitude_lower_w84": v["altitude_lower"]["value"],
                                         "altitude_upper_w84": v["altitude_upper"]["value"]}})
    lat, lon, _ = frame.to_geodetic(centre)
    feats.append({"type": "Feature", "properties": {"kind": "plan"},
                  "geometry": {"type": "LineString", "coordinates": [[float(a), float(b)] for a, b in zip(lon, lat)]}})
    return {"geojson": json.dumps({"type": "FeatureCollection", "features": feats})}


def location_fixes(frame, tube):
    """(t, foxglove.LocationFix) per tube time."""
    lat, lon, alt = frame.to_geodetic(tube.center)
    for k in range(len(tube)):
        yield float(tube.t[k]), {"timestamp": fg.time_msg(max(float(tube.t[k]), 0.0)), "frame_id": "wgs84",
                                 "latitude": float(lat[k]), "longitude": float(lon[k]), "altitude": float(alt[k]),
                                 "position_covariance": [float(c) for c in tube.cov[k].ravel()],
                                 "position_covariance_type": 3}


def export_intent(writer, prep, out, outset) -> str | None:
    """Stage DIR/<name>_intent.json in the run's output set (`pipeline.output_set.OutputSet`, so it
    commits with the other files) and record the MCAP topics, for a run with an origin; returns the
    path the file will have once the set is committed."""
    from sutm.pipeline.mcap_io import json_bytes, write_bytes_new

    intent = intent_for_run(prep, out)
    if intent is None:
        return None
    frame = prep.scenario.origin.frame
    tube, _ = final_tube(out)
    writer.write("/scene/intent", 0.0, scene_payload(frame, intent), "foxglove.SceneUpdate",
                 fg.SCHEMAS["foxglove.SceneUpdate"])
    writer.write("/map/intent", 0.0, geojson_payload(frame, intent, tube.center), "foxglove.GeoJSON", GEOJSON_SCHEMA)
    for t, msg in location_fixes(frame, tube):
        writer.write("/vehicle/fix", max(t, 0.0), msg, "foxglove.LocationFix", LOCATION_FIX_SCHEMA)
    name = f"{prep.scenario.name}_intent.json"
    write_bytes_new(outset.staged(name), json_bytes(intent))
    return str(outset.final(name))
