"""occjax.xla_cpu: the fast forms give exactly the plain results (NumPy references)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from occjax.xla_cpu import any_rows, cumsum, first_true, materialize, min_cols


@pytest.mark.parametrize("n", [1, 15, 16, 17, 1000])
def test_cumsum_equals_numpy_along_either_axis(n):
    x = np.random.default_rng(n).integers(-5, 6, size=(3, n)).astype(np.int32)
    np.testing.assert_array_equal(jax.jit(cumsum)(x), np.cumsum(x, axis=1))
    np.testing.assert_array_equal(jax.jit(lambda v: cumsum(v, axis=0))(x.T), np.cumsum(x.T, 0))


@pytest.mark.parametrize("size", [1, 7, 50, 300])
def test_first_true_equals_nonzero(size):
    flags = np.random.default_rng(size).random(200) < 0.2
    idx, valid, count = jax.jit(first_true, static_argnums=1)(flags, size)
    ref = np.nonzero(flags)[0]
    assert int(count) == len(ref)
    k = min(size, len(ref))
    np.testing.assert_array_equal(np.asarray(valid), np.arange(size) < len(ref))
    np.testing.assert_array_equal(np.asarray(idx)[:k], ref[:k])
    assert np.all(np.asarray(idx)[k:] == 0)
    given = jax.jit(first_true, static_argnums=1)(flags, size, np.cumsum(flags).astype(np.int32))
    for a, b in zip(given, (idx, valid, count), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("cols", [1, 2, 5, 8, 13])
def test_min_cols_and_any_rows(cols):
    rng = np.random.default_rng(cols)
    x = rng.normal(size=(4, 6, cols)).astype(np.float32)
    np.testing.assert_array_equal(jax.jit(min_cols)(x), x.min(axis=-1))
    flags = rng.random((cols, 40)) < 0.1
    np.testing.assert_array_equal(jax.jit(any_rows)(flags), flags.any(axis=0))


def test_materialize_is_the_identity():
    tree = (jnp.arange(5.0), {"b": jnp.array([True, False])})
    out = jax.jit(lambda t: materialize(t, jnp.int32(3)))(tree)
    for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(tree), strict=True):
        np.testing.assert_array_equal(a, b)
