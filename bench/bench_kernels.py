"""Per-call costs of the small compiled kernels of round 4, each beside the form it replaced (same run):
the vehicle Jacobians, the PSD fast pass of `check_psd`, the point-to-polyline distance of the
replanner's path offsets and the hull-candidate pruning of the conflict volumes. Inputs sized like
a 10 km flight (16,700 output steps; a 300 s tube of 3,000 instants)."""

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


def run(quick: bool = False) -> list[dict]:
    t0 = time.perf_counter()
    out = _jacobian_rows(quick) + _psd_rows(quick) + _polyline_rows(quick) + _hull_rows(quick)
    out[0]["bench_seconds"] = time.perf_counter() - t0
    return out
