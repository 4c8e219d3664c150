"""Promises that one-line slips elsewhere in the pipeline broke without a test noticing: the
ground's cross-sector precision weighting, the distance bands of ``evaluate``'s summary, and
the best epoch on a tie (the earliest, in the training loop and in the checkpoints).

References: a per-cell NumPy loop of the documented fusion formula, hand-placed objects on the
band edges, and a training run whose validation scores are set by hand.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import shapes_dataset, tiny_config  # noqa: E402

from occjax import evaluate, ground, models, train  # noqa: E402
from occjax.checkpoints import Checkpoints, TrainState  # noqa: E402

# ----------------------------------------------------------------------------- ground fusion


def test_fuse_sectors_is_the_precision_weighted_average_over_neighbours():
    """Each cell: sum over |k| <= fuse_sectors of w_k / (var + noise^2) * h of sector s + k
    (wrapping), over the sum of those weights; w_k = exp(-0.5 (centre k 2pi/S / length)^2).
    Variances spread over four decades, so a weight taken from the wrong sector shows."""
    rng = np.random.default_rng(0)
    s_count, b_count = 12, 5
    config = ground.GroundConfig(num_sectors=s_count, fuse_sectors=2, fuse_length=3.0,
                                 noise_std=0.05, fuse_above_scale=0.0)
    heights = rng.uniform(-2.0, -1.4, (s_count, b_count)).astype(np.float32)
    variance = (10.0 ** rng.uniform(-4, 0, (s_count, b_count))).astype(np.float32)
    centres = np.array([4.0, 8.0, 12.0, 20.0, 35.0], np.float32)
    got_h, got_v = (np.asarray(v) for v in ground.fuse_sectors(heights, variance, centres, config))
    want_h = np.zeros((s_count, b_count))
    want_v = np.zeros((s_count, b_count))
    for s in range(s_count):
        for b in range(b_count):
            num = den = 0.0
            for k in range(-2, 3):
                t = (s + k) % s_count
                lateral = centres[b] * k * 2 * math.pi / s_count
                w = math.exp(-0.5 * (lateral / 3.0) ** 2)
                prec = w / (float(variance[t, b]) + 0.05**2)
                num += prec * float(heights[t, b])
                den += prec
            want_h[s, b], want_v[s, b] = num / den, 1.0 / den
    np.testing.assert_allclose(got_h, want_h, rtol=0, atol=2e-5)
    np.testing.assert_allclose(got_v, want_v, rtol=2e-4)
    # off: unchanged
    off = ground.GroundConfig(num_sectors=s_count, fuse_sectors=0)
    same_h, same_v = ground.fuse_sectors(heights, variance, centres, off)
    np.testing.assert_array_equal(np.asarray(same_h), heights)
    np.testing.assert_array_equal(np.asarray(same_v), variance)


# ----------------------------------------------------------------------------- distance bands


def test_distance_bands_are_half_open_on_the_far_side():
    """Bands 0-20 / 20-40 / 40+ m partition the distances: an object at exactly 20 m is in
    20-40, one at exactly 40 m in 40+ (each band [lo, hi))."""
    distances = [0.0, 5.0, 19.999, 20.0, 20.001, 39.999, 40.0, 75.0]
    right = [True, False, True, True, False, True, True, False]
    rows = [{"frame": "000000", "index": i, "type": "Car", "truth": "Car",
             "predicted": "Car" if ok else "Pedestrian", "kitti_occluded": 0, "distance": d,
             "in_metrics": True, "n_overflow": 0}
            for i, (d, ok) in enumerate(zip(distances, right, strict=True))]
    summary = evaluate.summarise_objects(rows, ["Car", "Pedestrian"])
    bands = {"0-20": (0.0, 20.0), "20-40": (20.0, 40.0), "40+": (40.0, math.inf)}
    assert list(summary["per_distance"]) == list(bands)
    for band, (lo, hi) in bands.items():
        mine = [ok for d, ok in zip(distances, right, strict=True) if lo <= d < hi]
        assert summary["per_distance"][band]["n"] == len(mine), band
        assert summary["per_distance"][band]["overall"] == pytest.approx(np.mean(mine)), band
    assert [summary["per_distance"][b]["n"] for b in bands] == [3, 3, 2]  # by hand


# ----------------------------------------------------------------------------- best epoch


class MeanPointModel(nnx.Module):
    """A linear classifier of the mean valid point: the smallest model the training loop runs
    (a few compiled programs of a second instead of PointNet's ~15 s; the loop's bookkeeping is
    what is tested)."""

    def __init__(self, input_dim, num_classes, *, rngs, **_):
        self.linear = nnx.Linear(input_dim, num_classes, rngs=rngs)
        self.seen = nnx.BatchStat(jnp.zeros((), jnp.float32))

    def __call__(self, points, mask, global_features=None, dropout_key=None):
        m = mask[..., None].astype(points.dtype)
        mean = (points * m).sum(axis=1) / jnp.maximum(m.sum(axis=1), 1.0)
        return self.linear(mean), None


def test_best_epoch_is_the_earliest_of_equal_validation_scores(tmp_path, monkeypatch):
    """Validation mean-class accuracy 0.5, 0.7, 0.7 (set by hand): the best epoch is 2, the
    first to reach the best score, and its state is the one tested."""
    monkeypatch.setitem(models.MODELS, "pointnet", f"{__name__}:MeanPointModel")
    datasets = {"train": shapes_dataset(32, 16, 0), "val": shapes_dataset(16, 16, 1),
                "test": shapes_dataset(16, 16, 2)}
    scores = iter([0.5, 0.7, 0.7])
    real = train.score_objects
    tested = []

    def fake_evaluate(eval_fn, state, objects, *args, **kwargs):
        report, probs = real(eval_fn, state, objects, *args, **kwargs)
        if objects is datasets["val"]:  # the record's mean-class accuracy, set by hand
            key = "mean_class" if "mean_class" in report else "mean_class_accuracy"
            report = {**report, key: next(scores)}
        else:
            tested.append(int(np.asarray(state.step).reshape(-1)[0]))
        return report, probs

    monkeypatch.setattr(train, "score_objects", fake_evaluate)
    config = tiny_config(epochs=3)
    config.train.batch_size = 16
    results = train.train_and_evaluate(config, tmp_path, datasets=datasets, progress=False)
    assert results["best_epoch"] == 2
    assert results["best_val_mean_class_accuracy"] == 0.7
    assert tested == [2 * 2]  # the test split saw the state after epoch 2 (2 steps per epoch)


def test_checkpoints_best_epoch_is_the_earliest_on_ties(tmp_path):
    """Epochs 1 and 2 with the same validation score, both kept (the best and the newest):
    ``best_epoch`` names epoch 1."""
    ckpt = Checkpoints(tmp_path)
    state = TrainState(np.int32(0), {"w": np.zeros(2, np.float32)},
                       {"m": np.zeros(1, np.float32)}, {"v": np.zeros(2, np.float32)})
    for epoch in (1, 2):
        meta = {"epoch": epoch, "best": {"epoch": 1, "val_mean_class_accuracy": 0.6},
                "metrics": {"epoch": epoch, "val_mean_class_accuracy": 0.6}}
        ckpt.save(epoch, state._replace(step=np.int32(epoch)), meta)
    assert ckpt.manager.all_steps() == [1, 2]
    assert ckpt.best_epoch() == 1
    ckpt.close()
