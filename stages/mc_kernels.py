"""Compiled part of the Monte Carlo (`mc.py` has the method, the statistics and the API): the run
kernel (Euler-Maruyama of the model with per-run xoshiro256++/ziggurat streams, containment test
against the obstacles near each block of fine steps, online moments) and its ordered reduction.
Split from mc.py along this seam; the method, units and the divergence rule are described there.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .models import model_eval_inline
from .rng import fill_normals, seed_state, stream_key

DIVERGED = 1e30  # a run whose deviation from the nominal exceeds this (any unit) has diverged

# ---------------------------------------------------------------------------------------------
# The Monte Carlo kernel
# ---------------------------------------------------------------------------------------------

@nb.njit(cache=True, inline="always")
def _check_segment(ax, ay, az, bx, by, bz, dd, lb_row, order_row, face_A, face_b, obs_off, hit, prune):
    """Mark in `hit` every obstacle that the straight segment from a to b meets (closed prism:
    some point a + t (b - a), 0 <= t <= 1, satisfies every A z <= b; Cyrus-Beck clipping of t
    face by face). A run's position is tested along each Euler-Maruyama step, not only at the
    steps' ends: a wall thinner than a step (a 1 mm box side at 40 m/s and dt = 0.1 s) is crossed,
    never jumped over.

    dd = the larger squared deviation of a and b from their nominal positions; with `prune`, the
    obstacles are visited in the block's ascending order of their lower bound l, and the loop stops
    once l > 0 and both deviations are < l: the block's bound keeps both ends outside the same
    face, so the whole segment is outside (`mc._obstacle_arrays`: each block's sphere holds the
    next block's first nominal position too, the end of the block's last step)."""
    for q in range(order_row.shape[0]):
        if prune:
            l = lb_row[q]
            if l > 0.0 and dd < l * l:
                break
        j = order_row[q]
        if hit[j]:
            continue
        # first the end point, as a point test: b inside every face is a hit; a face that b and a
        # are both outside of is a miss (the common case near a building: one extra dot product)
        crossing = False
        inside = True
        for f in range(obs_off[j], obs_off[j + 1]):
            sb = face_A[f, 0] * bx + face_A[f, 1] * by + face_A[f, 2] * bz - face_b[f]
            if sb > 0.0:
                inside = False
                sa = face_A[f, 0] * ax + face_A[f, 1] * ay + face_A[f, 2] * az - face_b[f]
                crossing = sa <= 0.0
                break
        if inside:
            hit[j] = True
            continue
        if not crossing:
            continue
        # b is outside a face that a is inside of: clip the segment against every face
        t0 = 0.0
        t1 = 1.0
        meets = True
        for f in range(obs_off[j], obs_off[j + 1]):
            sa = face_A[f, 0] * ax + face_A[f, 1] * ay + face_A[f, 2] * az - face_b[f]
            sb = face_A[f, 0] * bx + face_A[f, 1] * by + face_A[f, 2] * bz - face_b[f]
            if sa > 0.0:
                if sb > 0.0:
                    meets = False
                    break
                t = sa / (sa - sb)  # enters this face's halfspace at t
                if t > t0:
                    t0 = t
            elif sb > 0.0:
                t = sa / (sa - sb)  # leaves it at t
                if t < t1:
                    t1 = t
            if t0 > t1:
                meets = False
                break
        if meets:
            hit[j] = True


@nb.njit(cache=True, fastmath={"reassoc", "contract"})
def _accumulate(DT, cnt, s1, s2, s3, s4):
    """s1 += sum_q d_q, s2 += upper triangle of sum_q d_q d_q^T (row by row), s3 += sum_q d_q^3,
    s4 += sum_q d_q^4 over the first cnt columns of DT (n, nr). Reassociation lets LLVM vectorize
    these sums over runs; the order is fixed by the compiled code, so results stay reproducible."""
    n = DT.shape[0]
    t = 0
    for a in range(n):
        da = DT[a]
        acc1 = 0.0
        acc3 = 0.0
        acc4 = 0.0
        for q in range(cnt):
            v = da[q]
            v2 = v * v
            acc1 += v
            acc3 += v2 * v
            acc4 += v2 * v2
        s1[a] += acc1
        s3[a] += acc3
        s4[a] += acc4
        for b in range(a, n):
            db = DT[b]
            acc = 0.0
            for q in range(cnt):
                acc += da[q] * db[q]
            s2[t] += acc
            t += 1


@nb.njit(cache=True, parallel=True)
def mc_batch_kernel(model_id, p, x_fine, ref_fine, substeps, dt, S0, seed, first_chunk, n_chunks,
                    chunk_runs, runs_total, pos_idx, n_noise, ki, wi, fi, face_A, face_b, obs_off, nom_lb,
                    lb_order, nom_lb_min, lb_block, prune, div_r2, samples, S1, S2, S3, S4, n_valid, coll, coll_any,
                    n_div, ground_lo, ground_hi, ground_z, coll_ground):
    """Integrate chunks first_chunk .. first_chunk + n_chunks - 1 (in parallel).

    The ground: a run whose position at a fine step i in [ground_lo, ground_hi) is below z =
    ground_z [m] (z up; pos_idx[2]; the vehicle's radius) has met it (coll_ground[c]; counted in coll_any[c] too). A step's segment
    can only reach below ground_z through an end below it, so the ends are the exact test.

    Per chunk c (local index) writes S1[c] (K+1, n), S2[c] (K+1, n(n+1)/2) upper triangle row by
    row, S3[c], S4[c] (K+1, n) sums of d, d d^T, d^3, d^4; n_valid[c] (K+1,) contributing runs;
    coll[c] (N_obs,) runs that entered each obstacle; coll_any[c] runs that entered any obstacle;
    n_div[c] runs that diverged (non-finite, or |d_pos|^2 > div_r2[k] at output time k [m^2]);
    samples[r] (K+1, 3) for runs r < len(samples).
    All output arrays must be zero on entry. Within a chunk the time loop is outside the run loop:
    consecutive model evaluations are then independent, so the CPU overlaps their (long) latency
    chains instead of waiting for each step of one run.
    """
    n = x_fine.shape[1]
    nw = n_noise
    K = (x_fine.shape[0] - 1) // substeps
    n_obs = obs_off.shape[0] - 1
    keep = samples.shape[0]
    inv_sqrt_dt = 1.0 / math.sqrt(dt)
    i0, i1, i2 = pos_idx[0], pos_idx[1], pos_idx[2]
    nz = substeps * nw
    for c in nb.prange(n_chunks):
        chunk = first_chunk + c
        r_begin = chunk * chunk_runs
        nr = min(r_begin + chunk_runs, runs_total) - r_begin
        X = np.empty((nr, n))
        Z = np.empty((nr, max(n, nz)))
        ST = np.empty((nr, 4), np.uint64)
        hit = np.zeros((nr, max(n_obs, 1)), np.bool_)
        grounded = np.zeros(nr, np.bool_)
        dev2 = np.zeros(nr)  # |position - nominal|^2 of each run at its current step [m^2]
        alive = np.ones(nr, np.bool_)
        DT = np.empty((n, nr))  # deviations of the chunk's runs at the current output time
        x = np.empty(n)
        xdot = np.empty(n)
        d = np.empty(n)
        nn = np.empty(nw)
        dummy = np.empty((1, 1))
        for q in range(nr):
            seed_state(stream_key(seed, np.uint64(r_begin + q)), ST[q])
            # initial state x_nom(0) + S0 z
            fill_normals(ST[q], Z[q], 0, n, ki, wi, fi)
            for a in range(n):
                acc = x_fine[0, a]
                for b in range(n):
                    acc += S0[a, b] * Z[q, b]
                X[q, a] = acc
            if ground_lo <= 0 < ground_hi and X[q, i2] < ground_z:
                grounded[q] = True
            if n_obs > 0:
                dx = X[q, i0] - x_fine[0, i0]
                dy = X[q, i1] - x_fine[0, i1]
                dz = X[q, i2] - x_fine[0, i2]
                dev2[q] = dx * dx + dy * dy + dz * dz
                # the start point: a segment of length zero
                _check_segment(X[q, i0], X[q, i1], X[q, i2], X[q, i0], X[q, i1], X[q, i2], dev2[q], nom_lb[0],
                               lb_order[0], face_A, face_b, obs_off, hit[q], prune)
        for k in range(K + 1):
            if k > 0:
                for q in range(nr):
                    if alive[q]:
                        fill_normals(ST[q], Z[q], 0, nz, ki, wi, fi)
                base = (k - 1) * substeps
                for s in range(substeps):
                    i = base + s
                    ref = ref_fine[i]
                    # per step, not per run: the nominal end point and block i's bounds
                    nx1, ny1, nz1 = x_fine[i + 1, i0], x_fine[i + 1, i1], x_fine[i + 1, i2]
                    lb_i = i // lb_block
                    lm = nom_lb_min[lb_i]
                    check_all = (not prune) or lm <= 0.0
                    lm2 = lm * lm
                    in_ground = ground_lo <= i + 1 < ground_hi
                    for q in range(nr):
                        if not alive[q]:
                            continue
                        # copy in/out instead of a view X[q]: no per-step array-struct overhead
                        for a in range(n):
                            x[a] = X[q, a]
                        for j in range(nw):
                            nn[j] = Z[q, s * nw + j] * inv_sqrt_dt
                        model_eval_inline(model_id, x, ref, nn, p, xdot, False, dummy, dummy, dummy)
                        ax, ay, az = x[i0], x[i1], x[i2]
                        for a in range(n):
                            x[a] += dt * xdot[a]
                            X[q, a] = x[a]
                        if in_ground and x[i2] < ground_z:
                            grounded[q] = True
                        if n_obs > 0:
                            # the step's straight segment from (ax, ay, az) to the new position: both
                            # ends' deviations from their nominals (the start's is the last step's
                            # end's, kept in dev2) against block i's lower bounds
                            dx = x[i0] - nx1
                            dy = x[i1] - ny1
                            dz = x[i2] - nz1
                            d1 = dx * dx + dy * dy + dz * dz
                            dd = max(dev2[q], d1)
                            dev2[q] = d1
                            if check_all or dd >= lm2:
                                _check_segment(ax, ay, az, x[i0], x[i1], x[i2], dd, nom_lb[lb_i], lb_order[lb_i],
                                               face_A, face_b, obs_off, hit[q], prune)
            io = k * substeps
            cnt = 0
            for q in range(nr):
                if not alive[q]:
                    continue
                r = r_begin + q
                finite = True
                for a in range(n):
                    d[a] = X[q, a] - x_fine[io, a]
                    if not abs(d[a]) <= DIVERGED:  # also catches NaN
                        finite = False
                if finite and not (d[i0] * d[i0] + d[i1] * d[i1] + d[i2] * d[i2] <= div_r2[k]):
                    finite = False
                if not finite:
                    alive[q] = False
                    n_div[c] += 1
                    if r < keep:
                        for kk in range(k, K + 1):
                            samples[r, kk, 0] = np.nan
                            samples[r, kk, 1] = np.nan
                            samples[r, kk, 2] = np.nan
                    continue
                n_valid[c, k] += 1
                for a in range(n):
                    DT[a, cnt] = d[a]
                cnt += 1
                if r < keep:
                    samples[r, k, 0] = X[q, i0]
                    samples[r, k, 1] = X[q, i1]
                    samples[r, k, 2] = X[q, i2]
            _accumulate(DT, cnt, S1[c, k], S2[c, k], S3[c, k], S4[c, k])
        for q in range(nr):
            any_hit = grounded[q]
            if grounded[q]:
                coll_ground[c] += 1
            for j in range(n_obs):
                if hit[q, j]:
                    coll[c, j] += 1
                    any_hit = True
            if any_hit:
                coll_any[c] += 1


@nb.njit(cache=True)
def _add_in_order(total, parts, n_parts):
    """total += parts[0] + parts[1] + ... (sequentially, so the rounding is batch-independent)."""
    flat_t = total.reshape(-1)
    for c in range(n_parts):
        flat_p = parts[c].reshape(-1)
        for i in range(flat_t.shape[0]):
            flat_t[i] += flat_p[i]
