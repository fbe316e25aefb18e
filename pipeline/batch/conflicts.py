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
    ids, plan, t0, t1, zl, zh, polys = [], [], [], [], [], [], []
    for k, (pid, start, v) in enumerate(items):
        ids.append(pid)
        n = len(v["t0"])
        plan.append(np.full(n, k))
        t0.append(np.asarray(v["t0"], float) + start)
        t1.append(np.asarray(v["t1"], float) + start)
        zl.append(np.asarray(v["z_lo"], float))
        zh.append(np.asarray(v["z_hi"], float))
        polys.extend(np.asarray(p, float) for p in v["polygons"])
    cat = (lambda a: np.concatenate(a) if a else np.zeros(0))
    bbox = np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()] for p in polys]) if polys \
        else np.zeros((0, 4))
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
    geoms = None
    hits_i, hits_j = [], []
    for i, j in candidate_pairs(tab.plan, tab.t0, tab.t1, tab.z_lo, tab.z_hi, tab.bbox, max_pairs=max_pairs):
        if geoms is None:
            sizes = np.array([len(p) for p in tab.polygons])
            closed = np.concatenate([np.vstack([p, p[:1]]) for p in tab.polygons])  # rings closed
            geoms = shapely.polygons(shapely.linearrings(closed, indices=np.repeat(np.arange(len(sizes)), sizes + 1)))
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
    out = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        ii, jj = i[a:b], j[a:b]
        f_i, f_j = int(ii[0]), int(jj[0])
        area = float(shapely.area(shapely.intersection(geoms[f_i], geoms[f_j])))
        out.append(Conflict(
            a=tab.ids[tab.plan[f_i]], b=tab.ids[tab.plan[f_j]],
            t_start=float(np.maximum(tab.t0[ii], tab.t0[jj]).min()),
            t_end=float(np.minimum(tab.t1[ii], tab.t1[jj]).max()),
            volume_pairs=int(b - a), first_volumes=(f_i, f_j),
            z_overlap_m=(float(max(tab.z_lo[f_i], tab.z_lo[f_j])), float(min(tab.z_hi[f_i], tab.z_hi[f_j]))),
            overlap_area_m2=area))
    return out
