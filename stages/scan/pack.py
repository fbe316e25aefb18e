"""Packing of obstacles for the scan kernels: halfspaces, face tables, bounding spheres, bounds.

Built on the one obstacle packing of `sutm.stages.geometry.pack_halfspaces`; adds the active-set
tables of the face enumeration and the constants of the cheap clearance lower bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import IdentityCache, ObstacleSet, Prism, pack_halfspaces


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


def regularization(cov: np.ndarray) -> np.ndarray:
    """(...,) [m^2] the scan's regularization eps = REG_REL max(trace, 1 m^2) of each 3x3 covariance
    (the checked ellipsoid uses Sigma + eps I)."""
    return REG_REL * np.maximum(np.trace(np.asarray(cov, float), axis1=-2, axis2=-1), 1.0)


def regularize_cov(cov: np.ndarray) -> np.ndarray:
    """(N,3,3) symmetrised Sigma + eps*I, eps = 1e-12*max(trace, 1) [m^2] per matrix."""
    S = np.asarray(cov, dtype=float)
    S = 0.5 * (S + np.swapaxes(S, -1, -2))
    return S + regularization(S)[..., None, None] * np.eye(3)


_PACK_CACHE = IdentityCache()


def _packed(obstacles: ObstacleSet | Prism) -> PackedObstacles:
    """pack_obstacles of an ObstacleSet or a single Prism, cached by object identity
    (`geometry.IdentityCache`: both are frozen)."""
    return _PACK_CACHE.get(obstacles, lambda o: pack_obstacles((o,) if isinstance(o, Prism) else o))



_PER_OBSTACLE = ("ref", "rho", "cheb", "isbox", "lbk", "lbb", "zlo", "zhi", "cyaw", "syaw", "half")


def _concat(pieces: list[PackedObstacles]) -> PackedObstacles:
    """The packings one after the other (tables are local to each obstacle: only offsets shift)."""
    def offs(name):
        d = np.concatenate([np.diff(getattr(p, name)) for p in pieces])
        return np.concatenate([[0], np.cumsum(d)]).astype(np.int64)

    cat = {f: np.ascontiguousarray(np.concatenate([getattr(p, f) for p in pieces])) for f in
           _PER_OBSTACLE + ("A", "b", "fsets", "fsize", "asets", "asize")}
    return PackedObstacles(n=sum(p.n for p in pieces), foff=offs("foff"), fsoff=offs("fsoff"), asoff=offs("asoff"),
                           max_faces=max((p.max_faces for p in pieces), default=0), **cat)


def select(pk: PackedObstacles, idx) -> PackedObstacles:
    """The packing of the obstacles idx (indices into pk, any order), tables re-sliced (no repacking)."""
    idx = np.asarray(idx, dtype=np.int64)

    def rows(off, arr):
        cnt = off[idx + 1] - off[idx]
        sel = np.repeat(off[idx], cnt) + (np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt))
        return np.ascontiguousarray(arr[sel]), np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)

    A, foff = rows(pk.foff, pk.A)
    b, _ = rows(pk.foff, pk.b)
    fsets, fsoff = rows(pk.fsoff, pk.fsets)
    fsize, _ = rows(pk.fsoff, pk.fsize)
    asets, asoff = rows(pk.asoff, pk.asets)
    asize, _ = rows(pk.asoff, pk.asize)
    take = {f: np.ascontiguousarray(getattr(pk, f)[idx]) for f in _PER_OBSTACLE}
    return PackedObstacles(n=len(idx), A=A, b=b, foff=foff, fsets=fsets, fsize=fsize, fsoff=fsoff, asets=asets,
                           asize=asize, asoff=asoff, max_faces=int(np.max(np.diff(foff), initial=0)), **take)


def _pack_boxes(boxes) -> PackedObstacles:
    """`pack_obstacles` of box prisms in bulk: the same floating-point operations, element by element,
    as `Prism.halfspaces`, `bounding_sphere`, `chebyshev_radius`, `face_tables` and `pack_obstacles`
    (bit-identical, tested), without a Python call per box."""
    from ..geometry import _true_faces

    G = len(boxes)
    V = np.stack([p.footprint for p in boxes])                       # (G,4,2)
    zmin = np.array([p.z_min for p in boxes], dtype=float)
    zmax = np.array([p.z_max for p in boxes], dtype=float)
    e = np.roll(V, -1, axis=1) - V
    ln = np.hypot(e[..., 0], e[..., 1])
    nrm = np.stack([e[..., 1] / ln, -e[..., 0] / ln], axis=2)       # polygon_halfplanes
    bside = nrm[..., 0] * V[..., 0] + nrm[..., 1] * V[..., 1]
    A = np.zeros((G, 6, 3))
    A[:, :4, :2] = nrm
    A[:, 4, 2] = 1.0
    A[:, 5, 2] = -1.0
    b = np.concatenate([bside, zmax[:, None], -zmin[:, None]], axis=1)
    c2 = V.mean(axis=1)                                              # bounding_sphere
    r2 = np.max(np.linalg.norm(V - c2[:, None, :], axis=2), axis=1)
    hz = 0.5 * (zmax - zmin)
    ref = np.column_stack([c2, 0.5 * (zmax + zmin)])
    rho = np.hypot(r2, hz)
    bl = np.stack([A[g] @ ref[g] for g in range(G)])                 # the same matmul as pack_obstacles
    bl = b - bl
    half = np.stack([p.box_half for p in boxes])
    cheb = np.minimum(np.minimum(hz, half[:, 0]), half[:, 1])        # chebyshev_radius (box)
    nn = A[:, :-2, :2]                                               # _kappa2
    cosang = np.clip(np.sum(nn * np.roll(nn, -1, axis=1), axis=2), -1.0, 1.0)
    lbk = np.cos(0.5 * np.max(np.arccos(cosang), axis=1))
    yaw = np.array([p.box_yaw for p in boxes], dtype=float)
    f, _ = _true_faces(4)
    fs = np.ascontiguousarray(np.tile(f, (G, 1)))
    fsz = np.tile(_sizes(f), G)
    off6 = np.arange(G + 1, dtype=np.int64) * 6
    offf = np.arange(G + 1, dtype=np.int64) * len(f)
    return PackedObstacles(
        n=G, ref=ref, rho=rho, cheb=cheb, isbox=np.ones(G, dtype=np.bool_), lbk=lbk, lbb=np.max(bl[:, :-2], axis=1),
        zlo=zmin - ref[:, 2], zhi=zmax - ref[:, 2], cyaw=np.cos(yaw), syaw=np.sin(yaw), half=half,
        A=np.ascontiguousarray(A.reshape(-1, 3)), b=np.ascontiguousarray(bl.reshape(-1)), foff=off6,
        fsets=fs, fsize=fsz, fsoff=offf, asets=fs.copy(), asize=fsz.copy(), asoff=offf.copy(), max_faces=6,
    )


def pack_prisms(prisms) -> PackedObstacles:
    """`pack_obstacles(prisms)` (bit-identical), boxes in bulk and every other prism through its
    cached single packing (`_packed(prism)`): fast for a subset of a large city."""
    prisms = tuple(prisms)
    if not prisms:
        return pack_obstacles(())
    isb = np.array([p.is_box and len(p.footprint) == 4 for p in prisms])
    pieces, order = [], []
    bi = np.flatnonzero(isb)
    if len(bi):
        pieces.append(_pack_boxes([prisms[i] for i in bi]))
        order.append(bi)
    for i in np.flatnonzero(~isb):
        pieces.append(_packed(prisms[i]))
        order.append(np.array([i]))
    big = _concat(pieces)
    pos = np.empty(len(prisms), dtype=np.int64)
    pos[np.concatenate(order)] = np.arange(len(prisms))
    return select(big, pos)
