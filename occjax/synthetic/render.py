"""Rendering placed shapes into a lidar scan, its KITTI labels and its ground truth.

See :mod:`.scene` for the sensor model, the label rules and the ground truth.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from occjax.data.classes import CLASSES_7
from occjax.data.kitti import Calib, ObjectLabel
from occjax.synthetic import primitives as pr
from occjax.synthetic import raycast as rc
from occjax.synthetic import terrain as tr
from occjax.synthetic.labels import image_extent, kitti_calib, kitti_labels, occlusion_level
from occjax.synthetic.layout import Placed, placed_box, rot_z
from occjax.synthetic.settings import GENERATOR_VERSION, SceneConfig

GROUND_ID, CLUTTER_ID = -1, -2  # point_object codes besides object ids >= 0


def _flatten(objects: list[Placed], clutter: list[Placed]):
    """World primitives of objects (group = position in ``objects``) then clutter (group -2)."""
    kinds, rows, albedo, dropout, groups = [], [], [], [], []
    for gid, p in [(i, o) for i, o in enumerate(objects)] + [(CLUTTER_ID, c) for c in clutter]:
        rot = rot_z(p.yaw)
        for k, r in zip(p.shape.kinds, p.shape.rows, strict=True):
            kinds.append(int(k))
            rows.append(pr.transform(int(k), r, rot, p.position))
            groups.append(gid)
        albedo.extend(p.shape.albedo)
        dropout.extend(p.shape.dropout)
    return (
        np.array(kinds, np.int8),
        np.array(rows).reshape(-1, pr.PARAM_SIZE),
        np.array(albedo),
        np.array(dropout),
        np.array(groups, np.int32),
    )


def ground_blocks(
    terrain: np.ndarray, dirs: np.ndarray, t: np.ndarray, samples: int = 32, tol: float = 0.02
) -> np.ndarray:
    """(n,) bool: the ground rises above the ray (from the origin) before range ``t`` (n,).

    The ray is sampled at ``samples`` points up to ``t``; a sample more than ``tol`` m below the
    ground blocks it (the tolerance keeps a hit point resting on the ground visible).
    """
    f = np.linspace(1.0 / samples, 1.0, samples)
    p = dirs[:, None, :] * (t[:, None, None] * f[None, :, None])
    # the ground is evaluated only where the sample is below its ceiling (most are above)
    maybe = p[..., 2] < tr.terrain_ceiling(terrain, p[..., 0], p[..., 1]) - tol
    x, y, z = p[maybe].T
    below = np.zeros(maybe.shape, bool)
    below[maybe] = z < tr.terrain_height(terrain, x, y) - tol
    return np.any(below, axis=1)


def object_visibility(
    obj_id: int, kinds, rows, groups, intervals, terrain, cfg: SceneConfig, boxes=None
) -> tuple[int, int]:
    """Fine-ray visibility of one object from the sensor: (rays hitting it alone, rays seeing it).

    A ``visibility_rays`` grid of directions spans the object's angular extent, much finer than
    the lidar. "Alone" keeps the ground (a ray the ground blocks first does not count) and drops
    every other shape; "seeing" additionally needs no other primitive nearer than the object.
    ``intervals``: the primitives' :func:`raycast.angular_intervals` ((P, 4) array or list);
    ``boxes``: (P, 2, 3) the primitives' bounds when already known.
    """
    members = np.flatnonzero(groups == obj_id)
    if boxes is None:
        boxes = pr.bounds_each(kinds, rows)
    lo = boxes[members, 0].min(axis=0)
    hi = boxes[members, 1].max(axis=0)
    iv = rc.angular_interval(np.stack([lo, hi]))
    n_az, n_el = cfg.visibility_rays
    dirs = rc.interval_rays(iv, n_az, n_el)
    az, el = rc.interval_grid(iv, n_az, n_el)
    intervals = np.asarray(intervals, float).reshape(-1, 4)
    # each primitive is cast only on the fine rays within its own angular interval
    member_rays = rc.rays_within(az, el, intervals[members])
    t_obj, _ = rc.nearest_hit(
        kinds[members], rows[members], dirs, candidates=[np.flatnonzero(m) for m in member_rays]
    )
    hit = np.flatnonzero(np.isfinite(t_obj))
    hit = hit[~ground_blocks(terrain, dirs[hit], t_obj[hit])]
    if len(hit) == 0:
        return 0, 0
    # Only the count of rays with nothing nearer matters, so a primitive whose box lies beyond
    # the object's farthest hit cannot change it (its hits are all farther; the margin is far
    # above the rounding of hit ranges and bounds) and is not cast.
    t_far = t_obj[hit].max()
    candidates = np.flatnonzero(rc.intervals_overlap(iv, intervals) & (groups != obj_id))
    box_range = np.linalg.norm(np.clip(0.0, boxes[candidates, 0], boxes[candidates, 1]), axis=1)
    others = candidates[box_range <= t_far * (1 + 1e-6) + 1e-6]
    other_rays = rc.rays_within(az, el, intervals[others])[:, hit]
    t_other, _ = rc.nearest_hit(
        kinds[others], rows[others], dirs[hit], candidates=[np.flatnonzero(m) for m in other_rays]
    )
    return len(hit), int(np.sum(t_other > t_obj[hit]))


class FrameData(NamedTuple):
    """Everything :func:`render_frame` produces for one frame.

    Attributes:
      points: (N, 4) float32 scan (x, y, z m, reflectance 0..1).
      labels: the label file's objects (object id i = line i + 1).
      calib: the calibration.
      groundtruth: dict of arrays for ``groundtruth/<id>.npz`` (see generate.GROUNDTRUTH_KEYS).
    """

    points: np.ndarray
    labels: tuple[ObjectLabel, ...]
    calib: Calib
    groundtruth: dict


def render_placed(
    rng: np.random.Generator,
    cfg: SceneConfig,
    terrain: np.ndarray,
    objects: list[Placed],
    clutter: list[Placed],
) -> FrameData:
    """Casts and labels given objects and clutter on a given ground (``rng``: sensor noise).

    Objects are labelled (and numbered first) when they pass the label rules; the others keep
    the ids after them. Hand-built scenes (tests, benchmarks) come through here too.
    """
    calib = kitti_calib()

    boxes = np.array([placed_box(p) for p in objects]).reshape(-1, 7)
    kinds, rows, albedo, dropout, groups = _flatten(objects, clutter)
    prim_boxes = pr.bounds_each(kinds, rows)
    intervals = rc.angular_intervals(prim_boxes)
    fine = np.array(
        [
            object_visibility(i, kinds, rows, groups, intervals, terrain, cfg, prim_boxes)
            for i in range(len(objects))
        ],
        np.int64,
    ).reshape(-1, 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        hidden_fraction = np.where(
            fine[:, 0] > 0, 1.0 - fine[:, 1] / np.maximum(fine[:, 0], 1), 1.0
        )
    extents = [image_extent(b, calib) for b in boxes]
    dist = np.hypot(boxes[:, 0], boxes[:, 1]) if len(boxes) else np.zeros(0)
    labelled = np.array([e[1] is not None and e[0] <= cfg.max_truncation for e in extents], bool)
    labelled &= (dist <= cfg.label_range) & (1.0 - hidden_fraction >= cfg.min_visible_share)
    area = np.array(
        [(e[1][2] - e[1][0]) * (e[1][3] - e[1][1]) if e[1] is not None else 0.0 for e in extents]
    )
    labelled &= (1.0 - hidden_fraction) * area >= cfg.min_visible_area
    order = np.concatenate([np.flatnonzero(labelled), np.flatnonzero(~labelled)]).astype(int)
    objects = [objects[i] for i in order]
    boxes, labelled, fine, hidden_fraction = (
        boxes[order],
        labelled[order],
        fine[order],
        hidden_fraction[order],
    )
    extents = [extents[i] for i in order]
    new_id = np.empty(len(order), np.int32)
    new_id[order] = np.arange(len(order))
    groups = np.where(groups >= 0, new_id[np.maximum(groups, 0)] if len(order) else groups, groups)
    occlusion = np.array(
        [
            occlusion_level(h, n, cfg.occlusion_thresholds)
            for h, n in zip(hidden_fraction, fine[:, 0], strict=True)
        ],
        np.int8,
    )

    sensor = cfg.sensor
    grid = rc.make_ray_grid(sensor.elevations(), sensor.azimuth_resolution)
    ground_t = tr.cast_terrain(terrain, grid, sensor.max_range)
    hits, alone = rc.cast_scene(grid, kinds, rows, groups, ground_t, prim_boxes)

    # ---- returns
    t = hits.t
    has = np.isfinite(t) & (t >= sensor.min_range) & (t <= sensor.max_range)
    ri, ci = np.nonzero(has)
    rng_t = t[ri, ci]
    dirs = grid.dirs[ri, ci]
    pts = dirs * rng_t[:, None]
    prim = hits.primitive[ri, ci]
    normal = np.zeros_like(pts)
    alb = np.zeros(len(pts))
    drop = np.zeros(len(pts))
    on_ground = prim < 0
    normal[on_ground] = tr.terrain_normal(terrain, pts[on_ground, 0], pts[on_ground, 1])
    alb[on_ground] = tr.terrain_albedo(terrain, pts[on_ground, 0], pts[on_ground, 1])
    order_p = np.argsort(prim, kind="stable")
    uniq, starts = np.unique(prim[order_p], return_index=True)
    ends = np.append(starts[1:], len(order_p))
    for p_id, a0, a1 in zip(uniq, starts, ends, strict=True):
        if p_id < 0:
            continue
        m = order_p[a0:a1]
        normal[m] = pr.normals(int(kinds[p_id]), rows[p_id], pts[m])
    alb[~on_ground] = albedo[prim[~on_ground]]
    drop[~on_ground] = dropout[prim[~on_ground]]
    cos_i = np.clip(np.abs(np.einsum("ij,ij->i", normal, dirs)), 1e-3, 1.0)
    power = (
        np.maximum(alb, 1e-4)
        * cos_i
        * (sensor.detect_range_ref / rng_t) ** 2
        / sensor.detect_albedo_ref
    )
    p_detect = (
        (1 - sensor.dropout) * (1 - drop) / (1 + np.exp(-np.log(power) / sensor.detect_softness))
    )
    keep = rng.random(len(pts)) < p_detect
    noisy = rng_t + rng.normal(0, sensor.range_noise_std, len(rng_t))
    refl = np.clip(
        alb * (0.75 + 0.25 * cos_i) + rng.normal(0, sensor.reflectance_noise_std, len(pts)), 0, 1
    )
    points = np.column_stack([dirs * noisy[:, None], refl]).astype(np.float32)[keep]
    point_prim = np.where(on_ground, -1, prim)[keep].astype(np.int32)
    point_obj = np.where(on_ground, GROUND_ID, groups[np.maximum(prim, 0)])[keep].astype(np.int32)

    # ---- per-object visibility (geometric: before detection and dropout)
    m_obj = len(objects)
    rays_alone = np.zeros(m_obj, np.int64)
    rays_visible = np.zeros(m_obj, np.int64)
    hidden_pts, hidden_obj = [], []
    for gid in range(m_obj):
        cast = alone[gid]
        ix = np.ix_(cast.rows, cast.cols)
        in_range = (cast.t >= sensor.min_range) & (cast.t <= sensor.max_range)
        hit_alone = np.isfinite(cast.t) & (cast.t < ground_t[ix]) & in_range
        scene_prim = hits.primitive[ix]
        visible = hit_alone & (scene_prim >= 0) & (groups[np.maximum(scene_prim, 0)] == gid)
        rays_alone[gid] = hit_alone.sum()
        rays_visible[gid] = visible.sum()
        if labelled[gid]:
            hid = hit_alone & ~visible
            d = grid.dirs[ix][hid]
            hidden_pts.append(d * cast.t[hid][:, None])
            hidden_obj.append(np.full(len(d), gid, np.int32))

    # ---- labels
    n_lab = int(labelled.sum())
    labels = kitti_labels(
        boxes[:n_lab],
        [o.shape.name for o in objects[:n_lab]],
        extents[:n_lab],
        occlusion[:n_lab],
        calib,
    )

    gt = {
        "version": np.array(GENERATOR_VERSION),
        "terrain": terrain,
        "point_object": point_obj,
        "point_primitive": point_prim,
        "point_beam": ri[keep].astype(np.uint8),
        "point_column": ci[keep].astype(np.uint16),
        "prim_kind": kinds,
        "prim_params": rows,
        "prim_group": groups,
        "prim_albedo": albedo,
        "prim_dropout": dropout,
        "object_class": np.array([CLASSES_7.index(o.shape.name) for o in objects], np.int8),
        "object_subtype": np.array([o.shape.subtype for o in objects], dtype="U16"),
        "object_zone": np.array([o.zone for o in objects], dtype="U16"),
        "object_box": boxes,
        "object_labelled": labelled,
        "object_truncation": np.array([e[0] for e in extents]),
        "object_rays_alone": rays_alone,
        "object_rays_visible": rays_visible,
        "object_fine_alone": fine[:, 0],
        "object_fine_visible": fine[:, 1],
        "object_hidden_fraction": hidden_fraction,
        "object_occlusion": occlusion,
        "hidden_points": (np.concatenate(hidden_pts) if hidden_pts else np.zeros((0, 3))).astype(
            np.float32
        ),
        "hidden_object": np.concatenate(hidden_obj) if hidden_obj else np.zeros(0, np.int32),
        "beam_elevations": grid.elevations,
        "azimuth_resolution": np.array(grid.resolution),
    }
    return FrameData(points, tuple(labels), calib, gt)
