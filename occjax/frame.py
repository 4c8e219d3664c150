"""One KITTI frame from its scan and boxes to the network's samples: THE per-frame function.

Preprocessing (training's cache), ``predict``, ``evaluate``, ``inspect`` and the occlusion
benchmark all go through these two functions, with the same capacity policy:

* :func:`occlude_frame`: pad the scan and the boxes, fit the ground (``occjax.ground``) and run
  the three occlusion stages (``occjax.occlusion``: ``candidate_rays`` -> ``ray_pool`` ->
  ``occluded_points``) with capacities read off the frame between the stages and rounded up to
  a fixed ladder (:func:`ladder_size`), so a whole dataset compiles a handful of programs;
* :func:`process_frame`: ``occlude_frame`` of a loaded ``Frame`` and, per object, one fixed
  sample of ``num_points`` points for every input mode (:data:`SAMPLE_MODES`); these arrays are
  what the preprocessing cache stores and training reads.

Sample modes (the network's input is chosen later by ``config.input``, see
``occjax.input_pipeline.INPUT_MODES``; all modes of an object share its measured points):

* ``raw``: measured points only (o = 0), the 3D baseline;
* ``occ``: measured and occluded points, ``round(P * occluded_fraction)`` occluded (the paper);
* ``occ_self`` / ``occ_obstacle``: as ``occ`` with only the self- / obstacle-occluded points;
* ``box_fill``: the ``occ`` sample with each occluded point replaced by a point drawn uniformly
  inside the box (same count): the box extent without any visibility reasoning.

PRNG: the frame key is ``fold_in(key(seed), frame number)``, split into (ground key, objects
key); object i samples with ``fold_in(objects key, i)`` (``box_fill`` draws its in-box points
with ``fold_in(that, 1)``), so an object's sample does not depend on the other boxes.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occjax.data.dataset import frame_objects, pad_boxes, pad_scan
from occjax.data.kitti import Frame
from occjax.ground import GroundConfig
from occjax.ground import fit as fit_ground_model
from occjax.occlusion import (
    SOURCE_OBSTACLE,
    SOURCE_SELF,
    OccludedObject,
    OcclusionConfig,
    candidate_rays,
    occluded_points,
    ray_pool,
)
from occjax.sampling import sample_masked

SAMPLE_MODES = ("raw", "occ", "occ_self", "occ_obstacle", "box_fill")

# Capacity policy. A new compiled shape costs ~1-3 s against ~10-50 ms of work per frame, so
# capacities come from short ladders (factor 4) and the padding is cheap by comparison.
SCAN_BUCKET = 65536  # scans are padded to a multiple of this many points (KITTI: 131072)
MIN_BOXES = 8  # boxes are padded to a power of two >= this
POOL_LADDER = (4096, 16384, 65536, 262144)  # candidate rays of the scan (max_pool_rays)
OBJECT_LADDER = (4096, 16384, 65536, 262144)  # occluded points per box; rays per box = 1/4


@dataclasses.dataclass(frozen=True)
class FrameSettings:
    """Every setting the per-frame arrays depend on (hashable; part of the cache key)."""

    ground: GroundConfig = GroundConfig()
    ground_method: str = "gp"  # 'gp' (polar GP) | 'plane' (RANSAC)
    occlusion: OcclusionConfig = OcclusionConfig()
    num_points: int = 128
    occluded_fraction: float = 0.5  # share of o = 1 points in the occ-type samples
    seed: int = 0

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))


class FrameOcclusion(NamedTuple):
    """Ground and occlusion of one frame (device arrays).

    ground: PolarGround / PlaneGround of the scan. objects: OccludedObject with leading axis M'
    (the boxes padded to a power of two; rows >= ``num_boxes`` are masked). boxes: (M', 7) f32
    padded boxes, box_mask (M',) bool. capacities: the OcclusionConfig the last stage ran with.
    """

    ground: Any
    objects: OccludedObject
    boxes: jax.Array
    box_mask: jax.Array
    num_boxes: int
    capacities: OcclusionConfig


def ladder_size(need: int, ladder: tuple[int, ...], bound: int) -> int:
    """The smallest rung of ``ladder`` >= ``need``, never above ``bound`` (a need beyond the
    bound overflows and is counted, as ever)."""
    for rung in ladder:
        if rung >= need:
            return min(rung, int(bound))
    return int(bound)


def padded_box_count(m: int) -> int:
    """Boxes of a frame are padded (masked) to a power of two >= MIN_BOXES."""
    return max(MIN_BOXES, 1 << max(int(m) - 1, 0).bit_length())


def pool_capacities(bounds: OcclusionConfig, n_candidates: int) -> OcclusionConfig:
    """``bounds`` with ``max_pool_rays`` cut to the ladder rung holding ``n_candidates``."""
    size = ladder_size(n_candidates, POOL_LADDER, bounds.max_pool_rays)
    return dataclasses.replace(bounds, max_pool_rays=size)


def object_capacities(
    pool_config: OcclusionConfig, bounds: OcclusionConfig, n_rays: int, n_steps: int
) -> OcclusionConfig:
    """Per-box capacities from the largest box's needs (rays, occluded steps): one rung of
    OBJECT_LADDER holds both (rays = occluded / 4), each within ``bounds``."""
    rung = ladder_size(
        max(int(n_steps), 4 * int(n_rays)),
        OBJECT_LADDER,
        max(OBJECT_LADDER[-1], bounds.max_occluded_per_object),
    )
    return dataclasses.replace(
        pool_config,
        max_occluded_per_object=min(rung, bounds.max_occluded_per_object),
        max_rays_per_object=min(max(rung // 4, 1), bounds.max_rays_per_object),
    )


@functools.partial(jax.jit, static_argnames=("ground_config", "ground_method", "config"))
def _ground_and_candidates(
    scan_xyz, scan_mask, boxes, box_mask, ground_key, *, ground_config, ground_method, config
):
    ground = fit_ground_model(
        scan_xyz, scan_mask, ground_config, key=ground_key, method=ground_method
    )
    return ground, candidate_rays(scan_xyz, scan_mask, boxes, box_mask, config)


def frame_key(seed: int, frame_id: str) -> jax.Array:
    """The frame's PRNG key: ``fold_in(key(seed), int(frame_id))``."""
    return jax.random.fold_in(jax.random.key(int(seed)), int(frame_id))


def occlude_frame(
    points: np.ndarray, boxes: np.ndarray, settings: FrameSettings, key: jax.Array
) -> FrameOcclusion:
    """Ground and occlusion of one scan and its boxes, capacities on the ladders (host-side).

    Args:
      points: (N, >=3) f32 scan, velodyne frame, m (columns beyond 3 are carried, unused).
      boxes: (M, 7) f32 boxes (x, y, z, l, w, h, yaw), velodyne frame, geometric centre.
      settings: ground and occlusion settings (``occlusion`` holds the capacity bounds).
      key: the frame key (:func:`frame_key`); its first split seeds the RANSAC plane ground.
    Returns:
      FrameOcclusion. The counts and points are those of ``occjax.occlude_scan`` with
      ``settings.occlusion``; only the number of masked slots differs.
    """
    boxes = np.asarray(boxes, np.float32).reshape(-1, 7)
    scan = pad_scan(points, SCAN_BUCKET)
    padded, box_mask = pad_boxes(boxes, padded_box_count(len(boxes)))
    bounds = settings.occlusion
    ground_key, _ = jax.random.split(key)
    ground, cand = _ground_and_candidates(
        scan.points,
        scan.mask,
        padded,
        box_mask,
        ground_key,
        ground_config=settings.ground,
        ground_method=settings.ground_method,
        config=bounds,
    )
    pool_config = pool_capacities(bounds, int(jax.device_get(cand.n_candidates)))
    pool = ray_pool(scan.points, scan.mask, padded, box_mask, ground, cand, pool_config)
    n_rays, n_steps = (int(np.max(v)) for v in jax.device_get((pool.n_rays, pool.n_steps)))
    capacities = object_capacities(pool_config, bounds, n_rays, n_steps)
    objects = occluded_points(pool, capacities)
    return FrameOcclusion(ground, objects, padded, box_mask, len(boxes), capacities)


def _uniform_in_boxes(key, boxes, shape):
    """(M, P, 3) points drawn uniformly inside each (M, 7) box."""
    u = jax.random.uniform(key, (*shape, 3), minval=-0.5, maxval=0.5)
    local = u * boxes[:, None, 3:6]
    c, s = jnp.cos(boxes[:, 6])[:, None], jnp.sin(boxes[:, 6])[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return jnp.stack([x, y, local[..., 2]], axis=-1) + boxes[:, None, :3]


@functools.partial(jax.jit, static_argnames=("num_points", "occluded_fraction"))
def sample_objects(
    objects: OccludedObject, boxes, box_mask, key, *, num_points: int, occluded_fraction: float
) -> dict[str, jax.Array]:
    """One sample of ``num_points`` points per object and mode (see the module docstring).

    Args:
      objects: OccludedObject with leading axis M; boxes (M, 7) f32, box_mask (M,) bool.
      key: the frame key; object i uses ``fold_in(split(key)[1], i)``.
    Returns:
      ``points_<mode>`` (M, P, 4) f32 (x, y, z velodyne frame m, o) and ``mask_<mode>`` (M, P)
      bool for every mode of SAMPLE_MODES.
    """
    _, k_objects = jax.random.split(key)
    keys = jax.vmap(lambda i: jax.random.fold_in(k_objects, i))(jnp.arange(box_mask.shape[0]))
    measured = objects.mask & (objects.source == 0)
    masks = {
        "raw": measured,
        "occ": objects.mask,
        "occ_self": measured | (objects.mask & (objects.source == SOURCE_SELF)),
        "occ_obstacle": measured | (objects.mask & (objects.source == SOURCE_OBSTACLE)),
    }
    out = {}
    for mode, mask in masks.items():
        fraction = 0.0 if mode == "raw" else occluded_fraction
        fn = lambda k, p, m, f=fraction: sample_masked(k, p, m, num_points, f)  # noqa: E731
        pts, ok = jax.vmap(fn)(keys, objects.points, mask)
        out[f"points_{mode}"] = pts.astype(jnp.float32)
        out[f"mask_{mode}"] = ok & box_mask[:, None]
    occ, occ_mask = out["points_occ"], out["mask_occ"]
    fill_keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
    fill = jax.vmap(lambda k, b: _uniform_in_boxes(k, b[None], (1, num_points))[0])(
        fill_keys, boxes
    )
    is_occ = (occ[..., 3:] > 0.5) & occ_mask[..., None]
    out["points_box_fill"] = jnp.concatenate(
        [jnp.where(is_occ, fill, occ[..., :3]), occ[..., 3:]], axis=-1
    )
    out["mask_box_fill"] = occ_mask
    return out


def empty_samples(num_points: int) -> dict[str, np.ndarray]:
    """The per-mode sample arrays of a frame without objects."""
    out = {}
    for mode in SAMPLE_MODES:
        out[f"points_{mode}"] = np.zeros((0, num_points, 4), np.float32)
        out[f"mask_{mode}"] = np.zeros((0, num_points), bool)
    return out


def process_frame(frame: Frame, settings: FrameSettings) -> dict[str, np.ndarray]:
    """Per-object arrays of one frame's non-DontCare objects, in label order (host NumPy).

    Returns a dict with, for M objects: type (M,) str (the KITTI type; class ids are mapped
    later), occluded (M,) int8, truncated (M,) f32, index (M,) int32 (among the frame's
    non-DontCare labels), box (M, 7) f32, n_points / n_obstacle / n_self / overflow (M,) int32
    (measured, obstacle-occluded, self-occluded and dropped points), and the samples
    ``points_<mode>`` (M, P, 4), ``mask_<mode>`` (M, P) of every mode of SAMPLE_MODES.
    """
    records = frame_objects(frame, 7, "misc")
    m, p = len(records), settings.num_points
    out: dict[str, np.ndarray] = {
        "type": np.array([r.type for r in records], dtype="U16"),
        "occluded": np.array([r.occluded for r in records], np.int8),
        "truncated": np.array([r.truncated for r in records], np.float32),
        "index": np.array([r.index for r in records], np.int32),
        "box": np.array([r.box for r in records], np.float32).reshape(m, 7),
    }
    if m == 0:
        out.update(empty_samples(p))
        out.update(
            {k: np.zeros(0, np.int32) for k in ("n_points", "n_obstacle", "n_self", "overflow")}
        )
        return out
    key = frame_key(settings.seed, frame.frame_id)
    occ = occlude_frame(frame.points, out["box"], settings, key)
    samples = sample_objects(
        occ.objects,
        occ.boxes,
        occ.box_mask,
        key,
        num_points=p,
        occluded_fraction=float(settings.occluded_fraction),
    )
    obj = occ.objects
    counts = {
        "n_points": obj.n_measured,
        "n_obstacle": obj.n_obstacle,
        "n_self": obj.n_self,
        "overflow": obj.n_overflow,
    }
    host = jax.device_get({**samples, **counts})
    out.update({k: np.asarray(v)[:m] for k, v in host.items()})
    for k in counts:
        out[k] = out[k].astype(np.int32)
    return out
