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

import math
from dataclasses import dataclass
from typing import NamedTuple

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


class GroundWindow(NamedTuple):
    """When and where the ground is an obstacle: times t0..t1 [s]; a position reference below
    z = level [m] (z up; the vehicle's radius, 0 for a point vehicle) touches the ground."""

    t0: float
    t1: float
    level: float = 0.0


def ground_window(desired: DesiredTrajectory, level: float = 0.0) -> GroundWindow:
    """The times at which the ground is an obstacle for this plan, for a vehicle whose position
    reference touches the ground below z = level [m] (`GroundWindow`).

    The whole flight, except a take-off leg (first waypoint at z <= 0: until the first corner)
    and a landing leg (last waypoint at z <= 0: from the last corner on), where being at the
    ground is the plan (ground contact and ground effect are outside the vehicle models). A plan
    declares ground contact by a waypoint at z <= 0, whatever the level: a level flight below the
    level is not a landing, it is an airframe in the ground."""
    level = float(level)
    if not (math.isfinite(level) and level >= 0.0):
        raise ValueError(f"ground level must be finite and >= 0, got {level}")
    wp = np.asarray(desired.waypoints, float)
    tc = np.asarray(desired.corner_times, float)
    t0, t1 = float(desired.t_start), float(desired.t_end)
    if len(wp) >= 2 and wp.shape[1] == 3:
        if wp[0, 2] <= 0.0:
            t0 = max(t0, float(tc[1]))
        if wp[-1, 2] <= 0.0:
            t1 = min(t1, float(tc[-2]))
    return GroundWindow(t0, t1, level)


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


# ---------------------------------------------------------------------------------------------
# Flyable plans: corner feasibility, acceleration-limited blends, turn-radius fillets
# ---------------------------------------------------------------------------------------------
#
# Peak acceleration of a blended corner: v(t) = v_before + dv S(u), u = (t - t_j)/w + 1/2, so
# a(t) = dv S'(u)/w with S'(u) = 6u(1 - u), largest at u = 1/2: |a|_max = 1.5 |dv| / w. A
# coordinated turn makes a horizontal acceleration a_h with bank tan(mu) = a_h / g.

BLEND_PEAK = 1.5  # max of S'(u) = 6u(1-u)


def corner_peak_acceleration(traj: DesiredTrajectory) -> tuple[np.ndarray, np.ndarray]:
    """(total, horizontal) peak acceleration [m/s^2] of each corner's blend, (N+1,) each:
    1.5 |dv_j| / w_j (0 where the velocity does not change)."""
    w = np.asarray(traj.widths, float)
    dv = np.asarray(traj.dv, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        tot = np.where(w > 0, BLEND_PEAK * np.linalg.norm(dv, axis=1) / np.where(w > 0, w, 1.0), 0.0)
        hor = np.where(w > 0, BLEND_PEAK * np.linalg.norm(dv[:, :2], axis=1) / np.where(w > 0, w, 1.0), 0.0)
    return tot, hor


@dataclass(frozen=True)
class CornerProblem:
    """A corner the vehicle cannot fly: waypoint index, heading change [rad], bank needed and
    allowed [rad], peak horizontal acceleration [m/s^2], and a one-line reason."""

    index: int
    turn_angle: float
    bank_needed: float
    bank_max: float
    acceleration: float
    reason: str


def corner_feasibility(traj: DesiredTrajectory, max_bank: float, gravity: float = 9.80665) -> list[CornerProblem]:
    """Corners of a blended plan whose peak horizontal acceleration needs a bank beyond max_bank [rad]
    (tan(mu) = 1.5 |dv_h| / (w g)); empty when every corner can be flown. Conservative: dv_h includes
    any change of horizontal speed, not only the turn."""
    if not 0.0 < max_bank < 0.5 * np.pi:
        raise ValueError(f"max_bank must lie in (0, pi/2), got {max_bank}")
    _, a_h = corner_peak_acceleration(traj)
    need = np.arctan(a_h / gravity)
    v_seq = traj.v_before + np.concatenate([np.zeros((1, 3)), np.cumsum(traj.dv, axis=0)])
    out = []
    for j in np.flatnonzero(need > max_bank * (1.0 + 1e-12)):
        a, b = v_seq[j, :2], v_seq[j + 1, :2]
        na, nb_ = np.linalg.norm(a), np.linalg.norm(b)
        ang = float(np.arccos(np.clip(a @ b / (na * nb_), -1.0, 1.0))) if na > 0 and nb_ > 0 else 0.0
        out.append(CornerProblem(
            index=int(j), turn_angle=ang, bank_needed=float(need[j]), bank_max=float(max_bank),
            acceleration=float(a_h[j]),
            reason=(f"corner at waypoint {j} turns {np.degrees(ang):.0f} deg in a {traj.widths[j]:.2f} s blend: "
                    f"peak acceleration {a_h[j]:.2f} m/s^2 needs a bank of {np.degrees(need[j]):.0f} deg "
                    f"(max_bank {np.degrees(max_bank):.0f} deg)")))
    return out


def acceleration_limited_widths(waypoints, corner_times, blend_time: float, start_at_rest: bool,
                                end_at_rest: bool, max_acceleration: float) -> np.ndarray:
    """Blend windows [s] w_j = max(min(blend_time, room_j), 1.5 |dv_j| / a_max) so that every corner's commanded
    acceleration stays <= max_acceleration [m/s^2]; raises ValueError naming the first corner whose
    window does not fit in half of its adjacent legs (slow the plan down or lengthen the legs)."""
    a_max = float(max_acceleration)
    if not (np.isfinite(a_max) and a_max > 0):
        raise ValueError(f"max_acceleration must be positive, got {max_acceleration}")
    base = build_desired_trajectory(waypoints, corner_times, blend_time, start_at_rest, end_at_rest)
    need = BLEND_PEAK * np.linalg.norm(base.dv, axis=1) / a_max
    durations = np.diff(np.asarray(corner_times, float))
    room = np.minimum(np.concatenate([[np.inf], durations]), np.concatenate([durations, [np.inf]]))
    bad = np.flatnonzero(need > room * (1.0 + 1e-12))
    if len(bad):
        j = int(bad[0])
        raise ValueError(f"corner at waypoint {j} needs a {need[j]:.2f} s blend window to keep the acceleration "
                         f"<= {a_max:g} m/s^2 but its legs leave {room[j]:.2f} s")
    return np.maximum(np.minimum(blend_time, room), need)


def build_acceleration_limited_trajectory(waypoints, corner_times, blend_time: float, start_at_rest: bool,
                                          end_at_rest: bool, max_acceleration: float) -> DesiredTrajectory:
    """The blended trajectory with per-corner windows from `acceleration_limited_widths` (quadrotor:
    |r_des''| <= max_acceleration [m/s^2] everywhere, since the windows do not overlap)."""
    w = acceleration_limited_widths(waypoints, corner_times, blend_time, start_at_rest, end_at_rest,
                                    max_acceleration)
    base = build_desired_trajectory(waypoints, corner_times, float(np.max(w)), start_at_rest, end_at_rest)
    p = np.asarray(waypoints, float)
    tc = np.asarray(corner_times, float)
    widths = np.where(np.linalg.norm(base.dv, axis=1) > 0, w, 0.0)
    shift = tc[0] - 0.5 * widths[0]
    tc0 = tc - shift
    return DesiredTrajectory(start=p[0] - base.v_before * tc0[0], v_before=base.v_before, corner_times=tc0,
                             dv=base.dv, widths=widths, t_start=0.0, t_end=float(tc0[-1] + 0.5 * widths[-1]),
                             waypoints=p)


def turn_radius(speed: float, max_bank: float, gravity: float = 9.80665) -> float:
    """Minimum turn radius R = V^2 / (g tan(mu_max)) [m] of a coordinated turn at speed V [m/s]."""
    if not 0.0 < max_bank < 0.5 * np.pi:
        raise ValueError(f"max_bank must lie in (0, pi/2), got {max_bank}")
    return float(speed) ** 2 / (gravity * np.tan(max_bank))


@dataclass(frozen=True)
class FilletedPlan:
    """A turn-radius-respecting trajectory and how it departs from the declared polyline.

    trajectory: a DesiredTrajectory (the existing evaluator and kernels fly it unchanged);
    kept (K,) indices of the original waypoints kept as corners (others merged away); arc_radius
    [m] of the circles the arcs follow; turn_angles (K,) [rad] heading change at each kept corner;
    deviation_bound [m] = max over kept corners of R_arc (1/cos(theta/2) - 1), the largest distance
    of the arc from its corner vertex (a bound on the distance to the kept polyline); max_deviation
    [m] the sampled distance of the path from the ORIGINAL polyline (includes merged corners):
    buffers protecting the polyline must be grown by it.
    """

    trajectory: DesiredTrajectory
    kept: np.ndarray
    arc_radius: float
    turn_angles: np.ndarray
    deviation_bound: float
    max_deviation: float


MAX_SUB_TURN = np.radians(10.0)  # heading change per sub-chord of an arc
MIN_ARC_CHORD = 1.0  # [m] a corner whose arc would be shorter is merged away (straightened): a
# millimetre leg's direction would be at the mercy of any rounding of the waypoints (a written plan)


def _turns(p: np.ndarray) -> np.ndarray:
    """Heading change [rad] at each interior vertex of polyline p (M,3); 0 at the ends."""
    u = np.diff(p, axis=0)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    c = np.clip(np.sum(u[:-1] * u[1:], axis=1), -1.0, 1.0)
    return np.concatenate([[0.0], np.arccos(c), [0.0]])


def distance_to_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance [m] of each point (M,3) to the polyline poly (N,3): per point the minimum over the
    segments of the distance to the segment's closest point a + s (b - a), s = clip((p - a).(b - a)
    / |b - a|^2, 0, 1) (a point polyline: the distance to that point). Compiled, one pass over
    points x segments without temporaries (the numpy form, kept as `_distance_to_polyline_numpy`
    for the tests, built (points, segments, 3) blocks: `python -m bench kernels` times both, 3.8 vs 52 ms on
    16,700 points x 39 segments)."""
    points = np.ascontiguousarray(points, dtype=float)
    poly = np.ascontiguousarray(poly, dtype=float)
    if poly.ndim != 2 or points.ndim != 2 or poly.shape[1] != points.shape[1] or len(poly) == 0:
        raise ValueError("expected points (M, k) and a polyline (N >= 1, k)")
    out = np.empty(len(points))
    _distance_to_polyline_kernel(points, poly, out)
    return out


@nb.njit(cache=True)
def _distance_to_polyline_kernel(points, poly, out):
    M, k = points.shape
    S = poly.shape[0] - 1
    for m in range(M):
        best = np.inf
        if S == 0:
            acc = 0.0
            for c in range(k):
                d = points[m, c] - poly[0, c]
                acc += d * d
            best = acc
        for s in range(S):
            L2 = 0.0
            dot = 0.0
            for c in range(k):
                ab = poly[s + 1, c] - poly[s, c]
                L2 += ab * ab
                dot += (points[m, c] - poly[s, c]) * ab
            u = dot / max(L2, 1e-300)
            u = min(max(u, 0.0), 1.0)
            acc = 0.0
            for c in range(k):
                d = points[m, c] - (poly[s, c] + u * (poly[s + 1, c] - poly[s, c]))
                acc += d * d
            if acc < best or acc != acc:  # a NaN stays NaN, as numpy's min would give
                best = acc
                if acc != acc:
                    break
        out[m] = np.sqrt(best)


def _distance_to_polyline_numpy(points: np.ndarray, poly: np.ndarray, block: int = 1 << 20) -> np.ndarray:
    """`distance_to_polyline` in numpy, vectorized over segments (the tests' oracle)."""
    points = np.asarray(points, float)
    a, b = poly[:-1], poly[1:]
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-300)
    out = np.empty(len(points))
    step = max(1, block // max(len(a), 1))
    for i in range(0, len(points), step):
        p = points[i:i + step]
        s = np.clip(np.einsum("msk,sk->ms", p[:, None, :] - a[None], ab) / L2, 0.0, 1.0)
        q = a[None] + s[..., None] * ab[None]
        out[i:i + step] = np.min(np.linalg.norm(p[:, None, :] - q, axis=2), axis=1)
    return out


def build_filleted_trajectory(waypoints, speed: float, radius: float) -> FilletedPlan:
    """Fixed-wing trajectory at constant speed [m/s] whose curvature never exceeds 1/radius [1/m].

    Each corner becomes a circular arc tangent to both legs (in the legs' plane), flown as sub-chords
    of at most 10 deg whose smoothstep blends abut; a blend of chord duration s turning by dtheta has
    peak acceleration 1.5 V^2 / R_arc at speed V cos(dtheta/2), so R_arc = 1.5 radius / cos^2(5 deg)
    keeps the peak curvature <= 1/radius, and r, r', r'' stay continuous. A leg too short for the
    tangent lengths R_arc tan(theta/2) of its two corners plus one sub-chord loses its interior
    vertex with the smaller turn (repeated until every leg fits); so does a corner turning so little
    that its arc would be shorter than MIN_ARC_CHORD (1 m). Starts and ends at speed (no rest).
    """
    p0 = np.asarray(waypoints, float)
    V = float(speed)
    if p0.ndim != 2 or p0.shape[1] != 3 or len(p0) < 2 or not np.all(np.isfinite(p0)):
        raise ValueError("waypoints must be finite, (N+1, 3) with N >= 1")
    if not (np.isfinite(V) and V > 0 and np.isfinite(radius) and radius > 0):
        raise ValueError("speed and radius must be positive")
    if np.any(np.linalg.norm(np.diff(p0, axis=0), axis=1) <= 0):
        raise ValueError("zero-length leg")
    R = 1.5 * float(radius) / np.cos(0.5 * MAX_SUB_TURN) ** 2
    keep = np.arange(len(p0))
    while True:
        p = p0[keep]
        th = _turns(p)
        th = np.where(th < 1e-9, 0.0, th)
        tan_len = R * np.tan(0.5 * np.minimum(th, np.pi - 1e-6))
        m_sub = np.maximum(np.ceil(th / MAX_SUB_TURN), 1)
        chord = 2.0 * R * np.sin(0.5 * th / m_sub)
        legs = np.linalg.norm(np.diff(p, axis=0), axis=1)
        need = tan_len[:-1] + tan_len[1:] + np.maximum(chord[:-1], chord[1:])
        bad = np.flatnonzero((legs < need) & ((th[:-1] > 0) | (th[1:] > 0)))
        tiny = np.flatnonzero((th > 0) & (2.0 * R * np.sin(0.5 * th) < MIN_ARC_CHORD))
        if len(bad) == 0 and len(tiny) == 0:
            break
        if len(tiny):
            drop = int(tiny[np.argmin(th[tiny])])
        else:
            i = int(bad[np.argmax(need[bad] - legs[bad])])
            cand = [j for j in (i, i + 1) if 0 < j < len(p) - 1]
            drop = min(cand, key=lambda j: th[j])
        if np.linalg.norm(p[drop + 1] - p[drop - 1]) <= 1e-9 * max(R, 1.0):
            raise ValueError(f"waypoint {int(keep[drop])} cannot be merged away (its neighbours coincide): "
                             f"the plan turns back within the turn radius {radius:.1f} m")
        keep = np.delete(keep, drop)
    pts = [p[0]]
    for j in range(1, len(p) - 1):
        if th[j] == 0.0:
            continue
        u1 = (p[j] - p[j - 1]) / np.linalg.norm(p[j] - p[j - 1])
        u2 = (p[j + 1] - p[j]) / np.linalg.norm(p[j + 1] - p[j])
        t1, t2 = p[j] - tan_len[j] * u1, p[j] + tan_len[j] * u2
        bis = u2 - u1
        c = p[j] + (R / np.cos(0.5 * th[j])) * bis / np.linalg.norm(bis)
        a, b = t1 - c, t2 - c
        s = np.linspace(0.0, 1.0, int(m_sub[j]) + 1)[:, None]
        arc = (np.sin((1 - s) * th[j]) * a + np.sin(s * th[j]) * b) / np.sin(th[j]) + c
        pts.extend(arc)
    pts.append(p[-1])
    pts = np.array(pts)
    keep_pt = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9 * max(R, 1.0)])
    pts = pts[keep_pt]
    times = corner_times_from_speed(pts, V)
    blend = float(np.min(np.diff(times)))
    arc_chords = chord[th > 0]
    if len(arc_chords):
        blend = float(np.max(arc_chords) / V)
    traj = build_desired_trajectory(pts, times, blend, False, False)
    tt = np.linspace(traj.t_start, traj.t_end, max(2000, int(20 * (traj.t_end - traj.t_start))))
    dev = float(distance_to_polyline(traj.sample(tt)[:, :3], p0).max())
    kept_th = th[1:-1]
    bound = float(np.max(R * (1.0 / np.cos(0.5 * kept_th) - 1.0), initial=0.0))
    return FilletedPlan(trajectory=traj, kept=keep, arc_radius=R, turn_angles=th, deviation_bound=bound,
                        max_deviation=dev)
