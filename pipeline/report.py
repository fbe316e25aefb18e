"""Readable terminal summary of a run (plain text, no colour codes), formatted from the numbers
of the summary mapping (`summary.py`) at print time; nothing here is stored."""

from __future__ import annotations

import math


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def report_lines(summary: dict) -> list[list[str]]:
    """Rows for the terminal table: MC check, then what the scan found, building by building."""
    rows = []
    mc = summary.get("monte_carlo")
    if mc:
        worst = max(mc["channels"], key=lambda c: c["max_abs_rel_dev"])
        rows.append(["MC runs", f"{mc['runs']} (seed {mc['seed']})"])
        rows.append(["MC vs LC worst variance dev.", f"{100 * worst['max_abs_rel_dev']:.1f} % in {worst['channel']} "
                     f"at t = {worst['t_max']:.1f} s (95 % CI +-{100 * worst['ci_half_at_max']:.1f} %)"])
        hit = [c for c in mc["collisions"] if c["count"] > 0]
        for c in hit:
            rows.append([f"MC runs entering {c['obstacle']}", f"{100 * c['fraction']:.3f} % "
                         f"(95 % CI {100 * c['wilson95'][0]:.3f}-{100 * c['wilson95'][1]:.3f} %)"])
    scan = summary.get("scan")
    if scan:
        bad = [o for o in scan["obstacles"] if _finite(o["first_violation_t"])]
        for o in bad:
            rows.append([f"UNSAFE near {o['name']}", f"tube enters it t = {o['first_violation_t']:.1f}-"
                         f"{o['last_violation_t']:.1f} s, min c*2/c2 = {o['min_ratio']:.3f}, "
                         f"needs {-o['clearance']:.2f} m more clearance"])
        finite = [o for o in scan["obstacles"] if _finite(o["clearance"])]
        if finite and not bad:
            o = min(finite, key=lambda o: o["clearance"])
            rows.append(["closest building", f"{o['name']}: tube clears it by {o['clearance']:.2f} m "
                         f"(t = {o['clearance_t']:.1f} s)"])
    rp = summary.get("replan")
    if rp:
        rows.append(["replan", f"{rp['outer_iterations']} outer iterations, {rp['seconds']:.2f} s: {rp['reason']}"])
        rows.append(["replanned length", f"{rp['length_m']:.1f} m ({len(rp.get('waypoints', []))} waypoints)"])
        fin = summary.get("scan_replanned")
        if fin:
            bad = [o for o in fin["obstacles"] if _finite(o["first_violation_t"])]
            for o in bad:
                rows.append([f"replanned UNSAFE near {o['name']}", f"t = {o['first_violation_t']:.1f}-"
                             f"{o['last_violation_t']:.1f} s, needs {-o['clearance']:.2f} m more clearance"])
            finite = [o for o in fin["obstacles"] if _finite(o["clearance"])]
            if finite and not bad:
                o = min(finite, key=lambda o: o["clearance"])
                rows.append(["replanned closest building", f"{o['name']}: clears it by {o['clearance']:.2f} m"])
        if "replanned_scenario" in summary:
            rows.append(["replanned scenario", summary["replanned_scenario"]])
    return rows


def _rows(summary: dict) -> list[tuple[str, str]]:
    rows = [("scenario", f"{summary['scenario']} ({summary['vehicle']}, seed {summary['seed']})"),
            ("flight", f"{summary['duration_s']:.1f} s")]
    for stage, sec in summary.get("stage_seconds", {}).items():
        rows.append((f"stage {stage}", f"{sec * 1e3:9.2f} ms"))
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
    if "verdict" in summary:
        rows.append(("VERDICT", summary["verdict"]))
    rows.append(("output", summary["mcap"]))
    return rows


def table(summary: dict) -> str:
    """The summary as an aligned two-column table."""
    rows = _rows(summary)
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k.ljust(width)}  {v}" for k, v in rows)
