"""occjax.sampling: the documented shares, order, uniformity, repeats and empty objects.

Small synthetic objects of 12 rows whose x coordinate is the row number, so that every drawn
point names its row; the expected counts are worked out by hand from the module's rule
(``round(P * occluded_fraction)`` occluded, the other side filling in, repeats only when the
object has fewer valid rows than P) and the distributions are checked over many keys.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from occjax import sampling
from occjax.occlusion import OccludedObject

K, P = 12, 8  # rows of the object, points drawn (one compiled shape for the whole file)
MEASURED = np.arange(K) < 6  # rows 0..5 measured (o = 0), rows 6..11 occluded (o = 1)
N_KEYS = 4000


def rows_object(k: int = K) -> np.ndarray:
    """(k, 4) points: x = row number, y = 2 * row, z = -row, o = 1 on the occluded rows."""
    r = np.arange(k, dtype=np.float32)
    return np.stack([r, 2 * r, -r, (~(np.arange(k) < 6)).astype(np.float32)], axis=1)


POINTS = rows_object()


@functools.partial(jax.jit, static_argnames=("num_points",))
def _draws(keys, points, mask, fraction, num_points):
    return jax.vmap(lambda k: sampling.sample_masked(k, points, mask, num_points, fraction))(keys)


def keys(seed: int = 0):
    return jax.random.split(jax.random.key(seed), N_KEYS)


def draws(mask, fraction, seed=0):
    """``sample_masked`` of the 12-row object under ``mask`` for N_KEYS keys: (points (N_KEYS,
    P, 4), mask (N_KEYS, P), rows (N_KEYS, P) int: the drawn row numbers). Always the same
    shapes: one compiled program."""
    p, m = _draws(keys(seed), POINTS, np.asarray(mask, bool), np.float32(fraction), num_points=P)
    p, m = np.asarray(p), np.asarray(m)
    return p, m, np.rint(p[..., 0]).astype(int)


def valid(rows) -> np.ndarray:
    out = np.zeros(K, bool)
    out[list(rows)] = True
    return out


ALL = np.ones(K, bool)

# (mask, occluded_fraction, measured drawn, occluded drawn) worked out by hand from the rule
CASES = [
    (ALL, 0.5, 4, 4),  # round(8 * 0.5) = 4 occluded
    (ALL, 0.35, 5, 3),  # round(2.8) = 3
    (ALL, 0.3, 6, 2),  # round(2.4) = 2
    (ALL, 0.0, 6, 2),  # only 6 measured rows: the occluded side fills in
    (ALL, 1.0, 2, 6),  # only 6 occluded rows: the measured side fills in
    (valid([0, 1, 6, 7, 8, 9, 10, 11]), 0.25, 2, 6),  # 2 measured only: 6 occluded
    (valid([0, 3, 4, 5, 9]), 0.5, 4, 1),  # 5 valid: all of them, then 3 repeats
    (valid([0, 2, 7]), 0.5, 2, 1),  # 3 valid: all, then 5 repeats
]


@pytest.mark.parametrize("mask, fraction, n_meas, n_occ", CASES)
def test_shares_order_and_validity(mask, fraction, n_meas, n_occ):
    p, m, rows = draws(mask, fraction)
    taken = n_meas + n_occ
    assert m.all()  # an object with any valid row fills every output slot
    assert mask[rows].all()  # never a masked row
    # the output rows are input rows, unchanged (all 4 columns)
    np.testing.assert_array_equal(p, POINTS[rows])
    # first the measured draws, then the occluded ones, then the repeats
    assert (p[:, :n_meas, 3] == 0).all() and (p[:, n_meas:taken, 3] == 1).all()
    # without replacement: the first `taken` rows are distinct, and are every valid row when
    # the object has fewer valid rows than P
    for r in rows[:300]:
        assert len(set(r[:taken])) == taken
        if mask.sum() < P:
            assert set(r[:taken]) == set(np.flatnonzero(mask))
            assert set(r[taken:]) <= set(r[:taken])  # repeats of the taken rows


def test_draws_are_uniform_without_replacement():
    """Each side's rows are drawn with equal probability (inclusion take / n) and in a random
    order (the first measured slot is uniform over the measured rows)."""
    mask = valid([0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11])  # 5 measured, 6 occluded valid
    _, _, rows = draws(mask, 0.5)
    meas, occ = rows[:, :4], rows[:, 4:]
    for row in (0, 1, 2, 3, 4):
        assert np.mean((meas == row).any(axis=1)) == pytest.approx(4 / 5, abs=0.03)
        assert np.mean(rows[:, 0] == row) == pytest.approx(1 / 5, abs=0.03)
    for row in range(6, 12):
        assert np.mean((occ == row).any(axis=1)) == pytest.approx(4 / 6, abs=0.03)
        assert np.mean(rows[:, 4] == row) == pytest.approx(1 / 6, abs=0.03)
    assert not (rows == 5).any()  # masked


def test_repeats_are_uniform_over_every_taken_row():
    """With fewer valid rows than P, the extra slots repeat the taken rows uniformly: the last
    taken row as often as the first."""
    mask = valid([0, 2, 7])
    _, _, rows = draws(mask, 0.5)
    rep = rows[:, 3:].ravel()
    for row in (0, 2, 7):
        assert np.mean(rep == row) == pytest.approx(1 / 3, abs=0.02)
    # a single valid row: every slot is that row
    _, m, rows = draws(valid([9]), 0.5)
    assert m.all() and (rows == 9).all()


def test_empty_object_is_all_masked_zeros():
    p, m, _ = draws(np.zeros(K, bool), 0.5)
    assert not m.any() and not p.any()


def test_more_points_than_rows_and_determinism():
    """P > K: every row once, then repeats; the same key gives the same sample, another key
    another one."""
    p, m = _draws(keys(7)[:4], POINTS, ALL, np.float32(0.5), num_points=20)
    p, m = np.asarray(p), np.asarray(m)
    assert m.all()
    for q in p:
        rows = np.rint(q[:, 0]).astype(int)
        assert set(rows[:K]) == set(range(K)) and set(rows[K:]) <= set(range(K))
        # 10 occluded wanted, only 6: the 6 measured first, then the 6 occluded
        assert (q[:6, 3] == 0).all() and (q[6:K, 3] == 1).all()
    a, _, rows = draws(ALL, 0.5, seed=1)
    np.testing.assert_array_equal(a, draws(ALL, 0.5, seed=1)[0])
    assert len({tuple(r) for r in rows[:100]}) > 90  # keys differ: samples differ


def _object(points, mask) -> OccludedObject:
    z = jnp.zeros((), jnp.int32)
    source = jnp.asarray(points[:, 3] > 0, jnp.int8)
    return OccludedObject(points=jnp.asarray(points), source=source,
                          mask=jnp.asarray(mask), n_measured=z, n_obstacle=z, n_self=z,
                          n_overflow=z, n_dropped_rays=z, n_dropped_steps=z, n_dropped_points=z,
                          n_rays=z)


def test_sample_points_is_sample_masked_of_the_object():
    mask = valid([0, 1, 2, 6, 7, 8, 9])
    obj = _object(POINTS, mask)
    p, m = jax.jit(jax.vmap(lambda k: sampling.sample_points(k, obj, P, 0.25)))(keys(3))
    q, n, _ = draws(mask, 0.25, seed=3)
    np.testing.assert_array_equal(np.asarray(p), q)
    np.testing.assert_array_equal(np.asarray(m), n)


@functools.partial(jax.jit, static_argnames=("measured_rows",))
def _modes(keys, points, masks, fractions, measured_rows):
    return jax.vmap(lambda k: sampling.sample_modes(k, points, masks, P, fractions,
                                                    measured_rows=measured_rows))(keys)


def test_sample_modes_is_sample_masked_per_mask():
    """Every mask at once with the object's key: the numbers of one ``sample_masked`` per mask
    (with ``measured_rows``: the layout of an OccludedObject, measured rows first, as
    ``occjax.frame`` samples)."""
    masks = np.stack([MEASURED, ALL, valid([0, 2, 7]), np.zeros(K, bool)])
    fractions = np.array([0.0, 0.5, 0.5, 0.5], np.float32)
    want = [draws(m, f, seed=11) for m, f in zip(masks, fractions, strict=True)]
    p, m = _modes(keys(11), POINTS, masks, fractions, 6)
    for g, (wp, wm, _) in enumerate(want):
        np.testing.assert_array_equal(np.asarray(p)[:, g], wp)
        np.testing.assert_array_equal(np.asarray(m)[:, g], wm)
