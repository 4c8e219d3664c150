"""Explicit occlusion modelling: the occluded points of each labelled object of a lidar scan.

The paper's procedure (Zhang, Fu, Dai): for every point P of a scan, at distance ``L = |OP|`` from
the sensor origin O, the space behind P along the ray O->P is unobserved. It is sampled by
*occluded points* ``Q_k = P * (L + k * s) / L`` for ``k = 1, 2, ...`` (``s`` = ``config.step``),
until the first step that falls below the ground (``Q_k.z < ground_height(ground, Q_k.xy)``) or
beyond ``config.max_range``; that step and all later ones are dropped. With
``config.ground_clearance = c > 0`` a ray stops at its first step below ``ground height + c``
instead (the paper: ``c = 0``): the fitted ground is a few cm off under real scans, and a road
return just above it would otherwise send occluded points along the road into the bottom of the
next box. An object (one box) gets

* its measured points: the scan points inside the box (``o = 0``, source 0);
* with ``o = 1``, the occluded points inside the box, from two sources: *obstacle* rays (source 1,
  the ray's point P lies away from the box: something in front hides part of the object) and
  *self* rays (source 2, P lies in the box grown by ``config.self_margin`` on every side: the
  object's visible surface hides its interior). The margin (0.2 m, as PointRCNN treats points
  that near a KITTI box as ambiguous) is there because tight labels and range noise leave part
  of an object's own surface just outside its box; on the real frames of the test data nearly
  all the "obstacle" occlusion of fully visible objects came from such rays with no margin.
  ``self_margin = 0`` is the paper's literal split. The margin only moves points between the two
  sources: which points are occluded, and the measured points (no margin), do not depend on it.

"Inside a box" is the predicate of :func:`occjax.data.boxes.points_in_boxes` (faces included,
no margin), evaluated in float32 on the generated point.

How it is computed (never by marching whole rays):

1. For all boxes at once, a cheap conservative test per (box, point) keeps the *candidate
   rays*: P's azimuth lies in the wedge of the box footprint seen from the sensor, P is no farther
   than the footprint, and the ray's height over the footprint's distance range meets the box's
   height range. Candidates of any box form a scan-level pool (``max_pool_rays``).
2. For each pooled ray and box, the slab method gives the exact interval of ``lambda`` with
   ``lambda * P`` in the box, hence the in-box steps ``k`` (``1 + k s / L`` in the interval);
   both ends are then settled with the exact point-in-box predicate on the generated points (an
   off-by-one from rounding at a face is corrected).
3. The ground termination is solved in closed form: along a constant-azimuth ray the height of
   either ground model is linear in the distance on pieces (one piece for ``PlaneGround``; for
   ``PolarGround`` the pieces between range-bin centres), so the first step below each piece is
   computed directly and the ray's first below-ground step is the minimum over pieces. Only the
   steps up to the ray's last in-box step matter, so the pieces are solved over a window of
   ``ground_window`` pieces from the first step; the few rays (far occluders) that need more get
   all pieces in a second pool (``max_long_rays``, solved at the smallest of three sizes that
   holds them). The in-box range is cut at the stop.
4. Per box, the candidate rays are gathered (``max_rays_per_object``) and their occluded points
   written compactly (a cumulative sum of the per-ray counts maps output slots to rays),
   ``max_occluded_per_object`` slots per box.

These are three public, jitted stages: ``candidate_rays`` (1), ``ray_pool`` (2-3, its ``RayPool``
also holds each box's needs) and ``occluded_points`` (4; in two halves, ``box_rays`` then
``pack_objects``, so that the packing's program does not depend on the pool's size);
``occlude_scan`` is the three in one pure fixed-shape function. Fixed capacities cost the same
whatever a scan holds, so the host-side ``occjax.frame.occlude_frame`` (what training, inspection
and the benchmark run) reads the needs between the stages and runs each with capacities cut to the
scan on a short ladder of sizes (same counts and points, fewer masked slots).

Fixed capacities never truncate silently: rays that do not fit the pool or a box's ray capacity,
steps of one ray beyond ``max_steps_per_ray`` and occluded points beyond the per-object capacity
are counted in ``n_overflow`` (and its parts).

Output layout of one object (``OccludedObject``; ``R = max_rays_per_object``,
``K = R + max_occluded_per_object``): slots ``[0, R)`` hold the kept rays' points P (a measured
point where P is in the box, else masked), slots ``[R, K)`` the occluded points packed ray by ray
(in the order of the scan points, steps in increasing distance), then masked padding.

Degenerate inputs: points with ``|P| < min_point_distance`` (at the sensor) and masked points
cast no ray and are never measured points; a masked box or a box with a zero (or negative) size
gives an all-masked object; a box containing the sensor origin is handled like any other box
(rays start inside it), though its near-sensor rays may well overflow the capacities - which is
then reported. ``ground=None`` means no ground: rays end only at ``max_range``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from occjax import ray_box, ray_ground
from occjax.ground import lifted
from occjax.xla_cpu import cumsum, first_true, materialize

SOURCE_MEASURED, SOURCE_OBSTACLE, SOURCE_SELF = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class OcclusionConfig:
    """Parameters and fixed capacities of the occlusion model (hashable: a static jit argument).

    Attributes:
      step: spacing ``s`` of the occluded points along a ray, m (the paper: 0.3 m).
      max_range: occluded points farther than this from the sensor are not generated, m.
      min_point_distance: points nearer the sensor than this cast no ray (m).
      max_pool_rays: capacity of the scan-level pool of candidate rays (rays that can reach any
        box of the scan); shared by all boxes of an ``occlude_scan`` call.
      max_rays_per_object: capacity of rays per object (its measured points and the rays that
        reach it).
      max_steps_per_ray: most in-box occluded points one ray contributes to one object.
      max_occluded_per_object: capacity of occluded points per object.
      ground_window: ground pieces (range bins) solved per pooled ray from its first step.
      max_long_rays: capacity of the second pool of rays whose in-box steps lie beyond the window
        (with no below-ground step in it); they get all pieces.
      self_margin: a ray whose point lies within this distance (m) of the box, on every side,
        self-occludes (source 2) rather than counting as an obstacle (source 1).
      ground_clearance: rays stop at the first step below the fitted ground raised by this
        much, m (0: the paper's stop at the ground itself).

    The default capacities were sized on the 20 real KITTI training frames of the test data, with
    headroom: largest scan pool 13.6k rays (frame 19), largest object a truck at 6.6 m with 7.7k
    measured points, 8.1k candidate rays and 56k occluded points; longest in-box run of one ray
    41 steps (a truck at 70 m); at most ~280 rays per frame needed more than 8 ground pieces.
    Memory per object: ``(R + max_occluded_per_object) * 18`` bytes of output (~1.4 MB).
    ``python -m occjax.bench occlusion`` reports the overflow counts.
    """

    step: float = 0.3
    max_range: float = 120.0
    min_point_distance: float = 1e-3
    max_pool_rays: int = 20480
    max_rays_per_object: int = 10240
    max_steps_per_ray: int = 64
    max_occluded_per_object: int = 65536
    ground_window: int = 8
    max_long_rays: int = 2048
    self_margin: float = 0.2
    ground_clearance: float = 0.0

    def __post_init__(self):
        if not self.step > 0:
            raise ValueError(f"OcclusionConfig.step must be > 0 m, got {self.step}")
        if not self.max_range > 0:
            raise ValueError(f"OcclusionConfig.max_range must be > 0 m, got {self.max_range}")
        if not self.self_margin >= 0:
            raise ValueError(f"OcclusionConfig.self_margin must be >= 0 m, got {self.self_margin}")
        if not 0 <= self.ground_clearance < 10:
            raise ValueError(
                "OcclusionConfig.ground_clearance must be in [0, 10) m, "
                f"got {self.ground_clearance}"
            )
        for name in (
            "max_pool_rays",
            "max_rays_per_object",
            "max_steps_per_ray",
            "max_occluded_per_object",
            "ground_window",
            "max_long_rays",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"OcclusionConfig.{name} must be >= 1, got {getattr(self, name)}")


class OccludedObject(NamedTuple):
    """Measured and occluded points of one object (leading axis M from ``occlude_scan``).

    points: (K, 4) f32 x, y, z (velodyne frame, m) and o (0 measured, 1 occluded).
    source: (K,) int8 0 measured, 1 occluded behind an obstacle, 2 self-occluded; 0 where masked.
    mask: (K,) bool valid slots.
    n_measured, n_obstacle, n_self: () int32 valid slots of each source.
    n_overflow: () int32 everything that did not fit: the three parts below summed.
    n_dropped_rays: () int32 candidate rays that fit neither the pool nor the ray capacity
      (their measured point, if any, and occluded points are missing).
    n_dropped_steps: () int32 in-box steps beyond ``max_steps_per_ray``.
    n_dropped_points: () int32 occluded points beyond ``max_occluded_per_object``.
    n_rays: () int32 candidate rays of the object (kept ones: ``min(n_rays, R)``).
    """

    points: jax.Array
    source: jax.Array
    mask: jax.Array
    n_measured: jax.Array
    n_obstacle: jax.Array
    n_self: jax.Array
    n_overflow: jax.Array
    n_dropped_rays: jax.Array
    n_dropped_steps: jax.Array
    n_dropped_points: jax.Array
    n_rays: jax.Array


# ------------------------------------------------------------------------------------ ground


def ray_stops(ground, xyz, config: OcclusionConfig = OcclusionConfig()):
    """Last valid step index of the rays through points xyz (C, 3) -> (C,) int32.

    ``min(first below-ground step - 1, last step within max_range)``; 0 where not even step 1 is
    valid. Exact closed form over the whole ray (``occjax.ray_ground.first_below_full``).
    """
    xyz = jnp.asarray(xyz, jnp.float32)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    dist = jnp.maximum(jnp.sqrt(x * x + y * y + z * z), config.min_point_distance)
    ground = lifted(ground, config.ground_clearance)
    k = ray_ground.first_below_full(ground, x, y, z, dist, config.step)
    return ray_ground.last_valid_step(k, dist, config).astype(jnp.int32)



# ------------------------------------------------------------------------------------ rays


class Candidates(NamedTuple):
    """Which scan points cast a ray that can reach some box (stage 1 of ``occlude_scan``).

    rank: (N,) int32 inclusive running count of candidate points (a point is a candidate where
      its count rises); ``rank[-1]`` = all candidates.
    n_candidates: () int32 candidate points (the scan-level pool needs this many slots).
    """

    rank: jax.Array
    n_candidates: jax.Array


class RayPool(NamedTuple):
    """The candidate rays of a scan and, for every box, their in-box step ranges (stage 2).

    rays: (C, 4) f32 pooled rays: the point P (x, y, z, m) and ``s / |OP|``; padding 0, 0, 0, 1.
    inside: (M, C) bool P lies in the box (a measured point).
    near: (M, C) bool P lies in the box grown by ``self_margin`` (a self-occluding ray).
    first, last: (M, C) f32 first and last occluded step k inside the box, ground and range cut
      applied (``first > last``: none).
    n_lost: (M,) int32 rays of the box lost to the pool or long-ray capacity (overflow).
    n_rays: (M,) int32 pooled rays of the box (P inside, or some step inside): its ray need.
    n_steps: (M,) int32 in-box steps of the box after the per-ray cap ``max_steps_per_ray``:
      its occluded-point need.
    """

    rays: jax.Array
    inside: jax.Array
    near: jax.Array
    first: jax.Array
    last: jax.Array
    n_lost: jax.Array
    n_rays: jax.Array
    n_steps: jax.Array


def _scan_arrays(scan_xyz, scan_mask, boxes, box_mask, config: OcclusionConfig):
    """x, y, z, horizontal range r, distance (N,) f32, valid points (N,) and valid boxes (M,)
    of the inputs of ``occlude_scan``."""
    xyz = jnp.asarray(scan_xyz, jnp.float32)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    n = x.shape[0]
    boxes = jnp.asarray(boxes, jnp.float32).reshape(-1, 7)
    m = boxes.shape[0]
    valid = jnp.ones((n,), bool) if scan_mask is None else jnp.asarray(scan_mask, bool)
    box_ok = jnp.ones((m,), bool) if box_mask is None else jnp.asarray(box_mask, bool)
    box_ok = box_ok & jnp.all(boxes[:, 3:6] > 0, axis=1) & jnp.all(jnp.isfinite(boxes), axis=1)
    r = jnp.sqrt(x * x + y * y)
    dist = jnp.sqrt(r * r + z * z)
    valid = valid & (dist >= config.min_point_distance) & jnp.isfinite(dist)
    return x, y, z, r, dist, valid, box_ok


def _coarse_rows(x, y, z, r, valid, boxes, box_ok):
    """(M, N) bool: the conservative per-box candidate test (``occjax.ray_box.coarse``) of
    every valid point."""
    col = jax.tree_util.tree_map(lambda v: v[:, None], ray_box.box_constants(boxes))
    return ray_box.coarse(col, x, y, z, r) & valid & box_ok[:, None]


def _for_boxes(use, body, init):
    """``body(i, carry)`` over the rows i where ``use`` (M,) bool holds, in order: a loop whose
    trip count is the data's, so padded (masked) rows cost nothing."""
    idx, _, n = first_true(use, use.shape[0])
    return jax.lax.fori_loop(0, n, lambda j, carry: body(idx[j], carry), init)


def _box_row(cols, i):
    """Box i's constants (scalars) of the per-box constants ``cols``."""
    return jax.tree_util.tree_map(lambda v: v[i], cols)


def _candidates(scan_xyz, scan_mask, boxes, box_mask, config: OcclusionConfig) -> Candidates:
    x, y, z, r, _, valid, box_ok = _scan_arrays(scan_xyz, scan_mask, boxes, box_mask, config)
    cols = ray_box.box_constants(jnp.asarray(boxes, jnp.float32).reshape(-1, 7))

    def add_box(i, hit):  # the test stored on its own first (see _ray_pool's add_box)
        return hit | materialize(ray_box.coarse(_box_row(cols, i), x, y, z, r), i)

    hit = _for_boxes(box_ok, add_box, jnp.zeros(x.shape, bool)) & valid
    rank = cumsum(hit.astype(jnp.int32))
    return Candidates(rank=rank, n_candidates=rank[-1])


def _ray_pool(
    scan_xyz, scan_mask, boxes, box_mask, ground, cand: Candidates, config: OcclusionConfig
) -> RayPool:
    x, y, z, r, dist, valid, box_ok = _scan_arrays(scan_xyz, scan_mask, boxes, box_mask, config)
    pool_size = config.max_pool_rays
    boxes = jnp.asarray(boxes, jnp.float32).reshape(-1, 7)
    # compact the candidates into the pool, in scan order
    rank = cand.rank
    is_cand = jnp.diff(rank, prepend=0) > 0
    pool_idx, pool_ok, _ = first_true(is_cand, pool_size, counts=rank)
    n_pool = jnp.minimum(cand.n_candidates, pool_size)

    def lost_rays(_):  # only when the pool overflows: the candidates of each box beyond it
        late = rank > pool_size
        coarse = _coarse_rows(x, y, z, r, valid, boxes, box_ok)
        return jnp.sum(coarse & late, axis=1).astype(jnp.int32)

    n_lost = jax.lax.cond(
        cand.n_candidates > pool_size,
        lost_rays,
        lambda _: jnp.zeros(boxes.shape[:1], jnp.int32),
        None,
    )
    table = jnp.stack([x, y, z, config.step / jnp.where(valid, dist, 1.0)], axis=1)
    pool = jnp.where(pool_ok[:, None], table[pool_idx], jnp.array([0.0, 0.0, 0.0, 1.0]))
    px, py, pz, step_over_dist = pool[:, 0], pool[:, 1], pool[:, 2], pool[:, 3]
    pdist = config.step / step_over_dist
    ok = pool_ok & box_ok[:, None]
    cols = ray_box.box_constants(boxes)

    def add_box(i, rows):  # box i's row of the (M, pool_size) arrays; masked boxes stay empty
        bx = _box_row(cols, i)
        inside_i = ray_box.inside(bx, px, py, pz) & pool_ok
        near_i = (ray_box.inside(bx, px, py, pz, config.self_margin) & pool_ok) | inside_i
        first_i, last_i = ray_box.step_range(bx, px, py, pz, step_over_dist)
        last_i = jnp.where(pool_ok, last_i, -1.0)
        # computed on their own, then written: inside the in-place row update XLA:CPU would
        # compute them one element at a time (the pool's program: ~1.25x slower)
        row = materialize((inside_i, near_i, first_i, last_i), i)
        return tuple(a.at[i].set(v) for a, v in zip(rows, row, strict=True))

    shape = (boxes.shape[0], pool_size)
    empty = (jnp.zeros(shape, bool), jnp.zeros(shape, bool), jnp.ones(shape, jnp.float32),
             jnp.full(shape, -1.0, jnp.float32))
    inside_p, near_p, first, last = _for_boxes(box_ok, add_box, empty)
    ground = lifted(ground, config.ground_clearance)
    stop, unresolved = ray_ground.pool_stops(ground, px, py, pz, pdist, first, last, ok, config)
    last = materialize(jnp.where(unresolved, -1.0, jnp.minimum(last, stop)), n_pool)
    n_lost = n_lost + jnp.sum(unresolved, axis=1).astype(jnp.int32)
    has_steps = first <= last
    steps = jnp.where(has_steps, jnp.minimum(last - first + 1.0, config.max_steps_per_ray), 0.0)
    return RayPool(
        rays=pool,
        inside=inside_p,
        near=near_p,
        first=first,
        last=last,
        n_lost=n_lost,
        n_rays=jnp.sum(inside_p | has_steps, axis=1).astype(jnp.int32),
        n_steps=jnp.sum(steps.astype(jnp.int32), axis=1),
    )


# ------------------------------------------------------------------------------------ objects


def _rows(table, idx):
    """``table[m, idx[m, ...]]`` for table (M, n, ...) and int32 idx (M, ...): one flat row gather
    (XLA:CPU gathers rows of a flat table fast, batched gathers element by element)."""
    m, n = table.shape[:2]
    flat = table.reshape(m * n, *table.shape[2:])
    base = (jnp.arange(m, dtype=jnp.int32) * n).reshape(m, *([1] * (idx.ndim - 1)))
    return flat[idx + base]


class BoxRays(NamedTuple):
    """Each box's rays, compacted from the pool (the first half of stage 3).

    rays: (M, R, 8) f32 per ray slot: P (x, y, z), ``s / |OP|``, first in-box step, in-box step
      count, P in the box (1/0), P in the grown box (1/0); zeros past ``n_cand``.
    n_cand: (M,) int32 the box's candidate rays in the pool (slots: ``min(n_cand, R)``).
    n_lost: (M,) int32 the box's rays lost before the pool (``RayPool.n_lost``).
    """

    rays: jax.Array
    n_cand: jax.Array
    n_lost: jax.Array


def _box_rays(pool: RayPool, n_ray_slots: int) -> BoxRays:
    """The first ``n_ray_slots`` rays of each box (P in the box, or some step in it), in pool
    order (a cumulative count, scatter and gather per box; boxes without rays are skipped)."""
    n_boxes, pool_size = pool.inside.shape
    f32, i32 = jnp.float32, jnp.int32
    has_steps = pool.first <= pool.last
    flags = pool.inside | has_steps
    n_cand = jnp.sum(flags, axis=1).astype(i32)
    count = jnp.where(has_steps, pool.last - pool.first + 1.0, 0.0)
    slots = jnp.arange(n_ray_slots, dtype=i32)

    def add_box(i, rays):
        rank = cumsum(flags[i].astype(i32)) - 1
        target = jnp.where(flags[i] & (rank < n_ray_slots), rank, n_ray_slots)
        idx = jnp.zeros((n_ray_slots,), i32).at[target].set(
            jnp.arange(pool_size, dtype=i32), mode="drop"
        )
        ray_ok = slots < n_cand[i]
        idx = jnp.where(ray_ok, idx, 0)
        per_ray = jnp.stack(
            [pool.first[i], count[i], pool.inside[i].astype(f32), pool.near[i].astype(f32)],
            axis=-1,
        )  # (pool_size, 4)
        row = jnp.concatenate([pool.rays[idx], per_ray[idx]], axis=-1)  # (n_ray_slots, 8)
        return rays.at[i].set(jnp.where(ray_ok[:, None], row, 0.0))

    rays = _for_boxes(n_cand > 0, add_box, jnp.zeros((n_boxes, n_ray_slots, 8), f32))
    return BoxRays(rays=rays, n_cand=n_cand, n_lost=pool.n_lost)


def _objects(pool: RayPool, config: OcclusionConfig) -> OccludedObject:
    """Every box's OccludedObject from its rows of the pool (leading axis n_boxes; see the layout
    in the module docstring)."""
    return _pack(_box_rays(pool, config.max_rays_per_object), config)


def _pack(box: BoxRays, config: OcclusionConfig) -> OccludedObject:
    """Every box's OccludedObject from its compacted rays (the second half of stage 3; it reads
    ``max_rays_per_object`` off ``box.rays``, and ``max_steps_per_ray`` and
    ``max_occluded_per_object`` off ``config``). One box at a time, only the boxes with rays
    (or lost rays): the others' objects are empty, all zeros."""

    def one(i):
        return jax.tree_util.tree_map(lambda v: jax.lax.dynamic_slice_in_dim(v, i, 1), box)

    def add_box(i, out):
        obj = _pack_rows(one(i), config)
        return jax.tree_util.tree_map(
            lambda a, v: jax.lax.dynamic_update_slice_in_dim(a, v, i, 0), out, obj
        )

    shapes = jax.eval_shape(lambda b: _pack_rows(b, config), box)
    empty = jax.tree_util.tree_map(lambda t: jnp.zeros(t.shape, t.dtype), shapes)
    return _for_boxes((box.n_cand > 0) | (box.n_lost > 0), add_box, empty)


def _pack_rows(box: BoxRays, config: OcclusionConfig) -> OccludedObject:
    """:func:`_pack` of every row of ``box`` at once."""
    max_steps, n_occ_slots = config.max_steps_per_ray, config.max_occluded_per_object
    n_boxes, n_ray_slots = box.rays.shape[:2]
    f32, i32 = jnp.float32, jnp.int32
    rows = jnp.arange(n_boxes, dtype=i32)[:, None]
    n_cand = box.n_cand
    ray_ok = jnp.arange(n_ray_slots, dtype=i32)[None] < n_cand[:, None]
    rays = materialize(box.rays, n_cand[0])
    meas = (rays[..., 6] > 0) & ray_ok  # P in the box: a measured point
    self_ray = (rays[..., 7] > 0) & ray_ok  # P in the grown box: its occluded points are self
    count = rays[..., 5].astype(i32)
    kept = jnp.minimum(count, max_steps)

    # pack the occluded points: slot j -> ray r with offset[r] <= j < offset[r] + kept[r]
    end = cumsum(kept, axis=1)
    offset = end - kept
    total = end[:, -1]
    marks = (
        jnp.zeros((n_boxes * n_occ_slots,), i32)
        .at[
            jnp.where(
                offset < n_occ_slots, rows * n_occ_slots + offset, n_boxes * n_occ_slots
            ).reshape(-1)
        ]
        .add(1, mode="drop")
        .reshape(n_boxes, n_occ_slots)
    )
    ray = jnp.clip(cumsum(marks, axis=1) - 1, 0, n_ray_slots - 1)  # (n_boxes, n_occ_slots)
    info = jnp.concatenate(
        [rays[..., :5], offset.astype(f32)[..., None], self_ray.astype(f32)[..., None]], axis=-1
    )  # (n_boxes, n_ray_slots, 7)
    per_slot = materialize(_rows(info, ray), total[0])  # (n_boxes, n_occ_slots, 7)
    j = jnp.arange(n_occ_slots, dtype=i32)[None]
    k = per_slot[..., 4] + (j.astype(f32) - per_slot[..., 5])
    lam = ray_box.ray_scale(k, per_slot[..., 3])
    occ_ok = j < total[:, None]
    occ_pts = jnp.where(occ_ok[..., None], per_slot[..., :3] * lam[..., None], 0.0)
    occ_src = jnp.where(occ_ok, jnp.where(per_slot[..., 6] > 0, SOURCE_SELF, SOURCE_OBSTACLE), 0)

    meas_pts = jnp.where(meas[..., None], rays[..., :3], 0.0)
    in_cap = jnp.clip(
        n_occ_slots - offset, 0, kept
    )  # of each ray's points, those within the capacity
    n_self = jnp.sum(jnp.where(self_ray, in_cap, 0), axis=1)
    n_obstacle = jnp.sum(jnp.where(self_ray, 0, in_cap), axis=1)
    dropped_rays = jnp.maximum(n_cand - n_ray_slots, 0) + box.n_lost
    dropped_steps = jnp.sum(count - kept, axis=1)
    dropped_points = jnp.maximum(total - n_occ_slots, 0)
    o = jnp.concatenate(
        [jnp.zeros((n_boxes, n_ray_slots, 1), f32), occ_ok.astype(f32)[..., None]], axis=1
    )
    return OccludedObject(
        points=jnp.concatenate([jnp.concatenate([meas_pts, occ_pts], axis=1), o], axis=-1),
        source=jnp.concatenate(
            [jnp.zeros((n_boxes, n_ray_slots), jnp.int8), occ_src.astype(jnp.int8)], axis=1
        ),
        mask=jnp.concatenate([meas, occ_ok], axis=1),
        n_measured=jnp.sum(meas, axis=1).astype(i32),
        n_obstacle=n_obstacle.astype(i32),
        n_self=n_self.astype(i32),
        n_overflow=(dropped_rays + dropped_steps + dropped_points).astype(i32),
        n_dropped_rays=dropped_rays.astype(i32),
        n_dropped_steps=dropped_steps.astype(i32),
        n_dropped_points=dropped_points.astype(i32),
        n_rays=(n_cand + box.n_lost).astype(i32),
    )


# ------------------------------------------------------------------------------------ public


@functools.partial(jax.jit, static_argnames=("config",))
def candidate_rays(
    scan_xyz, scan_mask, boxes, box_mask, config: OcclusionConfig = OcclusionConfig()
) -> Candidates:
    """Stage 1 of ``occlude_scan``: which points cast a ray that can reach some box.

    A cheap conservative test per (box, point): P's azimuth lies in the wedge of the box footprint
    seen from the sensor, P is no farther than the footprint, and the ray's height over the
    footprint's distances meets the box's height range. Arguments as ``occlude_scan``; the
    ground plays no part. ``n_candidates`` is the pool size ``ray_pool`` needs.
    """
    return _candidates(scan_xyz, scan_mask, boxes, box_mask, config)


@functools.partial(jax.jit, static_argnames=("config",))
def ray_pool(
    scan_xyz,
    scan_mask,
    boxes,
    box_mask,
    ground,
    candidates: Candidates,
    config: OcclusionConfig = OcclusionConfig(),
) -> RayPool:
    """Stage 2 of ``occlude_scan``: the first ``max_pool_rays`` candidates and, per box, their
    exact in-box step ranges cut at the ground (``candidates`` from ``candidate_rays`` on the
    same inputs). The pool's ``n_rays`` and ``n_steps`` are the per-object capacities
    ``occluded_points`` needs."""
    return _ray_pool(scan_xyz, scan_mask, boxes, box_mask, ground, candidates, config)


@functools.partial(jax.jit, static_argnames=("n_ray_slots",))
def box_rays(pool: RayPool, n_ray_slots: int) -> BoxRays:
    """First half of stage 3: each box's first ``n_ray_slots`` rays of the pool, compacted
    (``pack_objects`` turns them into points; the two make ``occluded_points``)."""
    return _box_rays(pool, n_ray_slots)


@functools.partial(jax.jit, static_argnames=("config",))
def pack_objects(box: BoxRays, config: OcclusionConfig = OcclusionConfig()) -> OccludedObject:
    """Second half of stage 3: every box's measured and occluded points from its compacted rays
    (``box_rays``), ``R + max_occluded_per_object`` slots with ``R = box.rays.shape[1]``. Its
    program depends on the per-object capacities only, not on the pool's size."""
    return _pack(box, config)


@functools.partial(jax.jit, static_argnames=("config",))
def occluded_points(pool: RayPool, config: OcclusionConfig = OcclusionConfig()) -> OccludedObject:
    """Stage 3 of ``occlude_scan``: every box's measured and occluded points from its rows of
    the pool, in ``max_rays_per_object`` + ``max_occluded_per_object`` slots (leading axis M)."""
    return _objects(pool, config)


@functools.partial(jax.jit, static_argnames=("config",))
def occlude_scan(
    scan_xyz, scan_mask, boxes, box_mask, ground, config: OcclusionConfig = OcclusionConfig()
) -> OccludedObject:
    """Measured and occluded points of every box of one scan.

    The three stages ``candidate_rays`` -> ``ray_pool`` -> ``occluded_points`` in one pure,
    fixed-shape function (every capacity from ``config``). ``occjax.frame.occlude_frame`` runs
    the same stages with capacities sized to the scan.

    Args:
      scan_xyz: (N, >=3) scan points, velodyne frame, m (columns beyond 3 are ignored).
      scan_mask: (N,) bool valid points, or None for all.
      boxes: (M, 7) boxes (x, y, z, l, w, h, yaw), velodyne frame, centre.
      box_mask: (M,) bool valid boxes, or None for all; a masked box gives an all-masked object.
      ground: PolarGround, PlaneGround (from occjax.ground) or None (no ground).
      config: OcclusionConfig (static).
    Returns:
      OccludedObject whose fields have a leading axis M (see the module docstring for the layout).
    """
    cand = _candidates(scan_xyz, scan_mask, boxes, box_mask, config)
    pool = _ray_pool(scan_xyz, scan_mask, boxes, box_mask, ground, cand, config)
    return _objects(pool, config)


@functools.partial(jax.jit, static_argnames=("config",))
def occlude_object(
    scan_xyz, scan_mask, box, ground, config: OcclusionConfig = OcclusionConfig()
) -> OccludedObject:
    """Measured and occluded points of one box (7,); vmap over boxes for many.

    The same computation as ``occlude_scan`` with one box (and its own pool of candidate rays),
    so ``occlude_object(..., boxes[i], ...)`` equals ``occlude_scan(...)`` at ``i`` when the shared
    pool does not overflow. See :func:`occlude_scan` for the arguments.
    """
    out = occlude_scan(scan_xyz, scan_mask, jnp.asarray(box)[None], None, ground, config)
    return jax.tree_util.tree_map(lambda v: v[0], out)
