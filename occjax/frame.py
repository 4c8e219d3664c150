"""One KITTI frame from its scan and boxes to the network's samples: THE per-frame function.

Preprocessing (training's cache), ``predict``, ``evaluate``, ``inspect`` and the occlusion
benchmark all go through these two functions, with the same capacity policy:

* :func:`occlude_frame`: pad the scan and the boxes, fit the ground (``occjax.ground``) and run
  the three occlusion stages (``occjax.occlusion``: ``candidate_rays`` -> ``ray_pool`` ->
  ``occluded_points``, the last as :func:`chunk_rays` -> ``pack_objects``) with capacities read
  off the frame between the stages and rounded up to short fixed ladders (see "Capacity policy"
  below), so a whole dataset compiles a handful of programs;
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

Capacity policy (every compiled shape of a run comes from these few numbers; the counts and
points are always those of ``occjax.occlude_scan`` of each group of boxes with the bounds
``settings.occlusion``):

* the scan is padded to a multiple of :data:`SCAN_BUCKET` points (KITTI and the synthetic
  scenes: 131072); the boxes go through the scan-level stages in groups of :data:`BOX_GROUP`
  (16) rows, zero-padded and masked (a frame of 17-32 boxes: two groups), so those stages have
  one box count whatever the frame holds;
* each group's pool of candidate rays (``ray_pool``) gets the smallest rung of
  :data:`POOL_LADDER` holding the group's candidates (at most the bound ``max_pool_rays``);
* the object stage (``occluded_points``, then the samples) runs per *chunk* of boxes with equal
  capacities: each box gets the smallest rung of :data:`OBJECT_LADDER` holding its own need
  (occluded points after the per-ray cap, and 4 x its rays: ``max_rays_per_object`` is a quarter
  of the rung), within the bounds; boxes of one rung go through in chunks of the rung's
  :data:`CHUNK_BOXES` rows. So a pedestrian next to a truck does not pay the truck's
  capacity, and the programs of the object stage do not depend on the frame's box count. A box
  whose need exceeds a bound gets exactly the bounds (what overflows is what ``occlude_scan``
  drops, counted in ``n_overflow``).

A run therefore compiles one ground program, one candidate program, a program of ``ray_pool`` per
pool rung, and one packing (``pack_objects``) and one sampling program per object rung (``python -m
occjax.bench preprocess`` counts them): between the pool and the packing, each chunk's rays are
compacted on the host (:func:`chunk_rays`, NumPy), so no program depends on both the pool's and the
object's capacities. Each group is one ``occlude_scan`` call with smaller capacities: where a frame
has more than BOX_GROUP boxes, each group has its own pool (of ``max_pool_rays``). The stage
configs are cut to the fields each stage reads, so settings that differ only in another stage's
bounds share the compiled programs.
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
    BoxRays,
    OccludedObject,
    OcclusionConfig,
    RayPool,
    candidate_rays,
    pack_objects,
    ray_pool,
)
from occjax.sampling import sample_modes
from occjax.xla_cpu import jit

SAMPLE_MODES = ("raw", "occ", "occ_self", "occ_obstacle", "box_fill")

# Capacity policy (see the module docstring). A new compiled shape costs ~2-10 s of XLA
# compilation against ~10-100 ms of work per frame, so every run should see only a handful:
# short ladders, one box count for nearly every frame, and the object stage in chunks of boxes
# of one rung (its cost grows with rows x slots, so only the boxes that need them get big
# capacities).
SCAN_BUCKET = 65536  # scans are padded to a multiple of this many points (KITTI: 131072)
BOX_GROUP = 16  # boxes go through the scan-level stages in groups of this many (padded) rows
POOL_LADDER = (4096, 32768)  # candidate rays of the scan (max_pool_rays), then the bound
OBJECT_LADDER = (2048, 32768, 262144)  # occluded points per box (rays per box: 1/4), then bounds
CHUNK_BOXES = (8, 2, 1)  # boxes per object-stage call at each rung of OBJECT_LADDER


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


class ObjectChunk(NamedTuple):
    """The object stage of some boxes of a frame, run with one set of capacities.

    rows: (c,) int32 the box of each row (rows from ``count`` on repeat a box and are ignored).
    count: the rows that hold boxes. capacities: the OcclusionConfig of this chunk (its
    ``max_rays_per_object`` R and ``max_occluded_per_object`` O). objects: OccludedObject with
    leading axis c, ``R + O`` slots (device arrays).
    """

    rows: np.ndarray
    count: int
    capacities: OcclusionConfig
    objects: OccludedObject


class FrameOcclusion(NamedTuple):
    """Ground and occlusion of one frame (device arrays).

    ground: PolarGround / PlaneGround of the scan. chunks: the object stage's ObjectChunks
    (every box in one of them). boxes: (M', 7) f32 padded boxes, box_mask (M',) bool.
    capacities: the pool's OcclusionConfig with the largest per-object capacities of the chunks.
    ``objects`` (a property): every box's OccludedObject, leading axis M' (rows >= ``num_boxes``
    are masked), its chunk's slots padded with masked ones to the widest chunk's (host NumPy,
    assembled on access).
    """

    ground: Any
    chunks: tuple[ObjectChunk, ...]
    boxes: jax.Array
    box_mask: jax.Array
    num_boxes: int
    capacities: OcclusionConfig

    @property
    def objects(self) -> OccludedObject:
        return assemble_objects(self.chunks, int(self.box_mask.shape[0]))


_PER_SLOT = ("points", "source", "mask")


def assemble_objects(chunks: tuple[ObjectChunk, ...], num_rows: int) -> OccludedObject:
    """The chunks' objects as one OccludedObject of ``num_rows`` rows (host NumPy): row i holds
    box i (its chunk's layout: ray slots, then occluded slots, then masked padding); rows of no
    chunk are all-masked zeros."""
    host = jax.device_get([c.objects for c in chunks])
    width = max((int(o.mask.shape[1]) for o in host), default=0)
    out = {}
    for name in OccludedObject._fields:
        like = np.asarray(getattr(host[0], name)) if host else None
        if name in _PER_SLOT:
            tail = like.shape[2:] if like is not None else ((4,) if name == "points" else ())
            dtype = like.dtype if like is not None else np.float32
            out[name] = np.zeros((num_rows, width, *tail), dtype)
        else:
            out[name] = np.zeros(num_rows, like.dtype if like is not None else np.int32)
    for chunk, objs in zip(chunks, host, strict=True):
        rows = np.asarray(chunk.rows)[: chunk.count]
        for name in OccludedObject._fields:
            value = np.asarray(getattr(objs, name))[: chunk.count]
            if name in _PER_SLOT:
                out[name][rows, : value.shape[1]] = value
            else:
                out[name][rows] = value
    return OccludedObject(**out)


def ladder_size(need: int, ladder: tuple[int, ...], bound: int) -> int:
    """The smallest rung of ``ladder`` >= ``need``, never above ``bound`` (a need beyond the
    bound overflows and is counted, as ever)."""
    for rung in ladder:
        if rung >= need:
            return min(rung, int(bound))
    return int(bound)


def padded_box_count(m: int) -> int:
    """Rows of a frame's padded boxes: BOX_GROUP per group of :func:`box_groups`."""
    return BOX_GROUP * len(box_groups(m))


def pool_capacities(bounds: OcclusionConfig, n_candidates: int) -> OcclusionConfig:
    """``bounds`` with ``max_pool_rays`` cut to the ladder rung holding ``n_candidates``."""
    size = ladder_size(n_candidates, POOL_LADDER, bounds.max_pool_rays)
    return dataclasses.replace(bounds, max_pool_rays=size)


def _object_rung(bounds: OcclusionConfig, n_rays: int, n_steps: int) -> tuple[int, int, int]:
    """(max_rays_per_object, max_occluded_per_object, rung index) for a need of ``n_rays``
    rays and ``n_steps`` occluded points: the smallest rung of OBJECT_LADDER holding both
    (rays = rung / 4), each capped at its bound; beyond the last rung, the bounds (index
    ``len(OBJECT_LADDER)``). Capped or not, it holds the need or is exactly the bound that
    ``occlude_scan`` applies, so the box's result is that of the bounds."""
    need = max(int(n_steps), 4 * int(n_rays))
    for i, rung in enumerate(OBJECT_LADDER):
        if rung >= need:
            rays = min(max(rung // 4, 1), bounds.max_rays_per_object)
            return rays, min(rung, bounds.max_occluded_per_object), i
    return bounds.max_rays_per_object, bounds.max_occluded_per_object, len(OBJECT_LADDER)


def object_capacities(
    pool_config: OcclusionConfig, bounds: OcclusionConfig, n_rays: int, n_steps: int
) -> OcclusionConfig:
    """``pool_config`` with the per-object capacities for a need of ``n_rays`` rays and
    ``n_steps`` occluded points: one rung of OBJECT_LADDER holds both (rays = occluded / 4),
    each within ``bounds``; beyond the last rung, the bounds."""
    rays, occluded, _ = _object_rung(bounds, n_rays, n_steps)
    return dataclasses.replace(
        pool_config, max_rays_per_object=rays, max_occluded_per_object=occluded
    )


def object_chunks(
    bounds: OcclusionConfig, n_rays, n_steps
) -> list[tuple[np.ndarray, int, int, int]]:
    """The object stage's chunks for boxes with needs ``n_rays``, ``n_steps`` (M,): a list of
    (rows (c,) int32, count, max_rays_per_object, max_occluded_per_object). Boxes with equal
    capacities (:func:`object_capacities` of each box's own need) share chunks of the rung's
    CHUNK_BOXES rows (the smallest rung giving those capacities), in box order; the last chunk
    of a group repeats its first box in the rows beyond ``count``."""
    groups: dict[tuple[int, int], list[int]] = {}
    size: dict[tuple[int, int], int] = {}
    for i, (r, k) in enumerate(zip(np.asarray(n_rays), np.asarray(n_steps), strict=True)):
        rays, occluded, rung = _object_rung(bounds, int(r), int(k))
        key = (rays, occluded)
        groups.setdefault(key, []).append(i)
        size[key] = max(size.get(key, 0), CHUNK_BOXES[min(rung, len(CHUNK_BOXES) - 1)])
    out = []
    for key in sorted(groups):
        boxes, c = groups[key], size[key]
        for start in range(0, len(boxes), c):
            part = boxes[start : start + c]
            rows = np.array(part + [part[0]] * (c - len(part)), np.int32)
            out.append((rows, len(part), *key))
    return out


# Each stage is compiled with a config holding only the fields it reads (the others at their
# defaults), so that settings differing in another stage's bounds share its programs.
_DEFAULT = OcclusionConfig()


def _candidate_config(bounds: OcclusionConfig) -> OcclusionConfig:
    return dataclasses.replace(_DEFAULT, min_point_distance=bounds.min_point_distance)


def _pool_config(pool_config: OcclusionConfig) -> OcclusionConfig:
    return dataclasses.replace(
        pool_config,
        max_rays_per_object=_DEFAULT.max_rays_per_object,
        max_occluded_per_object=_DEFAULT.max_occluded_per_object,
    )


def _object_config(bounds: OcclusionConfig, rays: int, occluded: int) -> OcclusionConfig:
    return dataclasses.replace(
        _DEFAULT,
        max_rays_per_object=int(rays),
        max_steps_per_ray=bounds.max_steps_per_ray,
        max_occluded_per_object=int(occluded),
    )


# The programs the host-side functions below run, compiled with occjax's compiler options
# (``occjax.xla_cpu.jit``: about half the compile time on CPU; the same results to rounding, bit
# for bit on the cached samples checked, experiments/README.md). The public stages stay plain
# ``jax.jit`` so that they nest in a caller's jit (JAX takes compiler options on top-level
# programs only); these wrap them, one program each as before.
_candidate_rays = jit(candidate_rays, static_argnames=("config",))
_ray_pool = jit(ray_pool, static_argnames=("config",))
_pack_objects = jit(pack_objects, static_argnames=("config",))


@functools.partial(jit, static_argnames=("ground_config", "ground_method"))
def _ground(scan_xyz, scan_mask, key, *, ground_config, ground_method):
    """The scan's ground; the frame key's first split seeds the RANSAC plane."""
    ground_key, _ = jax.random.split(key)
    return fit_ground_model(
        scan_xyz, scan_mask, ground_config, key=ground_key, method=ground_method
    )


def chunk_rays(pool: RayPool, rows: np.ndarray, n_ray_slots: int) -> BoxRays:
    """``occjax.occlusion.box_rays`` of the pool's rows ``rows`` (c,), computed on the host.

    The same compaction as the jitted ``box_rays`` (the first ``n_ray_slots`` rays of each box
    in pool order, the same float32 values), in NumPy: it is a few milliseconds of indexing,
    and as a compiled program it would need one per (pool rung, object rung) pair. ``pool``:
    a RayPool on the host (``jax.device_get``). Returns host arrays.
    """
    rows = np.asarray(rows)
    inside, near = np.asarray(pool.inside)[rows], np.asarray(pool.near)[rows]
    first, last = np.asarray(pool.first)[rows], np.asarray(pool.last)[rows]
    has_steps = first <= last
    flags = inside | has_steps
    count = np.where(has_steps, last - first + np.float32(1.0), np.float32(0.0))
    out = np.zeros((len(rows), int(n_ray_slots), 8), np.float32)
    table = np.asarray(pool.rays, np.float32)
    for i in range(len(rows)):
        idx = np.flatnonzero(flags[i])[:n_ray_slots]
        k = len(idx)
        out[i, :k, :4] = table[idx]
        out[i, :k, 4] = first[i, idx]
        out[i, :k, 5] = count[i, idx]
        out[i, :k, 6] = inside[i, idx]
        out[i, :k, 7] = near[i, idx]
    return BoxRays(
        rays=out,
        n_cand=flags.sum(axis=1).astype(np.int32),
        n_lost=np.asarray(pool.n_lost, np.int32)[rows],
    )


def frame_key(seed: int, frame_id: str) -> jax.Array:
    """The frame's PRNG key: ``fold_in(key(seed), int(frame_id))``."""
    return jax.random.fold_in(jax.random.key(int(seed)), int(frame_id))


def box_groups(m: int) -> list[tuple[int, int]]:
    """(start, stop) of the groups of at most BOX_GROUP boxes the stages run on (one group,
    ``(0, 0)``, for a frame without boxes)."""
    return [(g, min(g + BOX_GROUP, m)) for g in range(0, max(int(m), 1), BOX_GROUP)]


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
      FrameOcclusion. The counts and points of each group of BOX_GROUP boxes (boxes
      ``[16 g, 16 g + 16)``) are those of ``occjax.occlude_scan`` of that group with
      ``settings.occlusion``; only the number of masked slots differs.
    """
    boxes = np.asarray(boxes, np.float32).reshape(-1, 7)
    m = len(boxes)
    scan = pad_scan(points, SCAN_BUCKET)
    bounds = settings.occlusion
    ground = _ground(
        scan.points,
        scan.mask,
        key,
        ground_config=settings.ground,
        ground_method=settings.ground_method,
    )
    chunks, pool_rays = [], []
    for start, stop in box_groups(m):
        # every group has BOX_GROUP rows, so the scan-level stages compile once per pool rung
        group, group_mask = pad_boxes(boxes[start:stop], BOX_GROUP)
        cand = _candidate_rays(
            scan.points, scan.mask, group, group_mask, _candidate_config(bounds)
        )
        pool_config = pool_capacities(bounds, int(jax.device_get(cand.n_candidates)))
        pool_rays.append(pool_config.max_pool_rays)
        pool = _ray_pool(
            scan.points, scan.mask, group, group_mask, ground, cand, _pool_config(pool_config)
        )
        host = jax.device_get(pool)
        n_rays, n_steps = host.n_rays[: stop - start], host.n_steps[: stop - start]
        for rows, count, rays, occluded in object_chunks(bounds, n_rays, n_steps):
            objects = _pack_objects(
                chunk_rays(host, rows, rays), config=_object_config(bounds, rays, occluded)
            )
            chunks.append(
                ObjectChunk(
                    rows + np.int32(start),
                    count,
                    dataclasses.replace(
                        pool_config, max_rays_per_object=rays, max_occluded_per_object=occluded
                    ),
                    objects,
                )
            )
    capacities = dataclasses.replace(
        bounds,
        max_pool_rays=max(pool_rays),
        max_rays_per_object=max((c.capacities.max_rays_per_object for c in chunks), default=1),
        max_occluded_per_object=max(
            (c.capacities.max_occluded_per_object for c in chunks), default=1
        ),
    )
    padded, box_mask = pad_boxes(boxes, padded_box_count(m))
    return FrameOcclusion(ground, tuple(chunks), padded, box_mask, m, capacities)


def _uniform_in_boxes(key, boxes, shape):
    """(M, P, 3) points drawn uniformly inside each (M, 7) box."""
    u = jax.random.uniform(key, (*shape, 3), minval=-0.5, maxval=0.5)
    local = u * boxes[:, None, 3:6]
    c, s = jnp.cos(boxes[:, 6])[:, None], jnp.sin(boxes[:, 6])[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return jnp.stack([x, y, local[..., 2]], axis=-1) + boxes[:, None, :3]


@functools.partial(jax.jit, static_argnames=("num_points", "occluded_fraction", "ray_slots"))
def sample_objects(
    objects: OccludedObject,
    boxes,
    box_mask,
    key,
    *,
    num_points: int,
    occluded_fraction: float,
    index=None,
    ray_slots: int | None = None,
) -> dict[str, jax.Array]:
    """One sample of ``num_points`` points per object and mode (see the module docstring).

    Args:
      objects: OccludedObject with leading axis M; boxes (M, 7) f32, box_mask (M,) bool.
      key: the frame key; object i uses ``fold_in(split(key)[1], index[i])``.
      index: (M,) int32 each row's box number in its frame (default ``arange(M)``; a chunk of
        the object stage passes its rows).
      ray_slots: static, optional: the objects' ray slots R (``max_rays_per_object`` of the
        program that packed them; its measured points lie in slots ``[0, R)``, its occluded
        ones after). The same samples; the measured side is drawn over those slots only
        (``occjax.sampling.sample_modes``).
    Returns:
      ``points_<mode>`` (M, P, 4) f32 (x, y, z velodyne frame m, o) and ``mask_<mode>`` (M, P)
      bool for every mode of SAMPLE_MODES.
    """
    _, k_objects = jax.random.split(key)
    if index is None:
        index = jnp.arange(box_mask.shape[0])
    keys = jax.vmap(lambda i: jax.random.fold_in(k_objects, i))(jnp.asarray(index, jnp.int32))
    measured = objects.mask & (objects.source == 0)
    masks = {
        "raw": measured,
        "occ": objects.mask,
        "occ_self": measured | (objects.mask & (objects.source == SOURCE_SELF)),
        "occ_obstacle": measured | (objects.mask & (objects.source == SOURCE_OBSTACLE)),
    }
    # the modes of an object share its key: one sampler over the stacked masks draws its random
    # scores once for all modes (sample_modes: the same numbers as a sampler per mode)
    names = tuple(masks)
    fractions = jnp.array(
        [0.0 if mode == "raw" else occluded_fraction for mode in names], jnp.float32
    )
    per_object = jax.vmap(
        lambda k, p, m: sample_modes(k, p, m, num_points, fractions, measured_rows=ray_slots),
        in_axes=(0, 0, 1),
    )
    pts, ok = per_object(keys, objects.points, jnp.stack([masks[mode] for mode in names]))
    pts, ok = jnp.moveaxis(pts, 1, 0), jnp.moveaxis(ok, 1, 0)  # (modes, M, P, ...)
    out = {}
    for i, mode in enumerate(names):
        out[f"points_{mode}"] = pts[i].astype(jnp.float32)
        out[f"mask_{mode}"] = ok[i] & box_mask[:, None]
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


_sample_objects = jit(
    sample_objects, static_argnames=("num_points", "occluded_fraction", "ray_slots")
)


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
    per_chunk = []
    for chunk in occ.chunks:  # samples of each chunk of the object stage, box numbers as keys
        obj = chunk.objects
        samples = _sample_objects(
            obj,
            out["box"][chunk.rows],
            np.arange(len(chunk.rows)) < chunk.count,
            key,
            num_points=p,
            occluded_fraction=float(settings.occluded_fraction),
            index=chunk.rows,
            ray_slots=chunk.capacities.max_rays_per_object,
        )
        counts = {
            "n_points": obj.n_measured,
            "n_obstacle": obj.n_obstacle,
            "n_self": obj.n_self,
            "overflow": obj.n_overflow,
        }
        per_chunk.append({**samples, **counts})
    host = jax.device_get(per_chunk)
    for name in host[0]:
        like = np.asarray(host[0][name])
        values = np.zeros((m, *like.shape[1:]), like.dtype)
        for chunk, arrays in zip(occ.chunks, host, strict=True):
            values[chunk.rows[: chunk.count]] = np.asarray(arrays[name])[: chunk.count]
        out[name] = values.astype(np.int32) if name in counts else values
    return out
