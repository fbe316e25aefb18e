"""Static figures of a run (PNG, matplotlib's Agg canvas; no global backend switch).

`plot_mc_vs_lc`: the paper's Figs. 5 and 7 -- for x, y, z the mean position over time (LC's
nominal trajectory vs the Monte Carlo mean), the variance over time (LC vs MC with the MC's 95 %
sampling band) and the relative variance deviation (MC - LC) / LC with its 95 % band.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from sutm.stages.lc import LCResult
from sutm.stages.mc import WILSON_Z, MCResult, MCvsLC
from sutm.stages.nominal import NominalResult

from .mcap_io import create_exclusive

LC_COLOR = "#1f4e9c"
MC_COLOR = "#d0481b"
SAMPLE_COLOR = "#9a9a9a"


def plot_mc_vs_lc(path_png, nominal: NominalResult, lc: LCResult, mc: MCResult, comparison: MCvsLC,
                  title: str, dpi: int = 110, show_samples: int = 10) -> Path:
    """Write the MC-vs-LC figure to the new file `path_png` (O_EXCL, no symlinks) and return its path.

    Rows: mean position [m] (with up to `show_samples` MC sample runs in grey), variance [m^2],
    relative variance deviation [%]. Columns: x, y, z. Times before comparison.settle_time are
    shaded in the deviation row (excluded from the maxima).
    """
    path = Path(path_png)
    t = mc.t
    pos = list(mc.position_index)
    axes_names = [mc.state_names[i] for i in pos]
    # fixed margins: constrained layout measured ~45 % of the figure's cost (1.5 s of ~3 s)
    fig = Figure(figsize=(14.0, 9.6), dpi=dpi)
    fig.subplots_adjust(left=0.06, right=0.985, bottom=0.06, top=0.93, wspace=0.25, hspace=0.28)
    FigureCanvasAgg(fig)
    axs = fig.subplots(3, 3, sharex=True)
    n = mc.runs
    for col, (i, name) in enumerate(zip(pos, axes_names)):
        # --- mean position
        ax = axs[0, col]
        S = mc.samples_position[: max(show_samples, 0)]
        for s in range(S.shape[0]):
            ax.plot(t, S[s, :, col], color=SAMPLE_COLOR, lw=0.5, alpha=0.6,
                    label=f"MC sample runs ({S.shape[0]})" if s == 0 else None, zorder=1)
        sd = np.sqrt(np.maximum(lc.P[:, i, i], 0.0))
        ax.fill_between(lc.t, nominal.x[:, i] - 2 * sd, nominal.x[:, i] + 2 * sd, color=LC_COLOR, alpha=0.15,
                        lw=0, label="LC nominal $\\pm 2\\sigma$", zorder=2)
        ax.plot(nominal.t, nominal.x[:, i], color=LC_COLOR, lw=1.8, label="LC (nominal)", zorder=3)
        ax.plot(t, mc.mean[:, i], color=MC_COLOR, lw=1.4, ls="--", label=f"MC mean (N = {n})", zorder=4)
        ax.set_ylabel(f"mean {name} [m]")
        ax.set_title(f"{name}: mean position", fontsize=10)
        # --- variance
        ax = axs[1, col]
        c = comparison.channels.index(name) if name in comparison.channels else None
        lc_var = lc.P[:, i, i]
        mc_var = mc.cov[:, i, i]
        half = WILSON_Z * mc.var_se[:, i]
        ax.fill_between(t, np.maximum(mc_var - half, 0.0), mc_var + half, color=MC_COLOR, alpha=0.22, lw=0,
                        label="MC 95 % band")
        ax.plot(lc.t, lc_var, color=LC_COLOR, lw=1.8, label="LC")
        ax.plot(t, mc_var, color=MC_COLOR, lw=1.2, ls="--", label="MC")
        ax.set_ylabel(f"$\\sigma_{{{name}}}^2$ [m$^2$]")
        ax.set_title(f"{name}: variance", fontsize=10)
        ax.set_ylim(bottom=0.0)
        # --- relative deviation
        ax = axs[2, col]
        if c is not None:
            rel = 100.0 * comparison.rel_dev[:, c]
            ci = 100.0 * comparison.ci_half[:, c]
            ax.fill_between(t, -ci, ci, color=MC_COLOR, alpha=0.18, lw=0, label="MC 95 % band around 0")
            ax.plot(t, rel, color="k", lw=1.1, label="(MC - LC) / LC")
            ax.axhline(0.0, color=LC_COLOR, lw=0.8)
            if comparison.settle_time > t[0]:
                ax.axvspan(t[0], comparison.settle_time, color="0.85", alpha=0.6, lw=0, label="excluded (settling)")
            m, tm = comparison.max_abs_dev[c], comparison.t_max[c]
            if np.isfinite(m):
                k = int(np.argmin(np.abs(t - tm)))
                ax.plot([tm], [rel[k]], "o", ms=5, mfc="none", mec="k")
                inside = "inside" if comparison.inside_ci_at_max[c] else "outside"
                ax.set_title(f"{name}: max |dev| {100 * m:.1f} % at {tm:.1f} s ({inside} band)", fontsize=10)
            use = np.isfinite(rel) & (t >= comparison.settle_time)
            if np.any(use):
                lo = min(float(np.min(rel[use])), float(np.min(-ci[use])), -1.0)
                hi = max(float(np.max(rel[use])), float(np.max(ci[use])), 1.0)
                pad = 0.08 * (hi - lo)
                ax.set_ylim(lo - pad, hi + pad)
        else:
            ax.set_title(f"{name}: (not compared)")
        ax.set_ylabel("variance deviation [%]")
        ax.set_xlabel("time [s]")
    for ax in axs.ravel():
        ax.grid(True, lw=0.4, alpha=0.5)
        ax.set_xlim(t[0], t[-1])
    for r in range(3):
        axs[r, 0].legend(fontsize=8, loc="best", framealpha=0.85)
    fig.suptitle(title, fontsize=13)
    path.parent.mkdir(parents=True, exist_ok=True)
    f = create_exclusive(path)  # a new name in the run's private staging directory
    try:
        with f:
            fig.savefig(f, format="png")
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path
