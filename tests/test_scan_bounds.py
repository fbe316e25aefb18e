"""stages.scan.bounds against independent computations: numpy face products, the support
function written out, and the certified scan's clearance (the bound never exceeds it)."""

import dataclasses

import numpy as np
import shapely

from sutm.stages.geometry import ObstacleSet, Prism
from sutm.stages.scan import REG_REL, scan_tube
from sutm.stages.risk import stack_halfspaces
from sutm.stages.scan.bounds import tube_bounds, tube_radius
from sutm.stages.tube import compute_tube


def _prisms(rng, n):
    out = []
    for i in range(n):
        if i % 2:
            out.append(Prism.box(f"b{i}", rng.uniform(-50, 50, 2), rng.uniform(1, 20, 2), 0.0, rng.uniform(5, 60),
                                 yaw=rng.uniform(-3, 3)))
        else:  # a random convex footprint (hull of random points, counter-clockwise)
            pts = rng.normal(0, rng.uniform(2, 15), (12, 2)) + rng.uniform(-50, 50, 2)
            hull = shapely.orient_polygons(shapely.convex_hull(shapely.multipoints(pts)))
            fp = np.asarray(shapely.get_coordinates(hull))[:-1]
            z0 = rng.uniform(0, 20)
            out.append(Prism(name=f"p{i}", footprint=fp, z_min=z0, z_max=z0 + rng.uniform(1, 40)))
    return out


def test_bounds_equal_the_formulas_and_never_exceed_the_scan():
    rng = np.random.default_rng(11)
    for trial in range(15):
        prisms = _prisms(rng, 7)
        tab = stack_halfspaces([p.halfspaces() for p in prisms])
        M = 40
        t = np.arange(M) * 0.2
        a, b = rng.uniform(-70, 70, 3), rng.uniform(-70, 70, 3)
        a[2], b[2] = rng.uniform(-5, 70, 2)
        centre = a + (b - a) * np.linspace(0, 1, M)[:, None]
        G = rng.normal(0, rng.uniform(0.1, 3.0), (M, 3, 3)) * rng.uniform(0.05, 1, 3)
        tube = compute_tube(t, centre, G @ np.swapaxes(G, 1, 2), 0.999)
        reg = REG_REL * np.maximum(np.trace(tube.cov, axis1=1, axis2=2), 1.0)
        radius = np.sqrt(tube.semi_axes[:, 2] ** 2 + tube.c2 * reg) * (1 + 1e-9) + 1e-9
        assert np.allclose(tube_radius(tube), np.sqrt(tube.semi_axes[:, 2] ** 2 + tube.c2 * reg), rtol=1e-15, atol=0)
        sep, lb = tube_bounds(tube, *tab)
        full = scan_tube(tube, ObstacleSet(prisms=tuple(prisms)))
        for o, p in enumerate(prisms):
            A, bb = p.halfspaces()
            g = A @ tube.center.T - bb[:, None]  # (K, M)
            assert np.allclose(sep[:, o], g.max(axis=0), rtol=0, atol=1e-10)
            h = np.sqrt(tube.c2 * (np.einsum("ki,mij,kj->km", A, tube.cov, A) + reg[None]))
            assert np.isclose(lb[o], np.min(np.max(g - h, axis=0)), rtol=0, atol=1e-7)
            assert lb[o] >= np.min(g.max(axis=0) - radius) - 1e-9  # at least the bounding-ball bound
            if np.isfinite(full.clearance[o]):
                assert lb[o] <= full.clearance[o] + 1e-9
            if not full.safe and np.isfinite(full.first_violation_t[o]):
                assert lb[o] <= 1e-9


def test_bounds_empty_inputs():
    box = Prism.box("a", (0, 0), (2, 2), 0, 5)
    A, b, starts = stack_halfspaces([box.halfspaces()])
    tube = compute_tube(np.arange(3.0), np.zeros((3, 3)), np.tile(np.eye(3), (3, 1, 1)), 0.999)
    sep, lb = tube_bounds(tube, A, b, starts[:0])
    assert sep.shape == (3, 0) and lb.shape == (0,)
    empty = dataclasses.replace(tube, t=tube.t[:0], index=tube.index[:0], center=tube.center[:0], cov=tube.cov[:0],
                                semi_axes=tube.semi_axes[:0], rotation=tube.rotation[:0])
    sep, lb = tube_bounds(empty, A, b, starts)
    assert sep.shape == (0, 1) and np.isinf(lb).all()
