"""Operational intent: Monte Carlo containment on the bundled geodetic scenario, F3548 schema, construction."""

import datetime as dt
import math
from pathlib import Path

import numpy as np
import pytest
import shapely

from sutm.pipeline.run import prepare, tube_and_scan
from sutm.pipeline.scenario import load_scenario
from sutm.pipeline.utm.geodesy import LocalFrame
from sutm.pipeline.utm.intent import OI_MAX_VERTICES, IntentConfig, build_intent, parse_rfc3339, validate_intent
from sutm.pipeline.utm.schema import start_datetime
from sutm.stages.lc import propagate_covariance
from sutm.stages.mc import run_monte_carlo
from sutm.stages.nominal import simulate_nominal

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "geodetic_city.yaml"
T0 = dt.datetime(2026, 6, 1, 14, 0, tzinfo=dt.timezone.utc)


def local_volumes(frame, intent, key="volumes"):
    """(polygons in ENU, z_lo, z_hi, t_lo, t_hi [s after start]) of an intent's volumes."""
    start = parse_rfc3339(intent["sutm"]["start_time"])
    out = []
    for v in intent[key]:
        vol = v["volume"]
        lat = np.array([p["lat"] for p in vol["outline_polygon"]["vertices"]])
        lng = np.array([p["lng"] for p in vol["outline_polygon"]["vertices"]])
        lo = frame.to_enu(lat, lng, np.full(len(lat), vol["altitude_lower"]["value"]))
        hi = frame.to_enu(lat, lng, np.full(len(lat), vol["altitude_upper"]["value"]))
        out.append((shapely.Polygon(lo[:, :2]), lo[:, 2].max(), hi[:, 2].min(),
                    (parse_rfc3339(v["time_start"]["value"]) - start).total_seconds(),
                    (parse_rfc3339(v["time_end"]["value"]) - start).total_seconds()))
    return out


def contained_fraction(frame, intent, t, pos, key="volumes"):
    """Fraction of sample positions pos (S, N, 3) at times t (N,) inside a volume whose window holds t."""
    S, N, _ = pos.shape
    inside = np.zeros((S, N), bool)
    for poly, z0, z1, ta, tb in local_volumes(frame, intent, key):
        k = (t >= ta) & (t <= tb)
        if not k.any():
            continue
        p = pos[:, k]
        ok = shapely.contains_xy(poly, p[..., 0], p[..., 1]) & (p[..., 2] >= z0) & (p[..., 2] <= z1)
        inside[:, k] |= ok
    return inside.mean()


@pytest.fixture(scope="module")
def flight():
    s, text = load_scenario(SCENARIO)
    prep = prepare(s, text, str(SCENARIO))
    nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
    tube, scan = tube_and_scan(prep, nominal, lc)
    intent = build_intent(tube.t, tube.center, tube.cov, tube.beta, s.origin.frame, start_datetime(s.plan.start_time))
    return prep, nominal, tube, scan, intent


@pytest.mark.slow
def test_monte_carlo_samples_are_contained(flight):
    """>= 99.9 % of 2,000 Monte Carlo runs' positions at every output time lie in a volume whose
    time window contains that time (and the off-nominal volumes hold more)."""
    prep, nominal, tube, scan, intent = flight
    assert scan.safe
    mc = run_monte_carlo(prep.model, prep.params, nominal, prep.P0, prep.obstacles, 2000, 1234, 2000)
    frame = prep.scenario.origin.frame
    t = mc.t
    frac = contained_fraction(frame, intent, t, mc.samples_position)
    off = contained_fraction(frame, intent, t, mc.samples_position, "off_nominal_volumes")
    assert frac >= 0.999, frac
    assert off >= frac
    # the scenario's own Monte Carlo setting (its seed, keep_samples) gives the same
    mc2 = run_monte_carlo(prep.model, prep.params, nominal, prep.P0, prep.obstacles, 200, prep.seed,
                          prep.scenario.monte_carlo.keep_samples)
    assert contained_fraction(frame, intent, mc2.t, mc2.samples_position) >= 0.999


def test_intent_of_the_bundled_scenario_validates(flight):
    prep, nominal, tube, scan, intent = flight
    assert validate_intent(intent) is None
    n = sum(len(v["volume"]["outline_polygon"]["vertices"]) for v in intent["volumes"] + intent["off_nominal_volumes"])
    assert n <= OI_MAX_VERTICES
    for v in intent["volumes"]:
        assert v["time_start"]["value"].endswith("Z") and v["volume"]["altitude_lower"]["reference"] == "W84"
        verts = v["volume"]["outline_polygon"]["vertices"]
        assert verts[0] != verts[-1]
    # consecutive volumes overlap in space and time
    frame = prep.scenario.origin.frame
    vols = local_volumes(frame, intent)
    for (pa, *_, ta0, ta1), (pb, *_, tb0, tb1) in zip(vols, vols[1:]):
        assert pa.intersects(pb) and pa.intersection(pb).area > 0
        assert tb0 < ta1


def test_every_instant_ellipse_is_inside_its_volume(flight):
    """Boundary points of every instant's horizontal beta-ellipse, vertical extremes included."""
    prep, nominal, tube, scan, intent = flight
    frame = prep.scenario.origin.frame
    vols = local_volumes(frame, intent)
    c = math.sqrt(tube.c2)
    ang = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    circle = np.column_stack([np.cos(ang), np.sin(ang)])
    for k in range(0, len(tube), 3):
        L = np.linalg.cholesky(tube.cov[k, :2, :2] + 1e-12 * np.eye(2))
        ring = tube.center[k, :2] + c * circle @ L.T
        vz = c * math.sqrt(tube.cov[k, 2, 2])
        ok = False
        for poly, z0, z1, ta, tb in vols:
            if ta <= tube.t[k] <= tb and shapely.contains_xy(poly, ring[:, 0], ring[:, 1]).all() \
                    and z0 <= tube.center[k, 2] - vz and tube.center[k, 2] + vz <= z1:
                ok = True
                break
        assert ok, tube.t[k]


def test_vertex_budget_and_edge_length_on_a_long_flight():
    """A 2-hour, 36 km zig-zag still fits OiMaxVertices and keeps every edge <= 600 m."""
    frame = LocalFrame(40.0, -3.7, 650.0)
    t = np.arange(0.0, 7200.0, 1.0)
    pos = np.column_stack([5.0 * t - 18000.0, 800.0 * np.sin(t / 300.0), 100.0 + 0 * t])
    cov = np.tile(np.diag([400.0, 400.0, 25.0]), (len(t), 1, 1))
    intent = build_intent(t, pos, cov, 0.999, frame, T0)
    assert validate_intent(intent) is None
    total = sum(len(v["volume"]["outline_polygon"]["vertices"]) for v in intent["volumes"] + intent["off_nominal_volumes"])
    assert total <= OI_MAX_VERTICES
    for poly, *_ in local_volumes(frame, intent):
        xy = np.asarray(poly.exterior.coords)
        assert np.hypot(*np.diff(xy, axis=0).T).max() <= 600.0


def test_altitudes_are_w84_and_times_widen_with_along_track_uncertainty():
    frame = LocalFrame(10.0, 20.0, 123.0)
    t = np.arange(0.0, 30.0, 0.1)
    pos = np.column_stack([4.0 * t, 0 * t, 50.0 + 0 * t])
    small = build_intent(t, pos, np.tile(np.diag([0.01, 0.01, 0.04]), (len(t), 1, 1)), 0.999, frame, T0)
    big = build_intent(t, pos, np.tile(np.diag([25.0, 0.01, 0.04]), (len(t), 1, 1)), 0.999, frame, T0)
    v = small["volumes"][0]["volume"]
    c = math.sqrt(small["sutm"]["c"] ** 2)
    assert v["altitude_lower"]["value"] == pytest.approx(123.0 + 50.0 - c * 0.2 - 1.0 - 0.01, abs=0.005)
    assert v["altitude_upper"]["value"] == pytest.approx(123.0 + 50.0 + c * 0.2 + 1.0 + 0.01, abs=0.005)
    s0 = parse_rfc3339(small["volumes"][0]["time_start"]["value"])
    b0 = parse_rfc3339(big["volumes"][0]["time_start"]["value"])
    # along-track sigma 5 m at 4 m/s -> c * 1.25 s earlier
    assert (s0 - b0).total_seconds() == pytest.approx(c * 5.0 / 4.0 - c * 0.1 / 4.0, abs=0.01)


@pytest.mark.parametrize("mutate,field", [
    (lambda d: d["volumes"][0]["volume"]["outline_polygon"]["vertices"].append(
        dict(d["volumes"][0]["volume"]["outline_polygon"]["vertices"][0])), "vertices"),
    (lambda d: d["volumes"][0]["volume"]["altitude_lower"].update(reference="SFC"), "altitude_lower"),
    (lambda d: d["volumes"][0]["time_start"].update(value="2026-06-01 14:00"), "time_start"),
    (lambda d: d["volumes"][0]["time_end"].update(value="2026-06-01T14:00:00+02:00"), "time_end"),
    (lambda d: d["volumes"][0].pop("time_end"), "time_end"),
    (lambda d: d["volumes"][0]["volume"].update(outline_circle={"center": {"lat": 0, "lng": 0},
                                                                "radius": {"value": 5, "units": "M"}}), "exactly one"),
    (lambda d: d.update(extra=1), "extra"),
])
def test_schema_violations_are_caught(mutate, field):
    t = np.arange(0.0, 10.0, 0.1)
    d = build_intent(t, np.column_stack([t, t, 30 + 0 * t]), np.tile(np.eye(3), (len(t), 1, 1)), 0.99,
                     LocalFrame(1.0, 2.0, 3.0), T0)
    assert validate_intent(d) is None
    mutate(d)
    problem = validate_intent(d)
    assert problem is not None and field in problem, problem


def test_bad_inputs_raise():
    t = np.arange(3.0)
    with pytest.raises(ValueError):
        build_intent(t, np.zeros((3, 3)), np.full((3, 3, 3), np.nan), 0.9, LocalFrame(0, 0, 0), T0)
    with pytest.raises(ValueError):
        build_intent(t, np.zeros((3, 3)), np.zeros((3, 3, 3)), 0.9, LocalFrame(0, 0, 0), T0.replace(tzinfo=None))


@pytest.mark.slow
def test_run_writes_the_intent_and_its_topics(tmp_path):
    """`sutm run` on the geodetic scenario: DIR/<name>_intent.json validates, the MCAP carries
    /scene/intent, /map/intent (foxglove.GeoJSON) and /vehicle/fix (foxglove.LocationFix)."""
    import json

    from mcap.reader import make_reader
    from typer.testing import CliRunner

    from sutm.pipeline.cli import app

    res = CliRunner().invoke(app, ["run", str(SCENARIO), "--out", str(tmp_path), "--mc-runs", "50", "-q"])
    assert res.exit_code == 0, res.output
    intent_path = tmp_path / "geodetic_city_intent.json"
    intent = json.loads(intent_path.read_text())
    assert validate_intent(intent) is None
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["intent"] == str(intent_path)
    assert intent["sutm"]["verdict"] == summary["verdict"] and intent["sutm"]["provenance"]["plan"] == "declared"
    seen = {}
    with open(tmp_path / "geodetic_city.mcap", "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(
                topics=["/scene/intent", "/map/intent", "/vehicle/fix"]):
            seen.setdefault(channel.topic, (schema.name, []))[1].append(json.loads(message.data))
    assert seen["/scene/intent"][0] == "foxglove.SceneUpdate"
    assert len(seen["/scene/intent"][1][0]["entities"]) == len(intent["volumes"]) + len(intent["off_nominal_volumes"])
    assert seen["/map/intent"][0] == "foxglove.GeoJSON"
    gj = json.loads(seen["/map/intent"][1][0]["geojson"])
    assert gj["type"] == "FeatureCollection" and gj["features"][-1]["geometry"]["type"] == "LineString"
    name, fixes = seen["/vehicle/fix"]
    assert name == "foxglove.LocationFix" and len(fixes) > 100
    assert abs(fixes[0]["latitude"] - 47.6096) < 1e-3 and len(fixes[0]["position_covariance"]) == 9
    # the same intent twice conflicts with itself; `sutm deconflict` says so
    res = CliRunner().invoke(app, ["deconflict", str(intent_path), str(intent_path)])
    assert res.exit_code == 1 and "CONFLICT" in res.output


def test_altitude_bounds_hold_over_the_whole_outline_far_from_the_origin():
    """20 km out, the Earth's curvature changes the ellipsoidal height across a volume by metres:
    every point of the outline (dense sampling) at the local z bounds stays within the W84 bounds."""
    frame = LocalFrame(52.0, 4.0, 0.0)
    t = np.arange(0.0, 200.0, 1.0)
    pos = np.column_stack([20000.0 - 100.0 * t, 0 * t, 80.0 + 0 * t])   # passes over the origin's vertical
    cov = np.tile(np.diag([1e4, 1e4, 1.0]), (len(t), 1, 1))
    intent = build_intent(t, pos, cov, 0.999, frame, T0, IntentConfig(margin_m=0.0))
    c = intent["sutm"]["c"]
    for k, v in enumerate(intent["volumes"]):
        vol = v["volume"]
        lat = np.array([p["lat"] for p in vol["outline_polygon"]["vertices"]])
        lng = np.array([p["lng"] for p in vol["outline_polygon"]["vertices"]])
        xy = frame.to_enu(lat, lng, np.zeros(len(lat)))[:, :2]
        poly = shapely.Polygon(xy)
        rng = np.random.default_rng(k)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        pts = rng.uniform(lo, hi, (3000, 2))
        pts = pts[shapely.contains_xy(poly, pts[:, 0], pts[:, 1])]
        for z in (80.0 - c * 1.0, 80.0 + c * 1.0):
            _, _, h = frame.to_geodetic(np.column_stack([pts, np.full(len(pts), z)]))
            assert vol["altitude_lower"]["value"] <= h.min() and h.max() <= vol["altitude_upper"]["value"]
