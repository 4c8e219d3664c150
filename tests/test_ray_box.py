"""occjax.ray_box against a float64 NumPy brute force: the point-in-box predicate, the slab
interval of a ray, its first / last in-box step and the conservative candidate test.

Rays through points near four rotated boxes (most of them meet a box, some start inside one,
some miss); the brute force walks each ray on a fine grid of its parameter and steps it one by
one. Points within 1e-4 m of a face are left out of the exact comparisons (float32 rounding may
put them on either side), and faces are checked on hand-made exact cases instead.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from occjax import ray_box

STEP = 0.3
BOXES = np.array(
    [
        [12.0, 3.0, -0.8, 4.2, 1.8, 1.6, 0.4],  # a car ahead, turned
        [-6.0, 8.0, -1.0, 0.8, 0.7, 1.8, -2.0],  # a pedestrian behind, to the left
        [3.0, -20.0, 0.5, 10.0, 2.6, 3.4, math.pi / 2],  # a truck to the right, its top above
        [25.0, 25.0, -1.2, 1.6, 0.6, 1.7, 2.9],  # a cyclist far away
    ],
    np.float32,
)


def make_points() -> np.ndarray:
    """(256, 3) f32: 60 points per box, in it grown by 30 % (20 of them), or those scaled
    towards the sensor by 0.4 .. 1.05 (40: the ray through each meets the box or passes near
    it), and 16 anywhere."""
    rng = np.random.default_rng(1)
    out = []
    for x, y, z, l, w, h, yaw in BOXES.astype(np.float64):
        local = rng.uniform(-0.65, 0.65, (60, 3)) * (l, w, h)
        c, s = math.cos(yaw), math.sin(yaw)
        world = np.stack([x + c * local[:, 0] - s * local[:, 1],
                          y + s * local[:, 0] + c * local[:, 1], z + local[:, 2]], axis=1)
        scale = np.concatenate([np.ones(20), rng.uniform(0.4, 1.05, 40)])
        out.append(world * scale[:, None])
    out.append(rng.uniform(-30, 30, (16, 3)) * (1, 1, 0.1))
    return np.concatenate(out).astype(np.float32)


POINTS = make_points()


def face_distance(p: np.ndarray, box: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(...) float64: how far p (..., 3) lies outside the box (negative: inside), the largest of
    the three slab excesses in the box frame; <= 0 is 'in the box, faces included'."""
    x, y, z, l, w, h, yaw = box.astype(np.float64)
    d = p.astype(np.float64) - (x, y, z)
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    return np.maximum(np.maximum(np.abs(u) - l / 2, np.abs(v) - w / 2),
                      np.abs(d[..., 2]) - h / 2) - margin


@jax.jit
def kernels(boxes, points, step_over_d):
    bx = jax.tree_util.tree_map(lambda v: v[:, None], ray_box.box_constants(boxes))
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r = jnp.sqrt(x * x + y * y)
    lo, hi = ray_box.slab(bx, x, y, z)
    first, last = ray_box.step_range(bx, x, y, z, step_over_d)
    return {
        "inside": ray_box.inside(bx, x, y, z),
        "inside_margin": ray_box.inside(bx, x, y, z, 0.25),
        "lo": lo, "hi": hi, "first": first, "last": last,
        "coarse": ray_box.coarse(bx, x, y, z, r),
    }


def run(boxes=BOXES, points=POINTS, sod=None):
    if sod is None:
        sod = (STEP / np.linalg.norm(points.astype(np.float64), axis=1)).astype(np.float32)
    return jax.tree_util.tree_map(np.asarray, kernels(boxes, points, sod)), sod


def run_hand(box, points, sod=0.125):
    """``kernels`` of one box and a few points, padded to the compiled shape (other boxes and
    points: the first ones repeated); results for the given box and points."""
    boxes = np.concatenate([np.asarray(box, np.float32).reshape(1, 7), BOXES[1:]])
    pts = np.asarray(points, np.float32)
    padded = np.concatenate([pts, np.repeat(pts[:1], len(POINTS) - len(pts), 0)])
    got, _ = run(boxes, padded, np.full(len(POINTS), sod, np.float32))
    return {k: v[0, : len(pts)] for k, v in got.items()}


@pytest.fixture(scope="module")
def out():
    return run()


def test_inside_is_the_point_in_box_predicate(out):
    got, _ = out
    for m, box in enumerate(BOXES):
        for key, margin in (("inside", 0.0), ("inside_margin", 0.25)):
            d = face_distance(POINTS, box, margin)
            clear = np.abs(d) > 1e-4
            np.testing.assert_array_equal(got[key][m][clear], (d <= 0)[clear])
        assert got["inside"][m].sum() >= 10 and (~got["inside"][m]).sum() >= 10


def test_inside_includes_the_faces():
    # axis-aligned box at (10, 0, 0), half sizes 2, 1, 1: exact float32 faces and corners
    box = np.array([10, 0, 0, 4, 2, 2, 0], np.float32)
    pts = np.array([[12, 1, 1], [8, -1, -1], [12, 0, 0], [10, 1, 0], [10, 0, -1],
                    [12.001, 0, 0], [10, 1.001, 0], [10, 0, -1.001], [10, 0, -1.3]], np.float32)
    got = run_hand(box, pts)
    assert got["inside"].tolist() == [True] * 5 + [False] * 4
    assert got["inside_margin"].tolist() == [True] * 8 + [False]  # grown by 0.25 m


def test_slab_is_the_interval_of_the_ray_in_the_box(out):
    got, _ = out
    lam = np.linspace(-6.0, 6.0, 6001)  # grid step 2e-3
    tol = 4e-3
    met = 0
    for m, box in enumerate(BOXES):
        hits = face_distance(lam[None, :, None] * POINTS[:, None, :], box) <= 0  # (C, L)
        lo, hi = got["lo"][m], got["hi"][m]
        for c in range(len(POINTS)):
            if hits[c].any():
                met += 1
                assert abs(lo[c] - lam[hits[c]].min()) <= tol, (m, c)
                assert abs(hi[c] - lam[hits[c]].max()) <= tol, (m, c)
            else:  # empty, or a sliver between grid points, or outside the grid
                assert lo[c] > hi[c] or hi[c] - lo[c] < tol or hi[c] < -6 or lo[c] > 6, (m, c)
    assert met >= 150


def brute_steps(box: np.ndarray, sod: np.ndarray, k_max: int = 2000):
    """(first, last, ambiguous) per ray: in-box steps k >= 1 of lam_k = 1 + k s / L, in float64;
    ambiguous where a step lies within 1e-4 m of a face."""
    k = np.arange(1, k_max + 1, dtype=np.float64)
    lam = 1.0 + k[None, :] * sod.astype(np.float64)[:, None]  # (C, K)
    d = face_distance(lam[..., None] * POINTS[:, None, :], box)
    hit = d <= 0
    any_hit = hit.any(axis=1)
    first = np.where(any_hit, k[np.argmax(hit, axis=1)], np.inf)
    last = np.where(any_hit, k[k_max - 1 - np.argmax(hit[:, ::-1], axis=1)], -np.inf)
    return first, last, (np.abs(d) < 1e-4).any(axis=1)


def test_step_range_is_the_first_and_last_in_box_step(out):
    got, sod = out
    n_steps = 0
    for m, box in enumerate(BOXES):
        first, last, ambiguous = brute_steps(box, sod)
        for c in np.flatnonzero(~ambiguous):
            g_first, g_last = got["first"][m, c], got["last"][m, c]
            assert g_first >= 1
            if np.isfinite(first[c]):
                n_steps += 1
                assert (g_first, g_last) == (first[c], last[c]), (m, c)
            else:
                assert g_first > g_last, (m, c)  # no in-box step: an empty range
    assert n_steps >= 100


def test_coarse_never_misses_a_ray_that_meets_the_box(out):
    got, _ = out
    lam = np.linspace(1.0, 6.0, 5001)
    for m, box in enumerate(BOXES):
        d = face_distance(lam[None, :, None] * POINTS[:, None, :], box)
        meets = (d <= 1e-4).any(axis=1)  # some lam >= 1 puts the point in the box
        assert got["coarse"][m][meets].all(), (m, np.flatnonzero(meets & ~got["coarse"][m]))
    # and it is a filter: a point beyond the footprint, on the other side of the sensor, or
    # on a ray passing over the box can never reach it from itself on
    far = np.array([[36.0, 9.0, -2.4], [-12.0, -3.0, -0.8], [6.0, 1.5, 3.0]], np.float32)
    assert not run_hand(BOXES[0], far, sod=0.01)["coarse"].any()


def test_ray_scale_and_axis_aligned_hand_case():
    """A ray along +x through (8, 0, 0) and an axis-aligned box at (16, 0, 0) of length 4:
    lam in [14 / 8, 18 / 8]; with s = 1 m (s / L = 1 / 8, all exact in float32) the in-box
    steps are Q_6 .. Q_10 (x = 14 .. 18, the faces included)."""
    assert float(ray_box.ray_scale(3.0, 0.25)) == 1.75
    box = np.array([16, 0, 0, 4, 2, 2, 0], np.float32)
    # along +x; behind the sensor (the slab at negative lam, no step: lam >= 1 only); beside
    # the box (y = 1.5 > 1: empty slab, no step)
    got = run_hand(box, [[8, 0, 0], [-8, 0, 0], [8, 1.5, 0]], sod=0.125)
    assert (got["lo"][0], got["hi"][0]) == (1.75, 2.25)
    assert (got["first"][0], got["last"][0]) == (6.0, 10.0)
    assert (got["lo"][1], got["hi"][1]) == (-2.25, -1.75) and got["first"][1] > got["last"][1]
    assert got["lo"][2] > got["hi"][2] and got["first"][2] > got["last"][2]
    assert got["coarse"][0] and not got["coarse"][1]
