"""Numpy mesh and line helpers for the viewer (no scene-library calls here)."""

from __future__ import annotations

import numpy as np


def ccw(footprint: np.ndarray) -> np.ndarray:
    """The footprint (K, 2) in counter-clockwise order (seen from +z)."""
    fp = np.asarray(footprint, dtype=float).reshape(-1, 2)
    x, y = fp[:, 0], fp[:, 1]
    area2 = np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    return fp[::-1].copy() if area2 < 0 else fp


def footprint_groups(footprints: list) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Footprints grouped by vertex count K >= 3: [(K, indices (M,), counter-clockwise
    footprints (M, K, 2))], vectorized `ccw` (one pass over the list, numpy per group)."""
    by_k: dict[int, list[int]] = {}
    arrs = [np.asarray(fp, dtype=float).reshape(-1, 2) for fp in footprints]
    for i, a in enumerate(arrs):
        if len(a) >= 3:
            by_k.setdefault(len(a), []).append(i)
    out = []
    for k, idx in sorted(by_k.items()):
        fp = np.stack([arrs[i] for i in idx])
        x, y = fp[..., 0], fp[..., 1]
        area2 = np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)
        fp[area2 < 0] = fp[area2 < 0, ::-1]
        out.append((k, np.asarray(idx), fp))
    return out


def extrude(footprint: np.ndarray, z_min: float, z_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed prism over a convex footprint: vertices (2K, 3) float32, faces (4K-4, 3) uint32.

    Faces wind outward (counter-clockwise seen from outside); the caps are fans (convex footprint).
    """
    fp = ccw(footprint)
    k = len(fp)
    if k < 3:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    bottom = np.column_stack([fp, np.full(k, z_min)])
    top = np.column_stack([fp, np.full(k, z_max)])
    verts = np.concatenate([bottom, top]).astype(np.float32)
    i = np.arange(k)
    j = (i + 1) % k
    sides = np.concatenate([np.column_stack([i, j, j + k]), np.column_stack([i, j + k, i + k])])
    fan = np.arange(1, k - 1)
    top_cap = np.column_stack([np.full(k - 2, k), fan + k, fan + k + 1])
    bottom_cap = np.column_stack([np.zeros(k - 2, int), fan + 1, fan])
    faces = np.concatenate([sides, top_cap, bottom_cap]).astype(np.uint32)
    return verts, faces


def merge(meshes: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate (vertices, faces) pairs into one mesh."""
    verts, faces, off = [], [], 0
    for v, f in meshes:
        if not len(v):
            continue
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    if not verts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.uint32)


def icosphere(subdivisions: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: subdivision 0 has 12 vertices / 20 faces, 1 has 42 / 80, 2 has 162 / 320."""
    p = (1.0 + 5 ** 0.5) / 2.0
    v = [(-1, p, 0), (1, p, 0), (-1, -p, 0), (1, -p, 0), (0, -1, p), (0, 1, p), (0, -1, -p), (0, 1, -p),
         (p, 0, -1), (p, 0, 1), (-p, 0, -1), (-p, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
         (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [np.array(x, float) / np.linalg.norm(x) for x in v]
    faces = f
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return np.array(verts, np.float32), np.array(faces, np.uint32)


def polyline_segments(points: np.ndarray) -> np.ndarray:
    """Consecutive segments (N-1, 2, 3) of a polyline (N, 3); rows with NaN are dropped."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    seg = np.stack([p[:-1], p[1:]], axis=1)
    return seg[np.all(np.isfinite(seg), axis=(1, 2))].astype(np.float32)


def stride_index(n: int, stride: int) -> np.ndarray:
    """Every stride-th index of range(n), always including the last one."""
    idx = np.arange(0, n, max(1, int(stride)))
    if n and idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    return idx


def many_polylines(paths: np.ndarray) -> np.ndarray:
    """Segments (S*(K-1), 2, 3) of S polylines (S, K, 3)."""
    p = np.asarray(paths, dtype=float)
    if p.ndim != 3 or p.shape[1] < 2:
        return np.zeros((0, 2, 3), np.float32)
    seg = np.stack([p[:, :-1], p[:, 1:]], axis=2).reshape(-1, 2, 3)
    return seg[np.all(np.isfinite(seg), axis=(1, 2))].astype(np.float32)


def lift(xy: np.ndarray, z: float) -> np.ndarray:
    """(…, 2) horizontal points at height z -> (…, 3)."""
    xy = np.asarray(xy, dtype=float)
    return np.concatenate([xy, np.full(xy.shape[:-1] + (1,), z)], axis=-1)


def nice_step(span: float, target_cells: int = 12) -> float:
    """A 1-2-5 grid step giving about target_cells cells over span."""
    raw = max(span, 1e-9) / target_cells
    mag = 10 ** np.floor(np.log10(raw))
    for m in (1, 2, 5, 10):
        if m * mag >= raw:
            return float(m * mag)
    return float(10 * mag)


def camera_pose(lo: np.ndarray, hi: np.ndarray, fov: float,
                direction=(-0.3, -1.0, 0.55), aspect: float = 1.3,
                margin: float = 1.06) -> tuple[np.ndarray, np.ndarray]:
    """Camera position and look-at framing the box [lo, hi] seen from `direction`.

    fov is the vertical field of view [rad]; aspect the usable width/height of the view (the
    control panel covers part of the window). Every box corner is fitted in perspective: a corner
    at lateral offsets (a, b) and depth c towards the camera needs distance >= max(|a|/tan_h,
    |b|/tan_v) + c.
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    center = 0.5 * (lo + hi)
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(-d, up)
    right /= np.linalg.norm(right)
    vup = np.cross(right, -d)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    rel = corners - center
    tan_v = np.tan(fov / 2) / margin
    tan_h = tan_v * aspect
    need = np.maximum(np.abs(rel @ right) / tan_h, np.abs(rel @ vup) / tan_v) + rel @ d
    dist = max(float(np.max(need)), 5.0)
    return center + d * dist, center


def simplify_polyline(points: np.ndarray, tol: float) -> np.ndarray:
    """Indices of a Douglas–Peucker simplification of a polyline (N, 3) [m]: every dropped point
    lies within `tol` [m] of the kept chord that spans it (endpoints always kept; rows with
    NaN must be removed first). Sorted, unique."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    n = len(p)
    if n <= 2:
        return np.arange(n)
    keep = np.zeros(n, bool)
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        seg = p[b] - p[a]
        rel = p[a + 1:b] - p[a]
        L2 = float(seg @ seg)
        if L2 > 0:
            s = np.clip(rel @ seg / L2, 0.0, 1.0)
            d2 = np.sum((rel - s[:, None] * seg) ** 2, axis=1)
        else:
            d2 = np.sum(rel ** 2, axis=1)
        i = int(np.argmax(d2))
        if d2[i] > tol * tol:
            m = a + 1 + i
            keep[m] = True
            stack += [(a, m), (m, b)]
    return np.flatnonzero(keep)


def extrude_many(footprints: list, z_min, z_max, bottom: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """One mesh of closed prisms over convex footprints (list of (K_i, 2)) from z_min[i] to
    z_max[i] [m]; the same faces as `extrude` per prism (outward winding), vectorized over the
    prisms of each vertex count. bottom=False leaves out the bottom caps (never seen from
    above the ground: the level of detail of distant buildings). Vertices float32, faces uint32."""
    z0 = np.asarray(z_min, float).reshape(-1)
    z1 = np.asarray(z_max, float).reshape(-1)
    verts, faces, off = [], [], 0
    for k, idx, fp in footprint_groups(footprints):        # fp (M, k, 2)
        m = len(idx)
        bot = np.concatenate([fp, np.broadcast_to(z0[idx][:, None, None], (m, k, 1))], axis=2)
        top = np.concatenate([fp, np.broadcast_to(z1[idx][:, None, None], (m, k, 1))], axis=2)
        v = np.concatenate([bot, top], axis=1).reshape(-1, 3)  # prism j: rows 2k*j .. 2k*j + 2k-1
        i_ = np.arange(k)
        j_ = (i_ + 1) % k
        fan = np.arange(1, k - 1)
        parts = [np.column_stack([i_, j_, j_ + k]), np.column_stack([i_, j_ + k, i_ + k]),
                 np.column_stack([np.full(k - 2, k), fan + k, fan + k + 1])]
        if bottom:
            parts.append(np.column_stack([np.zeros(k - 2, int), fan + 1, fan]))
        tmpl = np.concatenate(parts)                            # (F, 3), one prism
        f = tmpl[None, :, :] + (off + 2 * k * np.arange(m))[:, None, None]
        verts.append(v)
        faces.append(f.reshape(-1, 3))
        off += len(v)
    if not verts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.uint32)


def roofs(footprints: list, z_top) -> tuple[np.ndarray, np.ndarray]:
    """Top caps only of prisms over convex footprints at heights z_top[i] [m] (facing +z): the
    coarsest level of detail of distant buildings. Vertices float32, faces uint32."""
    z = np.asarray(z_top, float).reshape(-1)
    verts, faces, off = [], [], 0
    for k, idx, fp in footprint_groups(footprints):
        m = len(idx)
        v = np.concatenate([fp, np.broadcast_to(z[idx][:, None, None], (m, k, 1))], axis=2).reshape(-1, 3)
        fan = np.arange(1, k - 1)
        tmpl = np.column_stack([np.zeros(k - 2, int), fan, fan + 1])
        verts.append(v)
        faces.append((tmpl[None] + (off + k * np.arange(m))[:, None, None]).reshape(-1, 3))
        off += len(v)
    if not verts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.uint32)


def grid_segments(center, size, cell: float, section_every: int, z: float, cell_rgb, section_rgb):
    """A square-celled ground grid as line segments: points (N, 2, 3) [m] and per-point colours
    (N, 2, 3) uint8. Lines every `cell` [m] over the rectangle of `size` (sx, sy) around `center`
    (x, y) at height z, aligned to multiples of `cell`; every `section_every`-th line (multiples of
    section_every * cell) in section_rgb, the others in cell_rgb."""
    cx, cy = float(center[0]), float(center[1])
    hx, hy = 0.5 * float(size[0]), 0.5 * float(size[1])
    segs, cols = [], []
    for axis, (c, h, oc, oh) in enumerate(((cx, hx, cy, hy), (cy, hy, cx, hx))):
        k0, k1 = int(np.ceil((c - h) / cell)), int(np.floor((c + h) / cell))
        for k in range(k0, k1 + 1):
            u = k * cell
            a, b = [u, oc - oh], [u, oc + oh]
            if axis == 1:
                a, b = a[::-1], b[::-1]
            segs.append([[a[0], a[1], z], [b[0], b[1], z]])
            cols.append([section_rgb if k % section_every == 0 else cell_rgb] * 2)
    return np.asarray(segs, np.float32).reshape(-1, 2, 3), np.asarray(cols, np.uint8).reshape(-1, 2, 3)


def ground_quads(segments: np.ndarray, colors: np.ndarray, width: float):
    """Horizontal line segments (N, 2, 3) [m] as flat quads `width` [m] wide lying in their own
    plane (z up): vertices (4N, 3), faces (2N, 3) counter-clockwise seen from above, per-face
    colours (2N, 3) (each segment's first point's colour)."""
    seg = np.asarray(segments, float).reshape(-1, 2, 3)
    d = seg[:, 1] - seg[:, 0]
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    side = np.column_stack([-d[:, 1], d[:, 0], np.zeros(len(d))]) * (0.5 * float(width))
    v = np.stack([seg[:, 0] - side, seg[:, 1] - side, seg[:, 1] + side, seg[:, 0] + side], axis=1).reshape(-1, 3)
    b = 4 * np.arange(len(seg))[:, None]
    f = np.concatenate([b + [0, 1, 2], b + [0, 2, 3]], axis=1).reshape(-1, 3)
    col = np.repeat(np.asarray(colors, np.uint8).reshape(-1, 2, 3)[:, 0], 2, axis=0)
    return v, f.astype(np.uint32), col


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of unit quaternions (N, 4) in (w, x, y, z) order."""
    q = np.asarray(q, float)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], axis=1)


def tube_envelope(center: np.ndarray, semi_axes: np.ndarray, quat_wxyz: np.ndarray,
                  sides: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """One closed surface around a run of ellipsoids (centres (N, 3) [m] along a path, semi-axes
    (N, 3) [m] in the body frame, body-to-world rotations (N, 4) wxyz): at each centre, a ring that
    is the ellipsoid's outline projected on the plane normal to the path (the boundary of the
    ellipsoid's shadow along the path, so the surface contains each ellipsoid's section there),
    consecutive rings joined, the two ends closed by cones reaching the end ellipsoids' extent
    along the path. Outward-facing triangles (counter-clockwise seen from outside), so drawn
    front side only it covers each pixel about once, where N overlapping ellipsoids cover it up to
    N times. Returns (vertices (V, 3) float32, faces (F, 3) uint32); empty for N < 2."""
    c = np.asarray(center, float)
    n = len(c)
    if n < 2:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    R = quat_to_matrix(quat_wxyz)
    a2 = np.asarray(semi_axes, float) ** 2
    cov = np.einsum("nij,nj,nkj->nik", R, a2, R)  # shape matrices: x^T cov^-1 x <= 1
    tan = np.gradient(c, axis=0)
    norm = np.linalg.norm(tan, axis=1)
    for k in range(n):  # a vehicle hovering in place: keep the previous direction
        if norm[k] < 1e-9:
            tan[k] = tan[k - 1] if k else np.array([1.0, 0.0, 0.0])
            norm[k] = np.linalg.norm(tan[k])
    tan /= norm[:, None]
    # ring frames by parallel transport (no twist between consecutive rings)
    u = np.zeros((n, 3))
    ref = np.array([0.0, 0.0, 1.0]) if abs(tan[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    prev = ref - tan[0] * (ref @ tan[0])
    for k in range(n):
        w = prev - tan[k] * (prev @ tan[k])
        if np.linalg.norm(w) < 1e-6:
            w = np.cross(tan[k], [1.0, 0.0, 0.0] if abs(tan[k, 0]) < 0.9 else [0.0, 1.0, 0.0])
        u[k] = prev = w / np.linalg.norm(w)
    v = np.cross(tan, u)
    B = np.stack([u, v], axis=2)                         # (n, 3, 2)
    S = np.einsum("nji,njk,nkl->nil", B, cov, B)         # projected outline, 2x2
    lam, V = np.linalg.eigh(S)
    E = np.einsum("nij,nj,nkj->nik", V, np.sqrt(np.maximum(lam, 0.0)), V)
    th = 2 * np.pi * np.arange(sides) / sides
    circle = np.stack([np.cos(th), np.sin(th)])          # (2, sides)
    rings = c[:, None, :] + np.einsum("nij,njk,ks->nsi", B, E, circle)
    reach = np.sqrt(np.einsum("ni,nij,nj->n", tan, cov, tan))  # extent along the path
    tips = np.stack([c[0] - reach[0] * tan[0], c[-1] + reach[-1] * tan[-1]])
    verts = np.concatenate([rings.reshape(-1, 3), tips])
    k = np.arange(n - 1)[:, None] * sides
    j = np.arange(sides)[None, :]
    a, b = k + j, k + (j + 1) % sides                    # ring k
    a2_, b2_ = a + sides, b + sides                      # ring k + 1
    # (u, v, tan) is right-handed and the ring runs counter-clockwise about tan: this order
    # faces outward
    side = np.concatenate([np.stack([a, b, b2_], -1).reshape(-1, 3), np.stack([a, b2_, a2_], -1).reshape(-1, 3)])
    t0, t1 = n * sides, n * sides + 1
    first = np.stack([np.full(sides, t0), (j[0] + 1) % sides, j[0]], -1)
    last = np.stack([np.full(sides, t1), (n - 1) * sides + j[0], (n - 1) * sides + (j[0] + 1) % sides], -1)
    faces = np.concatenate([side, first, last])
    return verts.astype(np.float32), faces.astype(np.uint32)


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs [start, stop) of True in a boolean array."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.flatnonzero(np.diff(m.astype(np.int8)))
    return list(zip(d[::2].tolist(), d[1::2].tolist()))

