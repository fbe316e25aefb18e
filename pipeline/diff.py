"""Compare two runs' MCAP files decoded, topic by topic, with numeric tolerances (`sutm diff A B`).

What is compared (never the file bytes: the MCAP header records library versions):
  * the set of topics, and per topic the number of messages and each message's log time;
  * every message's decoded JSON tree, message i of A against message i of B: objects must have
    the same keys, arrays the same length, strings, booleans and null must be equal exactly (null
    against a number is a difference), and numbers must satisfy

        |a - b| <= atol + rtol * |b|          (B is the reference)

    with the topic's (rtol, atol) from the table below; `--rtol` / `--atol` override every topic.
    Log times must agree to 1 ns + rtol * t;
  * the MCAP metadata records (as `metadata:<name>`) and attachments (as `attachment:<name>`),
    exactly, less the ignored keys.
Keys listed as ignored are skipped wherever they occur in that topic's messages: they hold wall
clock times or file paths, which differ from run to run by nature. In /sutm/summary, any string that
names a file inside the run's own output directory (the directory of its `mcap` entry) is compared
as `<run dir>/NAME`, so the location of the run does not matter but the files it wrote do.
Foxglove metadata values ({"key", "value"} pairs) that are numbers written as text are compared
as numbers. Orientations are compared as rotations: q and -q are one rotation (`orientation`, `rotation`,
`quat_wxyz`), and the orientation of a tube ellipsoid (`quat_wxyz` beside `semi_axes`, or a sphere
primitive's pose with its size) is compared through the ellipsoid matrix R diag(s^2) R^T -- within
(nearly) equal semi-axes the eigenvectors are arbitrary, and round-off may turn them.

Tolerances per topic (first matching pattern wins; `*` matches any rest of the topic name):

  topic                          rtol   atol   ignored keys           why
  /sutm/scenario                 1e-9   1e-9   source                 inputs; `source` is a path
  /sutm/nominal, /sutm/nominal_final
                                 1e-9   1e-9                          deterministic RK4 [m, m/s, rad]
  /sutm/lc                       1e-9   1e-12                         deterministic; P [units^2] is small
  /sutm/tube*, /sutm/scan*       1e-9   1e-9                          closed-form / exact active sets
  /sutm/mc/*                     1e-9   1e-9                          statistical, but deterministic per
                                                                      (seed, runs): not thread-count
                                                                      dependent, so held as tight
  /sutm/replan/*                 1e-9   1e-9   seconds                seeded planner; wall-clock times
  /sutm/summary                  1e-9   1e-9   stage_seconds,         wall-clock times, the scenario
                                               seconds, source,       path, and the terminal rows (their
                                               report_lines           text embeds the seconds; the numbers
                                                                      they show have their own fields);
                                                                      output files (mcap, figures, the
                                                                      replanned scenario) are compared by
                                                                      their path inside the run directory
  /scene/*, /tf, /vehicle/pose   1e-9   1e-9                          drawn from the data topics
  metadata:scenario              exact         source
  anything else                  1e-9   1e-9

Why 1e-9: on one machine every stage is bit-for-bit repeatable (the numba kernels, the MC's
per-run random streams and its chunk-order summation, the seeded planner), so two runs of the same
inputs and seed compare with zero difference. On another machine of the same kind, or after a
library update, the last bits may differ (libm, vectorisation); through the stable closed loop
such differences stay near 1e-13 relative, far inside 1e-9, while a real model change (1 % of the
drag coefficient) moves the covariance by ~1e-3 relative -- six orders of magnitude above. The
atol terms only absorb round-off around values that are zero in exact arithmetic. Comparing two
different seeds is a statistical question (use e.g. --rtol 0.3 on the MC topics' run files), not
a regression, and is not what this tool is for. Discrete outcomes (a Monte Carlo sample whose
ziggurat draw falls the other side of a layer edge, an RRT* branch, a collision flag) can in
principle flip across machines; then the report names the topic and path.

Report: per differing topic the first difference in file order and the largest one (by its ratio
to the tolerance), with the JSON path, e.g. (format 3: message 0 holds samples 0-999 of the series)
    /sutm/lc[0].P_upper[17][40]: 0.0012345 vs 0.0012346 (abs 1e-07, rel 8.1e-05)
Files of different format versions (2 against 3) differ in their layout, so they compare as
different: regenerate the reference.
Exit codes of `diff_command`: 0 equal within tolerance, 1 different, 2 a file is unreadable,
corrupt (a chunk, data-section or summary CRC), not a regular file, above the size cap, or not a
sutm run of a known format version (one line on stderr, no traceback). Files are read through the
run-file contract, `runfile.read_run`. Schema records are not compared (values are), nor is the
format-version metadata record.
"""

from __future__ import annotations

import fnmatch
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from . import runfile
from .diff_values import Difference, Tolerance, TopicDiff, _compare, _Sink  # noqa: F401 - Difference: the API's
from .runfile import PROFILE, RunFileError, decode_json, one_line  # noqa: F401 - PROFILE re-exported

EXIT_EQUAL, EXIT_DIFFERENT, EXIT_UNREADABLE = 0, 1, 2


_SUMMARY_VOLATILE = frozenset({"stage_seconds", "seconds", "source", "report_lines"})
TIGHT = Tolerance(1e-9, 1e-9)

#: (topic patterns, tolerance) -- first match wins; see the module docstring for the reasons.
TOLERANCES: tuple[tuple[tuple[str, ...], Tolerance], ...] = (
    (("/sutm/scenario",), Tolerance(1e-9, 1e-9, frozenset({"source"}))),
    (("/sutm/nominal", "/sutm/nominal_final"), Tolerance(1e-9, 1e-9)),
    (("/sutm/lc",), Tolerance(1e-9, 1e-12)),
    (("/sutm/tube*", "/sutm/scan*"), Tolerance(1e-9, 1e-9)),
    (("/sutm/mc/*",), Tolerance(1e-9, 1e-9)),
    (("/sutm/replan/*",), Tolerance(1e-9, 1e-9, frozenset({"seconds"}))),
    (("/sutm/summary",), Tolerance(1e-9, 1e-9, _SUMMARY_VOLATILE, run_dir_paths=True)),
    (("/scene/*", "/tf", "/vehicle/pose"), Tolerance(1e-9, 1e-9)),
    (("metadata:scenario",), Tolerance(0.0, 0.0, frozenset({"source"}))),
    (("metadata:*", "attachment:*"), Tolerance(0.0, 0.0)),
)


def tolerance_for(topic: str, rtol: float | None = None, atol: float | None = None) -> Tolerance:
    """The topic's tolerance from TOLERANCES (default TIGHT), with optional overrides."""
    for patterns, tol in TOLERANCES:
        if any(fnmatch.fnmatchcase(topic, p) for p in patterns):
            return tol.override(rtol, atol)
    return TIGHT.override(rtol, atol)


DiffError = RunFileError  # a file that cannot be compared: unreadable, corrupt, or not a sutm run


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------

@dataclass
class RunFile:
    """A run's messages per topic in file order (log time [ns], raw JSON bytes), plus metadata."""

    path: Path
    topics: dict[str, list[tuple[int, bytes]]]
    metadata: dict[str, dict]
    attachments: dict[str, bytes]


def read_run(path: str | Path) -> RunFile:
    """Read a sutm MCAP file through the run-file contract (`runfile.read_run`: regular file, size
    cap, magics, every CRC, profile, known format version); raises DiffError (one line)."""
    c = runfile.read_run(path)
    return RunFile(c.path, c.topics, c.metadata, c.attachments)


_one_line = one_line


def _decode(run: RunFile, topic: str, i: int, data: bytes):
    try:
        return decode_json(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise DiffError(f"{run.path}: message {i} on {topic} is not valid JSON ({_one_line(exc)})") from None


# ---------------------------------------------------------------------------------------------
# Comparing
# ---------------------------------------------------------------------------------------------


def _relative_to_run_dir(obj):
    """Strings under the directory of obj["mcap"] rewritten as `<run dir>/...`."""
    if type(obj) is not dict or not isinstance(obj.get("mcap"), str):
        return obj
    root = str(Path(obj["mcap"]).parent).rstrip("/") + "/"

    def walk(v):
        if isinstance(v, str):
            return "<run dir>/" + v[len(root):] if v.startswith(root) else v
        if isinstance(v, list):
            return [walk(x) for x in v]
        if isinstance(v, dict):
            return {k: walk(x) for k, x in v.items()}
        return v

    return walk(obj)


def compare_topic(topic: str, run_a: RunFile, run_b: RunFile, tol: Tolerance, max_report: int = 1) -> TopicDiff:
    ma, mb = run_a.topics.get(topic, []), run_b.topics.get(topic, [])
    td = TopicDiff(topic, len(ma), len(mb), tol)
    sink = _Sink(td, max_report)
    if len(ma) != len(mb):
        sink.add(Difference(f"{topic}", f"<{len(ma)} messages>", f"<{len(mb)} messages>", "count"))
    for i, ((ta, da), (tb, db)) in enumerate(zip(ma, mb)):
        before = td.n_differences
        prefix = f"{topic}[{i}]"
        dt = abs(ta - tb)
        bound = 1.0 + tol.rtol * abs(tb)
        if dt > bound:
            sink.add(Difference(prefix + " log_time", float(ta), float(tb), "log_time", float(dt),
                                dt / abs(tb) if tb else math.inf, dt / bound))
        if da != db:
            va, vb = _decode(run_a, topic, i, da), _decode(run_b, topic, i, db)
            if tol.run_dir_paths:
                va, vb = _relative_to_run_dir(va), _relative_to_run_dir(vb)
            _compare(va, vb, tol, prefix, [], sink)
        if td.n_differences > before:
            td.messages_differing += 1
    return td


def _compare_mapping(name: str, a: dict | None, b: dict | None, tol: Tolerance, max_report: int) -> TopicDiff:
    td = TopicDiff(name, int(a is not None), int(b is not None), tol)
    sink = _Sink(td, max_report)
    if a is None or b is None:
        sink.add(Difference(name, "<absent>" if a is None else "<present>",
                            "<absent>" if b is None else "<present>", "topic"))
    else:
        _compare(a, b, tol, name, [], sink)
    td.messages_differing = int(td.n_differences > 0)
    return td


@dataclass
class DiffResult:
    path_a: Path
    path_b: Path
    topics: dict[str, TopicDiff]  # every topic in either file, plus metadata:/attachment: entries
    only_a: list[str]
    only_b: list[str]
    overridden: bool = False

    @property
    def different(self) -> dict[str, TopicDiff]:
        return {t: d for t, d in self.topics.items() if d.n_differences}

    @property
    def equal(self) -> bool:
        return not self.only_a and not self.only_b and not self.different

    def report(self) -> str:
        n_msgs = sum(d.count_b for t, d in self.topics.items() if not t.startswith(("metadata:", "attachment:")))
        n_topics = sum(1 for t in self.topics if not t.startswith(("metadata:", "attachment:")))
        lines = [f"a: {self.path_a}", f"b: {self.path_b} (reference: |a-b| <= atol + rtol |b|)"]
        if self.equal:
            lines.append(f"EQUAL within tolerance: {n_topics} topics, {n_msgs} messages"
                         + (" (tolerance overridden)" if self.overridden else ""))
            return "\n".join(lines)
        diff = self.different
        lines.append(f"DIFFERENT: {len(diff)} of {len(self.topics)} topics/records differ"
                     + (f"; only in a: {', '.join(self.only_a)}" if self.only_a else "")
                     + (f"; only in b: {', '.join(self.only_b)}" if self.only_b else ""))
        for topic in sorted(diff):
            d = diff[topic]
            tol = d.tolerance
            lines.append(f"{topic}: {d.n_differences} difference{'s' if d.n_differences != 1 else ''} in "
                         f"{d.messages_differing} of {max(d.count_a, d.count_b)} messages "
                         f"(rtol {tol.rtol:g}, atol {tol.atol:g})")
            for k, x in enumerate(d.shown):
                lines.append(f"  {'first:  ' if k == 0 else '        '} {x.describe()}")
            if d.largest is not None:
                lines.append("  largest: " + ("(the first)" if d.largest is d.shown[0] else d.largest.describe()))
        return "\n".join(lines)


def diff_runs(a: str | Path | RunFile, b: str | Path | RunFile, rtol: float | None = None, atol: float | None = None,
              max_report: int = 1, topics: list[str] | None = None) -> DiffResult:
    """Compare run A against reference run B (paths or RunFile); raises DiffError for unreadable files.

    `topics` restricts the comparison to those topics (default: all topics, metadata and attachments).
    """
    ra = a if isinstance(a, RunFile) else read_run(a)
    rb = b if isinstance(b, RunFile) else read_run(b)
    names = sorted(set(ra.topics) | set(rb.topics)) if topics is None else list(topics)
    result = DiffResult(ra.path, rb.path, {}, sorted(set(ra.topics) - set(rb.topics)),
                        sorted(set(rb.topics) - set(ra.topics)), overridden=rtol is not None or atol is not None)
    if topics is not None:
        result.only_a = [t for t in result.only_a if t in names]
        result.only_b = [t for t in result.only_b if t in names]
    for t in names:
        result.topics[t] = compare_topic(t, ra, rb, tolerance_for(t, rtol, atol), max_report)
        if t in result.only_a or t in result.only_b:
            td = result.topics[t]
            _Sink(td, max_report).add(Difference(t, f"<{td.count_a} messages>", f"<{td.count_b} messages>",
                                                 "topic"))
    if topics is None:
        for name in sorted(set(ra.metadata) | set(rb.metadata)):
            key = f"metadata:{name}"
            result.topics[key] = _compare_mapping(key, ra.metadata.get(name), rb.metadata.get(name),
                                                  tolerance_for(key), max_report)
        for name in sorted(set(ra.attachments) | set(rb.attachments)):
            key = f"attachment:{name}"
            da, db = ra.attachments.get(name), rb.attachments.get(name)
            td = TopicDiff(key, int(da is not None), int(db is not None), tolerance_for(key))
            if da != db:
                _Sink(td, max_report).add(Difference(
                    key, "<absent>" if da is None else f"<{len(da)} bytes>",
                    "<absent>" if db is None else f"<{len(db)} bytes>", "value" if da and db else "topic"))
                td.messages_differing = 1
            result.topics[key] = td
    return result


def diff_command(a: Path, b: Path, rtol: float | None, atol: float | None, max_report: int) -> int:
    """`sutm diff A B`: print the report, return 0 (equal within tolerance), 1 (different) or 2
    (unreadable / not a sutm run; one line on stderr). B is the reference; `max_report` is how many
    differences per topic are listed in file order (the largest is always added)."""
    for name, v in (("--rtol", rtol), ("--atol", atol)):
        if v is not None and not (math.isfinite(v) and v >= 0):
            print(f"sutm: error: {name}: expected a finite number >= 0 (got {v})", file=sys.stderr)
            return EXIT_UNREADABLE
    try:
        result = diff_runs(a, b, rtol, atol, max_report)
    except DiffError as exc:
        print(f"sutm: error: {exc}", file=sys.stderr)
        return EXIT_UNREADABLE
    print(result.report())
    return EXIT_EQUAL if result.equal else EXIT_DIFFERENT
