"""A KITTI object root: where it is, which frames it holds, and each labelled object as a sample.

The object cloud of a labelled object is the scan's points inside its 3D box; every other point of
the scan is the obstacle cloud (which may occlude it). ``pad_scan`` / ``pad_boxes`` put a frame on
the device padded to bucketed shapes, for the jitted ground and occlusion functions.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from tqdm.auto import tqdm

from occjax.data.boxes import labels_to_boxes, points_in_boxes
from occjax.data.classes import IGNORED, class_index
from occjax.data.kitti import (
    Frame,
    KittiFormatError,
    frame_paths,
    read_calib,
    read_labels,
)

DEFAULT_KITTI_DIR = Path("data/kitti")


def find_kitti_root(explicit: str | os.PathLike | None = None) -> Path | None:
    """The KITTI object root to use: ``explicit``, else ``$KITTI_ROOT``, else ``data/kitti``.

    Returns None when none is given and ``data/kitti`` does not exist. A root that is given
    (argument or environment) but lacks ``training/velodyne`` raises KittiFormatError.
    """
    for source, value in (("argument", explicit), ("KITTI_ROOT", os.environ.get("KITTI_ROOT"))):
        if value:
            root = Path(value)
            if not (root / "training" / "velodyne").is_dir():
                raise KittiFormatError(root, f"KITTI root from {source} has no training/velodyne/")
            return root
    if (DEFAULT_KITTI_DIR / "training" / "velodyne").is_dir():
        return DEFAULT_KITTI_DIR
    return None


def list_frames(root: str | os.PathLike, split: str = "training") -> tuple[str, ...]:
    """Sorted ids (6 digits in KITTI) of the frames with a velodyne scan under ``root/split``.

    Only ``<digits>.bin`` files count: hidden files, macOS resource forks (``._000001.bin``) and
    any other name are skipped.
    """
    velodyne = Path(root) / split / "velodyne"
    if not velodyne.is_dir():
        raise KittiFormatError(velodyne, "velodyne directory not found")
    return tuple(
        sorted(
            p.stem
            for p in velodyne.glob("*.bin")
            if p.stem.isascii() and p.stem.isdigit() and p.is_file()
        )
    )


@dataclasses.dataclass(frozen=True)
class ObjectRecord:
    """One labelled object of a frame (no points; cheap to keep for a whole dataset).

    ``index`` is the object's position among the frame's non-DontCare labels; ``class_id`` is
    IGNORED (-1) for objects that take no part.
    """

    frame_id: str
    index: int
    type: str
    class_id: int
    truncated: float
    occluded: int
    box: tuple[float, ...]  # (x, y, z, l, w, h, yaw), velodyne frame


@dataclasses.dataclass(frozen=True)
class ObjectSample:
    """One object with its scan split into object and obstacle clouds.

    Attributes:
      record: the object's :class:`ObjectRecord`.
      object_points: (n, 4) float32 scan points inside the box (x, y, z m, reflectance).
      obstacle_points: (N - n, 4) float32 every other point of the scan.
    """

    record: ObjectRecord
    object_points: np.ndarray
    obstacle_points: np.ndarray


def frame_objects(
    frame: Frame, num_classes: int = 7, person_sitting: str = "drop"
) -> list[ObjectRecord]:
    """Records of a frame's non-DontCare objects, in label-file order."""
    kept = [lab for lab in frame.labels if lab.type != "DontCare"]
    boxes = labels_to_boxes(kept, frame.calib)
    return [
        ObjectRecord(
            frame_id=frame.frame_id,
            index=i,
            type=lab.type,
            class_id=class_index(lab.type, num_classes, person_sitting),
            truncated=lab.truncated,
            occluded=lab.occluded,
            box=tuple(float(v) for v in box),
        )
        for i, (lab, box) in enumerate(zip(kept, boxes, strict=True))
    ]


def object_samples(
    frame: Frame, num_classes: int = 7, person_sitting: str = "drop"
) -> list[ObjectSample]:
    """Every non-DontCare object of a frame with its object and obstacle clouds."""
    records = frame_objects(frame, num_classes, person_sitting)
    if not records:
        return []
    inside = points_in_boxes(frame.points, np.array([r.box for r in records]))
    return [
        ObjectSample(record=r, object_points=frame.points[m], obstacle_points=frame.points[~m])
        for r, m in zip(records, inside, strict=True)
    ]


@dataclasses.dataclass(frozen=True)
class KittiIndex:
    """The labelled objects of a set of frames of a KITTI root.

    Built by :func:`build_index`. ``objects`` holds every non-DontCare object; those whose class is
    IGNORED are kept (and counted in ``ignored``) so that nothing disappears unaccounted.
    """

    root: Path
    split: str
    frame_ids: tuple[str, ...]
    objects: tuple[ObjectRecord, ...]

    @property
    def used(self) -> tuple[ObjectRecord, ...]:
        return tuple(o for o in self.objects if o.class_id != IGNORED)

    @property
    def ignored(self) -> int:
        return sum(o.class_id == IGNORED for o in self.objects)


def build_index(
    root: str | os.PathLike,
    frame_ids: Sequence[str] | None = None,
    *,
    split: str = "training",
    num_classes: int = 7,
    person_sitting: str = "drop",
    progress: bool = True,
) -> KittiIndex:
    """Reads labels and calibration (not scans) of the frames and lists their objects."""
    root = Path(root)
    frame_ids = tuple(frame_ids) if frame_ids is not None else list_frames(root, split)
    objects: list[ObjectRecord] = []
    for frame_id in tqdm(frame_ids, desc=f"index {root}", unit="frame", disable=not progress):
        paths = frame_paths(root, split, frame_id)
        frame = Frame(
            frame_id,
            np.zeros((0, 4), np.float32),
            read_calib(paths["calib"]),
            read_labels(paths["label"]),
        )
        objects.extend(frame_objects(frame, num_classes, person_sitting))
    return KittiIndex(root=root, split=split, frame_ids=frame_ids, objects=tuple(objects))


# ------------------------------------------------------------------ padded device arrays


def padded_count(m: int) -> int:
    """Boxes are padded (masked) to ``m`` up to 4, else to an even count, so that few shapes
    are compiled while little work is spent on padding (a masked box costs about as much as a
    real one; frames with 5-9 objects carry most of a dataset's occlusion time)."""
    return max(m, 1) if m <= 4 else -(-m // 2) * 2


def pad_boxes(boxes: np.ndarray, size: int) -> tuple[jax.Array, jax.Array]:
    """(M, 7) boxes -> ((size, 7) f32 zero-padded, (size,) bool real rows) on the device; a zero
    box is degenerate and masked anyway."""
    boxes = np.asarray(boxes, np.float32).reshape(-1, 7)
    if len(boxes) > size:
        raise ValueError(f"pad_boxes: {len(boxes)} boxes do not fit {size} rows")
    padded = np.zeros((size, 7), np.float32)
    padded[: len(boxes)] = boxes
    return jax.device_put(padded), jax.device_put(np.arange(size) < len(boxes))


class PaddedScan(NamedTuple):
    """A scan on the device, zero-padded to a bucketed length (``pad_scan``).

    points: (N', C) f32 the scan's columns (x, y, z, reflectance), velodyne frame, m.
    mask: (N',) bool the real rows.
    """

    points: jax.Array
    mask: jax.Array


def pad_scan(points: np.ndarray, bucket: int = 32768) -> PaddedScan:
    """(N, C) points -> PaddedScan zero-padded to a multiple of ``bucket`` rows, so scans of
    different sizes share compiled shapes. One contiguous copy and one transfer: the jitted
    functions read columns 0-2 themselves."""
    points = np.asarray(points, np.float32)
    n = len(points)
    size = max(bucket, -(-n // bucket) * bucket)
    padded = _aligned_empty((size, points.shape[1]), np.float32)
    padded[:n] = points
    padded[n:] = 0.0
    mask = _aligned_empty((size,), np.bool_)
    mask[:n] = True
    mask[n:] = False
    return PaddedScan(jax.device_put(padded), jax.device_put(mask))


def _aligned_empty(shape, dtype, align: int = 64) -> np.ndarray:
    """An uninitialised array whose data is ``align``-byte aligned: the CPU backend then uses the
    host buffer as it is instead of copying it (a scan: 0.05 instead of ~0.4 ms)."""
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    buf = np.empty(nbytes + align, np.uint8)
    offset = (-buf.ctypes.data) % align
    return buf[offset: offset + nbytes].view(dtype).reshape(shape)
