"""One synthetic street scene: layout, objects, clutter, lidar scan, KITTI labels and ground truth.

Everything about a frame follows from ``(seed, frame index, SceneConfig)`` through
:func:`render_frame`; nothing depends on how many frames are generated together.

Scene: a street (see :mod:`terrain`) whose centreline runs near the sensor's +x axis, in half of
the frames with a cross street ahead. Buildings, hedges, fences or open ground line both sides
(leaving the cross street free); lamp posts, sign posts, trees, bins, bollards and benches stand on
the sidewalks (all of it unlabelled "clutter"). Labelled objects of the seven classes are placed
where they occur: vehicles in lanes, parked in rows along the curbs (and in parking lots off open
sides) and crossing at the intersection, trams on the centre tracks, beside the street or
crossing, pedestrians on sidewalks (in groups) or crossing, cyclists at the road edge, misc things
on sidewalks and in parking lanes. Objects are drawn with the configured class shares in the
camera's field of view (and a few more elsewhere, so that the 360 deg scan is full), sizes drawn
around KITTI's per-class statistics (shape variants follow the size: MPVs are low vans,
semi-trailers long trucks), without overlap.

Sensor: a Velodyne HDL-64E at the origin, 1.73 m above the ground; each ray returns its nearest
hit (analytic ray casting), subject to range limits, a detection probability that falls with
range, darkness and grazing incidence, material dropout (glass, spokes, foliage), random dropout
and Gaussian range noise. Reflectance is the surface albedo shaded by incidence, plus noise.

Labels (KITTI's ``label_2`` format, no DontCare): like KITTI's annotators, who label what they
can see in the image (and mark far, barely visible objects DontCare), an object is labelled when
its box is at most ``max_truncation`` outside the image, it lies within ``label_range``, at least
``min_visible_share`` of it is visible and its visible part covers at least ``min_visible_area``
px of the image (visible share x area of its 2D box); in the rectified camera frame of a fixed
KITTI calibration. ``truncated`` is the share of the box's
volume (a 5^3 grid of points) outside the image. ``occluded`` is measured from the sensor (0.3 m
behind the camera): a grid of ``visibility_rays`` directions (32 x 24, much finer than the lidar,
so that it does not depend on range) spans the object's angular extent; the object is cast alone
(ground kept, nothing else) and in the scene, and the hidden share is ``1 - seen / alone`` over
the rays that hit it alone. Level 0 for a share below ``occlusion_thresholds[0]``, 1 below
``[1]``, 2 below ``[2]``, else 3 (also 3 when no ray reaches it). Defaults (0.1, 0.5, 0.9): under
10 % hidden "fully visible", up to half "partly", up to 90 % "largely", beyond "unknown".

Ground truth per frame (see :data:`generate.GROUNDTRUTH_KEYS`): the ground's parameters, every
primitive, which object / primitive each scan point hit, each object's tight box, visibility
counts (fine rays and lidar rays), and the *hidden points*: where the lidar's rays would meet each
labelled object cast alone but something else is nearer in the scene (noise-free).
"""

from __future__ import annotations

import numpy as np

from occjax.synthetic.labels import kitti_calib
from occjax.synthetic.layout import sample_clutter, sample_street
from occjax.synthetic.objects import sample_objects
from occjax.synthetic.render import FrameData, render_placed
from occjax.synthetic.settings import SceneConfig


def frame_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
    """The generator of frame ``index`` (stream 0: the scene; 1: its train/val assignment)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), int(stream)]))


def render_frame(seed: int, index: int, cfg: SceneConfig) -> FrameData:
    """Builds, casts and labels frame ``index`` of the dataset with ``seed``."""
    rng = frame_rng(seed, index)
    calib = kitti_calib()
    street = sample_street(rng, cfg)
    clutter = sample_clutter(rng, cfg, street)
    objects = sample_objects(rng, cfg, street, clutter, calib)
    return render_placed(rng, cfg, street.terrain, objects, clutter)
