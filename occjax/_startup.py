"""A Ctrl-C while ``python -m occjax.<tool>`` is still importing (JAX takes seconds) ends the
process with the one interrupt line of every tool, not a traceback.

``occjax/__init__`` arms it only when Python is locating a ``-m`` module (``sys.argv[0]`` is
``"-m"`` then), so an ``import occjax`` in a user's program changes nothing. ``occjax.cli``
disarms it when the tool's ``main`` starts; from then on Ctrl-C is a KeyboardInterrupt that the
tool handles (checkpoints kept, exit 130).
"""

from __future__ import annotations

import os
import signal
import sys

INTERRUPTED = "interrupted; run the same command to resume"
EXIT_INTERRUPTED = 130


def _interrupted(signum, frame) -> None:  # noqa: ARG001 (a signal handler's signature)
    # nothing of a run exists yet while importing: end at once
    sys.stderr.write(f"\n{INTERRUPTED}\n")
    sys.stderr.flush()
    os._exit(EXIT_INTERRUPTED)


def interrupt_while_importing() -> None:
    """SIGINT ends the process with exit 130 and the one interrupt line (until disarmed)."""
    signal.signal(signal.SIGINT, _interrupted)


def disarm() -> None:
    """Ctrl-C raises KeyboardInterrupt again (where this handler was armed)."""
    if signal.getsignal(signal.SIGINT) is _interrupted:
        signal.signal(signal.SIGINT, signal.default_int_handler)
