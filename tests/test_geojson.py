"""GeoJSON buildings: the shipped extract, conservative convex pieces, hostile input."""

import json
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point, Polygon
from shapely.ops import unary_union

from sutm.pipeline.utm.geodesy import LocalFrame
from sutm.pipeline.utm.geojson import GeoJSONError, circumscribed_kdop, convex_pieces, load_buildings
from sutm.stages.geometry import convexity_problem

ROOT = Path(__file__).resolve().parents[1]
EXTRACT = ROOT / "scenarios" / "data" / "downtown.geojson"
FRAME = LocalFrame(47.6097, -122.3331, -4.0)


def _fc(features):
    return {"type": "FeatureCollection", "features": features}


def _feat(coords, props=None, kind="Polygon"):
    return {"type": "Feature", "properties": props or {}, "geometry": {"type": kind, "coordinates": coords}}


def _ll(xy):
    lat, lon, _ = FRAME.to_geodetic(np.column_stack([np.asarray(xy, float), np.zeros(len(xy))]))
    pts = [[float(a), float(b)] for a, b in zip(lon, lat)]
    return pts + [pts[0]]


def _write(tmp_path, doc, name="b.geojson"):
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p


def test_shipped_extract_loads_with_its_tags():
    pieces = load_buildings(EXTRACT, FRAME, 20.0)
    doc = json.loads(EXTRACT.read_text())
    assert len({p.feature for p in pieces}) == len(doc["features"]) >= 24
    for p in pieces:
        assert convexity_problem(p.footprint) is None
        props = doc["features"][p.feature]["properties"]
        if isinstance(props.get("height"), (int, float)):
            assert p.top == props["height"]
        elif "building:levels" in props and "height" not in props:
            assert p.top == 3.0 * props["building:levels"]
        elif "height" not in props:
            assert p.top == 20.0
        assert p.base == props.get("min_height", 0.0)
    kinds = {f["geometry"]["type"] for f in doc["features"]}
    assert kinds == {"Polygon", "MultiPolygon"}


def _check_cover(footprint, pieces):
    poly = Polygon(footprint)
    union = unary_union([Polygon(p) for p in pieces])
    assert union.buffer(1e-6).contains(poly)
    assert union.area >= poly.area * (1 - 1e-9)
    rng = np.random.default_rng(0)
    lo, hi = np.min(footprint, axis=0), np.max(footprint, axis=0)
    pts = rng.uniform(lo, hi, (1000, 2))
    inside = [poly.contains(Point(p)) for p in pts]
    covered = [any(Polygon(q).buffer(1e-9).contains(Point(p)) for q in pieces) for p in pts]
    assert all(c for i, c in zip(inside, covered) if i)
    return union.area / poly.area


def test_l_shape_is_covered_exactly_by_convex_pieces():
    L = np.array([(0, 0), (55, 0), (55, 20), (20, 20), (20, 55), (0, 55)], float)
    pieces = convex_pieces(L)
    assert len(pieces) >= 2 and all(convexity_problem(p) is None for p in pieces)
    ratio = _check_cover(L, pieces)
    assert ratio == pytest.approx(1.0, abs=1e-9)   # a decomposition, not the hull


def test_random_star_polygons_are_covered():
    rng = np.random.default_rng(3)
    for _ in range(10):
        k = int(rng.integers(5, 40))
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        r = rng.uniform(5, 40, k)
        star = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
        if not Polygon(star).is_valid:
            continue
        pieces = convex_pieces(star)
        assert all(convexity_problem(p) is None for p in pieces)
        _check_cover(star, pieces)


def test_kdop_contains_a_circle_like_footprint():
    ang = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    circle = 30 * np.column_stack([np.cos(ang), np.sin(ang)])
    pieces = convex_pieces(circle)
    assert len(pieces) == 1 and len(pieces[0]) <= 100
    assert Polygon(pieces[0]).buffer(1e-9).contains(Polygon(circle))
    assert Polygon(circumscribed_kdop(circle)).area < Polygon(circle).area * 1.01


def test_multipolygon_and_hole_footprints(tmp_path):
    a = _ll([(0, 0), (20, 0), (20, 20), (0, 20)])
    b = _ll([(40, 0), (60, 0), (60, 20), (40, 20)])
    hole = _ll([(5, 5), (15, 5), (15, 15), (5, 15)])[::-1]
    p = _write(tmp_path, _fc([_feat([[a], [b]], {"height": 10}, "MultiPolygon"), _feat([a, hole], {})]))
    pieces = load_buildings(p, FRAME, 7.0)
    assert [x.name for x in pieces] == ["feature0.0", "feature0.1", "feature1"]
    assert pieces[2].top == 7.0
    assert Polygon(pieces[2].footprint).area == pytest.approx(400, rel=1e-4)  # hole filled (conservative)


SQ = [[-122.3331, 47.6097], [-122.3330, 47.6097], [-122.3330, 47.6098], [-122.3331, 47.6098], [-122.3331, 47.6097]]


@pytest.mark.parametrize("doc,field", [
    ([1, 2], "type"),
    ({"type": "Feature"}, "type"),
    (_fc("x"), "features"),
    (_fc([{"type": "Feature", "geometry": {"type": "Point", "coordinates": [0, 0]}}]), "features[0].geometry.type"),
    (_fc([_feat([SQ[:-1]])]), "features[0].geometry.coordinates[0]"),                      # unclosed
    (_fc([_feat([SQ[:3]])]), "features[0].geometry.coordinates[0]"),                       # too short
    (_fc([_feat([[["a", 1]] + SQ[1:]])]), "features[0].geometry.coordinates[0][0]"),       # wrong type
    (_fc([_feat([[[True, 1]] + SQ[1:]])]), "features[0].geometry.coordinates[0][0]"),
    (_fc([_feat([[[1e300, 47.0]] + SQ[1:-1] + [[1e300, 47.0]]])]), "features[0].geometry.coordinates[0][0]"),
    (_fc([_feat([[[-120.0, 47.6]] + SQ[1:-1] + [[-120.0, 47.6]]])]), "features[0].geometry.coordinates[0]"),  # 170 km away
    (_fc([_feat([SQ], {"height": "tall"})]), "features[0].properties.height"),
    (_fc([_feat([SQ], {"height": -3})]), "features[0].properties.height"),
    (_fc([_feat([SQ], {"building:levels": [2]})]), "features[0].properties.building:levels"),
    (_fc([_feat([SQ], {"height": 10, "min_height": 12})]), "features[0].properties.height"),
    (_fc([_feat([[SQ[0], SQ[2], SQ[1], SQ[3], SQ[0]]])]), "features[0].geometry.coordinates[0]"),  # bow tie
    (_fc([_feat([SQ]), 5]), "features[1].type"),
])
def test_hostile_geojson_is_one_line_naming_the_field(tmp_path, doc, field):
    p = _write(tmp_path, doc)
    with pytest.raises(GeoJSONError) as ei:
        load_buildings(p, FRAME, 10.0)
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith(f"{p}: {field}: "), msg


@pytest.mark.parametrize("text", ['{"type": "FeatureCollection", "features": [NaN]}',
                                  '{"type": "FeatureCollection", "features": [Infinity]}',
                                  "[" * 100_000, "not json", b"\xff\xfe"])
def test_unparseable_json_is_one_line(tmp_path, text):
    p = tmp_path / "x.geojson"
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(GeoJSONError) as ei:
        load_buildings(p, FRAME, 10.0)
    assert "\n" not in str(ei.value)


@pytest.mark.parametrize("text, needle", [
    ('{"type": "FeatureCollection", "features": [NaN]}', "finite numbers"),
    ("", "the file is empty"),
    ("   \n", "the file is empty"),
    ("not json", "expected valid JSON ("),
])
def test_unparseable_json_says_what_is_wrong(tmp_path, text, needle):
    """Each JSON problem its own message (every one used to be blamed on NaN/Infinity)."""
    p = tmp_path / "x.geojson"
    p.write_text(text)
    with pytest.raises(GeoJSONError) as ei:
        load_buildings(p, FRAME, 10.0)
    assert needle in str(ei.value) and ("NaN" not in str(ei.value) or "NaN" in text), str(ei.value)


def test_ring_and_level_messages_are_sutm_words(tmp_path):
    """A bow tie names the self-intersection and the vertex near it (not shapely's coordinates); a
    ring of no area says so with its area (not shapely's 'Valid Geometry'); building:levels is a
    number of storeys, not of metres."""
    bow = _write(tmp_path, _fc([_feat([[SQ[0], SQ[2], SQ[1], SQ[3], SQ[0]]])]), "bow.geojson")
    with pytest.raises(GeoJSONError, match=r"expected a simple ring \(got self-intersection near vertex \d\)$"):
        load_buildings(bow, FRAME, 10.0)
    a, b = SQ[0], SQ[1]
    sliver = [a, b, [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]) + 1e-12], a]  # ~1e-6 m thick, area ~4e-6 m^2
    tiny = _write(tmp_path, _fc([_feat([sliver])]), "tiny.geojson")
    with pytest.raises(GeoJSONError, match=r"expected a footprint at least 0.001 m thick \(got .* m\)$") as ei:
        load_buildings(tiny, FRAME, 10.0)
    flat = _write(tmp_path, _fc([_feat([[a, b, [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])], a]])]), "flat.geojson")
    with pytest.raises(GeoJSONError, match=r"expected a (ring with positive area|simple ring|footprint at least)") as ei:
        load_buildings(flat, FRAME, 10.0)
    assert "Valid Geometry" not in str(ei.value)
    lev = _write(tmp_path, _fc([_feat([SQ], {"building:levels": -3})]), "lev.geojson")
    with pytest.raises(GeoJSONError, match="expected a number of storeys in"):
        load_buildings(lev, FRAME, 10.0)


def test_duplicate_keys_and_holes_outside_their_ring_are_rejected(tmp_path):
    """JSON keeps the last of two equal keys silently ("height" twice); a hole must lie inside its
    exterior ring (one 5,958 km away was accepted); a hole inside is fine (filled: conservative)."""
    p = tmp_path / "dup.geojson"
    p.write_text('{"type": "FeatureCollection", "features": [{"type": "Feature", "properties": '
                 '{"height": 5, "height": 50}, "geometry": {"type": "Polygon", "coordinates": '
                 + json.dumps([SQ]) + "}}]}")
    with pytest.raises(GeoJSONError, match="expected each key once per object .*'height'"):
        load_buildings(p, FRAME, 10.0)
    far = [[x + 50.0, y] for x, y in SQ]
    out = _write(tmp_path, _fc([_feat([SQ, far])]), "out.geojson")
    with pytest.raises(GeoJSONError, match=r"coordinates\[1\]: expected an interior ring \(hole\) inside"):
        load_buildings(out, FRAME, 10.0)
    c = [0.5 * (SQ[0][0] + SQ[2][0]), 0.5 * (SQ[0][1] + SQ[2][1])]
    d = 2e-5
    inner = [[c[0] - d, c[1] - d], [c[0] + d, c[1] - d], [c[0] + d, c[1] + d], [c[0] - d, c[1] + d], [c[0] - d, c[1] - d]]
    assert load_buildings(_write(tmp_path, _fc([_feat([SQ, inner])]), "in.geojson"), FRAME, 10.0)


def test_a_million_vertices_is_rejected_fast(tmp_path):
    ring = [[-122.3331 + 1e-7 * (i % 1000), 47.6097 + 1e-7 * (i // 1000)] for i in range(1_000_000)]
    p = _write(tmp_path, _fc([_feat([ring + [ring[0]]])]))
    with pytest.raises(GeoJSONError, match="at most"):
        load_buildings(p, FRAME, 10.0)


def test_nan_coordinates_in_arrays_rejected(tmp_path):
    p = _write(tmp_path, '{"type":"FeatureCollection","features":[{"type":"Feature","properties":{},'
                         '"geometry":{"type":"Polygon","coordinates":[[[NaN,1],[1,1],[1,2],[NaN,1]]]}}]}')
    with pytest.raises(GeoJSONError, match="NaN"):
        load_buildings(p, FRAME, 10.0)


# --- the scenario fields (origin, buildings, plan.start_time, geodetic waypoints) -----------------

import yaml  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from sutm.pipeline.cli import app  # noqa: E402
from sutm.pipeline.scenario import ScenarioError, load_scenario, waypoints_3d  # noqa: E402

SCN = ROOT / "scenarios" / "geodetic_city.yaml"
runner = CliRunner()


def _scenario(tmp_path, mutate, geojson=None):
    data = yaml.safe_load(SCN.read_text())
    data["buildings"]["geojson"] = str(EXTRACT) if geojson is None else geojson
    mutate(data)
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def test_bundled_geodetic_scenario_is_local_after_loading():
    s, _ = load_scenario(SCN)
    wp = waypoints_3d(s)
    np.testing.assert_allclose(wp[:, :2], [[-180, -10], [70, -10], [70, 170]], atol=0.01)
    assert np.all(wp[:, 2] == 30.0)
    names = [o.name for o in s.obstacles]
    assert len(names) == len(load_buildings(EXTRACT, FRAME, 20.0)) and len(set(names)) == len(names)


@pytest.mark.parametrize("mutate,field", [
    (lambda d: d.pop("origin"), "plan.waypoints[0]"),
    (lambda d: (d.pop("origin"), d["plan"].update(waypoints=[[0, 0], [10, 0]])), "buildings"),
    (lambda d: d["plan"].pop("start_time"), "plan.start_time"),
    (lambda d: d["plan"].update(start_time="yesterday"), "plan.start_time"),
    (lambda d: d["plan"].update(start_time="2026-06-01T14:00:00+02:00"), "plan.start_time"),
    (lambda d: d["origin"].update(lat=95.0), "origin.lat"),
    (lambda d: d["origin"].update(lat=float("nan")), "origin.lat"),
    (lambda d: d["origin"].update(height=3), "origin.height"),
    (lambda d: d["plan"]["waypoints"][1].update(lat="north"), "plan.waypoints[1].lat"),
    (lambda d: d["plan"]["waypoints"][1].update(lat=48.6), "plan.waypoints[1]"),
    (lambda d: d["plan"]["waypoints"][1].update(foo=1), "plan.waypoints[1].foo"),
    (lambda d: d["buildings"].update(default_height=-1), "buildings.default_height"),
    (lambda d: d["buildings"].update(geojson="nope.geojson"), "buildings.geojson[")
])
def test_bad_geodetic_fields_are_one_line_exit_2(tmp_path, mutate, field):
    p = _scenario(tmp_path, mutate)
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    assert str(ei.value).startswith(f"{p}: {field}"), str(ei.value)
    res = runner.invoke(app, ["validate", str(p)])
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output


@pytest.mark.parametrize("doc", [
    '{"type": "FeatureCollection", "features": [NaN]}',
    json.dumps(_fc([_feat([SQ[:-1]])])),
    json.dumps(_fc([_feat([[[1e300, 47.0]] + SQ[1:-1] + [[1e300, 47.0]]])])),
    json.dumps(_fc([{"type": "Feature", "geometry": {"type": "LineString", "coordinates": SQ}}])),
])
def test_hostile_geojson_through_the_cli_is_one_line_exit_2(tmp_path, doc):
    g = tmp_path / "bad.geojson"
    g.write_text(doc)
    p = _scenario(tmp_path, lambda d: None, geojson="bad.geojson")
    res = runner.invoke(app, ["validate", str(p)])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "buildings.geojson[" in lines[0] and "bad.geojson" in lines[0], res.output


def test_replanned_scenario_of_a_geodetic_run_loads_from_elsewhere(tmp_path):
    """The repaired plan's YAML keeps origin, start_time and a GeoJSON path that still resolves."""
    from types import SimpleNamespace

    from sutm.pipeline.run import prepare, replanned_scenario_yaml

    s, text = load_scenario(SCN)
    prep = prepare(s, text, str(SCN))
    wp = np.array([[-180.0, -10.0, 30.0], [-10.0, -10.0, 30.0], [70.0, 10.0, 30.0], [70.0, 170.0, 30.0]])
    final = SimpleNamespace(waypoints=wp, desired=SimpleNamespace(corner_times=np.array([0.0, 20.0, 32.0, 52.0])))
    result = SimpleNamespace(final=final, reason="test", safe=True, length=1.0)
    out = tmp_path / "elsewhere" / "r.yaml"
    out.parent.mkdir()
    out.write_text(replanned_scenario_yaml(prep, result))
    s2, _ = load_scenario(out)
    assert s2.plan.start_time == s.plan.start_time and s2.origin == s.origin
    assert len(s2.obstacles) == len(s.obstacles)
