"""Tests of stages/scan.py against independent checks.

Independent references: closed forms (sphere vs face/edge/corner), scipy SLSQP from several starts,
random points in the prism (every one must score >= c*^2), OSQP, the numpy box-frame method, and
for the clearance a brentq root of c*^2(grown prism) = c^2 on explicitly grown prisms.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq, linprog, minimize
from scipy.spatial.transform import Rotation

from sutm.stages.geometry import ObstacleSet, Prism, chebyshev_radius
from sutm.stages.scan import (
    OsqpProjector,
    clearance_to_prism,
    mahalanobis_bounds,
    mahalanobis_to_prism,
    pack_obstacles,
    regularize_cov,
    scan_tube,
)
from sutm.stages.tube import beta_c2, compute_tube

C2 = beta_c2(0.999)

BOX = Prism.box("box", (0.0, 0.0), (4.0, 6.0), 0.0, 10.0)
ROT_BOX = Prism.box("rot", (3.0, -2.0), (8.0, 3.0), 2.0, 7.0, yaw=0.7)
PENTA = Prism.polygon("penta", [[0, 0], [10, 0], [12, 5], [5, 9], [-1, 4]], 0.0, 20.0)
TRI = Prism.polygon("tri", [[0, 0], [6, 1], [2, 5]], 1.0, 4.0)
HEPTA = Prism.polygon(
    "hepta", np.c_[20 + 7 * np.cos(np.arange(7) * 2 * np.pi / 7 + 0.3), 5 * np.sin(np.arange(7) * 2 * np.pi / 7 + 0.3)], 0, 9
)
PRISMS = [BOX, ROT_BOX, PENTA, TRI, HEPTA]


def random_covs(rng, n, lo=0.05, hi=5.0):
    R = Rotation.random(n, random_state=int(rng.integers(2**31))).as_matrix()
    s = np.exp(rng.uniform(np.log(lo), np.log(hi), (n, 3)))
    return np.einsum("nij,nj,nkj->nik", R, s**2, R)


def centres_near(rng, prism, n, spread=6.0):
    c, r = prism.bounding_sphere()
    return c + rng.normal(size=(n, 3)) * (0.5 * r + spread)


def slsqp_c2(m, S, prism, starts):
    """Independent minimum of (z-m)^T S^-1 (z-m) over the prism by SLSQP from several starts."""
    A, b = prism.halfspaces()
    Q = np.linalg.inv(S)
    sc = 1.0 / np.trace(Q)
    best = np.inf
    for z0 in starts:
        r = minimize(
            lambda z: sc * (z - m) @ Q @ (z - m),
            z0,
            jac=lambda z: 2 * sc * Q @ (z - m),
            constraints=[{"type": "ineq", "fun": lambda z: b - A @ z, "jac": lambda z: -A}],
            method="SLSQP",
            options={"ftol": 1e-16, "maxiter": 1000},
        )
        if np.all(A @ r.x <= b + 1e-7):
            best = min(best, float((r.x - m) @ Q @ (r.x - m)))
    return best


def points_in_prism(rng, prism, n):
    lo = np.r_[prism.footprint.min(0), prism.z_min]
    hi = np.r_[prism.footprint.max(0), prism.z_max]
    z = rng.uniform(lo, hi, (n, 3))
    A, b = prism.halfspaces()
    return z[np.all(z @ A.T <= b, axis=1)]


def bisect_clearance(m, S, prism, c2, solver="exact"):
    """Reference interval for d: brentq on c*^2(prism.grown(d)) = c2 over explicitly grown prisms.

    Returns (lo, hi) with d in [lo, hi]: a tight bracket from brentq, or [-r, -r + 1e-4] when even the
    prism shrunk to almost nothing (r = Chebyshev radius) still meets the ellipsoid.
    """
    r = chebyshev_radius(prism)

    def f(d):
        g = prism.grown(d)
        if solver == "osqp":
            return OsqpProjector(g).solve(m, S)[0][0] - c2
        return mahalanobis_to_prism(m, S, g)[0] - c2

    lo = -r + 1e-4
    if f(lo) <= 0:
        return -r, lo
    hi = 1.0
    while f(hi) > 0:
        hi *= 2.0
    x = brentq(f, lo, hi, xtol=1e-12, rtol=1e-14)
    tol = 1e-9 if solver == "exact" else 1e-6
    return x - tol, x + tol


# ---------------------------------------------------------------- closed forms


@pytest.mark.parametrize("method", ["exact", "box", "osqp"])
def test_sphere_vs_box_face_edge_corner(method):
    # BOX spans x in [-2,2], y in [-3,3], z in [0,10]; sphere covariance sigma^2 I
    sigma = 0.7
    cases = [
        ((5.0, 1.0, 4.0), 3.0**2),  # face x = 2
        ((5.0, 7.0, 4.0), 3.0**2 + 4.0**2),  # vertical edge
        ((1.0, -5.0, 13.0), 2.0**2 + 3.0**2),  # top edge
        ((-4.0, -6.0, -2.0), 2.0**2 + 3.0**2 + 2.0**2),  # corner
    ]
    m = np.array([c[0] for c in cases])
    S = np.broadcast_to(sigma**2 * np.eye(3), (len(cases), 3, 3))
    got = mahalanobis_to_prism(m, S, BOX, method=method)
    want = np.array([c[1] for c in cases]) / sigma**2
    np.testing.assert_allclose(got, want, rtol=1e-9 if method != "osqp" else 1e-7)


def test_sphere_vs_rotated_box_and_polygon_closed_form():
    # a point straight out from the middle of an edge of a rotated box / polygon side
    for prism in [ROT_BOX, PENTA, HEPTA]:
        A, b = prism.halfspaces()
        v = prism.footprint
        mid = 0.5 * (v[0] + v[1])
        zmid = 0.5 * (prism.z_min + prism.z_max)
        m = np.r_[mid + 2.5 * A[0, :2], zmid]
        S = (0.5**2 * np.eye(3))[None]
        assert mahalanobis_to_prism(m, S, prism)[0] == pytest.approx(2.5**2 / 0.25, rel=1e-10)
        # and over a footprint vertex, above the top: vertex distance
        m2 = np.r_[v[2] + 0.0, prism.z_max + 1.5]
        assert mahalanobis_to_prism(m2, S, prism)[0] == pytest.approx(1.5**2 / 0.25, rel=1e-10)


def test_inside_and_on_boundary_is_zero():
    S = np.broadcast_to(np.eye(3), (3, 3, 3))
    m = np.array([[0.0, 0.0, 5.0], [2.0, 0.0, 5.0], [2.0, 3.0, 10.0]])  # inside, face, corner
    for method in ["exact", "box", "osqp"]:
        np.testing.assert_array_equal(mahalanobis_to_prism(m, S, BOX, method=method), 0.0)
    c = PENTA.bounding_sphere()[0]
    assert mahalanobis_to_prism(c, np.eye(3), PENTA)[0] == 0.0


# ---------------------------------------------------------------- random cross-checks


@pytest.mark.parametrize("prism", PRISMS, ids=lambda p: p.name)
def test_exact_agrees_with_osqp_and_sampling(prism):
    rng = np.random.default_rng(hash(prism.name) % 2**32)
    n = 150
    m = centres_near(rng, prism, n)
    m[0] = prism.bounding_sphere()[0]  # one centre inside
    S = random_covs(rng, n, 0.1, 4.0)
    e = mahalanobis_to_prism(m, S, prism)
    o, z, ok = OsqpProjector(prism).solve(m, S)
    assert ok.all()
    assert np.all(e >= 0) and np.any(e == 0) and np.any(e > 0)
    np.testing.assert_allclose(o, e, rtol=1e-6, atol=1e-10)
    # random points of the prism never beat c*^2
    pts = points_in_prism(rng, prism, 4000)
    Q = np.linalg.inv(regularize_cov(S))
    d = pts[None, :, :] - m[:, None, :]
    vals = np.einsum("npi,nij,npj->np", d, Q, d).min(axis=1)
    assert np.all(vals >= e * (1 - 1e-12) - 1e-12)


@pytest.mark.parametrize("prism", [BOX, ROT_BOX, PENTA, TRI], ids=lambda p: p.name)
def test_exact_agrees_with_slsqp(prism):
    rng = np.random.default_rng(11)
    n = 25
    m = centres_near(rng, prism, n)
    S = random_covs(rng, n, 0.2, 3.0)
    e = mahalanobis_to_prism(m, S, prism)
    c, _ = prism.bounding_sphere()
    verts = np.c_[prism.footprint, np.full(len(prism.footprint), prism.z_max)]
    for i in range(n):
        if e[i] == 0:
            continue
        ref = slsqp_c2(m[i], regularize_cov(S[i]), prism, [c, verts[0], verts[len(verts) // 2]])
        assert e[i] <= ref * (1 + 1e-9) + 1e-12  # exact is never worse than a local solver
        assert e[i] == pytest.approx(ref, rel=1e-6)


def test_box_method_equals_exact_on_rotated_boxes():
    rng = np.random.default_rng(5)
    for k in range(6):
        box = Prism.box("b", rng.uniform(-20, 20, 2), rng.uniform(1, 30, 2), 0.0, rng.uniform(2, 60), rng.uniform(-3, 3))
        m = centres_near(rng, box, 200, spread=10.0)
        S = random_covs(rng, 200, 0.01, 20.0)
        np.testing.assert_allclose(
            mahalanobis_to_prism(m, S, box, "box"), mahalanobis_to_prism(m, S, box), rtol=1e-9, atol=1e-12
        )


@settings(max_examples=40, deadline=None)
@given(
    cx=st.floats(-50, 50), cy=st.floats(-50, 50), lx=st.floats(0.5, 40), ly=st.floats(0.5, 40),
    h=st.floats(0.5, 80), yaw=st.floats(-np.pi, np.pi), seed=st.integers(0, 2**31),
)  # fmt: skip
def test_property_box_method_equals_enumeration(cx, cy, lx, ly, h, yaw, seed):
    rng = np.random.default_rng(seed)
    box = Prism.box("b", (cx, cy), (lx, ly), 0.0, h, yaw)
    m = centres_near(rng, box, 20, spread=5.0)
    S = random_covs(rng, 20, 0.01, 10.0)
    e = mahalanobis_to_prism(m, S, box)
    np.testing.assert_allclose(mahalanobis_to_prism(m, S, box, "box"), e, rtol=1e-8, atol=1e-12)
    # c*^2 is a feasible value: never above the value at the box centre or at any corner
    A, b = box.halfspaces()
    Q = np.linalg.inv(regularize_cov(S))
    corners = np.array([[x, y, z] for x, y in box.footprint for z in (0.0, h)])
    d = corners[None] - m[:, None]
    assert np.all(e <= np.einsum("npi,nij,npj->np", d, Q, d).min(1) * (1 + 1e-9))  # cond(S) up to 1e6


def test_near_singular_covariance():
    # a flat covariance (no vertical uncertainty): beside the box it is the planar distance,
    # above the top it is enormous (regularised, not inf/nan)
    S = np.diag([1.0, 1.0, 0.0])[None]
    beside = mahalanobis_to_prism(np.array([5.0, 0.0, 5.0]), S, BOX)[0]
    assert beside == pytest.approx(9.0, rel=1e-9)
    above = mahalanobis_to_prism(np.array([0.0, 0.0, 11.0]), S, BOX)[0]
    assert np.isfinite(above) and above > 1e11
    # a needle along x pointing at the face: distance 3 along the needle
    R = np.zeros((1, 3, 3))
    R[0, 0, 0] = 4.0
    assert mahalanobis_to_prism(np.array([5.0, 0.0, 5.0]), R, BOX)[0] == pytest.approx(9.0 / 4.0, rel=1e-9)
    np.testing.assert_allclose(
        mahalanobis_to_prism(np.array([5.0, 0.0, 5.0]), R, BOX, "box"), 9.0 / 4.0, rtol=1e-9
    )


def test_zero_covariance_point():
    S = np.zeros((2, 3, 3))
    m = np.array([[0.0, 0.0, 1.0], [2.5, 0.0, 1.0]])
    e = mahalanobis_to_prism(m, S, BOX)
    assert e[0] == 0.0
    assert e[1] == pytest.approx(0.25 / 1e-12, rel=1e-9)  # eps = 1e-12 * max(trace, 1) m^2
    d = clearance_to_prism(m, S, BOX, C2)
    assert d[0] == pytest.approx(-1.0 - np.sqrt(C2 * 1e-12), abs=1e-8)  # 1 m above the base
    assert d[1] == pytest.approx(0.5 - np.sqrt(C2 * 1e-12), abs=1e-9)


# ---------------------------------------------------------------- clearance


def test_clearance_closed_form_sphere():
    sigma = 0.5
    c = np.sqrt(C2)
    S = np.broadcast_to(sigma**2 * np.eye(3), (4, 3, 3))
    m = np.array(
        [
            [2.0 + 5.0, 0.0, 5.0],  # face: d = 5 - c sigma
            [2.0 + 0.5, 0.0, 5.0],  # face, overlapping: d = 0.5 - c sigma < 0
            [0.0, 0.0, 5.0],  # deep inside the x-slab of half width 2: d = -(2 + c sigma) clipped at -2
            [2.0 + 3.0, 3.0 + 4.0, 5.0],  # vertical edge: the grown box's edge at (2+d, 3+d)
        ]
    )
    d = clearance_to_prism(m, S, BOX, C2)
    # (abs 1e-10: the regularisation eps = 1e-12 m^2 moves d by c*eps/(2 sigma) = 4e-12 m)
    assert d[0] == pytest.approx(5.0 - c * sigma, abs=1e-10)
    assert d[1] == pytest.approx(0.5 - c * sigma, abs=1e-10)
    assert d[2] == pytest.approx(-2.0, abs=1e-9)  # Chebyshev radius of BOX is 2
    # edge: sqrt((3-d)^2 + (4-d)^2) = c sigma
    ref = brentq(lambda x: np.hypot(3 - x, 4 - x) - c * sigma, -1.0, 3.0)
    assert d[3] == pytest.approx(ref, abs=1e-10)


@pytest.mark.parametrize("prism", PRISMS, ids=lambda p: p.name)
def test_clearance_agrees_with_bisection_on_grown_prism(prism):
    rng = np.random.default_rng(21)
    n = 25
    m = centres_near(rng, prism, n, spread=4.0)
    S = random_covs(rng, n, 0.05, 3.0)
    d = clearance_to_prism(m, S, prism, C2)
    assert np.any(d < 0) and np.any(d > 0)
    for i in range(n):
        lo, hi = bisect_clearance(m[i], S[i], prism, C2)
        assert lo - 1e-12 <= d[i] <= hi + 1e-12, (i, lo, hi, d[i])
    # the sign matches the verdict of c*^2 on the original prism
    e = mahalanobis_to_prism(m, S, prism)
    np.testing.assert_array_equal(d < 0, e < C2)


def test_clearance_osqp_bisection_spot_check():
    rng = np.random.default_rng(8)
    m = centres_near(rng, PENTA, 3, spread=3.0)
    S = random_covs(rng, 3, 0.3, 2.0)
    d = clearance_to_prism(m, S, PENTA, C2)
    for i in range(3):
        lo, hi = bisect_clearance(m[i], S[i], PENTA, C2, solver="osqp")
        assert lo <= d[i] <= hi


def test_many_sided_polygon_clearance_and_c2():
    # a 24-gon (a round tower): all three methods and the bisection agree, both signs of d
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    tower = Prism.polygon("tower", np.c_[8 * np.cos(ang), 5 * np.sin(ang)], 0.0, 40.0)
    rng = np.random.default_rng(13)
    m = centres_near(rng, tower, 12, spread=3.0)
    S = random_covs(rng, 12, 0.1, 2.0)
    e = mahalanobis_to_prism(m, S, tower)
    np.testing.assert_allclose(OsqpProjector(tower).solve(m, S)[0], e, rtol=1e-6, atol=1e-10)
    d = clearance_to_prism(m, S, tower, C2)
    assert np.any(d < 0) and np.any(d > 0)
    for i in range(12):
        lo, hi = bisect_clearance(m[i], S[i], tower, C2)
        assert lo - 1e-12 <= d[i] <= hi + 1e-12


def test_grown_prism_touches_the_ellipsoid():
    # at the returned d the grown prism has c*^2 = c^2 exactly
    rng = np.random.default_rng(9)
    for prism in [ROT_BOX, HEPTA]:
        m = centres_near(rng, prism, 10, spread=8.0)
        S = random_covs(rng, 10, 0.1, 2.0)
        d = clearance_to_prism(m, S, prism, C2)
        for i in np.flatnonzero(d > -chebyshev_radius(prism) + 1e-3):
            g = prism.grown(d[i])
            assert mahalanobis_to_prism(m[i], S[i], g)[0] == pytest.approx(C2, rel=1e-9)


# ---------------------------------------------------------------- geometry helpers


def test_grown_prism_geometry():
    g = ROT_BOX.grown(1.5)
    assert g.is_box and g.box_yaw == ROT_BOX.box_yaw
    np.testing.assert_allclose(g.box_half, ROT_BOX.box_half + 1.5)
    for p in [ROT_BOX, PENTA, HEPTA]:
        A, b = p.halfspaces()
        for d in [2.0, -0.8]:
            Ag, bg = p.grown(d).halfspaces()
            verts = np.array([[x, y, z] for x, y in p.grown(d).footprint for z in (p.z_min - d, p.z_max + d)])
            # every vertex of the grown prism lies in A z <= b + d, on >= 3 of its planes
            s = verts @ A.T - (b + d)
            assert np.all(s <= 1e-9)
            assert np.all(np.sum(np.abs(s) < 1e-9, axis=1) >= 3)
    # deep shrinking drops edges of a polygon
    tri_like = PENTA.grown(-3.5)
    assert len(tri_like.footprint) < len(PENTA.footprint)
    with pytest.raises(ValueError):
        PENTA.grown(-5.0)


@pytest.mark.parametrize("prism", PRISMS, ids=lambda p: p.name)
def test_chebyshev_radius_matches_linprog(prism):
    A, b = prism.halfspaces()
    res = linprog(np.r_[0, 0, 0, -1.0], A_ub=np.c_[A, np.ones(len(A))], b_ub=b, bounds=[(None, None)] * 4)
    assert chebyshev_radius(prism) == pytest.approx(-res.fun, abs=1e-9)


# ---------------------------------------------------------------- tube scan


def _tube_past(obstacles_center, n=120, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 30, n)
    mean = np.c_[np.linspace(-40, 40, n), np.full(n, 9.0), 5 + 2 * np.sin(t / 5)] + obstacles_center
    covs = random_covs(rng, n, 0.05, 1.0) * (scale * np.linspace(0.0, 1.0, n) ** 2)[:, None, None]
    return compute_tube(t, mean, covs, 0.999)


def test_scan_tube_matches_per_pair_functions():
    obs = ObstacleSet(prisms=(BOX, ROT_BOX, PENTA, TRI, HEPTA, Prism.box("far", (300, 300), (5, 5), 0, 5)))
    tube = _tube_past(np.zeros(3), scale=4.0)
    near = scan_tube(tube, obs)  # default: per-obstacle results within NEAR = 150 m of the tube
    res = scan_tube(tube, obs, near=np.inf)  # every obstacle
    assert res.c2star.shape == (len(tube), len(obs))
    assert near.near.tolist() == [True] * 5 + [False] and res.near.all()
    assert near.clearance[-1] == np.inf and np.isnan(near.clearance_t[-1]) and near.min_ratio[-1] == np.inf
    for f in ("clearance", "clearance_t", "min_ratio", "first_violation_t", "last_violation_t"):
        np.testing.assert_array_equal(getattr(near, f)[:5], getattr(res, f)[:5])
    np.testing.assert_array_equal(near.c2star, res.c2star)
    for o, p in enumerate(obs.prisms):
        e = mahalanobis_to_prism(tube.center, tube.cov, p)
        lo = mahalanobis_bounds(tube.center, tube.cov, p)[0]
        # min_ratio is the exact minimum over every checked time, prefiltered ones included, for
        # every obstacle the tube's spheres meet at least once (inf if they never do)
        if np.isfinite(res.c2star[:, o]).any():
            assert res.min_ratio[o] * tube.c2 == pytest.approx(lo.min(), rel=1e-12)
        else:
            assert res.min_ratio[o] == np.inf and lo.min() > tube.c2
        fin = np.isfinite(res.c2star[:, o])
        np.testing.assert_allclose(res.c2star[fin, o], e[fin], rtol=1e-12)
        assert np.all(e[~fin] > tube.c2)  # the prefilter only drops safe pairs
        d = clearance_to_prism(tube.center, tube.cov, p, tube.c2)
        assert res.clearance[o] == pytest.approx(d.min(), abs=1e-12)
        assert res.clearance_t[o] == tube.t[np.argmin(d)]
        v = lo < tube.c2
        assert np.array_equal(res.violation[:, o], v)
        if v.any():
            assert res.first_violation_t[o] == tube.t[np.flatnonzero(v)[0]]
            assert res.last_violation_t[o] == tube.t[np.flatnonzero(v)[-1]]
            assert res.clearance[o] < 0
        else:
            assert np.isnan(res.first_violation_t[o]) and np.isnan(res.last_violation_t[o])
            assert res.clearance[o] >= 0
    assert not np.isfinite(res.c2star[:, -1]).any() and res.min_ratio[-1] == np.inf
    assert res.safe == (not res.violation.any())
    assert res.names == tuple(obs.names)


def random_city(rng, n=60, extent=300.0):
    prisms = []
    for k in range(n):
        c = rng.uniform(0, extent, 2)
        h = rng.uniform(5, 60)
        if k % 4 == 0:
            nv = int(rng.integers(3, 9))
            ang = np.linspace(0, 2 * np.pi, nv, endpoint=False) + rng.uniform(-0.3, 0.3, nv) + rng.uniform(0, 6)
            r = rng.uniform(4, 20)
            prisms.append(Prism.polygon(f"p{k}", c + r * np.c_[np.cos(ang), rng.uniform(0.4, 1) * np.sin(ang)], 0, h))
        else:
            yaw = rng.uniform(-np.pi, np.pi) if k % 2 else 0.0
            prisms.append(Prism.box(f"b{k}", c, rng.uniform(3, 35, 2), rng.uniform(0, 3), h, yaw))
    return ObstacleSet(prisms=tuple(prisms))


@pytest.mark.parametrize("seed", [0, 1])
def test_scan_tube_pruning_is_exact_on_a_random_city(seed):
    # every pruned decision checked against brute force over all (time, obstacle) pairs
    rng = np.random.default_rng(seed)
    city = random_city(rng)
    n = 300
    t = np.linspace(0, 60, n)
    way = rng.uniform(0, 300, (4, 2))
    s = np.linspace(0, 3, n)
    xy = np.c_[np.interp(s, np.arange(4), way[:, 0]), np.interp(s, np.arange(4), way[:, 1])]
    mean = np.c_[xy, 20 + 10 * np.sin(s * 2)]
    cov = random_covs(rng, n, 0.2, 2.0) * (np.linspace(0, 3, n) ** 2)[:, None, None]
    tube = compute_tube(t, mean, cov, 0.999)
    res = scan_tube(tube, city)
    assert res.n_clearance < 0.2 * n * len(city)  # the pruning does prune
    for o, p in enumerate(city.prisms):
        e = mahalanobis_to_prism(tube.center, tube.cov, p)
        lo = mahalanobis_bounds(tube.center, tube.cov, p)[0]
        # min_ratio is the exact minimum over every checked time, prefiltered ones included, for
        # every obstacle the tube's spheres meet at least once (inf if they never do)
        if np.isfinite(res.c2star[:, o]).any():
            assert res.min_ratio[o] * tube.c2 == pytest.approx(lo.min(), rel=1e-12)
        else:
            assert res.min_ratio[o] == np.inf and lo.min() > tube.c2
        fin = np.isfinite(res.c2star[:, o])
        np.testing.assert_allclose(res.c2star[fin, o], e[fin], rtol=1e-12)
        assert np.all(e[~fin] > tube.c2)
        d = clearance_to_prism(tube.center, tube.cov, p, tube.c2)
        assert res.clearance[o] == d.min()
        assert res.clearance_t[o] == tube.t[np.argmin(d)] or d[np.searchsorted(tube.t, res.clearance_t[o])] == d.min()
    assert not res.safe and res.violation.any()  # this tube does hit something


def test_verdict_flips_at_the_threshold():
    # sphere of variance s2 beside the x = 2 face of BOX: c*^2 = dx^2 / s2
    s2 = 0.3
    for sign in (+1, -1):
        dx = np.sqrt(C2 * s2 * (1 + sign * 1e-9))
        n = 3
        mean = np.tile([2.0 + dx, 0.0, 5.0], (n, 1))
        cov = np.broadcast_to((s2 - 1e-12) * np.eye(3), (n, 3, 3))  # + eps = 1e-12 m^2 (trace < 1)
        tube = compute_tube(np.arange(n, dtype=float), mean, cov, 0.999)
        res = scan_tube(tube, ObstacleSet(prisms=(BOX,)))
        ratio = res.c2star[:, 0] / tube.c2
        np.testing.assert_allclose(ratio, 1 + sign * 1e-9, rtol=1e-12)
        assert res.safe == (sign > 0)
        assert (res.clearance[0] > 0) == (sign > 0)
        assert abs(res.clearance[0]) < 1e-8


def test_zero_covariance_start_inside_and_outside():
    n = 10
    mean = np.c_[np.linspace(5, 10, n), np.zeros(n), np.full(n, 5.0)]
    cov = np.einsum("n,ij->nij", np.linspace(0, 0.2, n), np.eye(3))
    tube = compute_tube(np.arange(n, dtype=float), mean, cov, 0.999)
    assert tube.semi_axes[0].max() == 0.0
    res = scan_tube(tube, ObstacleSet(prisms=(BOX,)))
    assert res.safe and np.isfinite(res.clearance[0])
    inside = compute_tube(np.arange(n, dtype=float), mean - [4.0, 0, 0], cov, 0.999)
    res2 = scan_tube(inside, ObstacleSet(prisms=(BOX,)))
    assert res2.violation[0, 0] and res2.c2star[0, 0] == 0.0 and not res2.safe
    assert res2.first_violation_t[0] == 0.0


def test_empty_obstacles_and_cache():
    tube = _tube_past(np.zeros(3), n=5)
    res = scan_tube(tube, ObstacleSet())
    assert res.safe and res.c2star.shape == (5, 0)
    obs = ObstacleSet(prisms=(BOX,))
    a = scan_tube(tube, obs)
    b = scan_tube(tube, obs)  # cached packing gives identical results
    np.testing.assert_array_equal(a.c2star, b.c2star)
    assert pack_obstacles(obs).n == 1


# ---------------------------------------------------------------- slow, wide cross-checks


@pytest.mark.slow
def test_wide_random_cross_check_osqp():
    rng = np.random.default_rng(123)
    for k in range(40):
        if k % 2:
            p = Prism.box("b", rng.uniform(-5, 5, 2), rng.uniform(0.5, 20, 2), 0, rng.uniform(1, 50), rng.uniform(-3, 3))
        else:
            nv = int(rng.integers(3, 10))
            ang = np.linspace(0, 2 * np.pi, nv, endpoint=False) + rng.uniform(-0.25, 0.25, nv)
            p = Prism.polygon("p", np.c_[10 * np.cos(ang), rng.uniform(2, 12) * np.sin(ang)], 0, rng.uniform(1, 30))
        m = centres_near(rng, p, 200, spread=8.0)
        S = random_covs(rng, 200, 0.05, 5.0)
        e = mahalanobis_to_prism(m, S, p)
        o, _, ok = OsqpProjector(p).solve(m, S)
        np.testing.assert_allclose(o[ok], e[ok], rtol=1e-6, atol=1e-10)
        d = clearance_to_prism(m[:20], S[:20], p, C2)
        for i in range(20):
            lo, hi = bisect_clearance(m[i], S[i], p, C2)
            assert lo - 1e-12 <= d[i] <= hi + 1e-12


# ---------------------------------------------------------------- index-driven scan (issue 19)

def _city_tube(seed, n=400, extent=900.0, n_obs=150):
    """A random city of `extent` m and a tube flying through it with growing covariance: many
    buildings far from the tube, some near, some hit."""
    rng = np.random.default_rng(seed)
    city = random_city(rng, n=n_obs, extent=extent)
    t = np.linspace(0, 120, n)
    way = rng.uniform(0.3 * extent, 0.7 * extent, (4, 2))
    s = np.linspace(0, 3, n)
    xy = np.c_[np.interp(s, np.arange(4), way[:, 0]), np.interp(s, np.arange(4), way[:, 1])]
    mean = np.c_[xy, 20 + 10 * np.sin(s * 2)]
    cov = random_covs(rng, n, 0.2, 2.0) * (np.linspace(0.0, 3.0, n) ** 2)[:, None, None]
    return city, compute_tube(t, mean, cov, 0.999)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_index_scan_is_bit_identical_to_the_all_pairs_reference(seed):
    from sutm.stages.scan import NEAR, scan_tube_dense
    from sutm.stages.scan.pack import pack_obstacles

    city, tube = _city_tube(seed)
    ref = scan_tube_dense(tube, city)  # every (time, obstacle) pair, O(M N)
    res = scan_tube(tube, city)
    allp = scan_tube(tube, city, near=np.inf)
    # independent of the index: near = bounding spheres within NEAR of some ellipsoid's sphere
    pk = pack_obstacles(city)
    R = np.sqrt(np.max(tube.semi_axes, axis=1) ** 2 + tube.c2 * 1e-12 * np.maximum(np.trace(tube.cov, axis1=1, axis2=2), 1))
    gap = (np.linalg.norm(tube.center[:, None] - pk.ref[None], axis=2) - R[:, None] - pk.rho[None]).min(axis=0)
    np.testing.assert_array_equal(res.near, gap <= NEAR + 1e-9)
    assert 0 < res.near.sum() < len(city)  # both kinds occur
    for f in ("clearance", "clearance_t", "min_ratio", "first_violation_t", "last_violation_t"):
        np.testing.assert_array_equal(getattr(res, f)[res.near], getattr(ref, f)[res.near])
        np.testing.assert_array_equal(getattr(allp, f), getattr(ref, f))
    far = ~res.near
    assert np.all(res.clearance[far] == np.inf) and np.all(np.isnan(res.clearance_t[far]))
    assert np.all(ref.clearance[far] > 0) and np.all(ref.min_ratio[far] == np.inf)
    for r in (res, allp):
        np.testing.assert_array_equal(r.c2star, ref.c2star)
        np.testing.assert_array_equal(r.c2star_lower, ref.c2star_lower)
        np.testing.assert_array_equal(r.violating, ref.violation.any(axis=1))
        assert r.safe == ref.safe
    assert not ref.safe  # the tube does hit something
    assert res.n_clearance < ref.n_clearance  # far obstacles cost nothing


def test_pack_prisms_is_bit_identical_to_pack_obstacles():
    import dataclasses

    from sutm.stages.scan.pack import pack_obstacles, pack_prisms, select

    city = random_city(np.random.default_rng(5), n=80)
    a, b = pack_obstacles(city), pack_prisms(city.prisms)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert np.array_equal(x, y) and np.asarray(x).dtype == np.asarray(y).dtype, f.name
    idx = [7, 3, 40]
    c, d = select(a, idx), pack_obstacles(tuple(city.prisms[i] for i in idx))
    for f in dataclasses.fields(c):
        assert np.array_equal(getattr(c, f.name), getattr(d, f.name)), f.name


def test_small_obstacle_sets_skip_the_index_with_the_same_result(monkeypatch):
    """With at most SMALL_SET obstacles every one is a candidate (no index query): every field of
    the result equals the indexed path's, bit for bit, on subsets mixing near, hit and far buildings."""
    import dataclasses

    import sutm.stages.scan as scan_mod
    from sutm.stages.geometry import ObstacleSet

    rng = np.random.default_rng(9)
    small = scan_mod.SMALL_SET
    kinds = set()
    for seed in (0, 1):
        city, tube = _city_tube(seed)
        for trial in range(12):
            k = int(rng.integers(1, small + 1))
            sub = ObstacleSet(prisms=tuple(city.prisms[i] for i in rng.choice(len(city), k, replace=False)))
            fast = scan_tube(tube, sub)
            monkeypatch.setattr(scan_mod, "SMALL_SET", 0)
            indexed = scan_tube(tube, sub)
            monkeypatch.setattr(scan_mod, "SMALL_SET", small)
            kinds |= {"near" if n else "far" for n in fast.near} | ({"hit"} if not fast.safe else set())
            for f in dataclasses.fields(fast):
                a, b = getattr(fast, f.name), getattr(indexed, f.name)
                if isinstance(a, np.ndarray):
                    np.testing.assert_array_equal(a, b, err_msg=f.name)
                else:
                    assert a == b, f.name
    assert kinds == {"near", "far", "hit"}
