"""Frame-level train/validation splits, and KITTI ``ImageSets``-style split files.

Objects of one frame share its scan (and often occlude each other), so a split is always made over
frames: no frame contributes objects to both sides.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from occjax.data.kitti import KittiFormatError
from occjax.files import atomic_write_bytes


def split_frames(
    frame_ids: Sequence[str], val_fraction: float, seed: int
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Random frame-level split. Returns (train_ids, val_ids), each sorted.

    The split depends only on the set of ids, the fraction and the seed, not on their order.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    ids = sorted(set(frame_ids))
    if len(ids) != len(frame_ids):
        raise ValueError("frame_ids contains duplicates")
    order = np.random.default_rng(seed).permutation(len(ids))
    n_val = int(round(val_fraction * len(ids)))
    if val_fraction > 0 and len(ids) >= 2:
        n_val = min(max(n_val, 1), len(ids) - 1)
    val = {ids[i] for i in order[:n_val]}
    return tuple(i for i in ids if i not in val), tuple(i for i in ids if i in val)


def read_split_file(path: str | os.PathLike) -> tuple[str, ...]:
    """Reads a split file: one frame id per line (KITTI ``ImageSets/train.txt`` style).

    Ids are normalised to 6 digits. A line that is not a non-negative integer, or a repeated id,
    raises KittiFormatError naming the file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise KittiFormatError(path, "split file not found")
    ids, seen = [], {}
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        token = line.strip()
        if not token:
            continue
        if not token.isdigit():
            raise KittiFormatError(path, f"expected a frame id, got {token!r}", line=line_no)
        frame_id = f"{int(token):06d}"
        if frame_id in seen:
            raise KittiFormatError(
                path, f"frame {frame_id} repeated (first on line {seen[frame_id]})", line=line_no
            )
        seen[frame_id] = line_no
        ids.append(frame_id)
    return tuple(ids)


def read_split_files(sets: str | os.PathLike, names: Sequence[str],
                     available: Sequence[str]) -> dict[str, tuple[str, ...]]:
    """``{name: ids}`` of ``sets/<name>.txt`` for each name; KittiFormatError naming the file
    and line of a frame that is not among ``available`` (the frames with a scan)."""
    have = set(available)
    out = {}
    for name in names:
        path = Path(sets) / f"{name}.txt"
        ids = read_split_file(path)
        missing = [i for i in ids if i not in have]
        if missing:
            line = next(n for n, t in enumerate(path.read_text().splitlines(), start=1)
                        if t.strip().isdigit() and f"{int(t.strip()):06d}" == missing[0])
            raise KittiFormatError(path, f"{len(missing)} listed frame(s) have no velodyne scan, "
                                   f"first {missing[0]}", line=line)
        out[name] = ids
    return out


def unused_split_files(sets: str | os.PathLike) -> str | None:
    """A warning when ``sets`` holds split files that are not used: ``train.txt`` without
    ``val.txt`` (or ``test.txt`` without both), which the splits then ignore."""
    sets = Path(sets)
    present = [n for n in ("train", "val", "test") if (sets / f"{n}.txt").is_file()]
    if not present or set(present) in ({"train", "val"}, {"train", "val", "test"}):
        return None
    return (f"warning: {sets} holds only {', '.join(p + '.txt' for p in present)}: ignored (used "
            "are train.txt with val.txt, the test split, and optionally test.txt); the splits are "
            "drawn from all frames by data.test_fraction and data.val_fraction")


def write_split_file(path: str | os.PathLike, frame_ids: Sequence[str]) -> None:
    """Writes one id per line, atomically."""
    atomic_write_bytes(Path(path), "".join(f"{i}\n" for i in frame_ids).encode())
