"""What each stage writes into the run's MCAP file (topics, Foxglove scene); the topic names and the
`/sutm/*` JSON schemas are the contract in `pipeline/runfile.py` (format version 3).

Time series are written as arrays, a block of up to BLOCK samples per message (log time = the
block's first t), not one message per sample: readers concatenate the blocks in log-time order.
Data topics (JSON, schema names `sutm.*`):
  /sutm/scenario      once: name, source path, seed, YAML text, model state names and units
  /sutm/nominal       blocks: t (k,) [s], state (k, n), desired (k, 9: r_des [m], r_des' [m/s], r_des'' [m/s^2])
  /sutm/lc            blocks: t, P_upper (k, n(n+1)/2: upper triangle of P row by row, state units^2),
                      position_sigma (k, 3) [m]
  /sutm/mc/stats      blocks: t, mean (k, n), cov_upper (k, n(n+1)/2), position_sigma (k, 3) [m],
                      var_se (k, n): MC moments
  /sutm/mc/samples    once: t (K',), positions (S, K', 3) [m] of the kept sample runs at the output
                      times, thinned like /tf on long flights (K' <= FOXGLOVE_MAX_STEPS; the
                      statistics of all runs are /sutm/mc/stats at every output time)
  /sutm/mc/summary    once: runs, seed, per-channel deviation from LC with CI, collision fractions
                      (above LARGE_CITY buildings only those some run entered)
  /sutm/tube          blocks of checked times: t, center (k, 3) [m], semi_axes (k, 3) [m],
                      quat_wxyz (k, 4), cov (k, 9) [m^2], violating (k,) (against any obstacle)
  /sutm/scan          once: c2, beta, safe, per obstacle name, min_ratio (c*^2/c^2), clearance [m],
                      clearance_t, first/last violation time [s] (null if none): only the obstacles
                      near the tube (`ScanResult.near`, within 150 m; every bundled scenario's all)
  /sutm/replan/iteration  per outer iteration m: buffers [m], path (P,2), cost [m], tree edges
                      (E,2,2), tube center/semi_axes/quat, clearance [m]
  /sutm/replan/result once: final waypoints (P,3), length [m], verdict, iterations, stop reason
  /sutm/nominal_final, /sutm/tube_final, /sutm/scan_final: the repaired plan, as above
  /scene/tube_final, /scene/paths_final: its scene
  /sutm/verification  per verification round r (log time r s): covariance scale, the round's repaired
                      plan, verdict, verdict_reasons, verification (MC of the plan the verdict is
                      about: any-building / per-building probabilities with Clopper-Pearson 95 %
                      bounds, diverged runs, MC/LC variance ratio, LC Rice bound); then one message
                      with final: true (the run's verdict and the rounds' history)
  /sutm/summary       once at the end: the run summary (also summary.json)
Planner clock: outer iterations are not events of the flight. /sutm/replan/iteration and the
/scene/replan* topics carry log time 0 (shown from the start of the flight timeline); their
order is the iteration number m (a field, and the topic name /scene/replan/mNN). /sutm/replan/result
is logged at the end of the flight.
Scene topics (Foxglove schemas, frame "world", z up):
  /scene/obstacles    foxglove.SceneUpdate: buildings (triangles; above LARGE_CITY = 2,000 buildings
                      only those near a scanned plan, `ScanResult.near`), tinted by the verdict's plan
                      (violated red; violated only by the declared plan orange), with metadata:
                      name, verdict, clearance [m], min_ratio, first/last violation [s] of the
                      plan the verdict is about, the declared plan's when it was replanned, and
                      the Monte Carlo collision fraction
  /scene/paths        foxglove.SceneUpdate: desired and nominal trajectories (line strips)
  /scene/tube         foxglove.SceneUpdate: beta-ellipsoids (spheres; violating ones red)
  /scene/mc_samples   foxglove.SceneUpdate: kept Monte Carlo sample trajectories (thinned like /tf)
  /scene/replan/mNN   foxglove.SceneUpdate of outer iteration NN: RRT tree (line list), best
                      path, the obstacles it buffered (buffer > 0); /scene/replan: the last iteration's
  /scene/ellipsoid    foxglove.SceneUpdate per checked time of the verdict's plan: one entity
                      "ellipsoid/current" (replaced at every time), the current beta-ellipsoid
  /tf                 foxglove.FrameTransform world -> "vehicle" along the nominal of the plan the
                      verdict is about (the replanned plan when there is one), and, when it was
                      replanned, world -> "vehicle_declared" along the declared plan's nominal
  /vehicle/pose       foxglove.PoseInFrame of "vehicle"
/tf, /vehicle/pose and /scene/ellipsoid are per output (checked) time, thinned on long flights to at
most FOXGLOVE_MAX_STEPS messages per frame and topic (the last time always kept; Foxglove
interpolates transforms); the full-resolution data are on the /sutm/* topics.
"""

from __future__ import annotations

import math

import numpy as np

from . import foxglove as fg
from .mcap_io import RunWriter

# schemas of the sutm.* names come from the run-file contract (runfile.SCHEMAS) via RunWriter

BLOCK = 1000                 # samples per message of a time series
LARGE_CITY = 2000            # above this many buildings, per-building scene entities only near the flight
FOXGLOVE_MAX_STEPS = 3000    # per-time Foxglove messages per frame and topic, at most

BUILDING_RGBA = (0.55, 0.58, 0.63, 1.0)
VIOLATED_RGBA = (0.85, 0.25, 0.25, 1.0)
DECLARED_VIOLATED_RGBA = (0.95, 0.6, 0.2, 1.0)
DESIRED_RGBA = (0.2, 0.4, 1.0, 1.0)
NOMINAL_RGBA = (0.1, 0.75, 0.3, 1.0)
TUBE_RGBA = (0.95, 0.65, 0.1, 0.25)
VIOLATION_RGBA = (0.9, 0.1, 0.1, 0.6)
CURRENT_RGBA = (0.2, 0.8, 0.95, 0.45)
SAMPLE_RGBA = (0.6, 0.6, 0.9, 0.5)
BUFFER_RGBA = (0.9, 0.3, 0.3, 0.25)
TREE_RGBA = (0.3, 0.3, 0.3, 0.6)
REPAIRED_RGBA = (0.95, 0.2, 0.8, 1.0)


def _blocks(w: RunWriter, topic: str, schema: str, t: np.ndarray, **series) -> None:
    """A time series as messages of up to BLOCK samples: {"t": t[a:b], name: array[a:b], ...}."""
    t = np.asarray(t, dtype=float)
    for a in range(0, max(len(t), 1), BLOCK):
        msg = {"t": t[a:a + BLOCK]}
        for k, v in series.items():
            msg[k] = v[a:a + BLOCK]
        w.write(topic, float(t[a]) if len(t) else 0.0, msg, schema)


def _upper(m: np.ndarray) -> np.ndarray:
    """(K, n, n) -> (K, n(n+1)/2): the upper triangle row by row."""
    n = m.shape[-1]
    i, j = np.triu_indices(n)
    return m[:, i, j]


def _steps(n: int) -> np.ndarray:
    """Indices of at most FOXGLOVE_MAX_STEPS of n samples, evenly strided, the last always kept."""
    if n <= FOXGLOVE_MAX_STEPS:
        return np.arange(n)
    idx = np.arange(0, n, math.ceil(n / (FOXGLOVE_MAX_STEPS - 1)))
    return np.append(idx, n - 1) if idx[-1] != n - 1 else idx


def obstacles_payload(prep) -> list[dict]:
    return [{"name": p.name, "footprint": p.footprint, "z_min": p.z_min, "z_max": p.z_max,
             "is_box": p.is_box} for p in prep.obstacles.prisms]


def scenario(w: RunWriter, prep) -> None:
    s = prep.scenario
    w.write("/sutm/scenario", 0.0, {
        "name": s.name, "source": prep.source, "seed": prep.seed, "vehicle": s.vehicle.type,
        "yaml": prep.yaml_text, "state_names": list(prep.model.state_names),
        "state_units": list(prep.model.state_units), "position_index": list(prep.model.position_index),
        "obstacles": obstacles_payload(prep), "beta": s.beta,
    }, "sutm.Scenario")
    w.metadata("scenario", {"name": s.name, "source": prep.source, "seed": prep.seed,
                            "vehicle": s.vehicle.type})
    w.attachment("scenario.yaml", "application/yaml", prep.yaml_text.encode())


def nominal(w: RunWriter, prep, nom, topic: str = "/sutm/nominal") -> None:
    _blocks(w, topic, "sutm.NominalSeries", nom.t, state=nom.x, desired=nom.ref)


def lc(w: RunWriter, prep, lcr) -> None:
    sig = np.sqrt(np.maximum(np.diagonal(lcr.position_cov, axis1=1, axis2=2), 0.0))
    _blocks(w, "/sutm/lc", "sutm.CovarianceSeries", lcr.t, P_upper=_upper(lcr.P), position_sigma=sig)


def scene_static(w: RunWriter, prep, nom) -> None:
    """The declared plan's paths (the buildings come with the verdict, `flight_scene`)."""
    pos = nom.x[:, list(prep.model.position_index)]
    paths = [fg.entity(0.0, "path/desired", lines=[fg.line(nom.ref[:, :3], DESIRED_RGBA)]),
             fg.entity(0.0, "path/nominal", lines=[fg.line(pos, NOMINAL_RGBA)])]
    w.write("/scene/paths", 0.0, fg.scene_update(paths), "foxglove.SceneUpdate")


def summary(w: RunWriter, summ: dict) -> None:
    w.write("/sutm/summary", float(summ.get("duration_s", 0.0)), summ, "sutm.Summary")


def mc(w: RunWriter, prep, mcr, comparison) -> None:
    idx = list(prep.model.position_index)
    sig = np.sqrt(np.maximum(np.diagonal(mcr.cov, axis1=1, axis2=2)[:, idx], 0.0))
    _blocks(w, "/sutm/mc/stats", "sutm.MonteCarloSeries", mcr.t, mean=mcr.mean, cov_upper=_upper(mcr.cov),
            position_sigma=sig, var_se=mcr.var_se)
    k = _steps(mcr.samples_position.shape[1])  # illustrations: thinned on long flights
    w.write("/sutm/mc/samples", 0.0, {"t": mcr.t[k], "positions": mcr.samples_position[:, k]},
            "sutm.MonteCarloSamples")
    w.write("/sutm/mc/summary", float(mcr.t[-1]), mc_summary(mcr, comparison), "sutm.MonteCarloSummary")
    ents = [fg.entity(0.0, f"mc/sample/{i}", lines=[fg.line(sp[k], SAMPLE_RGBA, thickness=1.0)])
            for i, sp in enumerate(mcr.samples_position)]
    w.write("/scene/mc_samples", 0.0, fg.scene_update(ents), "foxglove.SceneUpdate")


def propagation_comparison_payload(prep, methods: dict, plan: str) -> dict:
    """Both propagations against one Monte Carlo as plain JSON (summary.json and
    /sutm/mc/propagation_comparison): per compared channel (positions, then velocity-like) the
    max over t >= settle_time of |MC var - var| / var [1] of LC (`linear`) and of the sigma point,
    the time [s] and the MC's 95 % half-width there [1], and the excess over that half-width
    (max over t of |dev| - CI) [1]."""
    units = dict(zip(prep.model.state_names, prep.model.state_units))
    pos = [prep.model.state_names[i] for i in prep.model.position_index]
    rows = []
    for i, r in enumerate(methods["table"]):
        row = {"channel": r["channel"], "kind": "position" if r["channel"] in pos else "velocity",
               "unit": units.get(r["channel"], "")}
        for m in ("linear", "sigma_point"):
            c = methods[m]
            use = c.t >= c.settle_time - 1e-9
            ex = (np.abs(c.rel_dev) - c.ci_half)[use, i]
            row[f"{m}_max_abs_rel_dev"] = _num(r[f"{m}_max_abs_rel_dev"])
            row[f"{m}_t_s"] = _num(r[f"{m}_t_s"])
            row[f"{m}_ci95_half"] = _num(r[f"{m}_ci95_half"])
            row[f"{m}_excess_over_ci"] = _num(np.nanmax(ex) if np.isfinite(ex).any() else np.nan)
        rows.append(row)
    return {"plan": plan, "selected": methods["selected"], "settle_time_s": float(methods["linear"].settle_time),
            "runs": int(methods["runs"]),
            "channels": rows}


def _num(v) -> float | None:
    v = float(v)
    return v if np.isfinite(v) else None


def propagation_comparison(w: RunWriter, t: float, payload: dict) -> None:
    """`propagation_comparison_payload` on /sutm/mc/propagation_comparison (log time: the plan's end)."""
    w.write("/sutm/mc/propagation_comparison", float(t), payload, "sutm.PropagationComparison")


def verification(w: RunWriter, t: float, payload: dict) -> None:
    """One verification round (or, with final: true, the run's verdict) on /sutm/verification."""
    w.write("/sutm/verification", float(t), payload, "sutm.Verification")


def mc_summary(mcr, comparison) -> dict:
    return {
        "runs": mcr.runs, "seed": mcr.seed, "dt": mcr.dt, "collision_check": mcr.collision_check,
        "any_collision_count": int(mcr.any_collision_count), "diverged_runs": int(mcr.diverged_runs),
        "divergence_rule": mcr.divergence_rule,
        "channels": [{"channel": ch, "max_abs_rel_dev": float(comparison.max_abs_dev[i]),
                      "t_max": float(comparison.t_max[i]), "ci_half_at_max": float(comparison.ci_at_max[i]),
                      "inside_ci_at_max": bool(comparison.inside_ci_at_max[i]),
                      "fraction_of_times_inside_ci": float(comparison.frac_inside_ci[i])}
                     for i, ch in enumerate(comparison.channels)],
        "collisions": [{"obstacle": name, "count": int(mcr.collision_count[i]),
                        "fraction": float(mcr.collision_fraction[i]),
                        "wilson95": [float(mcr.wilson_low[i]), float(mcr.wilson_high[i])]}
                       for i, name in enumerate(mcr.obstacle_names)
                       if len(mcr.obstacle_names) <= LARGE_CITY or mcr.collision_count[i] > 0],
    }


def _violating(tube, scan) -> np.ndarray:
    """(M,) bool: the checked ellipsoid violates some obstacle (from the scan's pairs, no (M,N) array)."""
    v = getattr(scan, "violating", None)
    if v is not None:
        return np.asarray(v, bool)
    return scan.violation.any(axis=1) if scan.violation.size else np.zeros(len(tube.t), bool)


def _near(scan) -> np.ndarray:
    """Indices of the obstacles the scan has per-obstacle results for (all, for a scan without `near`)."""
    near = getattr(scan, "near", None)
    return np.arange(len(scan.names)) if near is None else np.flatnonzero(near)


def tube_and_scan(w: RunWriter, prep, tube, scan, topic_suffix: str = "", ground=None) -> None:
    violating = _violating(tube, scan)
    _blocks(w, "/sutm/tube" + topic_suffix, "sutm.TubeSeries", tube.t, center=tube.center,
            semi_axes=tube.semi_axes, quat_wxyz=tube.quat_wxyz, cov=tube.cov.reshape(len(tube.t), -1),
            violating=violating)
    w.write("/sutm/scan" + topic_suffix, float(tube.t[-1]), scan_payload(scan, ground), "sutm.ScanResult")
    colors = np.where(violating[:, None], VIOLATION_RGBA, TUBE_RGBA)
    spheres = fg.spheres(tube.center, tube.quat_wxyz, 2.0 * tube.semi_axes, colors)
    w.write("/scene/tube" + topic_suffix, 0.0, fg.scene_update([fg.entity(0.0, "tube", spheres=spheres)]),
            "foxglove.SceneUpdate")


def _ground_level(prep) -> float:
    from .scenario.build import ground_level

    return ground_level(prep.scenario)


def ground_of(tube, desired, level: float = 0.0) -> tuple[float, float] | None:
    """(first, last) checked time [s] at which `tube` reaches below the ground, z = level [m] (the
    vehicle's radius, `scenario.build.ground_level`), within the plan's ground window
    (`tube.ground_violation`, `trajectory.ground_window`), or None."""
    from sutm.stages.trajectory import ground_window
    from sutm.stages.tube import ground_violation

    return ground_violation(tube, ground_window(desired, level))


def scan_payload(scan, ground: tuple[float, float] | None = None) -> dict:
    """The scan of one plan as JSON; `ground` (`ground_of`): the tube also reaches below the
    ground then, so the plan's tube is not safe (`ground_violation_s` [s])."""
    d = {"c2": scan.c2, "safe": bool(scan.safe) and ground is None, "obstacles": [
        {"name": n, "min_ratio": float(scan.min_ratio[i]), "clearance": float(scan.clearance[i]),
         "clearance_t": float(scan.clearance_t[i]),
         "first_violation_t": float(scan.first_violation_t[i]), "last_violation_t": float(scan.last_violation_t[i])}
        for i, n in ((int(i), scan.names[i]) for i in _near(scan))]}
    if ground is not None:
        d["ground_violation_s"] = [float(ground[0]), float(ground[1])]
    return d


def replan(w: RunWriter, prep, result) -> None:
    """Outer iterations at log time 0 (the planner's clock is the iteration number m, not the
    flight's time), then the result and the repaired plan."""
    names = [prep.obstacles.prisms[i].name for i in result.planner_obstacles]
    z = float(prep.scenario.plan.altitude)
    for it in result.iterations:
        msg = {"m": it.m, "altitude": z, "obstacle_names": names,
               "buffers": it.buffers, "buffered_footprints": [np.asarray(f) for f in it.buffered_footprints],
               "path": it.path, "cost": it.cost, "tree_edges": it.tree_edges, "clearance": it.clearance,
               "inner_iterations": it.inner_iterations, "inner_reason": it.inner_reason, "seconds": it.seconds}
        if it.tube is not None and it.scan is not None:
            tb = it.tube
            msg["tube"] = {"t": tb.t, "center": tb.center, "semi_axes": tb.semi_axes, "quat_wxyz": tb.quat_wxyz,
                           "violating": _violating(tb, it.scan)}
            msg["safe"] = bool(it.scan.safe)
        w.write("/sutm/replan/iteration", 0.0, msg, "sutm.ReplanIteration")
        edges = np.asarray(it.tree_edges).reshape(-1, 2)
        tree_pts = np.column_stack([edges, np.full(len(edges), z)]) if len(edges) else np.zeros((0, 3))
        ents = [fg.entity(0.0, "replan/tree", fg.metadata(iteration=int(it.m)),
                          lines=[fg.line(tree_pts, TREE_RGBA, 1.0, line_type=2)])]
        if len(it.path):
            ents.append(fg.entity(0.0, "replan/path", fg.metadata(iteration=int(it.m), cost_m=it.cost), lines=[
                fg.line(np.column_stack([it.path, np.full(len(it.path), z)]), REPAIRED_RGBA, 3.0)]))
        # the buffered prisms the planner grew (buffer > 0); a zero buffer is the building itself,
        # already in the scene (the 10 km city's corridor: 1,177 planner obstacles, 1-8 buffered;
        # every obstacle's buffer and clearance are on /sutm/replan/iteration)
        grown = [i for i in range(len(it.buffered_footprints)) if float(it.buffers[i]) > 0.0]
        prisms = [prep.obstacles.prisms[result.planner_obstacles[i]] for i in grown]
        tris = fg.prisms_triangles([(it.buffered_footprints[i], pr.z_min, pr.z_max) for i, pr in zip(grown, prisms)],
                                   [BUFFER_RGBA] * len(prisms))  # one encoding pass per iteration
        for i, pr, tri in zip(grown, prisms, tris):
            ents.append(fg.entity(0.0, f"replan/buffer/{pr.name}",
                                  fg.metadata(name=pr.name, buffer_m=float(it.buffers[i]),
                                              clearance_m=float(it.clearance[i])),
                                  triangles=[tri]))
        update = fg.scene_update(ents)
        w.write(f"/scene/replan/m{int(it.m):02d}", 0.0, update, "foxglove.SceneUpdate")
        if it is result.iterations[-1]:
            w.write("/scene/replan", 0.0, update, "foxglove.SceneUpdate")
    res = {"reason": result.reason, "safe": result.safe, "length": result.length,
           "iterations": len(result.iterations), "seconds": result.seconds,
           "planner_obstacles": [prep.obstacles.prisms[i].name for i in result.planner_obstacles]}
    if result.final is not None:
        f = result.final
        res["waypoints"] = f.waypoints
        res["verdict"] = "SAFE" if result.safe else "UNSAFE"
        nominal(w, prep, f.nominal, "/sutm/nominal_final")
        tube_and_scan(w, prep, f.tube, f.scan, topic_suffix="_final", ground=ground_of(f.tube, f.desired, _ground_level(prep)))
        pos = f.nominal.x[:, list(prep.model.position_index)]
        w.write("/scene/paths_final", 0.0, fg.scene_update(
            [fg.entity(0.0, "path/repaired", lines=[fg.line(pos, REPAIRED_RGBA, 3.0)])]), "foxglove.SceneUpdate")
    end = float(result.final.nominal.t[-1]) if result.final is not None else 0.0
    w.write("/sutm/replan/result", end, res, "sutm.ReplanResult")


# --- the scene of the plan the verdict is about --------------------------------------------------

def verdict_plan(out):
    """(nominal, tube, scan) of the plan the verdict is about: the replanned one when there is one."""
    rp = getattr(out, "replan", None)
    if rp is not None and getattr(rp, "final", None) is not None:
        return rp.final.nominal, rp.final.tube, rp.final.scan
    return out.nominal, out.tube, out.scan


def _stamps(t: np.ndarray) -> list[bytes]:
    ns = np.rint(np.asarray(t, dtype=float) * 1e9).astype(np.int64)
    sec, nsec = np.divmod(ns, 1_000_000_000)
    return [b'{"sec":%d,"nsec":%d}' % qr for qr in zip(sec.tolist(), nsec.tolist())]


_TF = (b'{"timestamp":%b,"parent_frame_id":"world","child_frame_id":"%b","translation":{"x":%b,"y":%b,"z":%b},'
       b'"rotation":{"x":0.0,"y":0.0,"z":0.0,"w":1.0}}')
_POSE = (b'{"timestamp":%b,"frame_id":"world","pose":{"position":{"x":%b,"y":%b,"z":%b},'
         b'"orientation":{"x":0.0,"y":0.0,"z":0.0,"w":1.0}}}')


def _frame(w: RunWriter, prep, nom, child: str, pose_topic: bool) -> None:
    """/tf world -> child (and /vehicle/pose) along a nominal, encoded by template per step."""
    k = _steps(len(nom.t))
    t = nom.t[k]
    pos = nom.x[k][:, list(prep.model.position_index)]
    name = child.encode()
    for tk, stamp, xyz in zip(t.tolist(), _stamps(t), fg.rows_json(pos)):
        x, y, z = xyz.split(b",")
        w.write("/tf", tk, _TF % (stamp, name, x, y, z), "foxglove.FrameTransform")
        if pose_topic:
            w.write("/vehicle/pose", tk, _POSE % (stamp, x, y, z), "foxglove.PoseInFrame")


_ELLIPSOID = (b'{"deletions":[],"entities":[{"timestamp":%b,"frame_id":"world","id":"ellipsoid/current",'
              b'"lifetime":{"sec":0,"nsec":0},"frame_locked":false,"metadata":[{"key":"t_s","value":"%b"},'
              b'{"key":"violating","value":"%b"}],"arrows":[],"cubes":[],"spheres":[%b],"cylinders":[],'
              b'"lines":[],"triangles":[],"texts":[],"models":[]}]}')


def _current_ellipsoid(w: RunWriter, tube, scan) -> None:
    """/scene/ellipsoid: one entity "ellipsoid/current", replaced at every (thinned) checked time."""
    k = _steps(len(tube.t))
    viol = _violating(tube, scan)[k]
    t = tube.t[k]
    colors = np.where(viol[:, None], VIOLATION_RGBA, CURRENT_RGBA)
    items = fg.sphere_items(tube.center[k], tube.quat_wxyz[k], 2.0 * tube.semi_axes[k], colors)
    for tk, stamp, ts, v, sphere in zip(t.tolist(), _stamps(t), fg.rows_json(t[:, None]), viol.tolist(), items):
        w.write("/scene/ellipsoid", tk, _ELLIPSOID % (stamp, ts, b"true" if v else b"false", sphere),
                "foxglove.SceneUpdate")


def _scan_meta(scan, prefix: str) -> dict[str, dict]:
    """Per obstacle name: metadata pairs of one plan's scan."""
    out = {}
    for i in _near(scan).tolist():
        n = scan.names[i]
        fv, lv = float(scan.first_violation_t[i]), float(scan.last_violation_t[i])
        d = {f"{prefix}verdict": "violated" if math.isfinite(fv) else "clear",
             f"{prefix}clearance_m": float(scan.clearance[i]), f"{prefix}min_ratio": float(scan.min_ratio[i])}
        if math.isfinite(fv):
            d[f"{prefix}first_violation_s"] = fv
            d[f"{prefix}last_violation_s"] = lv
        out[n] = d
    return out


def obstacles_scene(w: RunWriter, prep, out) -> None:
    """/scene/obstacles: buildings tinted and annotated with the verdict's plan (and the declared one)."""
    _, _, scan = verdict_plan(out)
    replanned = scan is not out.scan
    meta = _scan_meta(scan, "") if scan is not None else {}
    declared = _scan_meta(out.scan, "declared_") if replanned and out.scan is not None else {}
    mc = getattr(out, "mc", None)
    frac = ({n: float(f) for n, f in zip(mc.obstacle_names, mc.collision_fraction)} if mc is not None else {})
    ents, colors = [], []
    prisms = prep.obstacles.prisms
    if len(prisms) > LARGE_CITY:  # only the buildings near a scanned plan (the viewer reads /sutm/scenario)
        keep = np.zeros(len(prisms), bool)
        for sc in (scan, out.scan):
            if sc is not None:
                keep[_near(sc)] = True
        prisms = tuple(prisms[i] for i in np.flatnonzero(keep))
    for p in prisms:
        m, dm = meta.get(p.name, {}), declared.get(p.name, {})
        colors.append(VIOLATED_RGBA if m.get("verdict") == "violated" else
                      DECLARED_VIOLATED_RGBA if dm.get("declared_verdict") == "violated" else BUILDING_RGBA)
        pairs = {"name": p.name, "z_min_m": float(p.z_min), "z_max_m": float(p.z_max), **m, **dm}
        if p.name in frac:
            pairs["mc_collision_fraction"] = frac[p.name]
        ents.append(fg.entity(0.0, f"building/{p.name}", fg.metadata(**pairs)))
    tris = fg.prisms_triangles([(p.footprint, p.z_min, p.z_max) for p in prisms], colors)
    for e, tri in zip(ents, tris):
        e["triangles"] = [tri]
    w.write("/scene/obstacles", 0.0, fg.scene_update(ents), "foxglove.SceneUpdate")


def flight_scene(w: RunWriter, prep, out) -> None:
    """After the last stage (or a fault): buildings with metadata, the vehicle frames and the
    current ellipsoid, all of the plan the verdict is about (see the module docstring)."""
    obstacles_scene(w, prep, out)
    nom, tube, scan = verdict_plan(out)
    if nom is None:
        return
    _frame(w, prep, nom, "vehicle", pose_topic=True)
    if nom is not out.nominal:
        _frame(w, prep, out.nominal, "vehicle_declared", pose_topic=False)
    if tube is not None and scan is not None:
        _current_ellipsoid(w, tube, scan)
