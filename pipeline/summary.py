"""The run summary: numbers only (summary.json and the MCAP's /sutm/summary).

`summarize(prep, out, mcap_path)` collects what a run produced -- identity, stage timings,
tracking error [m], position sigmas [m], and what the stages put in `out.extra` (Monte Carlo
check, scan per obstacle, replanning, verdict). Formatting for the terminal is `report.py`'s job.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def summarize(prep, out, mcap_path: Path) -> dict:
    """The summary mapping of a run (JSON-ready; no preformatted text)."""
    from .scenario.build import vehicle_radius

    s = prep.scenario
    summary = {
        "scenario": s.name,
        "source": prep.source,
        "vehicle": s.vehicle.type,
        "vehicle_radius_m": vehicle_radius(s),  # buildings grown by it, ground at z = it
        "seed": prep.seed,
        "mcap": str(mcap_path),
        "duration_s": float(prep.grid.t_out[-1]),
        "stage_seconds": {k: float(v) for k, v in out.stage_seconds.items()},
        "figures": {},
    }
    pos = list(prep.model.position_index)
    if out.nominal is not None:
        err = out.nominal.x[:, pos] - out.nominal.ref[:, :3]
        summary["figures"]["nominal_max_tracking_error_m"] = float(np.linalg.norm(err, axis=1).max())
    if out.lc is not None:
        sig = np.sqrt(np.maximum(np.diagonal(out.lc.position_cov, axis1=1, axis2=2), 0.0))
        summary["figures"]["final_position_sigma_m"] = dict(zip("xyz", map(float, sig[-1])))
        summary["figures"]["max_position_sigma_m"] = dict(zip("xyz", map(float, sig.max(axis=0))))
    summary.update(out.extra)
    return summary


def verification_block(v) -> dict:
    """verdict, verdict_reasons ([{code, message}]) and the verification object of one
    `stages.verification.Verification` (JSON-ready)."""
    from sutm.stages.verification import verification_dict

    return {"verdict": v.word,
            "verdict_reasons": [{"code": c, "message": m} for c, m in v.verdict.reasons],
            "verification": verification_dict(v)}


def verification_summary(v, rounds: list[dict], stop_reason: str) -> dict:
    """The summary's verdict fields: the chosen plan's verdict block plus `verification_rounds`
    (how many MC-in-the-loop rounds ran after the first verification, why they stopped, and each
    round's covariance scale, plan and verdict)."""
    d = verification_block(v)
    d["verification_rounds"] = {
        "rounds": len(rounds) - 1, "stop_reason": stop_reason,
        "history": [{"round": r["round"], "covariance_scale": r["covariance_scale"], "verdict": r.get("verdict"),
                     "upper95": (r.get("verification") or {}).get("upper95"),
                     "collision_probability": (r.get("verification") or {}).get("collision_probability"),
                     "mc_runs": (r.get("verification") or {}).get("runs"),
                     "mc_stopped_early": (r.get("verification") or {}).get("stopped_early", ""),
                     "replan_reason": (r.get("replan") or {}).get("reason"),
                     "length_m": (r.get("replan") or {}).get("length_m")} for r in rounds]}
    return d
