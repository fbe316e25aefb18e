"""Operational-intent benchmark (issue 16).

1. Figure of merit: total horizontal area of the F3548 volumes sutm builds for the bundled
   geodetic_city flight (declared plan, beta = 0.999, 1 m margin) against the fixed corridor
   that openutm flight-blender's example generator uses, the path buffered by 0.0005 deg
   (~55 m radius; here exactly 55 m in the local frame). Both the sum over volumes (overlaps
   counted twice) and the union are reported; the ratio union / corridor is the figure.
   Also: the Monte Carlo containment (2,000 runs, every output time) and the build time.
2. Deconfliction of many intents: copies of that intent translated at random over a 20 km
   square and shifted at random within one hour; find_conflicts (STRtree + filters + exact ENU
   intersection) over all of them.
"""

from __future__ import annotations

import copy
import datetime as dt
import time

import numpy as np
import shapely

from bench.common import median_seconds, prepared, row


def _flight():
    from sutm.pipeline.run import tube_and_scan
    from sutm.stages.lc import propagate_covariance
    from sutm.stages.nominal import simulate_nominal

    prep = prepared("geodetic_city.yaml")
    nominal = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
    tube, _ = tube_and_scan(prep, nominal, lc)
    return prep, nominal, tube


def _local_polys(frame, intent):
    out = []
    for v in intent["volumes"]:
        lat = np.array([p["lat"] for p in v["volume"]["outline_polygon"]["vertices"]])
        lng = np.array([p["lng"] for p in v["volume"]["outline_polygon"]["vertices"]])
        out.append(shapely.Polygon(frame.to_enu(lat, lng)[:, :2]))
    return out


def _shifted(intent, dlat, dlng, dt_s):
    d = copy.deepcopy(intent)
    from sutm.pipeline.utm.intent import parse_rfc3339, rfc3339

    for v in d["volumes"]:
        for p in v["volume"]["outline_polygon"]["vertices"]:
            p["lat"] += dlat
            p["lng"] += dlng
        for side in ("time_start", "time_end"):
            v[side]["value"] = rfc3339(parse_rfc3339(v[side]["value"]) + dt.timedelta(seconds=dt_s), side == "time_end")
    d["off_nominal_volumes"] = []
    return d


def run(quick: bool = False) -> list[dict]:
    from sutm.pipeline.utm.deconflict import find_conflicts
    from sutm.pipeline.utm.intent import build_intent
    from sutm.pipeline.utm.schema import start_datetime
    from sutm.stages.mc import run_monte_carlo

    out = []
    prep, nominal, tube = _flight()
    s = prep.scenario
    frame = s.origin.frame
    t0 = start_datetime(s.plan.start_time)

    def build():
        return build_intent(tube.t, tube.center, tube.cov, tube.beta, frame, t0)

    intent = build()
    t_build = median_seconds(build, 3 if quick else 10)
    polys = _local_polys(frame, intent)
    area_sum = float(sum(p.area for p in polys))
    area_union = float(shapely.union_all(polys).area)
    corridor = float(shapely.LineString(tube.center[:, :2]).buffer(55.0).area)
    out.append(row("intent horizontal area / 55 m corridor (union)", area_union / corridor, "ratio", "< 1",
                   area_union < corridor, volumes_union_m2=area_union, volumes_sum_m2=area_sum,
                   corridor_55m_m2=corridor, volumes=len(polys),
                   vertices=intent["sutm"]["vertex_count"], sum_ratio=area_sum / corridor))
    out.append(row("intent build (geodetic_city, volumes + off-nominal)", t_build * 1e3, "ms"))

    runs = 500 if quick else 2000
    mc = run_monte_carlo(prep.model, prep.params, nominal, prep.P0, prep.obstacles, runs, 99, runs)
    pos = mc.samples_position
    inside = np.zeros(pos.shape[:2], bool)
    from sutm.pipeline.utm.intent import parse_rfc3339

    for poly, v in zip(polys, intent["volumes"]):
        ta = (parse_rfc3339(v["time_start"]["value"]) - t0).total_seconds()
        tb = (parse_rfc3339(v["time_end"]["value"]) - t0).total_seconds()
        lat = np.array([p["lat"] for p in v["volume"]["outline_polygon"]["vertices"]])
        lng = np.array([p["lng"] for p in v["volume"]["outline_polygon"]["vertices"]])
        z0 = frame.to_enu(lat, lng, np.full(len(lat), v["volume"]["altitude_lower"]["value"]))[:, 2].max()
        z1 = frame.to_enu(lat, lng, np.full(len(lat), v["volume"]["altitude_upper"]["value"]))[:, 2].min()
        k = (mc.t >= ta) & (mc.t <= tb)
        p = pos[:, k]
        inside[:, k] |= shapely.contains_xy(poly, p[..., 0], p[..., 1]) & (p[..., 2] >= z0) & (p[..., 2] <= z1)
    frac = float(inside.mean())
    out.append(row(f"Monte Carlo positions inside a volume in time ({runs} runs x {pos.shape[1]} times)",
                   frac * 100, "%", ">= 99.9 %", frac >= 0.999, runs_fully_inside=float(inside.all(axis=1).mean())))

    rng = np.random.default_rng(0)
    n = 200 if quick else 1000
    intents = [_shifted(intent, rng.uniform(-0.09, 0.09), rng.uniform(-0.13, 0.13), rng.uniform(0, 3600))
               for _ in range(n)]
    t_start = time.perf_counter()
    conflicts = find_conflicts(intents)
    t_dec = time.perf_counter() - t_start
    nv = sum(len(d["volumes"]) for d in intents)
    out.append(row(f"deconflict {n} intents ({nv} volumes, 20 km x 1 h)", t_dec, "s",
                   conflicts=len(conflicts), intent_pairs=len({(c.intent_a, c.intent_b) for c in conflicts}),
                   per_intent_ms=t_dec / n * 1e3))
    return out
