"""occjax.ray_ground against step-by-step NumPy marching (float64) along each ray.

A ray through the measured point P (distance L) has steps ``Q_k = (L + k s) P / L``, k >= 1; the
reference walks them one by one and compares each step's height with the ground's, the plane
``z = a x + b y + c`` or the polar model as ``occjax.ground`` documents it (np.interp along range
between bin centres, clamped; linear between the two nearest sector centres). Steps within
1e-4 m of the ground (float32 may put them on either side) are left out of the exact
comparisons; hand-made exact cases pin the ``<`` and the half-open pieces.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from occjax import ray_ground
from occjax.ground import PlaneGround, PolarGround
from occjax.occlusion import OcclusionConfig

STEP = 0.3
K_MAX = 400  # steps marched: 120 m at 0.3 m
S, CENTRES = 8, np.array([3.0, 7.0, 11.0, 15.0, 19.0], np.float32)


def polar_ground() -> PolarGround:
    rng = np.random.default_rng(2)
    heights = (-1.7 + rng.uniform(-0.4, 0.4, (S, len(CENTRES)))).astype(np.float32)
    edges = np.concatenate([[1.0], CENTRES + 2.0]).astype(np.float32)
    return PolarGround(heights=jnp.asarray(heights), valid=jnp.ones(heights.shape, bool),
                       variance=jnp.full(heights.shape, 0.01, jnp.float32),
                       bin_edges=jnp.asarray(edges), bin_centres=jnp.asarray(CENTRES))


PLANE = PlaneGround(coef=jnp.array([0.02, -0.03, -1.6], jnp.float32),
                    num_inliers=jnp.array(100, jnp.int32))
POLAR = polar_ground()


def polar_height(heights: np.ndarray, x, y) -> np.ndarray:
    """The documented polar interpolation, float64, from the sector geometry: sector s covers
    azimuths from -pi + s 2pi/S, its centre half a sector on."""
    heights = np.asarray(heights, np.float64)
    u = (np.arctan2(y, x) + math.pi) / (2 * math.pi / S) - 0.5
    s0 = np.floor(u).astype(int)
    w = u - s0
    r = np.hypot(x, y)
    pairs = list(zip(r.ravel(), s0.ravel(), strict=True))
    h0 = np.array([np.interp(rr, CENTRES, heights[s % S]) for rr, s in pairs])
    h1 = np.array([np.interp(rr, CENTRES, heights[(s + 1) % S]) for rr, s in pairs])
    return ((1 - w.ravel()) * h0 + w.ravel() * h1).reshape(np.shape(x))


def plane_height(x, y):
    a, b, c = np.asarray(PLANE.coef, np.float64)
    return a * x + b * y + c


def rays(n: int = 96) -> np.ndarray:
    """(n, 3) f32 points at any azimuth, 2-25 m out, most of them below the sensor."""
    rng = np.random.default_rng(3)
    az, r = rng.uniform(-math.pi, math.pi, n), rng.uniform(2.0, 25.0, n)
    z = rng.uniform(-1.6, 0.3, n)
    return np.stack([r * np.cos(az), r * np.sin(az), z], axis=1).astype(np.float32)


POINTS = rays()


def march(points: np.ndarray, height) -> tuple[np.ndarray, np.ndarray]:
    """(first below-ground step k >= 1 (inf: none within K_MAX), ambiguous (a step up to it
    within 1e-4 m of the ground))."""
    p = points.astype(np.float64)
    dist = np.linalg.norm(p, axis=1)
    k = np.arange(1, K_MAX + 1, dtype=np.float64)
    q = ((dist[:, None] + k[None] * STEP) / dist[:, None])[..., None] * p[:, None]  # (C, K, 3)
    dz = q[..., 2] - height(q[..., 0], q[..., 1])
    below = dz < 0
    first = np.where(below.any(axis=1), k[np.argmax(below, axis=1)], np.inf)
    upto = k[None] <= np.where(np.isfinite(first), first, K_MAX)[:, None]
    return first, (upto & (np.abs(dz) < 1e-4)).any(axis=1)


@jax.jit
def full_solve(ground, points):
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    dist = jnp.sqrt(x * x + y * y + z * z)
    return ray_ground.first_below_full(ground, x, y, z, dist, STEP)


@pytest.mark.parametrize("name", ["plane", "polar"])
def test_first_below_full_is_the_first_marched_step_below_ground(name):
    ground, height = ((PLANE, plane_height) if name == "plane"
                      else (POLAR, lambda x, y: polar_height(POLAR.heights, x, y)))
    want, ambiguous = march(POINTS, height)
    got = np.asarray(full_solve(ground, POINTS))
    clear = ~ambiguous
    assert clear.sum() >= 80
    beyond = np.isinf(want) & (got > K_MAX)  # below ground only after the steps marched
    np.testing.assert_array_equal(np.where(beyond, np.inf, got)[clear], want[clear])
    assert np.isfinite(want).sum() >= 40 and np.isinf(want).sum() >= 5  # both kinds of ray
    if name == "polar":  # the sector and range pieces matter: the plane does not give this
        assert not np.array_equal(got, np.asarray(full_solve(PLANE, POINTS)))


def test_without_ground_no_ray_stops():
    x = jnp.ones(3)
    assert np.isinf(np.asarray(ray_ground.first_below_full(None, x, x, -x, x, STEP))).all()


N_LINEAR = 400  # rays of the first_below_linear checks (one compiled shape)


def linear(a, b, t_lo, t_hi, dist, step) -> np.ndarray:
    """first_below_linear of N_LINEAR rays (float32; shorter inputs padded, the result cut)."""
    n = len(a)
    args = [np.resize(np.asarray(v, np.float32), N_LINEAR) for v in (a, b, t_lo, t_hi, dist)]
    return np.asarray(_linear(*args, np.float32(step)))[:n]


_linear = jax.jit(ray_ground.first_below_linear)


def brute_linear(a, b, t_lo, t_hi, dist, step, k_max=500):
    k = np.arange(1, k_max + 1, dtype=np.float64)
    t = dist[:, None] + k[None] * step
    f = a[:, None] * t + b[:, None]
    ok = (f < 0) & (t >= t_lo[:, None]) & (t < t_hi[:, None])
    first = np.where(ok.any(axis=1), k[np.argmax(ok, axis=1)], np.inf)
    ambiguous = ((np.abs(f) < 1e-4) | (np.abs(t - t_lo[:, None]) < 1e-4)
                 | (np.abs(t - t_hi[:, None]) < 1e-4)).any(axis=1)
    return first, ambiguous


def test_first_below_linear_matches_brute_force():
    rng = np.random.default_rng(4)
    n = N_LINEAR
    a = rng.uniform(-0.2, 0.2, n)
    b = rng.uniform(-1.0, 3.0, n)
    dist = rng.uniform(1.0, 30.0, n)
    t_lo = dist + rng.uniform(-5.0, 40.0, n)
    t_hi = t_lo + rng.uniform(0.0, 60.0, n)
    want, ambiguous = brute_linear(a, b, t_lo, t_hi, dist, STEP)
    got = linear(a, b, t_lo, t_hi, dist, STEP)
    clear = ~ambiguous
    assert clear.sum() >= 300 and np.isfinite(want[clear]).sum() >= 100
    np.testing.assert_array_equal(got[clear], want[clear])


def test_first_below_linear_exact_cases():
    """Height above ground f(t) = a t + b along the ray, t_k = 10 + k (dist 10 m, step 1 m,
    exact in float32): the first step with f < 0 (f = 0 is on the ground, not below) within the
    piece [t_lo, t_hi) (t_lo included, t_hi not)."""
    cases = [  # (a, b, t_lo, t_hi) -> first step
        ((-1.0, 12.0, 0.0, math.inf), 3.0),  # f(12) = 0 at k = 2: on the ground; k = 3 below
        ((-1.0, 12.5, 0.0, math.inf), 3.0),
        ((0.0, -1.0, 0.0, math.inf), 1.0),  # below everywhere: the first step
        ((0.0, -1.0, 14.0, 20.0), 4.0),  # t_lo = t_4 is in the piece
        ((0.0, -1.0, 14.0, 14.0), math.inf),  # an empty piece
        ((-1.0, 12.0, 0.0, 13.0), math.inf),  # t_hi = t_3 is not in the piece
        ((-1.0, 12.0, 0.0, 13.5), 3.0),
        ((1.0, -12.0, 0.0, math.inf), 1.0),  # increasing: below at the start only
        ((1.0, -10.0, 0.0, math.inf), math.inf),  # f(11) = 1 > 0 from k = 1 on
        ((0.0, 0.0, 0.0, math.inf), math.inf),  # on the ground all along: never below
    ]
    a, b, lo, hi = zip(*[c for c, _ in cases], strict=True)
    got = linear(a, b, lo, hi, np.full(len(cases), 10.0), 1.0)
    assert got.tolist() == [k for _, k in cases]


def test_last_valid_step_hand_cases():
    config = OcclusionConfig(step=0.5, max_range=10.0)
    k_ground = jnp.array([5.0, math.inf, 1.0, math.inf, 30.0])
    dist = jnp.array([4.0, 4.0, 4.0, 11.0, 2.75])
    # range: floor((10 - 4) / 0.5) = 12 steps; below ground at k: k - 1; beyond the range: 0
    assert np.asarray(ray_ground.last_valid_step(k_ground, dist, config)).tolist() == [
        4.0, 12.0, 0.0, 0.0, 14.0]


POOL_CONFIG = OcclusionConfig(step=STEP, max_range=60.0, ground_window=2, max_long_rays=16)


@jax.jit
def pool_solve(points, first, last, ok):
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    dist = jnp.sqrt(x * x + y * y + z * z)
    return ray_ground.pool_stops(POLAR, x, y, z, dist, first, last, ok, POOL_CONFIG)


def test_pool_stops_equal_the_full_solve_up_to_the_last_in_box_step():
    """The windowed solve of the pooled rays (2 ground pieces from the first step, room for 16
    long rays) stops each ray where the full solve does, as far as any box's in-box steps
    reach; rays that need every piece beyond ``max_long_rays`` are reported unresolved (only
    for boxes the ray has steps in), never silently cut."""
    rng = np.random.default_rng(5)
    m, c = 3, len(POINTS)
    first = rng.integers(1, 60, (m, c)).astype(np.float32)
    last = (first + rng.integers(-5, 150, (m, c))).astype(np.float32)
    dist = np.linalg.norm(POINTS.astype(np.float64), axis=1)
    k_full = np.asarray(full_solve(POLAR, POINTS))
    # last_valid_step as documented: before the first below-ground step, within max_range
    full = np.clip(np.minimum(k_full - 1, np.floor((60.0 - dist) / STEP)), 0, 2.0**30)
    few = np.zeros((m, c), bool)
    few[:, :10] = True  # 10 rays with in-box steps: room for all of them
    n_unresolved = {}
    for name, ok in (("few", few), ("many", rng.random((m, c)) < 0.8)):
        stop, unresolved = jax.tree_util.tree_map(np.asarray, pool_solve(POINTS, first, last, ok))
        has = ok & (first <= last)
        assert stop.shape == (c,) and unresolved.shape == (m, c)
        assert not (unresolved & ~has).any()
        resolved = has & ~unresolved
        np.testing.assert_allclose(np.minimum(stop, last)[resolved],
                                   np.minimum(full, last)[resolved], atol=0)
        n_unresolved[name] = (unresolved.any(axis=0).sum(), has.any(axis=0).sum())
    assert n_unresolved["few"][0] == 0
    # with room for 16 long rays, the rest are reported
    assert 0 < n_unresolved["many"][0] <= n_unresolved["many"][1] - 16
