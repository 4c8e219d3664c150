"""Atomic file writes: a reader never sees half a file, and a crash never loses the old one."""

from __future__ import annotations

import json
import os
import tempfile
import threading
from pathlib import Path
from typing import Any

_UMASK_LOCK = threading.Lock()


def _file_mode() -> int:
    """The mode a plain ``open(path, 'w')`` would give a new file: 0o666 less the umask."""
    with _UMASK_LOCK:  # reading the umask means setting it; keep other threads out meanwhile
        mask = os.umask(0o022)
        os.umask(mask)
    return 0o666 & ~mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Writes ``data`` to a temporary file beside ``path``, fsyncs it, renames it over ``path``.
    The file gets the mode an ordinary write would (the umask is respected)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, _file_mode())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int = 2) -> None:
    """Writes ``obj`` as JSON (sorted keys), atomically."""
    atomic_write_bytes(path, (json.dumps(obj, indent=indent, sort_keys=True) + "\n").encode())


def append_json_line(path: str | os.PathLike, obj: Any) -> None:
    """Appends one JSON object as a line (metrics logs); flushed and fsynced before returning."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(obj, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


def check_writable_folder(folder: str | os.PathLike) -> Path:
    """Makes ``folder`` (and its parents) if needed and checks a file can be created in it,
    before any long work whose output goes there; OSError naming the folder otherwise."""
    path = Path(folder)
    path.mkdir(parents=True, exist_ok=True)
    try:
        fd, probe = tempfile.mkstemp(prefix=".occjax-write-check.", dir=path)
    except OSError as err:
        raise OSError(err.errno, f"cannot write into this folder ({err.strerror})",
                      str(path)) from None
    os.close(fd)
    os.unlink(probe)
    return path
