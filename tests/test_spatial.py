"""The grid spatial index (stages/spatial.py) against brute force on random cities.

Every query must return exactly the brute-force set of its exact test over all obstacles (the
index is only allowed to skip work, never a candidate): boxes and polygons of mixed sizes, very
large buildings spanning many cells (and the `big` list), boxes and queries placed exactly on cell
boundaries, zero-size queries, empty results, and a geometric check that the padded boxes are a
superset of the true footprints.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sutm.stages.geometry import ObstacleSet, Prism
from sutm.stages.spatial import GridIndex, index_obstacles, obstacle_boxes, segment_box_distance, segment_meets_box


def random_city(rng, n: int, span: float = 2000.0, on_grid: float | None = None) -> ObstacleSet:
    prisms = []
    for i in range(n):
        c = rng.uniform(-span / 2, span / 2, 2)
        if on_grid is not None:   # centres and sizes on multiples of the cell: faces on cell boundaries
            c = np.round(c / on_grid) * on_grid
        big = rng.random() < 0.03
        size = rng.uniform(200.0, 900.0, 2) if big else rng.uniform(2.0, 40.0, 2)
        if on_grid is not None:
            size = np.maximum(np.round(size / on_grid), 1) * on_grid
        base = float(rng.choice([0.0, 0.0, rng.uniform(0, 50)]))
        top = base + float(rng.uniform(5, 150))
        kind = rng.integers(3)
        if kind == 0 or on_grid is not None:
            prisms.append(Prism.box(f"o{i}", c, size, base, top))
        elif kind == 1:
            prisms.append(Prism.box(f"o{i}", c, size, base, top, float(rng.uniform(-3, 3))))
        else:
            k = int(rng.integers(3, 9))
            r = 0.5 * float(size.max())
            ang = np.sort(rng.uniform(0, 2 * math.pi, k))
            ang = np.linspace(0, 2 * math.pi, k, endpoint=False) + ang[0]
            prisms.append(Prism.polygon(f"o{i}", np.stack([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang)], 1),
                                        base, top))
    return ObstacleSet(prisms=tuple(prisms))


def brute_spheres(ix: GridIndex, c, r):
    c = np.asarray(c, float).reshape(-1, 3)
    r = np.broadcast_to(np.asarray(r, float), (len(c),))
    out = []
    for i in range(len(c)):
        d = np.maximum(np.maximum(ix.lo - c[i], c[i] - ix.hi), 0.0)
        hit = np.flatnonzero(np.einsum("ij,ij->i", d, d) <= r[i] * r[i])
        out.extend((i, j) for j in hit)
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def brute_segments(ix: GridIndex, a, b, r):
    out = []
    for s in range(len(a)):
        qlo = np.minimum(a[s], b[s]) - r
        qhi = np.maximum(a[s], b[s]) + r
        hit = np.flatnonzero(np.all((ix.lo[:, :2] <= qhi) & (qlo <= ix.hi[:, :2]), axis=1))
        out.extend((s, j) for j in hit)
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def brute_corridor(ix: GridIndex, poly, w, z0, z1):
    poly = np.asarray(poly, float)
    a, b = (poly[:-1], poly[1:]) if len(poly) > 1 else (poly, poly)
    hits = set()
    for j in range(ix.n):
        if not (ix.lo[j, 2] <= z1 and z0 <= ix.hi[j, 2]):
            continue
        d = segment_box_distance(a, b, np.repeat(ix.lo[j:j + 1, :2], len(a), 0), np.repeat(ix.hi[j:j + 1, :2], len(a), 0))
        if np.min(d) <= w:
            hits.add(j)
    return np.array(sorted(hits), dtype=np.int64)


def _queries(rng, M, span):
    c = np.column_stack([rng.uniform(-span / 2 - 100, span / 2 + 100, (M, 2)), rng.uniform(-20, 200, M)])
    r = rng.choice([0.0, 0.5, 3.0, 20.0, 150.0], M) * rng.uniform(0.5, 1.5, M)
    return c, r


@pytest.mark.parametrize("seed", range(6))
def test_spheres_and_points_equal_brute_force(seed):
    rng = np.random.default_rng(seed)
    obs = random_city(rng, int(rng.integers(1, 400)))
    ix = index_obstacles(obs, cell=[None, 7.0, 50.0, 333.0, None, 1.0][seed])
    c, r = _queries(rng, 300, 2000.0)
    got = ix.spheres(c, r)
    assert np.array_equal(got, brute_spheres(ix, c, r))
    assert np.all(np.diff(got[:, 0] * ix.n + got[:, 1]) > 0)   # sorted by query then obstacle, unique
    assert np.array_equal(ix.near_points(c, 7.5), brute_spheres(ix, c, 7.5))
    assert np.array_equal(ix.near_points_any(c, 7.5), np.unique(brute_spheres(ix, c, 7.5)[:, 1]))


@pytest.mark.parametrize("seed", range(4))
def test_cell_boundary_placements(seed):
    """Faces, sphere centres and radii exactly on cell boundaries (touching counts as meeting)."""
    rng = np.random.default_rng(100 + seed)
    cell = 10.0
    obs = random_city(rng, 150, span=400.0, on_grid=cell)
    ix = index_obstacles(obs, cell=cell, pad=0.0)
    lo, hi = obstacle_boxes(obs)
    # spheres centred on cell corners / faces with radius reaching exactly to a face
    c = np.column_stack([np.round(rng.uniform(-220, 220, (400, 2)) / cell) * cell, rng.uniform(0, 100, 400)])
    r = rng.choice([0.0, cell, 2 * cell, 0.5 * cell], 400)
    assert np.array_equal(ix.spheres(c, r), brute_spheres(ix, c, r))
    # a point exactly on a box face meets it (distance 0)
    k = int(rng.integers(len(obs)))
    p = np.array([[hi[k, 0], 0.5 * (lo[k, 1] + hi[k, 1]), 0.5 * (lo[k, 2] + hi[k, 2])]])
    assert k in ix.spheres(p, 0.0)[:, 1]
    a = np.round(rng.uniform(-220, 220, (200, 2)) / cell) * cell
    b = a + np.round(rng.uniform(-30, 30, (200, 2)) / cell) * cell
    assert np.array_equal(ix.segments_2d(a, b, 0.0), brute_segments(ix, a, b, 0.0))


@pytest.mark.parametrize("seed", range(5))
def test_segments_and_corridor_equal_brute_force(seed):
    rng = np.random.default_rng(200 + seed)
    obs = random_city(rng, int(rng.integers(20, 300)))
    ix = index_obstacles(obs, cell=[None, 13.0, 120.0, 2.0, None][seed])
    a = rng.uniform(-1100, 1100, (150, 2))
    b = a + rng.normal(0, [5.0, 40.0, 300.0][seed % 3], (150, 2))
    r = rng.uniform(0, 30)
    assert np.array_equal(ix.segments_2d(a, b, r), brute_segments(ix, a, b, r))
    poly = np.cumsum(rng.normal(0, 200, (int(rng.integers(1, 8)), 2)), axis=0)
    w = float(rng.uniform(0, 60))
    z0 = float(rng.uniform(0, 60))
    z1 = z0 + float(rng.uniform(0, 40))
    assert np.array_equal(ix.corridor(poly, w, z0, z1), brute_corridor(ix, poly, w, z0, z1))
    assert np.array_equal(ix.corridor(poly, w), brute_corridor(ix, poly, w, -np.inf, np.inf))


def test_boxes_contain_the_footprints_and_big_buildings():
    rng = np.random.default_rng(7)
    obs = random_city(rng, 200)
    big = Prism.box("huge", [0.0, 0.0], [5000.0, 3000.0], 0.0, 300.0)
    obs = ObstacleSet(prisms=obs.prisms + (big,))
    ix = index_obstacles(obs, cell=20.0)
    assert len(obs) - 1 in ix.big               # spans far more than max_cells cells
    assert len(ix.items) < 200 * 16             # ... and is not registered cell by cell
    for k, pr in enumerate(obs.prisms):
        assert np.all(pr.footprint >= ix.lo[k, :2]) and np.all(pr.footprint <= ix.hi[k, :2])
        assert ix.lo[k, 2] <= pr.z_min and pr.z_max <= ix.hi[k, 2]
    c, r = _queries(rng, 200, 6000.0)
    assert np.array_equal(ix.spheres(c, r), brute_spheres(ix, c, r))
    a = rng.uniform(-3000, 3000, (50, 2))
    assert np.array_equal(ix.segments_2d(a, a + 10.0, 2.0), brute_segments(ix, a, a + 10.0, 2.0))
    # a query far wider than the grid takes every obstacle as a candidate, still exact
    assert np.array_equal(ix.spheres([[0.0, 0.0, 50.0]], 1e6), brute_spheres(ix, [[0.0, 0.0, 50.0]], 1e6))


def test_true_intersections_are_never_missed():
    """A sphere touching a footprint vertex (not just the box) is found: the AABB contains it."""
    rng = np.random.default_rng(3)
    obs = random_city(rng, 100)
    ix = index_obstacles(obs)
    for k, pr in enumerate(obs.prisms):
        v = pr.footprint[int(rng.integers(len(pr.footprint)))]
        c = np.array([[v[0] + 2.0, v[1], 0.5 * (pr.z_min + pr.z_max)]])
        assert k in ix.spheres(c, 2.0)[:, 1]
        assert k in ix.corridor(np.array([v + [0.0, 3.0], v + [0.0, 9.0]]), 3.0, pr.z_max, pr.z_max + 5.0)


def test_empty_and_degenerate_inputs():
    ix = GridIndex.build(np.zeros((0, 3)), np.zeros((0, 3)))
    assert ix.spheres([[0, 0, 0]], 5.0).shape == (0, 2)
    assert ix.corridor([[0, 0], [1, 1]], 1.0).shape == (0,)
    one = GridIndex.build([[0, 0, 0]], [[1, 1, 1]])
    assert one.spheres(np.zeros((0, 3)), 1.0).shape == (0, 2)
    assert np.array_equal(one.spheres([[0.5, 0.5, 0.5], [5, 5, 5]], 0.0), [[0, 0]])
    assert np.array_equal(one.corridor([[3.0, 0.5]], 2.0), [0])          # a single point
    assert one.corridor([[3.0, 0.5]], 1.9).shape == (0,)
    with pytest.raises(ValueError):
        one.spheres([[0, 0, np.nan]], 1.0)
    with pytest.raises(ValueError):
        GridIndex.build([[0, 0, 0]], [[-1, 1, 1]])


def test_segment_geometry_helpers():
    lo, hi = np.array([[0.0, 0.0]]), np.array([[2.0, 1.0]])
    assert segment_meets_box([[-1, 0.5]], [[3, 0.5]], lo, hi)[0]
    assert not segment_meets_box([[-1, 2.0]], [[3, 2.5]], lo, hi)[0]
    assert segment_box_distance([[-1, 2.0]], [[3, 2.0]], lo, hi)[0] == pytest.approx(1.0)
    assert segment_box_distance([[3, 3]], [[4, 4]], lo, hi)[0] == pytest.approx(math.hypot(1, 2))
    # the closest point is a box corner against the segment's interior
    assert segment_box_distance([[3, 0]], [[0, 3]], lo, hi)[0] == pytest.approx(0.0)
    assert segment_box_distance([[4, 0]], [[0, 4]], lo, hi)[0] == pytest.approx(1 / math.sqrt(2))


def test_queries_are_chunked_and_still_exact(monkeypatch):
    """Many wide queries are processed in bounded chunks; the result is the same."""
    from sutm.stages import spatial
    rng = np.random.default_rng(11)
    obs = random_city(rng, 300)
    ix = index_obstacles(obs, cell=15.0)
    c, r = _queries(rng, 400, 2000.0)
    r = r * 5
    whole = ix.spheres(c, r)
    assert np.array_equal(whole, brute_spheres(ix, c, r))
    chunks = list(ix._chunks(c[:, :2] - r[:, None], c[:, :2] + r[:, None], budget=500))
    assert len(chunks) > 3 and chunks[0].start == 0 and chunks[-1].stop == len(c)
    assert all(a.stop == b.start for a, b in zip(chunks, chunks[1:]))
    monkeypatch.setattr(spatial, "_CHUNK_BUDGET", 500)
    assert np.array_equal(ix.spheres(c, r), whole)
    a = c[:, :2]
    assert np.array_equal(ix.segments_2d(a, a + 30.0, 20.0), brute_segments(ix, a, a + 30.0, 20.0))


def test_ellipsoid_bounding_radii_contain_the_ellipsoids():
    from sutm.stages.spatial import ellipsoid_bounding_radii

    rng = np.random.default_rng(5)
    A = rng.normal(0, 2, (50, 3, 3))
    S = A @ np.swapaxes(A, 1, 2)
    c2 = 16.2662
    r = ellipsoid_bounding_radii(S, c2)
    for k in range(50):
        w, V = np.linalg.eigh(S[k])
        u = rng.normal(size=(200, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        surface = (V @ (np.sqrt(c2 * w)[:, None] * u.T)).T        # points with Mahalanobis^2 = c2
        assert np.all(np.linalg.norm(surface, axis=1) <= r[k] * (1 + 1e-12))
        assert r[k] == pytest.approx(np.sqrt(c2 * w[-1]))


# ---------------------------------------------------------------- shared index, MC selection (issue 19)

def _grid(n=12, pitch=60.0, seed=0):
    rng = np.random.default_rng(seed)
    prisms = []
    for i in range(n):
        for j in range(n):
            c = np.array([i * pitch, j * pitch])
            if (i + j) % 5 == 0:
                ang = np.linspace(0, 2 * np.pi, 6, endpoint=False) + rng.uniform(0, 1)
                prisms.append(Prism.polygon(f"p{i}_{j}", c + 15 * np.c_[np.cos(ang), np.sin(ang)], 0.0, 50.0))
            else:
                prisms.append(Prism.box(f"b{i}_{j}", c, rng.uniform(20, 36, 2), 0.0, rng.uniform(18, 120),
                                        rng.uniform(0, 1.4) if (i + j) % 3 == 0 else 0.0))
    return ObstacleSet(prisms=tuple(prisms))


def test_obstacle_spheres_and_the_sphere_index_superset():
    from sutm.stages.spatial import obstacle_index, obstacle_spheres

    city = _grid()
    c, r = obstacle_spheres(city)
    for k, p in enumerate(city.prisms):
        c0, r0 = p.bounding_sphere()
        np.testing.assert_allclose(c[k], c0, rtol=0, atol=1e-9)
        assert abs(r[k] - r0) <= 1e-9
    oi = obstacle_index(city)
    assert obstacle_index(city) is oi  # cached per set
    rng = np.random.default_rng(1)
    q = np.c_[rng.uniform(-100, 800, (300, 2)), rng.uniform(0, 150, 300)]
    rad = rng.uniform(0, 80, 300)
    got = oi.spheres.spheres(q, rad)
    exact = np.linalg.norm(q[:, None] - c[None], axis=2) <= rad[:, None] + r[None]
    have = np.zeros_like(exact)
    have[got[:, 0], got[:, 1]] = True
    assert np.all(have[exact])  # every obstacle whose bounding sphere the ball meets


def test_monte_carlo_obstacle_selection_changes_no_count():
    """Far copies of a city are left out of the MC's collision test; the counts are those of a run
    that tests every obstacle (run_monte_carlo with the selection disabled)."""
    import dataclasses

    import sutm.stages.mc as mc_mod
    from bench.common import prepared
    from sutm.pipeline.run import plan_evaluator

    prep = prepared("city.yaml")
    far = [dataclasses.replace(p, name=p.name + "_far", footprint=p.footprint + 5000.0,
                               box_center=None if p.box_center is None else p.box_center + [5000.0, 5000.0, 0.0])
           for p in prep.obstacles.prisms]
    obs = ObstacleSet(prisms=prep.obstacles.prisms + tuple(far))
    ev = plan_evaluator(prep)
    nom = ev.simulate(prep.desired, prep.grid)
    lc = ev.propagate(nom)
    sel = mc_mod.reachable_obstacles(obs, nom.x_fine[:, :3], mc_mod.divergence_radius2(lc, nom.grid.n_out)[0],
                                     nom.grid.lc_substeps)
    assert sel is not None and set(sel.tolist()) <= set(range(len(prep.obstacles))) and len(sel) > 0
    a = mc_mod.run_monte_carlo(prep.model, prep.params, nom, prep.P0, obs, 256, 7, 0, lc=lc)
    orig = mc_mod.reachable_obstacles
    try:
        mc_mod.reachable_obstacles = lambda *args, **kw: None
        b = mc_mod.run_monte_carlo(prep.model, prep.params, nom, prep.P0, obs, 256, 7, 0, lc=lc)
    finally:
        mc_mod.reachable_obstacles = orig
    np.testing.assert_array_equal(a.collision_count, b.collision_count)
    assert a.any_collision_count == b.any_collision_count and a.collision_count.sum() > 0
    np.testing.assert_array_equal(a.cov, b.cov)


def test_identity_cache_builds_once_per_live_object_and_forgets_dead_ones():
    """The obstacle-set caches (packing, spatial index): one build per live object, a new build for
    a new object with equal contents, the entry gone when the object is collected."""
    import gc

    from sutm.stages.geometry import IdentityCache, ObstacleSet, Prism

    cache, calls = IdentityCache(), []

    def build(o):
        calls.append(o)
        return len(o.prisms)

    a = ObstacleSet(prisms=(Prism.box("a", (0.0, 0.0), (2.0, 2.0), 0.0, 5.0),))
    assert cache.get(a, build) == 1 and cache.get(a, build) == 1 and len(calls) == 1
    b = ObstacleSet(prisms=a.prisms)
    cache.get(b, build)
    assert len(calls) == 2 and len(cache) == 2
    del a, b
    calls.clear()
    gc.collect()
    assert len(cache) == 0


@pytest.mark.parametrize("seed", range(4))
def test_near_points_any_dense_path_equals_the_grid_path(seed):
    """Few (point, obstacle) pairs take the direct test (spatial.DENSE_PAIRS): the same obstacles as
    the grid query, radii 0 and points exactly on a padded box's face included."""
    from sutm.stages import spatial

    rng = np.random.default_rng(100 + seed)
    obs = random_city(rng, int(rng.integers(1, 12)))
    ix = index_obstacles(obs)
    c, r = _queries(rng, int(rng.integers(1, 60)), 600.0)
    c[: min(3, len(c)), :2] = ix.hi[0, :2] + np.r_[r[0], 0.0][: 2]  # on the face, at distance r (or inside)
    assert len(c) * ix.n <= spatial.DENSE_PAIRS
    got = ix.near_points_any(c, r)
    assert np.array_equal(got, np.unique(ix.spheres(c, r)[:, 1]))
    assert np.array_equal(got, np.unique(brute_spheres(ix, c, r)[:, 1]))
    with pytest.raises(ValueError):
        ix.near_points_any(c, -1.0)
