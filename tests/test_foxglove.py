"""Foxglove compatibility of the 3D topics (/scene/*, /tf, /vehicle/pose).

Foxglove's 3D panel recognises them only by the exact schema name and reads fields by name, so a
misspelt or mistyped field is silently ignored. OFFICIAL below is our own compact transcription of
Foxglove's published message definitions (repository foxglove/schemas, schemas/jsonschema/
SceneUpdate.json, FrameTransform.json, PoseInFrame.json, PosesInFrame.json and the primitives they
nest; read December 2026): field names, JSON types and nesting. The official JSON schemas list no
`required` fields; Foxglove fills absent ones with defaults, but sutm writes every field, so here
every field must be present with its official type, and no other field may appear.

Checked: the schemas sutm registers (pipeline/foxglove.py) against OFFICIAL; every message of a real
run validated with `jsonschema` against the schema registered in its file and against OFFICIAL;
time stamps {sec, nsec} integers in range and equal to the log time; quaternions normalised;
LINE_LIST point counts even, triangle lists in triples; colours in [0, 1]; the tube spheres'
size = 2 semi-axes, their pose = the /sutm/tube centre and rotation, and R diag(size/2)^2 R^T = c^2 P.
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from sutm.pipeline import foxglove as fg
from sutm.pipeline.diff import read_run

ROOT = Path(__file__).resolve().parents[1]

# --- the official definitions, transcribed: message -> {field: type} -------------------------------
# type: "number" | "integer" | "string" | "boolean" | "base64" (string) | "enum:a,b,.." (integer
# constants) | a message name | [a type] (array).
N, I, S, B = "number", "integer", "string", "boolean"
OFFICIAL: dict[str, dict[str, object]] = {
    "time": {"sec": I, "nsec": I},
    "duration": {"sec": I, "nsec": I},
    "foxglove.Vector3": {"x": N, "y": N, "z": N},
    "foxglove.Point3": {"x": N, "y": N, "z": N},
    "foxglove.Quaternion": {"x": N, "y": N, "z": N, "w": N},
    "foxglove.Pose": {"position": "foxglove.Vector3", "orientation": "foxglove.Quaternion"},
    "foxglove.Color": {"r": N, "g": N, "b": N, "a": N},
    "foxglove.KeyValuePair": {"key": S, "value": S},
    "foxglove.ArrowPrimitive": {"pose": "foxglove.Pose", "shaft_length": N, "shaft_diameter": N,
                                "head_length": N, "head_diameter": N, "color": "foxglove.Color"},
    "foxglove.CubePrimitive": {"pose": "foxglove.Pose", "size": "foxglove.Vector3", "color": "foxglove.Color"},
    "foxglove.SpherePrimitive": {"pose": "foxglove.Pose", "size": "foxglove.Vector3", "color": "foxglove.Color"},
    "foxglove.CylinderPrimitive": {"pose": "foxglove.Pose", "size": "foxglove.Vector3", "bottom_scale": N,
                                   "top_scale": N, "color": "foxglove.Color"},
    "foxglove.LinePrimitive": {"type": "enum:0,1,2", "pose": "foxglove.Pose", "thickness": N, "scale_invariant": B,
                               "points": ["foxglove.Point3"], "color": "foxglove.Color",
                               "colors": ["foxglove.Color"], "indices": [I]},
    "foxglove.TriangleListPrimitive": {"pose": "foxglove.Pose", "points": ["foxglove.Point3"],
                                       "color": "foxglove.Color", "colors": ["foxglove.Color"], "indices": [I]},
    "foxglove.TextPrimitive": {"pose": "foxglove.Pose", "billboard": B, "font_size": N, "scale_invariant": B,
                               "color": "foxglove.Color", "text": S},
    "foxglove.ModelPrimitive": {"pose": "foxglove.Pose", "scale": "foxglove.Vector3", "color": "foxglove.Color",
                                "override_color": B, "url": S, "media_type": S, "data": "base64"},
    "foxglove.SceneEntity": {"timestamp": "time", "frame_id": S, "id": S, "lifetime": "duration",
                             "frame_locked": B, "metadata": ["foxglove.KeyValuePair"],
                             "arrows": ["foxglove.ArrowPrimitive"], "cubes": ["foxglove.CubePrimitive"],
                             "spheres": ["foxglove.SpherePrimitive"], "cylinders": ["foxglove.CylinderPrimitive"],
                             "lines": ["foxglove.LinePrimitive"], "triangles": ["foxglove.TriangleListPrimitive"],
                             "texts": ["foxglove.TextPrimitive"], "models": ["foxglove.ModelPrimitive"]},
    "foxglove.SceneEntityDeletion": {"timestamp": "time", "type": "enum:0,1", "id": S},
    "foxglove.SceneUpdate": {"deletions": ["foxglove.SceneEntityDeletion"], "entities": ["foxglove.SceneEntity"]},
    "foxglove.FrameTransform": {"timestamp": "time", "parent_frame_id": S, "child_frame_id": S,
                                "translation": "foxglove.Vector3", "rotation": "foxglove.Quaternion"},
    "foxglove.PoseInFrame": {"timestamp": "time", "frame_id": S, "pose": "foxglove.Pose"},
    "foxglove.PosesInFrame": {"timestamp": "time", "frame_id": S, "poses": ["foxglove.Pose"]},
}
TOP_LEVEL = ["foxglove.SceneUpdate", "foxglove.FrameTransform", "foxglove.PoseInFrame", "foxglove.PosesInFrame"]
TOPIC_SCHEMA = {"/tf": "foxglove.FrameTransform", "/vehicle/pose": "foxglove.PoseInFrame"}  # /scene/*: SceneUpdate


def _is_3d(topic: str) -> bool:
    return topic.startswith("/scene/") or topic in TOPIC_SCHEMA


from tests.conftest import load_refgen  # noqa: E402

refgen = load_refgen()


# --- our registered schemas against the official table ---------------------------------------------

def _schema_matches(schema: dict, typ, where: str) -> None:
    """Assert that a JSON schema node describes exactly `typ` of OFFICIAL."""
    if isinstance(typ, list):
        assert schema.get("type") == "array", f"{where}: expected an array"
        _schema_matches(schema["items"], typ[0], where + "[]")
    elif typ in (N, I, S, B):
        assert schema.get("type") == typ, f"{where}: expected type {typ}, schema says {schema.get('type')}"
    elif typ == "base64":
        assert schema.get("type") == "string" and schema.get("contentEncoding") == "base64", where
    elif typ.startswith("enum:"):
        consts = sorted(o["const"] for o in schema.get("oneOf", []))
        assert consts == [int(c) for c in typ[5:].split(",")], f"{where}: enum constants {consts}"
    else:
        fields = OFFICIAL[typ]
        assert schema.get("type") == "object" and schema.get("title") == typ, \
            f"{where}: expected object titled {typ}, got {schema.get('title')}"
        props = schema.get("properties", {})
        assert set(props) == set(fields), (f"{where} ({typ}): fields differ: missing {sorted(set(fields) - set(props))}, "
                                           f"extra {sorted(set(props) - set(fields))}")
        for name, ftyp in fields.items():
            _schema_matches(props[name], ftyp, f"{where}.{name}")
    if typ in ("time", "duration"):
        assert schema["properties"]["nsec"].get("minimum") == 0
        assert schema["properties"]["nsec"].get("maximum") == 999_999_999
        if typ == "time":
            assert schema["properties"]["sec"].get("minimum") == 0


@pytest.mark.parametrize("name", TOP_LEVEL)
def test_registered_schema_matches_official_definition(name):
    assert name in fg.SCHEMAS
    _schema_matches(fg.SCHEMAS[name], name, name)


def test_schema_table_catches_a_mismatch():
    bad = json.loads(json.dumps(fg.SCHEMAS["foxglove.FrameTransform"]))
    bad["properties"]["rotation"]["properties"]["W"] = bad["properties"]["rotation"]["properties"].pop("w")
    with pytest.raises(AssertionError, match="fields differ"):
        _schema_matches(bad, "foxglove.FrameTransform", "foxglove.FrameTransform")


# --- messages against the official table -------------------------------------------------------------

def _json_type_ok(v, typ: str) -> bool:
    if typ == N:
        return type(v) in (int, float) and math.isfinite(v)
    if typ == I:
        return type(v) is int
    if typ in (S, "base64"):
        return type(v) is str
    if typ == B:
        return type(v) is bool
    raise AssertionError(typ)


def check_message(msg, typ, where: str, found: dict) -> None:
    """Assert msg is exactly `typ` (every official field present with its type, no others); collects
    the objects of each type in `found` for the semantic checks."""
    if isinstance(typ, list):
        assert type(msg) is list, f"{where}: expected an array, got {type(msg).__name__}"
        for i, item in enumerate(msg):
            check_message(item, typ[0], f"{where}[{i}]", found)
        return
    if typ.startswith("enum:"):
        assert type(msg) is int and msg in [int(c) for c in typ[5:].split(",")], f"{where}: {msg!r} not in {typ}"
        return
    if typ in (N, I, S, B, "base64"):
        assert _json_type_ok(msg, typ), f"{where}: {msg!r} is not a JSON {typ}"
        return
    fields = OFFICIAL[typ]
    assert type(msg) is dict, f"{where}: expected an object ({typ})"
    assert set(msg) == set(fields), (f"{where} ({typ}): missing {sorted(set(fields) - set(msg))}, "
                                     f"unknown {sorted(set(msg) - set(fields))}")
    for name, ftyp in fields.items():
        check_message(msg[name], ftyp, f"{where}.{name}", found)
    found.setdefault(typ, []).append((where, msg))


def check_semantics(topic: str, log_time: int, msg: dict, found: dict) -> None:
    for where, t in found.get("time", []):
        assert t["sec"] >= 0 and 0 <= t["nsec"] <= 999_999_999, where
    for where, q in found.get("foxglove.Quaternion", []):
        norm = math.sqrt(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2)
        assert abs(norm - 1.0) < 1e-9, f"{where}: quaternion norm {norm}"
    for where, c in found.get("foxglove.Color", []):
        assert all(0.0 <= c[k] <= 1.0 for k in "rgba"), f"{where}: colour {c}"
    for where, line in found.get("foxglove.LinePrimitive", []):
        n = len(line["points"])
        if line["type"] == 2:
            assert n % 2 == 0, f"{where}: LINE_LIST with an odd number of points ({n})"
        else:
            assert n >= 2, f"{where}: a line strip needs two points"
        assert line["colors"] == [] or len(line["colors"]) == n, where
        assert all(i < n for i in line["indices"]), where
        assert line["thickness"] > 0, where
    for where, tri in found.get("foxglove.TriangleListPrimitive", []):
        n = len(tri["points"])
        assert n % 3 == 0 and n > 0, f"{where}: {n} points is not a list of triangles"
        assert tri["colors"] == [] or len(tri["colors"]) == n, where
    for where, s in found.get("foxglove.SpherePrimitive", []):
        assert all(s["size"][k] >= 0 for k in "xyz"), where
    if topic.startswith("/scene/"):
        ids = [e["id"] for e in msg["entities"]]
        assert len(ids) == len(set(ids)), f"{topic}: duplicate entity ids in one update"
        for e in msg["entities"]:
            assert e["frame_id"] == fg.WORLD and e["id"], topic
            keys = [kv["key"] for kv in e["metadata"]]
            assert len(keys) == len(set(keys)), f"{topic}: metadata keys must be unique"
    else:
        stamp = msg["timestamp"]
        assert stamp["sec"] * 1_000_000_000 + stamp["nsec"] == log_time, f"{topic}: timestamp != log time"


def _quat_matrix(q: dict) -> np.ndarray:
    w, x, y, z = q["w"], q["x"], q["y"], q["z"]
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def check_run(path: Path, validate_jsonschema: bool) -> set[str]:
    """All checks on one run's file; returns its 3D topics."""
    from mcap.reader import make_reader

    run = read_run(path)
    schemas = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for ch in reader.get_summary().channels.values():
            sch = reader.get_summary().schemas[ch.schema_id]
            schemas[ch.topic] = (sch.name, sch.encoding, ch.message_encoding, json.loads(sch.data))
    topics = {t for t in run.topics if _is_3d(t)}
    assert {"/scene/obstacles", "/scene/paths", "/scene/tube", "/tf", "/vehicle/pose"} <= topics
    validators = {}
    for topic in sorted(topics):
        name, encoding, msg_encoding, schema = schemas[topic]
        assert name == TOPIC_SCHEMA.get(topic, "foxglove.SceneUpdate"), f"{topic}: schema {name}"
        assert (encoding, msg_encoding) == ("jsonschema", "json"), topic
        assert schema == fg.SCHEMAS[name], f"{topic}: registered schema is not pipeline/foxglove.py's {name}"
        if validate_jsonschema:
            import jsonschema

            cls = jsonschema.validators.validator_for(schema)
            cls.check_schema(schema)
            validators[topic] = cls(schema)
        for i, (log_time, data) in enumerate(run.topics[topic]):
            msg = json.loads(data)
            if validate_jsonschema:
                validators[topic].validate(msg)
            found: dict = {}
            check_message(msg, name, f"{topic}[{i}]", found)
            check_semantics(topic, log_time, msg, found)
    # the tube as drawn is the tube as computed: size = 2 semi-axes, pose = centre and rotation,
    # and the drawn ellipsoid R diag(size/2)^2 R^T is c^2 times the position covariance
    for suffix in ("", "_final"):
        if f"/scene/tube{suffix}" not in run.topics:
            continue
        samples = tube_samples(run, f"/sutm/tube{suffix}")
        c2 = json.loads(run.topics[f"/sutm/scan{suffix}"][0][1])["c2"]
        (_, scene), = run.topics[f"/scene/tube{suffix}"]
        spheres = [s for e in json.loads(scene)["entities"] for s in e["spheres"]]
        assert len(spheres) == len(samples) > 0
        for k, (s, tb) in enumerate(zip(spheres, samples)):
            size = np.array([s["size"][a] for a in "xyz"])
            np.testing.assert_allclose(size, 2 * np.array(tb["semi_axes"]), rtol=1e-12, atol=0, err_msg=f"tube {k}")
            np.testing.assert_allclose([s["pose"]["position"][a] for a in "xyz"], tb["center"], rtol=0, atol=0)
            q = s["pose"]["orientation"]
            assert [q["w"], q["x"], q["y"], q["z"]] == tb["quat_wxyz"]
            R = _quat_matrix(q)
            E = R @ np.diag((size / 2) ** 2) @ R.T
            P = c2 * np.array(tb["cov"]).reshape(3, 3)
            np.testing.assert_allclose(E, P, rtol=0, atol=1e-9 * max(np.abs(P).max(), 1e-300),
                                       err_msg=f"/scene/tube{suffix} sphere {k} is not the beta-ellipsoid")
    if run_format(path) < 3:  # formats 1, 2: /tf and /vehicle/pose along the declared nominal
        for (_, a), (_, b) in zip(run.topics["/tf"], run.topics["/vehicle/pose"]):
            tf, pose = json.loads(a), json.loads(b)
            assert (tf["parent_frame_id"], tf["child_frame_id"]) == (fg.WORLD, "vehicle")
            assert pose["frame_id"] == fg.WORLD and tf["translation"] == pose["pose"]["position"]
        return topics
    check_verdict_plan_scene(run)
    return topics


def run_format(path) -> int:
    from sutm.pipeline.runfile import read_run as read_contents
    return int(read_contents(path).format_version)


def tube_samples(run, topic: str) -> list[dict]:
    """Per-sample dicts of a tube topic in either layout (format 3: blocks of arrays)."""
    out = []
    for _, d in run.topics[topic]:
        m = json.loads(d)
        if isinstance(m["t"], list):
            out += [{k: m[k][i] for k in m} for i in range(len(m["t"]))]
        else:
            out.append(m)
    return out


def nominal_positions(run, topic: str) -> dict[int, list[float]]:
    """log time [ns] of each output time -> nominal position (format 3 blocks)."""
    scen = json.loads(run.topics["/sutm/scenario"][0][1])
    idx = scen["position_index"]
    out = {}
    for _, d in run.topics[topic]:
        m = json.loads(d)
        for t, x in zip(m["t"], m["state"]):
            out[int(round(t * 1e9))] = [x[i] for i in idx]
    return out


def check_verdict_plan_scene(run) -> None:
    """Format 3: /tf "vehicle" and /vehicle/pose follow the nominal of the plan the verdict is about
    (/sutm/nominal_final when replanned), "vehicle_declared" the declared /sutm/nominal; the current
    ellipsoid is that plan's tube; buildings carry their clearance and verdict as metadata;
    planner iterations are at log time 0, not on the flight's timeline."""
    replanned = "/sutm/nominal_final" in run.topics
    verdict_nom = nominal_positions(run, "/sutm/nominal_final" if replanned else "/sutm/nominal")
    declared_nom = nominal_positions(run, "/sutm/nominal")
    frames: dict[str, list] = {}
    for log_time, d in run.topics["/tf"]:
        tf = json.loads(d)
        assert tf["parent_frame_id"] == fg.WORLD
        frames.setdefault(tf["child_frame_id"], []).append((log_time, tf))
    assert set(frames) == ({"vehicle", "vehicle_declared"} if replanned else {"vehicle"})
    for child, nom in (("vehicle", verdict_nom), ("vehicle_declared", declared_nom)):
        for log_time, tf in frames.get(child, []):
            assert [tf["translation"][a] for a in "xyz"] == nom[log_time], f"/tf {child} at {log_time} ns"
        if child in frames:  # the whole flight: first and last output time
            assert frames[child][0][0] == min(nom) and frames[child][-1][0] == max(nom)
    poses = [(lt, json.loads(d)) for lt, d in run.topics["/vehicle/pose"]]
    assert [lt for lt, _ in poses] == [lt for lt, _ in frames["vehicle"]]
    for (_, pose), (_, tf) in zip(poses, frames["vehicle"]):
        assert pose["frame_id"] == fg.WORLD and pose["pose"]["position"] == tf["translation"]
    # the current ellipsoid: one entity, replaced at every checked time, the verdict plan's tube
    tube = {int(round(s["t"] * 1e9)): s for s in tube_samples(run, "/sutm/tube_final" if replanned else "/sutm/tube")}
    assert run.topics["/scene/ellipsoid"]
    for log_time, d in run.topics["/scene/ellipsoid"]:
        (ent,) = json.loads(d)["entities"]
        (sphere,) = ent["spheres"]
        assert ent["id"] == "ellipsoid/current"
        s = tube[log_time]
        assert [sphere["pose"]["position"][a] for a in "xyz"] == s["center"]
        np.testing.assert_allclose([sphere["size"][a] for a in "xyz"], 2 * np.array(s["semi_axes"]), rtol=1e-15)
    # buildings: name, verdict and clearance of the verdict's plan (and the declared plan's)
    scan = json.loads(run.topics["/sutm/scan_final" if replanned else "/sutm/scan"][-1][1])
    declared = json.loads(run.topics["/sutm/scan"][-1][1])
    (_, d), = run.topics["/scene/obstacles"]
    meta = {e["id"]: {kv["key"]: kv["value"] for kv in e["metadata"]} for e in json.loads(d)["entities"]}
    for ob, dob in zip(scan["obstacles"], declared["obstacles"]):
        m = meta[f"building/{ob['name']}"]
        assert m["name"] == ob["name"] and float(m["clearance_m"]) == ob["clearance"]
        assert m["verdict"] == ("clear" if ob["first_violation_t"] is None else "violated")
        if replanned:
            assert float(m["declared_clearance_m"]) == dob["clearance"]
    # planner iterations: their own topics, all at log time 0
    its = [t for t in run.topics if t.startswith("/scene/replan/m")]
    if replanned:
        ms = [json.loads(d)["m"] for _, d in run.topics["/sutm/replan/iteration"]]
        assert sorted(its) == [f"/scene/replan/m{m:02d}" for m in ms]
    for t in its + ["/sutm/replan/iteration", "/scene/replan"]:
        assert all(lt == 0 for lt, _ in run.topics.get(t, [])), f"{t}: planner iterations on the flight timeline"


@pytest.fixture(scope="module")
def fresh_run(tmp_path_factory):
    """A real run with every kind of 3D topic (obstacles, paths, tube, MC samples, replanning)."""
    return refgen.ci_run("paper_three_obstacles", tmp_path_factory.mktemp("fox"), figures=False)


def test_real_run_3d_topics_are_valid_foxglove(fresh_run):
    pytest.importorskip("jsonschema")
    topics = check_run(fresh_run, validate_jsonschema=True)
    assert {"/scene/mc_samples", "/scene/replan", "/scene/tube_final", "/scene/paths_final"} <= topics
    tree = [json.loads(d) for _, d in read_run(fresh_run).topics["/scene/replan"]]
    assert any(line["type"] == 2 and line["points"] for u in tree for e in u["entities"] for line in e["lines"])


@pytest.mark.parametrize("name", refgen.scenario_names())
def test_stored_references_3d_topics(name):
    check_run(refgen.reference_path(name), validate_jsonschema=False)


def test_replanned_run_tf_follows_the_final_nominal(fresh_run):
    """Issue 15: in a replanned run /tf "vehicle" is the replanned plan's nominal, not the declared one."""
    run = read_run(fresh_run)
    assert "/sutm/nominal_final" in run.topics
    final = nominal_positions(run, "/sutm/nominal_final")
    declared = nominal_positions(run, "/sutm/nominal")
    tf = [(lt, json.loads(d)) for lt, d in run.topics["/tf"]]
    vehicle = [(lt, m) for lt, m in tf if m["child_frame_id"] == "vehicle"]
    assert len(vehicle) == len(final)
    for lt, m in vehicle:
        assert [m["translation"][a] for a in "xyz"] == final[lt]
    # the two plans differ somewhere: the test can tell which one /tf follows
    common = set(final) & set(declared)
    assert max(np.abs(np.subtract(final[t], declared[t])).max() for t in common) > 0.5


def test_checks_catch_bad_messages():
    good = fg.to_plain(fg.scene_update([fg.entity(1.5, "e", lines=[fg.line(np.zeros((4, 3)), (1, 0, 0, 1),
                                                                           line_type=2)])]))
    found: dict = {}
    check_message(good, "foxglove.SceneUpdate", "m", found)
    check_semantics("/scene/x", 0, good, found)
    assert good["entities"][0]["timestamp"] == {"sec": 1, "nsec": 500_000_000}

    def fails(mutate, match):
        bad = json.loads(json.dumps(good))
        mutate(bad)
        with pytest.raises(AssertionError, match=match):
            f: dict = {}
            check_message(bad, "foxglove.SceneUpdate", "m", f)
            check_semantics("/scene/x", 0, bad, f)

    fails(lambda m: m["entities"][0]["lines"][0]["points"].pop(), "odd number")
    fails(lambda m: m["entities"][0]["timestamp"].update(sec="1"), "not a JSON integer")
    fails(lambda m: m["entities"][0]["timestamp"].update(nsec=1.0), "not a JSON integer")
    fails(lambda m: m["entities"][0]["lines"][0]["pose"]["orientation"].update(w=0.5), "quaternion norm")
    fails(lambda m: m["entities"][0].pop("frame_locked"), "missing")
    fails(lambda m: m["entities"][0]["lines"][0].update(colour={}), "unknown")
    fails(lambda m: m["entities"][0]["lines"][0].update(type=3), "not in enum")
    fails(lambda m: m["entities"][0]["lines"][0]["points"][0].update(x=True), "not a JSON number")


def test_viewer_reader_takes_both_layouts(tmp_path):
    """viewer/mcap_reader.load_run gives the same arrays from one message per sample (formats 1, 2)
    and from blocks of arrays (format 3; blocks of BLOCK samples, here split across messages)."""
    from sutm.pipeline import record
    from sutm.pipeline.mcap_io import RunWriter
    from sutm.viewer.mcap_reader import load_run

    rng = np.random.default_rng(3)
    K = record.BLOCK + 7  # two blocks
    t = np.arange(K) * 0.1
    state = rng.standard_normal((K, 6))
    desired = rng.standard_normal((K, 9))
    sigma = rng.random((K, 3))
    center, semi = rng.standard_normal((K, 3)), rng.random((K, 3))
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (K, 1))
    viol = rng.random(K) < 0.3
    scen = {"name": "x", "position_index": [0, 1, 2], "obstacles": []}
    paths = {}
    for layout in ("sample", "block"):
        p = tmp_path / f"{layout}.mcap"
        with RunWriter(p, staged=True) as w:
            w.write("/sutm/scenario", 0.0, scen, "sutm.Scenario")
            if layout == "sample":
                for k in range(K):
                    w.write("/sutm/nominal", t[k], {"t": t[k], "state": state[k], "desired": desired[k]})
                    w.write("/sutm/lc", t[k], {"t": t[k], "P": np.eye(6).ravel(), "position_sigma": sigma[k]})
                    w.write("/sutm/tube", t[k], {"t": t[k], "center": center[k], "semi_axes": semi[k],
                                                 "quat_wxyz": quat[k], "cov": np.eye(3).ravel(),
                                                 "violating": bool(viol[k])})
            else:
                record._blocks(w, "/sutm/nominal", "sutm.NominalSeries", t, state=state, desired=desired)
                record._blocks(w, "/sutm/lc", "sutm.CovarianceSeries", t, P_upper=np.ones((K, 21)),
                               position_sigma=sigma)
                record._blocks(w, "/sutm/tube", "sutm.TubeSeries", t, center=center, semi_axes=semi,
                               quat_wxyz=quat, cov=np.ones((K, 9)), violating=viol)
        paths[layout] = p
    a, b = load_run(paths["sample"]), load_run(paths["block"])
    assert len(read_run(paths["block"]).topics["/sutm/nominal"]) == 2
    for x, y in ((a.nominal, b.nominal), (a.lc, b.lc), (a.tube, b.tube)):
        for f in x.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(x, f), getattr(y, f), err_msg=f)
    np.testing.assert_array_equal(b.nominal.position, state[:, :3])
    np.testing.assert_array_equal(b.tube.violating, viol)
