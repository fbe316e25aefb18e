"""Obstacle geometry: the obstacle protocol, convex vertical prisms, and the one packing.

Frame: ENU-like world frame, metres; x and y horizontal, z up. Every obstacle implements
`Obstacle` (kind tag, halfspaces, bounding sphere, vectorized containment, growth by d, Chebyshev
radius, footprint at an altitude with a buffer, face tables for the scan's enumeration). sutm's
one type is `Prism`: a convex polygon footprint (counter-clockwise in the x-y plane) extruded
between a base and a top height; axis-aligned or rotated cuboids are prisms with four vertices
and kind "box". `pack_halfspaces` is the one flattening of the half-spaces of an obstacle set that
the scan, the Monte Carlo containment test and the planner all read. `offset_polygon` is the one
polygon offset and `convexity_problem` the one convexity validator. See
docs/adding-an-obstacle-type.md.
"""

from __future__ import annotations

import functools
import weakref
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

# [m] the smallest box side, and polygon thickness (2 area / perimeter), a scenario may give: below
# it a face normal's length underflows (a 1e-320 m box side gave NaN normals)
MIN_FOOTPRINT_SIZE = 1e-3


@runtime_checkable
class Obstacle(Protocol):
    """What every obstacle type provides (SI, world frame, z up). The solid is {z : A z <= b}."""

    name: str

    @property
    def kind(self) -> str:
        """Type tag ("box", "polygon", ...), recorded in the MCAP and used by the scan's bounds."""

    def halfspaces(self) -> tuple[np.ndarray, np.ndarray]:
        """(A (F,3) unit outward normals, b (F,) [m]): the solid is {z : A z <= b}."""

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """Centre (3,) [m] and radius [m] of a sphere containing the solid."""

    def contains(self, points) -> np.ndarray:
        """(M,) bool: points (M,3) [m] in the closed solid."""

    def grown(self, d: float) -> "Obstacle":
        """The solid {A z <= b + d} (CompObsDist, Algorithm 3); d < 0 shrinks; ValueError if empty."""

    def chebyshev_radius(self) -> float:
        """Radius [m] of the largest inscribed ball (the most the solid can shrink)."""

    def footprint_at(self, z: float, buffer: float = 0.0) -> np.ndarray | None:
        """CCW polygon (K,2) [m] of the solid grown by buffer cut at altitude z, None if it misses z."""

    def face_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """Active sets (S,3), -1 padded, rows of `halfspaces`: the true faces, and every plane
        intersection of <= 3 rows that a shrunk solid can have as a face (scan enumeration)."""


def _polygon_signed_area(vertices: np.ndarray) -> float:
    x, y = vertices[:, 0], vertices[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def polygon_halfplanes(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit outward normals (K,2), offsets (K,) [m]) of a CCW convex polygon: {z : n_k . z <= c_k}."""
    v = np.asarray(vertices, dtype=float)
    e = np.roll(v, -1, axis=0) - v
    ln = np.hypot(e[:, 0], e[:, 1])
    n = np.stack([e[:, 1] / ln, -e[:, 0] / ln], axis=1)
    return n, n[:, 0] * v[:, 0] + n[:, 1] * v[:, 1]


def orient_ccw(vertices: np.ndarray) -> np.ndarray:
    """The vertices (K,2) in counter-clockwise order (reversed if the signed area is negative)."""
    v = np.asarray(vertices, dtype=float)
    return v[::-1].copy() if _polygon_signed_area(v) < 0 else v


def self_intersection(v: np.ndarray) -> tuple[int, int] | None:
    """Indices (i, j) of two non-adjacent footprint edges that touch or cross, or None."""
    K = len(v)
    if K < 4:
        return None
    a, b = v, np.roll(v, -1, axis=0)
    ii, jj = np.triu_indices(K, 2)
    keep = ~((ii == 0) & (jj == K - 1))  # the first and last edges are adjacent
    ii, jj = ii[keep], jj[keep]

    def orient(p, q, r):
        return (q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0])

    o1 = orient(a[ii], b[ii], a[jj])
    o2 = orient(a[ii], b[ii], b[jj])
    o3 = orient(a[jj], b[jj], a[ii])
    o4 = orient(a[jj], b[jj], b[ii])
    hit = (o1 * o2 <= 0) & (o3 * o4 <= 0)
    # collinear pairs pass the sign test even when disjoint: require overlapping extents too
    lo = np.minimum(a, b)
    hi = np.maximum(a, b)
    overlap = np.all((lo[ii] <= hi[jj]) & (lo[jj] <= hi[ii]), axis=1)
    hit &= overlap
    if np.any(hit):
        k = int(np.argmax(hit))
        return int(ii[k]), int(jj[k])
    return None


def convexity_problem(vertices: np.ndarray) -> str | None:
    """Why `vertices` (K,2) is not a strictly convex simple polygon, or None if it is."""
    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
        return "needs at least 3 vertices [x, y]"
    if not np.all(np.isfinite(v)):
        return "vertices must be finite numbers"
    area = _polygon_signed_area(v)
    scale = max(float(np.ptp(v[:, 0])), float(np.ptp(v[:, 1])), 1e-300)
    e = np.roll(v, -1, axis=0) - v
    if scale > 1e-300 and np.any(np.hypot(e[:, 0], e[:, 1]) <= 1e-9 * scale):
        return "has repeated vertices"
    hit = self_intersection(v)  # input order: the edge indices refer to the vertices as given
    if hit is not None:
        return f"is self-intersecting (edges {hit[0]} and {hit[1]} meet)"
    if abs(area) <= 1e-12 * scale * scale:
        return "has zero area"
    if area < 0:
        v = v[::-1]
    e = np.roll(v, -1, axis=0) - v
    cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
    if np.any(cross <= 1e-12 * scale * scale):
        return "is not strictly convex (vertices must turn the same way, no collinear points)"
    # A polygon whose every turn is left can still wind around twice (a star): total turning 2*pi.
    ang = np.arctan2(e[:, 1], e[:, 0])
    turn = np.mod(np.diff(np.concatenate([ang, ang[:1]])), 2 * np.pi)
    if abs(float(np.sum(turn)) - 2 * np.pi) > 1e-6:
        return "is self-intersecting"
    return None


@dataclass(frozen=True)
class Prism:
    """A convex obstacle: footprint polygon (K,2) [m], counter-clockwise, extruded z_min..z_max [m].

    `is_box` is True for (possibly rotated) rectangles; then `box_center` (3,), `box_half` (3,)
    [m] and `box_yaw` [rad, about +z] describe the same solid exactly.
    """

    name: str
    footprint: np.ndarray
    z_min: float
    z_max: float
    is_box: bool = False
    box_center: np.ndarray | None = None
    box_half: np.ndarray | None = None
    box_yaw: float = 0.0

    @staticmethod
    def box(name: str, center_xy, size_xy, z_min: float, z_max: float, yaw: float = 0.0) -> "Prism":
        """A cuboid of footprint size (lx, ly) [m] centred at (cx, cy), rotated by yaw [rad]."""
        cx, cy = float(center_xy[0]), float(center_xy[1])
        hx, hy = 0.5 * float(size_xy[0]), 0.5 * float(size_xy[1])
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        rot = np.array([[c, -s], [s, c]])
        fp = local @ rot.T + np.array([cx, cy])
        return Prism(
            name=name,
            footprint=fp,
            z_min=float(z_min),
            z_max=float(z_max),
            is_box=True,
            box_center=np.array([cx, cy, 0.5 * (z_min + z_max)]),
            box_half=np.array([hx, hy, 0.5 * (z_max - z_min)]),
            box_yaw=float(yaw),
        )

    @property
    def kind(self) -> str:
        return "box" if self.is_box else "polygon"

    def contains(self, points) -> np.ndarray:
        """(M,) bool: points (M,3) [m] in the closed prism (A z <= b, no tolerance)."""
        A, b = self.halfspaces()
        p = np.atleast_2d(np.asarray(points, dtype=float))
        return np.all(p @ A.T <= b, axis=1)

    def chebyshev_radius(self) -> float:
        return chebyshev_radius(self)

    def footprint_at(self, z: float, buffer: float = 0.0) -> np.ndarray | None:
        """Footprint (K,2) [m] offset by buffer >= 0 (mitred) if z_min - buffer <= z <= z_max + buffer."""
        if buffer < 0:
            raise ValueError("buffer must be >= 0")
        if not self.z_min - buffer <= z <= self.z_max + buffer:
            return None
        return offset_polygon(self.footprint, buffer) if buffer > 0 else self.footprint.copy()

    def face_tables(self) -> tuple[np.ndarray, np.ndarray]:
        return _prism_face_tables(len(self.footprint), self.is_box, self.halfspaces()[0])

    @staticmethod
    def polygon(name: str, vertices, z_min: float, z_max: float) -> "Prism":
        """An extruded convex polygon; vertices (K,2) [m] in either winding order."""
        v = np.asarray(vertices, dtype=float)
        problem = convexity_problem(v)
        if problem is not None:
            raise ValueError(f"footprint of {name!r} {problem}")
        if _polygon_signed_area(v) < 0:
            v = v[::-1].copy()
        return Prism(name=name, footprint=v, z_min=float(z_min), z_max=float(z_max))

    def halfspaces(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, b) with the prism = {z in R^3 : A z <= b}; rows are unit outward normals."""
        v = self.footprint
        n, b_side = polygon_halfplanes(v)  # outward for CCW
        A = np.zeros((len(v) + 2, 3))
        A[: len(v), :2] = n
        A[len(v), 2] = 1.0
        A[len(v) + 1, 2] = -1.0
        b = np.concatenate([b_side, [self.z_max, -self.z_min]])
        return A, b

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """Centre (3,) and radius [m] of a sphere containing the prism (footprint centroid based)."""
        c2 = self.footprint.mean(axis=0)
        r2 = float(np.max(np.linalg.norm(self.footprint - c2, axis=1)))
        hz = 0.5 * (self.z_max - self.z_min)
        return np.array([c2[0], c2[1], 0.5 * (self.z_max + self.z_min)]), float(np.hypot(r2, hz))

    def grown(self, d: float) -> "Prism":
        """The prism with every face pushed outward by d [m] (A z <= b + d, paper eq. 11); d < 0 shrinks.

        Footprint edges move d along their unit normals, z_min - d, z_max + d; a box stays a box
        (half sizes + d, same centre and yaw). Raises ValueError if the result would be empty or flat.
        """
        d = float(d)
        if self.z_max - self.z_min + 2.0 * d <= 0.0:
            raise ValueError(f"shrinking {self.name!r} by {-d} m leaves no height")
        if self.is_box:
            half = np.asarray(self.box_half, dtype=float)
            if np.any(half[:2] + d <= 0.0):
                raise ValueError(f"shrinking {self.name!r} by {-d} m leaves no footprint")
            return Prism.box(
                self.name, self.box_center[:2], 2.0 * (half[:2] + d), self.z_min - d, self.z_max + d, self.box_yaw
            )
        fp = offset_polygon(self.footprint, d)
        if fp is None:
            raise ValueError(f"shrinking {self.name!r} by {-d} m leaves no footprint")
        return Prism.polygon(self.name, fp, self.z_min - d, self.z_max + d)


@dataclass(frozen=True)
class ObstacleSet:
    """All obstacles of a scenario, in scenario order."""

    prisms: tuple[Prism, ...] = field(default_factory=tuple)

    def __len__(self) -> int:
        return len(self.prisms)

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.prisms]


def offset_polygon(vertices: np.ndarray, d: float) -> np.ndarray | None:
    """The one polygon offset of sutm: the convex polygon {x : n_k . x <= b_k + d} for the edges of CCW `vertices`, or None if empty/degenerate.

    d >= 0 keeps the combinatorics (adjacent offset lines meet); d < 0 may drop edges, so then the
    vertices are the feasible pairwise intersections of the offset lines, ordered by angle.
    """
    v = np.asarray(vertices, dtype=float)
    n, b = polygon_halfplanes(v)
    return offset_halfplanes(n, b + d, d >= 0.0, scale=max(float(np.ptp(v[:, 0])), float(np.ptp(v[:, 1])), 1.0))


def offset_polygons(V: np.ndarray, d: float) -> np.ndarray:
    """`offset_polygon` of many CCW convex polygons of K vertices each, V (G,K,2) [m], by d >= 0
    in one pass: (G,K,2), vertex k the meeting point of edges k-1 and k pushed out by d (the
    mitred offset {x : n_k . x <= b_k + d}; an outward offset keeps every edge)."""
    V = np.asarray(V, dtype=float)
    if d < 0:
        raise ValueError("offset_polygons: d must be >= 0 (an inward offset may drop edges)")
    G, K = V.shape[:2]
    e = np.roll(V, -1, axis=1) - V
    ln = np.hypot(e[..., 0], e[..., 1])
    n = np.stack([e[..., 1] / ln, -e[..., 0] / ln], axis=2)  # as polygon_halfplanes
    b = n[..., 0] * V[..., 0] + n[..., 1] * V[..., 1] + d
    prev = (np.arange(G)[:, None] * K + (np.arange(K) - 1) % K).reshape(-1)
    return offset_halfplanes(n.reshape(-1, 2), b.reshape(-1), True, prev=prev).reshape(G, K, 2)


def offset_halfplanes(n: np.ndarray, b: np.ndarray, keep_edges: bool, scale: float = 1.0,
                      prev: np.ndarray | None = None) -> np.ndarray | None:
    """Vertices of the convex polygon {z : n_k . z <= b_k} (unit normals (K,2) in CCW edge order).

    keep_edges (an outward offset of a convex polygon): vertex k is the intersection of lines k-1
    and k (Cramer's rule); `prev` (K,) optionally names line k's predecessor, so many polygons'
    edges stacked in one array are offset in one call (each predecessor within its own polygon).
    Otherwise edges may vanish: the feasible pairwise intersections, ordered by angle, or None if
    empty/degenerate. `scale` [m] sets the feasibility tolerance.
    """
    K = len(n)
    if keep_edges:
        j = np.roll(np.arange(K), 1) if prev is None else prev
        det = n[j, 0] * n[:, 1] - n[j, 1] * n[:, 0]
        x = (b[j] * n[:, 1] - n[j, 1] * b) / det
        y = (n[j, 0] * b - b[j] * n[:, 0]) / det
        return np.stack([x, y], axis=1)
    ii, jj = np.triu_indices(K, 1)
    M = np.stack([n[ii], n[jj]], axis=1)
    det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
    ok = np.abs(det) > 1e-12
    p = np.linalg.solve(M[ok], np.stack([b[ii[ok]], b[jj[ok]]], axis=1)[..., None])[..., 0]
    feas = np.all(p @ n.T <= b + 1e-9 * scale, axis=1)
    p = p[feas]
    if len(p) < 3:
        return None
    c = p.mean(axis=0)
    p = p[np.argsort(np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0]))]
    keep = np.linalg.norm(p - np.roll(p, 1, axis=0), axis=1) > 1e-9 * scale
    p = p[keep]
    if len(p) < 3 or _polygon_signed_area(p) <= 1e-12 * scale * scale:
        return None
    return p


def chebyshev_radius(prism: Prism) -> float:
    """Radius [m] of the largest ball inside the prism: min(half height, footprint inradius).

    It is also the most the prism can shrink (A z <= b - r) before it becomes empty.
    """
    hz = 0.5 * (prism.z_max - prism.z_min)
    if prism.is_box:
        return float(min(hz, prism.box_half[0], prism.box_half[1]))
    v = prism.footprint
    n, b = polygon_halfplanes(v)
    K = len(v)
    # LP max r s.t. n_k . p + r <= b_k: the optimum is a vertex, fixed by 3 independent constraints.
    tri = np.array([(i, j, k) for i in range(K) for j in range(i + 1, K) for k in range(j + 1, K)])
    M = np.concatenate([n[tri], np.ones(tri.shape + (1,))], axis=2)  # (T,3,3) rows [n, 1]
    ok = np.abs(np.linalg.det(M)) > 1e-12
    sol = np.linalg.solve(M[ok], b[tri[ok]][..., None])[..., 0]
    scale = max(float(np.ptp(v[:, 0])), float(np.ptp(v[:, 1])), 1.0)
    feas = np.all(sol[:, :2] @ n.T + sol[:, 2:3] <= b + 1e-9 * scale, axis=1)
    r2 = float(np.max(sol[feas, 2]))
    return float(min(hz, r2))


OBSTACLE_TYPES: tuple[type, ...] = (Prism,)  # registry: every class implementing `Obstacle`


@functools.lru_cache(maxsize=64)
def _true_faces(K: int) -> tuple[np.ndarray, np.ndarray]:
    """Active sets (local face indices, -1 padded) of the faces of a K-gon prism: 6K+2 of them."""
    top, bot = K, K + 1
    faces = [(k, -1, -1) for k in range(K + 2)]
    for k in range(K):
        k1 = (k + 1) % K
        faces += [(k, k1, -1), (k, top, -1), (k, bot, -1), (k, k1, top), (k, k1, bot)]
    f = np.array(faces, dtype=np.int64)
    f.setflags(write=False)
    return f, None


def _prism_face_tables(K: int, is_box: bool, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True faces, and all independent plane intersections (a shrinking box keeps its faces)."""
    f, _ = _true_faces(K)
    if is_box:
        return f, f
    top, bot = K, K + 1
    allsets = [(k, -1, -1) for k in range(K + 2)]
    for k in range(K):
        allsets += [(k, top, -1), (k, bot, -1)]
    n = A[:K, :2]
    for i in range(K):
        for j in range(i + 1, K):
            if abs(n[i, 0] * n[j, 1] - n[i, 1] * n[j, 0]) > 1e-9:
                allsets += [(i, j, -1), (i, j, top), (i, j, bot)]
    return f, np.array(allsets, dtype=np.int64)


@dataclass(frozen=True)
class PackedHalfspaces:
    """The one flattening of an obstacle set's half-spaces (world frame).

    A (F,3) unit outward normals, b (F,) [m]; obstacle i owns rows offsets[i]:offsets[i+1];
    center (N,3) [m], radius (N,) [m] its bounding sphere; kinds (N,) type tags; obstacles the
    objects themselves (for the per-type extras the scan and the planner add).
    """

    A: np.ndarray
    b: np.ndarray
    offsets: np.ndarray
    center: np.ndarray
    radius: np.ndarray
    kinds: tuple[str, ...]
    obstacles: tuple

    @property
    def n(self) -> int:
        return len(self.kinds)

    def contains(self, points) -> np.ndarray:
        """(M,N) bool: points (M,3) [m] in the closed obstacle i (max over its rows of A p - b <= 0)."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        if self.n == 0:
            return np.zeros((len(p), 0), dtype=bool)
        vals = p @ self.A.T - self.b
        return np.maximum.reduceat(vals, self.offsets[:-1], axis=1) <= 0.0


def pack_halfspaces(obstacles) -> PackedHalfspaces:
    """Pack an ObstacleSet (or a sequence of `Obstacle`s): one call per obstacle of each protocol method."""
    obs = tuple(obstacles.prisms if isinstance(obstacles, ObstacleSet) else obstacles)
    As, bs, off, cs, rs = [], [], [0], [], []
    for o in obs:
        A, b = o.halfspaces()
        c, r = o.bounding_sphere()
        As.append(np.asarray(A, dtype=float))
        bs.append(np.asarray(b, dtype=float))
        off.append(off[-1] + len(b))
        cs.append(np.asarray(c, dtype=float))
        rs.append(float(r))
    n = len(obs)
    return PackedHalfspaces(
        A=np.ascontiguousarray(np.vstack(As)) if n else np.zeros((0, 3)),
        b=np.ascontiguousarray(np.concatenate(bs)) if n else np.zeros(0),
        offsets=np.asarray(off, dtype=np.int64),
        center=np.array(cs, dtype=float).reshape(n, 3),
        radius=np.array(rs, dtype=float),
        kinds=tuple(o.kind for o in obs),
        obstacles=obs,
    )


class IdentityCache:
    """Values derived from frozen objects (an `ObstacleSet`, a `Prism`), cached by the object's
    identity and dropped when it is collected (weak reference). The objects' arrays must not be
    mutated in place afterwards. Objects that cannot be weakly referenced are not cached."""

    def __init__(self):
        self._entries: dict[int, tuple[weakref.ref, object]] = {}

    def get(self, obj, build):
        """build(obj), computed once per live object."""
        key = id(obj)
        hit = self._entries.get(key)
        if hit is not None and hit[0]() is obj:
            return hit[1]
        value = build(obj)
        try:
            ref = weakref.ref(obj, lambda _r, k=key, d=self._entries: d.pop(k, None))
        except TypeError:
            return value
        self._entries[key] = (ref, value)
        return value

    def __len__(self) -> int:
        return len(self._entries)
