"""Fleet screening (`sutm batch`): throughput, scaling over local workers, conflict check, memory.

Plans: a day of deliveries across the bundled city (scripts/make_day.py), screened against
scenarios/city.yaml (nominal + LC + tube + scan + the Rice LC risk bound + conflict volumes per
plan, no Monte Carlo). The rows record the machine's load average: on the shared 2-core machine
the absolute rates are lower bounds, the ratios (2 vs 1 workers) are what to compare. Rates are given both
for the whole batch and in steady state (after the first task returned: worker start-up, which
loads the compiled kernels, excluded). The single-process row runs the same per-plan function in
this process; the efficiency row compares 2 workers with 1 in the same run.
"""

from __future__ import annotations

import importlib.util
import tempfile
import time
from pathlib import Path

import os

import numpy as np

from bench.common import ROOT, row


def _day(n: int, seed: int = 0) -> list[dict]:
    spec = importlib.util.spec_from_file_location("make_day", ROOT / "scripts" / "make_day.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.day_plans(n, seed)


def _write(plans, path: Path) -> Path:
    import json

    path.write_text("".join(json.dumps(p) + "\n" for p in plans))
    return path


def run(quick: bool = False) -> list[dict]:
    from sutm.pipeline.batch import BatchOptions, run_batch
    from sutm.pipeline.batch.inputs import read_inputs
    from sutm.pipeline.batch.worker import ScreenOptions, screen_plan

    base = ROOT / "scenarios" / "city.yaml"
    n = 300 if quick else int(os.environ.get("SUTM_BENCH_BATCH_PLANS", "2000"))
    load = os.getloadavg()[0]
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        plans = _write(_day(n), tmp / "day.jsonl")
        inp = read_inputs([plans], base)
        opts = ScreenOptions()
        for p in inp.plans[:5]:
            screen_plan(p, inp.bases, opts)  # warm
        m = min(len(inp.plans), 100 if quick else 300)
        t0 = time.perf_counter()
        for p in inp.plans[:m]:
            screen_plan(p, inp.bases, opts)
        single = m / (time.perf_counter() - t0)
        out.append(row("batch screening, one process (city, no MC)", single, "plans/s", "", None, plans=m,
                       load_average=load))
        reps = {}
        for w in (1, 2):
            reps[w] = run_batch([plans], BatchOptions(out_dir=tmp / f"w{w}", workers=w, conflicts=False), base=base)
        r2 = reps[2]
        out.append(row("batch screening, 2 local workers, steady state", r2.steady_rate, "plans/s", ">= 200",
                       r2.steady_rate >= 200, whole_batch_plans_per_s=r2.rate, plans=r2.done,
                       single_process_plans_per_s=single, load_average=os.getloadavg()[0]))
        eff = reps[2].steady_rate / (2 * reps[1].steady_rate)
        out.append(row("batch scaling efficiency, 2 vs 1 workers", 100 * eff, "%", ">= 80 %", eff >= 0.8,
                       one_worker_plans_per_s=reps[1].steady_rate, two_workers_plans_per_s=r2.steady_rate))
        peak = max(r2.worker_peak_rss_mb.values()) if r2.worker_peak_rss_mb else float("nan")
        out.append(row(f"batch worker peak RSS ({r2.done} plans)", peak, "MiB", "bounded", None,
                       per_worker=r2.worker_peak_rss_mb))
        # fleet conflicts over 10,000 plans: the volumes of the screened plans, replicated in time
        import json

        from sutm.pipeline.batch.conflicts import find_conflicts, volume_table

        vols = [json.loads(line) for line in (tmp / "w2" / "volumes.jsonl").read_text().splitlines()]
        starts = {p.id: p.start_time for p in inp.plans}
        items, k = [], 0
        rng = np.random.default_rng(1)
        while len(items) < 10_000:
            v = vols[k % len(vols)]
            items.append((f"{v['id']}#{k}", float(starts[v["id"]]) + float(rng.uniform(-3600, 3600)), v))
            k += 1
        t0 = time.perf_counter()
        tab = volume_table(items)
        found = find_conflicts(tab)
        tc = time.perf_counter() - t0
        out.append(row("fleet conflicts, 10,000 plans (volumes, sweep + bbox + exact)", tc, "s", "<= 10 s", tc <= 10.0,
                       volumes=int(len(tab.t0)), conflicting_pairs=len(found)))
    return out
