"""The `sutm` command line: run, validate, view, diff, deconflict.

Exit codes: 0 success; 1 internal error; 2 bad input (one line naming file and field);
3 a numerical fault in a stage; 4 the plan is UNSAFE and --fail-on-unsafe was given;
5 the plan is UNVERIFIED and --fail-on-unverified was given; 130 interrupted.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import Optional

import typer

from .runfile import one_line

_INT = re.compile(r"[+-]?[0-9]{1,400}")  # fullmatch: "$" would also match before a final newline

# plain (click-style) help: `--out DIR`, flags without a `<bool>` type column; -h and --help
app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None,
                  context_settings={"help_option_names": ["-h", "--help"]},
                  help="Uncertainty propagation, collision scan and chance-constrained replanning "
                       "of small-UAS flight plans.")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sutm")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "unknown (not installed)"


def _show_version(value: bool) -> None:
    if value:
        typer.echo(f"sutm {_version()}")
        raise typer.Exit(0)


@app.callback()
def _main(version: bool = typer.Option(False, "--version", callback=_show_version, is_eager=True,
                                       help="print the version and exit")) -> None:
    """Uncertainty propagation, collision scan and chance-constrained replanning of small-UAS flight plans."""


_reported: list[int] = []  # exit codes whose one-line message has been printed
_committed: list[str] = []  # output directories of runs that completed in this process


def _fail(code: int, message: str) -> None:
    if code == 130 and sys.stderr.isatty():
        sys.stderr.write("\r\x1b[K")  # the terminal echoed ^C on the current line: start a clean one
    typer.echo(f"sutm: {message}", err=True)
    _reported.append(code)
    raise typer.Exit(code)


def _guard(fn):
    """Turn expected failures into one-line messages and exit codes (SUTM_DEBUG=1 shows tracebacks)."""
    from .entry import Terminated, received_signal
    from .output_set import OutputDirError, OutputWriteError
    from .run import StageError
    from .runfile import RunFileError
    from .scenario import ScenarioError

    try:
        return fn()
    except typer.Exit:
        raise
    except (ScenarioError, OutputDirError, RunFileError) as exc:
        _fail(2, f"error: {exc}")
    except StageError as exc:
        kept = getattr(exc, "failed_mcap", None)
        where = f"; the partial run is in {one_line(kept, 300)}, the earlier output is unchanged" if kept else ""
        _fail(3, f"numerical fault: {exc}{where}")
    except OutputWriteError as exc:
        _fail(1, f"error: {exc}")
    except (KeyboardInterrupt, Terminated):
        _interrupted()
    except Exception as exc:  # noqa: BLE001 - last-resort guard for users
        if received_signal():  # a library swallowed the interrupt and raised its own error
            _interrupted()
        if os.environ.get("SUTM_DEBUG"):
            raise
        _fail(1, f"internal error: {type(exc).__name__}: {one_line(exc)} (set SUTM_DEBUG=1 for a traceback)")


def _interrupted():
    """Exit 130 with the one line saying what an interrupt left (the run cleans up on the way out)."""
    from .entry import INTERRUPTED

    if _committed:
        _fail(130, f"interrupted after the run's output was committed to {one_line(_committed[-1], 300)}")
    _fail(130, INTERRUPTED[len("sutm: "):])


def _overrides(seed: Optional[str], mc_runs: Optional[str]) -> dict[str, tuple[str, int]]:
    """CLI overrides as {scenario field: (option, value)}; the values are checked by the file's rules."""
    from .scenario import ScenarioError

    out = {}
    for option, field, text in (("--seed", "seed", seed), ("--mc-runs", "monte_carlo.runs", mc_runs)):
        if text is None:
            continue
        t = text.strip()
        if not _INT.fullmatch(t):
            raise ScenarioError("command line", option, f"expected an integer (got {text!r})")
        out[field] = (option, int(t))
    return out


def _load(scenario: Path, overrides: dict | None = None):
    """Scenario and YAML text, with the overrides applied to the file's mapping and validated by
    the same rules (a bad value is `FILE: --option (field): ...`); then the work budget."""
    from . import budget
    from .runfile import check_regular_file
    from .scenario import ScenarioError, load_scenario

    if os.path.lexists(scenario):  # (a missing file is the scenario reader's own message)
        check_regular_file(scenario, "scenario file", cap=64 << 20)  # a FIFO or device would hang it
    overrides = overrides or {}
    try:
        s, text = load_scenario(scenario, {f: v for f, (_o, v) in overrides.items()})
    except ScenarioError as exc:
        opt = next((o for f, (o, _v) in overrides.items() if exc.field == f), None)
        if opt is None:
            raise
        raise ScenarioError(exc.file, f"{opt} ({exc.field})", exc.message) from None
    return s, text, budget.check(s, str(scenario))


@app.command()
def validate(scenario: Path = typer.Argument(..., metavar="SCENARIO", help="scenario YAML file")) -> None:
    """Check a scenario file (fields, cross-checks, work budget) without running it."""

    def go():
        s, _, work = _load(scenario)
        typer.echo(f"{one_line(scenario, 300)}: OK ({s.vehicle.type}, {len(s.plan.waypoints)} waypoints, "
                   f"{len(s.obstacles):,} obstacles; {work.describe()})")

    _guard(go)


@app.command()
def run(
    scenario: Path = typer.Argument(..., metavar="SCENARIO", help="scenario YAML file"),
    out: Optional[Path] = typer.Option(None, "--out", metavar="DIR", help="output directory (default runs/<name>)"),
    seed: Optional[str] = typer.Option(None, "--seed", metavar="N",
                                       help="override the scenario's random seed (0 <= N < 2^63)"),
    mc_runs: Optional[str] = typer.Option(None, "--mc-runs", metavar="N",
                                          help="override monte_carlo.runs (0, or 2 to 10^7)"),
    no_mc: bool = typer.Option(False, "--no-mc", help="skip the Monte Carlo stage"),
    no_replan: bool = typer.Option(False, "--no-replan", help="skip replanning even if the plan is unsafe"),
    fail_on_unsafe: bool = typer.Option(False, "--fail-on-unsafe", help="exit 4 if the final plan is UNSAFE"),
    fail_on_unverified: bool = typer.Option(False, "--fail-on-unverified",
                                            help="exit 5 if the verdict is UNVERIFIED (e.g. --no-mc, too few runs)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress or table"),
    no_figures: bool = typer.Option(False, "--no-figures", help="skip the MC-vs-LC PNGs (~2-4 s)"),
    view_after: bool = typer.Option(False, "--view", help="open the web viewer on the run when it ends"),
    host: str = typer.Option("127.0.0.1", "--host", metavar="ADDRESS", help="viewer address with --view"),
    port: int = typer.Option(8080, "--port", metavar="PORT", min=0, max=65535,
                             help="viewer port with --view (0: any free one)"),
) -> None:
    """Run all stages on a scenario; commit DIR/<name>.mcap, summary.json and figures as one set.

    On a terminal a line per stage shows its progress (stderr); in logs and pipes each finished
    stage is one plain line. The table on stdout names each plan's verdict and every file written.
    """
    from . import progress, report
    from .run import RunOptions, prepare
    from .run import run as run_pipeline

    if view_after:  # a viewer address that cannot work fails now, not after the whole run
        from sutm.viewer.app import check_address
        from sutm.viewer.mcap_reader import ViewerError

        try:
            check_address(host, port)
        except ViewerError as exc:
            _fail(2, f"error: --host/--port: {exc}")

    def go():
        s, text, work = _load(scenario, _overrides(seed, mc_runs))
        if not quiet and work.worth_a_note(no_mc=no_mc):
            typer.echo(f"sutm: note: {work.describe(no_mc=no_mc)}", err=True)
        prep = prepare(s, text, str(scenario), s.seed if seed is not None else None)
        with progress.for_terminal(sys.stderr, enabled=not quiet) as hook:  # stopped (line ended) on any exit
            opts = RunOptions(out_dir=out, seed=prep.seed if seed is not None else None,
                              mc_runs=s.monte_carlo.runs if mc_runs is not None else None, no_mc=no_mc,
                              no_replan=no_replan, progress=hook, figures=not no_figures)
            summary = run_pipeline(prep, opts)
        _committed.append(str(Path(summary["mcap"]).parent))
        if not quiet:
            typer.echo(report.table(summary, color=_colour(sys.stdout)))
        return summary

    summary = _guard(go)
    if view_after:
        view(Path(summary["mcap"]), host=host, port=port)
    if fail_on_unsafe and summary.get("verdict") == "UNSAFE":
        raise typer.Exit(4)
    if fail_on_unverified and summary.get("verdict") == "UNVERIFIED":
        raise typer.Exit(5)


def _colour(stream) -> bool:
    """Colour on a terminal unless NO_COLOR is set (https://no-color.org) or TERM=dumb."""
    return stream.isatty() and not os.environ.get("NO_COLOR") and os.environ.get("TERM", "") != "dumb"


@app.command()
def view(
    mcap: Path = typer.Argument(..., metavar="RUN.mcap", help="run file (DIR/<name>.mcap written by `sutm run`)"),
    host: str = typer.Option("127.0.0.1", "--host", metavar="ADDRESS",
                             help="address to listen on (default: this machine only)"),
    port: int = typer.Option(8080, "--port", metavar="PORT", min=0, max=65535,
                             help="port (a taken one is an error; 0: any free one)"),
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
        _fail(1, f"internal error: {type(exc).__name__}: {one_line(exc)} (set SUTM_DEBUG=1 for a traceback)")


@app.command()
def diff(
    a: Path = typer.Argument(..., metavar="A.mcap", help="run file A (the new run)"),
    b: Path = typer.Argument(..., metavar="B.mcap", help="run file B (the reference; rtol scales |B|)"),
    rtol: Optional[float] = typer.Option(None, "--rtol", metavar="R", min=0.0,
                                         help="relative tolerance for every topic"),
    atol: Optional[float] = typer.Option(None, "--atol", metavar="A", min=0.0,
                                         help="absolute tolerance for every topic"),
    max_report: int = typer.Option(5, "--max-report", metavar="N", min=1, help="differences listed per topic"),
) -> None:
    """Compare two runs decoded, value by value (exit 0 same, 1 different, 2 unreadable)."""
    from .diff import diff_command

    raise typer.Exit(diff_command(a, b, rtol, atol, max_report))


@app.command()
def batch(
    inputs: list[Path] = typer.Argument(..., metavar="PLANS", help="scenario files, directories of them, or .jsonl plans (with --base)"),
    out: Path = typer.Option(..., "--out", metavar="DIR", help="output directory (results.jsonl, conflicts.jsonl, batch.json)"),
    base: Optional[Path] = typer.Option(None, "--base", metavar="SCENARIO", help="base scenario of the plans in .jsonl inputs"),
    workers: Optional[int] = typer.Option(None, "--workers", min=1, max=1024, metavar="N", help="local worker processes [cores]"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", metavar="ADDRESS", help="Dask scheduler, e.g. tcp://127.0.0.1:8786"),
    mc_runs: int = typer.Option(0, "--mc-runs", min=0, max=10_000_000, metavar="N", help="Monte Carlo runs per plan (0: screening)"),
    seed: int = typer.Option(0, "--seed", min=0, max=2**63 - 1, metavar="N", help="batch seed (plan seeds derive from it and the id)"),
    chunk: Optional[int] = typer.Option(None, "--chunk", min=1, max=100_000, metavar="N", help="plans per task"),
    no_conflicts: bool = typer.Option(False, "--no-conflicts", help="skip the fleet conflict check and the per-plan volumes it reads"),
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


@app.command()
def deconflict(intents: list[Path] = typer.Argument(..., metavar="INTENT.json",
                                                    help="operational-intent JSON files (DIR/<name>_intent.json)")
               ) -> None:
    """Check every pair of F3548 operational intents (exit 0 none, 1 conflicts, 2 bad input). Issue 16."""
    from .utm.deconflict import deconflict_command

    raise typer.Exit(deconflict_command(list(intents), typer.echo, lambda m: typer.echo(m, err=True)))


def _click_exception():
    try:
        from typer._click.exceptions import ClickException
    except ImportError:  # typer < 0.20 uses click itself
        from click.exceptions import ClickException
    return ClickException


def main(argv=None) -> int:
    """Run the CLI; bad option values are one line (`sutm: error: ...`, exit 2), not typer's box."""
    ClickException = _click_exception()
    try:
        rv = app(args=argv, prog_name="sutm", standalone_mode=False)
    except ClickException as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":  # bare `sutm`: the help, on stderr (plain help mode)
            exc.show()
            return 2
        typer.echo(f"sutm: error: {one_line(exc.format_message(), 300)} (see sutm --help)", err=True)
        return exc.exit_code
    except typer.Abort:
        rv = 130
    if rv == 130 and 130 not in _reported:  # typer turned a Ctrl-C outside _guard into a silent 130
        from .entry import INTERRUPTED

        typer.echo(INTERRUPTED, err=True)
    return rv if isinstance(rv, int) else 0


if __name__ == "__main__":
    from .entry import main as entry_main

    entry_main()
