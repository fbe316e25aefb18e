"""The verdict rule: SAFE / UNSAFE / UNVERIFIED / ERROR from the evidence of a run (pure function).

SAFE needs all three: the beta-tube of the plan is clear of every obstacle, the Monte Carlo's
one-sided 95 % Clopper-Pearson upper bound of the whole-flight any-building collision probability
is within the budget, and no Monte Carlo run diverged. A tube that is not clear is UNSAFE. With a
clear tube: a Monte Carlo that was skipped is UNVERIFIED; one whose 95 % LOWER bound exceeds the
budget (significantly too risky) is UNSAFE; every other outcome (interval straddling the budget,
too few runs, diverged runs) is UNVERIFIED and says how many runs would be needed. Diverged runs
are counted as collisions (a run that lost the vehicle proves nothing about clearing buildings).
A failed stage is ERROR. See the README, "The verdict", for the table and the codes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .risk import cp_lower, cp_upper, runs_needed

VERDICTS = ("SAFE", "UNSAFE", "UNVERIFIED", "ERROR")
LC_OPTIMISTIC_RATIO = 1.1  # MC/LC variance-ratio upper limit above which LC is called optimistic


@dataclass(frozen=True)
class TubeViolation:
    """The tube enters `obstacle` between t_first and t_last [s]."""

    obstacle: str
    t_first: float
    t_last: float


@dataclass(frozen=True)
class VerdictEvidence:
    """Everything the verdict rests on.

    tube_clear; tube_violations; mc_ran; mc_runs; mc_any_count: runs that entered any building at
    some time of the WHOLE flight (counted once per run), None if only per-building counts are known
    (then sum and max of them bound it); mc_obstacle_names / mc_obstacle_counts per building (a run
    counts once per building); mc_diverged runs; budget = risk.max_collision_probability per flight
    (default 1 - beta); plan 'declared' | 'replanned'; variance_ratio: channel -> (MC/LC ratio
    estimate, its upper 95 % limit); error: a stage failure message (-> ERROR).
    """

    tube_clear: bool
    budget: float
    plan: str = "declared"
    tube_violations: tuple[TubeViolation, ...] = ()
    mc_ran: bool = False
    mc_runs: int = 0
    mc_any_count: int | None = None
    mc_obstacle_names: tuple[str, ...] = ()
    mc_obstacle_counts: tuple[int, ...] = ()
    mc_diverged: int = 0
    variance_ratio: dict = field(default_factory=dict)
    error: str | None = None
    propagation: str = "LC"  # the propagation the tube and variance_ratio come from ("LC", "sigma point")


@dataclass(frozen=True)
class Verdict:
    """verdict in VERDICTS; reasons: ((code, sentence), ...); verification: plain JSON-able dict."""

    verdict: str
    reasons: tuple[tuple[str, str], ...]
    verification: dict

    @property
    def codes(self) -> tuple[str, ...]:
        return tuple(c for c, _ in self.reasons)


def _check(e: VerdictEvidence) -> None:
    b = float(e.budget)
    if not (math.isfinite(b) and 0.0 < b < 1.0):
        raise ValueError(f"budget must lie in (0, 1), got {e.budget}")
    if e.plan not in ("declared", "replanned"):
        raise ValueError(f"plan must be 'declared' or 'replanned', got {e.plan!r}")
    if e.mc_ran:
        n = int(e.mc_runs)
        if n != e.mc_runs or n < 1:
            raise ValueError(f"mc_runs must be a positive integer, got {e.mc_runs}")
        if len(e.mc_obstacle_names) != len(e.mc_obstacle_counts):
            raise ValueError("one count per obstacle name")
        counts = [int(c) for c in e.mc_obstacle_counts]
        if any(c < 0 or c > n for c in counts):
            raise ValueError("per-obstacle counts must lie in [0, runs]")
        if e.mc_any_count is not None:
            k = int(e.mc_any_count)
            if k < 0 or k > n or (counts and (k < max(counts) or k > sum(counts))):
                raise ValueError(f"any-building count {e.mc_any_count} inconsistent with runs {n} "
                                 "and the per-building counts")
        if not 0 <= int(e.mc_diverged) <= n:
            raise ValueError("diverged runs must lie in [0, runs]")


def _pct(p: float) -> str:
    return f"{100.0 * p:.3g} %"


def decide_verdict(e: VerdictEvidence) -> Verdict:
    """Apply the verdict rule to the evidence (pure; raises ValueError on inconsistent evidence)."""
    _check(e)
    budget = float(e.budget)
    reasons: list[tuple[str, str]] = []
    ver: dict = {"plan": e.plan, "budget": budget, "confidence": 0.95, "runs": int(e.mc_runs) if e.mc_ran else 0,
                 "collision_probability": None, "upper95": None, "lower95": None, "per_obstacle": {},
                 "diverged_runs": int(e.mc_diverged) if e.mc_ran else 0,
                 "runs_needed_if_clean": runs_needed(budget, 0),
                 "variance_ratio": {str(c): {"ratio": float(r), "upper95": float(u)}
                                    for c, (r, u) in e.variance_ratio.items()}}
    if e.error is not None:
        return Verdict("ERROR", (("stage_error", f"a stage failed: {e.error}"),), ver)

    if e.tube_clear:
        reasons.append(("tube_clear", f"the beta-tube of the {e.plan} plan is clear of every obstacle"))
    else:
        where = "; ".join(f"{v.obstacle} from {v.t_first:.1f} s to {v.t_last:.1f} s" for v in e.tube_violations)
        reasons.append(("tube_violated", f"the beta-tube of the {e.plan} plan enters "
                        + (where if where else "an obstacle")))

    verdict = "UNSAFE" if not e.tube_clear else "UNVERIFIED"
    if not e.mc_ran:
        reasons.append(("mc_not_run", f"no Monte Carlo ran; with no collisions, {runs_needed(budget, 0):,} runs "
                        f"would bound the probability below the budget {budget:.3g}"))
    else:
        n = int(e.mc_runs)
        d = int(e.mc_diverged)
        counts = [int(c) for c in e.mc_obstacle_counts]
        k_hi = int(e.mc_any_count) if e.mc_any_count is not None else min(sum(counts), n)
        k_lo = int(e.mc_any_count) if e.mc_any_count is not None else max(counts, default=0)
        # a diverged run is counted as a collision: upper count adds all, lower count adds them too
        # (they are failures of the flight either way, and they are disjoint from nothing we know of)
        k_hi = min(k_hi + d, n)
        k_lo = min(max(k_lo, d), n)
        upper = cp_upper(k_hi, n)
        lower = cp_lower(k_lo, n)
        ver.update(collision_probability=k_hi / n, upper95=upper, lower95=lower,
                   collision_count=k_hi, any_count_exact=e.mc_any_count is not None)
        ver["per_obstacle"] = {name: {"count": c, "fraction": c / n, "upper95": cp_upper(c, n),
                                      "lower95": cp_lower(c, n)}
                               for name, c in zip(e.mc_obstacle_names, counts) if c > 0}
        hit = sorted(((c, name) for name, c in zip(e.mc_obstacle_names, counts) if c > 0), reverse=True)
        hit_txt = (" (" + ", ".join(f"{name}: {c}" for c, name in hit[:5])
                   + (f", {len(hit) - 5} more" if len(hit) > 5 else "") + ")") if hit else ""
        if d > 0:
            reasons.append(("runs_diverged", f"{d} of {n:,} Monte Carlo runs diverged (counted as collisions)"))
        if lower > budget:
            verdict = "UNSAFE"
            reasons.append(("mc_lower_bound_exceeds_budget",
                            f"{k_lo:,} of {n:,} runs collided{hit_txt}: the 95 % lower bound {_pct(lower)} "
                            f"exceeds the budget {_pct(budget)}"))
        elif upper <= budget:
            reasons.append(("mc_upper_bound_within_budget",
                            f"{k_hi:,} of {n:,} runs collided{hit_txt}: the 95 % upper bound {_pct(upper)} "
                            f"is within the budget {_pct(budget)}"))
            if e.tube_clear and d == 0:
                verdict = "SAFE"
        else:
            if k_hi == 0:
                need = runs_needed(budget, 0)
                reasons.append(("mc_too_few_runs",
                                f"no collision in {n:,} runs bounds the probability only by {_pct(upper)} "
                                f"(95 %); {need:,} runs would be needed for the budget {_pct(budget)}"))
            else:
                rate = k_hi / n
                m = _runs_at_rate(rate, budget) if rate < budget else None
                if m is not None:
                    tail = f"at the observed rate about {m:,} runs would be needed to bound it below the budget"
                else:
                    tail = "the estimate is not clearly below the budget, so more runs would not certify it"
                reasons.append(("mc_upper_bound_exceeds_budget",
                                f"{k_hi:,} of {n:,} runs collided{hit_txt} ({_pct(rate)}): the 95 % upper bound "
                                f"{_pct(upper)} exceeds the budget {_pct(budget)} while the lower bound "
                                f"{_pct(lower)} does not; {tail}"))
    for c, (r, u) in e.variance_ratio.items():
        if float(u) > LC_OPTIMISTIC_RATIO:
            lab = e.propagation
            reasons.append(("lc_optimistic", f"{lab} underestimates the {c} variance: MC/{lab} = {float(r):.3g} "
                            f"(95 % upper limit {float(u):.3g} > {LC_OPTIMISTIC_RATIO})"))
    assert verdict in VERDICTS
    return Verdict(verdict, tuple(reasons), ver)


RUNS_AT_RATE_LIMIT = 10 ** 12  # beyond this many runs, "more runs" is no answer


def _runs_at_rate(rate: float, budget: float) -> int | None:
    """Runs n with cp_upper(rate * n, n) <= budget (events growing with n at a fixed rate < budget),
    or None when none up to RUNS_AT_RATE_LIMIT does (a rate at, or within round-off of, the budget:
    3 of 3,000 against 0.1 %)."""
    lo, hi = 1, 2
    while cp_upper(math.ceil(rate * hi), hi) > budget:
        hi *= 2
        if hi > RUNS_AT_RATE_LIMIT:
            return None
    while lo < hi:
        mid = (lo + hi) // 2
        if cp_upper(math.ceil(rate * mid), mid) <= budget:
            hi = mid
        else:
            lo = mid + 1
    return lo


# ---------------------------------------------------------------------------------------------
# Adapters from the stage outputs (plain arrays in, so the verdict does not depend on their types)
# ---------------------------------------------------------------------------------------------


def tube_violations(names, first_t, last_t) -> tuple[TubeViolation, ...]:
    """TubeViolation per obstacle with a finite first violation time, e.g. from ScanResult's
    names, first_violation_t, last_violation_t [s] (NaN = no violation)."""
    first = np.asarray(first_t, float).reshape(-1)
    last = np.asarray(last_t, float).reshape(-1)
    names = list(names)
    if len(names) != len(first) or len(last) != len(first):
        raise ValueError(f"tube_violations: {len(names)} names, {len(first)} first and {len(last)} last times")
    # only the violated obstacles are visited (a city has 100,000 names and a handful of violations)
    return tuple(TubeViolation(str(names[i]), float(first[i]), float(last[i])) for i in np.flatnonzero(np.isfinite(first)))


def variance_ratio(channels, rel_dev, ci_half, t=None, settle_time: float = 0.0,
                   wanted=("x", "y", "z")) -> dict:
    """{channel: (ratio, upper95)} of the MC/LC variance ratio per position channel, e.g. from
    MCvsLC's channels, rel_dev (K+1, C) = MC/LC - 1 and ci_half (K+1, C): the largest upper limit
    1 + rel_dev + ci_half over times >= settle_time (NaNs ignored) and the ratio at that time;
    channels never compared are left out."""
    rel = np.asarray(rel_dev, float)
    ci = np.asarray(ci_half, float)
    use = np.ones(rel.shape[0], bool) if t is None else np.asarray(t, float) >= settle_time - 1e-9
    out = {}
    for c, name in enumerate(channels):
        if name not in wanted:
            continue
        up = np.where(use & np.isfinite(rel[:, c]) & np.isfinite(ci[:, c]), 1.0 + rel[:, c] + ci[:, c], -np.inf)
        if not np.isfinite(up.max(initial=-np.inf)):
            continue
        k = int(np.argmax(up))
        out[str(name)] = (float(1.0 + rel[k, c]), float(up[k]))
    return out
