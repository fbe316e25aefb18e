"""The work budget of a run: its size from the scenario alone, checked before anything runs.

`estimate(s)` counts fine steps x states (nominal), LC steps, Monte Carlo run-steps, checked-time x
near-obstacle pairs (scan: the obstacles near the declared plan, `near_obstacles`) and the MCAP size; `check(s, label)` rejects what exceeds a cap with one
line naming the fields to change (ScenarioError, exit 2; `sutm validate` and `sutm run` both call it).

Calibration (measured on this 2-core machine, README "Performance"): Monte Carlo 34 ns per
run-step on one core (two cores: 17 ns), MCAP recording 12 s for a 43 MB file (~3.6 MB/s),
~2.2 kB of MCAP per LC step of a run with Monte Carlo (city: 1.29 MB for 631 steps, 1,000
buildings x 30 min: 43 MB for 18,000 steps) plus ~0.6 kB per obstacle; the nominal's RK4 at
~1 us per fine step. The estimate is for the order of magnitude, not a promise.
"""

from __future__ import annotations

from dataclasses import dataclass

from .runfile import MAX_RUN_BYTES

MAX_FINE_STEPS = 2_000_000          # nominal/MC steps (duration / time.dt): 5.5 h at dt = 0.01 s
MAX_STATE_VALUES = 30_000_000       # fine steps x states: the nominal's arrays stay < 250 MB each
MAX_LC_STEPS = 200_000              # duration / time.lc_dt
MAX_MC_RUN_STEPS = 50_000_000_000   # runs x fine steps: ~15 min of Monte Carlo on two cores
MAX_SCAN_PAIRS = 200_000_000        # checked times x obstacles near the flight (see near_obstacles)
MAX_MCAP_BYTES = MAX_RUN_BYTES // 2  # estimated file size: readers refuse files above MAX_RUN_BYTES
NOTE_SECONDS = 30.0                 # above this estimate (or NOTE_BYTES of output) a run says so
NOTE_BYTES = 100_000_000

NS_PER_RUN_STEP = 17e-9             # Monte Carlo, two cores
MCAP_BYTES_PER_SECOND = 3.6e6
MCAP_BYTES_PER_LC_STEP = 2_200
MCAP_BYTES_PER_OBSTACLE = 600
SECONDS_PER_FINE_STEP = 1e-6


@dataclass(frozen=True)
class Work:
    duration: float       # [s] of flight
    fine_steps: int
    states: int
    lc_steps: int
    mc_runs: int
    scan_pairs: int
    obstacles: int

    @property
    def mc_run_steps(self) -> int:
        return self.mc_runs * self.fine_steps

    def mcap_bytes(self, no_mc: bool = False) -> int:
        per_step = MCAP_BYTES_PER_LC_STEP if self.mc_runs and not no_mc else MCAP_BYTES_PER_LC_STEP // 2
        return int(per_step * self.lc_steps + MCAP_BYTES_PER_OBSTACLE * self.obstacles + 20_000)

    def seconds(self, no_mc: bool = False) -> float:
        mc = 0.0 if no_mc else self.mc_run_steps * NS_PER_RUN_STEP
        return mc + self.mcap_bytes(no_mc) / MCAP_BYTES_PER_SECOND + self.fine_steps * SECONDS_PER_FINE_STEP

    def worth_a_note(self, no_mc: bool = False) -> bool:
        return self.seconds(no_mc) > NOTE_SECONDS or self.mcap_bytes(no_mc) > NOTE_BYTES

    def describe(self, no_mc: bool = False) -> str:
        runs = 0 if no_mc else self.mc_runs
        return (f"{self.duration:.0f} s flight, {self.fine_steps:,} steps x {self.states} states, "
                f"{runs:,} Monte Carlo runs; estimated ~{_dur(self.seconds(no_mc))} and "
                f"~{self.mcap_bytes(no_mc) / 1e6:.0f} MB of MCAP")


def _dur(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min"


def estimate(s) -> Work:
    """The run's size from a validated ScenarioFile (no stage runs)."""
    from sutm.stages.models import MODELS

    from .scenario import corner_times

    ct = corner_times(s)
    duration = float(ct[-1] - ct[0]) + 2.0 * float(s.plan.blend_time)
    fine = int(duration / s.time.dt) + 1
    lc = int(duration / s.time.lc_dt) + 1
    check = s.scan.check_interval or s.time.lc_dt
    checked = int(duration / check) + 1
    return Work(duration=duration, fine_steps=fine, states=MODELS[s.vehicle.type].n_state, lc_steps=lc,
                mc_runs=int(s.monte_carlo.runs), scan_pairs=checked * near_obstacles(s), obstacles=len(s.obstacles))


def near_width(s) -> float:
    """[m] how far from the declared plan (horizontally) an obstacle can get per-time work: the
    scan's near distance (per-obstacle results, the Rice bound's times x obstacles table), plus
    the planning corridor's starting half-width when replanning is on (where a repaired plan stays
    unless no path is found inside it)."""
    from sutm.stages.replan import ReplanSettings
    from sutm.stages.scan import NEAR

    return float(NEAR) + (float(ReplanSettings().corridor) if s.planner.enabled else 0.0)


def near_obstacles(s) -> int:
    """How many obstacles come within `near_width(s)` of the declared plan's horizontal polyline
    (their footprint's axis-aligned box): the obstacles that can cost anything per checked time. The
    scan, the Monte Carlo's containment test and the planner reach the others only through the
    spatial index (`stages/spatial.py`), so a city's far buildings cost nothing per time and the
    work budget does not count them. The query is the planner corridor's, on the index the run
    itself uses (built here once, cached with the scenario's obstacle set)."""
    from sutm.stages.spatial import obstacle_index

    from .scenario.build import obstacle_set, waypoints_3d

    if not len(s.obstacles):
        return 0
    boxes = obstacle_index(obstacle_set(s)).boxes
    return int(len(boxes.corridor(waypoints_3d(s)[:, :2], near_width(s))))


def check(s, label: str) -> Work:
    """Raise ScenarioError (one line, the fields to change) if the run exceeds a cap."""
    from .scenario import ScenarioError

    w = estimate(s)
    if w.fine_steps > MAX_FINE_STEPS:
        raise ScenarioError(label, "time.dt", f"expected at most {MAX_FINE_STEPS:,} steps of the flight "
                            f"(got {w.fine_steps:,}: {w.duration:.0f} s / dt {s.time.dt:g} s); "
                            f"raise time.dt or shorten the plan")
    if w.fine_steps * w.states > MAX_STATE_VALUES:
        raise ScenarioError(label, "time.dt", f"expected at most {MAX_STATE_VALUES:,} state values "
                            f"(got {w.fine_steps * w.states:,}); raise time.dt or shorten the plan")
    if w.lc_steps > MAX_LC_STEPS:
        raise ScenarioError(label, "time.lc_dt", f"expected at most {MAX_LC_STEPS:,} LC steps (got "
                            f"{w.lc_steps:,}); raise time.lc_dt or shorten the plan")
    if w.mc_run_steps > MAX_MC_RUN_STEPS:
        raise ScenarioError(label, "monte_carlo.runs", f"expected at most {MAX_MC_RUN_STEPS:,} Monte Carlo "
                            f"run-steps (got {w.mc_runs:,} runs x {w.fine_steps:,} steps, ~{_dur(w.seconds())}); "
                            f"lower monte_carlo.runs (or --mc-runs) or raise time.dt")
    if w.scan_pairs > MAX_SCAN_PAIRS:
        raise ScenarioError(label, "scan.check_interval", f"expected at most {MAX_SCAN_PAIRS:,} checked-time x "
                            f"near-obstacle pairs (got {w.scan_pairs:,}: obstacles within "
                            f"{near_width(s):g} m of the declared plan); raise scan.check_interval, "
                            f"shorten the plan or remove obstacles")
    if w.mcap_bytes() > MAX_MCAP_BYTES:
        raise ScenarioError(label, "time.lc_dt", f"expected a run file of at most {MAX_MCAP_BYTES / 1e6:.0f} MB "
                            f"(estimated {w.mcap_bytes() / 1e6:.0f} MB); raise time.lc_dt or shorten the plan")
    return w
