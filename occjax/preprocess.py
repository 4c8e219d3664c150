"""The preprocessing cache: :func:`occjax.frame.process_frame` of every frame, once, on disk.

``<cache_dir>/<key>/`` where ``key`` hashes the data root's path, the split, every per-frame
setting (:class:`occjax.frame.FrameSettings`) and :data:`CACHE_VERSION`; one
``frames/<frame_id>.npz`` per frame, written atomically, so an interrupted run keeps its finished
frames and a rerun computes only the missing ones. Each frame file stores a fingerprint of its
input files (a BLAKE2b hash of the scan's, label's and calibration's bytes): a frame whose
inputs changed in any byte is recomputed. The samples of every input mode are stored
(``occjax.frame.SAMPLE_MODES``) and class ids are not (the KITTI type is), so every config with
the same geometry settings (7 or 5 classes, any ``input``) shares one cache.

Several processes may fill one cache folder at once (``shard=(index, count)``): each computes
its share of the missing frames; files are written atomically, so a reader never sees half one.

Per object (arrays concatenated over frames by :func:`preprocess_frames`): the fields of
``process_frame`` plus frame_id (M,) str and class_id (M,) int32 (for the requested class count;
IGNORED objects are left out).

With box noise (``box_noise``: ``occjax.data.boxes.BoxNoise``, not zero) every frame's boxes are
perturbed before ``process_frame`` (``perturb_frame``: one fixed draw per object from the seed
and the frame), and the noise and its seed are part of the cache key.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import closing
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm.auto import tqdm

from occjax.data.boxes import BoxNoise, perturb_frame
from occjax.data.classes import IGNORED, class_index
from occjax.data.kitti import Frame, frame_paths, load_frame
from occjax.files import atomic_write_bytes, atomic_write_json
from occjax.frame import SAMPLE_MODES, FrameSettings, process_frame

# Part of the cache key: raised whenever the code computes other arrays for some frame under the
# same settings, so a cache written by other code is never read (it has another key).
CACHE_VERSION = 6
PER_OBJECT = (
    "type",
    "occluded",
    "truncated",
    "index",
    "box",
    "n_points",
    "n_obstacle",
    "n_self",
    "overflow",
    *(f"{kind}_{mode}" for mode in SAMPLE_MODES for kind in ("points", "mask")),
)


def cache_key(root: str | os.PathLike, split: str, settings: FrameSettings,
              box_noise: tuple[BoxNoise, int] | None = None) -> str:
    """16 hex digits of sha256 over the root's path, the split, the settings and the version
    (and the box noise with its seed, where there is one)."""
    key = {
        "v": CACHE_VERSION,
        "root": str(Path(root).resolve()),
        "split": split,
        "settings": settings.to_json(),
    }
    if box_noise is not None:
        key["box_noise"] = [*box_noise[0], int(box_noise[1])]
    blob = json.dumps(key, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def frame_fingerprint(root: str | os.PathLike, split: str, frame_id: str) -> str:
    """BLAKE2b (16 bytes) of the frame's scan, label and calibration file contents."""
    h = hashlib.blake2b(digest_size=16)
    for key, path in sorted(frame_paths(root, split, frame_id).items()):
        if Path(path).is_file():
            h.update(key.encode())
            with open(path, "rb") as f:
                for chunk in iter(lambda f=f: f.read(1 << 20), b""):
                    h.update(chunk)
    return h.hexdigest()


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def _load_npz(path: Path) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
        return None  # unreadable (e.g. truncated by a crash): recomputed


def cache_folder(root, split: str, settings: FrameSettings, cache_dir,
                 box_noise: tuple[BoxNoise, int] | None = None) -> Path:
    """The cache folder of (root, split, settings[, (box noise, seed)]) under ``cache_dir``,
    with its settings.json."""
    box_noise = None if box_noise is None or box_noise[0].is_zero else box_noise
    folder = Path(cache_dir) / cache_key(root, split, settings, box_noise)
    (folder / "frames").mkdir(parents=True, exist_ok=True)
    if not (folder / "settings.json").is_file():
        atomic_write_json(
            folder / "settings.json",
            {
                "root": str(Path(root).resolve()),
                "split": split,
                "settings": settings.to_json(),
                "version": CACHE_VERSION,
                **({} if box_noise is None else {"box_noise": [*box_noise[0], box_noise[1]]}),
            },
        )
    return folder


class FrameFiles(NamedTuple):
    """The file work of one frame before its computation (:func:`read_frame`).

    fingerprint: of its input files. arrays: its cached arrays where they are valid, else None.
    frame: the loaded ``Frame`` where they are not (to compute), else None.
    """

    fingerprint: str
    arrays: dict[str, np.ndarray] | None
    frame: Frame | None


def read_frame(folder: Path, root, split: str, frame_id: str) -> FrameFiles:
    """Fingerprint the frame's files, read its cache file, and load the frame if the cache does
    not hold it (valid: the fingerprint matches the input files and every field is there)."""
    path = folder / "frames" / f"{frame_id}.npz"
    fp = frame_fingerprint(root, split, frame_id)
    arrays = _load_npz(path) if path.is_file() else None
    if (
        arrays is not None
        and str(arrays.get("fingerprint")) == fp
        and set(PER_OBJECT) <= set(arrays)
    ):
        return FrameFiles(fp, arrays, None)
    return FrameFiles(fp, None, load_frame(root, frame_id, split))


def read_ahead(folder: Path, root, split: str, frame_ids: Sequence[str]
               ) -> Iterator[tuple[str, FrameFiles]]:
    """(frame_id, :func:`read_frame`) of each frame in order, the next frame read in a thread
    while the caller works on the current one (an error of a frame's files is raised at that
    frame). Close it (``contextlib.closing``) to stop early: the read under way is waited for."""
    ids = list(frame_ids)
    with ThreadPoolExecutor(1) as reader:
        ahead = reader.submit(read_frame, folder, root, split, ids[0]) if ids else None
        for i, frame_id in enumerate(ids):
            files = ahead.result()
            if i + 1 < len(ids):
                ahead = reader.submit(read_frame, folder, root, split, ids[i + 1])
            yield frame_id, files


def cached_frame(
    folder: Path,
    root,
    split: str,
    frame_id: str,
    settings: FrameSettings,
    files: FrameFiles | None = None,
    write: Callable[[Path, dict[str, np.ndarray]], None] | None = None,
    box_noise: tuple[BoxNoise, int] | None = None,
) -> tuple[dict[str, np.ndarray], bool]:
    """(arrays of one frame, whether they were computed now): read from ``folder`` when its
    fingerprint matches the input files, else computed and written.

    ``files``: the frame's :func:`read_frame`, where the caller read it ahead; ``write(path,
    arrays)``: how the computed arrays are written (default: atomically, now); ``box_noise``:
    (noise, seed) of ``perturb_frame``, applied before ``process_frame``."""
    files = read_frame(folder, root, split, frame_id) if files is None else files
    if files.arrays is not None:
        return files.arrays, False
    frame = files.frame if box_noise is None else perturb_frame(files.frame, *box_noise)
    arrays = process_frame(frame, settings)
    arrays["fingerprint"] = np.array(files.fingerprint)
    (_save_npz if write is None else write)(folder / "frames" / f"{frame_id}.npz", arrays)
    return arrays, True


def preprocess_frames(
    root: str | os.PathLike,
    frame_ids: Sequence[str],
    settings: FrameSettings,
    *,
    cache_dir: str | os.PathLike,
    split: str = "training",
    num_classes: int = 7,
    person_sitting: str = "drop",
    shard: tuple[int, int] = (0, 1),
    progress: bool = True,
    desc: str = "preprocess",
    box_noise: tuple[BoxNoise, int] | None = None,
) -> dict[str, np.ndarray]:
    """Per-object arrays of ``frame_ids`` (see the module docstring), computed once and cached.

    Objects whose class is IGNORED for ``num_classes`` / ``person_sitting`` are left out.
    ``shard=(i, n)``: only frames ``frame_ids[i::n]`` are computed and returned (multi-process
    preprocessing; every process passes the same ``frame_ids``). The counts of frames computed
    and read are left in ``preprocess_frames.last_stats``. ``box_noise``: (noise, seed), every
    box perturbed first (module docstring).
    """
    index, count = shard
    if not 0 <= index < count:
        raise ValueError(f"shard {shard}: need 0 <= index < count")
    box_noise = None if box_noise is None or box_noise[0].is_zero else box_noise
    folder = cache_folder(root, split, settings, cache_dir, box_noise)
    parts, computed = [], 0
    mine = list(frame_ids)[index::count]
    # The file work runs beside the computation: a reader thread fingerprints and loads the next
    # frame (read_ahead), a writer thread writes the previous one (one write at a time, each
    # atomic). On exit, even by an error, every write begun is finished (nothing computed is
    # lost); an error of a frame's files is raised at that frame, one of its write at the next
    # write or the end.
    with closing(read_ahead(folder, root, split, mine)) as frames, \
            ThreadPoolExecutor(1) as writer:
        last_write = None

        def write(path, arrays):
            nonlocal last_write
            if last_write is not None:
                last_write.result()
            last_write = writer.submit(_save_npz, path, dict(arrays))

        for frame_id, files in tqdm(frames, total=len(mine), desc=desc, unit="frame",
                                    disable=not progress):
            arrays, fresh = cached_frame(folder, root, split, frame_id, settings, files, write,
                                         box_noise)
            computed += fresh
            arrays["frame_id"] = np.full(arrays["index"].shape, frame_id, dtype="U16")
            parts.append(arrays)
        if last_write is not None:
            last_write.result()
    preprocess_frames.last_stats = {
        "computed": computed,
        "cached": len(mine) - computed,
        "folder": str(folder),
    }
    return concat_frames(parts, settings.num_points, num_classes, person_sitting)


preprocess_frames.last_stats = {}


def concat_frames(
    parts: Sequence[dict], num_points: int, num_classes: int, person_sitting: str
) -> dict[str, np.ndarray]:
    """Frames' arrays concatenated per object, IGNORED classes left out, class_id added."""
    if not parts:
        raise ValueError("no frames to preprocess")
    keys = (*PER_OBJECT, "frame_id")
    out = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    if out["points_occ"].shape[1:] != (num_points, 4):
        raise ValueError(
            f"cached points have shape {out['points_occ'].shape}, expected (M, {num_points}, 4)"
        )
    class_id = np.array(
        [class_index(t, num_classes, person_sitting) for t in out["type"]], np.int32
    ).reshape(-1)
    keep = class_id != IGNORED
    out = {k: v[keep] for k, v in out.items()}
    out["class_id"] = class_id[keep]
    return out
