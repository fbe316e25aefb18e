"""The value comparison behind `sutm diff` (split from diff.py, which reads the runs and walks their
topics): decoded JSON values compared recursively with a numeric tolerance (|a - b| <= atol + rtol
|b|), numbers inside strings, numeric arrays as arrays, and orientations up to the sign of the
quaternion (and the axis order of a sphere's ellipsoid); the first and the largest differences
per topic are kept for the report.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Tolerance:
    rtol: float
    atol: float
    ignore: frozenset = frozenset()
    run_dir_paths: bool = False  # strings under the run's output directory compared relative to it

    def override(self, rtol: float | None, atol: float | None) -> "Tolerance":
        return Tolerance(self.rtol if rtol is None else float(rtol), self.atol if atol is None else float(atol),
                         self.ignore, self.run_dir_paths)


@dataclass
class Difference:
    """One difference; `ratio` is |a-b| / (atol + rtol |b|) for numbers, inf for structural ones."""

    path: str
    a: object
    b: object
    kind: str  # "value" (numbers), "string", "bool", "null", "type", "length", "keys", "count", "log_time", "topic"
    abs: float = math.inf
    rel: float = math.inf
    ratio: float = math.inf

    def describe(self) -> str:
        if self.kind in ("value", "log_time") and isinstance(self.a, float) and isinstance(self.b, float):
            digits = 6 if not math.isfinite(self.rel) or self.rel <= 0 else int(min(17, max(6, 2 - math.log10(self.rel))))
            rel = "inf" if not math.isfinite(self.rel) else f"{self.rel:.2g}"
            unit = " ns" if self.kind == "log_time" else ""
            return (f"{self.path}: {self.a:.{digits}g}{unit} vs {self.b:.{digits}g}{unit} "
                    f"(abs {self.abs:.2g}, rel {rel})")
        if self.kind == "string":
            return f"{self.path}: {_string_context(self.a, self.b)} (string)"
        return f"{self.path}: {_short(self.a)} vs {_short(self.b)} ({self.kind})"


def _string_context(a: str, b: str, width: int = 24) -> str:
    """Two strings around their first difference: `...abc... vs ...abd... at char N`."""
    if len(a) + len(b) <= 2 * width:
        return f"{json.dumps(a)} vs {json.dumps(b)}"
    i = next((k for k, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
    lo = max(0, i - width // 2)

    def cut(s):
        return ("..." if lo else "") + json.dumps(s[lo:lo + width])[1:-1] + ("..." if lo + width < len(s) else "")

    return f'"{cut(a)}" vs "{cut(b)}" at char {i} (lengths {len(a)}, {len(b)})'


def _short(v) -> str:
    s = v if isinstance(v, str) and v.startswith("<") else json.dumps(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _marker(v):
    """v itself if it is a scalar, else `<array>` / `<object>` (for the report)."""
    return f"<{_kind(v)}>" if isinstance(v, (dict, list)) else v


def _kind(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "bool"
    if isinstance(v, (int, float)):
        return "number"
    if isinstance(v, str):
        return "string"
    if isinstance(v, list):
        return "array"
    return "object"


@dataclass
class TopicDiff:
    topic: str
    count_a: int
    count_b: int
    tolerance: Tolerance
    n_differences: int = 0
    messages_differing: int = 0
    shown: list[Difference] = field(default_factory=list)  # the first `max_report`
    largest: Difference | None = None


class _Sink:
    """Collects differences: counts them, keeps the first few and the largest."""

    def __init__(self, td: TopicDiff, max_report: int):
        self.td, self.max_report = td, max(1, max_report)

    def add(self, d: Difference) -> None:
        td = self.td
        td.n_differences += 1
        if len(td.shown) < self.max_report:
            td.shown.append(d)
        if td.largest is None or d.ratio > td.largest.ratio:
            td.largest = d


def _fmt_path(prefix: str, parts: list) -> str:
    return prefix + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in parts)


def _is_num(v) -> bool:
    t = type(v)
    return t is float or t is int


def _numbers(a, b, tol: Tolerance, prefix, parts, sink) -> None:
    x = float(a)
    y = float(b)
    d = abs(x - y)
    bound = tol.atol + tol.rtol * abs(y)
    if d > bound:
        sink.add(Difference(_fmt_path(prefix, parts), x, y, "value", d, d / abs(y) if y else math.inf,
                            d / bound if bound > 0 else math.inf))


def _numeric_arrays(a: list, b: list, tol: Tolerance, prefix, parts, sink) -> None:
    x = np.asarray(a, dtype=float)
    y = np.asarray(b, dtype=float)
    d = np.abs(x - y)
    bound = tol.atol + tol.rtol * np.abs(y)
    bad = np.flatnonzero(d > bound)
    for i in bad:
        i = int(i)
        parts.append(i)
        _numbers(a[i], b[i], tol, prefix, parts, sink)
        parts.pop()


_QUAT_KEYS = frozenset("xyzw")


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) [w, x, y, z] (normalised here)."""
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-300)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def _orientation_ok(qa: np.ndarray, qb: np.ndarray, sa, sb, tol: Tolerance) -> np.ndarray:
    """Per row (..., 4): is orientation qa the same as qb? q and -q are one rotation; with semi-axes
    sa, sb (..., 3) given, the orientations of two ellipsoids are the same if their matrices
    R diag(s^2) R^T agree (within equal semi-axes the axes themselves are arbitrary)."""
    bound = tol.atol + tol.rtol * np.abs(qb)
    ok = np.all(np.abs(qa - qb) <= bound, axis=-1) | np.all(np.abs(qa + qb) <= bound, axis=-1)
    if sa is not None and not np.all(ok):
        Ra, Rb = _quat_matrix(qa), _quat_matrix(qb)
        Ea = Ra @ (np.asarray(sa)[..., :, None] ** 2 * np.swapaxes(Ra, -1, -2))
        Eb = Rb @ (np.asarray(sb)[..., :, None] ** 2 * np.swapaxes(Rb, -1, -2))
        scale = np.max(np.abs(Eb), axis=(-1, -2))
        ok |= np.all(np.abs(Ea - Eb) <= (tol.atol + tol.rtol * scale)[..., None, None], axis=(-1, -2))
    return ok


def _num_array(v, shape_tail: tuple) -> np.ndarray | None:
    """v as a float array whose shape ends in shape_tail, or None if it is not one (nulls, strings...)."""
    try:
        x = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return None
    if x.ndim < len(shape_tail) or x.shape[x.ndim - len(shape_tail):] != shape_tail or not np.all(np.isfinite(x)):
        return None
    if any(isinstance(e, bool) for e in np.asarray(v, dtype=object).ravel()):
        return None
    return x


def _xyzw(d) -> list | None:
    if type(d) is dict and d.keys() == _QUAT_KEYS and all(map(_is_num, d.values())):
        return [d["w"], d["x"], d["y"], d["z"]]
    return None


def _xyz(d) -> list | None:
    if type(d) is dict and d.keys() == {"x", "y", "z"} and all(map(_is_num, d.values())):
        return [d["x"], d["y"], d["z"]]
    return None


def _aligned(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """qa with the sign of each row chosen closest to qb (q and -q are one rotation)."""
    flip = np.max(np.abs(qa + qb), axis=-1) < np.max(np.abs(qa - qb), axis=-1)
    return np.where(flip[..., None], -qa, qa)


def _special_orientation(a: dict, b: dict, tol: Tolerance) -> tuple[str | None, object]:
    """Orientation keys of a compared as rotations, not as numbers: `quat_wxyz` beside `semi_axes` (a
    tube sample, as the ellipsoid), or an x/y/z/w `orientation` / `rotation` (up to sign).
    Returns (key, None) if a's value there is equivalent to b's (skip it), (key, a's value with
    the signs aligned to b's) if not, or (None, None) if a has no such key."""
    if "quat_wxyz" in a and "quat_wxyz" in b and "semi_axes" in a and "semi_axes" in b:
        qa, qb = _num_array(a["quat_wxyz"], (4,)), _num_array(b["quat_wxyz"], (4,))
        sa, sb = _num_array(a["semi_axes"], (3,)), _num_array(b["semi_axes"], (3,))
        if (qa is not None and qb is not None and sa is not None and sb is not None
                and qa.shape == qb.shape and sa.shape == sb.shape and qa.shape[:-1] == sa.shape[:-1]):
            if np.all(_orientation_ok(qa, qb, sa, sb, tol)):
                return "quat_wxyz", None
            return "quat_wxyz", _aligned(qa, qb).tolist()
        return None, None
    for key in ("orientation", "rotation"):
        qa, qb = _xyzw(a.get(key)), _xyzw(b.get(key))
        if qa is not None and qb is not None:
            qa, qb = np.array(qa, float), np.array(qb, float)
            if _orientation_ok(qa, qb, None, None, tol):
                return key, None
            w, x, y, z = _aligned(qa, qb).tolist()
            return key, {"x": x, "y": y, "z": z, "w": w}
    return None, None


def _sphere_orientation_ok(a: dict, b: dict, parts: list, tol: Tolerance) -> bool:
    """A SpherePrimitive (in a `spheres` list): orientation compared as the ellipsoid it draws."""
    if len(parts) < 2 or parts[-2] != "spheres" or "pose" not in a or "pose" not in b:
        return False
    pa, pb = a["pose"], b["pose"]
    if type(pa) is not dict or type(pb) is not dict:
        return False
    qa, qb = _xyzw(pa.get("orientation")), _xyzw(pb.get("orientation"))
    sa, sb = _xyz(a.get("size")), _xyz(b.get("size"))
    if qa is None or qb is None or sa is None or sb is None:
        return False
    return bool(_orientation_ok(np.array(qa, float), np.array(qb, float), np.array(sa) / 2, np.array(sb) / 2, tol))


def _float_text(v) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _compare(a, b, tol: Tolerance, prefix: str, parts: list, sink: _Sink) -> None:
    ta, tb = type(a), type(b)
    if (ta is dict and tb is dict and a.keys() == b.keys() == {"key", "value"} and type(a["value"]) is str
            and type(b["value"]) is str and a["key"] == b["key"]):
        # Foxglove metadata KeyValuePair: a number written as text is compared as a number
        x, y = _float_text(a["value"]), _float_text(b["value"])
        if x is not None and y is not None:
            parts.append("value")
            _numbers(x, y, tol, prefix, parts, sink)
            parts.pop()
            return
    if ta is dict and tb is dict:
        key, aligned = _special_orientation(a, b, tol)
        skip = key if aligned is None else None
        if aligned is not None:
            a = dict(a, **{key: aligned})
        if _sphere_orientation_ok(a, b, parts, tol):
            pa, pb = a["pose"], b["pose"]
            a = dict(a, pose={k: v for k, v in pa.items() if k != "orientation"})
            b = dict(b, pose={k: v for k, v in pb.items() if k != "orientation"})
        for k, va in a.items():
            if k in tol.ignore or k == skip:
                continue
            if k not in b:
                sink.add(Difference(_fmt_path(prefix, parts + [k]), _marker(va), "<missing>", "keys"))
                continue
            parts.append(k)
            _compare(va, b[k], tol, prefix, parts, sink)
            parts.pop()
        for k in b:
            if k not in a and k not in tol.ignore:
                sink.add(Difference(_fmt_path(prefix, parts + [k]), "<missing>", _marker(b[k]), "keys"))
        return
    if ta is list and tb is list:
        if len(a) != len(b):
            sink.add(Difference(_fmt_path(prefix, parts), f"<{len(a)} items>", f"<{len(b)} items>", "length"))
            return
        if a and all(map(_is_num, a)) and all(map(_is_num, b)):
            _numeric_arrays(a, b, tol, prefix, parts, sink)
            return
        for i, (va, vb) in enumerate(zip(a, b)):
            parts.append(i)
            _compare(va, vb, tol, prefix, parts, sink)
            parts.pop()
        return
    if _is_num(a) and _is_num(b):
        _numbers(a, b, tol, prefix, parts, sink)
        return
    if ta is tb and ta in (str, bool, type(None)):
        if a != b:
            sink.add(Difference(_fmt_path(prefix, parts), a, b, _kind(a)))
        return
    sink.add(Difference(_fmt_path(prefix, parts), _marker(a), _marker(b), "type"))
