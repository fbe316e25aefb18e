"""Regenerate (or check) the stored reference runs in tests/reference/ -- deliberately.

    python scripts/regenerate_references.py            # rewrite tests/reference/<name>.mcap for every scenario
    python scripts/regenerate_references.py city       # only some (names or scenarios/*.yaml paths)
    python scripts/regenerate_references.py --check    # compare fresh runs with the stored ones, write nothing

tests/test_regression.py re-runs every bundled scenario (scenarios/*.yaml) at the CI settings below
and compares the run with its reference by `sutm.pipeline.diff` (decoded values, per-topic
tolerances), so a change of any number the pipeline writes fails CI with a report naming the topic
and JSON path. When such a change is intended (a model fix, a new field, a changed scenario),
regenerate, look at `git diff --stat tests/reference` and say why in the commit message. Run it
with the project's venv on the CI kind of machine (2 cores, Debian 12, Python 3.11).

CI settings: the bundled scenario with `monte_carlo.runs = 200` and `monte_carlo.keep_samples = 5`
(everything else, the seed included, as in the file), written back as YAML so the run records
exactly the scenario that ran; source path "scenarios/<name>.yaml". The MC then takes ~0.2-1 s per
scenario and the references stay around 0.7-2.6 MB each (the replanning scenarios carry the RRT*
trees of every outer iteration).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import secrets
import sys
import tempfile
from pathlib import Path
from typing import Callable

import yaml

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
REFERENCE_DIR = ROOT / "tests" / "reference"
CI_MC_RUNS = 200
CI_KEEP_SAMPLES = 5


def scenario_names() -> list[str]:
    """Every bundled scenario, by file stem (scenarios/*.yaml)."""
    return sorted(p.stem for p in SCENARIOS.glob("*.yaml"))


def reference_path(name: str) -> Path:
    return REFERENCE_DIR / f"{name}.mcap"


def ci_yaml_text(name: str) -> str:
    """The bundled scenario's YAML at the CI settings (comments are not kept)."""
    data = yaml.safe_load((SCENARIOS / f"{name}.yaml").read_text(encoding="utf-8"))
    mc = dict(data.get("monte_carlo") or {})
    mc["runs"] = CI_MC_RUNS
    mc["keep_samples"] = CI_KEEP_SAMPLES
    data["monte_carlo"] = mc
    header = (f"# CI-sized copy of scenarios/{name}.yaml (monte_carlo.runs {CI_MC_RUNS}, keep_samples "
              f"{CI_KEEP_SAMPLES}), made by scripts/regenerate_references.py\n")
    return header + yaml.safe_dump(data, sort_keys=False)


def ci_prepare(name: str, seed: int | None = None,
               mutate: Callable | None = None):
    """PreparedRun of a scenario at the CI settings. `mutate(ScenarioFile) -> ScenarioFile` changes the
    validated scenario without changing the recorded YAML text (for tests that perturb a model)."""
    from sutm.pipeline.run import prepare
    from sutm.pipeline.scenario import parse_scenario

    source = f"scenarios/{name}.yaml"
    text = ci_yaml_text(name)
    s = parse_scenario(yaml.safe_load(text), source)
    if mutate is not None:
        s = mutate(s)
    return prepare(s, text, source, seed)


def ci_run(name: str, out_dir: Path, seed: int | None = None, mutate: Callable | None = None,
           figures: bool = True) -> Path:
    """Run a scenario at the CI settings into out_dir; return the MCAP path.

    figures=False skips drawing the PNG figures written beside the MCAP (matplotlib, ~3-4 s a run on
    this machine; they are not part of the MCAP, whose summary still names them): for tests."""
    from sutm.pipeline.run import RunOptions, run

    with contextlib.ExitStack() as stack:
        if not figures:
            stack.enter_context(_figures_skipped())
        summary = run(ci_prepare(name, seed, mutate), RunOptions(out_dir=Path(out_dir), seed=seed))
    return Path(summary["mcap"])


@contextlib.contextmanager
def _figures_skipped():
    """Replace sutm.pipeline.figures' plot functions by ones that only return the path they were given."""
    try:
        from sutm.pipeline import figures as fig_module
    except ImportError:
        yield
        return
    saved = {k: v for k, v in vars(fig_module).items() if k.startswith("plot_") and callable(v)}

    def skip(path, *args, **kwargs):
        return Path(path)

    try:
        for k in saved:
            setattr(fig_module, k, skip)
        yield
    finally:
        for k, v in saved.items():
            setattr(fig_module, k, v)


def _resolve(arg: str) -> str:
    p = Path(arg)
    name = p.stem if p.suffix in (".yaml", ".yml") else arg
    if not (SCENARIOS / f"{name}.yaml").is_file():
        raise SystemExit(f"regenerate_references: no scenario {name!r} in {SCENARIOS} "
                         f"(have: {', '.join(scenario_names())})")
    return name


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="scenario names or paths (default: all of scenarios/*.yaml)")
    ap.add_argument("--check", action="store_true", help="only compare fresh runs with the stored references")
    args = ap.parse_args(argv)
    from sutm.pipeline.diff import diff_runs
    from sutm.pipeline.mcap_io import write_bytes_new

    names = [_resolve(n) for n in args.names] or scenario_names()
    REFERENCE_DIR.mkdir(parents=True, exist_ok=True)
    status = 0
    with tempfile.TemporaryDirectory(prefix="sutm-ref-") as tmp:
        for name in names:
            fresh = ci_run(name, Path(tmp) / name)
            ref = reference_path(name)
            if args.check:
                if not ref.is_file():
                    print(f"{name}: no stored reference {ref.relative_to(ROOT)}")
                    status = 1
                    continue
                result = diff_runs(fresh, ref)
                print(f"{name}: {'equal' if result.equal else 'DIFFERENT'}")
                if not result.equal:
                    print(result.report())
                    status = 1
                continue
            verdict = "new" if not ref.is_file() else ("unchanged" if diff_runs(fresh, ref).equal else "changed")
            # a unique name created exclusively (no symlink following), then one rename
            part = ref.with_name(f".{ref.name}.{secrets.token_hex(6)}.partial")
            write_bytes_new(part, fresh.read_bytes())
            try:
                os.replace(part, ref)
            except BaseException:
                part.unlink(missing_ok=True)
                raise
            print(f"{name}: {ref.relative_to(ROOT)} ({ref.stat().st_size / 1e6:.2f} MB, {verdict})")
    stale = sorted(p.name for p in REFERENCE_DIR.glob("*.mcap") if p.stem not in scenario_names())
    if stale:
        print(f"note: references without a scenario (delete them by hand): {', '.join(stale)}")
    return status


if __name__ == "__main__":
    sys.exit(main())
