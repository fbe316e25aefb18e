"""A run's output files as one set, committed atomically (`--out DIR`).

Design (the invariant, tested in tests/test_integrity.py: after any kill DIR holds exactly the
earlier set or exactly the new one):
  1. DIR is created if missing and locked with fcntl.flock (LOCK_EX | LOCK_NB) on its descriptor;
     a second run into DIR exits 2 with one line (it does not wait). After locking, DIR's inode
     is re-checked (a run that committed meanwhile replaced it).
  2. Every file of the new set is created exclusively (O_EXCL | O_NOFOLLOW) in a private staging
     directory, a sibling of DIR named `.<DIR name>.sutm-stage.<random>` (mode 0700 while filled).
  3. `commit()` fsyncs and swaps the staging directory and DIR in one renameat2(RENAME_EXCHANGE)
     (Linux >= 3.15; on a file system without it, two renames with a window in which DIR is
     briefly absent), then deletes the earlier set (now under the staging name).
  4. A failed run keeps only its MCAP, moved into DIR as `<name>.failed.mcap` by one rename.
Under the lock, every `.<DIR name>.sutm-stage.*` sibling is left by a dead run and is removed, as
are temporaries of earlier sutm versions inside DIR (`.*.partial`, `*.png.tmp`); nothing else.
DIR may hold only a sutm run's outputs (OUTPUT_PATTERNS): the swap replaces the whole directory,
so `--out` at a directory holding anything else is refused (exit 2) rather than emptied, and so
is the current directory (or one containing it). A shell sitting in DIR keeps seeing the earlier,
deleted directory after a commit (`cd` into it again).
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import fnmatch
import os
import secrets
import shutil
import stat
from pathlib import Path

from .runfile import one_line

OUTPUT_PATTERNS = ("*.mcap", "summary.json", "*_mc_vs_lc.png", "*_replanned.yaml")
LEGACY_TEMP_PATTERNS = (".*.partial", "*.png.tmp")
STAGE_TAG = ".sutm-stage."
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


class OutputDirError(Exception):
    """--out cannot be used (not a directory, foreign files, locked): exit 2, one line."""


class OutputWriteError(Exception):
    """Writing the output failed (disk full, I/O error): exit 1, one line; nothing was committed."""


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (renameat2 RENAME_EXCHANGE); False if the system cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _is_output(name: str) -> bool:
    return any(fnmatch.fnmatchcase(name, p) for p in OUTPUT_PATTERNS)


def _is_legacy_temp(name: str) -> bool:
    return any(fnmatch.fnmatchcase(name, p) for p in LEGACY_TEMP_PATTERNS)


class OutputSet:
    """Context manager: lock DIR, stage the new set, `commit()` it; on exit without commit the
    staging directory is deleted and DIR is untouched."""

    def __init__(self, out_dir: Path):
        self.shown = Path(out_dir)  # the user's spelling, for messages and recorded paths
        self.label = one_line(self.shown, 300)
        self._lock_fd: int | None = None
        self.stage: Path | None = None
        self.committed = False

    # -- setup ------------------------------------------------------------------------------
    def __enter__(self) -> "OutputSet":
        try:
            self._open()
        except BaseException:
            self._release()
            raise
        return self

    def _open(self) -> None:
        shown = self.shown
        try:
            st = os.stat(shown)
        except FileNotFoundError:
            st = None
        except NotADirectoryError:
            raise OutputDirError(f"{self.label}: --out: expected a directory (a parent is a file)") from None
        except OSError as exc:
            raise OutputDirError(f"{self.label}: --out: cannot use it ({one_line(exc.strerror)})") from None
        if st is not None and not stat.S_ISDIR(st.st_mode):
            kind = "a regular file" if stat.S_ISREG(st.st_mode) else "a device, FIFO or socket"
            raise OutputDirError(f"{self.label}: --out: expected a directory (got {kind})")
        if st is None:
            try:
                shown.mkdir(parents=True, exist_ok=True)
            except (NotADirectoryError, FileExistsError):
                raise OutputDirError(f"{self.label}: --out: expected a directory (a parent is a file)") from None
            except PermissionError as exc:
                raise OutputDirError(f"{self.label}: --out: cannot create it ({one_line(exc.strerror)})") from None
        self.dir = Path(os.path.realpath(shown))
        if self.dir.parent == self.dir:
            raise OutputDirError(f"{self.label}: --out: expected a directory below the root")
        cwd = os.path.realpath(os.getcwd())
        if cwd == str(self.dir) or cwd.startswith(str(self.dir) + os.sep):
            raise OutputDirError(f"{self.label}: --out: expected a directory other than the current one or one "
                                 f"containing it (the commit replaces DIR as a whole)")
        try:
            fd = os.open(self.dir, os.O_RDONLY | os.O_DIRECTORY | getattr(os, "O_CLOEXEC", 0))
        except OSError as exc:
            raise OutputDirError(f"{self.label}: --out: cannot open it ({one_line(exc.strerror)})") from None
        self._lock_fd = fd
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OutputDirError(f"{self.label}: --out: another sutm run is writing to this directory; "
                                 f"wait for it or choose another --out") from None
        st_fd, st_now = os.fstat(fd), os.stat(self.dir)
        if (st_fd.st_dev, st_fd.st_ino) != (st_now.st_dev, st_now.st_ino):
            raise OutputDirError(f"{self.label}: --out: another sutm run just replaced this directory; "
                                 f"run again")
        self._remove_stale()
        foreign = sorted(e.name for e in os.scandir(self.dir) if not _is_output(e.name)
                         or not (e.is_file(follow_symlinks=False) or e.is_symlink()))
        if foreign:
            raise OutputDirError(f"{self.label}: --out: expected an empty directory or one holding a sutm run's "
                                 f"output (got {one_line(foreign[0], 80)}{' and more' if len(foreign) > 1 else ''})")
        stage = self.dir.parent / f".{self.dir.name}{STAGE_TAG}{secrets.token_hex(8)}"
        try:
            os.mkdir(stage, 0o700)
        except OSError as exc:
            raise OutputWriteError(f"{self.label}: cannot create the staging directory beside it "
                                   f"({one_line(exc.strerror)})") from None
        self.stage = stage

    def _remove_stale(self) -> None:
        """Leftovers of dead runs (we hold the lock, so no live run owns them): staging siblings
        of DIR, and temporaries of earlier sutm versions inside DIR."""
        prefix = f".{self.dir.name}{STAGE_TAG}"
        for e in os.scandir(self.dir.parent):
            if e.name.startswith(prefix) and e.is_dir(follow_symlinks=False):
                shutil.rmtree(e.path, ignore_errors=True)
        for e in os.scandir(self.dir):
            if _is_legacy_temp(e.name) and (e.is_file(follow_symlinks=False) or e.is_symlink()):
                os.unlink(e.path)

    # -- use --------------------------------------------------------------------------------
    def staged(self, name: str) -> Path:
        """Where file `name` of the new set is written now."""
        return self.stage / name

    def final(self, name: str) -> Path:
        """Where file `name` will be after the commit (the user's spelling of DIR)."""
        return self.shown / name

    def commit(self) -> None:
        """Make the staged files the current set, all at once."""
        stage = self.stage
        for e in os.scandir(stage):
            fd = os.open(e.path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(stage, 0o777 & ~umask)
        _fsync_dir(stage)
        if not _exchange(stage, self.dir):
            os.rename(self.dir, stage.with_name(stage.name + ".old"))
            os.rename(stage, self.dir)
            os.rename(stage.with_name(stage.name + ".old"), stage)
        self.committed = True
        _fsync_dir(self.dir.parent)
        shutil.rmtree(stage, ignore_errors=True)  # the earlier set

    def keep_failed(self, staged_name: str, final_name: str) -> Path:
        """Move one staged file (a failed run's MCAP) into DIR by a single rename."""
        os.replace(self.stage / staged_name, self.dir / final_name)
        _fsync_dir(self.dir)
        return self.final(final_name)

    # -- teardown ---------------------------------------------------------------------------
    def __exit__(self, exc_type, exc, tb) -> None:
        self._release()

    def _release(self) -> None:
        if self.stage is not None and not self.committed:
            shutil.rmtree(self.stage, ignore_errors=True)
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None
