"""Cold start: the first `sutm run scenarios/city.yaml` with an empty numba cache, per stage.

Each measurement is a child process (`python -m sutm.pipeline.entry run ...`) with a fresh
SUTM_CACHE_DIR, so nothing compiled by this process or an earlier run is reused; then the same
run again on the now-filled cache (warm). A stage's compile time is its cold time minus its warm
time (stage wall times from the run's summary.json). CPU time of the child (user + sys) is
reported beside the wall time: on a shared machine it is the steadier figure. The `--no-mc`
row shows what a run without the Monte Carlo stage compiles.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

from bench.common import ROOT, row


def _child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_once(cache_dir: str, *extra: str) -> dict:
    """One `sutm run scenarios/city.yaml` in a child process; wall [s], cpu [s], stage seconds."""
    out = tempfile.mkdtemp(prefix="sutm-coldstart-out-")
    env = dict(os.environ, SUTM_CACHE_DIR=cache_dir)
    env.pop("NUMBA_CACHE_DIR", None)
    cmd = [sys.executable, "-m", "sutm.pipeline.entry", "run", str(ROOT / "scenarios" / "city.yaml"),
           "--out", out, "-q", *extra]
    c0, t0 = _child_cpu(), time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, _child_cpu() - c0
    try:
        if proc.returncode not in (0, 1):
            raise RuntimeError(f"sutm run failed ({proc.returncode}): {proc.stderr.strip()[-500:]}")
        with open(os.path.join(out, "summary.json")) as fh:
            stages = json.load(fh).get("stage_seconds", {})
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return {"wall": wall, "cpu": cpu, "stages": stages}


def run(quick: bool = False) -> list[dict]:
    out = []
    variants = [("", ())] if quick else [("", ()), (" --no-mc", ("--no-mc",))]
    for label, extra in variants:
        cache = tempfile.mkdtemp(prefix="sutm-coldstart-cache-")
        try:
            cold = run_once(cache, *extra)
            warm = run_once(cache, *extra)
        finally:
            shutil.rmtree(cache, ignore_errors=True)
        compile_s = {k: cold["stages"][k] - warm["stages"].get(k, 0.0) for k in cold["stages"]}
        target = "<= 20 s" if not extra else ""
        out.append(row(f"cold sutm run city.yaml{label}", cold["wall"], "s", target,
                       (cold["wall"] <= 20.0) if not extra else None, cpu_s=cold["cpu"],
                       stage_seconds=cold["stages"], compile_seconds_by_stage=compile_s))
        out.append(row(f"warm sutm run city.yaml{label}", warm["wall"], "s", cpu_s=warm["cpu"],
                       stage_seconds=warm["stages"]))
        for k, v in compile_s.items():
            out.append(row(f"  compile {k}{label}", v, "s", cold_s=cold["stages"][k]))
    return out
