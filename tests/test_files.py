"""Atomic writes: the old file survives a failed write, and the umask is respected."""

from __future__ import annotations

import os
import stat

import pytest

from occjax.files import append_json_line, atomic_write_bytes, atomic_write_json


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_atomic_writes_respect_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        atomic_write_bytes(tmp_path / "a.bin", b"x")
        atomic_write_json(tmp_path / "b.json", {"k": 1})
        append_json_line(tmp_path / "c.jsonl", {"k": 1})
    finally:
        os.umask(old)
    for name in ("a.bin", "b.json", "c.jsonl"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode, name


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "f.json"
    atomic_write_json(path, {"v": 1})

    def crash(src, dst):  # the rename fails (disk full, kill...): the old file must survive
        raise OSError("simulated")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="simulated"):
        atomic_write_json(path, {"v": 2})
    monkeypatch.undo()
    assert '"v": 1' in path.read_text()
    assert [p.name for p in tmp_path.iterdir()] == ["f.json"]
