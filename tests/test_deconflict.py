"""Strategic deconfliction: constructed crossings, time shifts and 1 cm precision, both directions."""

import datetime as dt
import itertools

import numpy as np
import pytest

from sutm.pipeline.utm.deconflict import find_conflicts
from sutm.pipeline.utm.geodesy import LocalFrame
from sutm.pipeline.utm.intent import build_intent, rfc3339, validate_intent

T0 = dt.datetime(2026, 6, 1, 14, 0, tzinfo=dt.timezone.utc)


def box_intent(frame, x0, x1, y0, y1, z0=50.0, z1=80.0, t0=0.0, t1=600.0):
    """One-volume intent: an ENU rectangle [m] extruded z0..z1 above the frame's altitude."""
    xy = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float)
    lat, lng, _ = frame.to_geodetic(xy)
    vol = {"volume": {"outline_polygon": {"vertices": [{"lat": float(a), "lng": float(b)} for a, b in zip(lat, lng)]},
                      "altitude_lower": {"value": frame.alt + z0, "reference": "W84", "units": "M"},
                      "altitude_upper": {"value": frame.alt + z1, "reference": "W84", "units": "M"}},
           "time_start": {"value": rfc3339(T0 + dt.timedelta(seconds=t0)), "format": "RFC3339"},
           "time_end": {"value": rfc3339(T0 + dt.timedelta(seconds=t1), up=True), "format": "RFC3339"}}
    doc = {"volumes": [vol], "off_nominal_volumes": [], "priority": 0}
    assert validate_intent(doc) is None
    return doc


FRAMES = [LocalFrame(47.6097, -122.3331, -4.0), LocalFrame(-33.86, 151.21, 25.0), LocalFrame(64.1, -21.9, 60.0)]


def both_ways(a, b):
    return len(find_conflicts([a, b])), len(find_conflicts([b, a]))


def _tube_intent(frame, start, direction):
    t = np.arange(0.0, 80.01, 0.1)
    d = np.asarray(direction, float)
    pos = np.column_stack([np.outer(t - 40.0, d) * 5.0, np.full(len(t), 40.0)])
    cov = np.tile(np.diag([1.0, 1.0, 0.3]), (len(t), 1, 1))
    return build_intent(t, pos, cov, 0.999, frame, start)


@pytest.mark.parametrize("frame", FRAMES)
def test_crossing_at_the_same_time_conflicts_and_an_hour_later_is_clear(frame):
    a = _tube_intent(frame, T0, (1, 0))
    b = _tube_intent(frame, T0, (0, 1))
    assert validate_intent(a) is None and validate_intent(b) is None
    na, nb = both_ways(a, b)
    assert na == nb > 0
    c = find_conflicts([a, b])[0]
    assert c.overlap_area_m2 > 1.0 and c.time_overlap[0] < c.time_overlap[1]
    late = _tube_intent(frame, T0 + dt.timedelta(hours=1), (0, 1))
    assert both_ways(a, late) == (0, 0)
    parallel = _tube_intent(frame, T0, (1, 0))
    assert both_ways(a, parallel)[0] > 0          # same corridor, same time


@pytest.mark.parametrize("frame", FRAMES)
@pytest.mark.parametrize("gap,expect", [(0.005, True), (0.02, False), (-0.005, True), (0.0, True)])
def test_one_centimetre_precision_horizontally(frame, gap, expect):
    for axis, (dx, dy) in itertools.product(("x", "y"), [(1, 1)]):
        a = box_intent(frame, 0, 100, 0, 40)
        if axis == "x":
            b = box_intent(frame, 100 + gap, 200, 0, 40)
        else:
            b = box_intent(frame, 0, 100, 40 + gap, 90)
        n1, n2 = both_ways(a, b)
        assert (n1 > 0) == expect and (n2 > 0) == expect, (axis, gap)


@pytest.mark.parametrize("gap,expect", [(0.005, True), (0.02, False)])
def test_one_centimetre_precision_diagonal_far_from_origin(gap, expect):
    # 3 km out from the intents' own frame, a 45 degree boundary
    frame = FRAMES[0]
    s = gap / np.sqrt(2)

    def tri(off):
        xy = np.array([[3000, 3000, 0], [3100, 3000, 0], [3000, 3100, 0]], float) + [off, off, 0]
        lat, lng, _ = frame.to_geodetic(xy)
        doc = box_intent(frame, 0, 1, 0, 1)
        doc["volumes"][0]["volume"]["outline_polygon"]["vertices"] = [
            {"lat": float(a), "lng": float(b)} for a, b in zip(lat, lng)]
        return doc

    a = tri(0.0)
    xy = np.array([[3100 + s, 3000 + s, 0], [3100 + s, 3100 + s, 0], [3000 + s, 3100 + s, 0]], float)
    lat, lng, _ = frame.to_geodetic(xy)
    b = box_intent(frame, 0, 1, 0, 1)
    b["volumes"][0]["volume"]["outline_polygon"]["vertices"] = [{"lat": float(p), "lng": float(q)} for p, q in zip(lat, lng)]
    n1, n2 = both_ways(a, b)
    assert (n1 > 0) == expect and (n2 > 0) == expect


@pytest.mark.parametrize("gap,expect", [(0.005, True), (0.02, False)])
def test_one_centimetre_precision_in_altitude(gap, expect):
    f = FRAMES[1]
    a = box_intent(f, 0, 100, 0, 100, 50.0, 80.0)
    b = box_intent(f, 50, 150, 50, 150, 80.0 + gap, 120.0)
    n1, n2 = both_ways(a, b)
    assert (n1 > 0) == expect and (n2 > 0) == expect


def test_touching_in_time_conflicts_and_a_second_apart_is_clear():
    f = FRAMES[0]
    a = box_intent(f, 0, 100, 0, 100, t0=0, t1=60)
    assert both_ways(a, box_intent(f, 50, 150, 50, 150, t0=60, t1=120))[0] == 1
    assert both_ways(a, box_intent(f, 50, 150, 50, 150, t0=61, t1=120)) == (0, 0)


def test_many_intents_match_brute_force():
    """STRtree + filters find exactly the pairs that an all-pairs check finds."""
    f = FRAMES[0]
    rng = np.random.default_rng(5)
    intents = []
    for _ in range(60):
        x, y = rng.uniform(-2000, 2000, 2)
        w, h = rng.uniform(20, 300, 2)
        t0 = rng.uniform(0, 3000)
        z0 = rng.uniform(0, 100)
        intents.append(box_intent(f, x, x + w, y, y + h, z0, z0 + 30, t0, t0 + 600))
    got = {(c.intent_a, c.intent_b) for c in find_conflicts(intents)}
    brute = set()
    for i, j in itertools.combinations(range(len(intents)), 2):
        if find_conflicts([intents[i], intents[j]]):
            brute.add((i, j))
    assert got == brute and len(got) > 0


# --- `sutm deconflict` ------------------------------------------------------------------------

import json  # noqa: E402

from typer.testing import CliRunner  # noqa: E402

from sutm.pipeline.cli import app  # noqa: E402

runner = CliRunner()


def _files(tmp_path, *docs):
    out = []
    for i, d in enumerate(docs):
        p = tmp_path / f"i{i}_intent.json"
        p.write_text(d if isinstance(d, str) else json.dumps(d))
        out.append(str(p))
    return out


def test_cli_exit_codes(tmp_path):
    f = FRAMES[0]
    a = _tube_intent(f, T0, (1, 0))
    b = _tube_intent(f, T0, (0, 1))
    late = _tube_intent(f, T0 + dt.timedelta(hours=1), (0, 1))
    res = runner.invoke(app, ["deconflict", *_files(tmp_path, a, b)])
    assert res.exit_code == 1 and "CONFLICT" in res.output and "W84" in res.output and "m^2" in res.output
    res = runner.invoke(app, ["deconflict", *_files(tmp_path, a, late)])
    assert res.exit_code == 0 and "no conflicts" in res.output


@pytest.mark.parametrize("text", [
    "not json", '{"volumes": [NaN]}', '{"volumes": 3}', "[1, 2]", '{"volumes": []}',
    '{"volumes": [{"volume": {"outline_polygon": {"vertices": [{"lat": 1e9, "lng": 0}, {"lat": 0, "lng": 1}, '
    '{"lat": 1, "lng": 1}]}, "altitude_lower": {"value": 0, "reference": "W84", "units": "M"}, '
    '"altitude_upper": {"value": 10, "reference": "W84", "units": "M"}}, '
    '"time_start": {"value": "2026-06-01T14:00:00Z", "format": "RFC3339"}, '
    '"time_end": {"value": "2026-06-01T15:00:00Z", "format": "RFC3339"}}]}',
    "[" * 50_000,
])
def test_cli_bad_intent_is_one_line_exit_2(tmp_path, text):
    good = box_intent(FRAMES[0], 0, 10, 0, 10)
    res = runner.invoke(app, ["deconflict", *_files(tmp_path, good, text)])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "i1_intent.json" in lines[0], res.output


def test_self_intersecting_or_antimeridian_outlines_are_rejected():
    """A bow-tie outline was 'repaired' by buffer(0), which can drop a lobe (a conflict missed); an
    outline across the antimeridian flattens into a polygon round the globe. Both are one-line
    errors naming the vertices; a plain box stays valid."""
    import copy

    doc = box_intent(FRAMES[0], -10.0, 10.0, -10.0, 10.0)
    verts = doc["volumes"][0]["volume"]["outline_polygon"]["vertices"]
    bow = copy.deepcopy(doc)
    v = bow["volumes"][0]["volume"]["outline_polygon"]["vertices"]
    v[1], v[2] = v[2], v[1]
    assert "simple outline" in validate_intent(bow)
    wrap = copy.deepcopy(doc)
    w = wrap["volumes"][0]["volume"]["outline_polygon"]["vertices"]
    for p, lng in zip(w, (179.9999, -179.9999, -179.9999, 179.9999)):
        p["lng"] = lng
    assert "antimeridian" in validate_intent(wrap)
    assert validate_intent(doc) is None and len(verts) == 4
