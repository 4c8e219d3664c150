"""KITTI labels of a synthetic frame: the fixed calibration, image extents, occlusion levels.

See :mod:`.scene` for the label rules (which objects are labelled, what ``truncated`` and
``occluded`` measure).
"""

from __future__ import annotations

import numpy as np

from occjax.data.boxes import boxes_to_camera, project_velo_to_image
from occjax.data.kitti import Calib, ObjectLabel

# KITTI's calibration of drive 2011_09_26 (the common object-benchmark calibration).
KITTI_P2 = np.array(
    [
        [7.070493e02, 0.0, 6.040814e02, 4.575831e01],
        [0.0, 7.070493e02, 1.805066e02, -3.454157e-01],
        [0.0, 0.0, 1.0, 4.981016e-03],
    ]
)
KITTI_R0_RECT = np.array(
    [
        [9.999128e-01, 1.009263e-02, -8.511932e-03],
        [-1.012729e-02, 9.999406e-01, -4.037671e-03],
        [8.470675e-03, 4.123522e-03, 9.999556e-01],
    ]
)
KITTI_TR_VELO_TO_CAM = np.array(
    [
        [6.927964e-03, -9.999722e-01, -2.757829e-03, -2.457729e-02],
        [-1.162982e-03, 2.749836e-03, -9.999955e-01, -6.127237e-02],
        [9.999753e-01, 6.931141e-03, -1.143899e-03, -3.321029e-01],
    ]
)
IMAGE_SIZE = (1242, 375)  # width, height, px


def kitti_calib() -> Calib:
    """The fixed KITTI-typical calibration every synthetic frame uses."""
    return Calib(
        P2=KITTI_P2.copy(), R0_rect=KITTI_R0_RECT.copy(), Tr_velo_to_cam=KITTI_TR_VELO_TO_CAM.copy()
    )


def occlusion_level(hidden_fraction: float, rays_alone: int, thresholds) -> int:
    """KITTI occlusion level 0..3 from the share of the object hidden from the sensor."""
    if rays_alone == 0:
        return 3
    for level, limit in enumerate(thresholds):
        if hidden_fraction < limit:
            return level
    return 3


def image_extent(
    box7: np.ndarray, calib: Calib
) -> tuple[float, tuple[float, float, float, float] | None]:
    """(truncation, 2D box or None) of a velodyne box in the image.

    Truncation is the share of a 5x5x5 grid of points through the box (corners included) that does
    not project into the image (behind the camera counts as outside). The 2D box bounds the
    projections of the grid points in front of the camera, clipped to the image.
    """
    g = np.linspace(-0.5, 0.5, 5)
    local = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) * box7[3:6]
    c, s = np.cos(box7[6]), np.sin(box7[6])
    pts = np.column_stack(
        [c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]]
    )
    pts = pts + box7[:3]
    uvd = project_velo_to_image(pts, calib)
    front = uvd[:, 2] > 0.1
    inside = (
        front
        & (uvd[:, 0] >= 0)
        & (uvd[:, 0] < IMAGE_SIZE[0])
        & (uvd[:, 1] >= 0)
        & (uvd[:, 1] < IMAGE_SIZE[1])
    )
    trunc = 1.0 - inside.mean()
    if not inside.any():
        return trunc, None
    u, v = uvd[front, 0], uvd[front, 1]
    bbox = (
        float(np.clip(u.min(), 0, IMAGE_SIZE[0] - 1)),
        float(np.clip(v.min(), 0, IMAGE_SIZE[1] - 1)),
        float(np.clip(u.max(), 0, IMAGE_SIZE[0] - 1)),
        float(np.clip(v.max(), 0, IMAGE_SIZE[1] - 1)),
    )
    return trunc, bbox


def kitti_labels(
    boxes: np.ndarray, names: list[str], extents: list, occlusion: np.ndarray, calib: Calib
) -> list[ObjectLabel]:
    """The label file's objects of L labelled objects, in their order.

    ``boxes``: (L, 7) velodyne boxes; ``names``: their classes; ``extents``: their
    :func:`image_extent` (truncation, 2D box); ``occlusion``: (L,) levels of
    :func:`occlusion_level`.
    """
    labels = []
    cam = boxes_to_camera(boxes, calib)
    for i in range(len(names)):
        loc = cam["location"][i]
        ry = float(cam["rotation_y"][i])
        alpha = ry - np.arctan2(loc[0], loc[2])
        alpha = float((alpha + np.pi) % (2 * np.pi) - np.pi)
        trunc, bbox = extents[i]
        labels.append(
            ObjectLabel(
                type=names[i],
                truncated=float(trunc),
                occluded=int(occlusion[i]),
                alpha=alpha,
                bbox=bbox,
                dimensions=tuple(float(v) for v in cam["dimensions"][i]),
                location=tuple(float(v) for v in loc),
                rotation_y=ry,
            )
        )
    return labels
