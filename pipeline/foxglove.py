"""Foxglove well-known message types as JSON schemas, and builders for their messages.

Foxglove's 3D panel recognises scene data by exact schema name (foxglove.SceneUpdate,
foxglove.FrameTransform, foxglove.PoseInFrame, foxglove.PosesInFrame) for JSON channels too.
No package ships these as JSON schemas, so the schemas are generated here from a compact field
table following Foxglove's published message definitions (field names, types and nesting);
tests/test_foxglove.py checks them, and every 3D message of a real run, against its own
transcription of the official definitions (foxglove/schemas, schemas/jsonschema/*.json).
JSON times are {"sec": int, "nsec": int}.

Bulk geometry (line and triangle points, tube spheres) is encoded once per array, not per point:
`points_raw` writes an (N, 3) array as a JSON list of Point3 objects straight from msgspec's
encoding of the array (split and one template per point), embedded in the message as `msgspec.Raw`; the values are
the same doubles as a per-point dict would give. `to_plain` turns such a message back into plain
Python objects (tests, json.dumps).
"""

from __future__ import annotations

import json
import math

import msgspec
import numpy as np

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_DURATION = {"type": "object", "title": "duration",
             "properties": {"sec": {"type": "integer"},
                            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _obj(title, **props):
    return {"title": title, "type": "object", "properties": props}


def _num():
    return {"type": "number"}


def _arr(items):
    return {"type": "array", "items": items}


VECTOR3 = _obj("foxglove.Vector3", x=_num(), y=_num(), z=_num())
POINT3 = _obj("foxglove.Point3", x=_num(), y=_num(), z=_num())
QUATERNION = _obj("foxglove.Quaternion", x=_num(), y=_num(), z=_num(), w=_num())
POSE = _obj("foxglove.Pose", position=VECTOR3, orientation=QUATERNION)
COLOR = _obj("foxglove.Color", r=_num(), g=_num(), b=_num(), a=_num())
KEY_VALUE = _obj("foxglove.KeyValuePair", key={"type": "string"}, value={"type": "string"})

ARROW = _obj("foxglove.ArrowPrimitive", pose=POSE, shaft_length=_num(), shaft_diameter=_num(),
             head_length=_num(), head_diameter=_num(), color=COLOR)
CUBE = _obj("foxglove.CubePrimitive", pose=POSE, size=VECTOR3, color=COLOR)
SPHERE = _obj("foxglove.SpherePrimitive", pose=POSE, size=VECTOR3, color=COLOR)
CYLINDER = _obj("foxglove.CylinderPrimitive", pose=POSE, size=VECTOR3, bottom_scale=_num(),
                top_scale=_num(), color=COLOR)
LINE_TYPE = {"title": "foxglove.LineType",
             "oneOf": [{"title": "LINE_STRIP", "const": 0}, {"title": "LINE_LOOP", "const": 1},
                       {"title": "LINE_LIST", "const": 2}]}
LINE = _obj("foxglove.LinePrimitive", type=LINE_TYPE, pose=POSE, thickness=_num(),
            scale_invariant={"type": "boolean"}, points=_arr(POINT3), color=COLOR,
            colors=_arr(COLOR), indices=_arr({"type": "integer", "minimum": 0}))
TRIANGLES = _obj("foxglove.TriangleListPrimitive", pose=POSE, points=_arr(POINT3), color=COLOR,
                 colors=_arr(COLOR), indices=_arr({"type": "integer", "minimum": 0}))
TEXT = _obj("foxglove.TextPrimitive", pose=POSE, billboard={"type": "boolean"}, font_size=_num(),
            scale_invariant={"type": "boolean"}, color=COLOR, text={"type": "string"})
MODEL = _obj("foxglove.ModelPrimitive", pose=POSE, scale=VECTOR3, color=COLOR,
             override_color={"type": "boolean"}, url={"type": "string"},
             media_type={"type": "string"}, data={"type": "string", "contentEncoding": "base64"})
ENTITY = _obj("foxglove.SceneEntity", timestamp=_TIME, frame_id={"type": "string"}, id={"type": "string"},
              lifetime=_DURATION, frame_locked={"type": "boolean"}, metadata=_arr(KEY_VALUE),
              arrows=_arr(ARROW), cubes=_arr(CUBE), spheres=_arr(SPHERE), cylinders=_arr(CYLINDER),
              lines=_arr(LINE), triangles=_arr(TRIANGLES), texts=_arr(TEXT), models=_arr(MODEL))
DELETION_TYPE = {"title": "foxglove.SceneEntityDeletionType",
                 "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]}
DELETION = _obj("foxglove.SceneEntityDeletion", timestamp=_TIME, type=DELETION_TYPE, id={"type": "string"})

SCHEMAS = {
    "foxglove.SceneUpdate": _obj("foxglove.SceneUpdate", deletions=_arr(DELETION), entities=_arr(ENTITY)),
    "foxglove.FrameTransform": _obj("foxglove.FrameTransform", timestamp=_TIME,
                                    parent_frame_id={"type": "string"}, child_frame_id={"type": "string"},
                                    translation=VECTOR3, rotation=QUATERNION),
    "foxglove.PoseInFrame": _obj("foxglove.PoseInFrame", timestamp=_TIME, frame_id={"type": "string"}, pose=POSE),
    "foxglove.PosesInFrame": _obj("foxglove.PosesInFrame", timestamp=_TIME, frame_id={"type": "string"},
                                  poses=_arr(POSE)),
}

WORLD = "world"


def time_msg(t: float) -> dict:
    ns = int(round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def vec(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def quat_wxyz(q) -> dict:
    return {"x": float(q[1]), "y": float(q[2]), "z": float(q[3]), "w": float(q[0])}


def color(r, g, b, a=1.0) -> dict:
    return {"r": float(r), "g": float(g), "b": float(b), "a": float(a)}


IDENTITY = {"position": vec((0, 0, 0)), "orientation": quat_wxyz((1, 0, 0, 0))}


def pose(position, q_wxyz=(1.0, 0.0, 0.0, 0.0)) -> dict:
    return {"position": vec(position), "orientation": quat_wxyz(q_wxyz)}


def entity(t: float, entity_id: str, meta: list[dict] | None = None, **primitives) -> dict:
    """A SceneEntity in the world frame with every primitive list present (empty if unused)."""
    e = {"timestamp": time_msg(t), "frame_id": WORLD, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
         "frame_locked": False, "metadata": meta or []}
    for key in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        e[key] = primitives.get(key, [])
    return e


_ENC = msgspec.json.Encoder()
_POINT = b'{"x":%b,"y":%b,"z":%b}'


def points_raw(points) -> msgspec.Raw:
    """An (N, 3) array as the JSON text of a list of Point3/Vector3 objects ({"x", "y", "z"})."""
    a = np.asarray(points, dtype=float).reshape(-1, 3)
    if not len(a):
        return msgspec.Raw(b"[]")
    rows = _ENC.encode(a.tolist())[2:-2].split(b"],[")  # [[x,y,z],[x,y,z],...]
    return msgspec.Raw(b"[" + b",".join([_POINT % tuple(r.split(b",")) for r in rows]) + b"]")


def to_plain(msg):
    """A message with Raw parts as plain JSON objects (dicts, lists, numbers)."""
    return json.loads(_ENC.encode(msg))


def line(points: np.ndarray, rgba, thickness=2.0, line_type=0, scale_invariant=True) -> dict:
    """LinePrimitive: type 0 LINE_STRIP, 2 LINE_LIST (2 points per segment)."""
    return {"type": line_type, "pose": IDENTITY, "thickness": float(thickness), "scale_invariant": scale_invariant,
            "points": points_raw(points), "color": color(*rgba), "colors": [], "indices": []}


def rows_json(values) -> list[bytes]:
    """An (N, m) array as N byte strings "v1,v2,..,vm" (JSON numbers, shortest repr; a non-finite
    value, which the stages never pass on, would be null, as everywhere in the file)."""
    a = np.asarray(values, dtype=float)
    if not len(a):
        return []
    return _ENC.encode(a.reshape(len(a), -1).tolist())[2:-2].split(b"],[")


_SPHERE = (b'{"pose":{"position":{"x":%b,"y":%b,"z":%b},"orientation":{"x":%b,"y":%b,"z":%b,"w":%b}},'
           b'"size":{"x":%b,"y":%b,"z":%b},"color":{"r":%b,"g":%b,"b":%b,"a":%b}}')


def sphere_items(centers, quats_wxyz, sizes, colors_rgba) -> list[bytes]:
    """SpherePrimitives, one JSON text each: centres (N, 3), quaternions w, x, y, z (N, 4), sizes
    (N, 3) (diameters per axis), colours (N, 4)."""
    c, q, d, k = (np.asarray(a, dtype=float).reshape(-1, m) for a, m in
                  ((centers, 3), (quats_wxyz, 4), (sizes, 3), (colors_rgba, 4)))
    rows = rows_json(np.concatenate([c, q[:, [1, 2, 3, 0]], d, k], axis=1)) if len(c) else []
    return [_SPHERE % tuple(r.split(b",")) for r in rows]


def spheres(centers, quats_wxyz, sizes, colors_rgba) -> msgspec.Raw:
    """The JSON list of `sphere_items` (for a SceneEntity's `spheres`)."""
    return msgspec.Raw(b"[" + b",".join(sphere_items(centers, quats_wxyz, sizes, colors_rgba)) + b"]")


def metadata(**pairs) -> list[dict]:
    """SceneEntity metadata: KeyValuePairs, values as strings (floats in shortest repr)."""
    return [{"key": k, "value": v if isinstance(v, str) else _ENC.encode(v).decode()} for k, v in pairs.items()]


def _prism_points(footprint, z_min: float, z_max: float) -> list[tuple]:
    k = len(footprint)
    bottom = [(x, y, z_min) for x, y in footprint]
    top = [(x, y, z_max) for x, y in footprint]
    pts = []
    for i in range(k):
        j = (i + 1) % k
        pts += [bottom[i], bottom[j], top[j], bottom[i], top[j], top[i]]
    for i in range(1, k - 1):
        pts += [top[0], top[i], top[i + 1], bottom[0], bottom[i + 1], bottom[i]]
    return pts


def prism_triangles(footprint: np.ndarray, z_min: float, z_max: float, rgba) -> dict:
    """TriangleListPrimitive of a convex extruded polygon (walls, top and bottom)."""
    return prisms_triangles([(footprint, z_min, z_max)], [rgba])[0]


def prisms_triangles(prisms, colors) -> list[dict]:
    """TriangleListPrimitives of many prisms (footprint, z_min, z_max), encoded in one pass."""
    pts = [_prism_points(np.asarray(fp, dtype=float).tolist(), float(z0), float(z1)) for fp, z0, z1 in prisms]
    rows = rows_json(np.array([p for ps in pts for p in ps], dtype=float).reshape(-1, 3))
    out, at = [], 0
    for ps, rgba in zip(pts, colors):
        body = b",".join([_POINT % tuple(r.split(b",")) for r in rows[at:at + len(ps)]])
        at += len(ps)
        out.append({"pose": IDENTITY, "points": msgspec.Raw(b"[" + body + b"]"), "color": color(*rgba),
                    "colors": [], "indices": []})
    return out


def scene_update(entities: list[dict], deletions: list[dict] | None = None) -> dict:
    return {"deletions": deletions or [], "entities": entities}

