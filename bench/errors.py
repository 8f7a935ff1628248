"""The one error root of the harness, caught once in the CLI (bench.cli).

Every error a user can cause or must act on derives from ``BenchError`` and carries its exit code
and a one-line message. Library code raises them; only ``bench.cli`` prints them (one line on
stderr) and turns them into the exit code. Anything else that escapes is a bug and keeps its
traceback.

* ``UsageError`` (exit 2): bad input; nothing was written or overwritten.
* ``RunConflict`` (exit 2): a run folder holds something else, or is in use.
* ``ExecutorUnavailable`` (exit 2): the executor cannot start (no Ray, a dead cluster).
* ``DiskFull`` (exit 1): the disk filled up mid-run; what finished is kept, the run resumes once
  space is free.
* ``Interrupted`` (exit 130 for SIGINT, 143 for SIGTERM, 129 for SIGHUP): a signal stopped the run;
  what finished is kept and the manifest says "interrupted".
"""

from __future__ import annotations

import errno
import signal


class BenchError(Exception):
    """Root of every error the CLI reports as one line. ``exit_code`` is the process exit code."""

    exit_code = 2

    def __init__(self, message: str, exit_code: int | None = None) -> None:
        super().__init__(" ".join(str(message).split("\n")[0].split()) if message else "")
        if exit_code is not None:
            self.exit_code = exit_code


class UsageError(BenchError):
    """Bad input: the message is one line for the user; exit code 2."""


class RunConflict(UsageError):
    """The run folder holds something else (a different run, files that are not a run), or another
    process works in it."""


class ExecutorUnavailable(UsageError):
    """The executor cannot start (Ray missing, a cluster that does not answer)."""


class DiskFull(BenchError):
    """No space left (or quota exceeded) while writing the run folder; exit code 1."""

    exit_code = 1


class Interrupted(BenchError):
    """A signal (SIGINT, SIGTERM, SIGHUP) stopped the work; exit code 128 + the signal number."""

    def __init__(self, signum: int, message: str = "") -> None:
        self.signum = signum
        name = signal.Signals(signum).name
        super().__init__(message or f"interrupted by {name}", 128 + signum)


#: errno values that mean "the disk is full" (ENOSPC, EDQUOT).
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)})


def is_disk_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS


def one_line(exc: BaseException) -> str:
    """``Type: message`` of an exception, first line only (for failed-trial reasons)."""
    if isinstance(exc, SystemExit):  # a plugin calling sys.exit: say so, not just the code
        return f"SystemExit: sys.exit({exc.code!r}) was called"
    text = f"{type(exc).__name__}: {exc}"
    return text.splitlines()[0] if text else type(exc).__name__
