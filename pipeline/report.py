"""Readable terminal summary of a run, formatted from the numbers of the summary mapping
(`summary.py`) at print time; nothing here is stored.

The table says which plan each finding is about -- `declared plan: UNSAFE near b23 ...`,
`replanned plan: SAFE ...` (or UNVERIFIED with its reasons) -- then the verdict and the plan it
is about, then every file the run wrote. Durations are in adaptive units (`duration`), and the
scan's c*²/c² is explained in words. Colour (the verdict only) is added when `color=True` (the CLI
passes it for a TTY; plain text otherwise). Fields written by other parts of the pipeline
(`verdict_reasons`, `verification`, `declared_plan_verdict`, ...) are all optional here.
"""

from __future__ import annotations

import math
from pathlib import Path

from .runfile import one_line

VERDICT_STYLE = {"SAFE": ("green", True), "UNSAFE": ("red", True), "UNVERIFIED": ("yellow", True),
                 "ERROR": ("red", True)}


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def duration(sec) -> str:
    """Seconds in an adaptive unit: 850 µs, 12.3 ms, 4.56 s, 2 min 05 s, 1 h 02 min."""
    if not _finite(sec) or sec < 0:
        return "-"

    def num(v: float) -> str:
        return f"{v:.2f}" if v < 10 else f"{v:.1f}" if v < 100 else f"{v:.0f}"

    if sec < 1e-3:
        return f"{num(sec * 1e6)} µs"
    if sec < 0.9995:
        return f"{num(sec * 1e3)} ms"
    if sec < 59.95:
        return f"{num(sec)} s"
    if sec < 3599.5:
        m, s = divmod(int(round(sec)), 60)
        return f"{m} min {s:02d} s"
    h, m = divmod(int(round(sec / 60)), 60)
    return f"{h} h {m:02d} min"


def _ratio_words(r: float) -> str:
    """What min c*²/c² means: c*² is the smallest squared Mahalanobis distance from the tube's
    centre to the building, c² the one the beta-tube must keep."""
    if r <= 0:
        return "min c*²/c² = 0: the planned path itself runs through the building"
    if r < 1:
        return (f"min c*²/c² = {r:.3f}: the building is at {r:.2f} of the squared Mahalanobis distance "
                f"the tube must keep (< 1: inside)")
    return f"min c*²/c² = {r:.3f}: the building is at {r:.2f} x the squared Mahalanobis distance the tube must keep"


def _plan_findings(scan: dict | None) -> tuple[str, list[list[str]]]:
    """(short status from the scan, detail rows) of one plan's scan payload."""
    if not scan:
        return "", []
    obs = scan.get("obstacles") or []
    bad = [o for o in obs if _finite(o.get("first_violation_t"))]
    rows = []
    for o in bad:
        detail = f"tube enters it t = {o['first_violation_t']:.1f}-{o.get('last_violation_t', float('nan')):.1f} s"
        if _finite(o.get("clearance")):
            detail += f", needs {-o['clearance']:.2f} m more clearance"
        rows.append([f"  {one_line(o['name'], 80)}", detail])
        if _finite(o.get("min_ratio")):
            rows.append(["", _ratio_words(o["min_ratio"])])
    ground = scan.get("ground_violation_s")
    if ground:
        rows.append(["  ground (z = 0)", f"tube reaches below it t = {ground[0]:.1f}-{ground[1]:.1f} s"])
        if not bad:
            return "UNSAFE: the tube reaches below the ground", rows
    if bad:
        names = ", ".join(one_line(o["name"], 40) for o in bad[:3]) + (" ..." if len(bad) > 3 else "")
        return f"UNSAFE near {names}" + (" and the ground" if ground else ""), rows
    finite = [o for o in obs if _finite(o.get("clearance"))]
    if finite:
        o = min(finite, key=lambda o: o["clearance"])
        t = f" (t = {o['clearance_t']:.1f} s)" if _finite(o.get("clearance_t")) else ""
        rows.append([f"  closest: {one_line(o['name'], 80)}", f"tube clears it by {o['clearance']:.2f} m{t}"])
        if _finite(o.get("min_ratio")):
            rows.append(["", _ratio_words(o["min_ratio"])])
        return f"clear of every building, closest {one_line(o['name'], 40)} by {o['clearance']:.2f} m", rows
    return "clear of every building", rows


def _mc_rows(mc: dict, plan: str) -> list[list[str]]:
    rows = [[f"MC runs ({plan} plan)", f"{mc['runs']:,} (seed {mc['seed']})"]]
    channels = [c for c in mc.get("channels", []) if _finite(c.get("max_abs_rel_dev"))]
    if channels:
        worst = max(channels, key=lambda c: c["max_abs_rel_dev"])
        ci = f" (95 % CI ±{100 * worst['ci_half_at_max']:.1f} %)" if _finite(worst.get("ci_half_at_max")) else ""
        rows.append(["MC vs LC worst variance dev.", f"{100 * worst['max_abs_rel_dev']:.1f} % in {worst['channel']} "
                     f"at t = {worst['t_max']:.1f} s{ci}"])
    for c in mc.get("collisions", []):
        if c.get("count", 0) > 0:
            lo, hi = c.get("wilson95", (float("nan"), float("nan")))
            rows.append([f"MC runs entering {one_line(c['obstacle'], 80)}",
                         f"{100 * c['fraction']:.3f} % (95 % CI {100 * lo:.3f}-{100 * hi:.3f} %)"])
    return rows


def _propagation_row(pc) -> list[str] | None:
    """One row: each method's worst position-variance deviation from the MC (max |dev|, t >= settle)."""
    if not isinstance(pc, dict) or not pc.get("channels"):
        return None
    parts = []
    for m, label in (("linear", "LC"), ("sigma_point", "sigma point")):
        ch = [c for c in pc["channels"] if c.get("kind") == "position" and _finite(c.get(f"{m}_max_abs_rel_dev"))]
        if ch:
            w = max(ch, key=lambda c: c[f"{m}_max_abs_rel_dev"])
            sel = " (selected)" if pc.get("selected") == m else ""
            parts.append(f"{label}{sel} {100 * w[f'{m}_max_abs_rel_dev']:.1f} % in {w['channel']}")
    if not parts:
        return None
    return [f"MC vs propagation, position var. ({one_line(pc.get('plan', ''), 20)})", "; ".join(parts)]


def _replanned(summary: dict) -> bool:
    rp = summary.get("replan")
    return (bool(rp) and bool(rp.get("waypoints"))) or "scan_replanned" in summary


def verdict_plan(summary: dict) -> str:
    """Which plan the run's verdict is about: 'replanned' when a repaired plan exists, else 'declared'."""
    ver = summary.get("verification")
    if isinstance(ver, dict) and ver.get("plan") in ("declared", "replanned"):
        return ver["plan"]
    return "replanned" if _replanned(summary) else "declared"


def _reasons(summary: dict) -> list[str]:
    out = []
    for r in summary.get("verdict_reasons") or []:
        if isinstance(r, dict):
            code, msg = r.get("code"), r.get("message")
            out.append(one_line(f"{code}: {msg}" if code and msg else msg or code or r, 300))
        else:
            out.append(one_line(r, 300))
    return out


def _verification_row(ver: dict) -> list[str] | None:
    if not isinstance(ver, dict):
        return None
    parts = []
    if ver.get("runs") is not None:
        plan = ver.get("plan") if isinstance(ver.get("plan"), str) else "final"
        parts.append(f"{ver['runs']:,} Monte Carlo runs of the {one_line(plan, 40)} plan")
    p, lo, hi = ver.get("collision_probability"), ver.get("lower95"), ver.get("upper95")
    if _finite(p):
        ci = f" (95 % CI {100 * lo:.3f}-{100 * hi:.3f} %)" if _finite(lo) and _finite(hi) else \
            f" (95 % upper bound {100 * hi:.3f} %)" if _finite(hi) else ""
        parts.append(f"P(collision) {100 * p:.3f} %{ci}")
    if _finite(ver.get("budget")):
        parts.append(f"budget {100 * ver['budget']:.3f} %")
    if ver.get("diverged_runs"):
        parts.append(f"{ver['diverged_runs']:,} runs diverged")
    return ["verification", "; ".join(parts)] if parts else None


def _declared_mc_verdict(summary: dict) -> str | None:
    """'UNSAFE by its Monte Carlo (0.5 % of runs collided)' when the verification rounds started
    from the declared plan (round 0 verified it, no replanning before) and a later round's plan is
    the verdict's: the declared plan's tube was clear, but its own verdict was not SAFE."""
    hist = (summary.get("verification_rounds") or {}).get("history") or []
    ver = summary.get("verification") or {}
    if len(hist) < 2 or ver.get("plan") != "replanned":
        return None
    h0 = hist[0]
    if h0.get("replan_reason") is not None or h0.get("length_m") is not None or not h0.get("verdict"):
        return None
    cp = h0.get("collision_probability")
    rate = f" ({100 * cp:.3g} % of runs collided)" if _finite(cp) else ""
    return f"{h0['verdict']} by its Monte Carlo{rate}; tube"


def report_lines(summary: dict) -> list[list[str]]:
    """Rows for the terminal table: the Monte Carlo check, then each plan's findings."""
    rows = []
    mc = summary.get("monte_carlo")
    if mc:
        rows += _mc_rows(mc, "declared")
    for key in ("propagation_comparison", "propagation_comparison_replanned"):
        row = _propagation_row(summary.get(key))
        if row:
            rows.append(row)
    status, detail = _plan_findings(summary.get("scan"))
    declared = summary.get("declared_plan_verdict") or (summary.get("verdict") if not summary.get("replan") else None)
    if declared is None and summary.get("scan"):
        declared = "SAFE" if summary["scan"].get("safe") else "UNSAFE"
    own = _declared_mc_verdict(summary)
    if own is not None:  # the rounds started from the declared plan: its tube was clear, its Monte Carlo was not
        declared = own
    if declared is not None or status:
        rows.append(["declared plan", _join(declared, status)])
    rows += detail
    rp = summary.get("replan")
    if rp:
        n_it = rp['outer_iterations']
        rows.append(["replan", f"{n_it} outer iteration{'' if n_it == 1 else 's'} in {duration(rp.get('seconds'))}: "
                     f"{one_line(rp.get('reason', ''), 200)}"])
        if _replanned(summary):
            if _finite(rp.get("length_m")):
                rows.append(["replanned length", f"{rp['length_m']:.1f} m ({len(rp.get('waypoints', []))} waypoints)"])
            status, detail = _plan_findings(summary.get("scan_replanned"))
            rows.append(["replanned plan", _join(summary.get("verdict"), status)])
            rows += detail
        else:
            rows.append(["replanned plan", f"none: {one_line(rp.get('reason', 'no plan found'), 200)}"])
    row = _verification_row(summary.get("verification"))
    if row:
        rows.append(row)
    return rows


def _join(verdict, status: str) -> str:
    if verdict and status.startswith(str(verdict)):
        return status
    return f"{verdict}: {status}" if verdict and status else str(verdict or status)


def output_paths(summary: dict) -> list[tuple[str, str]]:
    """(what, path) of every file the run wrote, in the order of the table."""
    out = []
    if summary.get("mcap"):
        out.append(("run (MCAP)", summary["mcap"]))
        out.append(("summary", str(Path(summary["mcap"]).parent / "summary.json")))
    if summary.get("mc_figure"):
        out.append(("figure, declared", summary["mc_figure"]))
    if summary.get("mc_figure_replanned"):
        out.append(("figure, replanned", summary["mc_figure_replanned"]))
    if summary.get("replanned_scenario"):
        out.append(("replanned scenario", summary["replanned_scenario"]))
    if summary.get("intent"):
        out.append(("operational intent", summary["intent"]))
    return out


def _style(text: str, verdict: str, color: bool) -> str:
    if not color or verdict not in VERDICT_STYLE:
        return text
    import typer

    fg, bold = VERDICT_STYLE[verdict]
    return typer.style(text, fg=fg, bold=bold)


def _rows(summary: dict, color: bool = False) -> list[tuple[str, str]]:
    radius = summary.get("vehicle_radius_m")
    size = (f"radius {radius:g} m" if _finite(radius) and radius > 0 else "a point: vehicle.radius 0") \
        if radius is not None else None
    rows = [("scenario", f"{one_line(summary.get('scenario', '?'), 80)} ({summary.get('vehicle', '?')}"
                         f"{', ' + size if size else ''}, seed {summary.get('seed', '?')})")]
    if _finite(summary.get("duration_s")):
        rows.append(("flight", f"{summary['duration_s']:.1f} s"))
    for stage, sec in summary.get("stage_seconds", {}).items():
        rows.append((f"stage {stage}", f"{duration(sec):>9}"))
    fig = summary.get("figures", {})
    if "nominal_max_tracking_error_m" in fig:
        rows.append(("nominal max tracking error", f"{fig['nominal_max_tracking_error_m']:.3f} m"))
    if "final_position_sigma_m" in fig:
        s = fig["final_position_sigma_m"]
        rows.append(("final position sigma x/y/z", f"{s['x']:.3f} / {s['y']:.3f} / {s['z']:.3f} m"))
    if "max_position_sigma_m" in fig:
        s = fig["max_position_sigma_m"]
        rows.append(("max position sigma x/y/z", f"{s['x']:.3f} / {s['y']:.3f} / {s['z']:.3f} m"))
    for line in report_lines(summary):
        rows.append(tuple(line))
    verdict = summary.get("verdict")
    if verdict:
        plan = verdict_plan(summary)
        text = f"{verdict} (the {plan} plan)" if verdict != "ERROR" else "ERROR"
        if verdict == "ERROR" and isinstance(summary.get("error"), dict):
            text += f": {one_line(summary['error'].get('message', ''), 300)}"
        rows.append(("VERDICT", _style(text, verdict, color)))
        for r in _reasons(summary):
            rows.append(("because", r))
    for what, path in output_paths(summary):
        rows.append((f"wrote {what}", one_line(path, 400)))
    return rows


def table(summary: dict, color: bool = False) -> str:
    """The summary as an aligned two-column table (ANSI colour on the verdict if `color`)."""
    rows = _rows(summary, color)
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k.ljust(width)}  {v}" for k, v in rows)
