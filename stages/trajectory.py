"""Desired trajectory r_des(t), r_des'(t), r_des''(t) from a waypoint flight plan.

The declared plan is a polyline p_0..p_N with corner times t_0..t_N (given, or from leg speeds):
straight legs flown at constant velocity v_j = (p_{j+1} - p_j) / (t_{j+1} - t_j). Each velocity
change at a corner (including start from rest and stop at the end) is blended over a window of
width w_j centred on the corner by the smoothstep S(u) = 3u^2 - 2u^3, u in [0, 1]:

    v(t) = v_before + sum_j dv_j S((t - t_j)/w_j + 1/2)
    r(t) = p_0 + v_before (t - t_0) + sum_j dv_j R_j(t),  R_j = w_j (u^3 - u^4/2) inside, t - t_j after

so acceleration is continuous (S' = 0 at both window ends), and outside the windows the position
is exactly on the declared polyline schedule (S is symmetric about u = 1/2). Windows are clipped to
the shorter adjacent leg (each half-window then takes at most half a leg), so they never overlap. Time starts at 0 at the first waypoint when the
vehicle starts from rest there (the start window begins at 0); world frame z up, metres, seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np


@dataclass(frozen=True)
class DesiredTrajectory:
    """Piecewise-analytic desired trajectory; evaluate with `sample(t)`.

    start [m] position at t=t_start; v_before [m/s]; corner_times (N+1,) [s]; dv (N+1,3) [m/s]
    velocity changes at the corners; widths (N+1,) [s] blend windows; t_start, t_end [s].
    """

    start: np.ndarray
    v_before: np.ndarray
    corner_times: np.ndarray
    dv: np.ndarray
    widths: np.ndarray
    t_start: float
    t_end: float
    waypoints: np.ndarray

    def sample(self, t: np.ndarray) -> np.ndarray:
        """Reference vectors (len(t), 9): position [m], velocity [m/s], acceleration [m/s^2]."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        w = np.maximum(self.widths, 1e-12)
        s = (t[:, None] - self.corner_times[None, :]) / w[None, :] + 0.5  # (T, N+1)
        u = np.clip(s, 0.0, 1.0)
        smooth = u * u * (3.0 - 2.0 * u)
        dsmooth = 6.0 * u * (1.0 - u) / w[None, :]
        ramp = np.where(s >= 1.0, t[:, None] - self.corner_times[None, :],
                        w[None, :] * (u**3 - 0.5 * u**4))
        ref = np.empty((len(t), 9))
        ref[:, 0:3] = self.start + np.outer(t - self.t_start, self.v_before) + ramp @ self.dv
        ref[:, 3:6] = self.v_before + smooth @ self.dv
        ref[:, 6:9] = dsmooth @ self.dv
        return ref


def build_desired_trajectory(waypoints: np.ndarray, corner_times: np.ndarray, blend_time: float,
                             start_at_rest: bool, end_at_rest: bool) -> DesiredTrajectory:
    """Build the blended trajectory of a plan: waypoints (N+1,3) [m], corner_times (N+1,) [s]
    strictly increasing, blend_time [s] (window width before clipping)."""
    p = np.asarray(waypoints, dtype=float)
    tc = np.asarray(corner_times, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2:
        raise ValueError("waypoints must be (N+1, 3) with N >= 1")
    durations = np.diff(tc)
    if np.any(durations <= 0):
        raise ValueError("corner times must be strictly increasing")
    v_leg = np.diff(p, axis=0) / durations[:, None]
    v_before = np.zeros(3) if start_at_rest else v_leg[0]
    v_after = np.zeros(3) if end_at_rest else v_leg[-1]
    v_seq = np.vstack([v_before, v_leg, v_after])
    dv = np.diff(v_seq, axis=0)  # (N+1, 3)
    # window j may take at most half of each adjacent finite leg
    left = np.concatenate([[np.inf], durations])
    right = np.concatenate([durations, [np.inf]])
    widths = np.minimum(blend_time, np.minimum(left, right))
    widths = np.where(np.linalg.norm(dv, axis=1) > 0, widths, 0.0)
    # the vehicle waits at p_0 until the first window opens; time 0 is when it opens
    shift = tc[0] - 0.5 * widths[0]
    tc0 = tc - shift
    t_start = 0.0
    t_end = float(tc0[-1] + 0.5 * widths[-1])
    start = p[0] - v_before * (tc0[0] - t_start)
    return DesiredTrajectory(start=start, v_before=v_before, corner_times=tc0, dv=dv, widths=widths,
                             t_start=t_start, t_end=t_end, waypoints=p)


def corner_times_from_speed(waypoints: np.ndarray, speed) -> np.ndarray:
    """Corner times [s] for legs flown at `speed` [m/s] (scalar or one per leg)."""
    lengths = np.linalg.norm(np.diff(np.asarray(waypoints, float), axis=0), axis=1)
    speed = np.broadcast_to(np.asarray(speed, float), lengths.shape)
    return np.concatenate([[0.0], np.cumsum(lengths / speed)])


@nb.njit(cache=True)
def reference_at(start, v_before, corner_times, dv, widths, n_corners, t, out):
    """Compiled twin of DesiredTrajectory.sample for one time t [s]; writes out (9,).

    Used inside the nominal kernels so that batches of plans never materialize their references.
    """
    t0 = 0.0
    for c in range(3):
        out[c] = start[c] + v_before[c] * (t - t0)
        out[3 + c] = v_before[c]
        out[6 + c] = 0.0
    for j in range(n_corners):
        w = widths[j] if widths[j] > 1e-12 else 1e-12
        s = (t - corner_times[j]) / w + 0.5
        if s <= 0.0:
            continue
        if s >= 1.0:
            for c in range(3):
                out[c] += dv[j, c] * (t - corner_times[j])
                out[3 + c] += dv[j, c]
        else:
            sm = s * s * (3.0 - 2.0 * s)
            ds = 6.0 * s * (1.0 - s) / w
            ramp = w * (s * s * s - 0.5 * s * s * s * s)
            for c in range(3):
                out[c] += dv[j, c] * ramp
                out[3 + c] += dv[j, c] * sm
                out[6 + c] += dv[j, c] * ds


def pack_trajectories(trajectories: list[DesiredTrajectory]):
    """Stack trajectories for the batch kernels: (start (B,3), v_before (B,3), corner_times (B,C),
    dv (B,C,3), widths (B,C), n_corners (B,)), padded to the largest corner count C."""
    B = len(trajectories)
    C = max(len(d.corner_times) for d in trajectories)
    start = np.zeros((B, 3))
    v_before = np.zeros((B, 3))
    ct = np.zeros((B, C))
    dv = np.zeros((B, C, 3))
    widths = np.zeros((B, C))
    nc = np.zeros(B, dtype=np.int64)
    for b, d in enumerate(trajectories):
        k = len(d.corner_times)
        start[b], v_before[b] = d.start, d.v_before
        ct[b, :k], dv[b, :k], widths[b, :k], nc[b] = d.corner_times, d.dv, d.widths, k
    return start, v_before, ct, dv, widths, nc
