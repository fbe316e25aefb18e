"""Stage `verification`: the Monte Carlo of the plan the verdict is about, and the verdict.

The verdict (`stages/verdict.py`) rests on evidence about ONE plan: the repaired plan when
replanning produced one, else the declared plan. `verify_flight` gathers that evidence: the tube
and its scan against every obstacle (is the beta-tube clear?), a Monte Carlo of the nonlinear
stochastic model along the plan (`stages/mc.py`, `runs` runs with the k-sigma divergence rule
against this plan's LC), from which the whole-flight any-building count, the per-building counts
and the diverged runs go into `VerdictEvidence`, and the MC/LC variance ratio per position
channel (its 95 % upper limit over t >= the comparison's settle time). A Monte Carlo that was
already run on the same flight (the declared plan's, when nothing was replanned) is passed in and
reused, never run twice. Without a Monte Carlo (runs < 2) the verdict is at best UNVERIFIED.

Beside it, the LC-only whole-flight figure: the Rice entry bound of `stages/risk.py`
(`rice_entry_bound`) per building and for any building, from LC's joint position-velocity moments
on the checked instants. It is a bound for a Gaussian process with LC's moments -- as optimistic
as LC's covariance is (the quadrotor in strong gusts) -- a screening figure, never a verification.

MC-in-the-loop replanning (`InflatedEvaluator`, `next_scale`, `wants_another_round`): when the
repaired plan's tube is clear but its Monte Carlo shows collisions that keep the verdict from
SAFE -- or let it pass with a 95 % upper bound above PLANNING_MARGIN of the budget, too close
to survive an independent confirmation -- the planner is run again on tubes whose position covariance is multiplied by a scale s:
s_1 = 1 and s_{r+1} = s_r * max(u_r, MIN_GROWTH), u_r the largest 95 % upper limit of the MC/LC
variance ratio over the position channels measured on round r's plan. The scaled tube contains
the true one (s >= 1), so a plan whose scaled tube is clear has a clear true tube too; the
verdict is always decided on the true tube and a fresh Monte Carlo of the new plan. A round that
another may follow stops its Monte Carlo once another round is certain (`round_decided`): its
decision is the full campaign's, its u_r is over the runs done (a wider upper limit: faster
growth), and a stopped plan that is finally kept has its campaign completed (`pipeline/run.py`).

Pure: no I/O. Units SI (m, s, m^2).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numba as nb
import numpy as np

from .evaluate import FlightCheck, PlanEvaluator
from .geometry import ObstacleSet
from .lc import LCResult
from .mc import MCResult, MCvsLC, compare_with_lc, run_monte_carlo
from .models import VehicleModel
from .nominal import NominalResult
from .risk import (EntryBound, cp_upper, obstacle_halfspaces, position_rate_jacobian, rice_entry_bound,
                   runs_needed, velocity_moments)
from .scan import ScanResult
from .trajectory import DesiredTrajectory
from .tube import TubeResult
from .verdict import TubeViolation, Verdict, VerdictEvidence, decide_verdict, tube_violations, variance_ratio

DEFAULT_VERIFICATION_ROUNDS = 3  # planner.verification_rounds: Algorithm 3 runs after the first verification
MIN_GROWTH = 1.25  # the covariance scale grows by at least this factor per verification round
PLANNING_MARGIN = 0.5  # rounds go on while a SAFE plan with collisions has upper95 > this * budget
MAX_SCALE = 100.0  # no round scales the covariance by more (10x the tube's semi-axes)
# reason codes after which another planning round can help: the Monte Carlo saw collisions
ROUND_CODES = ("mc_upper_bound_exceeds_budget", "mc_lower_bound_exceeds_budget", "runs_diverged")


@dataclass(frozen=True)
class Verification:
    """The evidence and verdict about one plan.

    plan 'declared' | 'replanned'; verdict (`verdict.Verdict`: verdict, reasons, verification
    dict); mc / comparison the Monte Carlo of this plan and its deviation from LC (None without a
    Monte Carlo); mc_reused: the Monte Carlo was the declared plan's (not run again); rice the LC
    Rice entry bound (None without obstacles); evidence the `VerdictEvidence` it was decided on.
    """

    plan: str
    verdict: Verdict
    evidence: VerdictEvidence
    mc: MCResult | None
    comparison: MCvsLC | None
    mc_reused: bool
    rice: EntryBound | None

    @property
    def word(self) -> str:
        return self.verdict.verdict


RICE_CHUNK = 64  # above this many obstacles near the tube, the Rice bound goes by time windows


def rice_figure(model: VehicleModel, params: np.ndarray, nominal: NominalResult, lc: LCResult, tube: TubeResult,
                obstacles: ObstacleSet, near: np.ndarray | None = None) -> EntryBound | None:
    """LC's Rice entry bound on the checked instants of `tube` (None without obstacles).

    near (N,) bool (`ScanResult.near`): only those obstacles are bounded (and named in the result);
    the others stay farther than the scan's near distance (150 m) from the tube's bounding spheres,
    where the Gaussian crossing densities vanish, and are left out so the work and the (times x
    obstacles) rate table follow the flight, not the city. None: every obstacle.

    The velocity moments come from the position rows J of the state Jacobian at the nominal
    (Cov(r, r') = P J^T, Cov(r') = J P J^T); the mean velocity is the nominal's central difference."""
    if len(obstacles) == 0:
        return None
    if near is not None and not np.all(near):
        obstacles = ObstacleSet(prisms=tuple(obstacles.prisms[i] for i in np.flatnonzero(near)))
        if len(obstacles) == 0:
            return None
    idx = np.asarray(tube.index, int)
    pos_rows = list(model.position_index)
    J = position_rate_jacobian(model, nominal.x[idx], nominal.ref[idx], params)
    pos = nominal.x[:, pos_rows]
    vel = np.gradient(pos, nominal.t, axis=0)[idx] if len(nominal.t) > 1 else np.zeros((len(idx), 3))
    cpv, cvv = velocity_moments(lc.P[idx], J, model.position_index)
    hs = obstacle_halfspaces(obstacles.prisms)
    if len(hs) <= RICE_CHUNK:
        return rice_entry_bound(tube.t, tube.center, tube.cov, vel, cpv, cvv, hs, obstacles.names)
    return _rice_windowed(tube, vel, cpv, cvv, hs, obstacles)


@nb.njit(cache=True)
def _near_windows(center, c, r, reach):
    """Per obstacle k (sphere c_k, r_k): the first and last checked time t with gap(t, k) =
    |center_t - c_k| - r_k <= reach_t [m] ((M, -1) if none), and the time of the smallest gap
    (the first, as np.argmin picks). One pass over times x obstacles without temporaries (the
    numpy form built (times, 256, 3) blocks: 2 s of a 10 km flight's verification); the gap is
    sqrt((dx^2 + dy^2) + dz^2) - r, numpy's norm over 3 components, so the windows are the same."""
    M = center.shape[0]
    K = c.shape[0]
    near_t = np.empty((K, 2), dtype=np.int64)
    when = np.empty(K)
    for k in range(K):
        first = M
        last = -1
        best = np.inf
        arg = 0
        for t in range(M):
            dx = center[t, 0] - c[k, 0]
            dy = center[t, 1] - c[k, 1]
            dz = center[t, 2] - c[k, 2]
            gap = math.sqrt(dx * dx + dy * dy + dz * dz) - r[k]
            if gap < best:
                best = gap
                arg = t
            if gap <= reach[t]:
                if first == M:
                    first = t
                last = t
        near_t[k, 0] = first
        near_t[k, 1] = last
        when[k] = arg
    return near_t, when


RICE_BATCH = 16  # at most this many obstacles per windowed batch
RICE_CALL_COST = 200  # the fixed cost of one batch (~0.4 ms of numpy calls) in (checked time x obstacle) pairs (~2 us each)


def rice_batches(lo: np.ndarray, hi: np.ndarray, order: np.ndarray, max_size: int = RICE_BATCH,
                 call_cost: float = RICE_CALL_COST) -> list[np.ndarray]:
    """Obstacles (in `order`) grouped into batches whose union window [min lo, max hi] (checked
    time indices) is computed at once, greedily: the next obstacle joins the current batch when
    that costs fewer (time x obstacle) pairs than a batch of its own (its window plus call_cost),
    the batch's new cost being its union window times its size. Obstacles never near (hi < lo)
    are left out. A long street flight's buildings come in order of their closest approach:
    16 of them per batch spanned ~4x each one's own window; this keeps the union close to it."""
    out: list[np.ndarray] = []
    cur: list[int] = []
    c_lo = c_hi = 0
    for k in (int(i) for i in order):
        a, b = int(lo[k]), int(hi[k])
        if b < a:
            continue
        if cur:
            u_lo, u_hi = min(c_lo, a), max(c_hi, b)
            joined = (u_hi - u_lo + 1) * (len(cur) + 1) - (c_hi - c_lo + 1) * len(cur)
            if len(cur) < max_size and joined <= (b - a + 1) + call_cost:
                cur.append(k)
                c_lo, c_hi = u_lo, u_hi
                continue
            out.append(np.array(cur, dtype=np.int64))
        cur, c_lo, c_hi = [k], a, b
    if cur:
        out.append(np.array(cur, dtype=np.int64))
    return out
RICE_FAR_SIGMA = 40.0  # beyond this many sigma (+ RICE_FAR_SLACK) an obstacle's crossing density underflows to 0
RICE_FAR_SLACK = 10.0  # [m]


def _rice_windowed(tube: TubeResult, vel, cpv, cvv, hs, obstacles: ObstacleSet) -> EntryBound:
    """The Rice bound of many obstacles near a long flight: obstacles in batches (`rice_batches`,
    in order of their time of closest approach), each batch on the checked times where one of them
    is within RICE_FAR_SIGMA sigma_max(t) + RICE_FAR_SLACK of its bounding sphere (plus one time on
    either side; from t_0 when that includes the start). Elsewhere the terms are negligible (the
    Gaussian densities are below exp(-800); what the whole-flight bound adds there was measured
    below 1e-200 per obstacle, tests/test_verification.py), so the rate there is 0 (the rate table
    holds 0) and the bound is the full-flight one up to that and rounding of the sums (not bit for
    bit: used above RICE_CHUNK obstacles only). Temporaries: window x RICE_CHUNK x faces, not times x obstacles x faces."""
    from .spatial import obstacle_spheres

    M, K = len(tube.t), len(hs)
    c, r = obstacle_spheres(obstacles)
    sig = np.sqrt(np.maximum(np.linalg.eigvalsh(0.5 * (tube.cov + np.swapaxes(tube.cov, 1, 2)))[:, -1], 0.0))
    reach = RICE_FAR_SIGMA * sig + RICE_FAR_SLACK
    near_t, when = _near_windows(np.ascontiguousarray(tube.center, float), np.ascontiguousarray(c, float),
                                 np.ascontiguousarray(r, float), np.ascontiguousarray(reach, float))
    order = np.argsort(when, kind="stable")
    per = np.zeros(K)
    init = np.zeros(K)
    rate = np.zeros((M, K))
    for ids in rice_batches(near_t[:, 0], near_t[:, 1], order):  # never within reach: every density is 0
        lo, hi = int(near_t[ids, 0].min()), int(near_t[ids, 1].max())
        lo = 0 if lo <= 1 else lo - 1
        hi = min(hi + 1, M - 1)
        w = slice(lo, hi + 1)
        q = rice_entry_bound(tube.t[w], tube.center[w], tube.cov[w], vel[w], cpv[w], cvv[w], [hs[i] for i in ids],
                             [obstacles.names[i] for i in ids])
        per[ids] = q.per_obstacle
        init[ids] = q.initial if lo == 0 else 0.0
        rate[w, ids] = q.rate
    return EntryBound(per_obstacle=per, any=float(min(per.sum(), 1.0)), initial=init, rate=rate,
                      obstacle_names=tuple(obstacles.names))


GROUND = "ground"  # the name the ground (z = 0) has in the verdict's violations and counts


def evidence(scan: ScanResult, budget: float, plan: str, mc: MCResult | None = None,
             comparison: MCvsLC | None = None, propagation: str = "LC",
             ground: tuple[float, float] | None = None) -> VerdictEvidence:
    """The verdict's evidence from a scan (against every obstacle) and, if run, the Monte Carlo.
    ground: (first, last) time [s] at which the tube reaches below z = 0 (`tube.ground_violation`),
    a violation like a building's; the Monte Carlo's ground count is a building count "ground"."""
    viol = tube_violations(scan.names, scan.first_violation_t, scan.last_violation_t)
    if ground is not None:
        viol = viol + (TubeViolation(GROUND, float(ground[0]), float(ground[1])),)
    clear = bool(scan.safe) and ground is None
    if mc is None:
        return VerdictEvidence(tube_clear=clear, budget=float(budget), plan=plan, tube_violations=viol)
    ratio = {}
    if comparison is not None:
        ratio = variance_ratio(comparison.channels, comparison.rel_dev, comparison.ci_half, comparison.t,
                               comparison.settle_time)
    names = tuple(mc.obstacle_names) + ((GROUND,) if mc.ground_window is not None else ())
    counts = tuple(int(c) for c in mc.collision_count) + ((int(mc.ground_count),) if mc.ground_window is not None else ())
    return VerdictEvidence(tube_clear=clear, budget=float(budget), plan=plan, tube_violations=viol,
                           mc_ran=True, mc_runs=int(mc.runs), mc_any_count=int(mc.any_collision_count),
                           mc_obstacle_names=names, mc_obstacle_counts=counts,
                           mc_diverged=int(mc.diverged_runs), variance_ratio=ratio, propagation=propagation)


def round_decided(runs: int, budget: float, margin: float = PLANNING_MARGIN) -> Callable[[int, int, int], str]:
    """The Monte Carlo stop rule of a verification round that another round may follow: after
    `done` of `runs` runs with `any_count` runs in a building and `diverged` diverged runs, a
    non-empty reason once `wants_another_round` is certain to hold after all `runs` runs, whatever
    the remaining runs show: a diverged run (blocks SAFE, code runs_diverged), or k = any_count +
    diverged collisions with the 95 % upper bound cp_upper(k, runs) > margin * budget (the final
    count is >= k, so the final bound is larger still: not SAFE, or SAFE too close to the budget).
    The round's decision is then the full campaign's; only the statistics are over fewer runs."""

    def rule(any_count: int, diverged: int, done: int) -> str:
        k = int(any_count) + int(diverged)
        if diverged > 0:
            return (f"stopped after {done:,} of {runs:,} runs: {diverged} diverged, so this plan cannot be "
                    f"verified and another round is planned whatever the remaining runs show")
        if k > 0 and cp_upper(min(k, runs), runs) > margin * budget:
            return (f"stopped after {done:,} of {runs:,} runs: {k} collided, so even with no collision in the "
                    f"remaining runs the 95 % upper bound would be {cp_upper(min(k, runs), runs):.3g} > "
                    f"{margin:g} x the budget {budget:.3g} and another round is planned")
        return ""

    return rule


def verify_flight(model: VehicleModel, params: np.ndarray, P0: np.ndarray, nominal: NominalResult, lc: LCResult,
                  tube: TubeResult, scan: ScanResult, obstacles: ObstacleSet, *, budget: float, plan: str,
                  runs: int, seed: int, keep_samples: int = 0, mc: MCResult | None = None,
                  progress: Callable[[int, int], None] | None = None,
                  stop_when_decided: bool = False, rice: bool = True,
                  ground_window: tuple[float, float] | None = None) -> Verification:
    """Verify one flight (nominal, LC, tube, scan against ALL obstacles). `mc` (of this very flight,
    with the divergence rule against this `lc`) is reused if given; else `runs` >= 2 runs are made
    with `seed`; runs < 2 and no `mc`: no Monte Carlo (UNVERIFIED at best).

    stop_when_decided (a verification round that another round may follow, tube clear): the
    Monte Carlo stops as soon as `round_decided` holds -- another round is then certain -- and the
    evidence is over the runs done (the verdict says how many). rice=False leaves the LC Rice
    figure out (None; `with_rice` adds it): a round whose plan will not be kept needs none.
    ground_window (`trajectory.ground_window`): the times at which the ground z = 0 is an obstacle
    for the tube and the Monte Carlo (None: not checked)."""
    from .tube import ground_violation

    reused = mc is not None
    ground = ground_violation(tube, ground_window) if ground_window is not None else None
    if mc is None and runs >= 2:
        stop = round_decided(runs, budget) if (stop_when_decided and scan.safe and ground is None) else None
        mc = run_monte_carlo(model, params, nominal, P0, obstacles, runs, seed, keep_samples, progress, lc=lc,
                             stop=stop, ground_window=ground_window)
    comparison = compare_with_lc(mc, lc) if mc is not None else None
    from .sigma_point import SigmaPointResult  # the tube's propagation, named in the verdict's reasons

    ev = evidence(scan, budget, plan, mc, comparison,
                  propagation="sigma point" if isinstance(lc, SigmaPointResult) else "LC", ground=ground)
    verdict = decide_verdict(ev)
    bound = rice_figure(model, params, nominal, lc, tube, obstacles, near=getattr(scan, "near", None)) if rice else None
    return Verification(plan=plan, verdict=verdict, evidence=ev, mc=mc, comparison=comparison, mc_reused=reused,
                        rice=bound)


def with_rice(v: Verification, model: VehicleModel, params: np.ndarray, nominal: NominalResult, lc: LCResult,
              tube: TubeResult, scan: ScanResult, obstacles: ObstacleSet) -> Verification:
    """`v` with its flight's LC Rice figure (`rice_figure`), computed now if it was left out."""
    if v.rice is not None or len(obstacles) == 0:
        return v
    return dataclasses.replace(v, rice=rice_figure(model, params, nominal, lc, tube, obstacles,
                                                   near=getattr(scan, "near", None)))


def verification_dict(v: Verification) -> dict:
    """The summary's `verification` object: the verdict's own dict plus the Monte Carlo's
    identity, the diverged-run rule, `runs_needed` when the runs are too few for the budget at the
    observed count, and the LC Rice figure next to the MC's estimate (JSON-ready)."""
    d = dict(v.verdict.verification)
    budget = float(d["budget"])
    if v.mc is not None:
        d["seed"] = int(v.mc.seed)
        d["mc_reused"] = bool(v.mc_reused)
        d["divergence_rule"] = v.mc.divergence_rule
        if v.mc.was_stopped:
            d["runs_requested"] = int(v.mc.runs_requested)
            d["stopped_early"] = v.mc.stopped_early
        d["any_count"] = int(v.mc.any_collision_count)
        k = int(d.get("collision_count", 0))
        upper = d.get("upper95")
        if upper is not None and upper > budget and k / v.mc.runs < budget:
            need = runs_needed(budget, 0) if k == 0 else _runs_needed_at_rate(k / v.mc.runs, budget)
            if need is not None:
                d["runs_needed"] = int(need)
    else:
        d["runs_needed"] = int(runs_needed(budget, 0))
    d["lc_risk"] = lc_risk_dict(v)
    return d


def _runs_needed_at_rate(rate: float, budget: float) -> int | None:
    from .verdict import _runs_at_rate

    return _runs_at_rate(rate, budget)


def lc_risk_dict(v: Verification) -> dict | None:
    """The LC Rice entry bound per building (non-zero ones) and for any building, with the MC's
    fraction beside it, and the note that it is a bound for a Gaussian with LC's moments."""
    if v.rice is None:
        return None
    mc_frac = {}
    if v.mc is not None:
        mc_frac = {n: float(c) / v.mc.runs for n, c in zip(v.mc.obstacle_names, v.mc.collision_count)}
    per = {n: {"rice_bound": float(p), "mc_fraction": mc_frac.get(n)}
           for n, p in zip(v.rice.obstacle_names, v.rice.per_obstacle) if p > 1e-12 or mc_frac.get(n, 0.0) > 0}
    return {"method": "rice_entry_bound", "any_building": float(v.rice.any),
            "mc_any_fraction": (float(v.mc.any_collision_count) / v.mc.runs) if v.mc is not None else None,
            "per_obstacle": per,
            "note": "an upper bound of the whole-flight entry probability for a Gaussian process with LC's "
                    "moments: as optimistic as LC's covariance (a screening figure, not a verification)"}


# ---------------------------------------------------------------------------------------------
# MC-in-the-loop replanning
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InflatedEvaluator:
    """`PlanEvaluator` whose tubes use the position covariance times `scale` (>= 1): what the
    planner protects against in a verification round. `check.lc` stays the true LC."""

    base: PlanEvaluator
    scale: float

    def __post_init__(self):
        if not (math.isfinite(self.scale) and self.scale >= 1.0):
            raise ValueError(f"covariance scale must be finite and >= 1, got {self.scale}")

    def evaluate(self, desired: DesiredTrajectory, obstacles: ObstacleSet) -> FlightCheck:
        nominal = self.base.simulate(desired)
        lc = self.base.propagate(nominal)
        tube = self.base.tube(nominal, dataclasses.replace(lc, P=lc.P * self.scale))
        return FlightCheck(desired, nominal, lc, tube, self.base.scan(tube, obstacles))

    def rescan(self, check: FlightCheck, obstacles: ObstacleSet) -> FlightCheck:
        return self.base.rescan(check, obstacles)


def wants_another_round(v: Verification, margin: float = PLANNING_MARGIN) -> bool:
    """True when the plan's tube is clear but its Monte Carlo saw collisions (or diverged runs) and
    either they keep it from SAFE, or its 95 % upper bound exceeds margin * budget (a SAFE that
    close to the budget would fail an independent confirmation with another seed about half the
    time): a plan farther from the buildings can help. Not after a skipped Monte Carlo, nor for
    'too few runs' with no collision (more margin cannot change that)."""
    if not (v.evidence.tube_clear and v.mc is not None):
        return False
    if v.word != "SAFE":
        return any(c in ROUND_CODES for c in v.verdict.codes)
    ver = v.verdict.verification
    return int(ver.get("collision_count", 0)) > 0 and float(ver["upper95"]) > margin * float(ver["budget"])


def next_scale(scale: float, v: Verification) -> float:
    """s_{r+1} = s_r * max(u_r, MIN_GROWTH), capped at MAX_SCALE; u_r the largest upper 95 % limit
    of the MC/LC variance ratio over the position channels of round r's plan."""
    ups = [u for _, u in v.evidence.variance_ratio.values() if math.isfinite(u)]
    growth = max([MIN_GROWTH] + ups)
    return float(min(scale * growth, MAX_SCALE))


VERDICT_RANK = {"SAFE": 0, "UNVERIFIED": 1, "UNSAFE": 2, "ERROR": 3}


def better(a: Verification, b: Verification | None) -> bool:
    """a is a better outcome than b: a better verdict, or the same with a lower 95 % upper bound."""
    if b is None:
        return True
    ra, rb = VERDICT_RANK[a.word], VERDICT_RANK[b.word]
    if ra != rb:
        return ra < rb
    ua = a.verdict.verification.get("upper95")
    ub = b.verdict.verification.get("upper95")
    return ua is not None and ub is not None and ua < ub
