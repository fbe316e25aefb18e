"""Every user-named input is read bounded and without blocking (pipeline/files.py).

A FIFO named as a scenario, a GeoJSON building file or an intent must be refused with a one-line
error at once, never hang the process (opening a FIFO blocks until a writer appears); the FIFO
cases run the CLI in a child process with a timeout, so a regression fails instead of hanging.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from sutm.pipeline.files import InputFileError, read_regular
from sutm.pipeline.utm.deconflict import IntentFileError, load_intent
from sutm.pipeline.utm.geojson import GeoJSONError, read_geojson

ROOT = Path(__file__).resolve().parents[1]
fifo_only = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs mkfifo")


def _sutm(*args, cwd):
    return subprocess.run([sys.executable, "-m", "sutm.pipeline.entry", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120)


def test_read_regular_bounds_and_kinds(tmp_path):
    f = tmp_path / "a.txt"
    f.write_bytes(b"x" * 100)
    assert read_regular(f, 100) == b"x" * 100
    with pytest.raises(InputFileError, match="at most 99 bytes"):
        read_regular(f, 99)
    with pytest.raises(InputFileError, match="got a directory"):
        read_regular(tmp_path, 100)
    with pytest.raises(InputFileError, match="file not found"):
        read_regular(tmp_path / "missing", 100)


@fifo_only
def test_fifo_is_refused_without_opening(tmp_path):
    fifo = tmp_path / "p"
    os.mkfifo(fifo)
    with pytest.raises(InputFileError, match="got a FIFO"):  # os.stat only: no open, no block
        read_regular(fifo, 100)
    with pytest.raises(GeoJSONError, match="got a FIFO"):
        read_geojson(fifo)
    with pytest.raises(IntentFileError, match=r"\(file\): expected a regular file \(got a FIFO\)"):
        load_intent(fifo)


@fifo_only
def test_scenario_naming_a_fifo_geojson_fails_fast(tmp_path):
    shutil.copy(ROOT / "scenarios" / "geodetic_city.yaml", tmp_path / "s.yaml")
    (tmp_path / "data").mkdir()
    os.mkfifo(tmp_path / "data" / "downtown.geojson")
    res = _sutm("validate", "s.yaml", cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "buildings.geojson" in lines[0] and "got a FIFO" in lines[0], res.stderr


@fifo_only
def test_batch_plan_list_fifo_fails_fast(tmp_path):
    os.mkfifo(tmp_path / "plans.jsonl")
    res = _sutm("batch", "plans.jsonl", "--base", str(ROOT / "scenarios" / "city.yaml"), "--out", "out",
                cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert "plans.jsonl" in res.stderr and "got a FIFO" in res.stderr, res.stderr
    assert not (tmp_path / "out" / "results.jsonl").exists()
