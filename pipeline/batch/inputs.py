"""Inputs of `sutm batch`: scenario files, directories of them, or JSON-lines plans against one base.

A JSON-lines file holds one plan per line, flown against the base scenario given with `--base`:
`{"id": "d0001", "waypoints": [[x, y], ...], "speed": 6.0, "altitude": 40.0,
"start_time": "2026-12-15T08:00:00Z", "vehicle": {"mass": 1.6}}` — `waypoints` and exactly one of
`speed` / `times` are required; `altitude`, `blend_time`, `start_time` (RFC 3339 UTC, or seconds
from the batch's epoch) and `vehicle` (fields of the base's vehicle to override) are optional.
Positions in the base scenario's local frame [m] (x east, y north, z up), speeds [m/s], times [s].

Structural problems (a line that is not a JSON object, a missing or repeated id, an unknown key)
stop the batch with one line naming the file, the line and the field (exit 2). A plan whose values
the scenario schema rejects becomes an ERROR row instead: one bad plan never stops a fleet.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..files import InputFileError, open_regular
from ..scenario import ScenarioError, read_yaml as _read_yaml

MAX_JSONL_BYTES = 512 * 2**20   # a JSON-lines file of plans [bytes]
MAX_LINE_BYTES = 2**20          # one plan line [bytes]
MAX_PLANS = 1_000_000           # plans in one batch
MAX_SCENARIO_FILES = 100_000    # scenario files from the command line and directories
PLAN_KEYS = frozenset({"id", "waypoints", "speed", "times", "altitude", "blend_time", "start_time", "vehicle"})
ID_PATTERN = re.compile(r"[A-Za-z0-9_.:-]{1,128}")  # fullmatch: "$" also matches before a final newline


class BatchInputError(ScenarioError):
    """A batch input problem: one line `FILE: FIELD: expected … (got …)`; exit 2."""


@dataclass(frozen=True)
class BaseScenario:
    """The decoded mapping of a base scenario (validated once per worker), keyed by a content hash."""

    key: str
    label: str
    data: dict


@dataclass(frozen=True)
class PlanSpec:
    """One plan of the batch.

    id: unique plan id; source: where it came from (file, or file:line); base: key of the
    BaseScenario it is flown against (None: `data` is a whole scenario mapping); data: the whole
    scenario mapping, or the plan's fields (see the module docstring); start_time: absolute start
    [s since the Unix epoch, UTC] or None (then the batch epoch 0).
    """

    id: str
    source: str
    base: str | None
    data: dict
    start_time: float | None = None


@dataclass
class BatchInputs:
    plans: list[PlanSpec] = field(default_factory=list)
    bases: dict[str, BaseScenario] = field(default_factory=dict)


def parse_start_time(value, label: str, where: str) -> float:
    """RFC 3339 UTC (`2026-12-15T08:00:00Z`, fractional seconds allowed) or seconds -> float seconds."""
    if isinstance(value, bool) or value is None:
        raise BatchInputError(label, where, f"expected an RFC 3339 UTC time or seconds (got {value!r})")
    if isinstance(value, (int, float)):
        v = float(value)
        if not (abs(v) < 1e11):
            raise BatchInputError(label, where, f"expected seconds within ±1e11 (got {value!r})")
        return v
    if isinstance(value, str) and re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d{1,9})?(Z|[+-]00:00)", value):
        text = value.replace("Z", "+00:00")
        frac = re.search(r"\.(\d+)", text)
        base = re.sub(r"\.\d+", "", text)
        try:
            t = _dt.datetime.fromisoformat(base)
        except ValueError:
            raise BatchInputError(label, where, f"expected a valid RFC 3339 time (got {value!r})") from None
        return t.timestamp() + (float("0." + frac.group(1)) if frac else 0.0)
    raise BatchInputError(label, where, f"expected an RFC 3339 UTC time such as 2026-12-15T08:00:00Z (got {value!r})")


def _base(path: Path) -> BaseScenario:
    """The base scenario, validated here once: a problem no plan can override (anything but the
    vehicle, which a plan's "vehicle" may replace) stops the batch with one line (exit 2) instead
    of turning every plan into the same ERROR row."""
    import copy

    from ..scenario import ScenarioError, parse_scenario

    data, text = _read_yaml(path)
    scn = None
    try:
        scn = parse_scenario(copy.deepcopy(data), str(path))
    except ScenarioError as exc:
        if not exc.field.startswith("vehicle"):
            raise
    extra = b""
    if isinstance(data.get("buildings"), dict):
        data, extra = _inline_buildings(data, path, scn)
    key = hashlib.blake2b(json.dumps(data, sort_keys=True, default=str).encode() + extra,
                          digest_size=12).hexdigest()
    return BaseScenario(key=key, label=str(path), data=data)


def _inline_buildings(data: dict, path: Path, scn) -> tuple[dict, bytes]:
    """A base's GeoJSON buildings (`buildings.geojson`, relative to the base file) as plain
    `obstacles` entries of its mapping, so that its key covers what the buildings are, not only
    the file's name (an edited GeoJSON must not let a resume or a worker's cache reuse rows or
    bases made with the old one), every plan reads them as the base did (a plan's own "vehicle"
    re-parses the base with the plans file as its label, which moved the relative path), and
    workers need no access to the file. With a base that did not parse (a vehicle a plan
    replaces), the path is made absolute and the file's SHA-256 goes into the key instead."""
    b = data["buildings"]
    n_own = len(data.get("obstacles") or [])
    if scn is not None:
        out = {k: v for k, v in data.items() if k != "buildings"}
        out["obstacles"] = list(data.get("obstacles") or []) + [o.model_dump(exclude_none=True)
                                                                 for o in scn.obstacles[n_own:]]
        return out, b""
    gj = Path(str(b.get("geojson", "")))
    gj = gj if gj.is_absolute() else path.parent / gj
    try:
        digest = hashlib.sha256(gj.read_bytes()).digest()
    except OSError:
        digest = b"unreadable"
    return {**data, "buildings": {**b, "geojson": str(gj.resolve())}}, digest


def _jsonl(path: Path, base: BaseScenario, out: BatchInputs, seen: set[str]) -> None:
    label = str(path)
    try:
        fh = open_regular(path, MAX_JSONL_BYTES)  # a FIFO or device is refused, never opened
    except InputFileError as exc:
        raise BatchInputError(label, "(file)", str(exc)) from None
    read = 0
    with fh:
        for lineno, raw in enumerate(fh, start=1):
            read += len(raw)
            if read > MAX_JSONL_BYTES:  # the file grew past its stat size
                raise BatchInputError(label, "(file)", f"expected at most {MAX_JSONL_BYTES // 2**20} MB")
            where = f"line {lineno}"
            if len(raw) > MAX_LINE_BYTES:
                raise BatchInputError(label, where, f"expected a line of at most {MAX_LINE_BYTES:,} bytes")
            if not raw.strip():
                continue
            try:
                obj = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
            except (UnicodeDecodeError, ValueError) as exc:
                raise BatchInputError(label, where, f"expected one JSON object per line ({_short(exc)})") from None
            if not isinstance(obj, dict):
                raise BatchInputError(label, where, f"expected a JSON object (got {type(obj).__name__})")
            unknown = sorted(set(obj) - PLAN_KEYS)
            if unknown:
                raise BatchInputError(label, f"{where}: {unknown[0]}",
                                      f"expected one of {', '.join(sorted(PLAN_KEYS))} (unknown field)")
            pid = obj.get("id")
            if not isinstance(pid, str) or not ID_PATTERN.fullmatch(pid):
                raise BatchInputError(label, f"{where}: id", f"expected 1-128 characters of A-Z a-z 0-9 _ . : - (got {pid!r})")
            if pid in seen:
                raise BatchInputError(label, f"{where}: id", f"expected a unique id (got {pid!r} again)")
            if "waypoints" not in obj:
                raise BatchInputError(label, f"{where}: waypoints", "expected a list of [x, y] or [x, y, z] (missing)")
            seen.add(pid)
            start = parse_start_time(obj["start_time"], label, f"{where}: start_time") if "start_time" in obj else None
            out.plans.append(PlanSpec(id=pid, source=f"{label}:{lineno}", base=base.key, data=obj, start_time=start))
            if len(out.plans) > MAX_PLANS:
                raise BatchInputError(label, where, f"expected at most {MAX_PLANS:,} plans in one batch")


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number JSON allows")


def _short(exc: Exception, limit: int = 120) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


def read_inputs(paths: list[Path], base: Path | None = None) -> BatchInputs:
    """Collect the batch's plans. Scenario files (`.yaml`/`.yml`) are plans whose id is the scenario's
    `name` (or the file stem); a directory contributes its scenario files (sorted, not recursive);
    `.jsonl` files are plans against `base`. Raises BatchInputError (exit 2) on structural problems."""
    out = BatchInputs()
    seen: set[str] = set()
    base_s = _base(base) if base is not None else None
    if base_s is not None:
        out.bases[base_s.key] = base_s
    files: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            files.extend(sorted(q for q in p.iterdir() if q.suffix in (".yaml", ".yml", ".jsonl") and q.is_file()))
        elif p.exists():
            files.append(p)
        else:
            raise BatchInputError(str(p), "(file)", "file not found")
        if len(files) > MAX_SCENARIO_FILES:
            raise BatchInputError(str(p), "(inputs)", f"expected at most {MAX_SCENARIO_FILES:,} files")
    if not files:
        raise BatchInputError(", ".join(map(str, paths)) or "(inputs)", "(inputs)", "expected scenario files or a .jsonl file of plans")
    for f in files:
        if f.suffix == ".jsonl":
            if base_s is None:
                raise BatchInputError(str(f), "(inputs)", "expected --base SCENARIO for a JSON-lines file of plans")
            _jsonl(f, base_s, out, seen)
            continue
        data, _text = _read_yaml(f)
        name = data.get("name") if isinstance(data.get("name"), str) else f.stem
        pid = name if ID_PATTERN.fullmatch(name) else f.stem
        if pid in seen:
            pid = f"{pid}@{len(out.plans)}"
        seen.add(pid)
        start = None
        plan = data.get("plan")
        if isinstance(plan, dict) and "start_time" in plan:
            start = parse_start_time(plan["start_time"], str(f), "plan.start_time")
        out.plans.append(PlanSpec(id=pid, source=str(f), base=None, data=data, start_time=start))
    return out


def plan_seed(batch_seed: int, plan_id: str) -> int:
    """A plan's random seed from the batch seed and its id (never from scheduling): 63-bit."""
    h = hashlib.blake2b(f"{int(batch_seed)}\x00{plan_id}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") & (2**63 - 1)
