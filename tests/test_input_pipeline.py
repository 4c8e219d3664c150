"""occjax.input_pipeline: normalisation, model inputs, batching and augmentation.

References: per-point NumPy loops for the normalisation, hand-worked boxes, and for the random
batching and augmentation the documented properties (each epoch a reshuffle of every object,
one rigid rotation and one scale per object, the box size scaled with its points, jitter within
its clip, invalid points and the o channel untouched).
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from occjax import input_pipeline as ip

RNG = np.random.default_rng(0)


def random_boxes(n: int) -> np.ndarray:
    b = np.zeros((n, 7), np.float32)
    b[:, :2] = RNG.uniform(-30, 30, (n, 2))
    b[:, 2] = RNG.uniform(-2, 0, n)
    b[:, 3:6] = RNG.uniform(0.5, 5, (n, 3))
    b[:, 6] = RNG.uniform(-math.pi, math.pi, n)
    return b


def points_near(boxes: np.ndarray, p: int) -> np.ndarray:
    """(N, P, 4) points around each box, o flags random 0 / 1."""
    n = len(boxes)
    pts = np.zeros((n, p, 4), np.float32)
    pts[..., :3] = boxes[:, None, :3] + RNG.uniform(-2, 2, (n, p, 3))
    pts[..., 3] = RNG.random((n, p)) < 0.5
    return pts


# ----------------------------------------------------------------------------- normalise


def test_normalise_matches_per_point_loop():
    boxes = random_boxes(5)
    pts = points_near(boxes, 6)
    centred = ip.normalise(pts, boxes, "centred")
    in_box = ip.normalise(pts, boxes, "box")
    for n, (x, y, z, _, _, _, yaw) in enumerate(boxes.astype(np.float64)):
        # the box's axes in the velodyne frame: length along (cos, sin), width along (-sin, cos)
        ex, ey = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
        for k in range(pts.shape[1]):
            d = pts[n, k, :3].astype(np.float64) - (x, y, z)
            np.testing.assert_allclose(centred[n, k, :3], d, atol=1e-5)
            np.testing.assert_allclose(in_box[n, k, :3], (d[:2] @ ex, d[:2] @ ey, d[2]), atol=1e-5)
    for out in (centred, in_box):  # o passes through, float32, input untouched
        assert out.dtype == np.float32
        np.testing.assert_array_equal(out[..., 3], pts[..., 3])
    assert not np.shares_memory(centred, pts)


def test_normalise_hand_cases():
    # a box at (10, 5, -1) heading along +y (yaw = pi / 2): a point 2 m ahead of its centre
    # along +y is (0, 2, 0) from the centre, and (2, 0, 0) in the box frame (along its length)
    box = np.array([[10, 5, -1, 4, 2, 1.5, math.pi / 2]], np.float32)
    pts = np.array([[[10, 7, -1, 1], [9, 5, 0, 0]]], np.float32)
    np.testing.assert_allclose(ip.normalise(pts, box, "centred")[0],
                               [[0, 2, 0, 1], [-1, 0, 1, 0]], atol=1e-6)
    np.testing.assert_allclose(ip.normalise(pts, box, "box")[0],
                               [[2, 0, 0, 1], [0, 1, 1, 0]], atol=1e-6)
    with pytest.raises(ValueError, match="data.frame"):
        ip.normalise(pts, box, "world")


# ----------------------------------------------------------------------------- model inputs


def preprocessed(n: int = 6, p: int = 5) -> dict:
    boxes = random_boxes(n)
    arrays = {
        "box": boxes,
        "n_points": np.array([0, 3, 1, 7, 2, 5], np.int32)[:n],
        "class_id": np.arange(n, dtype=np.int64) % 3,
        "occluded": (np.arange(n) % 4).astype(np.int64),
        "frame_id": np.array([f"{i:06d}" for i in range(n)]),
        "index": np.arange(n, dtype=np.int64),
    }
    for mode in ("raw", "occ"):
        arrays[f"points_{mode}"] = points_near(boxes, p)
        arrays[f"mask_{mode}"] = RNG.random((n, p)) < 0.8
    return arrays


@pytest.mark.parametrize("name", ["occ", "raw", "raw_box"])
def test_model_inputs_take_the_mode_sample_channels_and_box_size(name):
    arrays = preprocessed()
    mode = ip.input_mode(name)
    objects = ip.model_inputs(arrays, mode, frame="box", min_points=2)
    keep = np.array([1, 3, 4, 5])  # n_points >= 2
    assert len(objects) == 4
    np.testing.assert_array_equal(objects.index, keep)
    np.testing.assert_array_equal(objects.labels, arrays["class_id"][keep])
    np.testing.assert_array_equal(objects.frame_ids, arrays["frame_id"][keep])
    np.testing.assert_array_equal(objects.mask, arrays[f"mask_{mode.sample}"][keep])
    want = ip.normalise(arrays[f"points_{mode.sample}"][keep], arrays["box"][keep], "box")
    np.testing.assert_array_equal(objects.points, want[..., : mode.channels])
    assert objects.points.shape[-1] == (4 if name == "occ" else 3)
    if name == "raw_box":
        np.testing.assert_array_equal(objects.globals, arrays["box"][keep, 3:6])
    else:
        assert objects.globals.shape == (4, 0)
    with pytest.raises(ValueError, match="config.input must be one of"):
        ip.input_mode("occluded")


# ----------------------------------------------------------------------------- batches


def numbered_objects(n: int, p: int = 3) -> ip.Objects:
    """Objects whose every field names the object's row (to check rows stay together)."""
    r = np.arange(n)
    points = np.repeat(r[:, None, None], p, 1).repeat(4, 2).astype(np.float32)
    return ip.Objects(points=points, mask=(r[:, None] + np.arange(p)) % 2 == 0,
                      labels=r.astype(np.int32), occluded=np.zeros(n, np.int8),
                      frame_ids=np.array([str(i) for i in r]), index=r.astype(np.int32),
                      globals=np.repeat(r[:, None], 3, 1).astype(np.float32) + 0.5)


def epoch_order(objects, batch_size, seed, epoch) -> np.ndarray:
    rows = []
    for batch in ip.train_batches(objects, batch_size, seed, epoch):
        r = batch["labels"]
        assert batch["points"].shape == (batch_size, 3, 4)
        np.testing.assert_array_equal(batch["points"][:, 0, 0], r)  # the rows stay together
        np.testing.assert_array_equal(batch["mask"], objects.mask[r])
        np.testing.assert_array_equal(batch["globals"][:, 0], r + 0.5)
        rows.append(r)
    return np.concatenate(rows)


def test_train_batches_reshuffle_every_epoch_from_seed_and_epoch():
    objects = numbered_objects(10)
    orders = {e: epoch_order(objects, 4, seed=5, epoch=e) for e in range(1, 21)}
    for order in orders.values():  # full batches only, each object at most once
        assert len(order) == 8 == 4 * ip.num_train_steps(10, 4)
        assert len(set(order)) == 8
    # the same (seed, epoch): the same order; another epoch or seed: another order
    np.testing.assert_array_equal(epoch_order(objects, 4, 5, 3), orders[3])
    assert len({tuple(o) for o in orders.values()}) == len(orders)
    assert not np.array_equal(epoch_order(objects, 4, 6, 3), orders[3])
    # the dropped remainder changes from epoch to epoch: every object is trained on
    assert set(np.concatenate(list(orders.values()))) == set(range(10))
    # a uniform shuffle: each object leads an epoch about equally often
    firsts = np.array([epoch_order(objects, 5, 1, e)[0] for e in range(400)])
    assert np.bincount(firsts, minlength=10).min() >= 20  # expected 40 each
    with pytest.raises(ValueError, match="fewer than train.batch_size=11"):
        next(ip.train_batches(objects, 11, 0, 1))


def test_mixed_batches_pass_once_over_the_primary_part_and_cycle_the_others():
    primary, other = numbered_objects(10), numbered_objects(3)
    other = ip.Objects(**{**other.__dict__, "labels": other.labels + 100,
                          "points": other.points + 100, "globals": other.globals + 100})
    mixed = ip.MixedObjects((primary, other), (0.75, 0.25))
    assert ip.mixed_batch_counts(mixed.shares, 4) == [3, 1]

    def epoch(e):
        rows = []
        for batch in ip.mixed_train_batches(mixed, 4, seed=2, epoch=e):
            r = batch["labels"]
            np.testing.assert_array_equal(batch["points"][:, 0, 0], r)  # rows stay together
            np.testing.assert_array_equal(batch["globals"][:, 0], r + 0.5)
            assert (r[:3] < 100).all() and r[3] >= 100  # the primary part's objects first
            rows.append(r)
        return np.stack(rows)

    orders = [epoch(e) for e in range(1, 9)]
    for rows in orders:
        assert rows.shape == (10 // 3, 4)  # one pass over the primary part
        assert len(set(rows[:, :3].ravel())) == 9  # each of its objects at most once
        assert sorted(rows[:, 3]) == [100, 101, 102]  # a pass over the other part
    assert len({o.tobytes() for o in orders}) == len(orders)  # reshuffled every epoch
    np.testing.assert_array_equal(epoch(3), orders[2])


def test_network_inputs_keep_every_object():
    arrays = preprocessed()
    mode = ip.input_mode("raw_box")
    points, mask, glob = ip.network_inputs(arrays, mode, "box")
    objects = ip.model_inputs(arrays, mode, frame="box", min_points=0)
    np.testing.assert_array_equal(points, objects.points)
    np.testing.assert_array_equal(mask, objects.mask)
    np.testing.assert_array_equal(glob, arrays["box"][:, 3:6])


def test_eval_batches_every_object_once_in_order_then_padding():
    objects = numbered_objects(10)
    batches = list(ip.eval_batches(objects, 4))
    assert [b["valid"].tolist() for b in batches] == [[True] * 4, [True] * 4,
                                                      [True, True, False, False]]
    rows = np.concatenate([b["labels"][b["valid"]] for b in batches])
    np.testing.assert_array_equal(rows, np.arange(10))
    for b in batches:
        assert b["points"].shape == (4, 3, 4)
        np.testing.assert_array_equal(b["points"][:, 0, 0], b["labels"])
    assert [b["valid"].all() for b in ip.eval_batches(objects, 5)] == [True, True]


# ----------------------------------------------------------------------------- augment


def augment_batch(b: int = 32, p: int = 6):
    boxes = random_boxes(b)
    pts = ip.normalise(points_near(boxes, p), boxes)
    mask = RNG.random((b, p)) < 0.7
    mask[:, 0] = True
    return pts, mask, boxes[:, 3:6].copy()


def check_untouched(out, pts, mask):
    np.testing.assert_array_equal(out[~mask], pts[~mask])  # invalid points: unchanged
    np.testing.assert_array_equal(out[..., 3], pts[..., 3])  # o: unchanged


def test_augment_rotation_is_one_rotation_about_z_per_object():
    pts, mask, _ = augment_batch()
    config = ip.AugmentConfig(rotate=True)
    out = np.asarray(ip.augment(jax.random.key(0), pts, mask, config))
    check_untouched(out, pts, mask)
    np.testing.assert_allclose(out[..., 2], pts[..., 2], atol=1e-6)  # about the z axis
    angles = []
    for b in range(len(pts)):
        xy, xy2 = pts[b, mask[b], :2], out[b, mask[b], :2]
        theta = math.atan2(xy2[0, 1], xy2[0, 0]) - math.atan2(xy[0, 1], xy[0, 0])
        c, s = math.cos(theta), math.sin(theta)
        np.testing.assert_allclose(xy2, xy @ np.array([[c, s], [-s, c]]), atol=1e-5)
        angles.append(theta % (2 * math.pi))
    # a uniform angle in [0, 2 pi) per object: spread over the whole circle
    assert np.histogram(angles, bins=4, range=(0, 2 * math.pi))[0].min() >= 3
    again = np.asarray(ip.augment(jax.random.key(0), pts, mask, config))
    np.testing.assert_array_equal(out, again)  # pure: the key alone decides


def test_augment_scale_is_one_factor_per_object_shared_with_its_box_size():
    pts, mask, size = augment_batch()
    config = ip.AugmentConfig(rotate=True, scale_min=0.8, scale_max=1.25)
    out, new_size = ip.augment(jax.random.key(1), pts, mask, config, box_size=size)
    out, new_size = np.asarray(out), np.asarray(new_size)
    check_untouched(out, pts, mask)
    factors = []
    for b in range(len(pts)):
        k = mask[b]
        # a rotation about z keeps each point's norm: the norm ratio is the object's scale
        f = np.linalg.norm(out[b, k, :3], axis=1) / np.linalg.norm(pts[b, k, :3], axis=1)
        np.testing.assert_allclose(f, f[0], rtol=1e-5)
        np.testing.assert_allclose(new_size[b], size[b] * f[0], rtol=1e-5)
        factors.append(f[0])
    assert 0.8 - 1e-6 <= min(factors) and max(factors) <= 1.25 + 1e-6
    assert max(factors) - min(factors) > 0.2  # drawn per object
    # scale off: the box size comes back unchanged
    _, same = ip.augment(jax.random.key(1), pts, mask, ip.AugmentConfig(), box_size=size)
    np.testing.assert_array_equal(np.asarray(same), size)


def test_augment_jitter_within_clip_and_off_means_identity():
    pts, mask, _ = augment_batch()
    config = ip.AugmentConfig(rotate=False, jitter_sigma=0.05, jitter_clip=0.03)
    out = np.asarray(ip.augment(jax.random.key(2), pts, mask, config))
    check_untouched(out, pts, mask)
    d = out[mask][:, :3] - pts[mask][:, :3]
    assert np.abs(d).max() <= 0.03 + 1e-6
    assert np.mean(np.abs(d) >= 0.03 - 1e-6) > 0.2  # sigma > clip: many clipped
    assert np.all(np.abs(d).sum(axis=1) > 0)  # every valid point moved
    off = ip.AugmentConfig(rotate=False)
    np.testing.assert_array_equal(np.asarray(ip.augment(jax.random.key(2), pts, mask, off)), pts)
