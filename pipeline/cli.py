"""The `sutm` command line: run, validate, view, diff.

Exit codes: 0 success; 1 internal error; 2 bad input (one line naming file and field);
3 a numerical fault in a stage; 4 the plan is UNSAFE and --fail-on-unsafe was given;
130 interrupted.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Uncertainty propagation, collision scan and chance-constrained replanning "
                       "of small-UAS flight plans.")


def _fail(code: int, message: str) -> None:
    typer.echo(f"sutm: {message}", err=True)
    raise typer.Exit(code)


class _Terminated(BaseException):
    """Raised from the SIGTERM handler so that cleanup (discarding partial files) runs."""


def _on_sigterm(signum, frame):
    raise _Terminated()


def _guard(fn):
    """Turn expected failures into one-line messages and exit codes (SUTM_DEBUG=1 shows tracebacks)."""
    import signal

    from .run import StageError
    from .scenario import ScenarioError

    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return fn()
    except typer.Exit:
        raise
    except ScenarioError as exc:
        _fail(2, f"error: {exc}")
    except StageError as exc:
        _fail(3, f"numerical fault: {exc}")
    except (KeyboardInterrupt, _Terminated):
        _fail(130, "interrupted; no output file was written or changed")
    except Exception as exc:  # noqa: BLE001 - last-resort guard for users
        if os.environ.get("SUTM_DEBUG"):
            raise
        _fail(1, f"internal error: {type(exc).__name__}: {exc} (set SUTM_DEBUG=1 for a traceback)")


@app.command()
def validate(scenario: Path = typer.Argument(..., help="scenario YAML file")) -> None:
    """Check a scenario file without running it."""
    from .scenario import load_scenario

    def go():
        s, _ = load_scenario(scenario)
        typer.echo(f"{scenario}: OK ({s.vehicle.type}, {len(s.plan.waypoints)} waypoints, "
                   f"{len(s.obstacles)} obstacles)")

    _guard(go)


@app.command()
def run(
    scenario: Path = typer.Argument(..., help="scenario YAML file"),
    out: Optional[Path] = typer.Option(None, "--out", help="output directory (default runs/<name>)"),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, help="override the scenario's random seed"),
    mc_runs: Optional[int] = typer.Option(None, "--mc-runs", min=0, help="override monte_carlo.runs"),
    no_mc: bool = typer.Option(False, "--no-mc", help="skip the Monte Carlo stage"),
    no_replan: bool = typer.Option(False, "--no-replan", help="skip replanning even if the plan is unsafe"),
    fail_on_unsafe: bool = typer.Option(False, "--fail-on-unsafe", help="exit 4 if the final plan is UNSAFE"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress or table"),
    no_figures: bool = typer.Option(False, "--no-figures", help="skip the MC-vs-LC PNG (~1-2 s)"),
    view_after: bool = typer.Option(False, "--view", help="open the web viewer on the run when it ends"),
    host: str = typer.Option("127.0.0.1", "--host", help="viewer address with --view"),
    port: int = typer.Option(8080, "--port", min=0, max=65535, help="viewer port with --view"),
) -> None:
    """Run all stages on a scenario; write DIR/<name>.mcap and DIR/summary.json."""
    from . import report
    from .run import RunOptions, prepare
    from .run import run as run_pipeline
    from .scenario import load_scenario

    def go():
        s, text = load_scenario(scenario)
        prep = prepare(s, text, str(scenario), seed)
        opts = RunOptions(out_dir=out, seed=seed, mc_runs=mc_runs, no_mc=no_mc, no_replan=no_replan,
                          progress=not quiet and sys.stderr.isatty(), figures=not no_figures)
        summary = run_pipeline(prep, opts)
        if not quiet:
            typer.echo(report.table(summary))
        return summary

    summary = _guard(go)
    if view_after:
        view(Path(summary["mcap"]), host=host, port=port)
    if fail_on_unsafe and summary.get("verdict") == "UNSAFE":
        raise typer.Exit(4)


@app.command()
def view(
    mcap: Path = typer.Argument(..., help="run file (DIR/<name>.mcap written by `sutm run`)"),
    host: str = typer.Option("127.0.0.1", "--host", help="address to listen on (default: this machine only)"),
    port: int = typer.Option(8080, "--port", min=0, max=65535, help="port (the next free one if taken)"),
) -> None:
    """Open the web viewer on a run: replays it from its MCAP file alone (Ctrl-C to stop)."""
    # Not through _guard: that imports the pipeline's stage modules, and the viewer reads MCAP only.
    from sutm.viewer.app import serve
    from sutm.viewer.mcap_reader import ViewerError

    try:
        serve(mcap, host=host, port=port, block=True)
    except ViewerError as exc:
        _fail(2, f"error: {exc}")
    except KeyboardInterrupt:
        pass
    except Exception as exc:  # noqa: BLE001
        if os.environ.get("SUTM_DEBUG"):
            raise
        _fail(1, f"internal error: {type(exc).__name__}: {exc} (set SUTM_DEBUG=1 for a traceback)")


@app.command()
def diff(
    a: Path = typer.Argument(..., help="run file A (the new run)"),
    b: Path = typer.Argument(..., help="run file B (the reference; rtol scales |B|)"),
    rtol: Optional[float] = typer.Option(None, "--rtol", min=0.0, help="relative tolerance for every topic"),
    atol: Optional[float] = typer.Option(None, "--atol", min=0.0, help="absolute tolerance for every topic"),
    max_report: int = typer.Option(5, "--max-report", min=1, help="differences listed per topic"),
) -> None:
    """Compare two runs decoded, value by value (exit 0 same, 1 different, 2 unreadable)."""
    from .diff import diff_command

    raise typer.Exit(diff_command(a, b, rtol, atol, max_report))


@app.command()
def batch(
    inputs: list[Path] = typer.Argument(..., help="scenario files, directories of them, or .jsonl plans (with --base)"),
    out: Path = typer.Option(..., "--out", help="output directory (results.jsonl, conflicts.jsonl, batch.json)"),
    base: Optional[Path] = typer.Option(None, "--base", help="base scenario of the plans in .jsonl inputs"),
    workers: Optional[int] = typer.Option(None, "--workers", min=1, max=1024, help="local worker processes [cores]"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler, e.g. tcp://127.0.0.1:8786"),
    mc_runs: int = typer.Option(0, "--mc-runs", min=0, max=10_000_000, help="Monte Carlo runs per plan (0: screening)"),
    seed: int = typer.Option(0, "--seed", min=0, max=2**63 - 1, help="batch seed (plan seeds derive from it and the id)"),
    chunk: Optional[int] = typer.Option(None, "--chunk", min=1, max=100_000, help="plans per task"),
    no_conflicts: bool = typer.Option(False, "--no-conflicts", help="skip the fleet conflict check"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress or summary"),
) -> None:
    """Screen many plans (nominal, LC, tube, scan; --mc-runs adds the Monte Carlo) and check fleet conflicts."""
    from .batch import BatchOptions, run_batch
    from .batch.report import Progress, summary_lines

    def go():
        if mc_runs == 1:
            _fail(2, "error: --mc-runs: expected 0 (no Monte Carlo) or at least 2 runs (got 1)")
        opts = BatchOptions(out_dir=out, workers=workers, scheduler=scheduler, mc_runs=mc_runs, seed=seed,
                            chunk=chunk, conflicts=not no_conflicts)
        rep = run_batch(list(inputs), opts, base=base, progress=None if quiet else Progress())
        if not quiet:
            typer.echo("\n".join(summary_lines(rep)))

    _guard(go)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
