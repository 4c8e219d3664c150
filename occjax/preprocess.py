"""Ground, occlusion and sampling of every labelled object of a set of frames, cached on disk.

Per frame (jit-compiled stages over padded arrays, :func:`process_frame`):

1. ``occjax.data.load_frame`` and ``frame_objects``: the scan and the non-DontCare boxes;
2. ground model of the scan (``occjax.ground.fit``; method ``ground_method``);
3. occlusion of every object against the whole scan (the stages of
   ``occjax.occlusion.occlude_scan``, capacities sized to the frame);
4. two fixed samples of ``num_points`` points per object (``occjax.sampling.sample_points``):
   ``points`` from the measured and occluded points (the 4D input, ``occluded_fraction``) and
   ``points_raw`` from the measured points only (source 0; o = 0; the 3D "raw" input). The keys
   are ``fold_in(objects key, object index)`` with ``(ground key, objects key) =
   split(fold_in(key(seed), frame number))``. Both inputs are in one cache, so the 3D and 4D
   configs see exactly the same objects and measured points, and share the preprocessing.

Sampling choice: one fixed sample per object is stored, as in the paper (the network always sees
the same points of an object; augmentation in the train step perturbs them). Resampling per epoch
would need the full occluded clouds on disk and is not implemented.

Cache: ``<cache_dir>/<key>/`` where ``key`` hashes the data root's identity (resolved path, number
of scans) and every preprocessing setting (:class:`PreprocessSettings`); one
``frames/<frame_id>.npz`` per frame, written atomically, so an interrupted run keeps its finished
frames and a rerun only does the missing ones. Each frame file also stores a fingerprint of its
inputs (scan size, label and calib bytes); a frame whose input files changed is recomputed. Class
ids are not cached (the KITTI type is), and both inputs are stored, so kitti{7,5}_{occ,raw} with
equal geometry settings all share one cache.

Per object (arrays concatenated over frames by :func:`preprocess_frames`):
  points (M, P, 4) f32 velodyne frame x, y, z (m), o; mask (M, P) bool; points_raw (M, P, 4)
  and mask_raw (M, P): the measured-only sample (o = 0; all masked without measured points);
  type (M,) str;
  class_id (M,) int32 (for the requested class count; IGNORED objects are left out); occluded
  (M,) int8 KITTI occlusion level; truncated (M,) f32; frame_id (M,) str; index (M,) int32 (the
  object's index among its frame's non-DontCare labels); box (M, 7) f32; n_points, n_obstacle,
  n_self, overflow (M,) int32 (measured / obstacle-occluded / self-occluded / dropped points).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from occjax.data.classes import IGNORED, class_index
from occjax.data.dataset import frame_objects, list_frames, pad_boxes, pad_scan
from occjax.data.kitti import Frame, frame_paths, load_frame
from occjax.files import atomic_write_bytes, atomic_write_json
from occjax.ground import GroundConfig
from occjax.ground import fit as fit_ground_model
from occjax.occlusion import (
    OcclusionConfig,
    candidate_rays,
    occluded_points,
    ray_pool,
    sized_config,
)
from occjax.sampling import sample_points

CACHE_VERSION = 3  # 3: capacities sized per frame (the samples' slot counts), self_margin
SCAN_BUCKET = 65536  # scans are padded to a multiple of this many points (few compilations)
SIZE_GROWTH = 4.0  # occlusion capacities per frame: 1024, 4096, 16384, ... (sized_config)
# Boxes are padded to a power of two >= 4. Compiling a new shape (~2.5 s) costs far more than
# the per-frame work (~50 ms), so few shapes beat little padding.


@dataclasses.dataclass(frozen=True)
class PreprocessSettings:
    """Every setting the cached arrays depend on."""

    ground: GroundConfig = GroundConfig()
    ground_method: str = "gp"
    occlusion: OcclusionConfig = OcclusionConfig()
    num_points: int = 128
    occluded_fraction: float = 0.5
    seed: int = 0
    split: str = "training"

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))


def _tuplify(v: Any) -> Any:
    return tuple(_tuplify(x) for x in v) if isinstance(v, (list, tuple)) else v


def _dataclass_from(cls, values: dict, where: str):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"config.{where} has fields {unknown} that {cls.__name__} does not have")
    return cls(**{k: _tuplify(v) for k, v in values.items()})


def settings_from_config(config) -> PreprocessSettings:
    """PreprocessSettings from an experiment config (sections ground, occlusion, sampling)."""
    return PreprocessSettings(
        ground=_dataclass_from(GroundConfig, config.ground.to_dict(), "ground"),
        ground_method=str(config.ground_method),
        occlusion=_dataclass_from(OcclusionConfig, config.occlusion.to_dict(), "occlusion"),
        num_points=int(config.sampling.num_points),
        occluded_fraction=float(config.sampling.occluded_fraction),
        seed=int(config.sampling.seed),
    )


def cache_key(root: str | os.PathLike, settings: PreprocessSettings) -> str:
    """16 hex digits of sha256 over the root's identity, the settings and the cache version."""
    root = Path(root).resolve()
    identity = {"root": str(root), "scans": len(list_frames(root, settings.split))}
    blob = json.dumps(
        {"v": CACHE_VERSION, "data": identity, "settings": settings.to_json()}, sort_keys=True
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def frame_fingerprint(root: Path, split: str, frame_id: str) -> str:
    """Hash of the frame's scan size and label / calib contents."""
    paths = frame_paths(root, split, frame_id)
    h = hashlib.sha256()
    h.update(str(os.path.getsize(paths["velodyne"])).encode())
    for key in ("label", "calib"):
        if key in paths and Path(paths[key]).is_file():
            h.update(Path(paths[key]).read_bytes())
    return h.hexdigest()[:16]


@functools.partial(jax.jit, static_argnames=("ground_config", "ground_method", "occlusion_config"))
def _ground_and_candidates(scan_xyz, scan_mask, boxes, box_mask, key, *, ground_config,
                           ground_method, occlusion_config):
    k_ground, _ = jax.random.split(key)
    ground = fit_ground_model(
        scan_xyz, scan_mask, ground_config, key=k_ground, method=ground_method
    )
    return ground, candidate_rays(scan_xyz, scan_mask, boxes, box_mask, occlusion_config)


@functools.partial(jax.jit, static_argnames=("occlusion_config", "num_points",
                                             "occluded_fraction"))
def _occlude_and_sample(pool, box_mask, key, *, occlusion_config, num_points,
                        occluded_fraction):
    _, k_objects = jax.random.split(key)
    occ = occluded_points(pool, occlusion_config)
    measured = occ._replace(mask=occ.mask & (occ.source == 0))
    keys = jax.vmap(lambda i: jax.random.fold_in(k_objects, i))(jnp.arange(box_mask.shape[0]))

    def sample(objects, fraction):
        fn = lambda k, o: sample_points(k, o, num_points, fraction)
        pts, mask = jax.vmap(fn)(keys, objects)
        return pts.astype(jnp.float32), mask & box_mask[:, None]

    points, mask = sample(occ, occluded_fraction)
    points_raw, mask_raw = sample(measured, 0.0)
    return {
        "points": points,
        "mask": mask,
        "points_raw": points_raw.at[..., 3].set(0.0),
        "mask_raw": mask_raw,
        "n_points": occ.n_measured.astype(jnp.int32),
        "n_obstacle": occ.n_obstacle.astype(jnp.int32),
        "n_self": occ.n_self.astype(jnp.int32),
        "overflow": occ.n_overflow.astype(jnp.int32),
    }


def _tied(sized: OcclusionConfig, bounds: OcclusionConfig) -> OcclusionConfig:
    """Object capacities on one scale, ``rays = occluded / 4``, each at least its ``sized`` value
    and at most its ``bounds`` value (fewer distinct compiled shapes)."""
    size = min(max(sized.max_occluded_per_object, 4 * sized.max_rays_per_object),
               bounds.max_occluded_per_object)
    rays = min(max(sized.max_rays_per_object, size // 4), bounds.max_rays_per_object)
    return dataclasses.replace(sized, max_occluded_per_object=size, max_rays_per_object=rays)


def process_frame(
    scan_xyz: jax.Array,
    scan_mask: jax.Array,
    boxes: jax.Array,
    box_mask: jax.Array,
    key: jax.Array,
    *,
    ground_config: GroundConfig,
    ground_method: str,
    occlusion_config: OcclusionConfig,
    num_points: int,
    occluded_fraction: float,
) -> dict[str, jax.Array]:
    """Ground + occlusion + sampling of one padded frame.

    Three compiled stages (``occjax.occlusion``: ground and candidate rays, the ray pool, the
    objects and their samples) with the occlusion capacities sized to the frame between them
    (``sized_config``, bounded by ``occlusion_config``): the counts are those of fixed
    capacities, at a fraction of the cost.

    Args:
      scan_xyz: (N, >=3) f32 velodyne points, m; scan_mask (N,) bool valid rows.
      boxes: (M, 7) f32 (x, y, z, l, w, h, yaw); box_mask (M,) bool valid rows.
      key: PRNG key of the frame, split into (ground, objects); object i samples with
        ``fold_in(objects key, i)`` (the RANSAC plane ground uses the ground key).
    Returns:
      dict of points, points_raw (M, P, 4), mask, mask_raw (M, P), n_points, n_obstacle,
      n_self, overflow (M,) int32.
    """
    ground, cand = _ground_and_candidates(
        scan_xyz, scan_mask, boxes, box_mask, key, ground_config=ground_config,
        ground_method=ground_method, occlusion_config=occlusion_config,
    )
    # sizes in steps of 4: a dataset's frames then share few compiled shapes
    pool_config = sized_config(occlusion_config, n_candidates=jax.device_get(cand.n_candidates),
                               growth=SIZE_GROWTH)
    pool = ray_pool(scan_xyz, scan_mask, boxes, box_mask, ground, cand, pool_config)
    return _occlude_and_sample(
        pool, box_mask, key, occlusion_config=_tied(
            sized_config(pool_config, pool=pool, growth=SIZE_GROWTH), occlusion_config),
        num_points=num_points, occluded_fraction=occluded_fraction,
    )


def frame_key(seed: int, frame_id: str) -> jax.Array:
    return jax.random.fold_in(jax.random.key(seed), int(frame_id))


def compute_frame(
    root: Path, frame_id: str, settings: PreprocessSettings, *, frame: Frame | None = None
) -> dict[str, np.ndarray]:
    """Per-object arrays of one frame (all non-DontCare objects, KITTI type kept).

    ``frame`` (already loaded, e.g. with a detector's labels) replaces reading it from ``root``.
    """
    if frame is None:
        frame = load_frame(root, frame_id, settings.split)
    records = frame_objects(frame, 7, "misc")  # class ids are recomputed on load
    m = len(records)
    p = settings.num_points
    out: dict[str, np.ndarray] = {
        "type": np.array([r.type for r in records], dtype="U16"),
        "occluded": np.array([r.occluded for r in records], np.int8),
        "truncated": np.array([r.truncated for r in records], np.float32),
        "index": np.array([r.index for r in records], np.int32),
        "box": np.array([r.box for r in records], np.float32).reshape(m, 7),
    }
    if m == 0:
        out.update(
            points=np.zeros((0, p, 4), np.float32),
            mask=np.zeros((0, p), bool),
            points_raw=np.zeros((0, p, 4), np.float32),
            mask_raw=np.zeros((0, p), bool),
            **{k: np.zeros(0, np.int32) for k in ("n_points", "n_obstacle", "n_self", "overflow")},
        )
        return out
    scan = pad_scan(frame.points, SCAN_BUCKET)
    boxes, box_mask = pad_boxes(out["box"], max(4, 1 << (m - 1).bit_length()))
    res = process_frame(
        scan.points,
        scan.mask,
        boxes,
        box_mask,
        frame_key(settings.seed, frame_id),
        ground_config=settings.ground,
        ground_method=settings.ground_method,
        occlusion_config=settings.occlusion,
        num_points=p,
        occluded_fraction=settings.occluded_fraction,
    )
    res = jax.device_get(res)
    out.update({k: np.asarray(v)[:m] for k, v in res.items()})
    return out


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


def preprocess_frames(
    root: str | os.PathLike,
    frame_ids: Sequence[str],
    settings: PreprocessSettings,
    *,
    cache_dir: str | os.PathLike,
    num_classes: int = 7,
    person_sitting: str = "drop",
    progress: bool = True,
    desc: str = "preprocess",
) -> dict[str, np.ndarray]:
    """Per-object arrays of ``frame_ids`` (see module docstring), computed once and cached.

    Objects whose class is IGNORED for ``num_classes`` / ``person_sitting`` are left out.
    Returns a dict of concatenated arrays; also ``stats`` counts in ``preprocess_frames.last_stats``
    ({'computed': frames computed now, 'cached': frames read from the cache}).
    """
    root = Path(root)
    folder = Path(cache_dir) / cache_key(root, settings)
    frames_dir = folder / "frames"
    frames_dir.mkdir(parents=True, exist_ok=True)
    if not (folder / "settings.json").is_file():
        atomic_write_json(
            folder / "settings.json",
            {"root": str(root.resolve()), "settings": settings.to_json(), "version": CACHE_VERSION},
        )
    parts, computed, cached = [], 0, 0
    for frame_id in tqdm(frame_ids, desc=desc, unit="frame", disable=not progress):
        path = frames_dir / f"{frame_id}.npz"
        fp = frame_fingerprint(root, settings.split, frame_id)
        arrays = _load_npz(path) if path.is_file() else None
        if arrays is None or str(arrays.get("fingerprint")) != fp:
            arrays = compute_frame(root, frame_id, settings)
            arrays["fingerprint"] = np.array(fp)
            _save_npz(path, arrays)
            computed += 1
        else:
            cached += 1
        arrays["frame_id"] = np.full(arrays["index"].shape, frame_id, dtype="U6")
        parts.append(arrays)
    preprocess_frames.last_stats = {"computed": computed, "cached": cached, "folder": str(folder)}
    return _concat(parts, settings.num_points, num_classes, person_sitting)


preprocess_frames.last_stats = {}


def _concat(parts, num_points, num_classes, person_sitting) -> dict[str, np.ndarray]:
    keys = (
        "points",
        "mask",
        "points_raw",
        "mask_raw",
        "type",
        "occluded",
        "truncated",
        "index",
        "box",
        "n_points",
        "n_obstacle",
        "n_self",
        "overflow",
        "frame_id",
    )
    if not parts:
        raise ValueError("no frames to preprocess")
    out = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    if out["points"].shape[1:] != (num_points, 4):
        raise ValueError(
            f"cached points have shape {out['points'].shape}, expected (M, {num_points}, 4)"
        )
    class_id = np.array(
        [class_index(t, num_classes, person_sitting) for t in out["type"]], np.int32
    )
    keep = class_id != IGNORED
    out = {k: v[keep] for k, v in out.items()}
    out["class_id"] = class_id[keep]
    return out
