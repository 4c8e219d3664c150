"""Issue 12: an occluded step that lands exactly ON the ground is kept.

``occjax.occlusion``'s rule: a ray's steps ``Q_k = P (L + k s) / L`` run until "the first step that
falls below the ground (``Q_k.z < ground_height``) ... is dropped", so a step with
``Q_k.z == ground_height`` is kept and the next one (below) ends the ray. The numbers are chosen
so that float32 is exact: ``P = (2, 2, -1)`` has ``L = 3``, the step ``s = 0.75`` gives
``s / L = 1/4``, so ``Q_k = P (1 + k / 4)`` and ``Q_4 = (4, 4, -2)`` exactly; every ground below is
exactly ``-2`` there. The box holds ``Q_3, Q_4, Q_5`` (none on a face), so exactly two occluded
points (``Q_3``, ``Q_4``) are expected: one if the tie were dropped, three if the ray went on.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from occjax.ground import PlaneGround, PolarGround, ground_height
from occjax.occlusion import SOURCE_OBSTACLE, OcclusionConfig, occlude_scan, ray_stops
from occjax.reference import reference_counts

CFG = OcclusionConfig(
    step=0.75, max_pool_rays=16, max_rays_per_object=16, max_occluded_per_object=64,
    max_long_rays=16,
)
P = np.array([[2.0, 2.0, -1.0]], np.float32)  # |P| = 3
TIE = np.array([4.0, 4.0, -2.0], np.float32)  # Q_4, exactly on the ground
# x, y in [3.25, 4.75], z in [-2.5, -1.5]: Q_3 = (3.5, 3.5, -1.75), Q_4, Q_5 = (4.5, 4.5, -2.25)
BOX = np.array([[4.0, 4.0, -2.0, 1.5, 1.5, 1.0, 0.0]], np.float32)


def _flat_polar(c: float) -> PolarGround:
    edges = jnp.arange(0.0, 41.0, 1.0, dtype=jnp.float32)
    return PolarGround(
        heights=jnp.full((8, 40), c, jnp.float32),
        valid=jnp.ones((8, 40), bool),
        variance=jnp.zeros((8, 40), jnp.float32),
        bin_edges=edges,
        bin_centres=0.5 * (edges[1:] + edges[:-1]),
    )


GROUNDS = {
    # z = -2 flat: the brief's case (Q_4.z == c in float32)
    "plane_flat": PlaneGround(coef=jnp.array([0.0, 0.0, -2.0], jnp.float32),
                              num_inliers=jnp.int32(0)),
    # z = x / 4 - 3: also -2 at Q_4, and the height above ground along the ray is -t / 2 + 3
    # with dyadic coefficients, so the closed-form crossing is exact too
    "plane_tilted": PlaneGround(coef=jnp.array([0.25, 0.0, -3.0], jnp.float32),
                                num_inliers=jnp.int32(0)),
    "polar_flat": _flat_polar(-2.0),
}


@pytest.mark.parametrize("name", list(GROUNDS))
def test_ground_is_exactly_minus_two_at_the_tie_step(name):
    g = float(ground_height(GROUNDS[name], TIE[None, :2])[0])
    assert g == -2.0 == float(TIE[2])
    q = P[0] * np.float32(1.0 + 4 * (np.float32(CFG.step) / np.float32(3.0)))
    np.testing.assert_array_equal(q, TIE)  # float32 step 4 is the tie point itself


@pytest.mark.parametrize("name", list(GROUNDS))
def test_step_on_the_ground_is_kept_by_ray_stops(name):
    assert np.asarray(ray_stops(GROUNDS[name], P, CFG)).tolist() == [4]


# occlude_scan's windowed polar crossing (ray_ground.pool_stops -> _polar_first_below) tests the
# height above ground as a * t + b < 0 with a = z / L - slope * rho rounded to float32 (-1/3
# here, t = 6, b = 2): op by op that is exactly 0 (kept), but compiled, XLA:CPU contracts it into
# a fused multiply-add and gets -6e-8 (below), so step 4 is dropped. The literal rule (float32
# Q_4.z == -2 == ground) and the NumPy reference keep it.
POLAR_TIE_BUG = pytest.mark.xfail(
    strict=True,
    reason="issue 12: occlude_scan's windowed PolarGround crossing drops a step exactly on the "
    "ground (float32 rounding of the closed form; occjax/ray_ground.py first_below_linear)",
)


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=POLAR_TIE_BUG) if n.startswith("polar") else n for n in GROUNDS]
)
def test_step_on_the_ground_is_kept_by_occlude_scan(name):
    out = occlude_scan(P, None, BOX, None, GROUNDS[name], CFG)
    pts = np.asarray(out.points[0])
    src = np.asarray(out.source[0])
    mask = np.asarray(out.mask[0])
    occ = pts[mask & (src == SOURCE_OBSTACLE), :3]
    assert int(out.n_measured[0]) == 0 and int(out.n_self[0]) == 0
    assert int(out.n_overflow[0]) == 0
    assert int(out.n_obstacle[0]) == 2, occ
    occ = occ[np.argsort(-occ[:, 2])]
    np.testing.assert_array_equal(occ, [[3.5, 3.5, -1.75], TIE])  # Q_3 and the tie Q_4


@pytest.mark.parametrize("name", list(GROUNDS))
def test_step_on_the_ground_is_kept_by_the_reference(name):
    counts = reference_counts(P, BOX, GROUNDS[name], CFG)
    np.testing.assert_array_equal(counts, [[0, 2, 0]])


def test_lower_ground_keeps_the_next_step_and_higher_ground_drops_the_tie_step():
    """Controls on the same ray: a flat ground at -2.25 keeps Q_5 as well (again exactly on the
    ground; Q_6 = (5, 5, -2.5) is out of the box), one at -1.875 drops Q_4 (below it)."""
    lower = _flat_polar(-2.25)
    higher = _flat_polar(-1.875)
    for ground, expect in ((lower, 3), (higher, 1)):
        out = occlude_scan(P, None, BOX, None, ground, CFG)
        assert int(out.n_obstacle[0]) == expect
        np.testing.assert_array_equal(reference_counts(P, BOX, ground, CFG), [[0, expect, 0]])
