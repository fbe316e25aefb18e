"""`sutm batch`: validate many declared plans in one run, on this machine or on a Dask cluster.

    read inputs → skip plans already in DIR/results.jsonl → chunk into tasks → executor
    (local worker processes, or Dask) → rows appended as tasks finish → fleet conflicts →
    DIR/conflicts.jsonl and a summary.

Screening (the default) is the paper's affordable path: nominal + LC + tube + scan per plan, and
a verdict that is honest about it (a clear tube without a Monte Carlo is UNVERIFIED, never SAFE);
`--mc-runs N` adds the Monte Carlo per plan. Output: `results.jsonl` (one row per plan; append-only,
row order = completion order), `volumes.jsonl` (each plan's space-time volumes), `conflicts.jsonl`
(pairs of plans whose volumes meet), `batch.json` (the run's summary) and, when the base scenario
has an origin, `intents/<id>_intent.json` (each plan's F3548 operational intent).
"""

from __future__ import annotations

import functools
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .inputs import BatchInputError, BatchInputs, PlanSpec, plan_seed, read_inputs  # noqa: F401
from .worker import ChunkTask, ScreenOptions, screen_chunk

__all__ = ["BatchOptions", "BatchInputError", "run_batch", "read_inputs", "plan_seed", "ScreenOptions"]


@dataclass(frozen=True)
class BatchOptions:
    out_dir: Path
    workers: int | None = None        # local worker processes (default: the machine's cores)
    scheduler: str | None = None      # Dask scheduler address, e.g. tcp://127.0.0.1:8786
    mc_runs: int = 0
    seed: int = 0
    chunk: int | None = None          # plans per task (default: sized for ~8 tasks per worker, 10..200)
    conflicts: bool = True
    keep_runs: bool = False


@dataclass
class BatchReport:
    total: int = 0
    skipped: int = 0
    rescreened: int = 0               # plans whose row in DIR was for other inputs (changed plan, base or options)
    done: int = 0
    counts: dict = field(default_factory=dict)
    seconds: float = 0.0
    rate: float = 0.0
    steady_rate: float = 0.0          # plans/s after the first task returned (worker start-up excluded)
    worker_peak_rss_mb: dict = field(default_factory=dict)  # pid -> peak resident memory [MiB]
    worker_first_rss_mb: dict = field(default_factory=dict)  # pid -> peak resident memory after its first task [MiB]
    executor: str = ""
    restarts: int = 0
    conflicts: int = 0
    conflict_seconds: float = 0.0
    worst: list = field(default_factory=list)
    results: str = ""
    conflicts_file: str = ""
    conflicts_missing: int = 0  # screened plans without volumes (an earlier --no-conflicts run): not checked


def _chunks(plans: list[PlanSpec], inputs: BatchInputs, size: int, opts: ScreenOptions) -> list[ChunkTask]:
    tasks = []
    for k in range(0, len(plans), size):
        part = tuple(plans[k:k + size])
        keys = {p.base for p in part if p.base is not None}
        tasks.append(ChunkTask(index=len(tasks), plans=part, bases=tuple(inputs.bases[b] for b in sorted(keys)),
                               options=opts))
    return tasks


def _split(task: ChunkTask) -> list[ChunkTask]:
    return [ChunkTask(index=task.index, plans=(p,), bases=task.bases, options=task.options) for p in task.plans]


def _lost(task: ChunkTask):
    from .worker import _error_row

    p = task.plans[0]
    return task.index, [_error_row(p, "worker", "the worker process died while screening this plan "
                                               "(run alone); not retried again", 0.0)], [None], {}


def run_batch(paths: list[Path], options: BatchOptions, base: Path | None = None,
              progress: Callable[[int, int, float], None] | None = None) -> BatchReport:
    """Screen every plan; see the module docstring. `progress(done, total, elapsed_s)` after each task."""
    from .results import AppendLog, volumes_row

    inputs = read_inputs(paths, base)
    out = Path(options.out_dir)
    if out.exists() and not out.is_dir():
        raise BatchInputError(str(out), "--out", "expected a directory (got a file)")
    if options.scheduler:  # before anything is written: a bad address leaves no output behind
        from .executors import check_scheduler_address

        problem = check_scheduler_address(options.scheduler)
        if problem:
            raise BatchInputError("sutm batch", "--scheduler", problem)
    out.mkdir(parents=True, exist_ok=True)
    lock = _lock_directory(out)  # held until the process ends or the batch returns
    results = AppendLog(out / "results.jsonl")
    volumes = AppendLog(out / "volumes.jsonl")
    rep = BatchReport(total=len(inputs.plans), results=str(out / "results.jsonl"))
    sopts = ScreenOptions(mc_runs=int(options.mc_runs), seed=int(options.seed), volumes=bool(options.conflicts))
    fps = {p.id: plan_fingerprint(p, sopts) for p in inputs.plans}
    # resume: a row is reused only if it was made from these very inputs (a changed plan, base,
    # start time, --mc-runs or --seed screens the plan again: a stale SAFE must never be reported)
    todo = [p for p in inputs.plans if results.rows.get(p.id, {}).get(INPUT_KEY) != fps[p.id]]
    rep.skipped = rep.total - len(todo)
    rep.rescreened = sum(1 for p in todo if p.id in results.rows)
    workers = options.workers or os.cpu_count() or 1
    size = options.chunk or max(10, min(200, -(-len(todo) // (8 * workers)) if todo else 10))
    tasks = _chunks(todo, inputs, size, sopts)
    if options.scheduler:
        from .executors import DaskExecutor

        ex = DaskExecutor(options.scheduler)
    else:
        from .executors import LocalExecutor

        ex = LocalExecutor(workers)
    rep.executor = ex.describe()
    t0 = time.perf_counter()
    t_first, n_first = None, 0
    try:
        for _index, rows, extras, stats in ex.run_tasks(screen_chunk, tasks, _split, _lost):
            for r in rows:
                r[INPUT_KEY] = fps.get(r["id"])
            volumes.append([{**volumes_row(r["id"], e[0]), INPUT_KEY: r[INPUT_KEY]}
                            for r, e in zip(rows, extras) if e is not None and e[0] is not None])
            _write_intents(out, rows, extras)
            results.append(rows)
            rep.done += len(rows)
            if t_first is None:
                t_first, n_first = time.perf_counter(), rep.done
            if stats:
                pid = str(stats["pid"])
                rep.worker_peak_rss_mb[pid] = max(rep.worker_peak_rss_mb.get(pid, 0.0), stats["peak_rss_mb"])
                rep.worker_first_rss_mb.setdefault(pid, stats["peak_rss_mb"])
            if progress is not None:
                progress(rep.done, len(todo), time.perf_counter() - t0)
        for log in (results, volumes):  # one row per plan in the files again (new rows replace stale ones)
            if log.duplicates:
                log.compact()
    finally:
        ex.close()
        results.close()
        volumes.close()
    rep.seconds = time.perf_counter() - t0
    rep.rate = rep.done / rep.seconds if rep.seconds > 0 else 0.0
    if t_first is not None and rep.done > n_first:
        rep.steady_rate = (rep.done - n_first) / max(time.perf_counter() - t_first, 1e-9)
    rep.restarts = ex.restarts
    rows = [results.rows[p.id] for p in inputs.plans
            if p.id in results.rows and results.rows[p.id].get(INPUT_KEY) == fps[p.id]]
    for r in rows:
        rep.counts[r["verdict"]] = rep.counts.get(r["verdict"], 0) + 1
    ranked = sorted((r for r in rows if r.get("min_clearance_m") is not None), key=lambda r: r["min_clearance_m"])
    rep.worst = [{"id": r["id"], "verdict": r["verdict"], "min_clearance_m": r["min_clearance_m"],
                  "critical_obstacle": r["critical_obstacle"]} for r in ranked[:5]]
    if options.conflicts:
        tc = time.perf_counter()
        rep.conflicts, rep.conflicts_missing = write_conflicts(out, inputs, results.rows, volumes.rows)
        rep.conflict_seconds = time.perf_counter() - tc
        rep.conflicts_file = str(out / "conflicts.jsonl")
    _write_json_atomic(out / "batch.json", rep.__dict__)
    lock.close()
    return rep


def _lock_directory(out: Path):
    """An exclusive advisory lock on DIR/.sutm-batch.lock (fcntl.flock, released when the file
    closes or the process ends): a second batch writing into the same directory at the same time
    would interleave its rows with this one's and drop them when either compacts the files."""
    import fcntl

    from .inputs import BatchInputError

    fh = open(out / ".sutm-batch.lock", "a")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise BatchInputError(str(out), "--out", "expected a directory no other sutm batch is writing to "
                              "(another batch holds its lock; wait for it or use another --out)") from None
    return fh


INPUT_KEY = "input_sha256"  # the row's fingerprint of what it was screened from (`plan_fingerprint`)


def plan_fingerprint(p, sopts) -> str:
    """SHA-256 of everything a plan's row depends on: its data, its base (a content hash), its
    start time, the batch's --mc-runs and --seed (the plan's seed derives from them) and the
    code that screens it (`code_digest`: rows made by another sutm are screened again)."""
    import hashlib

    blob = json.dumps({"id": p.id, "data": p.data, "base": p.base, "start_time": p.start_time,
                       "mc_runs": int(sopts.mc_runs), "seed": int(sopts.seed), "code": code_digest()},
                      sort_keys=True, default=repr, allow_nan=True)
    return hashlib.sha256(blob.encode()).hexdigest()


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """SHA-256 of sutm's stages and pipeline sources (every .py file, path and bytes): what a
    screened row was computed by. Any change of the code, an upgrade or a local edit, changes it
    (conservative: a comment does too). About 170 files, read once per process."""
    import hashlib

    import sutm.pipeline
    import sutm.stages

    h = hashlib.sha256()
    for pkg in (sutm.stages, sutm.pipeline):
        root = Path(pkg.__file__).resolve().parent
        for f in sorted(root.rglob("*.py")):
            h.update(f.relative_to(root.parent).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def write_conflicts(out: Path, inputs: BatchInputs, rows: dict, vol_rows: dict) -> tuple[int, int]:
    """Fleet conflicts among the plans that have volumes; DIR/conflicts.jsonl written atomically.
    Returns (conflicting pairs, screened plans without volumes: rows an earlier --no-conflicts run
    into the same DIR wrote, left out of the check). A volumes row counts only if it was made from
    the same inputs as the plan's row (their fingerprints match)."""
    from .conflicts import find_conflicts, volume_table

    items = []
    missing = 0
    for p in inputs.plans:
        v = vol_rows.get(p.id)
        if v is not None and p.id in rows and v.get(INPUT_KEY) != rows[p.id].get(INPUT_KEY):
            v = None  # volumes of an earlier version of the plan
        screened = p.id in rows and rows[p.id].get("verdict") != "ERROR"
        if v is not None and screened:
            items.append((p.id, float(p.start_time or 0.0), v))
        elif screened:
            missing += 1
    tab = volume_table(items)
    found = find_conflicts(tab)
    first_of_plan = {}
    for k, pl in enumerate(tab.plan):
        first_of_plan.setdefault(int(pl), k)
    lines = []
    for c in found:
        ia, ib = c.first_volumes
        lines.append(json.dumps({"a": c.a, "b": c.b, "t_start_s": c.t_start, "t_end_s": c.t_end,
                                 "volume_pairs": c.volume_pairs,
                                 "first_volumes": [ia - first_of_plan[int(tab.plan[ia])],
                                                   ib - first_of_plan[int(tab.plan[ib])]],
                                 "z_overlap_m": list(c.z_overlap_m), "overlap_area_m2": c.overlap_area_m2}))
    _write_text_atomic(out / "conflicts.jsonl", "".join(line + "\n" for line in lines))
    return len(found), missing


def _write_intents(out: Path, rows: list[dict], extras: list) -> None:
    """DIR/intents/<id>_intent.json of every plan that has one (written before its result row, so a
    plan whose row is there has its intent too)."""
    for r, e in zip(rows, extras):
        path = out / "intents" / f"{r['id'].replace(':', '_')}_intent.json"
        if e is not None and e[1] is not None:
            path.parent.mkdir(exist_ok=True)
            _write_text_atomic(path, json.dumps(e[1], indent=1) + "\n")
        elif path.exists():  # an earlier version of the plan had one; this one has none (an ERROR row)
            path.unlink()


def _write_text_atomic(path: Path, text: str) -> None:
    import tempfile

    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_json_atomic(path: Path, obj) -> None:
    _write_text_atomic(path, json.dumps(obj, indent=2, default=str) + "\n")
