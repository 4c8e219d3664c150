"""Mask-aware sampling of an object's measured and occluded points to a fixed size, for the network.

``sample_points(key, obj, num_points, occluded_fraction)`` draws ``num_points`` of the valid slots
of an :class:`occjax.occlusion.OccludedObject` (or of any ``(points, mask)`` with the ``o`` flag in
column 3): ``round(num_points * occluded_fraction)`` occluded points (``o = 1``) and the rest
measured (``o = 0``), each set drawn uniformly without replacement. Where one side has too few
points the other fills in; only where the object has fewer valid points than ``num_points`` are
all of them taken and the remaining outputs drawn again, uniformly with replacement, from them.
An object without any valid point gives an all-masked output (zeros). Pure, jit- and vmap-able.

``sample_modes`` samples one object under several masks at once (the input modes of
``occjax.frame``): the same numbers as ``sample_masked`` per mask with the object's key, with
the random scores drawn once instead of per mask (they are most of the sampler's cost on CPU).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _shares(n_meas, n_occ, num_points: int, occluded_fraction):
    """Numbers (measured, occluded) to draw without replacement (int32 scalars)."""
    want_occ = jnp.round(num_points * jnp.asarray(occluded_fraction, jnp.float32)).astype(jnp.int32)
    want_occ = jnp.clip(want_occ, 0, num_points)
    take_occ = jnp.minimum(want_occ, n_occ)
    take_meas = jnp.minimum(num_points - take_occ, n_meas)
    take_occ = jnp.minimum(num_points - take_meas, n_occ)  # measured side short: fill from occluded
    return take_meas, take_occ


def _order(scores, ok, num_points: int):
    """Row indices (num_points,) int32: the rows where ``ok`` (K,) holds first, in decreasing
    order of their uniform ``scores`` (K,) (a Gumbel top-k: a uniformly random order), then
    others; padded with 0 where K < num_points."""
    size = min(num_points, scores.shape[0])
    _, idx = jax.lax.top_k(jnp.where(ok, scores, -1.0), size)
    if size < num_points:
        idx = jnp.concatenate([idx, jnp.zeros((num_points - size,), idx.dtype)])
    return idx


def _assemble(k_fill, points, meas_idx, occ_idx, n_meas, n_occ, num_points, occluded_fraction):
    """The sample from the two orders: ``take_meas`` measured draws, then ``take_occ`` occluded
    ones, then repeats (uniform over the taken rows) where the object has too few."""
    p = num_points
    take_meas, take_occ = _shares(n_meas, n_occ, p, occluded_fraction)
    i = jnp.arange(p)
    first = jnp.where(i < take_meas, meas_idx[i], occ_idx[jnp.clip(i - take_meas, 0, p - 1)])
    n_valid = take_meas + take_occ
    # repeats (only when the object has fewer than p valid rows): uniform over the taken ones
    rep = jax.random.randint(k_fill, (p,), 0, jnp.maximum(n_valid, 1))
    idx = jnp.where(i < n_valid, first, first[rep])
    out_mask = (i < n_valid) | ((n_valid > 0) & (i >= n_valid))
    return jnp.where(out_mask[:, None], points[idx], 0), out_mask


def sample_masked(key, points, mask, num_points: int, occluded_fraction):
    """Samples ``num_points`` rows of points (K, D) (column 3 = o flag) where mask (K,) holds.

    Returns (points (num_points, D), mask (num_points,) bool): first the measured draws, then
    the occluded draws, then (only for objects with fewer than num_points valid rows) repeats.
    """
    k_meas, k_occ, k_fill = jax.random.split(key, 3)
    points = jnp.asarray(points)
    mask = jnp.asarray(mask, bool)
    is_occ = points[:, 3] > 0.5
    meas_ok, occ_ok = mask & ~is_occ, mask & is_occ
    k = points.shape[0]
    meas_idx = _order(jax.random.uniform(k_meas, (k,)), meas_ok, num_points)
    occ_idx = _order(jax.random.uniform(k_occ, (k,)), occ_ok, num_points)
    return _assemble(k_fill, points, meas_idx, occ_idx, jnp.sum(meas_ok), jnp.sum(occ_ok),
                     num_points, occluded_fraction)


def sample_modes(key, points, masks, num_points: int, occluded_fractions,
                 measured_rows: int | None = None):
    """``sample_masked(key, points, masks[g], num_points, occluded_fractions[g])`` for every mask
    g of masks (G, K) at once (the sample modes of one object share its key).

    The same key gives every mask the same random scores, so they are drawn once for all G
    (two draws of K instead of 2 G; the orders are still taken per mask): the same numbers as G
    calls of ``sample_masked``.

    Args:
      key: PRNG key; points (K, D) f32 (column 3 = o flag); masks (G, K) bool;
      occluded_fractions: (G,) f32 (may be traced).
      measured_rows: static, optional: the measured rows (o = 0) all lie in rows
        ``[0, measured_rows)`` and the occluded ones (o = 1) from it on (the layout of an
        ``OccludedObject``, whose first ``max_rays_per_object`` slots hold its measured points):
        each side is then ranked over its own rows only, and the measured scores are drawn for
        those rows only. The result is the same (a row's score does not depend on how many are
        drawn with JAX's default ``jax_threefry_partitionable``; without it, another uniform
        sample) as long as the layout holds; rows off it (a measured row from
        ``measured_rows`` on, an occluded one before it) are never drawn.
    Returns:
      (points (G, num_points, D), mask (G, num_points) bool).
    """
    k_meas, k_occ, k_fill = jax.random.split(key, 3)
    points = jnp.asarray(points)
    masks = jnp.asarray(masks, bool)
    k = points.shape[0]
    r = k if measured_rows is None else min(int(measured_rows), k)
    is_occ = points[:, 3] > 0.5
    meas_ok, occ_ok = masks & ~is_occ, masks & is_occ  # (G, K)
    meas_scores = jax.random.uniform(k_meas, (r,))
    occ_scores = jax.random.uniform(k_occ, (k,))

    def orders(scores, ok, start):  # (G, num_points) rows of each mask's side, ranked
        if scores.shape[0] == 0:  # the side has no rows: nothing to draw from
            return jnp.zeros((ok.shape[0], num_points), jnp.int32)
        return start + jax.vmap(lambda o: _order(scores, o, num_points))(ok)

    if measured_rows is not None:  # each side within its own rows (others are never drawn)
        meas_ok, occ_ok, occ_scores = meas_ok[:, :r], occ_ok[:, r:], occ_scores[r:]
    meas_idx = orders(meas_scores, meas_ok, 0)
    occ_idx = orders(occ_scores, occ_ok, k - occ_ok.shape[1])  # back to rows of the object
    per_mask = lambda mi, oi, nm, no, f: _assemble(  # noqa: E731
        k_fill, points, mi, oi, nm, no, num_points, f)
    return jax.vmap(per_mask)(meas_idx, occ_idx, meas_ok.sum(axis=1), occ_ok.sum(axis=1),
                              jnp.asarray(occluded_fractions, jnp.float32))


def sample_points(key, obj, num_points: int, occluded_fraction=0.5):
    """Fixed-size sample of one OccludedObject's valid points (see the module docstring).

    Args:
      key: PRNG key.
      obj: OccludedObject (one object; vmap for many).
      num_points: P, static.
      occluded_fraction: share of occluded points in [0, 1] (may be traced).
    Returns:
      (points (P, 4) f32 x, y, z, o; mask (P,) bool).
    """
    return sample_masked(key, obj.points, obj.mask, num_points, occluded_fraction)
