"""Fleet screening (`sutm batch`): throughput, scaling over local workers, conflict check, memory.

Plans: a day of deliveries across the bundled city (scripts/make_day.py), screened against
scenarios/city.yaml: the issue's screening stages (nominal + LC + tube + scan + the Rice LC risk
bound, no Monte Carlo; `sutm batch --no-conflicts`), and beside them the default `sutm batch`, which
also builds every plan's space-time volumes for the fleet conflict check. The rows record the machine's load average: on the shared 2-core machine
the absolute rates are lower bounds, the ratios (2 vs 1 workers, fast vs reference path) are what
to compare. Worker rates are in steady state (after the first task returned: worker start-up, which
loads the compiled kernels, excluded). The single-process rows run the worker's own function
(`pipeline/batch/fast.screen_plans`, tasks of 100 plans) in a fresh process with the workers'
environment (one numba and one BLAS thread), beside the reference path (`worker.screen_plan`, one
plan at a time through PlanEvaluator.evaluate) on the same plans. The 10,000-plan batch (2 workers,
conflicts included) gives the workers' peak resident memory and the conflict time of a real batch;
A batch with `--mc-runs 1000` (16 plans with --quick, else 60; whole-batch rate, worker start
included) reports what verification costs per plan. `SUTM_BENCH_BATCH_PLANS` (default 2000) sizes the scaling runs, `SUTM_BENCH_BATCH_BIG` (default
10000, 0 to skip) the big one.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import ROOT, row


def _day(n: int, seed: int = 0) -> list[dict]:
    spec = importlib.util.spec_from_file_location("make_day", ROOT / "scripts" / "make_day.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.day_plans(n, seed)


def _write(plans, path: Path) -> Path:
    path.write_text("".join(json.dumps(p) + "\n" for p in plans))
    return path


def single_process(plans_path: str, base: str, n_fast: int, n_ref: int) -> dict:
    """Plans/s of the fast path (tasks of 100, both nominal steps) and of the reference path, in this
    process (run it in a fresh one with the workers' environment: see `_single`)."""
    from sutm.pipeline.batch.fast import screen_plans
    from sutm.pipeline.batch.inputs import read_inputs
    from sutm.pipeline.batch.worker import ScreenOptions, screen_plan

    inp = read_inputs([Path(plans_path)], Path(base))
    plans = inp.plans
    out = {}
    for key, step, volumes in (("exact", "exact", False), ("screening", "screening", False),
                               ("exact_volumes", "exact", True)):
        opts = ScreenOptions(nominal_step=step, volumes=volumes)
        screen_plans(plans[:20], inp.bases, opts)  # warm: kernels, base context
        todo = plans[20:20 + n_fast]
        t0, c0 = time.perf_counter(), time.process_time()
        for k in range(0, len(todo), 100):
            screen_plans(todo[k:k + 100], inp.bases, opts)
        out[key] = len(todo) / (time.perf_counter() - t0)
        out[key + "_cpu_ms_per_plan"] = (time.process_time() - c0) / len(todo) * 1e3
    opts = ScreenOptions()
    todo = plans[20:20 + n_ref]
    screen_plan(todo[0], inp.bases, opts)
    t0, c0 = time.perf_counter(), time.process_time()
    for p in todo:
        screen_plan(p, inp.bases, opts)
    out["reference"] = len(todo) / (time.perf_counter() - t0)
    out["reference_cpu_ms_per_plan"] = (time.process_time() - c0) / len(todo) * 1e3
    return out


def _single(plans: Path, base: Path, n_fast: int, n_ref: int) -> dict:
    from sutm.pipeline.batch.executors import WORKER_ENV

    env = {**os.environ, **WORKER_ENV}
    code = ("import json, sys; from bench.bench_batch import single_process; "
            "print(json.dumps(single_process(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))))")
    res = subprocess.run([sys.executable, "-c", code, str(plans), str(base), str(n_fast), str(n_ref)],
                         env=env, cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def run(quick: bool = False) -> list[dict]:
    from sutm.pipeline.batch import BatchOptions, run_batch
    from sutm.pipeline.batch.inputs import read_inputs

    base = ROOT / "scenarios" / "city.yaml"
    n = 1000 if quick else int(os.environ.get("SUTM_BENCH_BATCH_PLANS", "2000"))
    n_big = 0 if quick else int(os.environ.get("SUTM_BENCH_BATCH_BIG", "10000"))
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        plans = _write(_day(max(n, 620)), tmp / "day.jsonl")
        inp = read_inputs([plans], base)
        load = os.getloadavg()[0]
        sp = _single(plans, base, 200 if quick else 600, 50 if quick else 150)
        out.append(row("batch screening, one process (city, no MC)", sp["exact"], "plans/s", "", None,
                       reference_path_plans_per_s=sp["reference"], speedup_vs_reference=sp["exact"] / sp["reference"],
                       cpu_ms_per_plan=sp["exact_cpu_ms_per_plan"],
                       reference_cpu_ms_per_plan=sp["reference_cpu_ms_per_plan"], load_average=load))
        out.append(row("batch screening + conflict volumes, one process", sp["exact_volumes"], "plans/s", "", None,
                       cpu_ms_per_plan=sp["exact_volumes_cpu_ms_per_plan"], load_average=load))
        out.append(row("batch screening, one process, screening nominal step (lc_dt/2)", sp["screening"], "plans/s",
                       "", None, cpu_ms_per_plan=sp["screening_cpu_ms_per_plan"], load_average=load))
        reps = {}
        loads = {}
        small = _write(_day(n), tmp / "day_n.jsonl")
        for w in (1, 2):
            loads[w] = os.getloadavg()[0]
            reps[w] = run_batch([small], BatchOptions(out_dir=tmp / f"w{w}", workers=w, conflicts=False), base=base)
        r2 = reps[2]
        out.append(row("batch screening, 2 local workers, steady state", r2.steady_rate, "plans/s", ">= 200",
                       r2.steady_rate >= 200, whole_batch_plans_per_s=r2.rate, plans=r2.done,
                       single_process_plans_per_s=sp["exact"], load_average=loads[2]))
        lv = os.getloadavg()[0]
        rv = run_batch([small], BatchOptions(out_dir=tmp / "w2v", workers=2, conflicts=True), base=base)
        out.append(row("batch screening + conflict volumes (default `sutm batch`), 2 workers, steady", rv.steady_rate,
                       "plans/s", "reported", None, whole_batch_plans_per_s=rv.rate, plans=rv.done,
                       conflicts=rv.conflicts, conflict_seconds=rv.conflict_seconds, load_average=lv))
        eff = reps[2].steady_rate / (2 * reps[1].steady_rate)
        out.append(row("batch scaling efficiency, 2 vs 1 workers", 100 * eff, "%", ">= 80 %", eff >= 0.8,
                       one_worker_plans_per_s=reps[1].steady_rate, two_workers_plans_per_s=r2.steady_rate,
                       load_average_1=loads[1], load_average_2=loads[2]))
        # with a Monte Carlo per plan (--mc-runs 1000): verdicts that can be SAFE, at this rate
        n_mc = 16 if quick else 60
        mc_plans = _write(_day(n_mc, seed=3), tmp / "day_mc.jsonl")
        lm = os.getloadavg()[0]
        rm = run_batch([mc_plans], BatchOptions(out_dir=tmp / "mc", workers=2, mc_runs=1000, conflicts=False),
                       base=base)
        out.append(row("batch with --mc-runs 1000, 2 local workers", rm.rate, "plans/s", "reported", None,
                       plans=rm.done, steady_plans_per_s=rm.steady_rate, verdicts=rm.counts, seconds=rm.seconds,
                       load_average=lm))
        if n_big:
            big = _write(_day(n_big, seed=7), tmp / "day_big.jsonl")
            lb = os.getloadavg()[0]
            rb = run_batch([big], BatchOptions(out_dir=tmp / "big", workers=2), base=base)
            peak = max(rb.worker_peak_rss_mb.values()) if rb.worker_peak_rss_mb else float("nan")
            first = max(rb.worker_first_rss_mb.values()) if rb.worker_first_rss_mb else float("nan")
            out.append(row(f"batch worker peak RSS ({rb.done:,} plans, 2 workers)", peak, "MiB", "bounded", None,
                           per_worker=rb.worker_peak_rss_mb, after_first_task=rb.worker_first_rss_mb,
                           growth_mb=peak - first, whole_batch_plans_per_s=rb.rate,
                           steady_plans_per_s=rb.steady_rate, load_average=lb))
            out.append(row(f"fleet conflicts of the {rb.done:,}-plan batch (read volumes, sweep + bbox + exact)",
                           rb.conflict_seconds, "s", "<= 10 s", rb.conflict_seconds <= 10.0,
                           conflicting_pairs=rb.conflicts, load_average=os.getloadavg()[0]))
        else:
            peak = max(r2.worker_peak_rss_mb.values()) if r2.worker_peak_rss_mb else float("nan")
            out.append(row(f"batch worker peak RSS ({r2.done} plans)", peak, "MiB", "bounded", None,
                           per_worker=r2.worker_peak_rss_mb))
        # fleet conflicts over 10,000 plans: the volumes of the screened plans, replicated in time
        from sutm.pipeline.batch.conflicts import find_conflicts, volume_table

        vols = [json.loads(line) for line in (tmp / "w2v" / "volumes.jsonl").read_text().splitlines()]
        starts = {p.id: p.start_time for p in read_inputs([small], base).plans}
        items, k = [], 0
        rng = np.random.default_rng(1)
        while len(items) < 10_000:
            v = vols[k % len(vols)]
            items.append((f"{v['id']}#{k}", float(starts[v["id"]]) + float(rng.uniform(-3600, 3600)), v))
            k += 1
        lc = os.getloadavg()[0]
        t0 = time.perf_counter()
        tab = volume_table(items)
        t_tab = time.perf_counter() - t0
        found = find_conflicts(tab)
        tc = time.perf_counter() - t0
        out.append(row("fleet conflicts, 10,000 plans (volumes, sweep + bbox + exact)", tc, "s", "<= 10 s", tc <= 10.0,
                       volumes=int(len(tab.t0)), conflicting_pairs=len(found), table_s=t_tab, search_s=tc - t_tab,
                       load_average=lc))
        del inp
    return out
