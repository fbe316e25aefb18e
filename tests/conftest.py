"""Shared fixtures: bundled scenarios prepared once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


def prepared(name: str):
    from sutm.pipeline.run import prepare
    from sutm.pipeline.scenario import load_scenario

    path = SCENARIOS / name
    s, text = load_scenario(path)
    return prepare(s, text, str(path))


@pytest.fixture(scope="session")
def quad_prep():
    return prepared("paper_quadrotor.yaml")


@pytest.fixture(scope="session")
def fw_prep():
    return prepared("paper_fixedwing.yaml")
