"""Writes synthetic scenes as a KITTI object dataset, plus the ground truth KITTI lacks.

Layout under the root::

    training/velodyne/<id>.bin      scan (KITTI format)
    training/label_2/<id>.txt       labels (KITTI format, no DontCare)
    training/calib/<id>.txt         calibration (the same KITTI-typical one for every frame)
    training/groundtruth/<id>.npz   per-frame ground truth, see GROUNDTRUTH_KEYS
    ImageSets/{train,val}.txt       frame-level split (each frame's side is fixed by (seed, index))
    synthetic_manifest.json         generator version, seed, every SceneConfig setting, frames

A frame is complete when its four files exist; each file is written atomically and the label file
last, so an interrupted run leaves complete frames, which a rerun keeps (only missing frames are
generated). A rerun into a root made with another seed, configuration or generator version is
refused. Frames are rendered in worker processes (spawned, so a parent that already runs JAX is
safe).
"""

from __future__ import annotations

import dataclasses
import io
import json
import multiprocessing
import os
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from occjax.data.kitti import (
    KittiFormatError,
    frame_paths,
    write_calib,
    write_labels,
    write_velodyne,
)
from occjax.data.splits import write_split_file
from occjax.files import atomic_write_bytes, atomic_write_json
from occjax.synthetic import primitives as pr
from occjax.synthetic import terrain as tr
from occjax.synthetic.render import FrameData
from occjax.synthetic.scene import frame_rng, render_frame
from occjax.synthetic.settings import GENERATOR_VERSION, SceneConfig

MANIFEST_NAME = "synthetic_manifest.json"
DEFAULT_CONFIG = SceneConfig()
GROUNDTRUTH_DIR = "groundtruth"

# Keys of groundtruth/<id>.npz. N points of the scan (same order), P primitives, M objects (ids
# 0..M-1; the first L are labelled, in label-file order: object i is line i + 1), H hidden points.
GROUNDTRUTH_KEYS = {
    "version": "() str generator version",
    "terrain": "(32,) float64 ground parameters (terrain.TERRAIN_SIZE); evaluate with "
    "terrain.terrain_height(terrain, x, y)",
    "point_object": "(N,) int32 object id hit by the beam, -1 ground, -2 clutter",
    "point_primitive": "(N,) int32 primitive hit (index into prim_*), -1 ground",
    "point_beam": "(N,) uint8 beam (0 = lowest elevation)",
    "point_column": "(N,) uint16 azimuth column",
    "prim_kind": "(P,) int8 0 poly, 1 cylinder, 2 ellipsoid",
    "prim_params": "(P, 33) float64 primitive rows (velodyne frame), see raycast",
    "prim_group": "(P,) int32 object id, or -2 for clutter",
    "prim_albedo": "(P,) float64",
    "prim_dropout": "(P,) float64",
    "object_class": "(M,) int8 index in CLASSES_7",
    "object_subtype": "(M,) str shape variant",
    "object_zone": "(M,) str where it was placed",
    "object_box": "(M, 7) float64 tight velodyne box (x, y, z centre, l, w, h, yaw)",
    "object_labelled": "(M,) bool",
    "object_truncation": "(M,) float64 share of the box outside the image",
    "object_rays_alone": "(M,) int64 lidar rays hitting the object cast alone (ground kept), "
    "in range",
    "object_rays_visible": "(M,) int64 of those, lidar rays whose scene hit is the object",
    "object_fine_alone": "(M,) int64 fine visibility rays (SceneConfig.visibility_rays over the "
    "object's angular extent) hitting the object cast alone (ground kept)",
    "object_fine_visible": "(M,) int64 of those, rays seeing the object in the scene",
    "object_hidden_fraction": "(M,) float64 1 - fine_visible / fine_alone (1 if none alone)",
    "object_occlusion": "(M,) int8 KITTI occlusion level written to the label",
    "hidden_points": "(H, 3) float32 noise-free points the sensor would measure on labelled "
    "objects cast alone but that are hidden in the scene",
    "hidden_object": "(H,) int32 object id of each hidden point",
    "beam_elevations": "(64,) float64 rad",
    "azimuth_resolution": "() float64 rad",
}


def frame_id(index: int) -> str:
    return f"{int(index):06d}"


def groundtruth_path(root: str | os.PathLike, fid: str) -> Path:
    return Path(root) / "training" / GROUNDTRUTH_DIR / f"{fid}.npz"


def frame_complete(root: str | os.PathLike, fid: str) -> bool:
    paths = frame_paths(root, "training", fid)
    return all(p.is_file() for p in paths.values()) and groundtruth_path(root, fid).is_file()


def write_frame_data(root: str | os.PathLike, fid: str, data: FrameData) -> None:
    """Writes a rendered frame's four files, atomically each, the label file last."""
    paths = frame_paths(root, "training", fid)
    write_velodyne(paths["velodyne"], data.points)
    write_calib(paths["calib"], data.calib)
    buf = io.BytesIO()
    np.savez_compressed(buf, **data.groundtruth)
    atomic_write_bytes(groundtruth_path(root, fid), buf.getvalue())
    write_labels(paths["label"], data.labels)


def write_frame(root: str | os.PathLike, index: int, seed: int, config: SceneConfig) -> dict:
    """Renders and writes one frame. Returns small statistics of the frame."""
    start = time.perf_counter()
    data = render_frame(seed, index, config)
    write_frame_data(root, frame_id(index), data)
    return {
        "index": index,
        "points": len(data.points),
        "labels": len(data.labels),
        "seconds": time.perf_counter() - start,
    }


def _work(args) -> dict:
    root, index, seed, config = args
    return write_frame(root, index, seed, config)


def frame_split(seed: int, index: int, val_fraction: float) -> str:
    """'val' or 'train' for frame ``index`` (fixed by the seed and index alone)."""
    return "val" if frame_rng(seed, index, stream=1).random() < val_fraction else "train"


def manifest(seed: int, config: SceneConfig, num_frames: int) -> dict:
    return {
        "generator": "occjax.synthetic",
        "version": GENERATOR_VERSION,
        "seed": int(seed),
        "num_frames": int(num_frames),
        "config": config.to_dict(),
        "format": "KITTI object (training/velodyne, label_2, calib) + training/groundtruth/*.npz",
        "groundtruth_keys": GROUNDTRUTH_KEYS,
        "notes": {
            "labels": "objects with truncation <= max_truncation, within label_range and at "
            "least min_visible_share visible; no DontCare",
            "occlusion": "level from the share hidden from the sensor (visibility_rays fine rays "
            "over the object, cast alone with the ground vs in the scene), thresholds "
            "occlusion_thresholds",
            "split": "each frame is val with probability val_fraction, fixed by (seed, index)",
        },
    }


def _check_manifest(path: Path, seed: int, config: SceneConfig) -> None:
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise KittiFormatError(path, f"unreadable manifest: {err}") from None
    new = manifest(seed, config, 0)
    diffs = [k for k in ("version", "seed") if old.get(k) != new[k]]
    old_cfg, new_cfg = (
        json.loads(json.dumps(old.get("config"))),
        json.loads(json.dumps(new["config"])),
    )
    if old_cfg != new_cfg:
        keys = sorted(
            k for k in set(old_cfg or {}) | set(new_cfg) if (old_cfg or {}).get(k) != new_cfg.get(k)
        )
        diffs.append(f"config ({', '.join(keys)})")
    if diffs:
        raise KittiFormatError(
            path,
            f"existing synthetic dataset differs in {', '.join(diffs)}; "
            "use another --out or the same settings",
        )


def generate_dataset(
    out_dir: str | os.PathLike,
    num_frames: int,
    seed: int,
    *,
    config: SceneConfig = DEFAULT_CONFIG,
    progress: bool = True,
    workers: int | None = None,
) -> Path:
    """Writes (or completes) a synthetic KITTI object dataset of frames 0..num_frames-1.

    Args:
      out_dir: the KITTI root to write.
      num_frames: frames wanted; frames already complete are kept.
      seed: dataset seed; frame i depends only on (seed, i, config).
      config: the scene settings (recorded in the manifest).
      progress: show a tqdm bar.
      workers: processes (default: CPU count, at most the frames to make; 1 = in this process).
        Workers are spawned (safe in a process that already runs JAX), so a script that calls
        this with workers > 1 needs the usual ``if __name__ == "__main__":`` guard.
    Returns:
      The root path.
    """
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    root = Path(out_dir)
    man_path = root / MANIFEST_NAME
    if man_path.exists():
        _check_manifest(man_path, seed, config)
    elif root.exists() and any(
        frame_complete(root, frame_id(i)) for i in range(min(num_frames, 5))
    ):
        raise KittiFormatError(root, f"holds KITTI frames but no {MANIFEST_NAME}; refusing to mix")
    atomic_write_json(man_path, manifest(seed, config, 0) | {"num_frames": _count_complete(root)})
    todo = [i for i in range(num_frames) if not frame_complete(root, frame_id(i))]
    if workers is None:
        workers = min(os.cpu_count() or 1, len(todo))
    bar = tqdm(total=len(todo), desc=f"synthetic {root}", unit="frame", disable=not progress)
    jobs = [(str(root), i, seed, config) for i in todo]
    if workers <= 1 or len(todo) <= 2:
        for job in jobs:
            _work(job)
            bar.update()
    elif todo:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers) as pool:
            for _ in pool.imap_unordered(_work, jobs, chunksize=1):
                bar.update()
    bar.close()
    ids = [frame_id(i) for i in range(_max_index(root) + 1) if frame_complete(root, frame_id(i))]
    splits = {"train": [], "val": []}
    for fid in ids:
        splits[frame_split(seed, int(fid), config.val_fraction)].append(fid)
    write_split_file(root / "ImageSets" / "train.txt", splits["train"])
    write_split_file(root / "ImageSets" / "val.txt", splits["val"])
    write_split_file(root / "ImageSets" / "trainval.txt", ids)
    atomic_write_json(man_path, manifest(seed, config, len(ids)))
    return root


def _velodyne_ids(root: Path) -> list[int]:
    d = root / "training" / "velodyne"
    return [int(p.stem) for p in d.glob("*.bin") if p.stem.isdigit()] if d.is_dir() else []


def _max_index(root: Path) -> int:
    ids = _velodyne_ids(root)
    return max(ids) if ids else -1


def _count_complete(root: Path) -> int:
    return sum(frame_complete(root, frame_id(i)) for i in _velodyne_ids(root))


# ----------------------------------------------------------------------------- ground truth


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    """One frame's ground truth (arrays as in GROUNDTRUTH_KEYS, in ``arrays``)."""

    path: Path
    arrays: dict

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self.arrays:
            raise KittiFormatError(self.path, f"missing key {key!r}")
        return self.arrays[key]

    def ground_height(self, x, y) -> np.ndarray:
        """True ground height (m) at velodyne (x, y)."""
        return tr.terrain_height(self["terrain"], x, y)

    def object_primitives(self, object_id: int) -> np.ndarray:
        return np.flatnonzero(self["prim_group"] == object_id)

    def inside_object(self, object_id: int, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: points (N, >=3) lie inside the true solid of object ``object_id``."""
        pts = np.asarray(points, float)[:, :3]
        out = np.zeros(len(pts), bool)
        for p in self.object_primitives(object_id):
            out |= pr.inside(int(self["prim_kind"][p]), self["prim_params"][p], pts, margin)
        return out

    def hidden_points(self, object_id: int) -> np.ndarray:
        """(K, 3) points of a labelled object the scene hides (measured when cast alone)."""
        return self["hidden_points"][self["hidden_object"] == object_id]


def load_groundtruth(root: str | os.PathLike, fid: str | int) -> GroundTruth:
    """Reads ``training/groundtruth/<id>.npz``; raises KittiFormatError if missing or incomplete."""
    fid = frame_id(fid) if not isinstance(fid, str) else fid
    path = groundtruth_path(root, fid)
    if not path.is_file():
        raise KittiFormatError(path, "ground truth file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise KittiFormatError(path, f"unreadable: {err}") from None
    missing = sorted(set(GROUNDTRUTH_KEYS) - set(arrays))
    if missing:
        raise KittiFormatError(path, f"missing keys {missing}")
    return GroundTruth(path, arrays)


def read_manifest(root: str | os.PathLike) -> dict:
    path = Path(root) / MANIFEST_NAME
    if not path.is_file():
        raise KittiFormatError(path, "synthetic manifest not found")
    return json.loads(path.read_text())


def config_with(config: SceneConfig, overrides: Sequence[str]) -> SceneConfig:
    """``config`` with ``KEY=JSON`` overrides, e.g. ``objects_in_view=[4,10]``,
    ``sensor.azimuth_resolution=0.3``, ``class_shares=[["Car",1],["Van",0],...]``."""
    d = config.to_dict()
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r}: expected KEY=VALUE")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError as err:
            raise ValueError(f"override {item!r}: value is not JSON ({err})") from None
        target, name = (
            (d["sensor"], key[len("sensor.") :]) if key.startswith("sensor.") else (d, key)
        )
        if name not in target or name == "sensor":
            raise ValueError(f"override {item!r}: unknown setting {key!r}")
        target[name] = parsed
    from occjax.config_fields import dataclass_from

    return dataclass_from(SceneConfig, d, "scene")


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m occjax.synthetic",
        description="Write synthetic lidar scenes as a KITTI object dataset.",
    )
    parser.add_argument("--out", required=True, help="KITTI root to write (resumable)")
    parser.add_argument("--frames", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=None, help="processes (default: all CPUs)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=JSON",
        help="override a SceneConfig setting, e.g. --set max_object_range=40 "
        "--set sensor.azimuth_resolution=0.3 (repeatable)",
    )
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        config = config_with(SceneConfig(), args.set)
    except (ValueError, TypeError) as err:
        parser.error(str(err))
    start = time.perf_counter()
    root = generate_dataset(
        args.out,
        args.frames,
        args.seed,
        config=config,
        progress=not args.no_progress,
        workers=args.workers,
    )
    seconds = time.perf_counter() - start
    print(f"wrote {root} ({args.frames} frames, seed {args.seed}) in {seconds:.1f} s")
    return 0


# ------------------------------------------------------------------------------- statistics


def dataset_statistics(root: str | os.PathLike, frame_ids: Sequence[str] | None = None) -> dict:
    """Per-class object counts, occlusion-level shares and points per object of a KITTI root.

    Works on any KITTI object root (synthetic or real): points per object are the scan points
    inside the labelled box (as the training pipeline takes them). Returns a JSON-able dict
    {"frames", "points_per_frame", "range_percentiles", "classes": {type: {"count",
    "occlusion_share" [4], "points_median", "points_p10", "points_p90", "zero_points_share",
    "distance_median"}}}.
    """
    from occjax.data.kitti import load_frame
    from occjax.data.objects import list_frames, object_samples

    ids = list(frame_ids) if frame_ids is not None else list(list_frames(root))
    per: dict[str, list] = {}
    n_points, ranges = [], []
    for fid in ids:
        frame = load_frame(root, fid)
        n_points.append(len(frame.points))
        ranges.append(np.linalg.norm(frame.points[::16, :3], axis=1))
        for s in object_samples(frame):
            r = s.record
            per.setdefault(r.type, []).append(
                (r.occluded, len(s.object_points), float(np.hypot(*r.box[:2])))
            )
    classes = {}
    for name, rows in sorted(per.items()):
        occ = np.array([x[0] for x in rows])
        pts = np.array([x[1] for x in rows])
        classes[name] = {
            "count": len(rows),
            "occlusion_share": [float(np.mean(occ == k)) for k in range(4)],
            "points_median": float(np.median(pts)),
            "points_p10": float(np.percentile(pts, 10)),
            "points_p90": float(np.percentile(pts, 90)),
            "zero_points_share": float(np.mean(pts == 0)),
            "distance_median": float(np.median([x[2] for x in rows])),
        }
    r = np.concatenate(ranges) if ranges else np.zeros(1)
    return {
        "frames": len(ids),
        "points_per_frame": float(np.mean(n_points)) if n_points else 0.0,
        "range_percentiles": {str(q): float(np.percentile(r, q)) for q in (10, 50, 90, 99)},
        "classes": classes,
    }
