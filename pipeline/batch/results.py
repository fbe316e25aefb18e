"""Append-only result files of a batch: `results.jsonl` (one row per plan) and `volumes.jsonl`
(each plan's space-time volumes, for the fleet conflict check).

Every row is one `write` of one complete line to a file opened with O_APPEND, so a row is either
wholly there or not at all (POSIX appends of one buffer are not interleaved); the file is fsynced
after every task. A line torn by a crash (no final newline, or not JSON) is cut off when the file
is next opened, and its plan is screened again. Re-running with the same output directory skips
every plan whose row is already there and was made from the same inputs (`plan_fingerprint`); a
plan whose inputs changed is screened again and the file is then compacted to one row per plan.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..jsonenc import encode


class AppendLog:
    """A JSON-lines file of rows keyed by `id`, opened for appending after cutting a torn tail."""

    def __init__(self, path: Path):
        from .inputs import BatchInputError

        self.path = Path(path)
        self.rows: dict[str, dict] = {}
        self.duplicates = 0  # rows whose id an earlier row of the file has (`compact` removes them)
        if self.path.is_symlink() or (self.path.exists() and not self.path.is_file()):
            raise BatchInputError(str(self.path), "(file)", "expected a regular file of batch rows, or none "
                                  "(use a fresh --out directory)")
        if self.path.exists():
            self._load()
        flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        self.fd = os.open(self.path, flags, 0o644)

    def _load(self) -> None:
        """Read the rows; a torn LAST line (a crash mid-write) is cut off. Anything else that is
        not a row -- a line in the middle that is not a JSON object with a string id -- is not a
        crash's trace but another file: refused, never truncated."""
        from .inputs import BatchInputError

        data = self.path.read_bytes()
        good = 0
        pos = 0
        line = 0
        while pos < len(data):
            end = data.find(b"\n", pos)
            if end < 0:
                break  # torn last line
            line += 1
            try:
                row = json.loads(data[pos:end])
            except ValueError:
                row = None
            if not (isinstance(row, dict) and isinstance(row.get("id"), str)):
                if end + 1 >= len(data) and row is None:
                    break  # a torn last line that happens to end in a newline
                raise BatchInputError(str(self.path), f"line {line}", "expected a sutm batch row (a JSON object "
                                      "with a string id); this is not a batch output file: use a fresh --out")
            if row["id"] in self.rows:
                self.duplicates += 1
            self.rows[row["id"]] = row
            pos = good = end + 1
        if good < len(data):
            with open(self.path, "r+b") as fh:
                fh.truncate(good)
                os.fsync(fh.fileno())

    def append(self, rows: list[dict]) -> None:
        if not rows:
            return
        # msgspec (pipeline/jsonenc.py): a volumes row is ~16 kB of numbers, and json.dumps cost the
        # parent ~0.8 ms of CPU per plan, taken from the workers when there are as many as cores
        buf = b"".join(encode(r) + b"\n" for r in rows)
        n = os.write(self.fd, buf)
        if n != len(buf):
            raise OSError(f"short write to {self.path} ({n} of {len(buf)} bytes)")
        os.fsync(self.fd)
        for r in rows:
            if r["id"] in self.rows:
                self.duplicates += 1
            self.rows[r["id"]] = r

    def compact(self) -> None:
        """Rewrite the file atomically with one row per id, the last one (a plan screened again
        after its inputs changed appended a second row; readers of the file see only the new one)."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "wb") as fh:
            fh.write(b"".join(encode(r) + b"\n" for r in self.rows.values()))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.path)
        self.duplicates = 0

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def volumes_row(pid: str, vols) -> dict:
    t0, t1, zl, zh, polys = vols
    return {"id": pid, "t0": np.round(t0, 6), "t1": np.round(t1, 6), "z_lo": np.round(zl, 4), "z_hi": np.round(zh, 4),
            "polygons": [np.round(p, 4) for p in polys]}
