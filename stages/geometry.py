"""Obstacle geometry: convex vertical prisms in the world frame.

Frame: ENU-like world frame, metres; x and y horizontal, z up. Every obstacle sutm knows is a
convex polygon footprint (counter-clockwise vertices in the x-y plane) extruded between a base
height and a top height. Axis-aligned cuboids and cuboids rotated about the vertical are prisms
with four footprint vertices; `is_box` marks them so the scan can use an exact box method.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _polygon_signed_area(vertices: np.ndarray) -> float:
    x, y = vertices[:, 0], vertices[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def convexity_problem(vertices: np.ndarray) -> str | None:
    """Why `vertices` (K,2) is not a strictly convex simple polygon, or None if it is."""
    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
        return "needs at least 3 vertices [x, y]"
    if not np.all(np.isfinite(v)):
        return "vertices must be finite numbers"
    area = _polygon_signed_area(v)
    scale = max(float(np.ptp(v[:, 0])), float(np.ptp(v[:, 1])), 1e-300)
    if abs(area) <= 1e-12 * scale * scale:
        return "has zero area"
    if area < 0:
        v = v[::-1]
    e = np.roll(v, -1, axis=0) - v
    lengths = np.hypot(e[:, 0], e[:, 1])
    if np.any(lengths <= 1e-9 * scale):
        return "has repeated vertices"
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
        e = np.roll(v, -1, axis=0) - v
        n = np.stack([e[:, 1], -e[:, 0]], axis=1)  # outward for CCW
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        b_side = np.sum(n * v, axis=1)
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


@dataclass(frozen=True)
class ObstacleSet:
    """All obstacles of a scenario, in scenario order."""

    prisms: tuple[Prism, ...] = field(default_factory=tuple)

    def __len__(self) -> int:
        return len(self.prisms)

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.prisms]
