"""What a run's viewer has to tell, computed once from the run file (no viser, no sutm.stages).

The story of a run is a list of plan views — the declared plan, each outer planner iteration and
the final (replanned) plan — each with its trajectory, tube, per-building scan results and
verdict; and, for the declared plan, what went wrong where: the critical building, the violating
time window and the Monte Carlo fraction of runs that entered it. The camera frames that.

Also here: a ray–prism intersection for click picking, and the colour palette (Okabe–Ito, which
stays distinguishable under the common colour-vision deficiencies).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import footprint_groups
from .mcap_reader import Obstacle, RunData, Trajectory, Tube

# Okabe & Ito (2008) colour-blind-safe palette, RGB 0-255.
OI_ORANGE = (230, 159, 0)
OI_SKY = (86, 180, 233)
OI_GREEN = (0, 158, 115)
OI_YELLOW = (240, 228, 66)
OI_BLUE = (0, 114, 178)
OI_VERMILLION = (213, 94, 0)
OI_PURPLE = (204, 121, 167)
OI_BLACK = (30, 30, 30)

BUILDING = (150, 158, 172)
BUILDING_HIT = (222, 120, 60)     # violated by the plan shown (vermillion-tinted)
BUFFER = OI_YELLOW
DESIRED = OI_BLUE
NOMINAL = OI_GREEN
REPAIRED = OI_PURPLE
SAMPLES = (140, 140, 150)
TUBE = OI_SKY                     # the tube of the plan shown
VIOLATING = OI_VERMILLION         # its ellipsoids that touch a building
TREE = (175, 178, 186)
PLANNER_PATH = OI_BLACK
START = OI_GREEN
GOAL = OI_VERMILLION
VEHICLE = OI_BLACK
CURRENT = OI_ORANGE               # the vehicle's current ellipsoid


def hex_color(rgb) -> str:
    return "#%02x%02x%02x" % tuple(int(c) for c in rgb)


@dataclass
class PlanView:
    """One plan the viewer can show. key: 'declared', 'final' or 'iteration m'."""

    key: str
    label: str
    trajectory: Trajectory | None
    tube: Tube | None
    obstacles: list[dict]           # scan rows: name, clearance, min_ratio, first/last_violation_t
    safe: bool | None
    iteration: int | None = None    # planner iteration whose buffers/tree/path go with this view
    mc: dict = field(default_factory=dict)  # obstacle name -> MC fraction of runs that entered it

    @property
    def violated(self) -> list[dict]:
        return [o for o in self.obstacles if o.get("violated") or o.get("first_violation_t") is not None]

    @property
    def critical(self) -> dict | None:
        """The violated building with the most negative clearance, else the closest one."""
        rows = self.violated or [o for o in self.obstacles if o.get("clearance") is not None]
        if not rows:
            return None
        return min(rows, key=lambda o: o["clearance"] if o.get("clearance") is not None else math.inf)

    def first_violation_point(self) -> np.ndarray | None:
        """Tube centre at the first violating instant [m], or None."""
        if self.tube is None or not len(self.tube) or not np.any(self.tube.violating):
            return None
        return self.tube.center[int(np.argmax(self.tube.violating))]


def _mc_fractions(run: RunData) -> dict:
    out = {}
    for c in (run.mc_summary or {}).get("collisions", []) or []:
        if isinstance(c, dict) and c.get("obstacle") is not None and c.get("fraction") is not None:
            out[str(c["obstacle"])] = float(c["fraction"])
    return out


def _iteration_rows(it, names_all: list[str]) -> list[dict]:
    rows = []
    cl = np.asarray(it.clearance, float)
    for i, name in enumerate(it.obstacle_names):
        d = float(cl[i]) if i < len(cl) and np.isfinite(cl[i]) else None
        rows.append({"name": name, "clearance": d, "min_ratio": None, "first_violation_t": None,
                     "last_violation_t": None, "violated": d is not None and d < 0})
    return rows


def plan_views(run: RunData) -> list[PlanView]:
    """Declared, each outer iteration, final — those the run file has."""
    views = []
    scan = run.scan or {}
    views.append(PlanView("declared", "declared plan", run.nominal, run.tube, list(scan.get("obstacles") or []),
                          scan.get("safe"), mc=_mc_fractions(run)))
    names = [o.name for o in run.obstacles]
    for it in run.replan:
        traj = None
        if it.tube is not None and len(it.tube):
            traj = Trajectory(t=it.tube.t, position=it.tube.center, desired=it.tube.center)
        views.append(PlanView(f"iteration {it.m}", f"planner iteration {it.m}", traj, it.tube,
                              _iteration_rows(it, names), it.safe, iteration=it.m))
    ver = verification(run)
    if ver is not None and ver["plan"] == "declared":
        views[0].mc = {**views[0].mc, **{k: v["fraction"] for k, v in ver["per_obstacle"].items()}}
    if run.nominal_final is not None:
        sf = run.scan_final or {}
        mc = {k: v["fraction"] for k, v in ver["per_obstacle"].items()} \
            if ver is not None and ver["plan"] in ("replanned", "final") else {}
        views.append(PlanView("final", "replanned plan", run.nominal_final, run.tube_final,
                              list(sf.get("obstacles") or []), sf.get("safe"),
                              iteration=run.replan[-1].m if run.replan else None, mc=mc))
    return views


def _num(x) -> float | None:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
        return None
    return float(x)


def verification(run: RunData) -> dict | None:
    """The verification of the plan the verdict is about — the summary's `verification` (its
    Monte Carlo) and `verdict_reasons` — normalised, or None when the summary has neither.

    Read defensively (the run file may come from another version): numbers that are not finite
    numbers become None; `per_obstacle` may map a name to a fraction or to {count, fraction,
    upper95, lower95}; a reason may be {code, message} or a string. Returns {plan, runs, budget,
    collision_probability, upper95, lower95, diverged_runs, per_obstacle: {name: {fraction,
    count, upper95}}, reasons: [(code, message)], verdict}."""
    summary = run.summary if isinstance(run.summary, dict) else {}
    ver = summary.get("verification")
    reasons_in = summary.get("verdict_reasons")
    if not isinstance(ver, dict) and not isinstance(reasons_in, list):
        return None
    ver = ver if isinstance(ver, dict) else {}
    per = {}
    raw = ver.get("per_obstacle")
    for name, v in (raw.items() if isinstance(raw, dict) else ()):
        row = v if isinstance(v, dict) else {"fraction": v}
        frac = _num(row.get("fraction"))
        if frac is None:
            continue
        count = row.get("count")
        per[str(name)] = {"fraction": frac, "count": int(count) if _num(count) is not None else None,
                          "upper95": _num(row.get("upper95"))}
    reasons = []
    for r in reasons_in if isinstance(reasons_in, list) else ():
        if isinstance(r, dict) and r.get("message") is not None:
            reasons.append((str(r.get("code") or ""), str(r["message"])))
        elif isinstance(r, str):
            reasons.append(("", r))
    runs = ver.get("runs")
    plan = ver.get("plan")
    return {"plan": str(plan) if isinstance(plan, str) else None,
            "runs": int(runs) if _num(runs) is not None else None,
            "budget": _num(ver.get("budget")), "collision_probability": _num(ver.get("collision_probability")),
            "upper95": _num(ver.get("upper95")), "lower95": _num(ver.get("lower95")),
            "diverged_runs": int(ver["diverged_runs"]) if _num(ver.get("diverged_runs")) is not None else None,
            "per_obstacle": dict(sorted(per.items(), key=lambda kv: -kv[1]["fraction"])),
            "reasons": reasons, "verdict": summary.get("verdict") if isinstance(summary.get("verdict"), str) else None}


def story_box(run: RunData, view: PlanView) -> tuple[np.ndarray, np.ndarray] | None:
    """Box (lo, hi) [m] around the critical building and the violating part of the view's tube."""
    if not view.violated:
        return None
    crit = view.critical
    obst = {o.name: o for o in run.obstacles}
    pts = []
    if crit is not None and crit["name"] in obst:
        o = obst[crit["name"]]
        pts += [np.column_stack([o.footprint, np.full(len(o.footprint), o.z_min)]),
                np.column_stack([o.footprint, np.full(len(o.footprint), min(o.z_max, 2 * _alt(view) + 10))])]
    if view.tube is not None and np.any(view.tube.violating):
        tb = view.tube
        sel = tb.violating
        r = np.nanmax(tb.semi_axes[sel], axis=1, keepdims=True)
        pts += [tb.center[sel] - r, tb.center[sel] + r]
    allp = np.concatenate([p.reshape(-1, 3) for p in pts]) if pts else np.zeros((0, 3))
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    if not len(allp):
        return None
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.6 * max(float(np.max(hi - lo)), 20.0)  # some street around it
    return lo - pad, hi + pad


def _alt(view: PlanView) -> float:
    if view.trajectory is not None and len(view.trajectory.position):
        z = view.trajectory.position[:, 2]
        z = z[np.isfinite(z)]
        if len(z):
            return float(np.median(z))
    return 0.0


def _aabbs(obstacles: list[Obstacle]) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned boxes (lo, hi), each (N, 3) [m], of the obstacles (NaN for empty footprints)."""
    n = len(obstacles)
    lo, hi = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    for _k, idx, fp in footprint_groups([ob.footprint for ob in obstacles]):
        lo[idx, :2], hi[idx, :2] = fp.min(axis=1), fp.max(axis=1)
    lo[:, 2] = [ob.z_min for ob in obstacles]
    hi[:, 2] = [ob.z_max for ob in obstacles]
    bad = np.isnan(lo[:, 0])
    lo[bad], hi[bad] = np.nan, np.nan
    return lo, hi


def ray_pick(obstacles: list[Obstacle], origin, direction, aabbs=None) -> tuple[int, float] | None:
    """Nearest obstacle a ray hits: (index, distance [m]) or None. A vectorized slab test against
    the obstacles' bounding boxes (`aabbs`, from `_aabbs`, computed if not given) picks the
    candidates; each is then tested exactly as a convex prism: the footprint's edge half-planes
    plus the bottom and top planes."""
    o = np.asarray(origin, float)
    d = np.asarray(direction, float)
    n = np.linalg.norm(d)
    if not np.isfinite(n) or n == 0 or not np.all(np.isfinite(o)):
        return None
    d = d / n
    lo, hi = aabbs if aabbs is not None else _aabbs(obstacles)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < 1e-15, np.nan, d)
        ta, tb = (lo - o) * inv, (hi - o) * inv
        near_t = np.fmin(ta, tb)
        far_t = np.fmax(ta, tb)
        # axes the ray runs parallel to: inside the slab or missed
        par = np.abs(d) < 1e-15
        inside = (o >= lo) & (o <= hi)
        near_t = np.where(par, np.where(inside, -np.inf, np.inf), near_t)
        far_t = np.where(par, np.where(inside, np.inf, -np.inf), far_t)
        t_in = np.max(near_t, axis=1)
        t_out = np.min(far_t, axis=1)
    cand = np.flatnonzero(np.isfinite(t_out) & (t_out >= np.maximum(t_in, 0.0) - 1e-9))
    best = None
    for i in cand[np.argsort(t_in[cand], kind="stable")]:
        if best is not None and t_in[i] > best[1] + 1e-9:
            break  # boxes sorted by entry: no later prism can be nearer
        ob = obstacles[i]
        fp = np.asarray(ob.footprint, float)
        if len(fp) < 3:
            continue
        area = 0.5 * np.sum(fp[:, 0] * np.roll(fp[:, 1], -1) - np.roll(fp[:, 0], -1) * fp[:, 1])
        if area < 0:
            fp = fp[::-1]
        e = np.roll(fp, -1, axis=0) - fp
        nrm = np.column_stack([e[:, 1], -e[:, 0]])  # outward for counter-clockwise
        A = np.column_stack([nrm, np.zeros(len(nrm))])
        b = np.sum(nrm * fp, axis=1)
        A = np.vstack([A, [0, 0, 1.0], [0, 0, -1.0]])
        b = np.concatenate([b, [ob.z_max, -ob.z_min]])
        t0, t1 = 0.0, math.inf
        num = b - A @ o
        den = A @ d
        ok = True
        for nu, de in zip(num, den):
            if abs(de) < 1e-15:
                if nu < 0:
                    ok = False
                    break
                continue
            t = nu / de
            if de < 0:
                t0 = max(t0, t)
            else:
                t1 = min(t1, t)
            if t0 > t1:
                ok = False
                break
        if ok and (best is None or t0 < best[1]):
            best = (int(i), float(t0))
    return best


def plan_paths(run: RunData, views: list[PlanView]) -> list[np.ndarray]:
    """Every path the scene draws, as (N, 3) polylines [m] without NaN rows: each view's nominal
    and desired trajectory, and each planner iteration's path at its altitude."""
    out = []
    for v in views:
        if v.trajectory is not None:
            out += [v.trajectory.position, v.trajectory.desired]
    for it in run.replan:
        if len(it.path):
            out.append(np.column_stack([it.path, np.full(len(it.path), it.altitude)]))
    return [p[np.all(np.isfinite(p), axis=1)] for p in (np.asarray(q, float).reshape(-1, 3) for q in out)]


def arc_samples(path, step: float) -> np.ndarray:
    """Points along a polyline (P, d) at equal arc-length spacing <= step [m], both ends included:
    every point of the polyline lies within step / 2 of one of them (along the arc, hence also in a
    straight line). A flown trajectory has ~17 samples a metre (6 m/s, 0.01 s); what `near_buildings`
    queries is then ~1 point per step, not one per sample (the 10 km, 99,856-building run: 501,517
    path samples; near_buildings 10.0 -> 1.4 s, the same mask)."""
    p = np.asarray(path, float)
    if len(p) < 2:
        return p.copy()
    seg = np.diff(p, axis=0)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    n = int(np.ceil(arc[-1] / step)) if arc[-1] > 0 else 0
    u = np.linspace(0.0, arc[-1], n + 1)
    i = np.clip(np.searchsorted(arc, u, side="right") - 1, 0, len(seg) - 1)
    L = arc[i + 1] - arc[i]
    frac = np.divide(u - arc[i], L, out=np.zeros_like(u), where=L > 0)
    return p[i] + np.clip(frac, 0.0, 1.0)[:, None] * seg[i]


def near_buildings(run: RunData, views: list[PlanView], distance: float, min_count: int = 0) -> np.ndarray:
    """Bool mask over run.obstacles: the buildings the viewer shows in full detail — named by a
    scan row of any view (clearance known), violated, or buffered by the planner, or whose
    footprint comes within `distance` [m] (horizontally) of any drawn path. A superset by
    construction (bounding circle of the footprint against path points spaced <= distance / 4).
    With at most `min_count` buildings, all of them."""
    n = len(run.obstacles)
    if n <= min_count:
        return np.ones(n, bool)
    mask = np.zeros(n, bool)
    index = {o.name: i for i, o in enumerate(run.obstacles)}
    named = set()
    for v in views:
        named |= {o["name"] for o in v.obstacles if o.get("clearance") is not None or o.get("violated")}
    for it in run.replan:
        named |= {nm for nm, b in zip(it.obstacle_names, it.buffers) if np.isfinite(b) and b > 1e-3}
    for nm in named:
        if nm in index:
            mask[index[nm]] = True
    step = max(distance / 4.0, 1e-3)
    pts = [arc_samples(p[:, :2], step) for p in plan_paths(run, views)]
    pts = np.vstack(pts) if pts else np.zeros((0, 2))
    if len(pts):
        from scipy.spatial import cKDTree

        centre = np.zeros((n, 2))
        radius = np.zeros(n)
        for _k, idx, fp in footprint_groups([o.footprint for o in run.obstacles]):
            c = 0.5 * (fp.min(axis=1) + fp.max(axis=1))
            centre[idx], radius[idx] = c, np.max(np.linalg.norm(fp - c[:, None, :], axis=2), axis=1)
        dist, _ = cKDTree(pts).query(centre, k=1)
        mask |= dist <= distance + radius + 0.5 * step
    return mask


def scene_bounds(run: RunData, obstacle_mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (lo, hi) [m] around the trajectories, tubes, planner paths and the
    obstacles selected by obstacle_mask (all when None): `RunData.bounds` restricted to what
    the camera and the marker sizes should fit (the near part of a large city)."""
    pts = [run.nominal.position, run.nominal.desired]
    for i, o in enumerate(run.obstacles):
        if obstacle_mask is not None and not obstacle_mask[i]:
            continue
        fp = o.footprint
        pts.append(np.column_stack([fp, np.full(len(fp), o.z_min)]))
        pts.append(np.column_stack([fp, np.full(len(fp), o.z_max)]))
    for tube in (run.tube, run.tube_final):
        if tube is not None and len(tube):
            r = np.nanmax(tube.semi_axes, axis=1, keepdims=True)
            pts += [tube.center - r, tube.center + r]
    if run.nominal_final is not None:
        pts.append(run.nominal_final.position)
    for it in run.replan:
        if len(it.path):
            pts.append(np.column_stack([it.path, np.full(len(it.path), it.altitude)]))
    allp = np.concatenate([np.asarray(p, float).reshape(-1, 3) for p in pts if np.size(p)])
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    if not len(allp):
        return np.zeros(3), np.ones(3)
    return allp.min(axis=0), allp.max(axis=0)
