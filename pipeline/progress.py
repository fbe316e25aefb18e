"""Stage progress for the terminal: one line per stage while a run works.

`run_stages` reports through a `StageProgress` hook: `start(stage, total, unit)` when a stage
begins (it returns an `advance(done, total)` callback for stages that count work: the Monte
Carlo's runs, the replanner's outer iterations) and `end(stage)` when it finishes. Three hooks:

* `NullProgress` -- nothing (`-q`, library use, tests).
* `PlainProgress` -- one plain line per finished stage, `sutm: stage mc: 1,000 runs in 12.3 s
  (81 runs/s)`, for logs and pipes: no carriage returns, no escape sequences.
* `RichProgress` -- on a TTY only: a live display (rich, installed with typer) with a line per
  stage -- name, a spinner or a tick, elapsed time, and for counted stages a bar, done/total,
  rate and ETA. Leaving the `with` block (normally, on an error or on Ctrl-C) stops the display
  and ends its last line, so whatever is printed next starts on a line of its own; a stage cut
  short is marked `interrupted` or `failed`.

`for_terminal(stream, enabled)` picks the hook for a stream. Durations are formatted by
`report.duration`. No stage logic here: this module only draws.
"""

from __future__ import annotations

import time
from typing import Callable, Optional, Protocol, TextIO

from .report import duration

Advance = Callable[[int, int], None]


class StageProgress(Protocol):
    def start(self, stage: str, total: Optional[int] = None, unit: str = "") -> Optional[Advance]: ...

    def end(self, stage: str) -> None: ...


class NullProgress:
    """Reports nothing."""

    def start(self, stage: str, total: Optional[int] = None, unit: str = "") -> Optional[Advance]:
        return None

    def end(self, stage: str) -> None:
        pass

    def __enter__(self) -> "NullProgress":
        return self

    def __exit__(self, *exc) -> None:
        pass


NULL = NullProgress()


class _Clock:
    """Per-stage start time, counted work and unit (of the plain hook)."""

    def __init__(self) -> None:
        self.t0: dict[str, float] = {}
        self.work: dict[str, tuple[int, Optional[int], str]] = {}

    def start(self, stage: str, total: Optional[int], unit: str) -> None:
        self.t0[stage] = time.perf_counter()
        self.work[stage] = (0, total, unit)

    def advance(self, stage: str, done: int, total: int) -> None:
        _, _, unit = self.work.get(stage, (0, None, ""))
        self.work[stage] = (int(done), int(total), unit)

    def elapsed(self, stage: str) -> float:
        return time.perf_counter() - self.t0.get(stage, time.perf_counter())


def _count(n: int, unit: str) -> str:
    return f"{n:,} {unit}".rstrip()


class PlainProgress:
    """One line per finished stage on `stream` (logs, pipes): `sutm: stage NAME: ... in 1.2 s`."""

    def __init__(self, stream: TextIO):
        self.stream = stream
        self.clock = _Clock()

    def start(self, stage: str, total: Optional[int] = None, unit: str = "") -> Optional[Advance]:
        self.clock.start(stage, total, unit)
        if total is None:
            return None
        return lambda done, tot: self.clock.advance(stage, done, tot)

    def end(self, stage: str) -> None:
        sec = self.clock.elapsed(stage)
        done, total, unit = self.clock.work.get(stage, (0, None, ""))
        what = ""
        if total is not None:
            rate = done / sec if sec > 0 else float("inf")
            what = f"{_count(done, unit)} in " if done >= total else f"{_count(done, unit)} (of at most {total:,}) in "
            self.stream.write(f"sutm: stage {stage}: {what}{duration(sec)} ({rate:,.1f} {unit}/s)\n")
        else:
            self.stream.write(f"sutm: stage {stage}: {duration(sec)}\n")
        self.stream.flush()

    def __enter__(self) -> "PlainProgress":
        return self

    def __exit__(self, *exc) -> None:
        pass


class RichProgress:
    """A live line per stage on a terminal (rich). Use as a context manager."""

    def __init__(self, stream: TextIO):
        from rich.console import Console
        from rich.progress import BarColumn, Progress, ProgressColumn, SpinnerColumn, TextColumn
        from rich.text import Text

        class Elapsed(ProgressColumn):
            def render(self, task):
                sec = task.finished_time if task.finished_time is not None else task.elapsed
                return Text(f"{duration(sec or 0.0):>9}", style="progress.elapsed")

        class Work(ProgressColumn):
            """done/total unit, rate and ETA -- only for stages that count work."""

            def render(self, task):
                if task.total is None or not task.fields.get("counted"):
                    return Text("")
                unit = task.fields.get("unit", "")
                s = f"{int(task.completed):,}/{int(task.total):,} {unit}"
                sec = task.finished_time if task.finished_time is not None else task.elapsed
                speed = task.completed / sec if sec and task.completed else None  # mean rate since the start
                if speed:
                    s += f"  {speed:,.1f} {unit}/s"
                if task.fields.get("state") == "running" and speed and task.total > task.completed:
                    s += f"  ETA {duration((task.total - task.completed) / speed)}"
                return Text(s, style="progress.data.speed")

        class Bar(BarColumn):
            def render(self, task):
                return super().render(task) if task.fields.get("counted") else Text("")

        class Status(SpinnerColumn):
            def render(self, task):
                state = task.fields.get("state")
                if state == "done":
                    return Text("✓", style="green")
                if state in ("interrupted", "failed"):
                    return Text("✗", style="red")
                return super().render(task)

        self.console = Console(file=stream, stderr=False)
        self.progress = Progress(Status(), TextColumn("[bold]{task.fields[stage]:<10}"), Elapsed(), Bar(bar_width=30),
                                 Work(), TextColumn("{task.fields[note]}", style="red"),
                                 console=self.console, transient=False, refresh_per_second=8)
        self.tasks: dict[str, int] = {}

    def __enter__(self) -> "RichProgress":
        self.progress.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            note = "interrupted" if issubclass(exc_type, KeyboardInterrupt) or exc_type.__name__ == "Terminated" \
                else "failed"
            for tid in self.tasks.values():
                task = self.progress.tasks[tid]
                if not task.finished:
                    self.progress.update(tid, state=note, note=note)
                    self.progress.stop_task(tid)
        self.progress.stop()  # a last render, then the cursor goes below the display

    def start(self, stage: str, total: Optional[int] = None, unit: str = "") -> Optional[Advance]:
        counted = total is not None
        tid = self.progress.add_task(stage, total=total if counted else 1, stage=stage, counted=counted, unit=unit,
                                     state="running", note="")
        self.tasks[stage] = tid
        if not counted:
            return None

        def advance(done: int, tot: int) -> None:
            self.progress.update(tid, completed=done, total=tot)

        return advance

    def end(self, stage: str) -> None:
        tid = self.tasks.get(stage)
        if tid is None:
            return
        task = self.progress.tasks[tid]
        # a counted stage that stopped early (the replanner converged) keeps its count
        self.progress.update(tid, state="done", **({} if task.fields.get("counted") else {"completed": 1}))
        if task.fields.get("counted"):
            self.progress.update(tid, total=task.completed)
        self.progress.stop_task(tid)


def for_terminal(stream: TextIO, enabled: bool = True):
    """The hook for `stream`: rich on a TTY (unless TERM=dumb), plain lines otherwise, none if not enabled."""
    import os

    if not enabled:
        return NullProgress()
    if stream.isatty() and os.environ.get("TERM", "") != "dumb":
        return RichProgress(stream)
    return PlainProgress(stream)


class CountingEvaluator:
    """A plan evaluator that calls `on_evaluate(n)` after its n-th `evaluate` (one per outer
    iteration of the replanner); everything else is the wrapped evaluator's."""

    def __init__(self, inner, on_evaluate: Callable[[int], None]):
        self._inner = inner
        self._on = on_evaluate
        self._n = 0

    def evaluate(self, desired, obstacles):
        check = self._inner.evaluate(desired, obstacles)
        self._n += 1
        self._on(self._n)
        return check

    def __getattr__(self, name):
        return getattr(self._inner, name)
