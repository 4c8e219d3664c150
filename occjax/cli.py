"""One error path for every entry point (``python -m occjax.<tool>``).

:func:`entry_point` wraps a tool's ``main(argv) -> int``: an error a user can act on is one
line ``error: ...`` on stderr naming the file or config field, never a traceback, and the exit
status says what happened:

* 0: done; 1: an error of the data, a file or the run (:data:`EXIT_ERROR`);
* 2: a bad config, override or argument (``ConfigError``, :class:`UsageError`;
  :data:`EXIT_CONFIG`);
* 130: interrupted (Ctrl-C): ``interrupted; run the same command to resume``
  (:data:`EXIT_INTERRUPTED`). Whatever finished is kept (every write is atomic, every epoch
  checkpointed), so the same command continues.
"""

from __future__ import annotations

import errno
import functools
import os
import signal
import sys
from collections.abc import Callable, Sequence

from occjax._startup import EXIT_INTERRUPTED, INTERRUPTED, disarm
from occjax.config import ConfigError

EXIT_ERROR = 1
EXIT_CONFIG = 2

class UsageError(ValueError):
    """Command-line arguments that do not go together; exit status 2."""


# errors that mean "the disk (or the file-size limit) is full"
_FULL = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def error_message(err: BaseException) -> str:
    """The one-line message of an error (an OSError by its path and reason)."""
    if isinstance(err, OSError) and err.filename is not None:
        reason = err.strerror or str(err)
        if err.errno in _FULL:
            reason += " (the disk or the file-size limit is full; free space and rerun)"
        target = f" -> {err.filename2}" if err.filename2 else ""
        return f"{err.filename}{target}: {reason}"
    text = str(err) or type(err).__name__
    return " ".join(text.split("\n")[:1]) if isinstance(err, OSError) else text


def report(err: BaseException) -> int:
    """Prints ``error: ...`` for ``err``; its exit status."""
    print(f"error: {error_message(err)}", file=sys.stderr, flush=True)
    return EXIT_CONFIG if isinstance(err, (ConfigError, UsageError)) else EXIT_ERROR


def interrupted() -> int:
    """Prints the one interrupt line; exit status 130."""
    print(f"\n{INTERRUPTED}", file=sys.stderr, flush=True)
    return EXIT_INTERRUPTED


def entry_point(main: Callable[[Sequence[str] | None], int | None]) -> Callable:
    """``main`` with the errors users meet turned into one ``error: ...`` line and the exit
    status of the module docstring (``main`` returning None means 0)."""

    @functools.wraps(main)
    def wrapped(argv: Sequence[str] | None = None) -> int:
        disarm()  # from here a Ctrl-C is a KeyboardInterrupt the tool handles
        try:
            return int(main(argv) or 0)
        except KeyboardInterrupt:
            return interrupted()
        except (OSError, ValueError, RuntimeError, FloatingPointError, ImportError,
                EOFError) as err:  # ConfigError, KittiFormatError, JSON errors are ValueErrors
            return report(err)

    return wrapped


# A parent that starts occjax tools as children (the sweep) names itself here: see end_with_parent.
END_WITH_PARENT = "OCCJAX_END_WITH_PID"


def end_with_parent() -> None:
    """When ``$OCCJAX_END_WITH_PID`` names this process's parent, Linux sends this process
    SIGINT (handled as Ctrl-C: the epoch's checkpoint is kept, exit 130) once that parent ends,
    even by SIGKILL, so a sweep's training runs never outlive it (a SIGINT ignored since this
    process started is handled again for that). The variable is removed so
    that this process's own children do not inherit it. Where ``prctl`` is not available (not
    Linux) nothing is armed."""
    pid = os.environ.pop(END_WITH_PARENT, None)
    if not pid or not sys.platform.startswith("linux"):
        return
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        # inherited from a parent started in the background (nohup, `cmd &` in a script, some CI
        # runners): an ignored parent-death SIGINT would leave this run training on alone
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        armed = libc.prctl(1, int(signal.SIGINT), 0, 0, 0) == 0  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if armed and os.getppid() != int(pid):  # the parent ended before prctl took hold
        os.kill(os.getpid(), signal.SIGINT)


def run(main: Callable[[Sequence[str] | None], int]) -> None:
    """``sys.exit(main())``, with a Ctrl-C that lands outside ``main`` (at start-up or exit)
    reported the same way. An interrupted process ends at once (``os._exit`` after flushing):
    the interpreter's teardown while XLA threads are still compiling or running can crash
    (SIGSEGV, exit 139) instead of exiting 130; everything of the run is already on disk."""
    try:
        end_with_parent()
        code = main()
    except KeyboardInterrupt:
        code = interrupted()
    if code == EXIT_INTERRUPTED:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)
