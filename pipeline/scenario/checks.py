"""Cross-field checks of a scenario that the per-field schema cannot express.

Besides consistency (waypoint shapes, times, steps, unique names, convex footprints, bounds) they
catch, before any stage runs, the inputs the stages could only fail on later:

* start or goal inside or touching a building (within `ENDPOINT_MARGIN` of a wall, a roof or a
  bottom face): its tube would touch the building at t = 0 whatever the plan;
* with replanning (`planner.enabled`) and obstacles: a plan that is not at one altitude (the
  replanner plans in 2-D at the flight altitude), and an `initial_buffer` that would swallow the
  start or goal: every building whose vertical extent contains the flight altitude starts with
  that buffer, so start and goal must be farther than it from each such footprint (horizontal
  half-plane distance max_k(n_k . p - c_k), the distance at which the planner's mitred buffered
  polygon reaches p). The message states the largest buffer that would be accepted.

Units SI, z up.
"""

from __future__ import annotations

import math

import numpy as np

from sutm.stages.geometry import MIN_FOOTPRINT_SIZE, ObstacleSet, convexity_problem
from sutm.stages.geometry import self_intersection as _self_intersection  # noqa: F401 (tests use it)
from sutm.stages.models import MODELS

from .build import corner_times, flight_altitude, obstacle_set, vehicle_radius, waypoints_3d
from .errors import ScenarioError, format_path
from .fields import MAX_COORD, MAX_DURATION, MAX_SPEED, MAX_STEPS
from .schema import MAX_RISK_BUDGET, ScenarioFile
from .table import ObstacleTable, clearly_convex, polygon_groups
from .vehicles import VEHICLES


# start/goal closer than this to a building face count as touching it [m]; also the slack kept
# between an accepted initial buffer and the start/goal (above the planner's own 1e-6 m + eps in
# `InformedRRTStar.max_buffers`, so an accepted buffer is never clamped for these buildings)
ENDPOINT_MARGIN = 1e-5


def _fmt(v) -> str:
    return "[" + ", ".join(f"{float(a):g}" for a in v) + "]"


def _floor_digits(x: float, digits: int = 4) -> float:
    """x rounded down to `digits` significant digits (a bound the user can copy and still pass)."""
    if not x > 0:
        return 0.0
    q = 10.0 ** (math.floor(math.log10(x)) - digits + 1)
    return math.floor(x / q) * q


def footprint_slack(obstacles: ObstacleSet, points: np.ndarray) -> np.ndarray:
    """(M, N) horizontal half-plane distance max_k(n_k . p - c_k) [m] of each point (M, 2+) to each
    footprint: negative inside, 0 on an edge; a footprint grown by b (mitred) contains p iff <= b."""
    p = np.atleast_2d(np.asarray(points, dtype=float))[:, :2]
    if not obstacles.prisms:
        return np.zeros((len(p), 0))
    fps = [pr.footprint for pr in obstacles.prisms]
    counts = np.array([len(f) for f in fps])
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    V = np.concatenate(fps)
    nxt = np.arange(len(V)) + 1
    nxt[start + counts - 1] = start        # each polygon's last vertex closes to its first
    e = V[nxt] - V
    n = np.stack([e[:, 1], -e[:, 0]], axis=1)  # outward for the counter-clockwise footprints
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    s = p @ n.T - np.sum(n * V, axis=1)
    return np.maximum.reduceat(s, start, axis=1)


def check_endpoints(s: ScenarioFile, pts: np.ndarray, obstacles: ObstacleSet, fail) -> None:
    """Start and goal strictly outside every building; with replanning, farther than initial_buffer."""
    ends = np.array([0, len(pts) - 1])
    names = ("start", "goal")
    radius = vehicle_radius(s)
    grown = f"; every building grown by vehicle.radius {radius:g} m" if radius > 0 else ""
    slack = footprint_slack(obstacles, pts[ends])                      # (2, N)
    z_min = np.array([pr.z_min for pr in obstacles.prisms])
    z_max = np.array([pr.z_max for pr in obstacles.prisms])
    vert = np.maximum(pts[ends, 2:3] - z_max, z_min - pts[ends, 2:3])  # (2, N), <= 0 within the height
    dist = np.maximum(slack, vert)  # polyhedral distance: <= 0 inside the closed prism
    for j in range(2):
        hit = np.flatnonzero(dist[j] <= ENDPOINT_MARGIN)
        if hit.size:
            k = int(hit[np.argmin(dist[j, hit])])
            pr, d = obstacles.prisms[k], float(dist[j, k])
            if d < -ENDPOINT_MARGIN:
                where = f"{-d:.4g} m inside"
            elif vert[j, k] >= slack[j, k]:
                face = "roof" if pts[ends[j], 2] >= pr.z_max - ENDPOINT_MARGIN else "bottom"
                where = f"on the {face} of"
            else:
                where = "on a wall of"
            fail(f"plan.waypoints[{ends[j]}]",
                 f"expected the {names[j]} outside every obstacle (got {_fmt(pts[ends[j]])}: {where} "
                 f"{pr.name!r}, z = {pr.z_min:g} to {pr.z_max:g} m, distance {max(d, 0.0):.3g} m{grown})")
    alt = flight_altitude(s)
    if not s.planner.enabled or alt is None:
        return
    meets = (z_min <= alt) & (alt <= z_max)
    if not np.any(meets):
        return
    sl = np.where(meets[None, :], slack, np.inf)
    j, k = np.unravel_index(int(np.argmin(sl)), sl.shape)
    bound = float(sl[j, k]) - ENDPOINT_MARGIN
    buf = s.planner.initial_buffer
    if buf > bound:
        fail("planner.initial_buffer",
             f"expected at most {_floor_digits(bound):g} m, the largest buffer that keeps start and goal "
             f"outside every building grown by it at z = {alt:g} m (the {names[j]} is {float(sl[j, k]):.4g} m "
             f"from {obstacles.prisms[k].name!r}) (got {buf:g} m)")


def check_one_altitude(s: ScenarioFile, pts: np.ndarray, fail) -> None:
    """Replanning plans in 2-D at one altitude: a climbing plan with buildings cannot be replanned."""
    if s.planner.enabled and s.obstacles and flight_altitude(s) is None:
        z = pts[:, 2]
        fail("plan.waypoints", f"expected [x, y] waypoints with plan.altitude, or [x, y, z] all at one "
                               f"altitude, when planner.enabled is true (the replanner flies one altitude; "
                               f"got z from {z.min():g} to {z.max():g} m): set planner.enabled: false to "
                               f"check this plan without replanning")


def footprint_thickness(V: np.ndarray) -> np.ndarray:
    """(G,) 2 area / perimeter [m] of the polygons V (G, K, 2): a thin footprint's width (a w x L
    rectangle gives w L / (w + L) ~ w), the rule that keeps a sliver polygon to the 1 mm a box side
    must have (a triangle 1e-7 m thick passed as a building)."""
    V = np.asarray(V, float)
    x, y = V[..., 0], V[..., 1]
    area = 0.5 * np.abs(np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1))
    per = np.sum(np.linalg.norm(np.roll(V, -1, axis=-2) - V, axis=-1), axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(per > 0, 2.0 * area / np.where(per > 0, per, 1.0), 0.0)


def _check_one_obstacle(tab: ObstacleTable, i: int, first: dict, fail) -> None:
    """Every rule for obstacle i, in order (the first broken one fails): exactly one footprint,
    top > base, a unique name, a simple convex polygon of >= 3 distinct vertices."""
    where = f"obstacles[{i}]"
    if tab.has_box[i] == tab.has_poly[i]:
        fail(where, "expected exactly one of 'box' or 'polygon'")
    base, top = float(tab.base[i]), float(tab.top[i])
    if not top > base:
        fail(f"{where}.top", f"expected top > base ({base:g} m) (got {top:g} m)")
    if tab.has_box[i] and not np.all(tab.size[i] >= MIN_FOOTPRINT_SIZE):
        fail(f"{where}.box.size", f"expected each side at least {MIN_FOOTPRINT_SIZE:g} m (got "
             f"[{float(tab.size[i, 0]):g}, {float(tab.size[i, 1]):g}])")
    name = tab.names[i]
    if first[name] != i:
        fail(f"{where}.name", f"expected a unique name ({name!r} is also obstacles[{first[name]}])")
    if tab.has_poly[i]:
        v = np.asarray(tab.polygon(i), float)
        if len(v) < 3:
            fail(f"{where}.polygon", f"expected a convex footprint of at least 3 vertices (got {len(v)})")
        e = np.linalg.norm(np.roll(v, -1, axis=0) - v, axis=1)
        if np.any(e == 0):
            k = int(np.argmax(e == 0))
            fail(f"{where}.polygon", f"expected a convex footprint; vertices {k} and {(k + 1) % len(v)} are equal")
        problem = convexity_problem(v)  # the one validator (names crossing edges)
        if problem:
            fail(f"{where}.polygon", f"expected a convex footprint; it {problem}")
        thick = float(footprint_thickness(v[None])[0])
        if not thick >= MIN_FOOTPRINT_SIZE:
            fail(f"{where}.polygon", f"expected a footprint at least {MIN_FOOTPRINT_SIZE:g} m thick, as a box's sides "
                                     f"(got 2 area / perimeter = {thick:.3g} m)")


def check_obstacles(tab: ObstacleTable, fail) -> None:
    """The per-obstacle rules of `_check_one_obstacle` for all obstacles, reporting the first broken
    rule of the first obstacle that breaks one (file order). Vectorized: an obstacle that clearly
    passes (one footprint, top > base, first use of its name, polygon `clearly_convex`) is not
    looked at again; every other one runs the one-by-one checks, which decide and word the error."""
    first: dict[str, int] = {}
    for i, name in enumerate(tab.names):
        first.setdefault(name, i)
    n = len(tab)
    suspect = (tab.has_box == tab.has_poly) | ~(tab.top > tab.base)
    suspect |= tab.has_box & ~np.all(tab.size >= MIN_FOOTPRINT_SIZE, axis=1)
    suspect |= np.fromiter((first[nm] != i for i, nm in enumerate(tab.names)), dtype=bool, count=n)
    polys = np.flatnonzero(tab.has_poly & ~suspect)
    for _, idx, V in polygon_groups(tab, polys):
        suspect[idx[~clearly_convex(V) | ~(footprint_thickness(V) >= MIN_FOOTPRINT_SIZE)]] = True
    for i in np.flatnonzero(suspect).tolist():
        _check_one_obstacle(tab, i, first, fail)


def check_consistency(s: ScenarioFile, label: str, obstacles: ObstacleSet | None = None) -> None:
    """Cross-field checks that the per-field schema cannot express. `obstacles`: the scenario's
    obstacles, already validated (a plan flown against a checked base scenario): the per-obstacle
    checks are skipped and the plan is checked against this set instead of a rebuilt one."""
    def fail(field, msg):
        raise ScenarioError(label, field, msg)

    model = MODELS[s.vehicle.type]
    if s.vehicle.mass < 1e-3:  # (> 0 is the schema's message; below a gram the accelerations overflow)
        fail("vehicle.mass", f"expected at least 0.001 kg (got {s.vehicle.mass:g})")
    if s.risk.max_collision_probability is None and 1.0 - s.beta > MAX_RISK_BUDGET:
        fail("risk.max_collision_probability",
             f"expected a budget of at most {MAX_RISK_BUDGET:g} per flight: the default 1 - beta = {1.0 - s.beta:.3g} "
             f"is larger (set risk.max_collision_probability, or beta >= {1.0 - MAX_RISK_BUDGET:g})")
    if s.monte_carlo.runs == 1:
        fail("monte_carlo.runs", "expected 0 (no Monte Carlo) or at least 2 runs (got 1)")
    wp = s.plan.waypoints
    if len(wp) < 2:
        fail("plan.waypoints", f"expected at least two waypoints (got {len(wp)})")
    dims = {len(w) for w in wp}
    if len(dims) != 1 or dims.pop() not in (2, 3):
        fail("plan.waypoints", "expected every waypoint as [x, y] or every one as [x, y, z]")
    for i, w in enumerate(wp):  # the schema already bounds them; kept for direct model construction
        if not all(math.isfinite(a) for a in w):
            fail(f"plan.waypoints[{i}]", "expected finite numbers")
        if any(abs(a) > MAX_COORD for a in w):
            fail(f"plan.waypoints[{i}]", "expected coordinates within 10,000 km")
    if len(wp[0]) == 2 and s.plan.altitude is None:
        fail("plan.altitude", "required when waypoints are [x, y]")
    if len(wp[0]) == 3 and s.plan.altitude is not None:
        fail("plan.altitude", "must be absent when waypoints are [x, y, z]")
    # z is up and the ground is z = 0 (buildings stand on it): a plan below it flies through the
    # ground, which no obstacle represents, and would be scanned as clear
    if s.plan.altitude is not None and s.plan.altitude < 0.0:
        fail("plan.altitude", f"expected a height above the ground, >= 0 m (z up, ground at z = 0) "
                              f"(got {s.plan.altitude:g})")
    for i, w in enumerate(wp):
        if len(w) == 3 and w[2] < 0.0:
            fail(f"plan.waypoints[{i}]", f"expected z >= 0 m, above the ground (z up, ground at z = 0) "
                                         f"(got {w[2]:g})")
    if (s.plan.times is None) == (s.plan.speed is None):
        fail("plan", "expected exactly one of 'times' or 'speed'")
    if s.plan.corners == "planner" and (len(wp[0]) != 2 or not isinstance(s.plan.speed, (int, float))):
        fail("plan.corners", "expected 'planner' corners only on a level plan ([x, y] waypoints with plan.altitude) "
                             "flown at one plan.speed, as the replanner writes it")
    pts = waypoints_3d(s)
    legs = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    if np.any(legs <= 1e-6):
        i = int(np.argmax(legs <= 1e-6))
        fail(f"plan.waypoints[{i + 1}]", "expected a waypoint different from the previous one (zero-length leg)")
    if s.plan.times is not None:
        if len(s.plan.times) != len(wp):
            fail("plan.times", f"expected one time per waypoint ({len(wp)}) (got {len(s.plan.times)})")
        dt_leg = np.diff(np.asarray(s.plan.times, float))
        if np.any(dt_leg <= 0):
            i = int(np.argmax(dt_leg <= 0))
            fail("plan.times", f"expected strictly increasing times (got {s.plan.times[i]:g} then "
                               f"{s.plan.times[i + 1]:g} s at waypoints {i} and {i + 1})")
        leg_speed = legs / dt_leg
        if np.any(leg_speed > MAX_SPEED):
            i = int(np.argmax(leg_speed > MAX_SPEED))
            fail(f"plan.times[{i + 1}]", f"expected a leg speed of at most {MAX_SPEED:g} m/s "
                                         f"(got {leg_speed[i]:.4g} m/s from waypoint {i} to {i + 1})")
    if isinstance(s.plan.speed, list) and len(s.plan.speed) != len(wp) - 1:
        fail("plan.speed", f"expected one speed per leg ({len(wp) - 1}) or a single number (got {len(s.plan.speed)})")
    ct = corner_times(s)
    duration = float(ct[-1] - ct[0])
    if not duration <= MAX_DURATION:
        fail("plan", f"expected a flight of at most 2 h (got {duration:.0f} s)")
    ratio = s.time.lc_dt / s.time.dt
    if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) % 2 != 0 or round(ratio) < 2:
        fail("time.lc_dt", f"expected an even multiple of time.dt ({s.time.dt:g} s) (got {s.time.lc_dt:g} s)")
    if duration / s.time.dt > MAX_STEPS:
        fail("time.dt", f"expected at most {MAX_STEPS:.0e} integration steps over the flight "
                        f"(got {duration / s.time.dt:.3g} for {duration:.0f} s at dt = {s.time.dt:g} s)")
    if s.scan.check_interval is not None:
        r = s.scan.check_interval / s.time.lc_dt
        if abs(r - round(r)) > 1e-9 * r or round(r) < 1:
            fail("scan.check_interval", f"expected a multiple of time.lc_dt ({s.time.lc_dt:g} s) "
                                        f"(got {s.scan.check_interval:g} s)")
    for name in s.initial.std:
        if name not in model.state_names:
            fail(format_path(("initial", "std", name)),
                 f"unknown state (expected one of the {s.vehicle.type} states: {', '.join(model.state_names)})")
    if len(s.obstacles) and obstacles is None:
        check_obstacles(ObstacleTable.from_models(s.obstacles), fail)
    if s.obstacles:
        obstacles = obstacle_set(s) if obstacles is None else obstacles
        check_one_altitude(s, pts, fail)
        check_endpoints(s, pts, obstacles, fail)
    extra = VEHICLES[s.vehicle.type].check_plan
    if extra is not None:
        extra(s, pts, ct, fail)
    if s.planner.bounds is not None:
        (x0, x1), (y0, y1) = s.planner.bounds
        if not (x1 > x0 and y1 > y0):
            fail("planner.bounds", f"expected [[x_min, x_max], [y_min, y_max]] with min < max "
                                   f"(got {_fmt(s.planner.bounds[0])}, {_fmt(s.planner.bounds[1])})")
        out = (pts[:, 0] < x0) | (pts[:, 0] > x1) | (pts[:, 1] < y0) | (pts[:, 1] > y1)
        if np.any(out):
            i = int(np.argmax(out))
            fail(f"plan.waypoints[{i}]", f"expected a waypoint inside planner.bounds "
                                         f"[[{x0:g}, {x1:g}], [{y0:g}, {y1:g}]] (got {_fmt(pts[i, :2])})")
    if s.planner.enabled and s.planner.speed is not None:
        straight = float(np.linalg.norm(pts[-1, :2] - pts[0, :2]))
        if straight / s.planner.speed > MAX_DURATION:
            fail("planner.speed", f"expected a speed that flies start to goal within 2 h "
                                  f"(got {s.planner.speed:g} m/s for {straight:.0f} m)")
        if straight / s.planner.speed / s.time.dt > MAX_STEPS:
            fail("planner.speed", f"expected at most {MAX_STEPS:.0e} integration steps for the replanned flight")
