"""Strategic deconfliction of operational intents, the InterUSS way but with an exact flattening.

Two Volume4Ds conflict when their time windows overlap, then their altitude ranges, then their
outlines (shapely). Outlines are flattened through the exact WGS84 -> ENU conversion
(geodesy.LocalFrame) about a reference shared by the pair (the midpoint of their bounding
boxes, at height 0 for both, so the tangent-plane tilt cannot shift one against the other),
not InterUSS's equirectangular sphere (13-20 cm off at 1 km). Precision as F3548's
IntersectionMinimumPrecisionCm = 1: volumes closer than TOLERANCE_M (1 cm, horizontally, in
altitude and in time as 1 cm / 1 ms) count as overlapping, so an overlap of >= 1 cm is always
found and a separation of > 1 cm is reported clear. Circle outlines become circumscribed
64-gons. Many intents: `sutm.stages.volumes.candidate_pairs` (the one search, shared with
`sutm batch`: a sweep over the time windows, then altitude bands and the volumes' padded lat/lng
bounding boxes, vectorized) finds the candidate pairs; only survivors are intersected.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from sutm.stages.volumes import candidate_pairs

from ..files import InputFileError, read_regular
from .geodesy import LocalFrame
from .intent import parse_rfc3339, validate_intent

TOLERANCE_M = 0.01
TIME_TOLERANCE_S = 1e-3
_BOX_PAD_DEG = 1e-4            # ~11 m: generous padding of the prefilter boxes
MAX_INTENT_BYTES = 16 * 1024 * 1024


@dataclass(frozen=True)
class Conflict:
    """Volume a of intent i overlaps volume b of intent j (i < j). Times in seconds since the
    Unix epoch, altitudes W84 [m], horizontal overlap area [m^2] (0 when they only come within
    the 1 cm tolerance), separation [m] (0 when they intersect)."""

    intent_a: int
    intent_b: int
    volume_a: int
    volume_b: int
    time_overlap: tuple[float, float]
    altitude_overlap: tuple[float, float]
    overlap_area_m2: float
    separation_m: float


@dataclass(frozen=True)
class _Vol:
    intent: int
    index: int
    t0: float
    t1: float
    z0: float
    z1: float
    lat: np.ndarray     # outline vertices [deg]
    lng: np.ndarray


def _outline(vol: dict) -> tuple[np.ndarray, np.ndarray]:
    poly = vol.get("outline_polygon")
    if poly is not None:
        return (np.array([p["lat"] for p in poly["vertices"]], float),
                np.array([p["lng"] for p in poly["vertices"]], float))
    circ = vol["outline_circle"]
    lat0, lng0, r = circ["center"]["lat"], circ["center"]["lng"], circ["radius"]["value"]
    k = 64
    ang = 2 * np.pi * np.arange(k) / k
    xy = r / math.cos(math.pi / k) * np.column_stack([np.cos(ang), np.sin(ang), np.zeros(k)])
    lat, lng, _ = LocalFrame(lat0, lng0, 0.0).to_geodetic(xy)
    return lat, lng


def _volumes(intents: list[dict]) -> list[_Vol]:
    out = []
    for i, doc in enumerate(intents):
        for j, v in enumerate(doc.get("volumes") or []):
            lat, lng = _outline(v["volume"])
            out.append(_Vol(i, j, parse_rfc3339(v["time_start"]["value"]).timestamp(),
                            parse_rfc3339(v["time_end"]["value"]).timestamp(),
                            float(v["volume"]["altitude_lower"]["value"]),
                            float(v["volume"]["altitude_upper"]["value"]), lat, lng))
    return out


def _pair(a: _Vol, b: _Vol) -> tuple[float, float]:
    """(overlap area, separation) of two outlines flattened about a shared ENU reference."""
    lat = np.concatenate([a.lat, b.lat])
    lng = np.concatenate([a.lng, b.lng])
    frame = LocalFrame(0.5 * (lat.min() + lat.max()), 0.5 * (lng.min() + lng.max()), 0.0)
    pa = shapely.Polygon(frame.to_enu(a.lat, a.lng, np.zeros(len(a.lat)))[:, :2])
    pb = shapely.Polygon(frame.to_enu(b.lat, b.lng, np.zeros(len(b.lat)))[:, :2])
    if not pa.is_valid:
        pa = pa.buffer(0)
    if not pb.is_valid:
        pb = pb.buffer(0)
    if pa.intersects(pb):
        return float(pa.intersection(pb).area), 0.0
    return 0.0, float(pa.distance(pb))


def find_conflicts(intents: list[dict]) -> list[Conflict]:
    """Every conflicting (volume, volume) pair between different intents (validated dicts)."""
    vols = _volumes(intents)
    if len(vols) < 2:
        return []
    owner = np.array([v.intent for v in vols])
    t0 = np.array([v.t0 for v in vols])
    t1 = np.array([v.t1 for v in vols])
    z0 = np.array([v.z0 for v in vols])
    z1 = np.array([v.z1 for v in vols])
    bbox = np.array([[v.lng.min(), v.lat.min(), v.lng.max(), v.lat.max()] for v in vols])
    blocks = list(candidate_pairs(owner, t0, t1, z0, z1, bbox, tol_t=TIME_TOLERANCE_S, tol_z=TOLERANCE_M,
                                  pad=_BOX_PAD_DEG))
    ia = np.concatenate([i for i, _ in blocks]) if blocks else np.zeros(0, np.int64)
    ib = np.concatenate([j for _, j in blocks]) if blocks else np.zeros(0, np.int64)
    out = []
    for a, b in zip(ia, ib):
        va, vb = vols[a], vols[b]
        area, sep = _pair(va, vb)
        if sep > TOLERANCE_M:
            continue
        if va.intent > vb.intent:
            va, vb = vb, va
        out.append(Conflict(va.intent, vb.intent, va.index, vb.index,
                            (max(va.t0, vb.t0), min(va.t1, vb.t1)), (max(va.z0, vb.z0), min(va.z1, vb.z1)),
                            area, sep))
    out.sort(key=lambda c: (c.intent_a, c.intent_b, c.volume_a, c.volume_b))
    return out


class IntentFileError(ValueError):
    """One-line `FILE: FIELD: message`."""


def load_intent(path: str | Path) -> dict:
    """Read and validate an intent JSON file (bounded); IntentFileError with one line otherwise."""
    label = str(path)
    try:
        raw = read_regular(path, MAX_INTENT_BYTES)
    except InputFileError as exc:
        raise IntentFileError(f"{label}: (file): {exc}") from None

    def reject(name):
        raise ValueError(f"non-finite number {name}")

    try:
        doc = json.loads(raw.decode("utf-8"), parse_constant=reject)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        msg = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise IntentFileError(f"{label}: (json): expected valid UTF-8 JSON without NaN ({msg})") from None
    problem = validate_intent(doc)
    if problem:
        raise IntentFileError(f"{label}: {problem}")
    return doc


def _utc(ts: float) -> str:
    import datetime as _dt

    return _dt.datetime.fromtimestamp(ts, _dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


def deconflict_command(paths: list[Path], echo=print, err=None) -> int:
    """`sutm deconflict A_intent.json B_intent.json ...`: 0 no conflicts, 1 conflicts, 2 bad input."""
    import sys

    err = err or (lambda m: print(m, file=sys.stderr))
    if len(paths) < 2:
        err("sutm: error: deconflict: expected at least two intent files")
        return 2
    intents = []
    try:
        for p in paths:
            intents.append(load_intent(p))
    except IntentFileError as exc:
        err(f"sutm: error: {exc}")
        return 2
    conflicts = find_conflicts(intents)
    for c in conflicts:
        how = (f"overlap {c.overlap_area_m2:.3f} m^2" if c.separation_m == 0.0
               else f"within {c.separation_m * 100:.2f} cm (IntersectionMinimumPrecisionCm = 1)")
        echo(f"CONFLICT {paths[c.intent_a]} volumes[{c.volume_a}] x {paths[c.intent_b]} volumes[{c.volume_b}]: "
             f"time {_utc(c.time_overlap[0])} .. {_utc(c.time_overlap[1])}, altitude {c.altitude_overlap[0]:.2f} .. "
             f"{c.altitude_overlap[1]:.2f} m W84, {how}")
    pairs = len({(c.intent_a, c.intent_b) for c in conflicts})
    n = len(paths)
    echo(f"{len(conflicts)} conflicting volume pair(s) in {pairs} of {n * (n - 1) // 2} intent pair(s)"
         if conflicts else f"no conflicts among {n} intents")
    return 1 if conflicts else 0
