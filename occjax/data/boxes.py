"""3D boxes in the velodyne frame, their conversion from and to KITTI camera labels, points-in-box.

A box is a row of 7 numbers ``(x, y, z, l, w, h, yaw)``: the geometric centre in the velodyne
frame (m), the length along the box's heading, the width across it and the height (m), and the
heading's angle about the velodyne +z axis from +x (rad). Boxes stay upright in the velodyne frame.

``points_in_boxes`` and ``box_corners`` accept NumPy or JAX arrays and return the same kind, so the
data layer and jitted code share one definition.

Box noise (:class:`BoxNoise`, :func:`perturb_boxes`, :func:`perturb_frame`): labelled boxes
jittered as a detector's boxes would be, to test whether an input needs the exact labelled box.
Each box gets independent Gaussian errors: the centre moves by N(0, centre_m^2) along each of
x, y and z (m); each of l, w, h is multiplied by 1 + N(0, size_frac^2) (floored at
:data:`MIN_SIZE_FACTOR`); the yaw turns by N(0, yaw_deg^2) degrees and is wrapped to [-pi, pi).
The draws of a frame come from (seed, frame number) only (:func:`box_noise_draws`), object i
taking row i, so a box's noise does not depend on the other frames evaluated with it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occjax.data.kitti import Calib, Frame, ObjectLabel

BOX_DIM = 7  # x, y, z, l, w, h, yaw
# a size factor 1 + N(0, s^2) is floored here so that a box never collapses (never reached for
# s <= 0.1: 9 standard deviations)
MIN_SIZE_FACTOR = 0.1


def _xp(*arrays):
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def labels_to_boxes(labels: Sequence[ObjectLabel], calib: Calib) -> np.ndarray:
    """KITTI camera-frame labels -> (M, 7) float64 velodyne-frame boxes (see module docstring).

    The heading is mapped through the full calibration rather than the usual ``-ry - pi/2``
    shortcut, so slightly tilted calibrations stay exact in the ground plane.
    """
    if not labels:
        return np.zeros((0, BOX_DIM))
    h, w, l = (np.array([lab.dimensions[i] for lab in labels]) for i in range(3))
    bottom = np.array([lab.location for lab in labels], dtype=np.float64)
    ry = np.array([lab.rotation_y for lab in labels], dtype=np.float64)
    centre_rect = bottom - np.stack([np.zeros_like(h), h / 2, np.zeros_like(h)], axis=1)
    rect_to_velo = calib.rect_to_velo
    centre = centre_rect @ rect_to_velo[:3, :3].T + rect_to_velo[:3, 3]
    heading_cam = np.stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)], axis=1)
    heading = heading_cam @ rect_to_velo[:3, :3].T
    yaw = np.arctan2(heading[:, 1], heading[:, 0])
    return np.column_stack([centre, l, w, h, yaw])


def boxes_to_camera(boxes: np.ndarray, calib: Calib) -> dict[str, np.ndarray]:
    """(M, 7) velodyne boxes -> camera-frame label fields.

    Returns a dict with 'location' (M, 3) bottom centre in rectified camera coordinates (m),
    'dimensions' (M, 3) as (h, w, l), and 'rotation_y' (M,) in [-pi, pi).
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, BOX_DIM)
    velo_to_rect = calib.velo_to_rect
    centre = boxes[:, :3] @ velo_to_rect[:3, :3].T + velo_to_rect[:3, 3]
    l, w, h, yaw = boxes[:, 3], boxes[:, 4], boxes[:, 5], boxes[:, 6]
    bottom = centre + np.stack([np.zeros_like(h), h / 2, np.zeros_like(h)], axis=1)
    heading = (
        np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1) @ velo_to_rect[:3, :3].T
    )
    ry = np.arctan2(-heading[:, 2], heading[:, 0])
    ry = (ry + np.pi) % (2 * np.pi) - np.pi
    return {"location": bottom, "dimensions": np.column_stack([h, w, l]), "rotation_y": ry}


def points_to_box_frame(points, boxes):
    """Coordinates of points in each box's own frame.

    Args:
      points: (N, >=3) array, velodyne frame, m.
      boxes: (M, 7) boxes.
    Returns:
      (M, N, 3): along the heading, across it, and up, relative to each box centre, m.
    """
    xp = _xp(points, boxes)
    rel = points[None, :, :3] - boxes[:, None, :3]
    c, s = xp.cos(boxes[:, 6])[:, None], xp.sin(boxes[:, 6])[:, None]
    u = c * rel[..., 0] + s * rel[..., 1]
    v = -s * rel[..., 0] + c * rel[..., 1]
    return xp.stack([u, v, rel[..., 2]], axis=-1)


def points_in_boxes(points, boxes, margin: float = 0.0):
    """(M, N) bool: point n lies inside box m (faces included), each side grown by ``margin`` m."""
    local = points_to_box_frame(points, boxes)
    half = boxes[:, None, 3:6] / 2 + margin
    xp = _xp(points, boxes)
    return xp.all(xp.abs(local) <= half, axis=-1)


def box_corners(boxes):
    """(M, 8, 3) corners of each box in the velodyne frame; the first 4 are the bottom face."""
    xp = _xp(boxes)
    signs = np.array(
        [
            [1, 1, -1],
            [1, -1, -1],
            [-1, -1, -1],
            [-1, 1, -1],
            [1, 1, 1],
            [1, -1, 1],
            [-1, -1, 1],
            [-1, 1, 1],
        ],
        dtype=np.float64,
    )
    local = signs[None] * boxes[:, None, 3:6] / 2
    c, s = xp.cos(boxes[:, 6])[:, None], xp.sin(boxes[:, 6])[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return xp.stack([x, y, local[..., 2]], axis=-1) + boxes[:, None, :3]


def project_velo_to_image(points: np.ndarray, calib: Calib) -> np.ndarray:
    """(N, 3) velodyne points -> (N, 3) image u, v (px) and depth along the camera axis (m)."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    rect = pts @ calib.velo_to_rect[:3, :3].T + calib.velo_to_rect[:3, 3]
    hom = np.column_stack([rect, np.ones(len(rect))]) @ calib.P2.T
    depth = hom[:, 2]
    return np.column_stack([hom[:, 0] / depth, hom[:, 1] / depth, depth])


def box_bottom_z(boxes) -> np.ndarray:
    """(M,) height of each box's bottom face in the velodyne frame, m."""
    return boxes[:, 2] - boxes[:, 5] / 2


# ------------------------------------------------------------------------------- box noise


class BoxNoise(NamedTuple):
    """Standard deviations of the box noise (module docstring): centre offset per axis (m),
    relative size error per dimension (fraction), yaw error (degrees)."""

    centre_m: float = 0.0
    size_frac: float = 0.0
    yaw_deg: float = 0.0

    @property
    def is_zero(self) -> bool:
        return self.centre_m == 0 and self.size_frac == 0 and self.yaw_deg == 0

    def describe(self) -> str:
        return f"{self.centre_m:g} m / {100 * self.size_frac:g} % / {self.yaw_deg:g} deg"


def parse_box_noise(text: str) -> BoxNoise:
    """``'CENTRE_M,SIZE_FRAC,YAW_DEG'`` (e.g. ``'0.2,0.1,5'``) -> BoxNoise; ValueError naming
    the text unless it is three finite numbers >= 0."""
    parts = str(text).split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 3 or not all(np.isfinite(v) and v >= 0 for v in values):
        raise ValueError(f"box noise {text!r}: expected CENTRE_M,SIZE_FRAC,YAW_DEG, three "
                         "numbers >= 0 (e.g. 0.2,0.1,5: 0.2 m, 10 %, 5 degrees)")
    return BoxNoise(*values)


def box_noise_draws(seed: int, frame_id: str, m: int) -> np.ndarray:
    """(m, 7) float64 standard normal draws of a frame's boxes, from (seed, frame number) only;
    row i is the same whatever ``m`` (the generator's stream is filled row by row)."""
    rng = np.random.default_rng([int(seed), int(frame_id)])
    return rng.standard_normal((int(m), BOX_DIM))


def wrap_angle(a):
    """Angles (rad) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def perturb_boxes(boxes: np.ndarray, noise: BoxNoise, draws: np.ndarray) -> np.ndarray:
    """(M, 7) boxes jittered by ``noise`` (module docstring) with the standard normal ``draws``
    (M, 7): columns 0-2 the centre's, 3-5 the sizes', 6 the yaw's (the draws' column 6; the
    others unused). Zero noise returns the boxes unchanged (float64)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, BOX_DIM)
    draws = np.asarray(draws, np.float64)
    if draws.shape != boxes.shape:
        raise ValueError(f"perturb_boxes: draws of shape {draws.shape} for boxes {boxes.shape}")
    if noise.is_zero:
        return boxes.copy()
    out = boxes.copy()
    out[:, :3] += noise.centre_m * draws[:, :3]
    out[:, 3:6] *= np.maximum(1.0 + noise.size_frac * draws[:, 3:6], MIN_SIZE_FACTOR)
    out[:, 6] = wrap_angle(out[:, 6] + np.radians(noise.yaw_deg) * draws[:, 6])
    return out


def relabel(labels: Sequence[ObjectLabel], boxes: np.ndarray, calib: Calib
            ) -> list[ObjectLabel]:
    """The labels with their geometry (location, dimensions, rotation_y) replaced by the (M, 7)
    velodyne ``boxes`` (one per label), every other field kept."""
    cam = boxes_to_camera(boxes, calib)
    return [dataclasses.replace(lab, location=tuple(float(v) for v in loc),
                                dimensions=tuple(float(v) for v in dims), rotation_y=float(ry))
            for lab, loc, dims, ry in zip(labels, cam["location"], cam["dimensions"],
                                          cam["rotation_y"], strict=True)]


def perturb_frame(frame: Frame, noise: BoxNoise, seed: int = 0) -> Frame:
    """The frame with every non-DontCare label's box perturbed (:func:`perturb_boxes` with
    :func:`box_noise_draws` of (seed, frame), object i taking row i), DontCare lines and all
    other fields kept: everything computed from the frame's labels (the points in the box,
    occlusion, samples) then sees the perturbed box. Zero noise returns the frame itself."""
    if noise.is_zero:
        return frame
    kept = [i for i, lab in enumerate(frame.labels) if lab.type != "DontCare"]
    if not kept:
        return frame
    objects = [frame.labels[i] for i in kept]
    boxes = labels_to_boxes(objects, frame.calib)
    moved = relabel(objects, perturb_boxes(boxes, noise, box_noise_draws(
        seed, frame.frame_id, len(objects))), frame.calib)
    labels = list(frame.labels)
    for i, lab in zip(kept, moved, strict=True):
        labels[i] = lab
    return dataclasses.replace(frame, labels=tuple(labels))
