"""Buildings from a GeoJSON FeatureCollection of Polygon/MultiPolygon footprints in lon/lat.

Height (top, m above the local ground z = 0) from the `height` property, else
`building:levels` x 3 m, else the scenario's `default_height`; base from `min_height` [0].
Footprints are projected into the local ENU frame (x east, y north) of the scenario origin.
The scan and the planner need convex prisms, so every footprint becomes convex pieces whose
union CONTAINS it: a convex footprint is its own hull; a non-convex one is cut into shapely's
constrained Delaunay triangles (whose union is exactly the footprint), merged greedily into
convex pieces (a triangle joins a piece only when the pair's convex hull has the area of both,
so each piece's hull equals the union it replaces). Holes (courtyards) are filled: conservative.
A piece with more than MAX_PIECE_VERTICES vertices is replaced by a circumscribed 32-direction
polygon (support lines of the hull): conservative, a few cm larger on a 50 m footprint.
Loading is bounded (file size, features, vertices, coordinate range); NaN/inf, wrong types,
unclosed rings and self-intersecting rings are one-line errors naming feature and property.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import MultiPoint, Polygon

from sutm.stages.geometry import MIN_FOOTPRINT_SIZE

from ..files import InputFileError, read_regular
from .geodesy import LocalFrame

MAX_FILE_BYTES = 16 * 1024 * 1024
MAX_FEATURES = 10_000
MAX_FEATURE_VERTICES = 5_000        # positions in all rings of one feature
MAX_TOTAL_VERTICES = 200_000
MAX_PIECES = 10_000                 # convex pieces in all (the scenario's obstacle cap)
MAX_PIECE_VERTICES = 100            # the scenario's polygon-vertex cap
MAX_DISTANCE = 50_000.0             # horizontal distance of any vertex from the origin [m]
MAX_HEIGHT = 1_000.0                # building top [m]
LEVEL_HEIGHT = 3.0                  # metres per building:levels
_NUM = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(m)?\s*$")


class GeoJSONError(ValueError):
    """One-line `FILE: FIELD: message`."""

    def __init__(self, file: str, field: str, message: str):
        self.file, self.field, self.message = file, field, message
        super().__init__(f"{file}: {field}: {message}")


@dataclass(frozen=True)
class BuildingPiece:
    """One convex prism of a building: footprint (K,2) ENU [m] counter-clockwise, base/top [m]."""

    name: str
    footprint: np.ndarray
    base: float
    top: float
    feature: int


def _shown(v) -> str:
    s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def _near_vertex(reason: str, xy: np.ndarray) -> int:
    """Index of the ring vertex nearest the point in a shapely validity reason ('...[x y]')."""
    try:
        x, y = (float(a) for a in reason.split("[", 1)[1].rstrip("]").split()[:2])
    except (ValueError, IndexError):
        return 0
    return int(np.argmin(np.hypot(xy[:-1, 0] - x, xy[:-1, 1] - y)))


def _reject_constant(name):
    raise ValueError(f"non-finite number {name}")


def _no_duplicate_keys(pairs):
    """object_pairs_hook: a JSON object with a key twice is an error (the standard library keeps the
    last silently; YAML scenarios reject duplicates too)."""
    d = {}
    for k, v in pairs:
        if k in d:
            raise ValueError(f"duplicate key {k!r} in one JSON object")
        d[k] = v
    return d


def read_geojson(path: str | Path, label: str | None = None) -> dict:
    """Bounded read of a GeoJSON file (size, UTF-8, NaN/inf, nesting); returns the decoded object."""
    label = str(path) if label is None else label
    try:
        raw = read_regular(path, MAX_FILE_BYTES)
    except InputFileError as exc:
        raise GeoJSONError(label, "(file)", str(exc)) from None
    try:
        return json.loads(raw.decode("utf-8"), parse_constant=_reject_constant, object_pairs_hook=_no_duplicate_keys)
    except UnicodeDecodeError as exc:
        raise GeoJSONError(label, "(file)", f"expected UTF-8 text (got byte 0x{raw[exc.start]:02x} "
                                            f"at offset {exc.start})") from None
    except RecursionError:
        raise GeoJSONError(label, "(json)", "expected a shallow JSON document (nesting too deep)") from None
    except ValueError as exc:
        detail = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        if not raw.strip():
            what = "expected a GeoJSON document (the file is empty)"
        elif detail.startswith("non-finite"):
            what = "expected finite numbers (JSON has no NaN/Infinity)"
        elif detail.startswith("duplicate key"):
            what = "expected each key once per object"
        else:
            what = "expected valid JSON"
        raise GeoJSONError(label, "(json)", f"{what} ({detail})") from None


def _number(v, label, field, lo, hi, lo_open=False, unit="a number of metres"):
    """A finite number (or a numeric string, optionally ending in ' m') within [lo, hi]."""
    x = None
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        try:
            x = float(v)
        except OverflowError:
            x = None
    elif isinstance(v, str):
        m = _NUM.match(v)
        if m:
            x = float(m.group(1))
    if x is None or not math.isfinite(x) or x > hi or x < lo or (lo_open and x <= lo):
        brack = "(" if lo_open else "["
        raise GeoJSONError(label, field, f"expected {unit} in {brack}{lo:g}, {hi:g}] (got {_shown(v)})")
    return x


def _ring(ring, label: str, field: str) -> np.ndarray:
    if not isinstance(ring, list):
        raise GeoJSONError(label, field, f"expected a list of [lon, lat] positions (got {type(ring).__name__})")
    if len(ring) > MAX_FEATURE_VERTICES:
        raise GeoJSONError(label, field, f"expected at most {MAX_FEATURE_VERTICES:,} positions (got {len(ring):,})")
    if len(ring) < 4:
        raise GeoJSONError(label, field, f"expected a closed ring of at least 4 positions (got {len(ring)})")
    out = np.empty((len(ring), 2))
    for j, p in enumerate(ring):
        if (not isinstance(p, list) or len(p) not in (2, 3)
                or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in p)):
            raise GeoJSONError(label, f"{field}[{j}]", f"expected a position [lon, lat] or [lon, lat, alt] "
                                                       f"of numbers (got {_shown(p)})")
        try:
            lon, lat = float(p[0]), float(p[1])
        except OverflowError:
            lon = lat = math.inf
        if not (math.isfinite(lon) and math.isfinite(lat)) or abs(lon) > 180 or abs(lat) > 90:
            raise GeoJSONError(label, f"{field}[{j}]", f"expected lon in [-180, 180] and lat in [-90, 90] "
                                                       f"degrees (got {_shown(p)})")
        out[j] = lon, lat
    if not np.array_equal(out[0], out[-1]):
        raise GeoJSONError(label, field, "expected a closed ring (last position equal to the first)")
    return out


def _polygons(geom, label: str, field: str) -> list[list[np.ndarray]]:
    if not isinstance(geom, dict):
        raise GeoJSONError(label, field, f"expected a geometry object (got {_shown(geom)})")
    kind = geom.get("type")
    coords = geom.get("coordinates")
    if kind == "Polygon":
        polys, fields = [coords], [f"{field}.coordinates"]
    elif kind == "MultiPolygon":
        if not isinstance(coords, list) or not coords:
            raise GeoJSONError(label, f"{field}.coordinates", "expected a non-empty list of polygons")
        polys, fields = coords, [f"{field}.coordinates[{i}]" for i in range(len(coords))]
    else:
        raise GeoJSONError(label, f"{field}.type", f"expected 'Polygon' or 'MultiPolygon' (got {_shown(kind)})")
    out = []
    for poly, f in zip(polys, fields):
        if not isinstance(poly, list) or not poly:
            raise GeoJSONError(label, f, "expected a list of rings (exterior first)")
        out.append([_ring(r, label, f"{f}[{k}]") for k, r in enumerate(poly)])
    return out


def _convex(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise hull vertices (K,2) of points, no repeated closing vertex."""
    hull = MultiPoint(points).convex_hull
    v = np.asarray(shapely.get_coordinates(hull.exterior))[:-1]
    return v[::-1] if _area(v) < 0 else v


def _area(v: np.ndarray) -> float:
    x, y = v[:, 0], v[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def circumscribed_kdop(v: np.ndarray, k: int = 32) -> np.ndarray:
    """Polygon (k,2) bounded by the k support lines of convex v at angles 2*pi*j/k: contains v."""
    ang = 2 * np.pi * np.arange(k) / k
    n = np.column_stack([np.cos(ang), np.sin(ang)])
    h = (v @ n.T).max(axis=0)
    n2, h2 = np.roll(n, -1, axis=0), np.roll(h, -1)
    det = n[:, 0] * n2[:, 1] - n[:, 1] * n2[:, 0]
    x = (h * n2[:, 1] - h2 * n[:, 1]) / det
    y = (n[:, 0] * h2 - n2[:, 0] * h) / det
    return _convex(np.column_stack([x, y]))


def convex_pieces(exterior: np.ndarray) -> list[np.ndarray]:
    """Convex polygons whose union contains the simple polygon `exterior` (K,2), closing vertex optional."""
    poly = Polygon(exterior)
    hull = _convex(exterior)
    area = poly.area
    if abs(_area(hull) - area) <= 1e-9 * max(area, 1e-300):
        pieces = [hull]
    else:
        tris = [np.asarray(shapely.get_coordinates(t.exterior))[:-1]
                for t in shapely.get_parts(shapely.constrained_delaunay_triangles(poly))]
        pieces_pts: list[np.ndarray] = []
        pieces_area: list[float] = []
        for tri in tris:
            a = abs(_area(tri))
            if a <= 0:
                continue
            for i, pts in enumerate(pieces_pts):
                # adjacent (shares an edge: two vertices) and the union is still convex
                shared = (np.abs(pts[:, None, :] - tri[None, :, :]).max(axis=2) < 1e-9).any(axis=0).sum()
                if shared < 2:
                    continue
                merged = np.vstack([pts, tri])
                h = _convex(merged)
                if abs(_area(h) - (pieces_area[i] + a)) <= 1e-9 * (pieces_area[i] + a):
                    pieces_pts[i] = h
                    pieces_area[i] += a
                    break
            else:
                pieces_pts.append(_convex(tri))
                pieces_area.append(a)
        pieces = pieces_pts
    return [circumscribed_kdop(p) if len(p) > MAX_PIECE_VERTICES else p for p in pieces]


def load_buildings(path: str | Path, frame: LocalFrame, default_height: float,
                   label: str | None = None) -> list[BuildingPiece]:
    """Convex building pieces (local ENU) from a GeoJSON FeatureCollection; GeoJSONError on bad input."""
    label = str(path) if label is None else label
    doc = read_geojson(path, label)
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        got = doc.get("type") if isinstance(doc, dict) else type(doc).__name__
        raise GeoJSONError(label, "type", f"expected a GeoJSON 'FeatureCollection' (got {_shown(got)})")
    feats = doc.get("features")
    if not isinstance(feats, list):
        raise GeoJSONError(label, "features", f"expected a list of features (got {type(feats).__name__})")
    if len(feats) > MAX_FEATURES:
        raise GeoJSONError(label, "features", f"expected at most {MAX_FEATURES:,} features (got {len(feats):,})")
    pieces: list[BuildingPiece] = []
    total = 0
    for i, feat in enumerate(feats):
        f = f"features[{i}]"
        if not isinstance(feat, dict) or feat.get("type") != "Feature":
            raise GeoJSONError(label, f"{f}.type", "expected a GeoJSON 'Feature'")
        props = feat.get("properties") or {}
        if not isinstance(props, dict):
            raise GeoJSONError(label, f"{f}.properties", f"expected a mapping (got {type(props).__name__})")
        base = _number(props["min_height"], label, f"{f}.properties.min_height", 0.0, MAX_HEIGHT) \
            if props.get("min_height") is not None else 0.0
        if props.get("height") is not None:
            top = _number(props["height"], label, f"{f}.properties.height", 0.0, MAX_HEIGHT, lo_open=True)
            which = "height"
        elif props.get("building:levels") is not None:
            top = LEVEL_HEIGHT * _number(props["building:levels"], label, f"{f}.properties.building:levels",
                                         0.0, MAX_HEIGHT / LEVEL_HEIGHT, lo_open=True, unit="a number of storeys")
            which = "building:levels"
        else:
            top, which = float(default_height), "height"
        if top <= base:
            raise GeoJSONError(label, f"{f}.properties.{which}",
                               f"expected a top above min_height {base:g} m (got {top:g} m)")
        polys = _polygons(feat.get("geometry"), label, f"{f}.geometry")
        n = sum(len(r) for p in polys for r in p)
        if n > MAX_FEATURE_VERTICES:
            raise GeoJSONError(label, f"{f}.geometry", f"expected at most {MAX_FEATURE_VERTICES:,} positions "
                                                       f"in one feature (got {n:,})")
        total += n
        if total > MAX_TOTAL_VERTICES:
            raise GeoJSONError(label, f"{f}.geometry", f"expected at most {MAX_TOTAL_VERTICES:,} positions "
                                                       "in the whole file")
        parts = []
        for k, rings in enumerate(polys):
            ll = rings[0]
            xy = frame.to_enu(ll[:, 1], ll[:, 0])[:, :2]
            where = f"{f}.geometry.coordinates" + (f"[{k}]" if len(polys) > 1 else "") + "[0]"
            far = np.hypot(xy[:, 0], xy[:, 1])
            if not np.all(np.isfinite(xy)) or far.max() > MAX_DISTANCE:
                raise GeoJSONError(label, where, f"expected every vertex within {MAX_DISTANCE / 1000:g} km of "
                                                 f"the origin (got {far.max() / 1000:.4g} km)")
            ring = Polygon(xy[:-1])
            if not ring.is_valid:
                reason = shapely.is_valid_reason(ring)
                what = reason.split("[")[0].strip().lower() or "an invalid ring"
                raise GeoJSONError(label, where, f"expected a simple ring (got {what}"
                                                 + (f" near vertex {_near_vertex(reason, xy)}" if "[" in reason else "")
                                                 + ")")
            if ring.area <= 1e-6:
                raise GeoJSONError(label, where, f"expected a ring with positive area (got {ring.area:.3g} m^2)")
            thick = 2.0 * ring.area / ring.length
            if not thick >= MIN_FOOTPRINT_SIZE:
                raise GeoJSONError(label, where, f"expected a footprint at least {MIN_FOOTPRINT_SIZE:g} m thick "
                                                 f"(got 2 area / perimeter = {thick:.3g} m)")
            for h, hole in enumerate(rings[1:], 1):  # holes are filled (conservative), but must be holes
                hxy = frame.to_enu(hole[:, 1], hole[:, 0])[:, :2]
                hwhere = where[:-3] + f"[{h}]"
                if not (np.all(np.isfinite(hxy)) and ring.buffer(1e-6).contains(MultiPoint(hxy))):
                    raise GeoJSONError(label, hwhere, "expected an interior ring (hole) inside its exterior ring")
            parts.extend(convex_pieces(xy[:-1]))
        for j, v in enumerate(parts):
            name = f"feature{i}" if len(parts) == 1 else f"feature{i}.{j}"
            pieces.append(BuildingPiece(name=name, footprint=v, base=base, top=top, feature=i))
        if len(pieces) > MAX_PIECES:
            raise GeoJSONError(label, f"{f}.geometry", f"expected at most {MAX_PIECES:,} convex pieces in all")
    return pieces


def as_obstacles(pieces: list[BuildingPiece]) -> list[dict]:
    """Scenario `obstacles` entries ({name, polygon, base, top}) for the pieces."""
    return [{"name": p.name, "polygon": [[float(x), float(y)] for x, y in p.footprint],
             "base": p.base, "top": p.top} for p in pieces]
