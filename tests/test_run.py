"""End-to-end runs: MCAP content, summary.json, atomic output."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from sutm.pipeline import record
from sutm.pipeline.run import RunOptions, run
from sutm.stages.lc import propagate_covariance
from sutm.stages.nominal import simulate_nominal


def read_topics(path):
    out = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            out.setdefault(channel.topic, []).append((schema.name, message.log_time, json.loads(message.data)))
    return out


def test_run_writes_every_stage_output(quad_prep, tmp_path):
    summary = run(quad_prep, RunOptions(out_dir=tmp_path, no_mc=True, no_replan=True))
    mcap_path = tmp_path / "paper_quadrotor.mcap"
    assert mcap_path.exists() and (tmp_path / "summary.json").exists()
    assert json.loads((tmp_path / "summary.json").read_text()) == json.loads(json.dumps(summary))
    topics = read_topics(mcap_path)
    K = quad_prep.grid.n_out
    for topic in ("/tf", "/vehicle/pose"):  # one message per output time (format 3: <= 3,000 of them)
        assert len(topics[topic]) == K + 1, topic
    for topic in ("/sutm/nominal", "/sutm/lc"):  # time series: arrays in blocks, every output time once
        t = np.concatenate([m[2]["t"] for m in topics[topic]])
        assert len(t) == K + 1 and np.allclose(t, quad_prep.grid.t_out, rtol=0, atol=1e-9), topic
    assert topics["/tf"][0][0] == "foxglove.FrameTransform"
    assert topics["/scene/obstacles"][0][0] == "foxglove.SceneUpdate"
    scn = topics["/sutm/scenario"][0][2]
    assert scn["yaml"] == quad_prep.yaml_text and scn["seed"] == quad_prep.seed
    # full numeric data round-trips exactly
    nominal = simulate_nominal(quad_prep.model, quad_prep.params, quad_prep.desired, quad_prep.grid)
    lc = propagate_covariance(quad_prep.model, quad_prep.params, nominal, quad_prep.P0)
    n = quad_prep.model.n_state
    iu = np.triu_indices(n)
    P_upper = np.concatenate([np.asarray(m[2]["P_upper"], float) for m in topics["/sutm/lc"]])
    P = np.zeros((len(P_upper), n, n))
    P[:, iu[0], iu[1]] = P_upper
    P[:, iu[1], iu[0]] = P_upper  # the upper triangle, row by row, of a symmetric P
    assert np.array_equal(P, lc.P)
    x = np.concatenate([np.asarray(m[2]["state"], float) for m in topics["/sutm/nominal"]])
    assert np.array_equal(x, nominal.x)
    times = [m[1] for m in topics["/sutm/lc"]]  # a block's log time is its first sample's
    assert times == sorted(times) and times[0] == 0
    assert summary["figures"]["final_position_sigma_m"]["x"] > 0


def test_failed_run_leaves_no_partial_file_and_keeps_earlier_output(quad_prep, tmp_path, monkeypatch):
    run(quad_prep, RunOptions(out_dir=tmp_path, no_mc=True, no_replan=True))
    before = (tmp_path / "paper_quadrotor.mcap").read_bytes()

    def boom(*a, **k):
        raise RuntimeError("simulated failure in the middle of writing")

    monkeypatch.setattr(record, "lc", boom)
    with pytest.raises(RuntimeError):
        run(quad_prep, RunOptions(out_dir=tmp_path, no_mc=True, no_replan=True))
    assert (tmp_path / "paper_quadrotor.mcap").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["paper_quadrotor.mcap", "summary.json"]


def test_monte_carlo_run_writes_figure_and_statistics(fw_prep, tmp_path):
    summary = run(fw_prep, RunOptions(out_dir=tmp_path, mc_runs=300))
    png = tmp_path / "paper_fixedwing_mc_vs_lc.png"
    assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    topics = read_topics(tmp_path / "paper_fixedwing.mcap")
    t = np.concatenate([m[2]["t"] for m in topics["/sutm/mc/stats"]])
    assert len(t) == fw_prep.grid.n_out + 1 and np.allclose(t, fw_prep.grid.t_out, rtol=0, atol=1e-9)
    mc = summary["monte_carlo"]
    assert mc["runs"] == 300 and {c["channel"] for c in mc["channels"]} >= {"x", "y", "z"}
