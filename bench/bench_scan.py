"""Collision-scan benchmark: a realistic tube (800 ellipsoids) through a city of 200 buildings.

City: 14 x 15 blocks of 70 m with 20 m streets; one building per block (some blocks empty), 35-60 m
footprints, 10-90 m tall; a third rotated boxes, a fifth convex polygons (5-7 vertices), the rest
axis-aligned boxes. Tube: a street-following path at 40 m altitude, ~1.9 km, with position
covariance growing along it (sigma along-track 0 -> 2.4 m, cross-track 0 -> 1.6 m, vertical
0 -> 0.8 m, rotated with the heading), beta = 0.999.

Figures (medians in one process): full `scan_tube` (sphere prefilter, exact c*^2 of survivors,
exact pruned clearance per obstacle) on this tube and on the same path with 3x the uncertainty
(an unsafe plan with many near pairs), the one-off obstacle packing, the exact face-enumeration
cost per pair (numba), the exact clearance per pair, the numpy box-frame 27-pattern method per pair,
and OSQP per QP.
"""

from __future__ import annotations

import time

import numpy as np

from bench.common import median_seconds

from sutm.stages.geometry import ObstacleSet, Prism
from sutm.stages.scan import (
    OsqpProjector,
    _box_c2_numpy,
    clearance_to_prism,
    mahalanobis_to_prism,
    pack_obstacles,
    scan_tube,
)
from sutm.stages.tube import compute_tube


def make_city(seed: int = 7, n_buildings: int = 200) -> ObstacleSet:
    """200 buildings on a block grid: axis-aligned boxes, rotated boxes and convex polygons."""
    rng = np.random.default_rng(seed)
    block, street = 70.0, 20.0
    cells = [(i, j) for i in range(15) for j in range(14)]
    rng.shuffle(cells)
    prisms = []
    for k, (i, j) in enumerate(cells[:n_buildings]):
        cx = i * (block + street) + block / 2 + rng.uniform(-5, 5)
        cy = j * (block + street) + block / 2 + rng.uniform(-5, 5)
        h = rng.uniform(10, 90)
        kind = rng.uniform()
        name = f"b{k:03d}"
        if kind < 0.2:
            nv = int(rng.integers(5, 8))
            ang = np.linspace(0, 2 * np.pi, nv, endpoint=False) + rng.uniform(0, 2 * np.pi) + rng.uniform(-0.2, 0.2, nv)
            r = rng.uniform(15, 25)
            v = np.c_[cx + r * np.cos(ang), cy + r * np.sin(ang)]
            prisms.append(Prism.polygon(name, v, 0.0, h))
        else:
            size = rng.uniform(35, 60, 2)
            yaw = rng.uniform(-0.5, 0.5) if kind < 0.55 else 0.0
            prisms.append(Prism.box(name, (cx, cy), size, 0.0, h, yaw))
    return ObstacleSet(prisms=tuple(prisms))


def make_tube(n: int = 800, beta: float = 0.999, sigma_scale: float = 1.0):
    """A street-following path at 40 m (through street crossings) with growing, heading-aligned covariance."""
    pitch = 90.0
    s0 = 70.0 + 10.0 + 6.0  # 6 m off the street centre line
    way = np.array([[s0, -20.0], [s0, s0 + 3 * pitch], [s0 + 5 * pitch, s0 + 3 * pitch],
                    [s0 + 5 * pitch, s0 + 8 * pitch], [s0 + 11 * pitch, s0 + 8 * pitch]])  # fmt: skip
    seg = np.diff(way, axis=0)
    L = np.r_[0.0, np.cumsum(np.linalg.norm(seg, axis=1))]
    s = np.linspace(0.0, L[-1], n)
    xy = np.c_[np.interp(s, L, way[:, 0]), np.interp(s, L, way[:, 1])]
    k = np.clip(np.searchsorted(L, s, side="right") - 1, 0, len(seg) - 1)
    heading = np.arctan2(seg[k, 1], seg[k, 0])
    z = 40.0 + 3.0 * np.sin(s / 150.0)
    mean = np.c_[xy, z]
    frac = s / L[-1]
    sig = sigma_scale * np.c_[2.4 * frac, 1.6 * frac, 0.8 * frac]
    c, sn = np.cos(heading), np.sin(heading)
    R = np.zeros((n, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -sn, sn, c, 1.0
    cov = np.einsum("nij,nj,nkj->nik", R, sig**2, R)
    t = s / 10.0  # 10 m/s
    return compute_tube(t, mean, cov, beta)


def _median_time(fn, repeats: int) -> float:
    return median_seconds(fn, repeats, warmup=0)


def run(quick: bool = False) -> list[dict]:
    reps = 5 if quick else 30
    city = make_city()
    tube = make_tube()
    scan_tube(tube, city)  # compile / load the numba cache, pack the city once

    t_scan = _median_time(lambda: scan_tube(tube, city), reps)
    res = scan_tube(tube, city)
    wide = make_tube(sigma_scale=3.0)  # an unsafe plan: 3x the uncertainty, many near pairs
    t_wide = _median_time(lambda: scan_tube(wide, city), reps)
    res_w = scan_tube(wide, city)
    t_pack = _median_time(lambda: pack_obstacles(city), 3 if quick else 5)

    # per-pair costs of the exact methods on realistic near pairs (tube ellipsoids vs nearby boxes)
    pairs = [(t, o) for o, p in enumerate(city.prisms) if p.is_box for t in np.flatnonzero(np.isfinite(res.c2star[:, o]))]
    if len(pairs) < 50:  # fall back to synthetic pairs near one box
        pairs = [(t, 0) for t in range(len(tube))]
    ti = np.array([p[0] for p in pairs])
    oi = np.array([p[1] for p in pairs])
    box0 = city.prisms[int(np.bincount(oi).argmax())]
    # the most visited box, with the tube's near ellipsoids moved to the same offsets from it
    n_pair = 2000
    rng = np.random.default_rng(3)
    sel = rng.integers(0, len(ti), n_pair)
    off = tube.center[ti[sel]] - np.array([city.prisms[o].box_center for o in oi[sel]])  # realistic offsets
    cen = box0.box_center + off
    cov = tube.cov[ti[sel]]
    t_exact = _median_time(lambda: mahalanobis_to_prism(cen, cov, box0), reps) / n_pair
    t_clear = _median_time(lambda: clearance_to_prism(cen, cov, box0, tube.c2), reps) / n_pair
    t_boxnp = _median_time(lambda: _box_c2_numpy(cen, cov, box0), max(3, reps // 5)) / n_pair
    n_q = 100 if quick else 400
    proj = OsqpProjector(box0)
    far = ~(np.all(np.abs((cen - box0.box_center)) <= box0.box_half, axis=1))
    cq, covq = cen[far][:n_q], cov[far][:n_q]
    t_osqp = _median_time(lambda: proj.solve(cq, covq), 3) / max(len(cq), 1)
    e = mahalanobis_to_prism(cq, covq, box0)
    o = proj.solve(cq, covq)[0]
    rel = float(np.nanmax(np.abs(o - e) / np.maximum(e, 1e-12))) if len(cq) else 0.0

    n_pairs_total = len(tube) * len(city)
    return [
        {
            "name": "scan_tube 800 ellipsoids x 200 buildings",
            "value": t_scan * 1e3,
            "unit": "ms",
            "target": "<= 10 ms",
            "pass": bool(t_scan * 1e3 <= 10.0),
            "pairs": n_pairs_total,
            "exact_c2_pairs": res.n_exact,
            "exact_clearance_evals": res.n_clearance,
            "c2_fallbacks": res.n_fallback,
            "c2_uncertified": res.n_uncertified,
            "clearance_fallbacks": res.n_clearance_fallback,
            "violations": int(res.violation.sum()),
            "safe": res.safe,
            "min_clearance_m": float(np.min(res.clearance)),
        },
        {
            "name": "scan_tube, same path with 3x sigma (unsafe plan)",
            "value": t_wide * 1e3,
            "unit": "ms",
            "target": "",
            "pass": None,
            "exact_c2_pairs": res_w.n_exact,
            "exact_clearance_evals": res_w.n_clearance,
            "c2_fallbacks": res_w.n_fallback,
            "c2_uncertified": res_w.n_uncertified,
            "clearance_fallbacks": res_w.n_clearance_fallback,
            "violations": int(res_w.violation.sum()),
            "safe": res_w.safe,
            "min_clearance_m": float(np.min(res_w.clearance)),
        },
        {"name": "pack 200 buildings (once per ObstacleSet, cached)", "value": t_pack * 1e3, "unit": "ms",
         "target": "", "pass": None},
        {"name": "certified c*^2 per pair (numba face enumeration, box)", "value": t_exact * 1e6, "unit": "us",
         "target": "", "pass": None, "batch": n_pair},
        {"name": "certified signed clearance per pair (numba, box)", "value": t_clear * 1e6, "unit": "us",
         "target": "", "pass": None, "batch": n_pair},
        {"name": "exact c*^2 per pair (numpy box frame, 27 patterns)", "value": t_boxnp * 1e6, "unit": "us",
         "target": "", "pass": None, "batch": n_pair},
        {"name": "OSQP per QP (eps 1e-9, polishing)", "value": t_osqp * 1e6, "unit": "us", "target": "",
         "pass": None, "n": int(len(cq)), "max_rel_err_vs_exact": rel},
    ]  # fmt: skip


if __name__ == "__main__":
    for r in run():
        print(r)
