"""Obstacles as columns: `ObstacleTable`, a read-only sequence of `Obstacle` backed by numpy arrays.

A city of 100,000 buildings validated one pydantic model at a time costs seconds; the fast reader
(`fast.py`) fills an `ObstacleTable` straight from the file's text instead, and the checks
(`checks.py`) and the conversion to prisms (`build.obstacle_set`) work on its columns in bulk. A
list of `Obstacle` models (the general path) converts with `ObstacleTable.from_models`, so both
paths share one vectorized code path. Indexing yields an equivalent `Obstacle` model
(`model_construct`, values already validated). SI units, z up.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .schema import BoxFootprint, Obstacle


@dataclass(frozen=True, eq=False)
class ObstacleTable(Sequence):
    """Columns of N obstacles in file order. Boxes: center (N,2), size (N,2), yaw (N,) [m, rad]
    (NaN rows for polygons); polygons: vertices[vstart[i] : vstart[i] + vcount[i]] (V,2) [m] in file
    order (vcount 0 for boxes). has_box / has_poly mark which footprint each obstacle gave (a model
    list may give neither or both; the checks report it)."""

    names: list
    has_box: np.ndarray
    has_poly: np.ndarray
    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    vstart: np.ndarray
    vcount: np.ndarray
    vertices: np.ndarray
    base: np.ndarray
    top: np.ndarray
    cache: dict = field(default_factory=dict, repr=False, compare=False)  # derived data (the prisms)

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        n = len(self)
        if not -n <= i < n:
            raise IndexError(i)
        i = int(i) % n
        box = poly = None
        if self.has_box[i]:
            box = BoxFootprint.model_construct(center=[float(v) for v in self.center[i]],
                                               size=[float(v) for v in self.size[i]], yaw=float(self.yaw[i]))
        if self.has_poly[i]:
            s, c = int(self.vstart[i]), int(self.vcount[i])
            poly = [[float(x), float(y)] for x, y in self.vertices[s:s + c]]
        return Obstacle.model_construct(name=self.names[i], box=box, polygon=poly, base=float(self.base[i]),
                                        top=float(self.top[i]))

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def __repr__(self) -> str:
        return f"ObstacleTable({len(self)} obstacles)"

    def __eq__(self, other):
        """Equal to a table with the same columns, or to a list of equal `Obstacle` models."""
        if isinstance(other, ObstacleTable):
            return (self.names == other.names and all(
                np.array_equal(getattr(self, f), getattr(other, f), equal_nan=getattr(self, f).dtype.kind == "f")
                for f in ("has_box", "has_poly", "center", "size", "yaw", "vstart", "vcount", "vertices", "base",
                          "top")))
        if isinstance(other, (list, tuple)):
            return len(self) == len(other) and all(a == b for a, b in zip(self, other))
        return NotImplemented

    __hash__ = None

    @staticmethod
    def from_models(obstacles) -> "ObstacleTable":
        """The columns of a list of `Obstacle` models (or a table, returned as is)."""
        if isinstance(obstacles, ObstacleTable):
            return obstacles
        n = len(obstacles)
        has_box = np.zeros(n, dtype=bool)
        has_poly = np.zeros(n, dtype=bool)
        center = np.full((n, 2), np.nan)
        size = np.full((n, 2), np.nan)
        yaw = np.full(n, np.nan)
        count = np.zeros(n, dtype=np.int64)
        verts = []
        for i, ob in enumerate(obstacles):
            if ob.box is not None:
                has_box[i] = True
                center[i], size[i], yaw[i] = ob.box.center, ob.box.size, ob.box.yaw
            if ob.polygon is not None:
                has_poly[i] = True
                count[i] = len(ob.polygon)
                verts.extend(ob.polygon)
        start = np.cumsum(count) - count
        vertices = np.asarray(verts, dtype=float).reshape(-1, 2)
        return ObstacleTable(names=[ob.name for ob in obstacles], has_box=has_box, has_poly=has_poly,
                             center=center, size=size, yaw=yaw, vstart=start, vcount=count, vertices=vertices,
                             base=np.array([ob.base for ob in obstacles], dtype=float),
                             top=np.array([ob.top for ob in obstacles], dtype=float))

    def polygon(self, i: int) -> np.ndarray:
        """Footprint vertices (K,2) of obstacle i as given (file order)."""
        s = int(self.vstart[i])
        return self.vertices[s:s + int(self.vcount[i])]


def polygon_groups(tab: ObstacleTable, which: np.ndarray):
    """(obstacle indices (G,), vertices (G,K,2)) per vertex count K among the obstacles `which`."""
    which = np.asarray(which, dtype=np.int64)
    counts = tab.vcount[which]
    for K in np.unique(counts):
        idx = which[counts == K]
        yield int(K), idx, tab.vertices[tab.vstart[idx][:, None] + np.arange(K)]


def clearly_convex(V: np.ndarray) -> np.ndarray:
    """(G,) True where the polygons V (G,K,2) pass every footprint check of `checks` with a
    10x margin on each tolerance (no repeated vertex, no touching non-adjacent edges, nonzero area,
    strictly convex turns, one winding). False means: check it one by one (it may still pass)."""
    G, K = V.shape[:2]
    if K < 3:
        return np.zeros(G, dtype=bool)
    e = np.roll(V, -1, axis=1) - V
    ok = ~np.any((e[..., 0] == 0) & (e[..., 1] == 0), axis=1)
    if K >= 4:   # non-adjacent edges must not touch (same test as geometry.self_intersection)
        ii, jj = np.triu_indices(K, 2)
        keep = ~((ii == 0) & (jj == K - 1))
        ii, jj = ii[keep], jj[keep]
        a, b = V, np.roll(V, -1, axis=1)

        def orient(p, q, r):
            return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])

        ai, bi, aj, bj = a[:, ii], b[:, ii], a[:, jj], b[:, jj]
        hit = (orient(ai, bi, aj) * orient(ai, bi, bj) <= 0) & (orient(aj, bj, ai) * orient(aj, bj, bi) <= 0)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        hit &= np.all((lo[:, ii] <= hi[:, jj]) & (lo[:, jj] <= hi[:, ii]), axis=2)
        ok &= ~np.any(hit, axis=1)
    x, y = V[..., 0], V[..., 1]
    area = 0.5 * np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)
    scale = np.maximum(np.maximum(np.ptp(x, axis=1), np.ptp(y, axis=1)), 1e-300)
    ok &= np.abs(area) > 10 * 1e-12 * scale * scale
    W = np.where((area < 0)[:, None, None], V[:, ::-1], V)
    e = np.roll(W, -1, axis=1) - W
    ok &= np.all(np.hypot(e[..., 0], e[..., 1]) > 10 * 1e-9 * scale[:, None], axis=1)
    cross = e[..., 0] * np.roll(e[..., 1], -1, axis=1) - e[..., 1] * np.roll(e[..., 0], -1, axis=1)
    ok &= np.all(cross > 10 * 1e-12 * (scale * scale)[:, None], axis=1)
    ang = np.arctan2(e[..., 1], e[..., 0])
    turn = np.mod(np.diff(np.concatenate([ang, ang[:, :1]], axis=1), axis=1), 2 * np.pi)
    ok &= np.abs(np.sum(turn, axis=1) - 2 * np.pi) < 1e-7
    return ok


def counter_clockwise(V: np.ndarray) -> np.ndarray:
    """Polygons V (G,K,2) reordered counter-clockwise where their signed area is negative (as
    `Prism.polygon` does; only for polygons that passed the checks, whose area is far from 0)."""
    x, y = V[..., 0], V[..., 1]
    area = 0.5 * np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)
    return np.where((area < 0)[:, None, None], V[:, ::-1], V)


def box_footprints(center: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N,4,2) footprints of boxes, bit-identical to `Prism.box` (the same stacked matmul)."""
    hx, hy = 0.5 * size[:, 0], 0.5 * size[:, 1]
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.stack([np.stack([-hx, -hy], 1), np.stack([hx, -hy], 1), np.stack([hx, hy], 1),
                      np.stack([-hx, hy], 1)], 1)
    rot_t = np.stack([np.stack([c, s], 1), np.stack([-s, c], 1)], 1)
    return np.matmul(local, rot_t) + center[:, None, :]
