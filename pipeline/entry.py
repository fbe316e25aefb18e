"""The `sutm` console entry point: signal handlers first, then the (slow) imports.

SIGTERM raises `Terminated` and SIGINT KeyboardInterrupt from the first instruction on, so a
signal during the ~1 s of importing numba/scipy exits 130 with one line like one during a run.
"""

import os
import signal
import sys


class Terminated(BaseException):
    """Raised from the SIGTERM handler so that cleanup (discarding staged files) runs."""


_RECEIVED: list[int] = []  # the termination signals this process got (SIGINT, SIGTERM)


def received_signal() -> bool:
    """Whether SIGINT or SIGTERM arrived. An exception of another type raised after that is the
    interrupt's doing when a library swallowed the KeyboardInterrupt and raised its own error
    instead (seen: matplotlib's C code turning it into "ValueError: Invalid bounding box")."""
    return bool(_RECEIVED)


def _on_sigterm(signum, frame):
    _RECEIVED.append(signum)
    raise Terminated()


def _on_sigint(signum, frame):
    _RECEIVED.append(signum)
    raise KeyboardInterrupt


INTERRUPTED = "sutm: interrupted; no output file was written or changed"


def main(argv=None) -> None:
    signal.signal(signal.SIGTERM, _on_sigterm)
    signal.signal(signal.SIGINT, _on_sigint)
    try:
        from .cli import main as cli_main

        code = cli_main(argv)
    except (KeyboardInterrupt, Terminated):
        sys.stderr.write(INTERRUPTED + "\n")
        code = 130
    except SystemExit as exc:  # the CLI's own exits, its interrupted one (130) included
        code = exc.code
    if code == 130:
        # interrupted: the run's cleanup (staged outputs discarded) and its one-line message are
        # done. Leave without the interpreter's finalization: an interrupt that landed inside code
        # CPython ran through PyRun_* (seen: a numba/llvmlite cache callback) leaves its
        # "unhandled KeyboardInterrupt" flag set even though the exception was handled, and at
        # exit CPython then re-kills itself with SIGINT (status -2 instead of 130)
        sys.stderr.flush()
        sys.stdout.flush()
        os._exit(130)
    sys.exit(code)


if __name__ == "__main__":  # python -m sutm.pipeline.entry: one module object for Terminated
    from sutm.pipeline.entry import main as _main

    _main()
