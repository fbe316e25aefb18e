"""What each stage writes into the run's MCAP file (topics, Foxglove scene); the topic names and the
`/sutm/*` JSON schemas are the contract in `pipeline/runfile.py`.

Data topics (JSON, schema names `sutm.*`), one message per output time step unless noted:
  /sutm/scenario      once: name, source path, seed, YAML text, model state names and units
  /sutm/nominal       t [s], state (n), desired (9: r_des [m], r_des' [m/s], r_des'' [m/s^2])
  /sutm/lc            t [s], P (n*n row-major, state units^2), position_sigma (3) [m]
  /sutm/mc/stats      t [s], mean (n), cov (n*n), position_sigma (3) [m], var_se (n): MC moments
  /sutm/mc/samples    once: t (K+1,), positions (S, K+1, 3) [m] of the kept sample runs
  /sutm/mc/summary    once: runs, seed, per-channel deviation from LC with CI, collision fractions
  /sutm/tube          per checked time: t, center (3) [m], semi_axes (3) [m], quat_wxyz (4),
                      cov (9) [m^2], violating (bool, against any obstacle)
  /sutm/scan          once: c2, beta, safe, per obstacle name, min_ratio (c*^2/c^2), clearance [m],
                      clearance_t, first/last violation time [s] (null if none)
  /sutm/replan/iteration  per outer iteration m (log time m seconds): buffers [m], path (P,2),
                      cost [m], tree edges (E,2,2), tube center/semi_axes/quat, clearance [m]
  /sutm/replan/result once: final waypoints (P,3), length [m], verdict, iterations, stop reason
  /sutm/nominal_final, /sutm/tube_final, /sutm/scan_final: the repaired plan, as above
  /scene/tube_final, /scene/paths_final: its scene
  /sutm/summary       once at the end: the run summary (also summary.json)
Scene topics (Foxglove schemas, frame "world", z up):
  /scene/obstacles    foxglove.SceneUpdate: buildings (triangles)
  /scene/paths        foxglove.SceneUpdate: desired and nominal trajectories (line strips)
  /scene/tube         foxglove.SceneUpdate: beta-ellipsoids (spheres; violating ones red)
  /scene/mc_samples   foxglove.SceneUpdate: kept Monte Carlo sample trajectories
  /scene/replan       foxglove.SceneUpdate per outer iteration: RRT tree (line list), best path,
                      buffered obstacles
  /tf                 foxglove.FrameTransform world -> vehicle along the nominal
  /vehicle/pose       foxglove.PoseInFrame of the nominal vehicle
"""

from __future__ import annotations

import numpy as np

from . import foxglove as fg
from .mcap_io import RunWriter

# schemas of the sutm.* names come from the run-file contract (runfile.SCHEMAS) via RunWriter

BUILDING_RGBA = (0.55, 0.58, 0.63, 1.0)
DESIRED_RGBA = (0.2, 0.4, 1.0, 1.0)
NOMINAL_RGBA = (0.1, 0.75, 0.3, 1.0)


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


def nominal(w: RunWriter, prep, nom) -> None:
    for t, x, ref in zip(nom.t, nom.x, nom.ref):
        w.write("/sutm/nominal", float(t), {"t": float(t), "state": x, "desired": ref},
                "sutm.NominalSample")
    pos = nom.x[:, list(prep.model.position_index)]
    for t, p in zip(nom.t, pos):
        tr = {"timestamp": fg.time_msg(t), "parent_frame_id": fg.WORLD, "child_frame_id": "vehicle",
              "translation": fg.vec(p), "rotation": fg.quat_wxyz((1, 0, 0, 0))}
        w.write("/tf", float(t), tr, "foxglove.FrameTransform")
        w.write("/vehicle/pose", float(t), {"timestamp": fg.time_msg(t), "frame_id": fg.WORLD,
                                            "pose": fg.pose(p)}, "foxglove.PoseInFrame")


def lc(w: RunWriter, prep, lcr) -> None:
    sig = np.sqrt(np.maximum(np.diagonal(lcr.position_cov, axis1=1, axis2=2), 0.0))
    for t, P, s in zip(lcr.t, lcr.P, sig):
        w.write("/sutm/lc", float(t), {"t": float(t), "P": P.ravel(), "position_sigma": s},
                "sutm.CovarianceSample")


def scene_static(w: RunWriter, prep, nom) -> None:
    ents = [fg.entity(0.0, f"building/{p.name}",
                      triangles=[fg.prism_triangles(p.footprint, p.z_min, p.z_max, BUILDING_RGBA)])
            for p in prep.obstacles.prisms]
    w.write("/scene/obstacles", 0.0, fg.scene_update(ents), "foxglove.SceneUpdate")
    pos = nom.x[:, list(prep.model.position_index)]
    paths = [fg.entity(0.0, "path/desired", lines=[fg.line(nom.ref[:, :3], DESIRED_RGBA)]),
             fg.entity(0.0, "path/nominal", lines=[fg.line(pos, NOMINAL_RGBA)])]
    w.write("/scene/paths", 0.0, fg.scene_update(paths), "foxglove.SceneUpdate")


def summary(w: RunWriter, summ: dict) -> None:
    w.write("/sutm/summary", float(summ.get("duration_s", 0.0)), summ, "sutm.Summary")


TUBE_RGBA = (0.95, 0.65, 0.1, 0.25)
VIOLATION_RGBA = (0.9, 0.1, 0.1, 0.6)
SAMPLE_RGBA = (0.6, 0.6, 0.9, 0.5)


def mc(w: RunWriter, prep, mcr, comparison) -> None:
    idx = list(prep.model.position_index)
    for k, t in enumerate(mcr.t):
        cov = mcr.cov[k]
        w.write("/sutm/mc/stats", float(t), {
            "t": float(t), "mean": mcr.mean[k], "cov": cov.ravel(),
            "position_sigma": np.sqrt(np.maximum(np.diagonal(cov)[idx], 0.0)), "var_se": mcr.var_se[k]},
            "sutm.MonteCarloSample")
    w.write("/sutm/mc/samples", 0.0, {"t": mcr.t, "positions": mcr.samples_position}, "sutm.MonteCarloSamples")
    w.write("/sutm/mc/summary", float(mcr.t[-1]), mc_summary(mcr, comparison), "sutm.MonteCarloSummary")
    ents = [fg.entity(0.0, f"mc/sample/{i}", lines=[fg.line(sp, SAMPLE_RGBA, thickness=1.0)])
            for i, sp in enumerate(mcr.samples_position)]
    w.write("/scene/mc_samples", 0.0, fg.scene_update(ents), "foxglove.SceneUpdate")


def mc_summary(mcr, comparison) -> dict:
    return {
        "runs": mcr.runs, "seed": mcr.seed, "dt": mcr.dt, "collision_check": mcr.collision_check,
        "channels": [{"channel": ch, "max_abs_rel_dev": float(comparison.max_abs_dev[i]),
                      "t_max": float(comparison.t_max[i]), "ci_half_at_max": float(comparison.ci_at_max[i]),
                      "inside_ci_at_max": bool(comparison.inside_ci_at_max[i]),
                      "fraction_of_times_inside_ci": float(comparison.frac_inside_ci[i])}
                     for i, ch in enumerate(comparison.channels)],
        "collisions": [{"obstacle": name, "count": int(mcr.collision_count[i]),
                        "fraction": float(mcr.collision_fraction[i]),
                        "wilson95": [float(mcr.wilson_low[i]), float(mcr.wilson_high[i])]}
                       for i, name in enumerate(mcr.obstacle_names)],
    }


def tube_and_scan(w: RunWriter, prep, tube, scan, topic_suffix: str = "") -> None:
    violating = scan.violation.any(axis=1) if scan.violation.size else np.zeros(len(tube.t), bool)
    for k, t in enumerate(tube.t):
        w.write("/sutm/tube" + topic_suffix, float(t), {
            "t": float(t), "center": tube.center[k], "semi_axes": tube.semi_axes[k], "quat_wxyz": tube.quat_wxyz[k],
            "cov": tube.cov[k].ravel(), "violating": bool(violating[k])}, "sutm.TubeSample")
    w.write("/sutm/scan" + topic_suffix, float(tube.t[-1]), scan_payload(scan), "sutm.ScanResult")
    spheres = [{"pose": fg.pose(tube.center[k], tube.quat_wxyz[k]),
                "size": fg.vec(2.0 * tube.semi_axes[k]),
                "color": fg.color(*(VIOLATION_RGBA if violating[k] else TUBE_RGBA))} for k in range(len(tube.t))]
    w.write("/scene/tube" + topic_suffix, 0.0, fg.scene_update([fg.entity(0.0, "tube", spheres=spheres)]),
            "foxglove.SceneUpdate")


def scan_payload(scan) -> dict:
    return {"c2": scan.c2, "safe": bool(scan.safe), "obstacles": [
        {"name": n, "min_ratio": float(scan.min_ratio[i]), "clearance": float(scan.clearance[i]),
         "clearance_t": float(scan.clearance_t[i]),
         "first_violation_t": float(scan.first_violation_t[i]), "last_violation_t": float(scan.last_violation_t[i])}
        for i, n in enumerate(scan.names)]}


BUFFER_RGBA = (0.9, 0.3, 0.3, 0.25)
TREE_RGBA = (0.3, 0.3, 0.3, 0.6)
REPAIRED_RGBA = (0.95, 0.2, 0.8, 1.0)


def replan(w: RunWriter, prep, result) -> None:
    names = [prep.obstacles.prisms[i].name for i in result.planner_obstacles]
    for it in result.iterations:
        msg = {"m": it.m, "altitude": float(prep.scenario.plan.altitude), "obstacle_names": names,
               "buffers": it.buffers, "buffered_footprints": [np.asarray(f) for f in it.buffered_footprints],
               "path": it.path, "cost": it.cost, "tree_edges": it.tree_edges, "clearance": it.clearance,
               "inner_iterations": it.inner_iterations, "inner_reason": it.inner_reason, "seconds": it.seconds}
        if it.check is not None:
            tb = it.check.tube
            viol = it.check.scan.violation.any(axis=1) if it.check.scan.violation.size else np.zeros(len(tb.t), bool)
            msg["tube"] = {"t": tb.t, "center": tb.center, "semi_axes": tb.semi_axes, "quat_wxyz": tb.quat_wxyz,
                           "violating": viol}
            msg["safe"] = bool(it.check.scan.safe)
        w.write("/sutm/replan/iteration", float(it.m), msg, "sutm.ReplanIteration")
        z = float(prep.scenario.plan.altitude)
        edges = np.asarray(it.tree_edges).reshape(-1, 2)
        tree_pts = np.column_stack([edges, np.full(len(edges), z)]) if len(edges) else np.zeros((0, 3))
        ents = [fg.entity(float(it.m), "replan/tree", lines=[fg.line(tree_pts, TREE_RGBA, 1.0, line_type=2)])]
        if len(it.path):
            ents.append(fg.entity(float(it.m), "replan/path", lines=[
                fg.line(np.column_stack([it.path, np.full(len(it.path), z)]), REPAIRED_RGBA, 3.0)]))
        for i, fp in enumerate(it.buffered_footprints):
            pr = prep.obstacles.prisms[result.planner_obstacles[i]]
            ents.append(fg.entity(float(it.m), f"replan/buffer/{pr.name}", triangles=[
                fg.prism_triangles(np.asarray(fp), pr.z_min, pr.z_max, BUFFER_RGBA)]))
        w.write("/scene/replan", float(it.m), fg.scene_update(ents), "foxglove.SceneUpdate")
    res = {"reason": result.reason, "safe": result.safe, "length": result.length,
           "iterations": len(result.iterations), "seconds": result.seconds,
           "planner_obstacles": [prep.obstacles.prisms[i].name for i in result.planner_obstacles]}
    if result.final is not None:
        f = result.final
        res["waypoints"] = f.waypoints
        res["verdict"] = "SAFE" if result.safe else "UNSAFE"
        for t, x, ref in zip(f.nominal.t, f.nominal.x, f.nominal.ref):
            w.write("/sutm/nominal_final", float(t), {"t": float(t), "state": x, "desired": ref},
                    "sutm.NominalSample")
        tube_and_scan(w, prep, f.tube, f.scan, topic_suffix="_final")
        pos = f.nominal.x[:, list(prep.model.position_index)]
        w.write("/scene/paths_final", 0.0, fg.scene_update(
            [fg.entity(0.0, "path/repaired", lines=[fg.line(pos, REPAIRED_RGBA, 3.0)])]), "foxglove.SceneUpdate")
    w.write("/sutm/replan/result", float(len(result.iterations)), res, "sutm.ReplanResult")
