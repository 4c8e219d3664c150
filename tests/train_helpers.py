"""Tiny in-memory datasets and configs for the training tests (no KITTI, no preprocessing)."""

from __future__ import annotations

import ml_collections
import numpy as np

from occjax.input_pipeline import Objects


def shapes_dataset(n: int, num_points: int, seed: int, num_classes: int = 3) -> Objects:
    """``n`` objects of ``num_classes`` separable shapes, random size / heading, 4 channels.

    class 0: points on a sphere of radius ~0.8 m; class 1: a thin vertical pole 2 m high;
    class 2: a flat 3 m x 1.5 m slab. o = 1 on a random quarter of the points.
    """
    rng = np.random.default_rng(seed)
    labels = np.arange(n) % num_classes
    rng.shuffle(labels)
    pts = np.zeros((n, num_points, 4), np.float32)
    for i, c in enumerate(labels):
        u = rng.normal(size=(num_points, 3))
        if c == 0:
            xyz = 0.8 * u / np.linalg.norm(u, axis=1, keepdims=True)
        elif c == 1:
            xyz = np.stack([0.05 * u[:, 0], 0.05 * u[:, 1], rng.uniform(-1, 1, num_points)], 1)
        else:
            xyz = np.stack(
                [
                    rng.uniform(-1.5, 1.5, num_points),
                    rng.uniform(-0.75, 0.75, num_points),
                    0.03 * u[:, 2],
                ],
                1,
            )
        yaw = rng.uniform(0, 2 * np.pi)
        rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        pts[i, :, :3] = (xyz * rng.uniform(0.8, 1.2)) @ rot.T
        pts[i, :, 3] = rng.random(num_points) < 0.25
    mask = np.ones((n, num_points), bool)
    mask[:, num_points - 3 :] = rng.random((n, 3)) < 0.5  # some padding
    return Objects(
        points=pts,
        mask=mask,
        labels=labels.astype(np.int32),
        occluded=(np.arange(n) % 4).astype(np.int8),
        frame_ids=np.array([f"{i // 4:06d}" for i in range(n)]),
        index=(np.arange(n) % 4).astype(np.int32),
    )


def tiny_config(num_classes: int = 3, epochs: int = 4) -> ml_collections.ConfigDict:
    """A config with every field train_and_evaluate reads for in-memory datasets."""
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.config_name = "tiny"
    c.config_arg = ""
    c.input = "occ"
    c.data = ml_collections.ConfigDict({"num_classes": num_classes, "min_points": 1,
                                        "frame": "centred"})
    c.model = ml_collections.ConfigDict(
        {
            "name": "pointnet",
            "width": 0.0625,
            "dropout_rate": 0.3,
            "regularizer_weight": 0.001,
        }
    )
    c.train = ml_collections.ConfigDict(
        {
            "epochs": epochs,
            "batch_size": 16,
            "lr": 3e-3,
            "lr_decay_rate": 0.7,
            "lr_decay_every_samples": 2000,
            "lr_min": 1e-5,
            "class_weighting": "none",
            "host_sync_every_steps": 4,
            "augment": {
                "rotate": True,
                "scale_min": 0.9,
                "scale_max": 1.1,
                "jitter_sigma": 0.01,
                "jitter_clip": 0.05,
            },
        }
    )
    c.eval = ml_collections.ConfigDict({"batch_size": 32})
    c.distributed = ml_collections.ConfigDict(
        {"initialize": False, "coordinator_address": "", "num_processes": 0, "process_id": -1}
    )
    return c
