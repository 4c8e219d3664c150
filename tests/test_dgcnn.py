"""DGCNN: k-NN against NumPy brute force, EdgeConv against a naive loop (values, batch
statistics, gradients), mask invariance, parameter counts, global features, a tiny training."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from occjax.models.dgcnn import (
    DGCNN,
    EdgeConv,
    adjacency_counts,
    edge_moments,
    knn,
    neighbour_max,
)
from occjax.models.pointnet import BN_EPSILON, BN_MOMENTUM

# ----------------------------------------------------------------------------- references


def brute_knn(x: np.ndarray, mask: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Plain NumPy k-NN: squared distances by differences (float64), padding excluded, stable
    sort (equal distances: lower index first), slot r -> (r mod n_valid)-th nearest."""
    b, n, _ = x.shape
    idx = np.zeros((b, n, k), np.int64)
    dist = np.full((b, n, k), np.inf)
    x = x.astype(np.float64)
    for s in range(b):
        cand = np.flatnonzero(mask[s])
        if cand.size == 0:
            continue
        for i in range(n):
            d = np.sum((x[s, cand] - x[s, i]) ** 2, axis=-1)
            order = np.argsort(d, kind="stable")
            slots = np.arange(k) % cand.size
            idx[s, i] = cand[order[slots]]
            dist[s, i] = d[order[slots]]
    return idx, dist


def naive_edge_conv(x, mask, idx, kernel, scale, bias, *, mean=None, var=None):
    """One EdgeConv by loops over every edge (float64). Train mode (mean is None): batch
    statistics over the k edges of every valid point. Returns (out, mean, var)."""
    x = np.asarray(x, np.float64)
    b, n, c = x.shape
    k = idx.shape[-1]
    edges = np.zeros((b, n, k, 2 * c))
    for s in range(b):
        for i in range(n):
            for r in range(k):
                j = idx[s, i, r]
                edges[s, i, r] = np.concatenate([x[s, i], x[s, j] - x[s, i]])
    e = edges @ np.asarray(kernel, np.float64)  # (B, N, k, C')
    if mean is None:
        sel = e[np.asarray(mask, bool)].reshape(-1, e.shape[-1])
        mean, var = sel.mean(axis=0), sel.var(axis=0)
    y = (e - mean) / np.sqrt(var + BN_EPSILON) * scale + bias
    y = np.where(y > 0, y, 0.2 * y)
    return y.max(axis=2), mean, var


def naive_edge_conv_jnp(x, mask, idx, kernel, scale, bias):
    """The same in jnp (materialised (B, N, k, 2C) edges), train mode, for gradients."""
    b, n, c = x.shape
    xj = jax.vmap(lambda xs, ids: xs[ids])(x, idx)  # (B, N, k, C)
    xi = jnp.broadcast_to(x[:, :, None, :], xj.shape)
    e = jnp.concatenate([xi, xj - xi], axis=-1) @ kernel
    w = jnp.broadcast_to(mask[:, :, None, None], e.shape[:3] + (1,)).astype(jnp.float32)
    cnt = jnp.sum(w)
    mean = jnp.sum(e * w, axis=(0, 1, 2)) / cnt
    var = jnp.sum(jnp.square(e - mean) * w, axis=(0, 1, 2)) / cnt
    y = (e - mean) * jax.lax.rsqrt(var + BN_EPSILON) * scale + bias
    return jnp.max(jax.nn.leaky_relu(y, 0.2), axis=2)


def _masked_points(seed: int, b: int, n: int, d: int, n_valid: list[int]):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(b, n, d)).astype(np.float32)
    mask = np.zeros((b, n), bool)
    for s, m in enumerate(n_valid):
        mask[s, rng.permutation(n)[:m]] = True  # valid points scattered among padding
    return x, mask


@nnx.jit
def _forward(model, points, mask, key=None, global_features=None):
    """``model(points, mask, ...)`` compiled (eager NNX calls dispatch op by op: slow)."""
    return model(points, mask, global_features=global_features, dropout_key=key)


@nnx.jit
def _edge_forward(conv, x, mask, idx):
    return conv(x, mask, idx)


def _count(model: nnx.Module, kind=nnx.Param) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(model, kind)))


# ---------------------------------------------------------------------------------- k-NN


@pytest.mark.parametrize("k", [1, 5, 12])
def test_knn_matches_numpy_brute_force(k):
    # Samples with many, exactly k, fewer than k, one and no valid points.
    x, mask = _masked_points(0, 6, 24, 5, [24, 17, k, max(1, k - 3), 1, 0])
    x[~mask] = 1e3  # far-away padding: would be everyone's neighbour if it were allowed
    idx, dist = jax.jit(knn, static_argnums=2)(jnp.asarray(x), jnp.asarray(mask), k)
    idx, dist = np.asarray(idx), np.asarray(dist)
    ref_idx, ref_dist = brute_knn(x, mask, k)
    assert idx.shape == dist.shape == (6, 24, k) and idx.dtype == np.int32
    for s in range(6):
        if not mask[s].any():
            assert (idx[s] == 0).all() and np.isinf(dist[s]).all()
            continue
        assert mask[s][idx[s]].all(), "a padded point became a neighbour"
        v = mask[s]
        # continuous random data: no near-ties, so the same neighbours in the same order
        np.testing.assert_array_equal(idx[s][v], ref_idx[s][v])
        np.testing.assert_allclose(dist[s][v], ref_dist[s][v], rtol=1e-4, atol=1e-4)


def test_knn_ties_lower_index_first():
    # Integer lattice: every squared distance is exact in float32 and many are equal.
    g = np.stack(np.meshgrid(np.arange(4), np.arange(4), indexing="ij"), -1).reshape(16, 2)
    x = np.concatenate([g, np.zeros((16, 1))], -1).astype(np.float32)[None]
    mask = np.ones((1, 16), bool)
    idx, dist = jax.jit(knn, static_argnums=2)(jnp.asarray(x), jnp.asarray(mask), 9)
    ref_idx, ref_dist = brute_knn(x, mask, 9)
    np.testing.assert_array_equal(np.asarray(idx), ref_idx)
    np.testing.assert_array_equal(np.asarray(dist), ref_dist)
    assert np.asarray(idx)[0, 5].tolist()[:5] == [5, 1, 4, 6, 9]  # itself, then 4 ties at 1


def test_knn_fewer_valid_points_repeat_in_distance_order():
    x, mask = _masked_points(1, 1, 10, 3, [3])
    idx, _ = jax.jit(knn, static_argnums=2)(jnp.asarray(x), jnp.asarray(mask), 7)
    row = np.asarray(idx)[0, np.flatnonzero(mask[0])[0]]
    assert row[0] == np.flatnonzero(mask[0])[0]  # itself first
    np.testing.assert_array_equal(row[3:6], row[:3])  # then the 3 valid points again, in order
    assert row[6] == row[0]


def test_adjacency_counts():
    idx = jnp.array([[[0, 1, 1], [2, 0, 1], [2, 2, 2]]], jnp.int32)
    a = np.asarray(adjacency_counts(idx))
    np.testing.assert_array_equal(a[0], [[1, 2, 0], [1, 1, 1], [0, 0, 3]])


# ------------------------------------------------------------------------------- EdgeConv


def _edge_case(seed=2, c_in=4, c_out=6, k=5):
    x, mask = _masked_points(seed, 3, 12, c_in, [12, 7, 3])  # the last has fewer than k
    idx, _ = brute_knn(x, mask, k)
    return x, mask, idx.astype(np.int32)


def test_edge_conv_matches_naive_loop_train_and_eval():
    x, mask, idx = _edge_case()
    conv = EdgeConv(4, 6, rngs=nnx.Rngs(0))
    conv.norm.scale[...] = jnp.linspace(-1.5, 2.0, 6)  # negative scales: max of the flipped
    conv.norm.bias[...] = jnp.linspace(-0.3, 0.4, 6)
    kernel = np.asarray(conv.linear.kernel[...])
    scale, bias = np.asarray(conv.norm.scale[...]), np.asarray(conv.norm.bias[...])
    conv.train()
    out = np.asarray(_edge_forward(conv, jnp.asarray(x), jnp.asarray(mask), jnp.asarray(idx)))
    ref, mean, var = naive_edge_conv(x, mask, idx, kernel, scale, bias)
    np.testing.assert_allclose(out[mask], ref[mask], rtol=1e-4, atol=1e-4)
    # running statistics: Flax convention (momentum 0.9 on the old value)
    np.testing.assert_allclose(
        np.asarray(conv.norm.mean[...]), (1 - BN_MOMENTUM) * mean, rtol=1e-4, atol=1e-5
    )
    np.testing.assert_allclose(
        np.asarray(conv.norm.var[...]), BN_MOMENTUM + (1 - BN_MOMENTUM) * var, rtol=1e-4
    )
    conv.eval()
    out = np.asarray(_edge_forward(conv, jnp.asarray(x), jnp.asarray(mask), jnp.asarray(idx)))
    run_mean, run_var = np.asarray(conv.norm.mean[...]), np.asarray(conv.norm.var[...])
    ref, _, _ = naive_edge_conv(x, mask, idx, kernel, scale, bias, mean=run_mean, var=run_var)
    np.testing.assert_allclose(out[mask], ref[mask], rtol=1e-4, atol=1e-4)


def test_edge_moments_match_materialised_edges():
    x, mask, idx = _edge_case(seed=3, c_in=5, c_out=4, k=4)
    u, v = np.random.default_rng(0).normal(size=(2, 5, 4)).astype(np.float32)
    mean, var = edge_moments(
        jnp.asarray(x),
        jnp.asarray(mask, jnp.float32),
        adjacency_counts(jnp.asarray(idx)),
        4,
        jnp.asarray(u),
        jnp.asarray(v),
    )
    e = []
    for s, i in zip(*np.nonzero(mask), strict=True):
        for j in idx[s, i]:
            e.append(x[s, i].astype(np.float64) @ u + x[s, j].astype(np.float64) @ v)
    e = np.array(e)
    np.testing.assert_allclose(np.asarray(mean), e.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(var), e.var(0), rtol=1e-4, atol=1e-5)


def test_neighbour_max_values_and_gradient():
    x, mask, idx = _edge_case(seed=4, c_in=7)
    xs, ids = jnp.asarray(x), jnp.asarray(idx)
    naive = lambda v: jnp.max(jax.vmap(lambda a, i: a[i])(v, ids), axis=2)
    np.testing.assert_array_equal(np.asarray(neighbour_max(xs, ids)), np.asarray(naive(xs)))
    r = jnp.asarray(np.random.default_rng(1).normal(size=x.shape).astype(np.float32))
    g = jax.grad(lambda v: jnp.sum(neighbour_max(v, ids) * r))(xs)
    g_ref = jax.grad(lambda v: jnp.sum(naive(v) * r))(xs)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-6, atol=1e-6)


def test_edge_conv_gradients_match_naive():
    x, mask, idx = _edge_case(seed=5)
    conv = EdgeConv(4, 6, rngs=nnx.Rngs(1))
    conv.norm.scale[...] = jnp.linspace(-1.0, 1.5, 6)
    conv.train()
    graphdef, params, rest = nnx.split(conv, nnx.Param, ...)
    xs, ms, ids = jnp.asarray(x), jnp.asarray(mask), jnp.asarray(idx)
    r = jnp.asarray(np.random.default_rng(2).normal(size=(3, 12, 6)).astype(np.float32))
    w = ms[..., None].astype(jnp.float32)

    def fast(p, xv):
        m = nnx.merge(graphdef, p, rest, copy=True)
        return jnp.sum(m(xv, ms, ids) * r * w)

    def slow(p, xv):
        out = naive_edge_conv_jnp(
            xv,
            ms,
            ids,
            p["linear"]["kernel"][...],
            p["norm"]["scale"][...],
            p["norm"]["bias"][...],
        )
        return jnp.sum(out * r * w)

    gp, gx = jax.jit(jax.grad(fast, argnums=(0, 1)))(params, xs)
    rp, rx = jax.grad(slow, argnums=(0, 1))(params, xs)
    for a, b in zip(jax.tree.leaves(gp), jax.tree.leaves(rp), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-3, atol=2e-4)
    np.testing.assert_allclose(np.asarray(gx), np.asarray(rx), rtol=2e-3, atol=2e-4)
    assert np.all(np.asarray(gx)[~mask] == 0)  # padding gets no gradient


# ----------------------------------------------------------------------------------- model


def _hand_count(d: int, c: int, s: float = 1.0, g: int = 0) -> tuple[int, int]:
    """(params, batch-norm statistics): EdgeConv(a, b) = 2a*b + BN(b); shared 1024 layer
    (no bias) + BN; FC 512 (no bias) + BN, FC 256 + BN, FC C."""

    def w(x):
        return max(1, int(round(x * s)))

    edge = [w(64), w(64), w(128), w(256)]
    params = stats = 0
    for a, b in zip([d, *edge[:-1]], edge, strict=True):
        params += 2 * a * b + 2 * b
        stats += 2 * b
    e = w(1024)
    params += sum(edge) * e + 2 * e
    stats += 2 * e
    h0, h1 = w(512), w(256)
    params += (2 * e + g) * h0 + 2 * h0 + h0 * h1 + h1 + 2 * h1 + h1 * c + c
    stats += 2 * h0 + 2 * h1
    return params, stats


def test_parameter_counts():
    assert 1.80e6 < _hand_count(3, 40)[0] < 1.82e6  # the paper's DGCNN: ~1.8 M parameters
    for d, c, s, g in [(3, 40, 1.0, 0), (4, 7, 0.25, 0), (3, 5, 0.5, 3)]:
        model = nnx.eval_shape(
            lambda d=d, c=c, s=s, g=g: DGCNN(d, c, width=s, global_dim=g, rngs=nnx.Rngs(0))
        )
        assert (_count(model, nnx.Param), _count(model, nnx.BatchStat)) == _hand_count(d, c, s, g)


# One small model and one input shape (B=4, N=14, D=4) for the model tests below, so that the
# compiled forwards are shared (every new shape or mode compiles the whole network).
@pytest.fixture(scope="module")
def small():
    model = DGCNN(4, 7, width=0.125, k=5, rngs=nnx.Rngs(params=3, dropout=1))
    x, mask = _masked_points(8, 4, 14, 4, [14, 10, 5, 3])  # the last has fewer than k
    x[~mask] = np.nan
    return model, x, mask


def _run(model, points, mask, train, key=None):
    """Logits and new batch statistics of a copy of ``model`` (the original is unchanged)."""
    graphdef, state = nnx.split(model)
    mod = nnx.merge(graphdef, state, copy=True)
    mod.train() if train else mod.eval()
    logits, aux = _forward(mod, jnp.asarray(points), jnp.asarray(mask), key)
    assert aux is None
    return np.asarray(logits), nnx.state(mod, nnx.BatchStat)


def test_shapes_modes_and_dropout(small):
    model, x, mask = small
    a, _ = _run(model, x, mask, True, jax.random.key(0))
    b, _ = _run(model, x, mask, True, jax.random.key(1))
    assert a.shape == (4, 7) and a.dtype == np.float32 and np.isfinite(a).all()
    assert not np.allclose(a, b)  # dropout on
    c, _ = _run(model, x, mask, False, jax.random.key(0))
    d, _ = _run(model, x, mask, False, jax.random.key(1))
    np.testing.assert_array_equal(c, d)
    assert np.isfinite(c).all()
    with pytest.raises(ValueError):
        model(jnp.asarray(x[..., :3]), jnp.asarray(mask))
    with pytest.raises(ValueError):
        model(jnp.asarray(x), jnp.asarray(mask), global_features=jnp.zeros((4, 3)))


def _padded(x: np.ndarray, mask: np.ndarray, extra: int, seed: int):
    """The same samples with ``extra`` NaN padding rows inserted at random positions."""
    rng = np.random.default_rng(seed)
    b, n, d = x.shape
    xp = np.full((b, n + extra, d), np.nan, np.float32)
    mp = np.zeros((b, n + extra), bool)
    for s in range(b):
        keep = np.sort(rng.permutation(n + extra)[:n])
        xp[s, keep] = np.where(mask[s][:, None], x[s], np.nan)
        mp[s, keep] = mask[s]
    return xp, mp


def test_padding_never_changes_logits_or_batch_statistics(small):
    model, x, mask = small
    xp, mp = _padded(x, mask, 9, seed=0)
    key = jax.random.key(5)  # dropout masks are (B, features): the same for both inputs
    for train in (False, True):
        la, sa = _run(model, x, mask, train, key)
        lb, sb = _run(model, xp, mp, train, key)
        assert np.isfinite(la).all()
        np.testing.assert_allclose(la, lb, rtol=1e-4, atol=1e-4)
        for a, b in zip(jax.tree.leaves(sa), jax.tree.leaves(sb), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_sample_without_valid_points_is_finite(small):
    model, x, mask = small
    mask = mask.copy()
    mask[1] = False
    x = np.where(mask[..., None], x, np.nan)
    for train in (True, False):
        logits, stats = _run(model, x, mask, train, jax.random.key(0))
        assert np.isfinite(logits).all()
        assert all(np.isfinite(np.asarray(v)).all() for v in jax.tree.leaves(stats))


def test_global_features_enter_the_head():
    model = DGCNN(3, 5, width=0.125, k=4, global_dim=3, rngs=nnx.Rngs(0))
    model.eval()
    x, mask = _masked_points(7, 2, 12, 3, [12, 8])
    lwh = jnp.array([[4.0, 1.8, 1.5], [0.8, 0.6, 1.7]])
    a, _ = _forward(model, jnp.asarray(x), jnp.asarray(mask), global_features=lwh)
    b, _ = _forward(model, jnp.asarray(x), jnp.asarray(mask), global_features=lwh * 2)
    assert a.shape == (2, 5) and not np.allclose(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError):
        model(jnp.asarray(x), jnp.asarray(mask))


def test_tiny_training_run_reduces_the_loss():
    """Two separable classes (points on a line vs. in a ball): Adam lowers the loss."""
    rng = np.random.default_rng(0)
    b, n = 16, 24
    labels = np.arange(b) % 2
    line = np.stack([rng.uniform(-1, 1, (b, n)), *(0.02 * rng.normal(size=(2, b, n)))], -1)
    ball = rng.normal(size=(b, n, 3)) * 0.6
    pts = np.where(labels[:, None, None] == 0, line, ball).astype(np.float32)
    mask = np.ones((b, n), bool)
    mask[::3, n - 6 :] = False  # some padding too
    model = DGCNN(3, 2, width=0.125, k=6, dropout_rate=0.0, rngs=nnx.Rngs(0))
    model.train()
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    tx = optax.adam(3e-3)
    opt = tx.init(params)
    pts, mask, labels = jnp.asarray(pts), jnp.asarray(mask), jnp.asarray(labels)

    @jax.jit
    def step(params, opt):
        def loss_fn(p):
            m = nnx.merge(graphdef, p, rest, copy=True)
            logits, _ = m(pts, mask)
            loss = optax.softmax_cross_entropy_with_integer_labels(logits, labels).mean()
            return loss, nnx.state(m, nnx.BatchStat)

        (loss, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt, loss, grads

    losses = []
    for i in range(25):
        params, opt, loss, grads = step(params, opt)
        if i == 0:
            assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))
        losses.append(float(loss))
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.5 * losses[0], losses
