"""One KITTI frame from its scan and boxes to the network's samples: THE per-frame function.

Preprocessing (training's cache), ``predict``, ``evaluate``, ``inspect`` and the occlusion
benchmark all go through these two functions, with the same capacity policy:

* :func:`occlude_frame`: pad the scan and the boxes, fit the ground (``occjax.ground``) and run
  the three occlusion stages (``occjax.occlusion``: ``candidate_rays`` -> ``ray_pool`` ->
  ``occluded_points``, the last as ``box_rays`` -> ``pack_objects``) with capacities read
  off the frame between the stages and rounded up to short fixed ladders (see "Capacity policy"
  below), so a whole dataset compiles a handful of programs;
* :func:`process_frame`: ``occlude_frame`` of a loaded ``Frame`` and, per object, one fixed
  sample of ``num_points`` points for every input mode (``occjax.object_samples``); these arrays are
  what the preprocessing cache stores and training reads.

Sample modes, the per-object samples and their PRNG keys: ``occjax.object_samples``.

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
occjax.bench preprocess`` counts them). The pool's program also compacts every box's rays on the
device (``box_rays`` with ``min(pool rung, max_rays_per_object)`` slots: all the rays a box can
keep), and only the boxes' needs decide the chunks on the host; each chunk's rows are then sliced
off those compacted rays to the chunk's ray slots (:func:`slice_box_rays`, a view and a copy of a
few hundred kB), so no program depends on both the pool's and the object's capacities. The
scan-level stages and the compaction loop over the real boxes only (a masked row costs nothing).
Each group is one ``occlude_scan`` call with smaller capacities: where a frame
has more than BOX_GROUP boxes, each group has its own pool (of ``max_pool_rays``). The stage
configs are cut to the fields each stage reads, so settings that differ only in another stage's
bounds share the compiled programs.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from typing import Any, NamedTuple

import jax
import numpy as np

from occjax.data.kitti import Frame
from occjax.data.objects import frame_objects, pad_boxes, pad_scan
from occjax.ground import GroundConfig
from occjax.ground import fit as fit_ground_model

# SAMPLE_MODES, sample_objects: the per-mode samples live in occjax.object_samples (re-exported)
from occjax.object_samples import SAMPLE_MODES, empty_samples, sample_objects  # noqa: F401
from occjax.occlusion import (
    BoxRays,
    OccludedObject,
    OcclusionConfig,
    box_rays,
    candidate_rays,
    pack_objects,
    ray_pool,
)
from occjax.xla_cpu import jit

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

    rows: (c,) int32 the box of each row (rows from ``count`` on repeat a box, are empty and
    ignored).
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
    # the pool's program also compacts each box's rays, up to max_rays_per_object of them
    return dataclasses.replace(
        pool_config, max_occluded_per_object=_DEFAULT.max_occluded_per_object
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
_pack_objects = jit(pack_objects, static_argnames=("config",))


@functools.partial(jit, static_argnames=("ground_config", "ground_method"))
def _ground(scan_xyz, scan_mask, key, *, ground_config, ground_method):
    """The scan's ground; the frame key's first split seeds the RANSAC plane."""
    ground_key, _ = jax.random.split(key)
    return fit_ground_model(
        scan_xyz, scan_mask, ground_config, key=ground_key, method=ground_method
    )


def frame_key(seed: int, frame_id: str) -> jax.Array:
    """The frame's PRNG key: ``fold_in(key(seed), int(frame_id))``."""
    return jax.random.fold_in(jax.random.key(int(seed)), int(frame_id))


def box_groups(m: int) -> list[tuple[int, int]]:
    """(start, stop) of the groups of at most BOX_GROUP boxes the stages run on (one group,
    ``(0, 0)``, for a frame without boxes)."""
    return [(g, min(g + BOX_GROUP, m)) for g in range(0, max(int(m), 1), BOX_GROUP)]


class StageTimer:
    """Wall time and transfers of the stages of :func:`occlude_frame` (for the benchmark).

    Passed as ``occlude_frame(..., timer=StageTimer())``, each stage's outputs are waited for,
    so the stages do not overlap (the untimed call is what training runs). ``seconds``: stage
    name -> s; ``h2d_bytes`` / ``d2h_bytes`` and ``h2d`` / ``d2h``: bytes and arrays moved
    between host and device (on the CPU backend mostly views, not copies).
    """

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.h2d = self.d2h = self.h2d_bytes = self.d2h_bytes = 0
        self._t = time.perf_counter()

    def stage(self, name: str, outputs=None) -> None:
        jax.block_until_ready(outputs)
        t = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + t - self._t
        self._t = t

    def moved(self, direction: str, arrays) -> None:
        leaves = jax.tree_util.tree_leaves(arrays)
        size = sum(int(np.asarray(a).nbytes) if direction == "d2h" else int(a.nbytes)
                   for a in leaves)
        setattr(self, direction, getattr(self, direction) + len(leaves))
        setattr(self, f"{direction}_bytes", getattr(self, f"{direction}_bytes") + size)


def _pool_rays(scan_xyz, scan_mask, boxes, box_mask, ground, cand, config: OcclusionConfig):
    """``ray_pool`` and each box's compacted rays (``box_rays``, ``min(max_pool_rays,
    max_rays_per_object)`` slots: every ray a box can keep), and the boxes' needs n_rays,
    n_steps (M,): the compaction stays on the device, only the needs go to the host."""
    pool = ray_pool(scan_xyz, scan_mask, boxes, box_mask, ground, cand, config)
    slots = min(config.max_pool_rays, config.max_rays_per_object)
    return box_rays(pool, slots), pool.n_rays, pool.n_steps


_pool_box_rays = jit(_pool_rays, static_argnames=("config",))


def slice_box_rays(
    box: BoxRays, rows: np.ndarray, n_ray_slots: int, count: int | None = None
) -> BoxRays:
    """The rows ``rows`` (c,) of compacted rays ``box`` (host arrays) with ``n_ray_slots`` slots
    (cut, or padded with empty slots): what ``box_rays(pool, n_ray_slots)`` gives for them, as
    long as ``box`` has at least the rays each row keeps. Rows from ``count`` on (a chunk's
    padding) are emptied, so that the packing skips them."""
    rows = np.asarray(rows)
    count = len(rows) if count is None else int(count)
    table = np.asarray(box.rays)
    width = min(int(n_ray_slots), table.shape[1])
    out = np.zeros((len(rows), int(n_ray_slots), table.shape[2]), np.float32)
    out[:count, :width] = table[rows[:count], :width]
    n_cand, n_lost = np.zeros(len(rows), np.int32), np.zeros(len(rows), np.int32)
    n_cand[:count] = np.asarray(box.n_cand)[rows[:count]]
    n_lost[:count] = np.asarray(box.n_lost)[rows[:count]]
    return BoxRays(rays=out, n_cand=n_cand, n_lost=n_lost)


def occlude_frame(
    points: np.ndarray,
    boxes: np.ndarray,
    settings: FrameSettings,
    key: jax.Array,
    timer: StageTimer | None = None,
    ground: Any = None,
) -> FrameOcclusion:
    """Ground and occlusion of one scan and its boxes, capacities on the ladders (host-side).

    Args:
      points: (N, >=3) f32 scan, velodyne frame, m (columns beyond 3 are carried, unused).
      boxes: (M, 7) f32 boxes (x, y, z, l, w, h, yaw), velodyne frame, geometric centre.
      settings: ground and occlusion settings (``occlusion`` holds the capacity bounds).
      key: the frame key (:func:`frame_key`); its first split seeds the RANSAC plane ground.
      timer: optional StageTimer recording each stage's time and the transfers.
      ground: optional PolarGround / PlaneGround to use instead of fitting one to the scan (e.g.
        a synthetic scene's true ground); the settings' ground fields are then unused.
    Returns:
      FrameOcclusion. The counts and points of each group of BOX_GROUP boxes (boxes
      ``[16 g, 16 g + 16)``) are those of ``occjax.occlude_scan`` of that group with
      ``settings.occlusion``; only the number of masked slots differs.
    """
    mark = timer.stage if timer is not None else (lambda name, outputs=None: None)
    moved = timer.moved if timer is not None else (lambda direction, arrays: None)
    boxes = np.asarray(boxes, np.float32).reshape(-1, 7)
    m = len(boxes)
    scan = pad_scan(points, SCAN_BUCKET)
    moved("h2d", scan)
    mark("pad", scan)
    bounds = settings.occlusion
    if ground is None:
        ground = _ground(
            scan.points,
            scan.mask,
            key,
            ground_config=settings.ground,
            ground_method=settings.ground_method,
        )
    mark("ground", ground)
    chunks, pool_rays = [], []
    for start, stop in box_groups(m):
        # every group has BOX_GROUP rows, so the scan-level stages compile once per pool rung
        group, group_mask = pad_boxes(boxes[start:stop], BOX_GROUP)
        moved("h2d", (group, group_mask))
        cand = _candidate_rays(
            scan.points, scan.mask, group, group_mask, _candidate_config(bounds)
        )
        n_candidates = int(jax.device_get(cand.n_candidates))
        moved("d2h", cand.n_candidates)
        mark("candidates")
        pool_config = pool_capacities(bounds, n_candidates)
        pool_rays.append(pool_config.max_pool_rays)
        rays, n_rays, n_steps = _pool_box_rays(
            scan.points, scan.mask, group, group_mask, ground, cand, _pool_config(pool_config)
        )
        host = jax.device_get((rays, n_rays, n_steps))
        moved("d2h", (rays, n_rays, n_steps))
        mark("pool")
        rays, n_rays, n_steps = host[0], host[1][: stop - start], host[2][: stop - start]
        for rows, count, n_slots, occluded in object_chunks(bounds, n_rays, n_steps):
            chunk = slice_box_rays(rays, rows, n_slots, count)
            moved("h2d", chunk)
            mark("slice")
            objects = _pack_objects(chunk, config=_object_config(bounds, n_slots, occluded))
            mark("pack", objects)
            chunks.append(
                ObjectChunk(
                    rows + np.int32(start),
                    count,
                    dataclasses.replace(
                        pool_config,
                        max_rays_per_object=n_slots,
                        max_occluded_per_object=occluded,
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
    moved("h2d", (padded, box_mask))
    mark("pad")
    return FrameOcclusion(ground, tuple(chunks), padded, box_mask, m, capacities)


_sample_objects = jit(
    sample_objects, static_argnames=("num_points", "occluded_fraction", "ray_slots")
)


def process_frame(
    frame: Frame, settings: FrameSettings, timer: StageTimer | None = None
) -> dict[str, np.ndarray]:
    """Per-object arrays of one frame's non-DontCare objects, in label order (host NumPy).

    Returns a dict with, for M objects: type (M,) str (the KITTI type; class ids are mapped
    later), occluded (M,) int8, truncated (M,) f32, index (M,) int32 (among the frame's
    non-DontCare labels), box (M, 7) f32, n_points / n_obstacle / n_self / overflow (M,) int32
    (measured, obstacle-occluded, self-occluded and dropped points), and the samples
    ``points_<mode>`` (M, P, 4), ``mask_<mode>`` (M, P) of every mode of SAMPLE_MODES.
    ``timer``: optional StageTimer (:func:`occlude_frame`'s stages, then ``sample``).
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
    timed = {} if timer is None else {"timer": timer}
    occ = occlude_frame(frame.points, out["box"], settings, key, **timed)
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
    if timer is not None:
        timer.moved("d2h", per_chunk)
        timer.stage("sample")
    for name in host[0]:
        like = np.asarray(host[0][name])
        values = np.zeros((m, *like.shape[1:]), like.dtype)
        for chunk, arrays in zip(occ.chunks, host, strict=True):
            values[chunk.rows[: chunk.count]] = np.asarray(arrays[name])[: chunk.count]
        out[name] = values.astype(np.int32) if name in counts else values
    return out
