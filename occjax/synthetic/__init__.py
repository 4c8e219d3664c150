"""Synthetic lidar street scenes written as a KITTI object dataset, with their hidden ground truth.

Real KITTI cannot be downloaded everywhere; these scenes let the loader, inspector and training
run unchanged. Each frame is a street with sloped, undulating ground, curbs and raised sidewalks,
clutter that occludes (buildings, hedges, fences, trees, poles, furniture) and objects of KITTI's
seven classes built from primitives, ray cast analytically as a Velodyne HDL-64E sees them.

    from occjax.synthetic import generate_dataset, SceneConfig, load_groundtruth
    root = generate_dataset("data/synthetic", 500, seed=0)

or ``python -m occjax.synthetic --out data/synthetic --frames 500 --seed 0``.

Modules: :mod:`.primitives` (convex primitives), :mod:`.raycast` (ray grid, casting),
:mod:`.terrain` (ground height field), :mod:`.shapes` (class shapes and clutter), :mod:`.settings`
(sensor and scene settings), :mod:`.layout` (street, ground, clutter), :mod:`.objects` (labelled
objects' classes, sizes and places), :mod:`.labels` (calibration, KITTI labels), :mod:`.render`
(scan, labels and ground truth of placed shapes), :mod:`.scene` (one frame from seed, index and
settings), :mod:`.generate` (files, manifest, ground truth, CLI).
"""

from occjax.synthetic.generate import (
    GROUNDTRUTH_KEYS,
    MANIFEST_NAME,
    GroundTruth,
    dataset_statistics,
    frame_split,
    generate_dataset,
    load_groundtruth,
    read_manifest,
    write_frame,
    write_frame_data,
)
from occjax.synthetic.labels import kitti_calib, occlusion_level
from occjax.synthetic.render import CLUTTER_ID, GROUND_ID, FrameData
from occjax.synthetic.scene import render_frame
from occjax.synthetic.settings import GENERATOR_VERSION, SceneConfig, SensorConfig
from occjax.synthetic.terrain import terrain_height

__all__ = [
    "CLUTTER_ID",
    "GROUND_ID",
    "GROUNDTRUTH_KEYS",
    "MANIFEST_NAME",
    "FrameData",
    "GroundTruth",
    "SceneConfig",
    "SensorConfig",
    "dataset_statistics",
    "frame_split",
    "generate_dataset",
    "kitti_calib",
    "load_groundtruth",
    "occlusion_level",
    "read_manifest",
    "render_frame",
    "terrain_height",
    "write_frame",
]
