"""Helpers shared by the benchmark modules."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def median_seconds(fn, repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def prepared(name: str):
    from sutm.pipeline.run import prepare
    from sutm.pipeline.scenario import load_scenario

    path = ROOT / "scenarios" / name
    s, text = load_scenario(path)
    return prepare(s, text, str(path))


def row(name, value, unit, target="", ok=None, **extra) -> dict:
    d = {"name": name, "value": float(value), "unit": unit, "target": target, "pass": ok}
    d.update(extra)
    return d
