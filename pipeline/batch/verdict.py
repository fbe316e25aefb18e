"""Verdict of one screened plan (interim: replaced by the pipeline's verdict rule at merge)."""

from __future__ import annotations

import math

import numpy as np


def _cp_upper(k: int, n: int) -> float:
    from scipy.stats import beta

    return 1.0 if k >= n else float(beta.ppf(0.975, k + 1, n - k))


def plan_verdict(scan, mc, s) -> tuple[str, list[dict], dict | None]:
    budget = 1.0 - float(s.beta)
    if not scan.safe:
        bad = [scan.names[i] for i in np.flatnonzero(np.isfinite(scan.first_violation_t))]
        return "UNSAFE", [{"code": "tube_violated", "message": f"the beta tube enters {', '.join(bad)}"}], None
    reasons = [{"code": "tube_clear", "message": "the beta tube clears every building"}]
    if mc is None:
        reasons.append({"code": "mc_not_run", "message": "no Monte Carlo: the tube alone is not evidence enough"})
        return "UNVERIFIED", reasons, None
    k = int(np.sum(mc.collision_count))  # >= the runs entering any building: conservative
    up = _cp_upper(k, mc.runs)
    ver = {"runs": int(mc.runs), "collisions_upper_count": k, "upper95": up, "budget": budget,
           "diverged_runs": int(mc.n_diverged)}
    if mc.n_diverged:
        reasons.append({"code": "runs_diverged", "message": f"{mc.n_diverged} Monte Carlo runs diverged"})
        return "UNVERIFIED", reasons, ver
    if up <= budget:
        reasons.append({"code": "mc_upper_bound_within_budget", "message": f"95 % upper bound {up:.2e} <= budget {budget:.2e}"})
        return "SAFE", reasons, ver
    need = math.ceil(math.log(0.05) / math.log1p(-budget)) if k == 0 else None
    reasons.append({"code": "mc_too_few_runs" if k == 0 else "mc_upper_bound_exceeds_budget",
                    "message": f"95 % upper bound {up:.2e} > budget {budget:.2e}"
                               + (f"; {need} runs with no collision would certify it" if need else "")})
    return "UNVERIFIED", reasons, ver
