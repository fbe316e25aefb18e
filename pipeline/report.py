"""Readable terminal summary of a run (plain text, no colour codes)."""

from __future__ import annotations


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
    for line in summary.get("report_lines", []):
        rows.append(tuple(line))
    if "verdict" in summary:
        rows.append(("VERDICT", summary["verdict"]))
    rows.append(("output", summary["mcap"]))
    return rows


def table(summary: dict) -> str:
    rows = _rows(summary)
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k.ljust(width)}  {v}" for k, v in rows)
