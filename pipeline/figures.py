"""Static figures of a run (PNG, matplotlib's Agg canvas; no global backend switch).

`plot_mc_vs_lc`: the paper's Figs. 5 and 7 for any (nominal, LC, MC) triple of one plan -- a row
per compared channel (positions x, y, z, then the velocity-like channels: vx, vy, vz or V, psi,
gamma) and three columns: the mean over time (LC's nominal vs the Monte Carlo mean; for positions
also the band the collision scan actually tests, the beta-ellipsoid's extent along the axis,
nominal +- c*sigma with c^2 the 3-DOF chi-square beta-quantile, and a few MC sample runs), the
variance (LC vs MC with the MC's 95 % sampling band) and the relative variance deviation
(MC - LC) / LC with its 95 % band. The legends sit below the panels, outside the data.

`write_figures(outset, name, model, out, beta)` draws the run's figures into its output set: the
declared plan's (`<name>_mc_vs_lc.png`) and, when the run carries a Monte Carlo of the final
replanned plan (`RunOutputs.verification_mc`, an `MCResult` on the output grid of
`out.replan.final`), the same figure for that plan (`<name>_replanned_mc_vs_lc.png`). Without
that Monte Carlo the second figure is skipped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from sutm.stages.lc import LCResult
from sutm.stages.mc import WILSON_Z, MCResult, MCvsLC
from sutm.stages.nominal import NominalResult
from sutm.stages.tube import beta_c2

from .mcap_io import create_exclusive

LC_COLOR = "#1f4e9c"
SP_COLOR = "#2a8f3c"
MC_COLOR = "#d0481b"
METHOD_LABELS = {"linear": "LC", "sigma_point": "sigma point"}
METHOD_COLORS = {"linear": LC_COLOR, "sigma_point": SP_COLOR}
SAMPLE_COLOR = "#9a9a9a"


def _sq(unit: str) -> str:
    if not unit:
        return ""
    return f"({unit})$^2$" if "/" in unit or "^" in unit else f"{unit}$^2$"


def plot_mc_vs_lc(path_png, nominal: NominalResult, lc: LCResult, mc: MCResult, comparison: MCvsLC,
                  title: str, dpi: int = 100, show_samples: int = 10, *, beta: float = 0.999,
                  units: dict[str, str] | None = None, methods: dict | None = None) -> Path:
    """Write the MC-vs-LC figure (`mc_vs_lc_figure`) to the new file `path_png` (O_EXCL, no
    symlinks) and return its path."""
    fig = mc_vs_lc_figure(nominal, lc, mc, comparison, title, dpi, show_samples, beta=beta, units=units,
                          methods=methods)
    path = Path(path_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    f = create_exclusive(path)  # a new name in the run's private staging directory
    try:
        with f:
            fig.savefig(f, format="png")
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path


def mc_vs_lc_figure(nominal: NominalResult, lc: LCResult, mc: MCResult, comparison: MCvsLC, title: str,
                    dpi: int = 100, show_samples: int = 10, *, beta: float = 0.999,
                    units: dict[str, str] | None = None, methods: dict | None = None) -> Figure:
    """The MC-vs-LC figure of one plan (an Agg-backed matplotlib Figure).

    Rows: the compared channels (`comparison.channels`; positions first). Columns: mean [unit]
    (positions with up to `show_samples` MC sample runs in grey and the beta-tube's extent
    +- c*sigma, c^2 = chi-square_3 quantile of `beta`), variance [unit^2], relative variance
    deviation [%]. `units` maps a state name to its unit (positions default to m). Times before
    comparison.settle_time are shaded in the deviation column (excluded from the maxima).

    methods (`pipeline.run.propagation_comparison`: {"selected", "results": {method: result},
    "linear": MCvsLC, "sigma_point": MCvsLC}) draws both propagations: the selected one as the
    primary curve (its tube band; a sigma-point mean and band centred on its propagated mean, as
    its tube is) and the other one beside it in the mean, variance and deviation columns. Without
    it, `lc` and `comparison` are drawn as LC.
    """
    curves = [("sigma_point" if _is_sp(lc) else "linear", lc, comparison)]
    if methods is not None:
        sel = methods["selected"]
        curves = [(m, methods["results"][m], methods[m]) for m in (sel, *[k for k in METHOD_LABELS if k != sel])]
        lc, comparison = curves[0][1], curves[0][2]
    t = mc.t
    pos = list(mc.position_index)
    pos_names = [mc.state_names[i] for i in pos]
    names = [n for n in pos_names if n in comparison.channels] + \
        [n for n in comparison.channels if n not in pos_names]
    units = {**{n: "m" for n in pos_names}, **(units or {})}
    c = float(np.sqrt(beta_c2(beta, 3)))
    rows = len(names)
    height = 2.25 * rows + 2.4  # [in]
    fig = Figure(figsize=(14.0, height), dpi=dpi)
    # fixed margins (constrained layout measured ~45 % of the figure's cost): 0.8 in on top for
    # the title, 1.8 in at the bottom for the time axis and, below it, the legends (outside every panel)
    fig.subplots_adjust(left=0.07, right=0.985, bottom=1.8 / height, top=1 - 0.8 / height, wspace=0.25, hspace=0.42)
    legend_top = 1.05 / height
    FigureCanvasAgg(fig)
    axs = np.atleast_2d(fig.subplots(rows, 3, sharex=True))
    n = mc.runs
    # titles at a fixed place (y=1): matplotlib's automatic title placement measured ~1/4 of the cost
    for r, name in enumerate(names):
        i = mc.state_names.index(name)
        u = units.get(name, "")
        ulab = f" [{u}]" if u else ""
        is_pos = name in pos_names
        # --- mean (and for positions the band the scan tests)
        ax = axs[r, 0]
        if is_pos:
            col = pos_names.index(name)
            S = mc.samples_position[: max(show_samples, 0)]
            for s in range(S.shape[0]):
                ax.plot(t, S[s, :, col], color=SAMPLE_COLOR, lw=0.5, alpha=0.6,
                        label=f"MC sample runs ({S.shape[0]})" if s == 0 else None, zorder=1)
            sd = np.sqrt(np.maximum(lc.P[:, i, i], 0.0))
            centre = _mean_of(lc, nominal)[:, i]
            where = "propagated mean" if _is_sp(lc) else "nominal"
            ax.fill_between(lc.t, centre - c * sd, centre + c * sd, color=METHOD_COLORS[curves[0][0]], alpha=0.15,
                            lw=0, label=f"scanned tube extent, {where} $\\pm c\\sigma$ ($\\beta$ = {beta:g}, "
                                        f"c = {c:.2f})", zorder=2)
        for j, (m, res, _) in enumerate(curves):
            mean = _mean_of(res, nominal)[:, i]
            ax.plot(res.t, mean, color=METHOD_COLORS[m], lw=1.8 if j == 0 else 1.4, ls="-" if j == 0 else "-.",
                    label=f"{METHOD_LABELS[m]} ({'propagated mean' if _is_sp(res) else 'nominal'})",
                    zorder=3)
        ax.plot(t, mc.mean[:, i], color=MC_COLOR, lw=1.4, ls="--", label=f"MC mean (N = {n:,})", zorder=4)
        ax.set_ylabel(f"{name}{ulab}")
        ax.set_title(f"{name}: mean" + (" and scanned tube extent" if is_pos else ""), fontsize=10, y=1.0, pad=4)
        # --- variance
        ax = axs[r, 1]
        mc_var = mc.cov[:, i, i]
        half = WILSON_Z * mc.var_se[:, i]
        ax.fill_between(t, np.maximum(mc_var - half, 0.0), mc_var + half, color=MC_COLOR, alpha=0.22, lw=0,
                        label="MC 95 % band")
        for j, (m, res, _) in enumerate(curves):
            ax.plot(res.t, res.P[:, i, i], color=METHOD_COLORS[m], lw=1.8 if j == 0 else 1.4,
                    ls="-" if j == 0 else "-.", label=METHOD_LABELS[m])
        ax.plot(t, mc_var, color=MC_COLOR, lw=1.2, ls="--", label="MC")
        ax.set_ylabel(f"$\\sigma^2$ {_sq(u)}".rstrip() if u else "$\\sigma^2$")
        ax.set_title(f"{name}: variance", fontsize=10, y=1.0, pad=4)
        ax.set_ylim(bottom=0.0)
        # --- relative deviation
        ax = axs[r, 2]
        k = comparison.channels.index(name)
        rel = 100.0 * comparison.rel_dev[:, k]
        ci = 100.0 * comparison.ci_half[:, k]
        ax.fill_between(t, -ci, ci, color=MC_COLOR, alpha=0.18, lw=0, label="MC 95 % band around 0")
        lab = METHOD_LABELS[curves[0][0]]
        ax.plot(t, rel, color="k", lw=1.1, label=f"(MC - {lab}) / {lab}")
        for m, _, cmp in curves[1:]:
            ax.plot(t, 100.0 * cmp.rel_dev[:, cmp.channels.index(name)], color=METHOD_COLORS[m], lw=1.3, ls="-.",
                    label=f"(MC - {METHOD_LABELS[m]}) / {METHOD_LABELS[m]}")
        ax.axhline(0.0, color=LC_COLOR, lw=0.8)
        if comparison.settle_time > t[0]:
            ax.axvspan(t[0], comparison.settle_time, color="0.85", alpha=0.6, lw=0, label="excluded (settling)")
        m, tm = comparison.max_abs_dev[k], comparison.t_max[k]
        if np.isfinite(m):
            j = int(np.argmin(np.abs(t - tm)))
            ax.plot([tm], [rel[j]], "o", ms=5, mfc="none", mec="k", label="max |dev|")
            inside = "inside" if comparison.inside_ci_at_max[k] else "outside"
            if len(curves) > 1:  # both methods: their maxima side by side (times in the legend's marker)
                other = "".join(f", {METHOD_LABELS[mm]} {_pct(cc.max_abs_dev[cc.channels.index(name)])}"
                                for mm, _, cc in curves[1:])
                ax.set_title(f"{name}: max |dev| {lab} {100 * m:.1f} % ({tm:.1f} s){other}", fontsize=10,
                             y=1.0, pad=4)
            else:
                ax.set_title(f"{name}: max |dev| {100 * m:.1f} % at {tm:.1f} s ({inside} band)", fontsize=10,
                             y=1.0, pad=4)
        else:
            ax.set_title(f"{name}: variance deviation", fontsize=10, y=1.0, pad=4)
        use = np.isfinite(rel) & (t >= comparison.settle_time)
        if np.any(use):
            lo = min(float(np.min(rel[use])), float(np.min(-ci[use])), -1.0)
            hi = max(float(np.max(rel[use])), float(np.max(ci[use])), 1.0)
            for _, _, cmp in curves[1:]:  # the other method's curve on the same scale
                o = 100.0 * cmp.rel_dev[:, cmp.channels.index(name)]
                ok = np.isfinite(o) & (t >= comparison.settle_time)
                if np.any(ok):
                    lo, hi = min(lo, float(np.min(o[ok]))), max(hi, float(np.max(o[ok])))
            pad = 0.08 * (hi - lo)
            ax.set_ylim(lo - pad, hi + pad)
        ax.set_ylabel("dev. [%]")
    for ax in axs.ravel():
        ax.grid(True, lw=0.4, alpha=0.5)
        ax.set_xlim(t[0], t[-1])
    for col in range(3):
        axs[-1, col].set_xlabel("time [s]")
        # one legend per column, below the bottom row: the first row carries every entry
        h, lab = axs[0, col].get_legend_handles_labels()
        fig.legend(h, lab, loc="upper center", fontsize=8, framealpha=0.9, ncol=1 if col == 0 else 2,
                   bbox_to_anchor=(_column_centre(axs[-1, col]), legend_top))
    fig.suptitle(title, fontsize=13, y=1 - 0.25 / height)
    return fig


def _is_sp(res) -> bool:
    return getattr(res, "x", None) is not None


def _mean_of(res, nominal: NominalResult) -> np.ndarray:
    """The mean a propagation's tube is centred on: a sigma-point result's propagated mean `x`,
    else the nominal."""
    return res.x if _is_sp(res) else nominal.x


def _pct(v) -> str:
    return f"{100 * float(v):.1f} %" if np.isfinite(v) else "n/a"


def _column_centre(ax) -> float:
    box = ax.get_position()
    return 0.5 * (box.x0 + box.x1)


def final_plan_triple(out) -> tuple[NominalResult, LCResult, MCResult] | None:
    """(nominal, LC, MC) of the final replanned plan, when the run has all three: the repaired
    plan's check (`out.replan.final`) and a Monte Carlo of it (`out.verification_mc`, on its grid)."""
    mc = getattr(out, "verification_mc", None)
    rp = getattr(out, "replan", None)
    final = getattr(rp, "final", None)
    if not isinstance(mc, MCResult) or final is None:
        return None
    if mc.t.shape != final.lc.t.shape or not np.allclose(mc.t, final.lc.t):
        return None  # a Monte Carlo of some other plan or grid: no figure rather than a wrong one
    return final.nominal, final.lc, mc


def write_figures(outset, name: str, model, out, beta: float) -> dict[str, str]:
    """Draw the run's figures into the output set (see the module docstring); return the summary
    keys of what was written: `mc_figure` (declared plan) and `mc_figure_replanned`."""
    from sutm.stages.mc import compare_with_lc

    units = dict(zip(model.state_names, model.state_units))
    keys = {}
    if out.mc is not None:
        png = f"{name}_mc_vs_lc.png"
        methods = getattr(out, "methods", None)
        what = "LC and sigma point" if methods is not None else "LC"
        plot_mc_vs_lc(outset.staged(png), out.nominal, out.lc, out.mc, out.mc_comparison,
                      f"{name}, declared plan: {what} vs Monte Carlo ({out.mc.runs:,} runs)", beta=beta, units=units,
                      methods=methods)
        keys["mc_figure"] = str(outset.final(png))
    triple = final_plan_triple(out)
    if triple is not None:
        nominal, lc, mc = triple
        png = f"{name}_replanned_mc_vs_lc.png"
        methods = getattr(out, "verification_methods", None)
        what = "LC and sigma point" if methods is not None else "LC"
        plot_mc_vs_lc(outset.staged(png), nominal, lc, mc, compare_with_lc(mc, lc, nominal_mean=nominal.x),
                      f"{name}, replanned plan: {what} vs Monte Carlo ({mc.runs:,} runs)", beta=beta, units=units,
                      methods=methods)
        keys["mc_figure_replanned"] = str(outset.final(png))
    return keys
