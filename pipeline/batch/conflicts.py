"""Fleet-level strategic conflicts between the plans of a batch: pairs of plans whose space-time
volumes overlap — in time, then in altitude, then as horizontal polygons.

Volumes (see `sutm.stages.volumes`) are in the batch's one local frame (x east, y north, z up
[m]); their time windows are shifted by each plan's start time [s]. The candidate search is a
sweep over the volumes sorted by start time (every pair whose windows overlap is visited once),
then a vectorized 3-D bounding-box test, and only then the exact polygon intersection (shapely,
GEOS) on the survivors — the cost is proportional to the pairs that are close in time and space,
not to the square of the fleet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


def _time_pairs(t0: np.ndarray, t1: np.ndarray, max_pairs: int):
    """Index pairs (i, j), i != j, with overlapping [t0, t1] windows, each once; yielded in blocks."""
    order = np.argsort(t0, kind="stable")
    s0, s1 = t0[order], t1[order]
    hi = np.searchsorted(s0, s1, side="right")  # j in (i, hi_i) start no later than i ends
    lo = np.arange(len(s0)) + 1
    counts = np.maximum(hi - lo, 0)
    start = 0
    while start < len(s0):
        csum = np.cumsum(counts[start:])
        stop = start + max(1, int(np.searchsorted(csum, max_pairs, side="right")))
        c = counts[start:stop]
        if c.sum():
            i = np.repeat(np.arange(start, stop), c)
            offs = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
            j = lo[i] + offs
            yield order[i], order[j]
        start = stop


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
    for i, j in _time_pairs(tab.t0, tab.t1, max_pairs):
        keep = tab.plan[i] != tab.plan[j]
        keep &= (tab.z_lo[i] <= tab.z_hi[j]) & (tab.z_lo[j] <= tab.z_hi[i])
        bi, bj = tab.bbox[i], tab.bbox[j]
        keep &= (bi[:, 0] <= bj[:, 2]) & (bj[:, 0] <= bi[:, 2]) & (bi[:, 1] <= bj[:, 3]) & (bj[:, 1] <= bi[:, 3])
        i, j = i[keep], j[keep]
        if not len(i):
            continue
        if geoms is None:
            geoms = shapely.polygons([p for p in tab.polygons])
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
