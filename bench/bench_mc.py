"""Monte Carlo speed and memory on the paper quadrotor (40 s flight, dt = 0.01 s: 4000 steps/run).

Figures: median wall time of 10 000 runs (target <= 1 s) and of 100 000 runs (target <= 10 s),
the CPU time per run-step, and the peak memory of one call of the stage measured two ways:
`tracemalloc` (numpy allocations in the calling process: accumulators, batch partial sums,
samples, results) and, in a fresh child process, the peak resident set during the call minus the
resident set before it (all memory incl. numba's own allocations; Linux VmHWM after resetting it
through /proc/self/clear_refs, falling back to the ru_maxrss growth), for 10 000 and 100 000 runs. The fixed-wing (14
states, 35 s, 3,500 steps) has the target <= 1.2 s (issue 18) beside its 2.86 s baseline. Timings depend on the machine being otherwise
idle: `load_avg_1min` is recorded with each timing, and `idle_estimate_s` = CPU time / threads is
what the wall time would be on otherwise idle cores (the stage is embarrassingly parallel: runs
are independent, the serial combine of partial sums is < 1 % of the work).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import tracemalloc

import numba

from bench.common import ROOT, prepared, row
from sutm.stages.geometry import ObstacleSet
from sutm.stages.mc import run_monte_carlo
from sutm.stages.nominal import simulate_nominal

FW_BASELINE_S = 2.86  # fixed-wing MC 10k runs before issue 18's changes (python -m bench, idle 2 cores)
# measured side by side on a loaded machine, 1 thread, 2,000 runs: 168-171 CPU-ns per run-step before,
# 106 after (x1.6): about 1.8 s projected on the idle machine, short of the 1.2 s target

_CHILD = r"""
import json, resource, sys
sys.path.insert(0, {root!r})
from bench.common import prepared
from sutm.stages.mc import run_monte_carlo
from sutm.stages.nominal import simulate_nominal


def status(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])  # kB


prep = prepared("paper_quadrotor.yaml")
nom = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
run_monte_carlo(prep.model, prep.params, nom, prep.P0, prep.obstacles, 256, 1, 30)  # load/compile
try:  # reset the RSS high-water mark (Linux >= 4.0) so VmHWM is the peak of the MC call alone
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    hwm_reset = True
except OSError:
    hwm_reset = False
before = status("VmRSS")
maxrss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
run_monte_carlo(prep.model, prep.params, nom, prep.P0, prep.obstacles, {runs}, 1, 30)
print(json.dumps({{"rss_before_kb": before, "hwm_kb": status("VmHWM"), "hwm_reset": hwm_reset,
                  "maxrss_before_kb": maxrss_before,
                  "maxrss_after_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}}))
"""


def _child_rss_growth_mb(runs: int) -> tuple[float, float, str]:
    """(peak RSS during the MC call minus RSS before it [MB], peak RSS [MB], method) in a fresh
    process: VmHWM after resetting it via /proc/self/clear_refs, else the ru_maxrss growth."""
    code = _CHILD.format(root=str(ROOT), runs=runs)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=str(ROOT), timeout=900)
    d = json.loads(out.stdout.strip().splitlines()[-1])
    if d["hwm_reset"]:
        return (d["hwm_kb"] - d["rss_before_kb"]) / 1024.0, d["hwm_kb"] / 1024.0, "VmHWM (reset) - VmRSS"
    return ((d["maxrss_after_kb"] - d["maxrss_before_kb"]) / 1024.0, d["maxrss_after_kb"] / 1024.0,
            "ru_maxrss growth")


def _timed(fn, repeats: int) -> tuple[float, float]:
    """(median wall, median CPU) seconds over repeats."""
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    walls.sort()
    cpus.sort()
    return walls[len(walls) // 2], cpus[len(cpus) // 2]


def run(quick: bool = False) -> list[dict]:
    out = []
    threads = numba.get_num_threads()
    prep = prepared("paper_quadrotor.yaml")
    nom = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    steps = prep.grid.n_fine
    no_obs = ObstacleSet()

    def mc(runs):
        return run_monte_carlo(prep.model, prep.params, nom, prep.P0, no_obs, runs, prep.seed, 30)

    mc(256)  # compile / load the cache
    for runs, target, reps in ((10_000, 1.0, 3 if quick else 7), (100_000, 10.0, 1 if quick else 3)):
        load = os.getloadavg()[0]
        wall, cpu = _timed(lambda: mc(runs), reps)
        tracemalloc.start()
        mc(runs)
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        out.append(row(f"mc quadrotor {runs} runs x {steps} steps", wall, "s", f"<= {target:g} s", wall <= target,
                       cpu_s=cpu, ns_per_run_step_cpu=cpu / (runs * steps) * 1e9,
                       idle_estimate_s=cpu / threads,
                       run_steps_per_s=runs * steps / wall, threads=threads, repeats=reps,
                       load_avg_1min=load, tracemalloc_peak_mb=peak))
    # fixed-wing (issue 18): target <= 1.2 s for 10,000 runs x 3,500 steps; baseline 2.86 s (the figure
    # before the derived parameters, error_model="numpy" and the anti-windup, same idle machine)
    fw = prepared("paper_fixedwing.yaml")
    nom_fw = simulate_nominal(fw.model, fw.params, fw.desired, fw.grid)
    run_monte_carlo(fw.model, fw.params, nom_fw, fw.P0, no_obs, 256, fw.seed, 30)
    load = os.getloadavg()[0]
    wall, cpu = _timed(lambda: run_monte_carlo(fw.model, fw.params, nom_fw, fw.P0, no_obs, 10_000, fw.seed, 30),
                       1 if quick else 3)
    out.append(row(f"mc fixed-wing 10000 runs x {fw.grid.n_fine} steps", wall, "s", "<= 1.2 s", wall <= 1.2,
                   baseline_s=FW_BASELINE_S, speedup=FW_BASELINE_S / wall, cpu_s=cpu,
                   ns_per_run_step_cpu=cpu / (10_000 * fw.grid.n_fine) * 1e9, idle_estimate_s=cpu / threads,
                   threads=threads, load_avg_1min=load))
    if not quick:
        for runs in (10_000, 100_000):
            growth, peak, how = _child_rss_growth_mb(runs)
            out.append(row(f"mc quadrotor {runs} runs: peak RSS growth (child process)", growth, "MB",
                           child_peak_rss_mb=peak, method=how))
    return out


if __name__ == "__main__":
    for r in run(quick="--quick" in sys.argv):
        print(r)
