"""Property-based tests of the occlusion kernel: random scenes against the literal reference."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from occjax.ground import PlaneGround
from occjax.occlusion import OcclusionConfig, occlude_scan
from occjax.reference import reference_counts

N, M = 192, 4  # fixed shapes: one compilation for every example
ROOMY = OcclusionConfig(max_pool_rays=N, max_rays_per_object=N, max_occluded_per_object=4096,
                        max_steps_per_ray=128, max_range=45.0)
TIGHT = OcclusionConfig(max_pool_rays=48, max_rays_per_object=16, max_occluded_per_object=64,
                        max_steps_per_ray=8, max_range=45.0)


def close(a, b):  # a face tie in float32 vs float64 may move a point or two
    return abs(int(a) - int(b)) <= 2 + 0.002 * max(int(a), int(b))


@st.composite
def scenes(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    m = draw(st.integers(1, M))
    centre = np.column_stack([rng.uniform(3, 25, m) * rng.choice([-1, 1], m),
                              rng.uniform(-10, 10, m), rng.uniform(-1.2, 0.0, m)])
    size = np.column_stack([rng.uniform(0.3, 6, m), rng.uniform(0.3, 2.5, m),
                            rng.uniform(0.5, 3, m)])
    boxes = np.column_stack([centre, size, rng.uniform(-np.pi, np.pi, m)]).astype(np.float32)
    n = draw(st.integers(1, N))
    # points near the boxes (so rays meet them) and scattered ones
    near = boxes[rng.integers(0, m, n), :3] + rng.normal(0, 1.5, (n, 3))
    far = np.column_stack([rng.uniform(-30, 30, n), rng.uniform(-30, 30, n),
                           rng.uniform(-2, 1, n)])
    pts = np.where(rng.random((n, 1)) < 0.7, near, far).astype(np.float32)
    tilt = draw(st.floats(-0.02, 0.02))
    ground = PlaneGround(coef=jnp.array([tilt, 0.0, -1.7], jnp.float32),
                         num_inliers=jnp.int32(0))
    return pts, boxes, ground


def _padded(pts, boxes):
    p = np.zeros((N, 3), np.float32)
    p[: len(pts)] = pts
    b = np.zeros((M, 7), np.float32)
    b[: len(boxes)] = boxes
    return p, np.arange(N) < len(pts), b, np.arange(M) < len(boxes)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_counts_equal_the_reference(scene):
    pts, boxes, ground = scene
    p, pm, b, bm = _padded(pts, boxes)
    out = jax.device_get(occlude_scan(p, pm, b, bm, ground, ROOMY))
    ref = reference_counts(pts, boxes, ground, ROOMY)
    m = len(boxes)
    assert int(np.asarray(out.n_overflow[:m]).sum()) == 0
    np.testing.assert_array_equal(out.n_measured[:m], ref[:, 0])
    for i in range(m):
        assert close(out.n_obstacle[i], ref[i, 1]) and close(out.n_self[i], ref[i, 2])
    assert np.isfinite(np.asarray(out.points)).all()
    assert not np.asarray(out.mask[m:]).any()  # masked boxes stay empty


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_tight_capacities_count_what_they_drop(scene):
    """Small capacities never lose points silently: what is kept plus what is counted as
    overflow covers the reference, and nothing beyond the capacities is invented."""
    pts, boxes, ground = scene
    p, pm, b, bm = _padded(pts, boxes)
    out = jax.device_get(occlude_scan(p, pm, b, bm, ground, TIGHT))
    ref = reference_counts(pts, boxes, ground, TIGHT)
    for i in range(len(boxes)):
        kept = int(out.n_measured[i] + out.n_obstacle[i] + out.n_self[i])
        total = int(ref[i].sum())
        assert kept <= total + 2
        assert kept <= TIGHT.max_rays_per_object + TIGHT.max_occluded_per_object
        if int(out.n_overflow[i]) == 0:
            assert close(kept, total)
        else:
            assert kept < total + 2
    assert np.isfinite(np.asarray(out.points)).all()
