"""The run-file contract: what a sutm MCAP file is, and the one checked way to read it.

Shared by the writer (`pipeline/record.py`, `pipeline/mcap_io.py`), `sutm diff` and the viewer;
it imports neither `sutm.stages` nor the pipeline, so the viewer may use it.

* Topic names (`TOPIC_*`) and the JSON schemas of the `/sutm/*` data topics (`SCHEMAS`, with
  units in the descriptions, so Foxglove's Plot panel offers field paths).
* `PROFILE` ("sutm", the MCAP header profile) and `FORMAT_VERSION`, recorded in the metadata
  record `FORMAT_RECORD` ({"format_version": ...}). Files written before the record existed
  (header library exactly "sutm", no record) are format "1"; readers accept `KNOWN_FORMATS`.
  Format 3 writes the time series (/sutm/nominal*, /sutm/lc, /sutm/mc/stats, /sutm/tube*) as
  blocks of arrays (`*Series` schemas) and covariances as upper triangles (P_upper, cov_upper);
  formats 1 and 2 have one message per sample (`*Sample` schemas, full P and cov). The readers
  (`sutm diff`, `viewer/mcap_reader.py`) take both.
* `read_run(path)`: refuses non-regular files and files above `MAX_RUN_BYTES` before opening
  (O_NONBLOCK, so a FIFO cannot hang), checks both magics, the profile and format version, every
  chunk CRC (offset named), the data-section CRC and the summary CRC, and bounds every record.
* `one_line(text)`: printable, single-line, bounded text for error messages and names.
"""

from __future__ import annotations

import io
import json
import os
import stat
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import msgspec

from .files import InputFileError, open_regular

PROFILE = "sutm"
LIBRARY = "sutm"
FORMAT_VERSION = "3"
KNOWN_FORMATS = ("1", "2", "3")  # 3: time series as blocks of arrays, covariances as upper triangles
FORMAT_RECORD = "sutm.format"
MCAP_MAGIC = b"\x89MCAP0\r\n"
MAX_RUN_BYTES = 1 << 30  # 1 GiB: the largest benchmarked run (1,000 buildings, 30 min) is ~20 MB

TOPIC_SCENARIO = "/sutm/scenario"
TOPIC_NOMINAL = "/sutm/nominal"
TOPIC_LC = "/sutm/lc"
TOPIC_MC_STATS = "/sutm/mc/stats"
TOPIC_MC_SAMPLES = "/sutm/mc/samples"
TOPIC_MC_SUMMARY = "/sutm/mc/summary"
TOPIC_TUBE = "/sutm/tube"
TOPIC_SCAN = "/sutm/scan"
TOPIC_REPLAN_ITERATION = "/sutm/replan/iteration"
TOPIC_REPLAN_RESULT = "/sutm/replan/result"
TOPIC_NOMINAL_FINAL = "/sutm/nominal_final"
TOPIC_TUBE_FINAL = "/sutm/tube_final"
TOPIC_SCAN_FINAL = "/sutm/scan_final"
TOPIC_SUMMARY = "/sutm/summary"
TOPIC_ERROR = "/sutm/error"
TOPIC_VERIFICATION = "/sutm/verification"
TOPIC_MC_PROPAGATION = "/sutm/mc/propagation_comparison"
DATA_TOPICS = (
    TOPIC_SCENARIO, TOPIC_NOMINAL, TOPIC_LC, TOPIC_MC_STATS, TOPIC_MC_SAMPLES, TOPIC_MC_SUMMARY,
    TOPIC_TUBE, TOPIC_SCAN, TOPIC_SUMMARY, TOPIC_REPLAN_ITERATION, TOPIC_REPLAN_RESULT,
    TOPIC_TUBE_FINAL, TOPIC_NOMINAL_FINAL, TOPIC_SCAN_FINAL, TOPIC_ERROR, TOPIC_VERIFICATION,
    TOPIC_MC_PROPAGATION,
)
SCENE_TOPICS = ("/scene/obstacles", "/scene/paths", "/scene/tube", "/scene/mc_samples", "/scene/replan",
                "/scene/tube_final", "/scene/paths_final", "/scene/ellipsoid", "/tf", "/vehicle/pose")
SCENE_REPLAN_ITERATION = "/scene/replan/m{m:02d}"  # one topic per outer iteration (format 3)


class RunFileError(Exception):
    """A file that is not a readable sutm run; the message is one line naming the file."""


def one_line(text, limit: int = 200) -> str:
    """Printable, single-line, bounded text: control, line-separator and bidi characters escaped."""
    s = "".join(c if c.isprintable() and c not in "\u2028\u2029" else repr(c)[1:-1]
                for c in " ".join(str(text).split()))
    return s if len(s) <= limit else s[: limit - 3] + "..."


# --- schemas ---------------------------------------------------------------------------------

def _n(desc: str) -> dict:
    return {"type": "number", "description": desc}


def _a(desc: str, items: dict | None = None) -> dict:
    return {"type": "array", "description": desc, "items": items or {"type": "number"}}


def _o(title: str, desc: str, **props) -> dict:
    return {"title": title, "type": "object", "description": desc, "properties": props}


_NULLNUM = {"type": ["number", "null"]}
_T = _n("simulation time t [s]")
_TUBE_PROPS = dict(
    t=_T, center=_a("ellipsoid centre, nominal position (3) [m]"),
    semi_axes=_a("beta-ellipsoid semi-axes (3) [m]"), quat_wxyz=_a("orientation quaternion w, x, y, z (4)"),
    cov=_a("position covariance (3x3 row-major) [m^2]"),
    violating={"type": "boolean", "description": "the ellipsoid enters an obstacle"})
_SCAN_OBSTACLE = _o("sutm.ScanObstacle", "per obstacle", name={"type": "string"},
                    min_ratio=_n("min over time of c*^2/c^2 (< 1: the tube enters it) [1]"),
                    clearance=_n("signed clearance d: faces may move out by d [m]"),
                    clearance_t=_n("time of the smallest clearance [s]"),
                    first_violation_t={**_NULLNUM, "description": "first time inside [s], null if never"},
                    last_violation_t={**_NULLNUM, "description": "last time inside [s], null if never"})
_OBSTACLE = _o("sutm.Obstacle", "a convex prism", name={"type": "string"},
               footprint=_a("footprint vertices [[x, y], ...] [m]", _a("[x, y] [m]")),
               z_min=_n("base height [m]"), z_max=_n("top height [m]"), is_box={"type": "boolean"})
_SUMMARY_ANY = {"type": "object", "description": "free-form run summary (also summary.json)"}

SCHEMAS: dict[str, dict] = {
    "sutm.Scenario": _o(
        "sutm.Scenario", "the run's inputs", name={"type": "string"}, source={"type": "string"},
        seed={"type": "integer", "description": "random seed (Monte Carlo, planner)"},
        vehicle={"type": "string"}, yaml={"type": "string", "description": "scenario YAML text"},
        state_names=_a("model state names", {"type": "string"}),
        state_units=_a("model state units", {"type": "string"}),
        position_index=_a("indices of x, y, z in the state", {"type": "integer"}),
        obstacles=_a("obstacles", _OBSTACLE), beta=_n("probability level of the ellipsoids [1]")),
    "sutm.NominalSample": _o(
        "sutm.NominalSample", "noise-free state at one output time", t=_T,
        state=_a("state (n), units of state_units"),
        desired=_a("r_des [m], r_des' [m/s], r_des'' [m/s^2] (9)")),
    "sutm.CovarianceSample": _o(
        "sutm.CovarianceSample", "LC covariance at one output time", t=_T,
        P=_a("state covariance (n*n row-major) [state units^2]"),
        position_sigma=_a("position standard deviation x, y, z (3) [m]")),
    "sutm.MonteCarloSample": _o(
        "sutm.MonteCarloSample", "Monte Carlo moments at one output time", t=_T,
        mean=_a("sample mean (n) [state units]"), cov=_a("sample covariance (n*n) [state units^2]"),
        position_sigma=_a("position standard deviation x, y, z (3) [m]"),
        var_se=_a("standard error of each sample variance (n) [state units^2]")),
    "sutm.MonteCarloSamples": _o(
        "sutm.MonteCarloSamples", "kept sample runs (thinned to at most 3,000 times on long flights)", t=_a("times (K') [s]"),
        positions=_a("positions (S, K', 3) [m]", _a("(K', 3)", _a("[x, y, z] [m]")))),
    "sutm.MonteCarloSummary": _o(
        "sutm.MonteCarloSummary", "Monte Carlo check of LC", runs={"type": "integer"}, seed={"type": "integer"},
        dt=_n("Euler-Maruyama step [s]"), collision_check={"type": "string"},
        any_collision_count={"type": "integer", "description": "runs that entered any building at some time "
                             "of the whole flight (each run once)"},
        diverged_runs={"type": "integer", "description": "runs stopped by the divergence rule"},
        divergence_rule={"type": "string"},
        channels=_a("per channel deviation of the MC variance from LC", _o(
            "sutm.ChannelDeviation", "", channel={"type": "string"},
            max_abs_rel_dev=_n("max |MC var - LC var| / LC var [1]"), t_max=_n("time of the max [s]"),
            ci_half_at_max=_n("95 % half-width of the relative deviation at t_max [1]"),
            inside_ci_at_max={"type": "boolean"}, fraction_of_times_inside_ci=_n("[1]"))),
        collisions=_a("per obstacle runs entering it", _o(
            "sutm.Collision", "", obstacle={"type": "string"}, count={"type": "integer"},
            fraction=_n("fraction of runs [1]"), wilson95=_a("Wilson 95 % interval [1]")))),
    "sutm.PropagationComparison": _o(
        "sutm.PropagationComparison", "LC (linear) and sigma-point variances against one Monte Carlo, side by "
        "side (one message per plan with a Monte Carlo; log time: the plan's end)",
        plan={"type": "string", "description": "declared or replanned"},
        selected={"type": "string", "description": "the scenario's propagation.method (linear or sigma_point)"},
        settle_time_s=_n("only t >= this enters the maxima [s]"), runs={"type": "integer"},
        channels=_a("per compared channel (positions, then velocity-like)", _o(
            "sutm.PropagationChannel", "", channel={"type": "string"},
            kind={"type": "string", "description": "position or velocity"},
            unit={"type": "string", "description": "the channel's unit (variances in its square)"},
            **{f"{m}_{k}": {**_NULLNUM, "description": f"{label}: {d}"}
               for m, label in (("linear", "LC"), ("sigma_point", "sigma point"))
               for k, d in (("max_abs_rel_dev", "max over t of |MC var - var| / var [1]"),
                            ("t_s", "time of the max [s]"),
                            ("ci95_half", "MC's 95 % half-width of the relative deviation there [1]"),
                            ("excess_over_ci", "max over t of |rel. dev.| - 95 % half-width [1]"))}))),
    "sutm.TubeSample": _o("sutm.TubeSample", "beta-ellipsoid at one checked time", **_TUBE_PROPS),
    "sutm.NominalSeries": _o(
        "sutm.NominalSeries", "noise-free state at k output times (a block of the series)",
        t=_a("simulation times (k) [s]"), state=_a("states (k, n), units of state_units", _a("state (n)")),
        desired=_a("(k, 9): r_des [m], r_des' [m/s], r_des'' [m/s^2]", _a("(9)"))),
    "sutm.CovarianceSeries": _o(
        "sutm.CovarianceSeries", "LC covariance at k output times (a block of the series)",
        t=_a("simulation times (k) [s]"),
        P_upper=_a("state covariance, upper triangle row by row (k, n(n+1)/2) [state units^2]",
                   _a("P[0,0], P[0,1], .., P[0,n-1], P[1,1], .., P[n-1,n-1]")),
        position_sigma=_a("position standard deviation x, y, z (k, 3) [m]", _a("(3) [m]"))),
    "sutm.MonteCarloSeries": _o(
        "sutm.MonteCarloSeries", "Monte Carlo moments at k output times (a block of the series)",
        t=_a("simulation times (k) [s]"), mean=_a("sample mean (k, n) [state units]", _a("(n)")),
        cov_upper=_a("sample covariance, upper triangle row by row (k, n(n+1)/2) [state units^2]", _a("")),
        position_sigma=_a("position standard deviation x, y, z (k, 3) [m]", _a("(3) [m]")),
        var_se=_a("standard error of each sample variance (k, n) [state units^2]", _a("(n)"))),
    "sutm.TubeSeries": _o(
        "sutm.TubeSeries", "beta-ellipsoids at k checked times (a block of the series)",
        t=_a("simulation times (k) [s]"), center=_a("ellipsoid centres, nominal positions (k, 3) [m]", _a("(3)")),
        semi_axes=_a("beta-ellipsoid semi-axes (k, 3) [m]", _a("(3)")),
        quat_wxyz=_a("orientation quaternions w, x, y, z (k, 4)", _a("(4)")),
        cov=_a("position covariances (k, 9: 3x3 row-major) [m^2]", _a("(9)")),
        violating=_a("the ellipsoid enters an obstacle (k)", {"type": "boolean"})),
    "sutm.ScanResult": _o("sutm.ScanResult", "collision scan of a tube", c2=_n("chi^2 quantile c^2 [1]"),
                          safe={"type": "boolean"}, obstacles=_a("per obstacle", _SCAN_OBSTACLE)),
    "sutm.ReplanIteration": _o(
        "sutm.ReplanIteration", "one outer iteration of the replanner (log time 0 from format 3, m s before; order: m)",
        m={"type": "integer"}, altitude=_n("flight altitude [m]"),
        obstacle_names=_a("obstacles in the planner", {"type": "string"}),
        buffers=_a("obstacle buffers [m]"),
        buffered_footprints=_a("buffered footprints [m]", _a("(K, 2) [m]", _a("[x, y] [m]"))),
        path=_a("best path (P, 2) [m]", _a("[x, y] [m]")), cost={**_NULLNUM, "description": "path length [m]"},
        tree_edges=_a("RRT* tree edges (E, 2, 2) [m]", _a("edge", _a("[x, y] [m]"))),
        clearance=_a("clearance of each planner obstacle [m]"), inner_iterations={"type": "integer"},
        inner_reason={"type": "string"}, seconds=_n("wall time [s]"), safe={"type": "boolean"},
        tube={"type": "object", "description": "tube of the path",
              "properties": {k: _a(v.get("description", "")) for k, v in _TUBE_PROPS.items()}}),
    "sutm.ReplanResult": _o(
        "sutm.ReplanResult", "outcome of replanning", reason={"type": "string"}, safe={"type": "boolean"},
        length={**_NULLNUM, "description": "path length [m]"}, iterations={"type": "integer"},
        seconds=_n("wall time [s]"), planner_obstacles=_a("", {"type": "string"}),
        waypoints=_a("final waypoints (P, 3) [m]", _a("[x, y, z] [m]")), verdict={"type": "string"}),
    "sutm.Summary": {**_SUMMARY_ANY, "title": "sutm.Summary", "properties": {
        "scenario": {"type": "string"}, "verdict": {"type": "string", "description": "SAFE, UNSAFE, UNVERIFIED or ERROR"},
        "seed": {"type": "integer"}, "duration_s": _n("flight duration [s]"),
        "stage_seconds": {"type": "object", "description": "wall time per stage [s]"}}},
    "sutm.Verification": _o(
        "sutm.Verification", "one verification round (log time = round) or, with final, the run's verdict",
        round={"type": "integer", "description": "0: the first verification; r > 0: MC-in-the-loop round r"},
        final={"type": "boolean", "description": "the run's verdict (last message)"},
        covariance_scale=_n("factor on the position covariance the round's planner protected against [1]"),
        verdict={"type": ["string", "null"], "description": "SAFE, UNSAFE, UNVERIFIED or ERROR"},
        verdict_reasons=_a("reason codes with a sentence each", _o(
            "sutm.VerdictReason", "", code={"type": "string"}, message={"type": "string"})),
        verification=_o(
            "sutm.VerificationEvidence", "the Monte Carlo of the plan the verdict is about",
            plan={"type": "string", "description": "declared or replanned"},
            runs={"type": "integer"}, budget=_n("risk budget: max probability per flight of entering any building [1]"),
            collision_probability={**_NULLNUM, "description": "fraction of runs that entered any building "
                                   "(diverged runs counted as collisions) [1]"},
            upper95={**_NULLNUM, "description": "one-sided 95 % Clopper-Pearson upper bound [1]"},
            lower95={**_NULLNUM, "description": "one-sided 95 % Clopper-Pearson lower bound [1]"},
            diverged_runs={"type": "integer"},
            per_obstacle={"type": "object", "description": "per entered building: count, fraction, upper95, lower95"},
            variance_ratio={"type": "object", "description": "per position channel: MC/LC variance ratio and "
                            "its 95 % upper limit [1]"},
            lc_risk={"type": ["object", "null"], "description": "LC Rice entry bound per building and any "
                     "building (a bound for a Gaussian with LC's moments) beside the MC fraction"}),
        replan={"type": "object", "description": "the round's repaired plan: reason, tube_clear, length_m, waypoints"},
        verification_rounds={"type": "object", "description": "rounds run, stop reason, history"}),
    "sutm.Error": _o("sutm.Error", "a numerical fault in a stage", stage={"type": "string"},
                     message={"type": "string"}),
}


# --- reading ---------------------------------------------------------------------------------

@dataclass
class RunContents:
    """A checked run file: messages per topic in file order (log time [ns], JSON bytes)."""

    path: Path
    format_version: str
    topics: dict[str, list[tuple[int, bytes]]]
    schema_names: dict[str, str]
    metadata: dict[str, dict]  # without FORMAT_RECORD
    attachments: dict[str, bytes] = field(default_factory=dict)


def check_regular_file(path: Path, what: str = "file", cap: int = MAX_RUN_BYTES) -> int:
    """os.stat before any open: a regular file of at most `cap` bytes, else RunFileError. Size [B]."""
    label = one_line(path, 500)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise RunFileError(f"{label}: no such file ({what})") from None
    except OSError as exc:
        raise RunFileError(f"{label}: cannot read: {one_line(exc.strerror or exc)}") from None
    if stat.S_ISDIR(st.st_mode):
        raise RunFileError(f"{label}: is a directory, not a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise RunFileError(f"{label}: not a regular file (a FIFO, device or socket), not a {what}")
    if st.st_size > cap:
        raise RunFileError(f"{label}: {st.st_size:,} bytes, more than the {cap:,}-byte limit of a {what}")
    return st.st_size


def read_bytes_checked(path: Path, what: str = "file", cap: int = MAX_RUN_BYTES,
                       magic: bytes | None = None) -> bytes:
    """The whole file, opened O_NONBLOCK after `check_regular_file` and re-checked on the descriptor."""
    label = one_line(path, 500)
    check_regular_file(path, what, cap)
    try:
        fh = open_regular(path, cap)  # O_NONBLOCK, re-checked on the descriptor
    except InputFileError as exc:
        raise RunFileError(f"{label}: {exc} ({what})") from None
    with fh as f:
        size = os.fstat(f.fileno()).st_size
        try:
            if magic is not None:  # cheap checks first: a large foreign file is refused at once
                if f.read(len(magic)) != magic:
                    raise RunFileError(f"{label}: not an MCAP file (no MCAP magic at the start)")
                if size < 2 * len(magic) + 29 or (f.seek(-len(magic), os.SEEK_END), f.read())[1] != magic:
                    raise RunFileError(f"{label}: truncated MCAP file (no end magic: the file was cut or "
                                       f"the run was interrupted)")
                f.seek(0)
            data = f.read(cap + 1)
        except OSError as exc:
            raise RunFileError(f"{label}: cannot read: {one_line(exc.strerror or exc)}") from None
    if len(data) > cap:
        raise RunFileError(f"{label}: more than the {cap:,}-byte limit of a {what}")
    return data


def _summary_crc_ok(data: bytes) -> tuple[bool, int]:
    """Footer: opcode 1, length 8, summary_start 8, summary_offset_start 8, summary_crc 4 (before magic)."""
    foot = len(data) - len(MCAP_MAGIC) - 29
    if foot < len(MCAP_MAGIC) or data[foot] != 0x02:
        return False, -1
    summary_start = int.from_bytes(data[foot + 9:foot + 17], "little")
    crc = int.from_bytes(data[foot + 25:foot + 29], "little")
    if summary_start == 0 or crc == 0:
        return True, summary_start
    if not len(MCAP_MAGIC) <= summary_start <= foot:
        return False, summary_start
    return zlib.crc32(data[summary_start:foot + 25]) == crc, summary_start


def read_run(path: str | os.PathLike) -> RunContents:
    """Read and verify a sutm run file; raises RunFileError (one line) for anything else."""
    from mcap.records import Attachment, Channel, Chunk, DataEnd, Header, Message, Metadata, Schema
    from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

    path = Path(path)
    label = one_line(path, 500)
    data = read_bytes_checked(path, "run file", magic=MCAP_MAGIC)
    if data[:len(MCAP_MAGIC)] != MCAP_MAGIC:
        raise RunFileError(f"{label}: not an MCAP file (no MCAP magic at the start)")
    if len(data) < 2 * len(MCAP_MAGIC) + 29 or data[-len(MCAP_MAGIC):] != MCAP_MAGIC:
        raise RunFileError(f"{label}: truncated MCAP file (no end magic: the file was cut or the run "
                           f"was interrupted)")
    ok, at = _summary_crc_ok(data)
    if not ok:
        raise RunFileError(f"{label}: corrupt MCAP (summary CRC mismatch or bad footer, summary at offset {at})")
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str, int]] = {}
    topics: dict[str, list[tuple[int, bytes]]] = {}
    metadata: dict[str, dict] = {}
    attachments: dict[str, bytes] = {}
    header = None
    sr = StreamReader(io.BytesIO(data), validate_crcs=True, emit_chunks=True, record_size_limit=len(data))

    def take(rec) -> None:
        if isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            channels[rec.id] = (rec.topic, rec.message_encoding, rec.schema_id)
        elif isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None:
                raise RunFileError(f"{label}: corrupt MCAP (message on unknown channel {rec.channel_id})")
            topics.setdefault(ch[0], []).append((rec.log_time, bytes(rec.data)))

    offset = len(MCAP_MAGIC)
    try:
        for rec in sr.records:
            end = sr._stream.count  # noqa: SLF001 - byte position after the record
            if isinstance(rec, Header):
                header = rec
            elif isinstance(rec, Chunk):
                if rec.uncompressed_size > MAX_RUN_BYTES:
                    raise RunFileError(f"{label}: corrupt MCAP (chunk at offset {offset} claims "
                                       f"{rec.uncompressed_size:,} bytes)")
                try:
                    for r in breakup_chunk(rec, validate_crc=True):
                        take(r)
                except CRCValidationError:
                    raise RunFileError(f"{label}: corrupt MCAP (CRC mismatch in chunk at offset {offset})") from None
                except RunFileError:
                    raise
                except Exception as exc:  # noqa: BLE001 - zstd, struct, unicode errors on bad bytes
                    raise RunFileError(f"{label}: corrupt MCAP (chunk at offset {offset} does not decode: "
                                       f"{type(exc).__name__})") from None
            elif isinstance(rec, Metadata):
                metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Attachment):
                attachments[rec.name] = bytes(rec.data)
            elif isinstance(rec, DataEnd):
                pass
            else:
                take(rec)
            offset = end
    except RunFileError:
        raise
    except CRCValidationError:
        raise RunFileError(f"{label}: corrupt MCAP (data section CRC mismatch, record at offset {offset})") from None
    except Exception as exc:  # noqa: BLE001 - the mcap reader raises many kinds on bad bytes
        raise RunFileError(f"{label}: corrupt or truncated MCAP at offset {offset} "
                           f"({type(exc).__name__}: {one_line(exc)})") from None
    if header is None or header.profile != PROFILE:
        prof = None if header is None else header.profile
        raise RunFileError(f"{label}: not a sutm run (MCAP profile {one_line(repr(prof))}, expected {PROFILE!r})")
    rec = metadata.pop(FORMAT_RECORD, None)
    if rec is None:
        version = "1" if header.library == LIBRARY else None
    else:
        version = rec.get("format_version")
    if version not in KNOWN_FORMATS:
        raise RunFileError(f"{label}: not a sutm run of a known format version (got "
                           f"{one_line(repr(version), 40)}, library {one_line(repr(header.library), 60)}; "
                           f"known: {', '.join(KNOWN_FORMATS)})")
    schema_names = {}
    for topic, enc, sid in channels.values():
        if enc != "json":
            raise RunFileError(f"{label}: topic {one_line(topic)} has message encoding {one_line(repr(enc))}, "
                               f"not json: not a sutm run")
        schema_names[topic] = schemas.get(sid, "")
    return RunContents(path, version, topics, schema_names, metadata, attachments)


_DECODER = msgspec.json.Decoder()


def decode_json(data: bytes):
    """One message's JSON payload: msgspec's decoder (1.4x the standard library's on a
    100,000-building run's 190 MB), the standard library's for what strict JSON does not allow
    (NaN, Infinity: written by older recorders); the same Python values either way. Raises
    ValueError (or UnicodeDecodeError) on a payload that is not JSON, or nested deeper than
    either decoder recurses (a hostile file: RecursionError would otherwise escape)."""
    try:
        try:
            return _DECODER.decode(data)
        except msgspec.DecodeError:
            return json.loads(data)
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None
