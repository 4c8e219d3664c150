"""Boxes in the velodyne frame against independent camera-frame computations on real frames."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from occjax.data import (
    box_bottom_z,
    box_corners,
    boxes_to_camera,
    frame_objects,
    labels_to_boxes,
    load_frame,
    points_in_boxes,
    project_velo_to_image,
)
from occjax.data.boxes import (
    MIN_SIZE_FACTOR,
    BoxNoise,
    box_noise_draws,
    parse_box_noise,
    perturb_boxes,
    perturb_frame,
    wrap_angle,
)

FRAMES = [f"{i:06d}" for i in range(20)]


def _objects(frame):
    return [lab for lab in frame.labels if lab.type != "DontCare"]


@pytest.fixture(scope="module")
def frames(kitti_root):
    return [load_frame(kitti_root, f) for f in FRAMES]


def test_box_round_trip_through_camera_frame(frames):
    n = 0
    for frame in frames:
        labels = _objects(frame)
        boxes = labels_to_boxes(labels, frame.calib)
        cam = boxes_to_camera(boxes, frame.calib)
        for lab, loc, dims, ry in zip(
            labels, cam["location"], cam["dimensions"], cam["rotation_y"], strict=True
        ):
            np.testing.assert_allclose(loc, lab.location, atol=1e-6)
            np.testing.assert_allclose(dims, lab.dimensions, atol=1e-9)
            # The calibration tilts the camera by ~0.6 deg (0.01 rad); the upright velodyne box
            # loses only a second-order part of the heading (~1e-4 rad).
            assert abs(np.angle(np.exp(1j * (ry - lab.rotation_y)))) < 5e-4
            n += 1
    assert n == 65


def test_heading_matches_the_usual_shortcut(frames):
    # yaw = -ry - pi/2 holds for an ideal calibration; the real one differs by well under a degree.
    for frame in frames:
        labels = _objects(frame)
        boxes = labels_to_boxes(labels, frame.calib)
        shortcut = -np.array([lab.rotation_y for lab in labels]) - np.pi / 2
        assert np.all(np.abs(np.angle(np.exp(1j * (boxes[:, 6] - shortcut)))) < np.radians(1.0))


def _inside_camera_box_brute_force(points_velo, label, calib):
    """Point-by-point test in the rectified camera frame, where the label is defined."""
    h, w, l = label.dimensions
    x0, y0, z0 = label.location
    c, s = np.cos(label.rotation_y), np.sin(label.rotation_y)
    count = 0
    for p in points_velo[:, :3].astype(np.float64):
        q = calib.velo_to_rect @ np.array([p[0], p[1], p[2], 1.0])
        dx, dy, dz = q[0] - x0, q[1] - y0, q[2] - z0
        # Rotation about the camera y axis by ry takes the box frame to the camera frame.
        u = c * dx - s * dz
        v = s * dx + c * dz
        count += abs(u) <= l / 2 and abs(v) <= w / 2 and -h <= dy <= 0
    return count


def test_points_in_box_counts_against_brute_force(frames):
    checked = 0
    for frame in frames[:6]:
        labels = _objects(frame)
        if not labels:
            continue
        boxes = labels_to_boxes(labels, frame.calib)
        inside = points_in_boxes(frame.points, boxes)
        for lab, box, mask in zip(labels, boxes, inside, strict=True):
            # Restrict the brute force to a generous neighbourhood to keep the loop short.
            near = np.linalg.norm(frame.points[:, :2] - box[:2], axis=1) < np.hypot(box[3], box[4])
            expected = _inside_camera_box_brute_force(frame.points[near], lab, frame.calib)
            # The velodyne box is upright; the camera box tilts with the calibration (~0.5 deg), so
            # a handful of points right at a face may differ.
            assert abs(int(mask.sum()) - expected) <= max(2, 0.02 * expected), (frame.frame_id, lab)
            checked += 1
    assert checked >= 10


def test_points_in_boxes_numpy_and_jax_agree(frames):
    import jax.numpy as jnp

    frame = frames[0]
    boxes = labels_to_boxes(_objects(frame), frame.calib)
    np_mask = points_in_boxes(frame.points, boxes)
    jax_mask = points_in_boxes(jnp.asarray(frame.points), jnp.asarray(boxes, jnp.float32))
    assert np.sum(np_mask != np.asarray(jax_mask)) <= 2  # float32 vs float64 at a face


def test_projected_centre_inside_2d_box(frames):
    n = 0
    for frame in frames:
        labels = [lab for lab in _objects(frame) if lab.truncated < 0.3]
        boxes = labels_to_boxes(labels, frame.calib)
        uvd = project_velo_to_image(boxes[:, :3], frame.calib)
        for lab, (u, v, depth) in zip(labels, uvd, strict=True):
            x1, y1, x2, y2 = lab.bbox
            assert depth > 0 and x1 - 1 <= u <= x2 + 1 and y1 - 1 <= v <= y2 + 1, lab
            n += 1
    assert n > 40


def test_corners_and_bottom():
    box = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.0, np.pi / 2]])
    corners = box_corners(box)[0]
    # Heading along +y: length spans y, width spans x.
    np.testing.assert_allclose(corners[:, 0].min(), 0.0, atol=1e-12)
    np.testing.assert_allclose(corners[:, 1].max(), 4.0, atol=1e-12)
    np.testing.assert_allclose(corners[:4, 2], 0.0)
    assert box_bottom_z(box)[0] == 0.0
    assert points_in_boxes(corners, box, margin=1e-9).all()
    assert not points_in_boxes(corners * 1.01 + 0.001, box).all()
    assert points_in_boxes(np.array([[2.2, 2.0, 0.5]]), box, margin=0.3).all()


# ---------------------------------------------------------------------------------- box noise

NOISE = BoxNoise(0.2, 0.1, 5.0)


def _many_boxes(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-40, 40, (n, 2)), rng.uniform(-2, 0, n),
                            rng.uniform(0.5, 12, (n, 3)), rng.uniform(-np.pi, np.pi, n)])


def test_zero_noise_is_the_identity(frames):
    boxes = _many_boxes(50)
    draws = box_noise_draws(3, "000007", 50)
    np.testing.assert_array_equal(perturb_boxes(boxes, BoxNoise(), draws), boxes)
    assert perturb_frame(frames[0], BoxNoise(0.0, 0.0, 0.0), seed=3) is frames[0]


def test_noise_draws_are_seeded_per_frame():
    a = box_noise_draws(1, "000042", 5)
    np.testing.assert_array_equal(a, box_noise_draws(1, "42", 5))
    # row i does not depend on how many boxes the frame has
    np.testing.assert_array_equal(a[:3], box_noise_draws(1, "000042", 3))
    assert not np.allclose(a, box_noise_draws(2, "000042", 5))
    assert not np.allclose(a, box_noise_draws(1, "000043", 5))


def test_noise_magnitudes_match_the_sigmas():
    n = 40_000
    boxes = _many_boxes(n)
    out = perturb_boxes(boxes, NOISE, np.random.default_rng(5).standard_normal((n, 7)))
    centre = out[:, :3] - boxes[:, :3]
    ratio = out[:, 3:6] / boxes[:, 3:6] - 1
    dyaw = np.degrees(wrap_angle(out[:, 6] - boxes[:, 6]))
    # standard error of a standard deviation estimate: sigma / sqrt(2n) = 0.35 % of sigma
    np.testing.assert_allclose(centre.std(axis=0), 0.2, rtol=0.02)
    np.testing.assert_allclose(ratio.std(axis=0), 0.1, rtol=0.02)
    np.testing.assert_allclose(dyaw.std(), 5.0, rtol=0.02)
    np.testing.assert_allclose(centre.mean(axis=0), 0.0, atol=0.005)
    np.testing.assert_allclose(ratio.mean(axis=0), 0.0, atol=0.003)
    assert abs(dyaw.mean()) < 0.1
    # the axes are independent, and the yaw stays in [-pi, pi)
    assert abs(np.corrcoef(centre[:, 0], centre[:, 1])[0, 1]) < 0.03
    assert np.all(out[:, 6] >= -np.pi) and np.all(out[:, 6] < np.pi)


def test_hand_computed_perturbation_and_yaw_wrap():
    box = np.array([[10.0, -2.0, -1.0, 4.0, 2.0, 1.5, np.pi - 0.01]])
    draws = np.array([[1.0, -2.0, 0.5, 1.0, -1.0, 0.0, 2.0]])
    out = perturb_boxes(box, NOISE, draws)[0]
    np.testing.assert_allclose(out[:6], [10.2, -2.4, -0.9, 4.4, 1.8, 1.5])
    # pi - 0.01 + 10 degrees = pi + 0.16453 -> -pi + 0.16453
    np.testing.assert_allclose(out[6], -np.pi + 0.16453292519943295)
    assert -np.pi <= out[6] < 0
    # a huge size draw is floored, never a negative size
    tiny = perturb_boxes(box, NOISE, np.array([[0, 0, 0, -50.0, 0, 0, 0]]))[0]
    assert tiny[3] == pytest.approx(4.0 * MIN_SIZE_FACTOR)


def test_parse_box_noise():
    assert parse_box_noise("0.2,0.1,5") == BoxNoise(0.2, 0.1, 5.0)
    for bad in ("0.2,0.1", "a,b,c", "0.2,-0.1,5", "0.2,0.1,nan"):
        with pytest.raises(ValueError, match="CENTRE_M,SIZE_FRAC,YAW_DEG"):
            parse_box_noise(bad)


def test_perturbed_frame_carries_the_perturbed_boxes(frames):
    # what the per-frame pipeline reads (frame_objects: the boxes, so the points in the box, the
    # occlusion and the samples) is the perturbed box; DontCare and other fields are kept
    for frame in frames[:5]:
        exact = labels_to_boxes(_objects(frame), frame.calib)
        moved = perturb_frame(frame, NOISE, seed=7)
        expected = perturb_boxes(exact, NOISE, box_noise_draws(7, frame.frame_id, len(exact)))
        got = np.array([r.box for r in frame_objects(moved)])
        np.testing.assert_allclose(got[:, :6], expected[:, :6], atol=1e-6)
        # the camera frame tilts ~0.6 deg: the heading's round trip loses ~1e-4 rad
        assert np.all(np.abs(wrap_angle(got[:, 6] - expected[:, 6])) < 5e-4)
        assert np.abs(got - exact).max() > 0.01
        for old, new in zip(frame.labels, moved.labels, strict=True):
            if old.type == "DontCare":
                assert new == old
            else:
                assert dataclasses.replace(new, location=old.location, dimensions=old.dimensions,
                                           rotation_y=old.rotation_y) == old
        assert moved.points is frame.points
