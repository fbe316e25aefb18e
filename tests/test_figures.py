"""The MC-vs-LC figures (issue 15): positions and velocities, the band the scan tests, legends
outside the panels, and the replanned plan's figure when its Monte Carlo exists."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from sutm.pipeline import figures
from sutm.stages import mc
from sutm.stages.lc import propagate_covariance
from sutm.stages.nominal import TimeGrid, simulate_nominal
from sutm.stages.tube import beta_c2

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def triple(quad_prep):
    """(prep, nominal, LC, MC, comparison) of the paper quadrotor's first 8 s, 300 runs."""
    prep = quad_prep
    g = prep.grid
    nominal = simulate_nominal(prep.model, prep.params, prep.desired,
                               TimeGrid(dt=g.dt, lc_substeps=g.lc_substeps, n_out=80))
    lc = propagate_covariance(prep.model, prep.params, nominal, prep.P0)
    res = mc.run_monte_carlo(prep.model, prep.params, nominal, prep.P0, prep.obstacles, 300, seed=2, keep_samples=5)
    return prep, nominal, lc, res, mc.compare_with_lc(res, lc, nominal_mean=nominal.x)


def _overlap(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def test_rows_are_positions_and_velocities_with_legends_outside_every_panel(triple):
    prep, nominal, lc, res, cmp = triple
    units = dict(zip(prep.model.state_names, prep.model.state_units))
    fig = figures.mc_vs_lc_figure(nominal, lc, res, cmp, "test", units=units)
    axes = fig.get_axes()
    assert len(axes) == 6 * 3  # x, y, z, vx, vy, vz x (mean, variance, deviation)
    rows = [ax.get_ylabel() for ax in axes[::3]]
    assert rows == ["x [m]", "y [m]", "z [m]", "vx [m/s]", "vy [m/s]", "vz [m/s]"], rows
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    legends = fig.legends
    assert len(legends) == 3 and not any(ax.get_legend() for ax in axes)
    for leg in legends:
        box = leg.get_window_extent(r)
        assert box.y0 >= 0 and box.x0 >= 0 and box.x1 <= fig.bbox.width  # inside the canvas
        for ax in axes:
            assert not _overlap(box, ax.get_window_extent(r)), (leg.get_texts()[0].get_text(), ax.get_title())


def test_the_position_band_is_the_scanned_tube_extent_c_sigma(triple):
    prep, nominal, lc, res, cmp = triple
    beta = 0.99
    fig = figures.mc_vs_lc_figure(nominal, lc, res, cmp, "test", beta=beta)
    c = np.sqrt(beta_c2(beta, 3))
    for row, i in enumerate(res.position_index):
        ax = fig.get_axes()[3 * row]
        bands = [coll for coll in ax.collections if "scanned tube extent" in str(coll.get_label())]
        assert len(bands) == 1 and f"c = {c:.2f}" in bands[0].get_label()
        y = bands[0].get_paths()[0].vertices[:, 1]
        sd = np.sqrt(np.maximum(lc.P[:, i, i], 0.0))
        assert y.max() == pytest.approx(np.max(nominal.x[:, i] + c * sd), rel=1e-9)
        assert y.min() == pytest.approx(np.min(nominal.x[:, i] - c * sd), rel=1e-9)
    assert not any("2\\sigma" in str(coll.get_label()) for ax in fig.get_axes() for coll in ax.collections)


class _Outset:
    def __init__(self, d: Path):
        self.d = d

    def staged(self, name):
        return self.d / "stage" / name

    def final(self, name):
        return self.d / "final" / name


def test_the_replanned_plan_gets_its_figure_when_its_monte_carlo_exists(triple, tmp_path):
    prep, nominal, lc, res, cmp = triple
    final = SimpleNamespace(nominal=nominal, lc=lc)
    out = SimpleNamespace(mc=res, mc_comparison=cmp, nominal=nominal, lc=lc, replan=SimpleNamespace(final=final),
                          verification_mc=res)
    keys = figures.write_figures(_Outset(tmp_path / "a"), "run", prep.model, out, 0.999)
    assert keys == {"mc_figure": str(tmp_path / "a" / "final" / "run_mc_vs_lc.png"),
                    "mc_figure_replanned": str(tmp_path / "a" / "final" / "run_replanned_mc_vs_lc.png")}
    for name in ("run_mc_vs_lc.png", "run_replanned_mc_vs_lc.png"):
        assert (tmp_path / "a" / "stage" / name).read_bytes()[:8] == PNG
    # without the final plan's Monte Carlo (or with one on another grid) only the declared figure
    for vmc in (None, mc.run_monte_carlo(prep.model, prep.params, simulate_nominal(
            prep.model, prep.params, prep.desired, TimeGrid(dt=prep.grid.dt, lc_substeps=prep.grid.lc_substeps,
                                                            n_out=40)), prep.P0, prep.obstacles, 20, seed=1,
            keep_samples=0)):
        out.verification_mc = vmc
        d = tmp_path / ("none" if vmc is None else "grid")
        assert set(figures.write_figures(_Outset(d), "run", prep.model, out, 0.999)) == {"mc_figure"}
        assert sorted(p.name for p in (d / "stage").iterdir()) == ["run_mc_vs_lc.png"]


@pytest.mark.slow
def test_a_run_carrying_the_replanned_plans_monte_carlo_writes_and_lists_its_figure(tmp_path, monkeypatch):
    """The wiring in pipeline/run.py: `RunOutputs.verification_mc` (set here after the stages, as
    the verification stage does) becomes `<name>_replanned_mc_vs_lc.png`, in the summary and the table."""
    from sutm.pipeline import report
    from sutm.pipeline import run as run_module
    from sutm.pipeline.scenario import load_scenario
    from tests.conftest import SCENARIOS

    stages = run_module.run_stages

    def with_final_mc(prep, writer, options, out):
        stages(prep, writer, options, out)
        if getattr(out, "verification_mc", None) is None:
            f = out.replan.final
            out.verification_mc = mc.run_monte_carlo(prep.model, prep.params, f.nominal, prep.P0, prep.obstacles,
                                                     40, prep.seed + 1, 5)
        return out

    monkeypatch.setattr(run_module, "run_stages", with_final_mc)
    s, text = load_scenario(SCENARIOS / "city.yaml", {"monte_carlo.runs": 40})
    summary = run_module.run(run_module.prepare(s, text, "city.yaml"), run_module.RunOptions(out_dir=tmp_path / "o"))
    png = tmp_path / "o" / "city_replanned_mc_vs_lc.png"
    assert summary["mc_figure_replanned"] == str(png) and png.read_bytes()[:8] == PNG
    assert (tmp_path / "o" / "city_mc_vs_lc.png").read_bytes()[:8] == PNG
    assert any(ln.endswith(str(png)) for ln in report.table(summary).splitlines())


@pytest.mark.parametrize("selected", ["linear", "sigma_point"])
def test_both_propagations_are_drawn_beside_the_monte_carlo(triple, selected):
    """With the run's two-method comparison (`run.propagation_comparison`) every row shows LC and the
    sigma point in the mean, variance and deviation columns; the band is the selected method's
    tube (centred on the sigma point's propagated mean when that is selected)."""
    from dataclasses import replace

    from sutm.pipeline.run import plan_evaluator, propagation_comparison
    from sutm.stages.sigma_point import SigmaPointResult

    prep, nominal, lc, res, cmp = triple
    ev = replace(plan_evaluator(prep), propagation=selected)
    methods = propagation_comparison(ev, nominal, ev.propagate(nominal), res)
    assert methods["selected"] == selected and isinstance(methods["results"]["sigma_point"], SigmaPointResult)
    sel = methods["results"][selected]
    fig = figures.mc_vs_lc_figure(nominal, sel, res, methods[selected], "test", methods=methods)
    axes = fig.get_axes()
    labels = {"linear": "LC", "sigma_point": "sigma point"}
    for row, i in enumerate(res.position_index):
        var_ax, dev_ax = axes[3 * row + 1], axes[3 * row + 2]
        for m, lab in labels.items():
            line = [ln for ln in var_ax.get_lines() if ln.get_label() == lab]
            assert len(line) == 1
            assert np.array_equal(line[0].get_ydata(), methods["results"][m].P[:, i, i])
            dev = [ln for ln in dev_ax.get_lines() if ln.get_label() == f"(MC - {lab}) / {lab}"]
            assert len(dev) == 1
            k = methods[m].channels.index(res.state_names[i])
            np.testing.assert_array_equal(dev[0].get_ydata(), 100.0 * methods[m].rel_dev[:, k])
        assert "LC" in dev_ax.get_title() and "sigma point" in dev_ax.get_title()
        band = [c for c in axes[3 * row].collections if "scanned tube extent" in str(c.get_label())][0]
        y = band.get_paths()[0].vertices[:, 1]
        centre = sel.x[:, i] if selected == "sigma_point" else nominal.x[:, i]
        sd = np.sqrt(np.maximum(sel.P[:, i, i], 0.0))
        c = np.sqrt(beta_c2(0.999, 3))
        assert y.max() == pytest.approx(np.max(centre + c * sd), rel=1e-9)
        assert ("propagated mean" in band.get_label()) == (selected == "sigma_point")
        # the other method's deviation is on the panel's scale too
        lo, hi = dev_ax.get_ylim()
        for m in labels:
            k = methods[m].channels.index(res.state_names[i])
            d = 100.0 * methods[m].rel_dev[:, k]
            d = d[np.isfinite(d) & (res.t >= methods[m].settle_time)]
            assert lo <= d.min() and d.max() <= hi
