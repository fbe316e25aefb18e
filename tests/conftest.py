"""Shared fixtures: bundled scenarios prepared once per session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings as _hypothesis_settings

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"

# Property tests draw the same examples on every run (derandomize: a CI run must not go red on an
# input no earlier run tried); SUTM_FUZZ_RANDOM=1 draws fresh ones, to hunt for new failures.
_hypothesis_settings.register_profile("sutm", derandomize=True)
_hypothesis_settings.register_profile("sutm-random", derandomize=False)
_hypothesis_settings.load_profile("sutm-random" if os.environ.get("SUTM_FUZZ_RANDOM") == "1" else "sutm")


def load_refgen():
    """The reference-regeneration script as a module (its settings define the CI-sized runs)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("regenerate_references", ROOT / "scripts" / "regenerate_references.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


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
