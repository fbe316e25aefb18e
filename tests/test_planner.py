"""Tests of the 2D planner core (sutm.stages.planner): geometry, sampler, informed RRT*, regrowth,
visibility-graph optimum. Geometry checks here use independent math (separating axes, dense
sampling, axis-aligned box arithmetic), not the planner's Cyrus-Beck code."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from sutm.stages.planner import (
    InformedRRTStar,
    ObstacleField,
    buffered_polygon,
    ellipse_axes,
    plan,
    sample_informed,
    shortcut_path,
    visibility_graph_shortest_path,
)
from sutm.stages.planner import _kernels as K
from sutm.stages.planner import _tree as T

START = np.array([-200.0, 0.0])
GOAL = np.array([200.0, 0.0])
BOUNDS = ((-250.0, -150.0), (250.0, 150.0))
BOXES = [(-130, -90, -60, 40), (-20, 20, -40, 80), (70, 110, -80, 30)]  # x0, x1, y0, y1
OPT_10 = 447.50  # visibility-graph optimum with 10 m buffers


def box(x0, x1, y0, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


FPS = [box(*b) for b in BOXES]


# ---- independent geometry ----------------------------------------------------------------


def offset_polygon_independent(poly, b):
    """Mitred offset via the bisector formula v + b (n1 + n2) / (1 + n1.n2) (CCW polygon)."""
    v = np.asarray(poly, float)
    out = []
    for k in range(len(v)):
        e_prev = v[k] - v[k - 1]
        e_next = v[(k + 1) % len(v)] - v[k]
        n1 = np.array([e_prev[1], -e_prev[0]]) / np.linalg.norm(e_prev)
        n2 = np.array([e_next[1], -e_next[0]]) / np.linalg.norm(e_next)
        out.append(v[k] + b * (n1 + n2) / (1.0 + n1 @ n2))
    return np.array(out)


def segs_meet_interior_sat(A, B, poly, tol=1e-9):
    """Separating-axis test, vectorized over segments: True where segment [A[m], B[m]] enters the
    open interior of the convex polygon by more than tol (touching / grazing is not a hit)."""
    A = np.atleast_2d(np.asarray(A, float))
    B = np.atleast_2d(np.asarray(B, float))
    v = np.asarray(poly, float)
    e = np.roll(v, -1, axis=0) - v
    U = np.stack([e[:, 1], -e[:, 0]], 1)
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    pp = v @ U.T  # (K vertices, K axes)
    pmin, pmax = pp.min(axis=0), pp.max(axis=0)
    sa, sb = A @ U.T, B @ U.T  # (M, K)
    sep = (np.maximum(sa, sb) <= pmin + tol) | (np.minimum(sa, sb) >= pmax - tol)
    separated = sep.any(axis=1)
    # the segment's own normal as a last axis
    d = B - A
    nrm = np.stack([d[:, 1], -d[:, 0]], 1)
    ln = np.linalg.norm(nrm, axis=1)
    ok = ln > 0
    nrm[ok] /= ln[ok, None]
    proj = v @ nrm.T  # (K, M)
    s0 = np.sum(A * nrm, axis=1)
    separated |= ok & ((proj.min(axis=0) >= s0 - tol) | (proj.max(axis=0) <= s0 + tol))
    return ~separated


def seg_meets_interior_sat(a, b, poly, tol=1e-9):
    return bool(segs_meet_interior_sat(a, b, poly, tol)[0])


def points_strictly_inside(P, poly, tol=1e-9):
    """(M,) bool: inside the CCW convex polygon by more than tol [m] (edge-line distances)."""
    P = np.atleast_2d(np.asarray(P, float))
    v = np.asarray(poly, float)
    e = np.roll(v, -1, axis=0) - v
    cross = e[None, :, 0] * (P[:, None, 1] - v[None, :, 1]) - e[None, :, 1] * (P[:, None, 0] - v[None, :, 0])
    return np.all(cross / np.linalg.norm(e, axis=1) > tol, axis=1)


def point_strictly_inside(p, poly, tol=1e-9):
    return bool(points_strictly_inside(p, poly, tol)[0])


def assert_path_clear(path, polys):
    path = np.asarray(path)
    A, B = path[:-1], path[1:]
    ts = np.linspace(0.0, 1.0, 2001)
    dense = (A[:, None, :] + ts[None, :, None] * (B - A)[:, None, :]).reshape(-1, 2)
    for poly in polys:
        assert not segs_meet_interior_sat(A, B, poly).any(), poly
        assert not points_strictly_inside(dense, poly).any(), poly


def boxes_buffered(buffers):
    return [box(x0 - b, x1 + b, y0 - b, y1 + b) for (x0, x1, y0, y1), b in zip(BOXES, buffers)]


def assert_costs_consistent(nodes, parents, costs, tol=1e-9):
    c = np.nonzero(parents >= 0)[0]
    assert costs[0] == 0.0 and parents[0] == -1
    conn = c[np.isfinite(costs[c])]
    want = costs[parents[conn]] + np.hypot(*(nodes[conn] - nodes[parents[conn]]).T)
    np.testing.assert_allclose(costs[conn], want, rtol=0, atol=tol)
    # an unconnected parent means an unconnected child
    assert np.all(~np.isfinite(costs[c[~np.isfinite(costs[parents[c]])]]))


def connected_mask(parents):
    n = len(parents)
    conn = np.zeros(n, bool)
    conn[0] = True
    for _ in range(n):
        new = conn.copy()
        ok = parents >= 0
        new[ok] |= conn[parents[ok]]
        if np.array_equal(new, conn):
            break
        conn = new
    return conn


# ---- geometry ----------------------------------------------------------------------------


def test_buffered_polygon_is_mitred_offset():
    rng = np.random.default_rng(1)
    for _ in range(20):
        ang = np.sort(rng.uniform(0, 2 * np.pi, rng.integers(3, 8)))
        if np.min(np.diff(np.concatenate([ang, [ang[0] + 2 * np.pi]]))) < 0.2:
            continue
        poly = np.stack([np.cos(ang), np.sin(ang)], 1) * rng.uniform(5, 50) + rng.uniform(-100, 100, 2)
        b = rng.uniform(0, 20)
        np.testing.assert_allclose(buffered_polygon(poly, b), offset_polygon_independent(poly, b), atol=1e-9)
    np.testing.assert_allclose(buffered_polygon(box(0, 4, 0, 2), 1.0), box(-1, 5, -1, 3))


def test_segment_tests_match_separating_axes():
    rng = np.random.default_rng(2)
    tri = np.array([[0.0, 0.0], [30.0, 5.0], [10.0, 25.0]])
    fps = [tri, box(60, 80, -10, 10)]
    bufs = [3.0, 5.0]
    field = ObstacleField(fps, bufs, eps=0.0)
    polys = [offset_polygon_independent(p, b) for p, b in zip(fps, bufs)]
    P = rng.uniform(-20, 100, (3000, 2))
    Q = P + rng.normal(0, 25, (3000, 2))
    inter = field.segments_cross_interior(P, Q)
    closed = field.segments_collide(P, Q)
    sat = np.any([segs_meet_interior_sat(P, Q, poly) for poly in polys], axis=0)
    assert np.array_equal(inter, sat)
    assert np.all(closed[sat])  # the conservative test flags everything that enters the interior
    # grazing along an edge and touching a vertex: allowed by the interior test, not by the closed one
    g_p, g_q = np.array([[55.0, -15.0], [50.0, 10.0]]), np.array([[55.0, 15.0], [60.0, 20.0]])
    assert not field.segments_cross_interior(g_p, g_q).any()
    assert field.segments_collide(g_p, g_q).all()
    # points
    pts = rng.uniform(-20, 100, (2000, 2))
    inside = field.points_inside(pts)
    ref = np.any([points_strictly_inside(pts, poly, tol=-1e-12) for poly in polys], axis=0)
    assert np.array_equal(inside, ref)


def test_kernel_nearest_and_near_match_brute_force():
    rng = np.random.default_rng(3)
    p = InformedRRTStar(START, GOAL, BOUNDS, FPS, 10.0, seed=0)
    p.run(1500)
    X, par, cost = p.tree()
    lox, loy = BOUNDS[0]
    h, nx, ny = p._fstate[T.F_H], p._istate[T.I_NX], p._istate[T.I_NY]
    out_i = np.zeros(len(X), np.int64)
    out_d2 = np.zeros(len(X))
    for q in rng.uniform(BOUNDS[0], BOUNDS[1], (300, 2)):
        i, d2 = T._nearest(q[0], q[1], p._X, p._cost, p._ghead, p._gnext, lox, loy, h, nx, ny)
        d2_all = np.sum((X - q) ** 2, axis=1)
        d2_all[~np.isfinite(cost)] = np.inf
        d2_all[1] = np.inf  # the goal is not in the grid
        assert d2 == pytest.approx(d2_all.min(), abs=1e-9)
        r = rng.uniform(1, 60)
        k = T._near(q[0], q[1], r, p._X, p._ghead, p._gnext, lox, loy, h, nx, ny, out_i, out_d2)
        want = set(np.nonzero(np.sum((X - q) ** 2, axis=1) <= r * r)[0]) - {1}
        assert set(out_i[:k].tolist()) == want


# ---- informed sampler --------------------------------------------------------------------


def _normalized(samples, s, g, c):
    a, b = ellipse_axes(s, g, c)
    u = (g - s) / np.linalg.norm(g - s)
    d = samples - 0.5 * (s + g)
    return np.stack([d @ u / a, d @ np.array([-u[1], u[0]]) / b], axis=1)


def test_informed_samples_uniform_in_ellipse():
    s, g, c = np.array([-30.0, 10.0]), np.array([50.0, 70.0]), 130.0
    x = sample_informed(s, g, c, 40000, seed=7)
    fhat = np.linalg.norm(x - s, axis=1) + np.linalg.norm(x - g, axis=1)
    assert np.all(fhat <= c * (1 + 1e-12))
    z = _normalized(x, s, g, c)
    rho2 = np.sum(z**2, axis=1)
    phi = np.mod(np.arctan2(z[:, 1], z[:, 0]), 2 * np.pi)
    assert stats.kstest(rho2, "uniform").pvalue > 1e-3  # radial CDF r^2
    assert stats.kstest(phi / (2 * np.pi), "uniform").pvalue > 1e-3
    # chi-square on 32 equal-area cells (8 sectors x 4 rings of equal area)
    cell = np.minimum((phi / (2 * np.pi) * 8).astype(int), 7) * 4 + np.minimum((rho2 * 4).astype(int), 3)
    counts = np.bincount(cell, minlength=32)
    assert stats.chisquare(counts).pvalue > 1e-3


def test_informed_samples_with_bounds_both_branches():
    s, g = np.array([0.0, 0.0]), np.array([100.0, 0.0])
    for c, bounds in [(120.0, ((-20.0, -20.0), (130.0, 15.0))),  # ellipse smaller: ellipse first
                      (400.0, ((-20.0, -20.0), (130.0, 15.0)))]:  # ellipse larger: bounds first
        lo, hi = np.array(bounds[0]), np.array(bounds[1])
        x = sample_informed(s, g, c, 20000, seed=11, bounds=bounds)
        assert np.all((x >= lo) & (x <= hi))
        assert np.all(np.linalg.norm(x - s, axis=1) + np.linalg.norm(x - g, axis=1) <= c * (1 + 1e-12))
        # reference: uniform on the ellipse (or the box), keep what lies in the intersection
        if c == 120.0:
            ref = sample_informed(s, g, c, 60000, seed=12)
            ref = ref[np.all((ref >= lo) & (ref <= hi), axis=1)]
        else:
            ref = np.random.default_rng(12).uniform(lo, hi, (40000, 2))
            ref = ref[np.linalg.norm(ref - s, axis=1) + np.linalg.norm(ref - g, axis=1) <= c]
        for k in range(2):
            assert stats.ks_2samp(x[:, k], ref[:, k]).pvalue > 1e-3


# ---- visibility graph --------------------------------------------------------------------


def test_visibility_graph_paper_geometry():
    path, L = visibility_graph_shortest_path(START, GOAL, FPS, 10.0, BOUNDS)
    assert L == pytest.approx(OPT_10, abs=0.005)
    assert np.allclose(path[0], START) and np.allclose(path[-1], GOAL)
    assert_path_clear(path, boxes_buffered([10.0] * 3))
    # with zero buffers the optimum is shorter; per-obstacle buffers are honoured
    _, L0 = visibility_graph_shortest_path(START, GOAL, FPS, 0.0, BOUNDS)
    _, L20 = visibility_graph_shortest_path(START, GOAL, FPS, [10.0, 20.0, 10.0], BOUNDS)
    assert L0 < L < L20


def test_visibility_graph_analytic_square():
    for b in (0.0, 1.0):
        _, L = visibility_graph_shortest_path((-10, 0), (10, 0), [box(-1, 1, -1, 1)], b, ((-20, -20), (20, 20)))
        h = 1 + b
        assert L == pytest.approx(2 * h + 2 * np.hypot(10 - h, h), abs=1e-9)
    # blocked: the goal is walled in
    walls = [box(5, 6, -5, 5), box(14, 15, -5, 5), box(5, 15, -6, -5), box(5, 15, 5, 6)]
    path, L = visibility_graph_shortest_path((0, 0), (10, 0), walls, 0.5, ((-20, -20), (20, 20)))
    assert L == np.inf and len(path) == 0


# ---- planner -----------------------------------------------------------------------------


def test_plan_paper_geometry_valid_and_above_optimum():
    r = plan(START, GOAL, BOUNDS, FPS, 10.0, max_iter=6000, seed=0)
    assert r.success
    assert r.cost >= OPT_10 - 0.005 - 1e-9
    _, opt = visibility_graph_shortest_path(START, GOAL, FPS, 10.0, BOUNDS)
    assert r.cost >= opt - 1e-9
    assert r.cost <= 1.02 * opt
    assert np.allclose(r.path[0], START) and np.allclose(r.path[-1], GOAL)
    assert r.cost == pytest.approx(np.sum(np.linalg.norm(np.diff(r.path, axis=0), axis=1)), abs=1e-9)
    assert_path_clear(r.path, boxes_buffered([10.0] * 3))
    assert_costs_consistent(r.nodes, r.parents, r.costs)
    # history: c_best non-increasing, times non-decreasing, last entry == cost
    h = r.history
    assert np.all(np.diff(h[:, 2]) <= 0) and np.all(np.diff(h[:, 1]) >= 0) and h[-1, 2] == r.cost
    # every tree edge is collision-free too (independent check against the expanded boxes)
    polys = boxes_buffered([10.0] * 3)
    c = np.nonzero(r.parents >= 0)[0]
    for poly in polys:
        assert not segs_meet_interior_sat(r.nodes[r.parents[c]], r.nodes[c], poly, tol=0.0).any()


def test_plan_deterministic_for_seed():
    a = plan(START, GOAL, BOUNDS, FPS, 10.0, max_iter=3000, seed=5)
    b = plan(START, GOAL, BOUNDS, FPS, 10.0, max_iter=3000, seed=5)
    c = plan(START, GOAL, BOUNDS, FPS, 10.0, max_iter=3000, seed=6)
    assert np.array_equal(a.nodes, b.nodes) and np.array_equal(a.parents, b.parents)
    assert np.array_equal(a.path, b.path) and a.cost == b.cost
    assert np.array_equal(a.history[:, [0, 2]], b.history[:, [0, 2]])
    assert not (len(a.nodes) == len(c.nodes) and np.array_equal(a.nodes, c.nodes))


def test_costs_consistent_through_runs_and_internal_check():
    p = InformedRRTStar(START, GOAL, BOUNDS, FPS, 10.0, seed=2, capacity=64)  # forces regrowth of arrays
    for n in (50, 500, 3000):
        p.run(n)
        assert p.check() == []
        assert_costs_consistent(*p.tree())
    assert p.stats["rewires"] > 0 and p.stats["prunes"] > 0


def test_random_scenes_planner_vs_visibility_graph():
    rng = np.random.default_rng(4)
    bounds = ((0.0, 0.0), (200.0, 200.0))
    for trial in range(4):
        fps = []
        while len(fps) < 5:
            c = rng.uniform(40, 160, 2)
            ang = np.sort(rng.uniform(0, 2 * np.pi, 5))
            if np.min(np.diff(np.concatenate([ang, [ang[0] + 2 * np.pi]]))) < 0.3:
                continue
            fps.append(c + rng.uniform(8, 20) * np.stack([np.cos(ang), np.sin(ang)], 1))
        bufs = rng.uniform(0, 5, 5)
        s, g = np.array([5.0, 5.0]), np.array([195.0, 195.0])
        _, opt = visibility_graph_shortest_path(s, g, fps, bufs, bounds)
        r = plan(s, g, bounds, fps, bufs, max_iter=8000, seed=trial, step=20.0)
        assert r.success and np.isfinite(opt)
        assert r.cost >= opt - 1e-9
        assert r.cost <= 1.05 * opt
        polys = [offset_polygon_independent(fp, b) for fp, b in zip(fps, bufs)]  # generated CCW
        assert_path_clear(r.path, polys)


def test_no_obstacles_and_bad_inputs():
    r = plan((0, 0), (50, 20), ((-10, -10), (100, 100)), [], max_iter=10)
    assert r.cost == pytest.approx(np.hypot(50, 20)) and len(r.path) == 2
    with pytest.raises(ValueError, match="inside buffered"):
        InformedRRTStar((-110, 0), GOAL, BOUNDS, FPS, 10.0)
    with pytest.raises(ValueError, match="bounds"):
        InformedRRTStar((-300, 0), GOAL, BOUNDS, FPS, 10.0)
    with pytest.raises(ValueError, match="convex"):
        InformedRRTStar(START, GOAL, BOUNDS, [np.array([[0, 0], [10, 0], [1, 1], [0, 10]])], 1.0)
    p = InformedRRTStar(START, GOAL, BOUNDS, FPS, 10.0)
    with pytest.raises(ValueError, match="inside buffered"):
        p.set_buffers([10.0, 10.0, 100.0])  # would swallow the goal
    mb = p.max_buffers()
    np.testing.assert_allclose(mb, [70.0, 180.0, 90.0], atol=1e-5)  # start/goal distances to the boxes
    p.set_buffers(mb)
    assert p.ellipse() is None and p.check() == []
    with pytest.raises(ValueError):
        p.run()


def test_run_convergence_rule():
    p = InformedRRTStar(START, GOAL, BOUNDS, FPS, 10.0, seed=1)
    rep = p.run(tol=1e-3, n_conv=300, max_iter=200000)
    assert rep.reason == "converged" and rep.delta <= 1e-3 and rep.iterations > 300
    h = p.history
    # the cost 300 iterations before the stop differs by at most tol
    k_end = p.iterations
    before = h[h[:, 0] <= k_end - 300, 2][-1]
    assert abs(p.c_best - before) / before <= 1e-3
    # a second call starts with delta = inf again (the paper's delta is never reset: not copied)
    rep2 = p.run(tol=1e-3, n_conv=300, max_iter=200000)
    assert rep2.iterations > 300


def _grow_and_check(p, new_buffers):
    nodes_before = p.n_nodes
    rep = p.set_buffers(new_buffers)
    X, par, cost = p.tree()
    polys = boxes_buffered(new_buffers)
    # no node inside, no edge through any buffered obstacle (independent box math + SAT)
    for poly, (x0, x1, y0, y1), b in zip(polys, BOXES, new_buffers):
        inside = (X[:, 0] >= x0 - b) & (X[:, 0] <= x1 + b) & (X[:, 1] >= y0 - b) & (X[:, 1] <= y1 + b)
        assert not inside.any()
    c = np.nonzero(par >= 0)[0]
    for poly in polys:
        assert not segs_meet_interior_sat(X[par[c]], X[c], poly, tol=0.0).any()
    assert_costs_consistent(X, par, cost)
    conn = connected_mask(par)
    assert np.array_equal(conn, np.isfinite(cost))
    assert rep.stranded == int(np.sum(~conn[2:])) == p.n_stranded
    assert p.n_nodes == nodes_before - rep.deleted
    assert p.check() == []
    return rep


def test_buffer_growth_cleanup_and_regrow():
    p = InformedRRTStar(START, GOAL, BOUNDS, FPS, 10.0, seed=3)
    p.run(4000)
    c0 = p.c_best
    rep = _grow_and_check(p, [10.0, 25.0, 10.0])
    assert rep.grown.tolist() == [False, True, False]
    assert rep.deleted > 0 and rep.stranded > 0 and rep.branches > 0
    assert rep.c_best == np.inf  # the best path ran along obstacle 2
    rg = p.regrow()
    X, par, cost = p.tree()
    assert p.n_stranded == 0
    conn = connected_mask(par)
    assert conn[np.arange(len(par)) != 1].all()  # no orphans (the goal may wait for run())
    assert np.array_equal(conn, np.isfinite(cost))
    assert_costs_consistent(X, par, cost)
    assert rg.adopted > 0 and rg.reconnected_nodes + rg.pruned <= rep.stranded
    assert p.check() == []
    p.run(4000)
    assert p.goal_connected and p.c_best >= c0
    _, opt = visibility_graph_shortest_path(START, GOAL, FPS, [10.0, 25.0, 10.0], BOUNDS)
    assert opt - 1e-9 <= p.c_best <= 1.02 * opt
    assert_path_clear(p.best_path(), boxes_buffered([10.0, 25.0, 10.0]))
    # grow two at once, then regrow with a tiny budget: the rest is pruned, still no orphans
    _grow_and_check(p, [30.0, 25.0, 30.0])
    rg = p.regrow(max_iter=1)
    X, par, cost = p.tree()
    assert p.n_stranded == 0 and rg.pruned + rg.reconnected_nodes > 0
    assert connected_mask(par)[np.arange(len(par)) != 1].all()
    assert_costs_consistent(X, par, cost)
    assert p.check() == []


def test_buffer_shrink_deletes_nothing():
    p = InformedRRTStar(START, GOAL, BOUNDS, FPS, 10.0, seed=4)
    p.run(2000)
    before = p.tree()
    c = p.c_best
    rep = p.set_buffers([5.0, 10.0, 2.0])
    after = p.tree()
    assert rep.deleted == 0 and rep.cut == 0 and rep.stranded == 0 and not rep.grown.any()
    for u, v in zip(before, after):
        assert np.array_equal(u, v)
    assert p.c_best == c
    p.run(2000)
    assert p.c_best <= c
    assert_path_clear(p.best_path(), boxes_buffered([5.0, 10.0, 2.0]))


def test_regrow_until_any_and_goal_in_stranded_branch():
    p = InformedRRTStar(START, GOAL, BOUNDS, FPS, 10.0, seed=8)
    p.run(3000)
    rep = p.set_buffers([10.0, 10.0, 28.0])
    assert rep.stranded > 0
    rg = p.regrow(until="any")
    assert rg.reason in ("adopted", "reconnected") and rg.adopted >= 1
    X, par, cost = p.tree()
    assert p.n_stranded == 0
    assert connected_mask(par)[np.arange(len(par)) != 1].all()
    assert_costs_consistent(X, par, cost)
    p.run(3000)
    assert p.goal_connected
    assert_path_clear(p.best_path(), boxes_buffered([10.0, 10.0, 28.0]))


def test_regrow_many_random_growths_keep_invariants():
    rng = np.random.default_rng(9)
    p = InformedRRTStar(START, GOAL, BOUNDS, FPS, 5.0, seed=9)
    b = np.full(3, 5.0)
    for m in range(6):
        p.run(1500)
        b = np.clip(b + rng.uniform(-6, 10, 3), 0.0, 40.0)
        _grow_and_check(p, b.tolist())
        p.regrow(max_iter=int(rng.integers(1, 400)))
        X, par, cost = p.tree()
        assert p.n_stranded == 0
        assert connected_mask(par)[np.arange(len(par)) != 1].all()
        assert_costs_consistent(X, par, cost)
        assert p.check() == []
    p.run(3000)
    assert p.goal_connected
    assert_path_clear(p.best_path(), boxes_buffered(b))


def test_shrink_frees_straight_line():
    fp = [box(-5, 5, -1, 1)]
    p = InformedRRTStar((-20, 3), (20, 3), ((-30, -30), (30, 30)), fp, 2.5, seed=0)
    p.run(500)
    assert p.c_best > 40.0
    p.set_buffers([1.0])
    assert p.c_best == pytest.approx(40.0) and len(p.best_path()) == 2 and p.check() == []
    p.run(200)
    assert p.check() == [] and p.c_best == pytest.approx(40.0)


def test_shortcut_path_never_longer_and_clear():
    r = plan(START, GOAL, BOUNDS, FPS, 10.0, max_iter=400, seed=1)
    field = ObstacleField(FPS, 10.0)
    s = shortcut_path(r.path, field)
    L = lambda q: np.sum(np.linalg.norm(np.diff(q, axis=0), axis=1))
    assert L(s) <= L(r.path) + 1e-9
    assert np.allclose(s[0], START) and np.allclose(s[-1], GOAL)
    assert_path_clear(s, boxes_buffered([10.0] * 3))


@pytest.mark.slow
def test_converges_toward_optimum_many_seeds():
    _, opt = visibility_graph_shortest_path(START, GOAL, FPS, 10.0, BOUNDS)
    gaps = []
    for seed in range(10):
        r = plan(START, GOAL, BOUNDS, FPS, 10.0, max_iter=60000, seed=seed)
        assert r.cost >= opt - 1e-9
        gaps.append(r.cost / opt - 1)
        # monotone convergence: cost at 60k iterations <= cost at 5k
        h = r.history
        assert r.cost <= h[h[:, 0] <= 5000, 2][-1]
    assert np.median(gaps) < 0.002 and max(gaps) < 0.005


@pytest.mark.slow
def test_random_scenes_buffer_schedules_stress():
    """Random convex scenes (overlaps, obstacles crossing the bounds, either winding), random
    buffer schedules capped by max_buffers, regrow with random budgets: invariants always hold
    and the cost never beats the visibility-graph optimum."""
    rng = np.random.default_rng(0)
    bounds = ((0.0, 0.0), (300.0, 200.0))
    done = 0
    while done < 12:
        fps = []
        nob = int(rng.integers(1, 20))
        while len(fps) < nob:
            c = rng.uniform(-10, 310, 2) * [1, 200 / 300]
            ang = np.sort(rng.uniform(0, 2 * np.pi, rng.integers(3, 8)))
            if np.min(np.diff(np.concatenate([ang, [ang[0] + 2 * np.pi]]))) < 0.25:
                continue
            fp = c + rng.uniform(3, 25) * np.stack([np.cos(ang), np.sin(ang)], 1)
            fps.append(fp[::-1] if rng.random() < 0.5 else fp)
        bufs = rng.uniform(0, 6, nob)
        s, g = rng.uniform(bounds[0], bounds[1]), rng.uniform(bounds[0], bounds[1])
        try:
            p = InformedRRTStar(s, g, bounds, fps, bufs, seed=done, step=float(rng.uniform(5, 60)))
        except ValueError:
            continue
        done += 1
        p.run(4000)
        for m in range(3):
            _, opt = visibility_graph_shortest_path(s, g, fps, p.buffers, bounds)
            assert p.c_best >= opt - 1e-9  # (also: connected => a path exists)
            nb = np.minimum(np.clip(p.buffers + rng.uniform(-3, 8, nob), 0, 30), p.max_buffers())
            p.set_buffers(nb)
            assert p.check() == []
            p.regrow(max_iter=int(rng.integers(1, 3000)), until=str(rng.choice(["all", "any"])))
            assert p.check() == [] and p.n_stranded == 0
            assert_costs_consistent(*p.tree())
            p.run(1500)
            assert p.check() == []
        if p.goal_connected:
            polys = [offset_polygon_independent(ObstacleField([fp]).footprints[0], b) for fp, b in zip(fps, p.buffers)]
            assert_path_clear(p.best_path(), polys)


# ---- the planner interface (OMPL-style) ------------------------------------------------------


def test_both_planners_implement_the_interface_and_agree_with_the_optimum():
    from sutm.stages.planner import PLANNER_NAMES, Planner, Termination, VisibilityGraphPlanner, make_planner

    assert PLANNER_NAMES == ("rrt_star", "visibility_graph")
    _, opt = visibility_graph_shortest_path(START, GOAL, FPS, 10.0, BOUNDS)
    for name in PLANNER_NAMES:
        p = make_planner(name, START, GOAL, BOUNDS, FPS, 10.0, seed=1, step=60.0)
        assert isinstance(p, Planner), name
        rep = p.solve(Termination(max_iter=4000))
        path = p.best_path()
        assert rep.c_best == p.cost and np.isfinite(p.cost)
        assert p.cost == pytest.approx(float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))), rel=1e-12)
        assert opt - 1e-9 <= p.cost <= 1.05 * opt
        np.testing.assert_allclose(path[0], START)
        np.testing.assert_allclose(path[-1], GOAL)
        assert_path_clear(path, [offset_polygon_independent(fp, 10.0) for fp in FPS])
        edges = p.tree_edges()
        assert edges.ndim == 3 and edges.shape[1:] == (2, 2) and len(edges) >= len(path) - 1
        np.testing.assert_allclose(p.max_buffers(), [70.0, 180.0, 90.0], atol=1e-5)
        assert len(p.buffered_polygons()) == 3
    vg = VisibilityGraphPlanner(START, GOAL, BOUNDS, FPS, 10.0)
    vg.solve()
    assert vg.cost == pytest.approx(opt, rel=1e-12) and vg.solve().reason == "exact"
    with pytest.raises(ValueError, match="unknown planner"):
        make_planner("a_star", START, GOAL, BOUNDS, FPS)


def test_rrt_solve_is_run_and_repair_is_regrow():
    from sutm.stages.planner import Termination

    a = InformedRRTStar(START, GOAL, BOUNDS, FPS, 10.0, seed=5, step=60.0)
    b = InformedRRTStar(START, GOAL, BOUNDS, FPS, 10.0, seed=5, step=60.0)
    ra = a.solve(Termination(max_iter=3000, tol=1e-3, n_conv=300))
    rb = b.run(3000, tol=1e-3, n_conv=300)
    assert (ra.iterations, ra.reason, ra.c_best) == (rb.iterations, rb.reason, rb.c_best)
    np.testing.assert_array_equal(a.best_path(), b.best_path())
    for p in (a, b):
        p.set_buffers([10.0, 25.0, 10.0])
    ga, gb = a.repair(), b.regrow()
    assert (ga.reason, ga.adopted, ga.pruned, ga.c_best) == (gb.reason, gb.adopted, gb.pruned, gb.c_best)
    assert a.check() == [] and a.n_stranded == 0


def test_visibility_graph_planner_buffers_tree_and_no_path():
    from sutm.stages.planner import VisibilityGraphPlanner

    p = VisibilityGraphPlanner(START, GOAL, BOUNDS, FPS, 10.0)
    p.solve()
    first = p.cost
    p.set_buffers([10.0, 25.0, 10.0])
    assert p.best_path() is None and not np.isfinite(p.cost)  # a buffer change invalidates the solution
    assert p.repair() is None
    p.solve()
    _, want = visibility_graph_shortest_path(START, GOAL, FPS, [10.0, 25.0, 10.0], BOUNDS)
    assert p.cost == pytest.approx(want, rel=1e-12) and p.cost > first
    # the tree is Dijkstra's: every edge ends at a distinct vertex, and the path's edges are in it
    ends = {tuple(e[1]) for e in p.tree_edges()}
    assert len(ends) == len(p.tree_edges())
    path = p.best_path()
    assert all(tuple(q) in ends for q in path[1:])
    with pytest.raises(ValueError, match="inside buffered"):
        p.set_buffers([10.0, 10.0, 100.0])
    with pytest.raises(ValueError, match="finite"):
        p.set_buffers([np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="bounds"):
        VisibilityGraphPlanner((-300, 0), GOAL, BOUNDS, FPS)
    wall = [box(-5, 5, -200, 200)]
    q = VisibilityGraphPlanner(START, GOAL, BOUNDS, wall, 1.0)
    rep = q.solve()
    assert rep.reason == "no path" and q.best_path() is None and not np.isfinite(q.cost)


def test_obstacle_field_offsets_every_polygon_as_the_per_polygon_offset():
    """ObstacleField offsets all its polygons in one call; each polygon's vertices and box equal
    `geometry.offset_halfplanes` of that polygon alone, bit for bit (random convex 3- to 8-gons,
    random buffers, a buffer of 0, after a second set_buffers)."""
    from sutm.stages.geometry import offset_halfplanes
    from sutm.stages.planner.geometry2d import ObstacleField

    rng = np.random.default_rng(0)
    fps = []
    for _ in range(200):
        ang = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(3, 9))))
        fps.append(rng.uniform(-500, 500, 2) + rng.uniform(2, 20) * np.c_[np.cos(ang), np.sin(ang)])
    field = ObstacleField(fps, 0.0)
    for buffers in (rng.uniform(0, 10, len(fps)), np.where(rng.uniform(size=len(fps)) < 0.5, 0.0, 3.0)):
        field.set_buffers(buffers)
        e = field.edge_start
        for i in range(field.n_obstacles):
            p = offset_halfplanes(field.normals[e[i]:e[i + 1]], field.offsets[e[i]:e[i + 1]], True)
            assert np.array_equal(p, field.buffered_vertices[e[i]:e[i + 1]])
            assert np.array_equal([p[:, 0].min(), p[:, 0].max(), p[:, 1].min(), p[:, 1].max()], field.boxes[i])
    assert ObstacleField([], 0.0).boxes.shape == (0, 4)
