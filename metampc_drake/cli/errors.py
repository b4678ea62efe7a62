"""The command line's exit statuses and its error handling around the whole process (the README's
table): every failure is one line on stderr and one status, start-up included.

:class:`ProcessGuard` is entered first in :func:`metampc_drake.cli.main` and covers everything
after it: a Ctrl-C at any moment ends the process at once, its temporary files removed, with
"interrupted" and 130 (no KeyboardInterrupt is raised into whatever runs: inside a library's
import one is swallowed, turned into pydrake's "ImportError: initialization failed" or aborts
torch's C++ set-up; every output is atomic, so nothing else is left to undo); stdout that fails (a closed pipe, a full device) never
stops the work, whose files are written first: a broken pipe ends quietly with 141 (128 +
SIGPIPE, as a shell reports a command a pipe killed), another failure with one line and 5; a
package of the environment that does not import is one line and 5; anything unexpected is a bug,
one line and 4 (``METAMPC_DEBUG=1`` prints its traceback, the status stays 4).  Standard library
only: it runs before numpy, torch and pydrake load.
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import signal
import sys
import threading
import traceback
from pathlib import Path

from ..files import OutputError
from ..files.output import remove_in_flight

__all__ = ["OneLineParser", "EXIT_OK", "EXIT_BAD_FILE", "EXIT_USAGE", "EXIT_NOT_COMPLETED", "EXIT_INTERNAL", "EXIT_ENVIRONMENT",
           "EXIT_INTERRUPTED", "EXIT_BROKEN_PIPE", "UserError", "UsageError", "EnvironmentFailure", "ProcessGuard"]

#: exit statuses of every command (the README's table)
EXIT_OK, EXIT_BAD_FILE, EXIT_USAGE, EXIT_NOT_COMPLETED, EXIT_INTERNAL, EXIT_ENVIRONMENT = 0, 1, 2, 3, 4, 5
EXIT_INTERRUPTED = 130  #: 128 + SIGINT
EXIT_BROKEN_PIPE = 141  #: 128 + SIGPIPE: stdout's reader went away (quietly: there is nobody to tell)

_PACKAGE = Path(__file__).resolve().parents[1]


class UserError(Exception):
    """A problem with an input file (track, checkpoint, dataset, directory): one line, exit 1."""


class UsageError(Exception):
    """A bad argument (a value out of range, options that conflict, an output path that cannot be
    written): one line, exit 2, like argparse's own errors."""


class EnvironmentFailure(Exception):
    """The environment failed, not the input: a package that does not import, an output that
    could not be written after the work (a full disk, a file-size limit): one line, exit 5."""


class OneLineParser(argparse.ArgumentParser):
    """argparse with its errors as one line (:class:`UsageError`, exit 2) naming the command and
    where its usage is (``--help``), instead of the usage block and the error."""

    def error(self, message):
        e = UsageError(f"{message} (see {self.prog} --help)")
        e.prog = self.prog
        raise e


class _GuardedStream:
    """A text stream whose write failures are recorded instead of raised: the work goes on and
    its files are written; :meth:`ProcessGuard.finish` reports the failure."""

    def __init__(self, stream, guard, name):
        self._stream, self._guard, self._name = stream, guard, name

    def _call(self, method, *args):
        if self._guard.stream_errors.get(self._name) is None:
            try:
                return getattr(self._stream, method)(*args)
            except OSError as e:  # a closed pipe, a full device
                self._guard.stream_errors[self._name] = e
            except ValueError:  # written after the stream was closed
                pass
        return len(args[0]) if method == "write" else None

    def write(self, text):
        return self._call("write", text)

    def writelines(self, lines):
        for line in lines:
            self.write(line)

    def flush(self):
        return self._call("flush")

    def __getattr__(self, name):  # isatty, fileno, encoding, ...
        return getattr(self._stream, name)


class _DrakeInitFilter(logging.Filter):
    """Holds back pydrake's "Could not initialize pydrake" log record (a multi-line message printed
    before its ``ImportError``): the guard reports the failure in one line."""

    def __init__(self):
        super().__init__()
        self.message = None

    def filter(self, record):
        text = record.getMessage()
        if text.startswith("Could not initialize pydrake"):
            self.message = text.split("\n")[0]
            return False
        return True


def _environment_import(e: ImportError) -> str | None:
    """The third-party module whose import failed, or None when the ImportError is the package's
    own (a bug): by the missing module's name, else by the innermost frame outside the package."""
    if e.name:
        top = e.name.split(".")[0]
        return None if top == "metampc_drake" else e.name
    tb, module = e.__traceback__, None
    while tb is not None:
        frame = tb.tb_frame
        name = frame.f_globals.get("__name__", "")
        path = Path(frame.f_code.co_filename)
        if not name.startswith(("importlib", "metampc_drake")) and _PACKAGE not in path.parents:
            module = module or name
        tb = tb.tb_next
    return module


def _one_line(text: str, limit: int = 300) -> str:
    return " ".join(str(text).split())[:limit] or "(no message)"


class ProcessGuard:
    """The process around a command (see the module docstring): ``with ProcessGuard() as guard:``
    then ``guard.status(exception, command)`` for whatever ends it and ``guard.finish(status)``."""

    def __init__(self, entry: bool = False):
        #: the process's entry (``metampc``, ``python -m metampc_drake``): once the command has ended,
        #: Ctrl-C is ignored, so that the interpreter's shutdown ends with the command's status
        self.entry = entry
        self.reported = False
        self.stream_errors = {"stdout": None, "stderr": None}
        self._previous_handler = None
        self._streams = None
        self._drake_filter = _DrakeInitFilter()

    # ------------------------------------------------------------------ set-up and tear-down
    def __enter__(self):
        # (a process started with SIGINT ignored, as a shell's background job is, keeps ignoring it)
        if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
            self._previous_handler = signal.signal(signal.SIGINT, self._on_sigint)
        self._streams = sys.stdout, sys.stderr
        for stream in self._streams:  # an ASCII locale: escape what it cannot show, never fail on it
            if (getattr(stream, "encoding", "utf-8") or "").lower().replace("-", "") != "utf8":
                try:
                    stream.reconfigure(errors="backslashreplace")
                except (AttributeError, ValueError, OSError):
                    pass
        sys.stdout = _GuardedStream(sys.stdout, self, "stdout")
        sys.stderr = _GuardedStream(sys.stderr, self, "stderr")
        logging.getLogger("drake").addFilter(self._drake_filter)
        return self

    def __exit__(self, *exc):
        logging.getLogger("drake").removeFilter(self._drake_filter)
        sys.stdout, sys.stderr = self._streams
        if self._previous_handler is not None:
            signal.signal(signal.SIGINT, signal.SIG_IGN if self.entry else self._previous_handler)
        return False

    @staticmethod
    def _on_sigint(signum, frame):
        """Ctrl-C: the temporary files being written removed, one line, exit 130 at once (see the
        module docstring; pool workers end with their parent)."""
        remove_in_flight()
        try:
            os.write(2, b"metampc: interrupted\n")
        except OSError:
            pass
        os._exit(EXIT_INTERRUPTED)

    def error(self, line: str):
        """Print one line on stderr (once: the first failure is the one reported)."""
        if not self.reported:
            self.reported = True
            print(line, file=sys.stderr)

    # ------------------------------------------------------------------ statuses
    def status(self, e: BaseException, command: str | None) -> int:
        """The exit status of the exception ``e`` that ended ``command``, its one line printed."""
        who = f"metampc {command}" if command else "metampc"
        if isinstance(e, KeyboardInterrupt):  # (a SIGINT the guard's handler did not take, or raised)
            self.error("metampc: interrupted")
            return EXIT_INTERRUPTED
        if isinstance(e, SystemExit):  # argparse's --help, or sys.exit inside a command
            return e.code if isinstance(e.code, int) else (0 if e.code is None else EXIT_INTERNAL)
        if isinstance(e, UsageError):
            self.error(f"{getattr(e, 'prog', None) or who}: error: {e}")
            return EXIT_USAGE
        if isinstance(e, UserError):
            self.error(f"metampc: error: {e}")
            return EXIT_BAD_FILE
        if isinstance(e, EnvironmentFailure):
            self.error(f"{who}: error: {e}")
            return EXIT_ENVIRONMENT
        if isinstance(e, OutputError):
            self.error(f"{who}: error: {e} (nothing was replaced; no temporary file is left)")
            return EXIT_ENVIRONMENT
        if isinstance(e, ImportError) and _environment_import(e) is not None:
            self.error(f"{who}: error: {self._import_failure(e)}")
            return EXIT_ENVIRONMENT
        if isinstance(e, Exception):
            if os.environ.get("METAMPC_DEBUG"):
                traceback.print_exception(e, file=sys.stderr)
            self.error(f"{who}: unexpected error {type(e).__name__}: {_one_line(e)} "
                       "(a bug, please report it; METAMPC_DEBUG=1 shows the traceback)")
            return EXIT_INTERNAL
        raise e  # pragma: no cover  (GeneratorExit and the like: not ours to turn into a status)

    def _import_failure(self, e: ImportError) -> str:
        module = _environment_import(e)
        cause = e.__cause__ or e.__context__
        why = self._drake_filter.message or (f"{type(cause).__name__}: {cause}" if cause is not None else str(e))
        text = f"the environment cannot import {module}: {_one_line(why, 200)}"
        if isinstance(cause, UnicodeError) or "codec can't decode" in why:
            text += " (Python runs with the locale's ASCII encoding: set PYTHONUTF8=1 or LC_ALL=C.UTF-8)"
        else:
            text += " (install the package's dependencies: pip install -e .)"
        return text

    def finish(self, status: int) -> int:
        """Flush stdout; the final status, with a failure of stdout reported (its files are
        already written): a broken pipe 141 quietly, another failure one line and 5."""
        try:
            sys.stdout.flush()
        except Exception:  # pragma: no cover  (the guarded stream records it)
            pass
        failure = self.stream_errors["stdout"]
        if failure is None:
            return status
        real = self._streams[0]
        try:  # the interpreter flushes stdout again at exit: let that one write to /dev/null
            if real is sys.__stdout__ and real.fileno() == 1:
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, 1)
                os.close(devnull)
        except (OSError, ValueError, AttributeError):
            pass
        if status != EXIT_OK:
            return status  # what the command itself says comes first (a failure was reported already)
        if isinstance(failure, BrokenPipeError) or failure.errno == errno.EPIPE:
            return EXIT_BROKEN_PIPE
        self.error(f"metampc: error: cannot write to stdout: {failure.strerror or failure} "
                   "(the command's files were written)")
        return EXIT_ENVIRONMENT
