"""The paper's occlusion procedure written literally in NumPy: the slow reference.

Every point P of a scan marches along the ray O->P, ``Q_k = P (L + k s) / L`` for k = 1, 2, ...,
until a step falls below the ground (``Q_k.z < ground height + ground_clearance``) or beyond
``max_range``; the steps
inside a box are that box's occluded points, self-occluded where P lies in the box grown by
``self_margin`` (obstacle-occluded otherwise). The ground height is computed here in float64
from the documented model (``occjax.ground``'s docstring), independently of the JAX code.

The tests and ``python -m occjax.bench occlusion`` compare the fast path (``occjax.frame``) with
these functions. About a second per real KITTI scan.
"""

from __future__ import annotations

import numpy as np

from occjax.data.boxes import points_in_boxes
from occjax.ground import PlaneGround
from occjax.occlusion import BoxRays, OcclusionConfig, RayPool


def ground_height(model, xy: np.ndarray) -> np.ndarray:
    """Height (m) of a PolarGround / PlaneGround (or None: -inf) at xy (..., 2), float64."""
    if model is None:
        return np.full(np.shape(xy)[:-1], -np.inf)
    if isinstance(model, PlaneGround):
        c = np.asarray(model.coef, np.float64)
        return c[0] * xy[..., 0] + c[1] * xy[..., 1] + c[2]
    h = np.asarray(model.heights, np.float64)
    centres = np.asarray(model.bin_centres, np.float64)
    sectors = h.shape[0]
    r = np.hypot(xy[..., 0], xy[..., 1])
    u = (np.arctan2(xy[..., 1], xy[..., 0]) + np.pi) * (sectors / (2 * np.pi)) - 0.5
    f = np.floor(u)
    w = u - f
    s0 = np.mod(f.astype(np.int64), sectors)
    s1 = np.mod(s0 + 1, sectors)
    b0 = np.clip(np.searchsorted(centres, r, side="right") - 1, 0, len(centres) - 2)
    t = np.clip((r - centres[b0]) / (centres[b0 + 1] - centres[b0]), 0.0, 1.0)

    def along(s):
        return (1 - t) * h[s, b0] + t * h[s, b0 + 1]

    return (1 - w) * along(s0) + w * along(s1)


def march(
    points: np.ndarray, boxes: np.ndarray, ground, config: OcclusionConfig | None = None
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Marches every ray of the scan.

    Args:
      points: (N, >=3) scan, velodyne frame, m. boxes: (M, 7) (x, y, z, l, w, h, yaw).
      ground: PolarGround, PlaneGround or None. config: step, max_range, min_point_distance,
        self_margin, ground_clearance (default OcclusionConfig()).
    Returns:
      (measured (M,) int64 points in each box, per box an (n, 6) array of its occluded points:
      ray point index, step k, x, y, z, self flag (1: self-occluded, 0: obstacle)).
    """
    config = OcclusionConfig() if config is None else config
    p = np.asarray(points, np.float64)[:, :3]
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    dist = np.linalg.norm(p, axis=1)
    measured = points_in_boxes(p, boxes).sum(axis=1).astype(np.int64)
    self_rays = points_in_boxes(p, boxes, margin=config.self_margin)
    found: list[list[np.ndarray]] = [[] for _ in boxes]
    alive = np.nonzero(dist >= config.min_point_distance)[0]
    k = 1
    while len(alive):
        t = dist[alive] + k * config.step
        q = p[alive] * (t / dist[alive])[:, None]
        floor = ground_height(ground, q[:, :2]) + config.ground_clearance
        keep = (q[:, 2] >= floor) & (t <= config.max_range)
        alive, q = alive[keep], q[keep]
        hit = points_in_boxes(q, boxes)
        for m in range(len(boxes)):
            sel = hit[m]
            if sel.any():
                idx = alive[sel]
                found[m].append(
                    np.column_stack([idx, np.full(len(idx), k), q[sel], self_rays[m, idx]])
                )
        k += 1
    return measured, [np.concatenate(f) if f else np.zeros((0, 6)) for f in found]


def reference_counts(
    points: np.ndarray, boxes: np.ndarray, ground, config: OcclusionConfig | None = None
) -> np.ndarray:
    """(M, 3) int64 measured, obstacle-occluded and self-occluded point counts of each box."""
    measured, found = march(points, boxes, ground, config)
    out = np.zeros((len(measured), 3), np.int64)
    out[:, 0] = measured
    for m, f in enumerate(found):
        out[m, 2] = int(f[:, 5].sum()) if len(f) else 0
        out[m, 1] = len(f) - out[m, 2]
    return out


def chunk_rays(pool: RayPool, rows: np.ndarray, n_ray_slots: int) -> BoxRays:
    """``occjax.occlusion.box_rays`` of the pool's rows ``rows`` (c,) in NumPy: the reference
    of the compaction ``occjax.frame.occlude_frame`` runs on the device (the first
    ``n_ray_slots`` rays of each box in pool order, the same float32 values). ``pool``: a
    RayPool on the host (``jax.device_get``). Returns host arrays.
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
