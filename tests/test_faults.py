"""Numerical faults and interrupted runs: clear messages, earlier outputs kept, no partial files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from sutm.stages import evaluate as eval_mod
from sutm.pipeline.cli import app
from sutm.pipeline.run import RunOptions, StageError, run
from sutm.stages.lc import LCResult
from tests.conftest import SCENARIOS

runner = CliRunner()


def topics_of(path):
    with open(path, "rb") as f:
        return {ch.topic for _, ch, _ in make_reader(f).iter_messages()}


def test_covariance_losing_definiteness_is_a_stage_fault_that_keeps_earlier_outputs(quad_prep, tmp_path, monkeypatch):
    real = eval_mod.propagate_covariance

    def broken(*args, **kwargs):
        lc = real(*args, **kwargs)
        P = lc.P.copy()
        P[200:, 0, 0] = -1.0  # variance of x negative from t = 20 s on
        return LCResult(t=lc.t, P=P, position_index=lc.position_index)

    run(quad_prep, RunOptions(out_dir=tmp_path, no_mc=True))  # an earlier, good run
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    monkeypatch.setattr(eval_mod, "propagate_covariance", broken)
    with pytest.raises(StageError) as exc:
        run(quad_prep, RunOptions(out_dir=tmp_path, no_mc=True))
    assert exc.value.stage == "lc" and "t = 20.000 s" in str(exc.value)
    failed = tmp_path / "paper_quadrotor.failed.mcap"
    assert exc.value.failed_mcap == failed
    topics = topics_of(failed)
    assert {"/sutm/scenario", "/sutm/nominal", "/sutm/error", "/sutm/summary"} <= topics
    assert "/sutm/lc" not in topics
    with open(failed, "rb") as f:
        summary = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages(topics=["/sutm/summary"])][0]
    assert summary["verdict"] == "ERROR" and summary["error"]["stage"] == "lc"
    # the earlier run's set is untouched: same files, same bytes, plus the failed MCAP
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert after.pop(failed.name) and after == before


def test_nan_state_names_stage_time_and_cause_on_the_command_line(tmp_path, monkeypatch):
    real = eval_mod.simulate_nominal

    def nan_after_ten_seconds(*args, **kwargs):
        nom = real(*args, **kwargs)
        nom.x_fine[1000:, 4] = np.nan
        return nom

    monkeypatch.setattr(eval_mod, "simulate_nominal", nan_after_ten_seconds)
    res = runner.invoke(app, ["run", str(SCENARIOS / "paper_quadrotor.yaml"), "--out", str(tmp_path), "--no-mc"])
    assert res.exit_code == 3
    assert "stage nominal" in res.output and "NaN/inf at t = 10.000 s" in res.output
    assert "paper_quadrotor.failed.mcap" in res.output and "earlier output is unchanged" in res.output
    assert "Traceback" not in res.output


def _partials(d):
    """What a live or dead run leaves: its private staging directory beside DIR."""
    return sorted(p.name for p in d.parent.glob(f".{d.name}.sutm-stage.*"))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupted_run_leaves_no_partial_file_and_keeps_the_earlier_run(tmp_path, sig):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sutm.pipeline.entry", "run", str(SCENARIOS / "city.yaml"), "--out", str(out), "-q"]
    subprocess.run(cmd + ["--mc-runs", "100"], check=True, capture_output=True)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    proc = subprocess.Popen(cmd + ["--mc-runs", "400000"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while time.time() < deadline and not _partials(out):
        time.sleep(0.05)
    assert _partials(out), "the run never started writing"
    time.sleep(0.5)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert b"interrupted" in err and b"Traceback" not in err
    assert _partials(out) == []
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_killed_run_never_corrupts_the_final_file_and_the_next_run_cleans_up(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sutm.pipeline.entry", "run", str(SCENARIOS / "city.yaml"), "--out", str(out), "-q"]
    subprocess.run(cmd + ["--mc-runs", "100"], check=True, capture_output=True)
    before = (out / "city.mcap").read_bytes()
    proc = subprocess.Popen(cmd + ["--mc-runs", "400000"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while time.time() < deadline and not _partials(out):
        time.sleep(0.05)
    time.sleep(0.5)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    assert (out / "city.mcap").read_bytes() == before  # untouched: the new set was staged elsewhere
    assert _partials(out)  # SIGKILL cannot be caught ...
    subprocess.run(cmd + ["--mc-runs", "100"], check=True, capture_output=True)
    assert _partials(out) == []  # ... the next run removes what the dead process left
