"""Terminal output of `sutm batch`: progress (done / total, rate, ETA) and the closing summary."""

from __future__ import annotations

import sys
import time


def _eta(done: int, total: int, elapsed: float) -> str:
    if done <= 0 or elapsed <= 0:
        return "?"
    left = (total - done) * elapsed / done
    return f"{left:.0f} s" if left < 120 else f"{left / 60:.1f} min"


class Progress:
    """A progress line on a terminal (rewritten in place), plain lines every `every` s otherwise."""

    def __init__(self, stream=None, every: float = 5.0):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.every = every
        self._last = 0.0

    def __call__(self, done: int, total: int, elapsed: float) -> None:
        now = time.monotonic()
        if not self.tty and done < total and now - self._last < self.every:
            return
        self._last = now
        rate = done / elapsed if elapsed > 0 else 0.0
        text = f"  plans {done}/{total}  {rate:.1f} plans/s  ETA {_eta(done, total, elapsed)}"
        if self.tty:
            self.stream.write("\r" + text.ljust(60) + ("\n" if done >= total else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


def summary_lines(rep) -> list[str]:
    again = getattr(rep, "rescreened", 0)
    lines = [f"sutm batch: {rep.total} plans ({rep.skipped} already in {rep.results}, skipped), "
             f"{rep.done} screened on {rep.executor} in {rep.seconds:.1f} s ({rep.rate:.1f} plans/s)"]
    if again:
        lines.append(f"  {again} of them screened again: their rows in the output directory were for other "
                     f"inputs (a changed plan, base, start time, --mc-runs or --seed)")
    if rep.restarts:
        lines.append(f"  worker processes lost and replaced: {rep.restarts}")
    order = ["SAFE", "UNVERIFIED", "UNSAFE", "ERROR"]
    counts = "  ".join(f"{k} {rep.counts.get(k, 0)}" for k in order)
    lines.append(f"  verdicts: {counts}")
    if rep.worst:
        lines.append("  closest to a building:")
        for w in rep.worst:
            lines.append(f"    {w['id']:<16} {w['verdict']:<10} {w['min_clearance_m']:+8.2f} m  {w['critical_obstacle']}")
    if rep.conflicts_file:
        lines.append(f"  fleet conflicts: {rep.conflicts} pairs of plans ({rep.conflict_seconds:.2f} s) -> {rep.conflicts_file}")
        if rep.conflicts_missing:
            lines.append(f"  not in the conflict check: {rep.conflicts_missing} plans screened with --no-conflicts "
                         "(no volumes); screen them into a fresh --out to include them")
    lines.append(f"  results: {rep.results}")
    return lines
