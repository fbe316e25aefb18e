"""Packing of obstacles for the scan kernels: halfspaces, face tables, bounding spheres, bounds.

Built on the one obstacle packing of `sutm.stages.geometry.pack_halfspaces`; adds the active-set
tables of the face enumeration and the constants of the cheap clearance lower bounds.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from ..geometry import ObstacleSet, Prism, pack_halfspaces


def _kappa2(A: np.ndarray) -> float:
    """min over horizontal unit u of max over side normals n_k.u = cos(largest exterior angle / 2) > 0.

    Then max_k (n_k.x - b_k) >= kappa2 * |x - c| - max_k (b_k - n_k.c) for every x, c in the plane.
    """
    n = A[:-2, :2]
    cosang = np.clip(np.sum(n * np.roll(n, -1, axis=0), axis=1), -1.0, 1.0)
    return float(np.cos(0.5 * float(np.max(np.arccos(cosang)))))


@dataclass(frozen=True)
class PackedObstacles:
    """Flattened halfspaces and face tables of an ObstacleSet (built once, reused by the kernels).

    Per obstacle o: ref[o] bounding-sphere centre [m], rho[o] its radius [m], b relative to ref,
    cheb[o] Chebyshev radius [m]; for the cheap clearance bound: isbox, box yaw cos/sin, half
    sizes [m]; for polygons kappa2 (lbk), B_xy (lbb) [m] and z_min, z_max relative to ref [m].
    """

    n: int
    ref: np.ndarray
    rho: np.ndarray
    cheb: np.ndarray
    isbox: np.ndarray
    lbk: np.ndarray
    lbb: np.ndarray
    zlo: np.ndarray
    zhi: np.ndarray
    cyaw: np.ndarray
    syaw: np.ndarray
    half: np.ndarray
    A: np.ndarray
    b: np.ndarray
    foff: np.ndarray
    fsets: np.ndarray
    fsize: np.ndarray
    fsoff: np.ndarray
    asets: np.ndarray
    asize: np.ndarray
    asoff: np.ndarray
    max_faces: int


def _sizes(sets: np.ndarray) -> np.ndarray:
    return (sets >= 0).sum(1).astype(np.int64)


def pack_obstacles(obstacles) -> PackedObstacles:
    """Pack obstacles for the scan kernels (tens of us per prism; `scan_tube` caches it per ObstacleSet).

    Reads the one packing `pack_halfspaces` plus each obstacle's `chebyshev_radius` and
    `face_tables`; b is stored relative to each bounding-sphere centre (local coordinates)."""
    hs = pack_halfspaces(obstacles)
    n = hs.n
    chebs, isbox, lbk, lbb, zlo, zhi, cyaw, syaw, half = ([] for _ in range(9))
    bs, fs, als = [], [], []
    fsoff, asoff = [0], [0]
    for i, p in enumerate(hs.obstacles):
        A = hs.A[hs.offsets[i]:hs.offsets[i + 1]]
        c = hs.center[i]
        bl = hs.b[hs.offsets[i]:hs.offsets[i + 1]] - A @ c
        f, a = p.face_tables()
        box = hs.kinds[i] == "box"
        chebs.append(p.chebyshev_radius())
        isbox.append(box)
        lbk.append(_kappa2(A))
        lbb.append(float(np.max(bl[:-2])))
        zlo.append(p.z_min - c[2])
        zhi.append(p.z_max - c[2])
        cyaw.append(np.cos(p.box_yaw) if box else 1.0)
        syaw.append(np.sin(p.box_yaw) if box else 0.0)
        half.append(p.box_half if box else np.zeros(3))
        bs.append(bl)
        fs.append(f)
        als.append(a)
        fsoff.append(fsoff[-1] + len(f))
        asoff.append(asoff[-1] + len(a))

    def cat(x, shape, dtype=float):
        return np.ascontiguousarray(np.concatenate(x)) if x else np.zeros(shape, dtype=dtype)

    fsets = cat(fs, (0, 3), np.int64)
    asets = cat(als, (0, 3), np.int64)
    return PackedObstacles(
        n=n,
        ref=np.ascontiguousarray(hs.center),
        rho=np.ascontiguousarray(hs.radius),
        cheb=np.array(chebs, dtype=float),
        isbox=np.array(isbox, dtype=np.bool_),
        lbk=np.array(lbk, dtype=float),
        lbb=np.array(lbb, dtype=float),
        zlo=np.array(zlo, dtype=float),
        zhi=np.array(zhi, dtype=float),
        cyaw=np.array(cyaw, dtype=float),
        syaw=np.array(syaw, dtype=float),
        half=np.array(half, dtype=float).reshape(n, 3),
        A=np.ascontiguousarray(hs.A),
        b=cat(bs, (0,)),
        foff=hs.offsets,
        fsets=fsets,
        fsize=_sizes(fsets),
        fsoff=np.array(fsoff, dtype=np.int64),
        asets=asets,
        asize=_sizes(asets),
        asoff=np.array(asoff, dtype=np.int64),
        max_faces=int(np.max(np.diff(hs.offsets), initial=0)),
    )


REG_REL = 1e-12  # covariance regularisation: Sigma + REG_REL * max(trace, 1 m^2) * I


def regularize_cov(cov: np.ndarray) -> np.ndarray:
    """(N,3,3) symmetrised Sigma + eps*I, eps = 1e-12*max(trace, 1) [m^2] per matrix."""
    S = np.asarray(cov, dtype=float)
    S = 0.5 * (S + np.swapaxes(S, -1, -2))
    tr = np.trace(S, axis1=-2, axis2=-1)
    eps = REG_REL * np.maximum(tr, 1.0)
    return S + eps[..., None, None] * np.eye(3)


_PACK_CACHE: dict[int, tuple[weakref.ref, PackedObstacles]] = {}


def _packed(obstacles: ObstacleSet | Prism) -> PackedObstacles:
    """pack_obstacles of an ObstacleSet or a single Prism, cached by object identity.

    Both are frozen; the cache assumes their arrays are not mutated in place afterwards.
    """
    key = id(obstacles)
    hit = _PACK_CACHE.get(key)
    if hit is not None and hit[0]() is obstacles:
        return hit[1]
    packed = pack_obstacles((obstacles,) if isinstance(obstacles, Prism) else obstacles)
    try:
        ref = weakref.ref(obstacles, lambda _r, k=key: _PACK_CACHE.pop(k, None))
    except TypeError:
        return packed
    _PACK_CACHE[key] = (ref, packed)
    return packed

