"""The compiled-program cache of the command line (``occjax.train.enable_compile_cache``): a
damaged entry is replaced, and a copied cache folder serves the same programs.

Each run is a fresh process, as each command-line run is (JAX opens its cache once per process):
it enables the cache of ``<cache_dir>/jax_cache`` as the command line does and compiles one
program, counting JAX's own cache events (``jax.monitoring``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from jax._src.compilation_cache import compress_executable

from occjax import train

RUN = textwrap.dedent(
    """
    import sys
    import jax
    import jax.numpy as jnp
    import numpy as np
    from ml_collections import ConfigDict
    from occjax import train

    events = []
    jax.monitoring.register_event_listener(lambda event, **kwargs: events.append(event))
    train.enable_compile_cache(ConfigDict({"data": {"cache_dir": sys.argv[1],
                                                    "compile_cache": True}}))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # a small program
    x = np.arange(8, dtype=np.float32)
    for _ in range(2):  # the second time from the cache folder, as a later run reads it
        jax.clear_caches()
        y = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) * 3.0))(x)
        np.testing.assert_allclose(np.asarray(y), np.cumsum(np.sin(x) * 3.0), rtol=1e-5)
    print("hits", events.count("/jax/compilation_cache/cache_hits"),
          "writes", events.count("/jax/compilation_cache/cache_misses"))
    """
)


def _run(cache_dir: Path) -> tuple[str, str]:
    """(the counts line, stderr) of one run with ``data.cache_dir=cache_dir``."""
    proc = subprocess.run([sys.executable, "-c", RUN, str(cache_dir)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip().splitlines()[-1], proc.stderr


def _entries(cache_dir: Path) -> list[Path]:
    return sorted((cache_dir / "jax_cache").glob("*-cache"))


def _program(entry: Path) -> bytes:
    """The serialized program of a cache entry: decompressed, less its 4-byte compile time."""
    from jax._src.compilation_cache import decompress_executable

    return decompress_executable(entry.read_bytes())[4:]


def _fill(folder: Path) -> Path:
    """``folder`` after one run: the program compiled, written, then read back; its entry."""
    counts, err = _run(folder)
    assert counts == "hits 1 writes 1", err
    [entry] = _entries(folder)
    return entry


def test_a_truncated_compile_cache_entry_is_replaced_and_then_read_cleanly(tmp_path):
    """An entry cut short (as a full disk leaves it) is removed with one warning naming it, the
    program compiles again, its entry is rewritten and read back without a word. (JAX alone
    warns on every read and never rewrites an entry whose file exists.)"""
    entry = _fill(tmp_path)
    size = entry.stat().st_size
    with open(entry, "r+b") as f:
        f.truncate(size // 2)
    old = time.time() - 60  # left by an earlier run
    os.utime(entry, (old, old))

    counts, err = _run(tmp_path)
    assert [line for line in err.splitlines() if "cache" in line] == [
        "warning: removed 1 damaged compiled-program cache entry (not decompressing, e.g. cut "
        f"short by a full disk; compiled again and rewritten on use): {entry}"
    ], err  # and none of JAX's "Error reading persistent compilation cache entry" warnings
    assert counts == "hits 1 writes 1", err
    # rewritten whole: it decompresses again (its bytes may differ from the first entry's: it
    # holds the compile time, and XLA's serialized program is not byte-for-byte reproducible)
    assert _entries(tmp_path) == [entry] and len(_program(entry)) > size // 2


def test_a_copied_cache_folder_serves_the_same_programs(tmp_path):
    """The cache keys do not depend on where the folder is: a copy of ``data/`` under another
    path compiles nothing again (JAX's default puts a path inside the folder in every key)."""
    entry = _fill(tmp_path / "data")
    shutil.copytree(tmp_path / "data", tmp_path / "elsewhere" / "data")
    counts, err = _run(tmp_path / "elsewhere" / "data")
    assert counts == "hits 2 writes 0", err
    assert "cache" not in err, err
    assert [p.name for p in _entries(tmp_path / "elsewhere" / "data")] == [entry.name]


def test_only_entries_that_do_not_decompress_and_are_not_being_written_are_removed(
    tmp_path, capsys
):
    """An intact entry, a damaged one written a moment ago (another process may be writing it)
    and files that are not entries stay; an older damaged entry goes with its access-time file
    (the one JAX keeps when the cache has a size limit)."""
    folder = tmp_path / "jax_cache"
    folder.mkdir()
    entry = compress_executable(b"\x00\x00\x00\x02" + bytes(range(256)) * 64)  # JAX's format
    intact, damaged, fresh = (folder / f"jit_{n}-{n * 8}-cache" for n in "abc")
    intact.write_bytes(entry)
    damaged.write_bytes(entry[: len(entry) // 2])
    fresh.write_bytes(entry[:10])
    atime = folder / "jit_b-bbbbbbbb-atime"
    atime.write_bytes(b"\x00" * 8)
    lock = folder / ".lockfile"
    lock.write_bytes(b"")
    old = time.time() - 60
    for p in (intact, damaged, atime):
        os.utime(p, (old, old))

    assert train.remove_damaged_compile_cache_entries(folder) == [damaged]
    assert sorted(folder.iterdir()) == sorted([intact, fresh, lock])
    assert capsys.readouterr().err == (
        "warning: removed 1 damaged compiled-program cache entry (not decompressing, e.g. cut "
        f"short by a full disk; compiled again and rewritten on use): {damaged}\n"
    )
    os.utime(fresh, (old, old))  # the next run, once the writer would long have finished
    assert train.remove_damaged_compile_cache_entries(folder) == [fresh]
    assert sorted(folder.iterdir()) == sorted([intact, lock])
    assert train.remove_damaged_compile_cache_entries(tmp_path / "absent") == []
