"""Fleet-level strategic conflicts between the plans of a batch: pairs of plans whose space-time
volumes overlap — in time, then in altitude, then as horizontal polygons.

Volumes (`sutm.stages.volumes.tube_volumes`, the construction the F3548 intents use too) are in the
batch's one local frame (x east, y north, z up [m]); their time windows are shifted by each plan's
start time [s]. Candidates come from `sutm.stages.volumes.candidate_pairs` (the one search, shared
with `sutm deconflict`: a time sweep, then altitude bands and bounding boxes, vectorized); only the
survivors get the exact polygon intersection (shapely, GEOS). Why two callers and not one function
end to end: the batch's plans share one local frame and need no geodesy, while intents are WGS84
documents whose outlines are flattened about a frame per pair (pipeline/utm/deconflict.py).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from sutm.stages.volumes import candidate_pairs


@dataclass(frozen=True)
class VolumeTable:
    """All volumes of a fleet: plan (V,) index into `ids`; t0, t1 absolute [s]; z_lo, z_hi [m];
    bbox (V, 4) [x_min, y_min, x_max, y_max] [m]; polygons: list of (K, 2) arrays."""

    ids: tuple[str, ...]
    plan: np.ndarray
    t0: np.ndarray
    t1: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray
    bbox: np.ndarray
    polygons: list


def volume_table(items: list[tuple[str, float, dict]]) -> VolumeTable:
    """items: (plan id, start time [s], volumes row with t0, t1, z_lo, z_hi, polygons)."""
    ids, plan, t0, t1, zl, zh, sizes, xys = [], [], [], [], [], [], [], []
    for k, (pid, start, v) in enumerate(items):
        ids.append(pid)
        n = len(v["t0"])
        plan.append(np.full(n, k))
        t0.append(np.asarray(v["t0"], float) + start)
        t1.append(np.asarray(v["t1"], float) + start)
        zl.append(np.asarray(v["z_lo"], float))
        zh.append(np.asarray(v["z_hi"], float))
        pv = v["polygons"]
        if not len(pv):
            continue
        sz = np.fromiter(map(len, pv), np.int64, len(pv))
        sizes.append(sz)
        if isinstance(pv[0], np.ndarray):  # rows of this run: arrays
            xys.append(np.concatenate(pv).reshape(-1, 2))
        else:  # rows read back from volumes.jsonl: lists; one pass over the numbers (measured fastest)
            flat = itertools.chain.from_iterable(itertools.chain.from_iterable(pv))  # x0, y0, x1, ...
            xys.append(np.fromiter(flat, float, 2 * int(sz.sum())).reshape(-1, 2))
    cat = (lambda a: np.concatenate(a) if a else np.zeros(0))
    bbox = np.zeros((0, 4))
    polys: list = []
    if sizes:
        sizes = np.concatenate(sizes)
        xy = np.concatenate(xys)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        bbox = np.column_stack([np.minimum.reduceat(xy[:, 0], starts), np.minimum.reduceat(xy[:, 1], starts),
                                np.maximum.reduceat(xy[:, 0], starts), np.maximum.reduceat(xy[:, 1], starts)])
        polys = np.split(xy, np.cumsum(sizes)[:-1])
    return VolumeTable(tuple(ids), cat(plan).astype(np.int64), cat(t0), cat(t1), cat(zl), cat(zh), bbox, polys)


@dataclass(frozen=True)
class Conflict:
    a: str
    b: str
    t_start: float  # absolute start of the first overlapping window [s]
    t_end: float    # absolute end of the last overlapping window [s]
    volume_pairs: int
    first_volumes: tuple[int, int]
    z_overlap_m: tuple[float, float]
    overlap_area_m2: float


def find_conflicts(tab: VolumeTable, max_pairs: int = 5_000_000) -> list[Conflict]:
    """Every pair of plans with at least one pair of intersecting volumes (see the module docstring)."""
    import shapely

    if len(tab.t0) == 0:
        return []
    geoms = np.full(len(tab.t0), None, dtype=object)  # built only for volumes that are candidates
    sizes = np.fromiter((len(p) for p in tab.polygons), np.int64, len(tab.polygons))
    hits_i, hits_j = [], []
    for i, j in candidate_pairs(tab.plan, tab.t0, tab.t1, tab.z_lo, tab.z_hi, tab.bbox, max_pairs=max_pairs):
        need = np.unique(np.concatenate([i, j]))
        need = need[shapely.is_missing(geoms[need])]
        if len(need):
            coords = np.concatenate([tab.polygons[k] for k in need])
            rings = shapely.linearrings(coords, indices=np.repeat(np.arange(len(need)), sizes[need]))
            geoms[need] = shapely.polygons(rings)  # (linearrings closes each ring)
        exact = shapely.intersects(geoms[i], geoms[j])
        hits_i.append(i[exact])
        hits_j.append(j[exact])
    if not hits_i:
        return []
    i = np.concatenate(hits_i)
    j = np.concatenate(hits_j)
    if not len(i):
        return []
    pa, pb = tab.plan[i], tab.plan[j]
    swap = pa > pb
    i, j = np.where(swap, j, i), np.where(swap, i, j)
    pa, pb = tab.plan[i], tab.plan[j]
    key = pa * (len(tab.ids) + 1) + pb
    order = np.lexsort((np.maximum(tab.t0[i], tab.t0[j]), key))
    i, j, key = i[order], j[order], key[order]
    first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    bounds = np.r_[first, len(key)]
    fi, fj = i[first], j[first]  # the earliest overlapping pair of volumes of each pair of plans
    area = shapely.area(shapely.intersection(geoms[fi], geoms[fj]))
    t_start = np.minimum.reduceat(np.maximum(tab.t0[i], tab.t0[j]), first)
    t_end = np.maximum.reduceat(np.minimum(tab.t1[i], tab.t1[j]), first)
    z_lo = np.maximum(tab.z_lo[fi], tab.z_lo[fj])
    z_hi = np.minimum(tab.z_hi[fi], tab.z_hi[fj])
    count = np.diff(bounds)
    return [Conflict(a=tab.ids[tab.plan[x]], b=tab.ids[tab.plan[y]], t_start=float(ts), t_end=float(te),
                     volume_pairs=int(n), first_volumes=(int(x), int(y)), z_overlap_m=(float(zl), float(zh)),
                     overlap_area_m2=float(ar))
            for x, y, ts, te, n, zl, zh, ar in zip(fi, fj, t_start, t_end, count, z_lo, z_hi, area)]
