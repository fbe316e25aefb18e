"""Per-call costs of the small compiled kernels of round 4, each beside the form it replaced (same run):
the vehicle Jacobians, the PSD fast pass of `check_psd`, the point-to-polyline distance of the
replanner's path offsets and the hull-candidate pruning of the conflict volumes. Inputs sized like
a 10 km flight (16,700 output steps; a 300 s tube of 3,000 instants). Round 6's rows: the batch's
Rice near bound, volumes and small-set scan per city-day plan, and the planner's buffered polygons
in one call (`_round6_rows`)."""

from __future__ import annotations

import time

import numba as nb
import numpy as np

from bench.common import median_seconds, row
from sutm.stages import volumes
from sutm.stages.checks import check_psd
from sutm.stages.models import MODELS, model_eval
from sutm.stages.trajectory import _distance_to_polyline_numpy, distance_to_polyline


@nb.njit
def _jacobian_loop(tag, x, ref, p, n_calls, A, B, work):
    xdot = np.empty(x.shape[0])
    zero = np.zeros(B.shape[1])
    s = 0.0
    for _ in range(n_calls):
        x[0] += 1e-12  # a new state each call
        model_eval(tag, x, ref, zero, p, xdot, True, A, B, work)
        s += A[0, 0]
    return s


def _jacobian_rows(quick: bool) -> list[dict]:
    out = []
    n_calls = 20_000 if quick else 200_000
    for model in MODELS.values():
        x, ref, p = model.example(np.random.default_rng(0))
        A, B = np.empty((model.n_state, model.n_state)), np.empty((model.n_state, model.n_noise))
        work = model.work()
        _jacobian_loop(model.tag, x.copy(), ref, p, 10, A, B, work)
        t = median_seconds(lambda: _jacobian_loop(model.tag, x.copy(), ref, p, n_calls, A, B, work), 5, 1)
        out.append(row(f"{model.name} f + Jacobian per call (compiled loop)", t / n_calls * 1e6, "us"))
    return out


def _psd_rows(quick: bool) -> list[dict]:
    rng = np.random.default_rng(1)
    L = rng.normal(size=(16_700, 9, 9))
    P = L @ np.swapaxes(L, 1, 2)
    t = np.arange(len(P)) * 0.1
    check_psd("lc", t, P)
    reps = 5 if quick else 20
    new = median_seconds(lambda: check_psd("lc", t, P), reps, 1)

    def lapack_form():  # what the fast pass did before: symmetrize, shift, batched LAPACK Cholesky
        S = 0.5 * (P + np.swapaxes(P, -1, -2))
        d = np.diagonal(S, axis1=-2, axis2=-1).max(axis=-1)
        np.linalg.cholesky(S + (1e-9 * d)[:, None, None] * np.eye(9))

    old = median_seconds(lapack_form, reps, 1)
    return [row("check_psd, 16,700 x 9x9 (compiled fast pass)", new * 1e3, "ms", speedup=old / new,
                lapack_form_ms=old * 1e3),
            row("  the LAPACK form it replaced (same run)", old * 1e3, "ms")]


def _polyline_rows(quick: bool) -> list[dict]:
    poly = np.column_stack([np.linspace(0, 10_000, 40), 30 * np.sin(np.arange(40)), np.zeros(40)])
    pts = np.column_stack([np.linspace(0, 10_000, 16_700), np.ones(16_700), np.zeros(16_700)])
    distance_to_polyline(pts, poly)
    reps = 3 if quick else 10
    new = median_seconds(lambda: distance_to_polyline(pts, poly), reps, 1)
    old = median_seconds(lambda: _distance_to_polyline_numpy(pts, poly), max(1, reps // 3), 0)
    return [row("distance_to_polyline, 16,700 points x 39 segments (compiled)", new * 1e3, "ms", speedup=old / new),
            row("  the numpy form (same run)", old * 1e3, "ms")]


def _hull_rows(quick: bool) -> list[dict]:
    rng = np.random.default_rng(1)
    n = 3000
    t = np.arange(n) * 0.1
    centre = np.column_stack([np.cumsum(rng.normal(0.5, 0.05, n)), np.cumsum(rng.normal(0, 0.05, n)), np.full(n, 40.0)])
    s = np.linspace(0.1, 3, n)
    cov = np.zeros((n, 3, 3))
    cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2] = s, 0.7 * s, 0.2 * s
    cov[:, 0, 1] = cov[:, 1, 0] = 0.1 * s
    t, centre, _, max_s, max_m, pts, _, _ = volumes._instants(t, centre, cov, 4.03, volumes.VolumeConfig(), None, None, None)
    seg = np.array(volumes.segments(t, centre, max_s, max_m)).reshape(-1, 2)
    cnt = seg[:, 1] - seg[:, 0] + 1
    inst = np.concatenate([np.arange(a, b + 1) for a, b in seg.tolist()])
    first = np.concatenate([[0], np.cumsum(cnt)[:-1]]) * pts.shape[1]
    flat = pts[inst].reshape(-1, 2)
    sizes = cnt * pts.shape[1]
    volumes._hull_candidates(flat, first, sizes)
    reps = 5 if quick else 20
    new = median_seconds(lambda: volumes._hull_candidates(flat, first, sizes), reps, 1)
    old = median_seconds(lambda: volumes._hull_candidates_loop(flat, first, sizes), reps, 1)
    return [row(f"hull-candidate pruning, {len(flat):,} points / {len(seg)} segments (compiled)", new * 1e3, "ms",
                speedup=old / new),
            row("  the per-segment numpy form (same run)", old * 1e3, "ms")]


def _round6_rows(quick: bool) -> list[dict]:
    """Round 6's batch and replan pieces, on city-day tubes (the batch's own fast path) and on a
    1,177-polygon planner field: the Rice near bound, the volumes, the scan of a small building set
    with and without the index query (same run), and the planner's buffered polygons in one call
    against one offset call per polygon (same run)."""
    import sutm.stages.scan as scan_mod
    from bench.bench_batch import _day, _write
    from sutm.pipeline.batch import fast as F
    from sutm.pipeline.batch.inputs import read_inputs
    from sutm.pipeline.batch.worker import ScreenOptions, _context
    from sutm.stages.geometry import offset_halfplanes
    from sutm.stages.planner.geometry2d import ObstacleField
    from sutm.stages.risk_near import rice_entry_bound_near
    from sutm.stages.tube import compute_tube
    from sutm.stages.volumes import tube_volumes
    import tempfile
    from pathlib import Path

    from bench.common import ROOT

    n = 40 if quick else 200
    with tempfile.TemporaryDirectory() as tmp:
        inp = read_inputs([_write(_day(n), Path(tmp) / "day.jsonl")], ROOT / "scenarios" / "city.yaml")
    prep = [F._prepare(sp, inp.bases, ScreenOptions()) for sp in inp.plans]
    ctx = prep[0][0]
    ev = ctx.evaluator
    props = []
    for g in range(0, n, 32):
        part = prep[g:g + 32]
        props += F._propagate_group(ev, [q[2] for q in part], [q[3] for q in part], "exact")
    pi = np.asarray(ev.model.position_index)
    tubes = [compute_tube(t, x[:, pi], P[:, pi[:, None], pi[None, :]], ev.beta, check_every=ev.check_every)
             for t, x, _, P in props]
    bnd = [F.clearance_bounds(tb, ctx) for tb in tubes]
    mom = [F._moments(ev.model, ev.params, *pr, np.asarray(tb.index)) for pr, tb in zip(props, tubes)]
    reps = 3 if quick else 5
    rice = median_seconds(lambda: [rice_entry_bound_near(tb.t, tb.center, tb.cov, *m, ctx.risk, ctx.obstacles.names,
                                                         distance=b[0]) for tb, m, b in zip(tubes, mom, bnd)], reps)
    vol = median_seconds(lambda: [tube_volumes(tb.t, tb.center, tb.cov, float(np.sqrt(tb.c2))) for tb in tubes], reps)
    scans = {}
    small = scan_mod.SMALL_SET
    try:
        for k in (small, 0):
            scan_mod.SMALL_SET = k
            scans[k] = median_seconds(lambda: [F.scan_near(ev, tb, ctx, b[1]) for tb, b in zip(tubes, bnd)], reps)
    finally:
        scan_mod.SMALL_SET = small
    rng = np.random.default_rng(2)
    fps = []
    for _ in range(1177):
        ang = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(4, 9))))
        fps.append(rng.uniform(-5000, 5000, 2) + rng.uniform(5, 20) * np.c_[np.cos(ang), np.sin(ang)])
    field = ObstacleField(fps, 1.0)
    bufs = rng.uniform(0, 5, len(fps))
    e = field.edge_start
    one = median_seconds(lambda: field.set_buffers(bufs), reps)
    per = median_seconds(lambda: [offset_halfplanes(field.normals[e[i]:e[i + 1]], field.offsets[e[i]:e[i + 1]], True)
                                  for i in range(field.n_obstacles)], reps)
    return [row(f"Rice near bound per city-day plan ({n} plans, compiled pass)", rice / n * 1e3, "ms"),
            row("tube volumes per city-day plan", vol / n * 1e3, "ms"),
            row("batch scan of ~1 building per plan, index query skipped (<= SMALL_SET)", scans[small] / n * 1e3, "ms",
                speedup=scans[0] / scans[small]),
            row("  with the index query (same run)", scans[0] / n * 1e3, "ms"),
            row("planner set_buffers, 1,177 polygons in one offset call", one * 1e3, "ms", speedup=per / one),
            row("  one offset call per polygon (same run)", per * 1e3, "ms")]


def run(quick: bool = False) -> list[dict]:
    t0 = time.perf_counter()
    out = _jacobian_rows(quick) + _psd_rows(quick) + _polyline_rows(quick) + _hull_rows(quick) + _round6_rows(quick)
    out[0]["bench_seconds"] = time.perf_counter() - t0
    return out
