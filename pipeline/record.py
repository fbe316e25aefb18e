"""What each stage writes into the run's MCAP file (topics, schemas, Foxglove scene).

Data topics (JSON, schema names `sutm.*`), one message per output time step unless noted:
  /sutm/scenario      once: name, source path, seed, YAML text, model state names and units
  /sutm/nominal       t [s], state (n), desired (9: r_des [m], r_des' [m/s], r_des'' [m/s^2])
  /sutm/lc            t [s], P (n*n row-major, state units^2), position_sigma (3) [m]
  /sutm/summary       once at the end: the run summary (also summary.json)
Scene topics (Foxglove schemas, frame "world", z up):
  /scene/obstacles    foxglove.SceneUpdate: buildings (triangles)
  /scene/paths        foxglove.SceneUpdate: desired and nominal trajectories (line strips)
  /tf                 foxglove.FrameTransform world -> vehicle along the nominal
  /vehicle/pose       foxglove.PoseInFrame of the nominal vehicle
"""

from __future__ import annotations

import numpy as np

from . import foxglove as fg
from .mcap_io import RunWriter

_SCENARIO_SCHEMA = {
    "title": "sutm.Scenario", "type": "object",
    "properties": {"name": {"type": "string"}, "source": {"type": "string"}, "seed": {"type": "integer"},
                   "vehicle": {"type": "string"}, "yaml": {"type": "string"},
                   "state_names": {"type": "array", "items": {"type": "string"}},
                   "state_units": {"type": "array", "items": {"type": "string"}},
                   "position_index": {"type": "array", "items": {"type": "integer"}},
                   "obstacles": {"type": "array"}, "beta": {"type": "number"}},
}
_NUM_ARRAY = {"type": "array", "items": {"type": "number"}}
_NOMINAL_SCHEMA = {"title": "sutm.NominalSample", "type": "object",
                   "properties": {"t": {"type": "number"}, "state": _NUM_ARRAY, "desired": _NUM_ARRAY}}
_LC_SCHEMA = {"title": "sutm.CovarianceSample", "type": "object",
              "properties": {"t": {"type": "number"}, "P": _NUM_ARRAY, "position_sigma": _NUM_ARRAY}}

BUILDING_RGBA = (0.55, 0.58, 0.63, 1.0)
DESIRED_RGBA = (0.2, 0.4, 1.0, 1.0)
NOMINAL_RGBA = (0.1, 0.75, 0.3, 1.0)


def obstacles_payload(prep) -> list[dict]:
    return [{"name": p.name, "footprint": p.footprint, "z_min": p.z_min, "z_max": p.z_max,
             "is_box": p.is_box} for p in prep.obstacles.prisms]


def scenario(w: RunWriter, prep) -> None:
    s = prep.scenario
    w.write("/sutm/scenario", 0.0, {
        "name": s.name, "source": prep.source, "seed": prep.seed, "vehicle": s.vehicle.type,
        "yaml": prep.yaml_text, "state_names": list(prep.model.state_names),
        "state_units": list(prep.model.state_units), "position_index": list(prep.model.position_index),
        "obstacles": obstacles_payload(prep), "beta": s.beta,
    }, "sutm.Scenario", _SCENARIO_SCHEMA)
    w.metadata("scenario", {"name": s.name, "source": prep.source, "seed": prep.seed,
                            "vehicle": s.vehicle.type})
    w.attachment("scenario.yaml", "application/yaml", prep.yaml_text.encode())


def nominal(w: RunWriter, prep, nom) -> None:
    for t, x, ref in zip(nom.t, nom.x, nom.ref):
        w.write("/sutm/nominal", float(t), {"t": float(t), "state": x, "desired": ref},
                "sutm.NominalSample", _NOMINAL_SCHEMA)
    pos = nom.x[:, list(prep.model.position_index)]
    for t, p in zip(nom.t, pos):
        tr = {"timestamp": fg.time_msg(t), "parent_frame_id": fg.WORLD, "child_frame_id": "vehicle",
              "translation": fg.vec(p), "rotation": fg.quat_wxyz((1, 0, 0, 0))}
        w.write("/tf", float(t), tr, "foxglove.FrameTransform")
        w.write("/vehicle/pose", float(t), {"timestamp": fg.time_msg(t), "frame_id": fg.WORLD,
                                            "pose": fg.pose(p)}, "foxglove.PoseInFrame")


def lc(w: RunWriter, prep, lcr) -> None:
    sig = np.sqrt(np.maximum(np.diagonal(lcr.position_cov, axis1=1, axis2=2), 0.0))
    for t, P, s in zip(lcr.t, lcr.P, sig):
        w.write("/sutm/lc", float(t), {"t": float(t), "P": P.ravel(), "position_sigma": s},
                "sutm.CovarianceSample", _LC_SCHEMA)


def scene_static(w: RunWriter, prep, nom) -> None:
    ents = [fg.entity(0.0, f"building/{p.name}",
                      triangles=[fg.prism_triangles(p.footprint, p.z_min, p.z_max, BUILDING_RGBA)])
            for p in prep.obstacles.prisms]
    w.write("/scene/obstacles", 0.0, fg.scene_update(ents), "foxglove.SceneUpdate")
    pos = nom.x[:, list(prep.model.position_index)]
    paths = [fg.entity(0.0, "path/desired", lines=[fg.line(nom.ref[:, :3], DESIRED_RGBA)]),
             fg.entity(0.0, "path/nominal", lines=[fg.line(pos, NOMINAL_RGBA)])]
    w.write("/scene/paths", 0.0, fg.scene_update(paths), "foxglove.SceneUpdate")


def summary(w: RunWriter, summ: dict) -> None:
    w.write("/sutm/summary", 0.0, summ, "sutm.Summary")
