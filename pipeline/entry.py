"""The `sutm` console entry point: signal handlers first, then the (slow) imports.

SIGTERM raises `Terminated` and SIGINT KeyboardInterrupt from the first instruction on, so a
signal during the ~1 s of importing numba/scipy exits 130 with one line like one during a run.
"""

import os
import signal
import sys


class Terminated(BaseException):
    """Raised from the SIGTERM handler so that cleanup (discarding staged files) runs."""


def _on_sigterm(signum, frame):
    raise Terminated()


INTERRUPTED = "sutm: interrupted; no output file was written or changed"


def main(argv=None) -> None:
    signal.signal(signal.SIGTERM, _on_sigterm)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        from .cli import main as cli_main

        code = cli_main(argv)
    except (KeyboardInterrupt, Terminated):
        # the run's own cleanup (staged outputs discarded) has run while the exception unwound;
        # leave without the interpreter's finalization: an interrupt that landed inside an import
        # leaves CPython's "unhandled KeyboardInterrupt" flag set, and at exit it then re-kills
        # itself with SIGINT (exit status -2 instead of 130) though the exception was handled
        sys.stderr.write(INTERRUPTED + "\n")
        sys.stderr.flush()
        sys.stdout.flush()
        os._exit(130)
    sys.exit(code)


if __name__ == "__main__":  # python -m sutm.pipeline.entry: one module object for Terminated
    from sutm.pipeline.entry import main as _main

    _main()
