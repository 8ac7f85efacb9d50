"""The one error path of the command-line programs (``abs-hil``, ``abs-ecu``, ``abs-vehicle``).

An error a user can cause ends in one line on stderr, ``PROG: error: WHAT``, naming the file or option, the field
and what was expected, and an exit code: 2 for bad input (a file, an option, a field), 1 for the environment (a
full disk, a bus or a process that failed). ``--debug`` or ``ABS_HIL_DEBUG=1`` lets the exception through with
its traceback instead. An exception nobody planned for (a bug) is one line too, saying how to get the traceback.
"""

from __future__ import annotations

import errno
import os
import sys
from collections.abc import Callable

from ecu.errors import AbsHilError

#: Environment variable: ``1`` (or any value but ``0`` / empty) shows the traceback of an error.
ENV_DEBUG = "ABS_HIL_DEBUG"
EXIT_BAD_INPUT = 2
EXIT_ENVIRONMENT = 1
EXIT_INTERRUPTED = 130

#: OSError numbers that mean the path the user gave is wrong (bad input), not that the machine failed.
_BAD_PATH_ERRNOS = frozenset({errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.EACCES, errno.EPERM, errno.EROFS,
                              errno.EEXIST, errno.ENAMETOOLONG, errno.ELOOP})


class UsageError(AbsHilError, ValueError):
    """Bad input found by a command before it ran anything: the message names the option or file."""


class OutDirBusy(AbsHilError, RuntimeError):
    """The output folder is in use by another run (its lock file names the process)."""


def debug_requested(flag: bool = False) -> bool:
    """``--debug`` given, or ``$ABS_HIL_DEBUG`` set to anything but ``0`` / empty."""
    return flag or os.environ.get(ENV_DEBUG, "").strip() not in ("", "0")


def one_line(text: str) -> str:
    """``text`` with its lines joined by ``; `` (a message from a child process may span several)."""
    return "; ".join(part.strip() for part in str(text).splitlines() if part.strip())


def classify(exc: BaseException) -> tuple[int, str]:
    """(exit code, one-line message) for ``exc``."""
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED, "interrupted"
    if isinstance(exc, OSError) and not isinstance(exc, AbsHilError):
        what = exc.strerror or str(exc)
        where = exc.filename if exc.filename is not None else ""
        if exc.filename2 is not None:
            where = f"{where} -> {exc.filename2}"
        msg = f"{where}: {what}" if where else what
        if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
            return EXIT_ENVIRONMENT, f"{msg} (no room to write the outputs)"
        return (EXIT_BAD_INPUT if exc.errno in _BAD_PATH_ERRNOS else EXIT_ENVIRONMENT), msg
    if isinstance(exc, AbsHilError):
        code = EXIT_BAD_INPUT if isinstance(exc, (ValueError, FileNotFoundError)) else EXIT_ENVIRONMENT
        from ecu.comms.dbc import DbcError

        if isinstance(exc, DbcError):
            code = EXIT_BAD_INPUT  # the CAN database is a file the user chose ($ABS_DBC)
        return code, one_line(str(exc))
    if isinstance(exc, ValueError):
        return EXIT_BAD_INPUT, one_line(str(exc))
    return EXIT_ENVIRONMENT, (f"internal error: {type(exc).__name__}: {one_line(str(exc))} (--debug or "
                              f"{ENV_DEBUG}=1 shows the traceback)")


def run_guarded(prog: str, func: Callable[[], int], debug: bool = False) -> int:
    """``func()``'s exit code; an exception becomes one line on stderr and its exit code (see module doc),
    unless debugging is requested."""
    if debug_requested(debug):
        return func()
    try:
        return func()
    except SystemExit:
        raise
    except BaseException as exc:  # noqa: BLE001 - the one place every CLI error ends up
        code, msg = classify(exc)
        print(f"{prog}: error: {msg}" if code != EXIT_INTERRUPTED else f"{prog}: {msg}", file=sys.stderr,
              flush=True)
        return code
