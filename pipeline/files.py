"""Bounded, non-blocking reads of user-named input files (scenarios, GeoJSON, intents, plan lists).

One reader for every input a user names, so a hostile path cannot hang or exhaust a run:
`os.stat` first (a directory, FIFO, device or socket is refused before any open: opening a FIFO
blocks until a writer appears), then `open(O_NONBLOCK)`, a re-check of the descriptor (the path
may have been swapped between the two), and a read of at most `cap` + 1 bytes (a file that grows
past its stat size is still cut at the cap). Errors are `InputFileError(message)` with a short
message ("file not found", "expected a regular file (got a FIFO)", ...) that each caller wraps
into its own one-line `FILE: FIELD: message` form.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import BinaryIO


class InputFileError(ValueError):
    """Why an input file cannot be read (message only; the caller adds the file and the field)."""


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _cap_text(cap: int) -> str:
    return f"{cap // 2**20} MB" if cap >= 2**20 else f"{cap:,} bytes"


def open_regular(path: str | Path, cap: int) -> BinaryIO:
    """The file opened for binary reading: a regular file of at most `cap` bytes [B] at stat time,
    opened without blocking. The caller must still bound what it reads (see `read_regular`)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise InputFileError("file not found") from None
    except OSError as exc:
        raise InputFileError(f"cannot read: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputFileError(f"expected a regular file (got {_kind(st.st_mode)})")
    if st.st_size > cap:
        raise InputFileError(f"expected a file of at most {_cap_text(cap)} (got {st.st_size:,} bytes)")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise InputFileError("file not found") from None
    except OSError as exc:
        raise InputFileError(f"cannot read: {exc.strerror or exc}") from None
    fh = os.fdopen(fd, "rb")
    st = os.fstat(fh.fileno())
    if not stat.S_ISREG(st.st_mode):
        fh.close()
        raise InputFileError(f"expected a regular file (got {_kind(st.st_mode)}; it changed while opening)")
    return fh


def read_regular(path: str | Path, cap: int) -> bytes:
    """The whole content of a regular file of at most `cap` bytes (InputFileError otherwise)."""
    with open_regular(path, cap) as fh:
        try:
            raw = fh.read(cap + 1)
        except OSError as exc:
            raise InputFileError(f"cannot read: {exc.strerror or exc}") from None
    if len(raw) > cap:
        raise InputFileError(f"expected a file of at most {_cap_text(cap)} (got more than {cap:,} bytes)")
    return raw
