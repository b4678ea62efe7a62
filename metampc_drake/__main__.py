"""``python -m metampc_drake``: the command line, :func:`metampc_drake.cli.main`.  A Ctrl-C while
the command line itself is imported (before its own handling starts) is already one line and 130."""

import os
import signal
import sys


def _interrupted_early(signum, frame):
    os.write(2, b"metampc: interrupted\n")
    os._exit(130)


if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:  # (a background job keeps ignoring it)
    signal.signal(signal.SIGINT, _interrupted_early)

from .cli import main  # noqa: E402  (after the handler)

sys.exit(main())
