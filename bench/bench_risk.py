"""LC-only risk figure against the Monte Carlo on the bundled scenarios' declared plans.

For each scenario: the Rice-formula whole-flight bound from LC's position-velocity moments, and
the Gaussian per-instant bound (stages/risk.py) on LC's tube, summed over
windows of the gust correlation time L/V (the estimate) and over all checked instants (the union
bound), the same figure computed with the Monte Carlo's own mean and covariance (separates the
Gaussian/window approximation from LC's variance error), and the Monte Carlo's fraction of runs
that ever enter any building with its one-sided 95 % Clopper-Pearson bounds. Rows: the ratios
to the MC fraction (where the MC saw collisions) and the times of the LC figures.
"""

from __future__ import annotations

import time

import numpy as np

from bench.common import median_seconds, prepared, row
from sutm.pipeline.run import tube_and_scan
from sutm.pipeline.scenario import gust_parameters
from sutm.stages.lc import propagate_covariance
from sutm.stages.mc import run_monte_carlo
from sutm.stages.nominal import simulate_nominal
from sutm.stages.risk import (cp_lower, cp_upper, decorrelation_window, lc_risk, obstacle_halfspaces,
                              rice_entry_bound, velocity_moments)

SCENARIOS = ("city.yaml", "paper_quadrotor.yaml", "paper_fixedwing.yaml", "paper_three_obstacles.yaml")


def _airspeed(prep, nom) -> float:
    s = prep.scenario
    if s.vehicle.type == "quadrotor":
        v = nom.x[:, 3:6] - np.asarray(s.wind.mean, float)
        return float(np.linalg.norm(v, axis=1).mean())
    return float(nom.x[:, prep.model.state_names.index("V")].mean())


def rice_inputs(prep, nom, lc, idx):
    """(vel_mean, cov_pv, cov_vv) at output indices idx: the position rows of the model Jacobian
    map LC's P to the velocity moments; the mean velocity is the nominal's (central differences)."""
    J = np.array([prep.model.jacobians(nom.x[i], nom.ref[i], prep.params)[0][:3] for i in idx])
    pos = nom.x[:, list(prep.model.position_index)]
    vel = np.gradient(pos, nom.t, axis=0)[idx]
    cpv, cvv = velocity_moments(lc.P[idx], J, prep.model.position_index)
    return vel, cpv, cvv


def compare(name: str, runs: int) -> dict:
    """LC figure vs MC on one scenario's declared plan (dict of plain numbers)."""
    prep = prepared(name)
    nom = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    lc = propagate_covariance(prep.model, prep.params, nom, prep.P0)
    tube, _ = tube_and_scan(prep, nom, lc)
    _, L = gust_parameters(prep.scenario)
    w = decorrelation_window(L, _airspeed(prep, nom))
    hs = obstacle_halfspaces(prep.obstacles.prisms)
    names = prep.obstacles.names
    risk = lc_risk(tube.t, tube.center, tube.cov, hs, w, names)
    t_lc = median_seconds(lambda: lc_risk(tube.t, tube.center, tube.cov, hs, w, names), 5)
    vel, cpv, cvv = rice_inputs(prep, nom, lc, tube.index)
    rice = rice_entry_bound(tube.t, tube.center, tube.cov, vel, cpv, cvv, hs, names)
    t_rice = median_seconds(lambda: rice_entry_bound(tube.t, tube.center, tube.cov, vel, cpv, cvv, hs, names), 3)
    mc = run_monte_carlo(prep.model, prep.params, nom, prep.P0, prep.obstacles, runs, prep.seed, 0)
    idx = tube.index
    risk_mc = lc_risk(tube.t, mc.position_mean[idx], mc.position_cov[idx], hs, w, names)
    k = int(mc.collision_count.max(initial=0))  # any-building count: >= max, <= sum per building
    k_sum = int(min(mc.collision_count.sum(), runs))
    return {"scenario": name, "runs": runs, "window_s": w, "lc_windowed": risk.any_windowed,
            "lc_union_instants": risk.any_union_instants,
            "lc_rice": rice.any, "rice_seconds": t_rice, "mcgauss_windowed": risk_mc.any_windowed,
            "mc_fraction_max_building": k / runs, "mc_lower95": cp_lower(k, runs),
            "mc_upper95": cp_upper(k_sum, runs), "lc_seconds": t_lc, "n_checked": len(tube.t),
            "n_obstacles": len(names)}


def run(quick: bool = False) -> list[dict]:
    runs = 2000 if quick else 10000
    rows = []
    for name in SCENARIOS:
        t0 = time.perf_counter()
        d = compare(name, runs)
        tag = name.removesuffix(".yaml")
        rows.append(row(f"risk {tag}: LC windowed figure", d["lc_windowed"], "prob", **d))
        rows.append(row(f"risk {tag}: LC Rice bound", d["lc_rice"], "prob", **d))
        if d["mc_fraction_max_building"] > 0:
            rows.append(row(f"risk {tag}: Rice bound / MC fraction", d["lc_rice"] / d["mc_fraction_max_building"],
                            "ratio", ">= 1, >= MC lower95", d["lc_rice"] >= d["mc_lower95"]))
            ratio = d["lc_windowed"] / d["mc_fraction_max_building"]
            rows.append(row(f"risk {tag}: windowed figure / MC fraction", ratio, "ratio",
                            "estimate, not a bound"))
            rows.append(row(f"risk {tag}: MC-covariance figure / MC fraction",
                            d["mcgauss_windowed"] / d["mc_fraction_max_building"], "ratio"))
        else:
            rows.append(row(f"risk {tag}: MC 95 % upper bound (no collisions)", d["mc_upper95"], "prob"))
        rows.append(row(f"risk {tag}: Rice bound time", d["rice_seconds"] * 1e3, "ms"))
        rows.append(row(f"risk {tag}: LC figure time", d["lc_seconds"] * 1e3, "ms", "<= 10 ms",
                        d["lc_seconds"] <= 0.01, wall_s=time.perf_counter() - t0))
    return rows
