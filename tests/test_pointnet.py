"""PointNet model: shapes, parameter counts, mask invariance, identity T-Nets, regulariser."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from xla_options import XLA_DEFAULTS

from occjax.models import PointNet, feature_transform_regularizer, pointnet


def _count(model: nnx.Module, kind=nnx.Param) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(model, kind)))


def _hand_count(d: int, c: int, s: float = 1.0) -> tuple[int, int]:
    """(trainable params, batch-norm statistics) written out layer by layer.

    Linear(a, b) has a*b + b parameters; BatchNorm(b) has 2b parameters (scale, bias) and
    2b statistics (mean, var). Paper widths: T-Net(k) = 64, 128, 1024 | 512, 256 | k*k;
    main = T-Net(D), 64, 64, T-Net(64), 128, 1024 | 512, 256 | C.
    """

    def w(x):
        return max(1, int(round(x * s)))

    def linear(a, b):
        return a * b + b

    params = stats = 0

    def layer(a, b):  # Linear + BatchNorm
        nonlocal params, stats
        params += linear(a, b) + 2 * b
        stats += 2 * b

    def tnet(k):
        nonlocal params
        layer(k, w(64))
        layer(w(64), w(128))
        layer(w(128), w(1024))
        layer(w(1024), w(512))
        layer(w(512), w(256))
        params += linear(w(256), k * k)

    tnet(d)
    layer(d, w(64))
    layer(w(64), w(64))
    tnet(w(64))
    layer(w(64), w(128))
    layer(w(128), w(1024))
    layer(w(1024), w(512))
    layer(w(512), w(256))
    params += linear(w(256), c)
    return params, stats


def test_hand_count_matches_known_pointnet_size():
    # The PointNet classifier with feature transform is famously ~3.5 M parameters (40 classes).
    params, _ = _hand_count(3, 40)
    assert 3.4e6 < params < 3.6e6


@pytest.mark.parametrize("d", [3, 4])
@pytest.mark.parametrize("c", [5, 7])
def test_shapes_and_parameter_counts(d, c):
    model = PointNet(d, c, rngs=nnx.Rngs(params=0, dropout=1))
    params, stats = _hand_count(d, c)
    assert _count(model, nnx.Param) == params
    assert _count(model, nnx.BatchStat) == stats
    points = jax.random.normal(jax.random.key(0), (2, 16, d))
    mask = jnp.ones((2, 16), bool)
    for mode in (model.train, model.eval):
        mode()
        logits, transform = model(points, mask, dropout_key=jax.random.key(3))
        assert logits.shape == (2, c) and logits.dtype == jnp.float32
        assert transform.shape == (2, 64, 64) and model.feature_dim == 64
        assert np.isfinite(np.asarray(logits)).all()


@pytest.mark.parametrize("width", [0.25, 0.5])
def test_width_multiplier_scales_counts(width):
    model = PointNet(4, 7, width=width, rngs=nnx.Rngs(0))
    params, stats = _hand_count(4, 7, width)
    assert _count(model, nnx.Param) == params
    assert _count(model, nnx.BatchStat) == stats
    assert model.feature_dim == int(64 * width)
    full, _ = _hand_count(4, 7)
    assert params < full * width  # dominated by width^2 terms


def _data(seed, b, n, d):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(b, n, d)).astype(np.float32) * 3.0


def _pad(points, n_total, seed, interleave):
    """Insert garbage (huge values and NaN) padding points; returns (padded, mask)."""
    rng = np.random.default_rng(seed)
    b, n, d = points.shape
    out = np.empty((b, n_total, d), np.float32)
    mask = np.zeros((b, n_total), bool)
    for i in range(b):
        slots = rng.permutation(n_total)[:n] if interleave else np.arange(n)
        slots = np.sort(slots)
        garbage = rng.normal(size=(n_total, d)).astype(np.float32) * 1e6
        garbage[rng.random(n_total) < 0.3] = np.nan
        out[i] = garbage
        out[i, slots] = points[i]
        mask[i, slots] = True
    return out, mask


def _stats(model):
    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model, nnx.BatchStat))]


def _trained_copy(width=0.25, d=4, c=5):
    """A model whose running statistics are no longer the initial ones."""
    model = PointNet(d, c, width=width, rngs=nnx.Rngs(params=1, dropout=2))
    model.train()
    model(jnp.asarray(_data(9, 4, 24, d)), jnp.ones((4, 24), bool), dropout_key=jax.random.key(0))
    return model


@pytest.mark.parametrize("interleave", [False, True])
def test_padding_invariance_eval(interleave):
    model = _trained_copy()
    model.eval()
    pts = _data(0, 3, 20, 4)
    ref, ref_t = model(jnp.asarray(pts), jnp.ones((3, 20), bool))
    padded, mask = _pad(pts, 37, seed=1, interleave=interleave)
    out, out_t = model(jnp.asarray(padded), jnp.asarray(mask))
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out_t), np.asarray(ref_t), rtol=1e-5, atol=1e-5)


def test_padding_invariance_train_including_batch_stats():
    pts = _data(0, 3, 20, 4)
    results = []
    for padding in (None, (32, False), (45, True)):
        model = _trained_copy()
        model.train()
        if padding is None:
            x, m = pts, np.ones((3, 20), bool)
        else:
            x, m = _pad(pts, padding[0], seed=padding[0], interleave=padding[1])
        logits, transform = model(jnp.asarray(x), jnp.asarray(m), dropout_key=jax.random.key(5))
        results.append((np.asarray(logits), np.asarray(transform), _stats(model)))
    (ref_l, ref_t, ref_s), *others = results
    for logits, transform, stats in others:
        np.testing.assert_allclose(logits, ref_l, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(transform, ref_t, rtol=1e-4, atol=1e-4)
        for a, b in zip(stats, ref_s, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_train_padding_with_unequal_counts_and_finite_gradients():
    """Samples with different valid counts: two paddings agree; NaN padding keeps grads finite."""
    rng = np.random.default_rng(4)
    valid = [rng.normal(size=(n, 4)).astype(np.float32) for n in (5, 17, 11)]

    def layout(n_total, seed):
        r = np.random.default_rng(seed)
        x = np.full((3, n_total, 4), np.nan, np.float32)
        m = np.zeros((3, n_total), bool)
        for i, v in enumerate(valid):
            slots = np.sort(r.permutation(n_total)[: len(v)])
            x[i, slots], m[i, slots] = v, True
        return jnp.asarray(x), jnp.asarray(m)

    model = _trained_copy()
    model.train()
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    def loss_fn(params, rest, x, m):
        mdl = nnx.merge(graphdef, params, rest, copy=True)
        logits, t = mdl(x, m, dropout_key=jax.random.key(0))
        return jnp.sum(logits**2) + feature_transform_regularizer(t), nnx.state(mdl, nnx.BatchStat)

    grad_fn = jax.jit(jax.grad(loss_fn, has_aux=True))
    outs = [grad_fn(params, rest, *layout(n, s)) for n, s in ((20, 0), (33, 1))]
    (g0, s0), (g1, s1) = outs
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1), strict=True):
        assert np.isfinite(np.asarray(a)).all()
        scale = max(1.0, float(np.abs(np.asarray(b)).max()))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-3, atol=1e-3 * scale)
    for a, b in zip(jax.tree.leaves(s0), jax.tree.leaves(s1), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


def test_permutation_invariance():
    model = _trained_copy()
    pts = jnp.asarray(_data(3, 2, 30, 4))
    mask = jnp.asarray(np.random.default_rng(0).random((2, 30)) < 0.8)
    perm = np.random.default_rng(1).permutation(30)
    # Train mode normalises by statistics of 2 samples, which amplifies float summation order.
    for mode, tol in (("eval", 1e-5), ("train", 1e-3)):
        getattr(model, mode)()
        a, ta = nnx.clone(model)(pts, mask, dropout_key=jax.random.key(1))
        b, tb = nnx.clone(model)(pts[:, perm], mask[:, perm], dropout_key=jax.random.key(1))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=tol, atol=tol)
        np.testing.assert_allclose(np.asarray(ta), np.asarray(tb), rtol=tol, atol=tol)


def test_tnets_are_identity_at_init():
    model = PointNet(4, 7, width=0.25, rngs=nnx.Rngs(0))
    pts = jnp.asarray(_data(0, 3, 12, 4))
    mask = jnp.ones((3, 12), bool)
    for mode in (model.train, model.eval):
        mode()
        a_in = model.input_transform(pts, mask)
        np.testing.assert_array_equal(np.asarray(a_in), np.broadcast_to(np.eye(4), (3, 4, 4)))
        _, a_feat = model(pts, mask, dropout_key=jax.random.key(0))
        f = model.feature_dim
        np.testing.assert_array_equal(np.asarray(a_feat), np.broadcast_to(np.eye(f), (3, f, f)))
        assert float(feature_transform_regularizer(a_feat)) == 0.0


def test_regularizer_matches_numpy():
    a = np.random.default_rng(0).normal(size=(5, 6, 6)).astype(np.float32)
    expected = 0.0
    for k in range(5):
        diff = np.eye(6) - a[k].astype(np.float64) @ a[k].T.astype(np.float64)
        expected += sum(diff[i, j] ** 2 for i in range(6) for j in range(6))
    expected = 0.001 * expected / 5
    got = float(feature_transform_regularizer(jnp.asarray(a)))
    assert got == pytest.approx(expected, rel=1e-5)
    assert float(feature_transform_regularizer(jnp.asarray(a), weight=1.0)) == pytest.approx(
        expected * 1000, rel=1e-5
    )
    with pytest.raises(ValueError, match="B, F, F"):
        feature_transform_regularizer(jnp.zeros((3, 4)))


def test_train_eval_modes_dropout_and_batch_stats():
    model = _trained_copy()
    pts = jnp.asarray(_data(1, 4, 16, 4))
    mask = jnp.ones((4, 16), bool)
    model.eval()
    before = _stats(model)
    e1, _ = model(pts, mask, dropout_key=jax.random.key(0))
    e2, _ = model(pts, mask, dropout_key=jax.random.key(1))
    np.testing.assert_array_equal(np.asarray(e1), np.asarray(e2))  # no dropout in eval
    for a, b in zip(before, _stats(model), strict=True):
        np.testing.assert_array_equal(a, b)  # eval leaves running stats alone
    model.train()
    t1, _ = nnx.clone(model)(pts, mask, dropout_key=jax.random.key(0))
    t2, _ = nnx.clone(model)(pts, mask, dropout_key=jax.random.key(1))
    assert not np.allclose(np.asarray(t1), np.asarray(t2))  # dropout key matters in train
    model(pts, mask, dropout_key=jax.random.key(0))
    assert any(not np.array_equal(a, b) for a, b in zip(before, _stats(model), strict=True))


def test_rejects_bad_shapes():
    model = PointNet(4, 5, width=0.25, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="points must be"):
        model(jnp.zeros((2, 8, 3)), jnp.ones((2, 8), bool))
    with pytest.raises(ValueError, match="mask must be"):
        model(jnp.zeros((2, 8, 4)), jnp.ones((2, 9), bool))


def _naive_forward(model: PointNet, points, mask, train: bool):
    """Straightforward reference of the same network from the model's variables: every layer
    materialised (Linear + bias, masked batch norm normalising explicitly, ReLU, masked max)."""
    m = mask[..., None]

    def bn(y, norm, axes, valid):
        if train:
            n = jnp.sum(valid)
            mean = jnp.sum(jnp.where(valid, y, 0.0), axis=axes) / n
            var = jnp.sum(jnp.where(valid, (y - mean) ** 2, 0.0), axis=axes) / n
        else:
            mean, var = norm.mean[...], norm.var[...]
        return (y - mean) / jnp.sqrt(var + norm.epsilon) * norm.scale[...] + norm.bias[...]

    def shared(mlp, x, pool):
        for lin, norm in zip(mlp.linears, mlp.norms, strict=True):
            y = jnp.einsum("bnc,cd->bnd", x, lin.kernel[...]) + lin.bias[...]
            x = jax.nn.relu(bn(y, norm, (0, 1), m))
        return jnp.max(jnp.where(m, x, -jnp.inf), axis=1) if pool else x

    def fc(stack, g):
        for lin, norm in zip(stack.linears, stack.norms, strict=True):
            valid = jnp.ones((g.shape[0], 1), bool)
            g = jax.nn.relu(bn(g @ lin.kernel[...] + lin.bias[...], norm, (0,), valid))
        return g

    def tnet(t, x):
        g = fc(t.fc, shared(t.mlp, x, True))
        return (g @ t.out.kernel[...] + t.out.bias[...]).reshape(x.shape[0], t.k, t.k)

    points = jnp.where(m, points, 0.0)
    x = jnp.einsum("bnd,bde->bne", points, tnet(model.input_tnet, points))
    x = shared(model.mlp1, x, False)
    a = tnet(model.feature_tnet, x)
    x = jnp.einsum("bnf,bfg->bng", x, a)
    g = fc(model.head, shared(model.mlp2, x, True))
    return g @ model.classifier.kernel[...] + model.classifier.bias[...], a


@pytest.mark.parametrize("train", [False, True])
def test_matches_naive_reference_values_and_gradients(train):
    model = PointNet(4, 5, width=0.125, dropout_rate=0.0, rngs=nnx.Rngs(0))
    # Non-identity T-Nets and some negative batch-norm scales (the pooled layer's min branch).
    for i, (path, var) in enumerate(nnx.to_flat_state(nnx.state(model, nnx.Param))):
        key = jax.random.key(i)
        if path[-1] == "kernel" and "out" in path:
            var[...] = 0.05 * jax.random.normal(key, var.shape)
        elif path[-1] == "scale":
            var[...] = jax.random.uniform(key, var.shape, minval=-1.0, maxval=1.5)
    model = _trained_copy_of(model)
    getattr(model, "train" if train else "eval")()
    rng = np.random.default_rng(2)
    pts = jnp.asarray(rng.normal(size=(4, 24, 4)).astype(np.float32))
    mask = jnp.asarray(rng.random((4, 24)) < 0.75)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    def loss(params, fused):
        mdl = nnx.merge(graphdef, params, rest, copy=True)
        logits, a = mdl(pts, mask) if fused else _naive_forward(mdl, pts, mask, train)
        return jnp.sum(jnp.sin(logits)) + feature_transform_regularizer(a, 1.0), logits

    grad = jax.value_and_grad(loss, has_aux=True)
    (_, lg1), g1 = jax.jit(grad, static_argnums=1)(params, True)
    # the reference compiled as a caller's plain jax.jit compiles it (XLA's defaults), the
    # model as the suite and training compile it (occjax's CPU options; tests/xla_options.py)
    reference = jax.jit(grad, static_argnums=1, compiler_options=XLA_DEFAULTS)
    (_, lg2), g2 = reference(params, False)
    np.testing.assert_allclose(np.asarray(lg1), np.asarray(lg2), rtol=2e-4, atol=2e-4)
    flat1 = nnx.to_flat_state(g1)
    flat2 = dict(nnx.to_flat_state(g2))
    for path, v in flat1:
        a, b = np.asarray(v[...]), np.asarray(flat2[path][...])
        # Linear biases in front of batch norm have true gradient 0 (float noise either way).
        atol = max(2e-3 * float(np.abs(b).max()), 2e-5)
        np.testing.assert_allclose(a, b, rtol=0, atol=atol, err_msg=str(path))


def _trained_copy_of(model):
    """One train-mode forward so running statistics differ from their initial values."""
    model.train()
    graphdef, state = nnx.split(model)

    @jax.jit
    def forward(state, x, m):
        mdl = nnx.merge(graphdef, state, copy=True)
        mdl(x, m)
        return nnx.state(mdl)

    nnx.update(model, forward(state, jnp.asarray(_data(9, 4, 24, 4)), jnp.ones((4, 24), bool)))
    return model


# ------------------------------------------------------------------ mixed-precision matmuls


def _pair(matmul_dtype, width=0.125, d=4, c=5):
    """(default model, model with ``matmul_dtype``) holding the same parameters; the T-Nets'
    output kernels are random, so their transforms (and their bf16 MLPs) matter."""
    ref = PointNet(d, c, width=width, rngs=nnx.Rngs(params=3, dropout=4))
    for i, (path, var) in enumerate(nnx.to_flat_state(nnx.state(ref, nnx.Param))):
        if path[-1] == "kernel" and "out" in path:
            var[...] = 0.05 * jax.random.normal(jax.random.key(i), var.shape)
    other = PointNet(d, c, width=width, matmul_dtype=matmul_dtype, rngs=nnx.Rngs(7))
    nnx.update(other, nnx.state(ref))
    return ref, other


def _shared_mlp_outputs(model, pts, mask, x1=None):
    """Train-mode outputs of PointNet's four shared MLPs (all of its bf16 layers): the input
    T-Net's and MLP1 on the filled points, the feature T-Net's and MLP2 (pooled) on ``x1``
    (default: this model's MLP1 output)."""
    from occjax.models.pointnet import fill_padding

    model.train()
    x0 = fill_padding(pts, mask)
    out = [model.input_tnet.mlp(x0, mask, pool=True), model.mlp1(x0, mask)]
    x1 = out[1] if x1 is None else x1
    out += [model.feature_tnet.mlp(x1, mask, pool=True), model.mlp2(x1, mask, pool=True)]
    return [np.asarray(x) for x in out]


def _forward(model, pts, mask, train, run=True):
    """Jitted (logits, transform, new batch stats) (None unless ``run``) and the lowered
    program's text."""
    getattr(model, "train" if train else "eval")()
    graphdef, state = nnx.split(model)

    def fwd(state, x, m):
        mdl = nnx.merge(graphdef, state, copy=True)
        logits, t = mdl(x, m, dropout_key=jax.random.key(0))
        return logits, t, nnx.state(mdl, nnx.BatchStat)

    lowered = jax.jit(fwd).lower(state, pts, mask)
    return lowered.compile()(state, pts, mask) if run else None, lowered.as_text()


def _mp_data():
    rng = np.random.default_rng(11)
    pts = jnp.asarray(rng.normal(size=(4, 64, 4)).astype(np.float32))
    mask = jnp.asarray(rng.random((4, 64)) < 0.9)
    return pts, mask


def test_matmul_dtype_float32_is_the_default_program_bit_for_bit():
    """The default ``matmul_dtype="float32"`` lowers to an all-f32 program (no bf16 anywhere,
    every dot f32 x f32), and its run is deterministic."""
    ref, _ = _pair("float32")
    assert ref.matmul_dtype == "float32"
    pts, mask = _mp_data()
    for train in (False, True):
        out, text = _forward(ref, pts, mask, train, run=train)
        dots = [ln for ln in text.splitlines() if "dot_general" in ln]
        assert "bf16" not in text and dots
        assert all("xbf16" not in ln and ln.rstrip().endswith("xf32>") for ln in dots)
    again, _ = _forward(ref, pts, mask, True)
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_matmul_dtype_bfloat16_close_to_float32_with_f32_params():
    ref, bf16 = _pair("bfloat16")
    assert bf16.matmul_dtype == "bfloat16" and ref.matmul_dtype == "float32"
    for model in (ref, bf16):  # parameters and statistics are stored in f32 either way
        for kind in (nnx.Param, nnx.BatchStat):
            dtypes = {x.dtype for x in jax.tree.leaves(nnx.state(model, kind))}
            assert dtypes == {np.dtype("float32")}
    pts, mask = _mp_data()
    (l1, t1, _), _ = _forward(ref, pts, mask, train=False)
    (l2, t2, _), text = _forward(bf16, pts, mask, train=False)
    # every shared-MLP layer (input T-Net 3, MLP1 2, feature T-Net 3, MLP2 2) is one
    # bf16 x bf16 -> f32 dot_general; no other dot is bf16
    bf16_dots = [ln for ln in text.splitlines() if "dot_general" in ln and "bf16" in ln]
    assert len(bf16_dots) == 10, bf16_dots
    assert all(ln.rstrip().endswith("xf32>") for ln in bf16_dots)
    assert l2.dtype == t2.dtype == jnp.float32
    l1, l2, t1, t2 = (np.asarray(x) for x in (l1, l2, t1, t2))
    assert np.isfinite(l2).all() and not np.array_equal(l1, l2)  # the bf16 path ran
    assert np.abs(l2 - l1).max() <= 2e-2 * np.abs(l1).max(), (l1, l2)
    assert np.abs(t2 - t1).max() <= 2e-2 * np.abs(t1).max(), (t1, t2)
    # Train mode: the FC layers' f32 batch norm (head and T-Nets) over only 4 samples amplifies
    # any difference of its inputs (~15x here), so the shared MLPs' outputs (batch statistics
    # of all 256 points) are what is compared, on the same inputs.
    outs = _shared_mlp_outputs(ref, pts, mask)
    outs_bf16 = _shared_mlp_outputs(bf16, pts, mask, x1=outs[1])
    for a, b in zip(outs, outs_bf16, strict=True):
        assert np.abs(b - a).max() <= 2e-2 * np.abs(a).max()


def test_matmul_dtype_bfloat16_train_gradients_finite_f32():
    _, bf16 = _pair("bfloat16")
    pts, mask = _mp_data()
    bf16.train()
    graphdef, params, rest = nnx.split(bf16, nnx.Param, ...)

    def loss(params):
        mdl = nnx.merge(graphdef, params, rest, copy=True)
        logits, t = mdl(pts, mask, dropout_key=jax.random.key(0))
        return jnp.sum(jnp.sin(logits)) + feature_transform_regularizer(t)

    grads = jax.tree.leaves(jax.jit(jax.grad(loss))(params))
    assert grads and all(g.dtype == jnp.float32 for g in grads)
    assert all(np.isfinite(np.asarray(g)).all() for g in grads)
    assert any(np.abs(np.asarray(g)).max() > 0 for g in grads)


@pytest.mark.parametrize("bad", ["float16", "bf16", "", None, jnp.bfloat16])
def test_matmul_dtype_invalid_raises(bad):
    with pytest.raises(ValueError, match="matmul_dtype must be one of float32, bfloat16"):
        PointNet(4, 5, width=0.125, matmul_dtype=bad, rngs=nnx.Rngs(0))


# ------------------------------------------------------------------ pooled layer (matmul + max)


def _dense_pool(h, w):
    """The reference: the whole (B, N, C) product, then ``jnp.max`` (even split of ties)."""
    return jnp.max(jnp.einsum("bnk,kc->bnc", h, w, precision="highest"), axis=1)


@pytest.mark.parametrize("block_elements", [1 << 21, 3 * 16 * 10, 16 * 10])
def test_matmul_max_pool_values_and_gradients_match_jnp_max(monkeypatch, block_elements):
    """Whole batch, 3-sample and 1-sample blocks (the loop over blocks): the same max and the
    same gradients as jnp.max of the materialised product (no ties in random data)."""
    monkeypatch.setattr(pointnet, "POOL_BLOCK_ELEMENTS", block_elements)
    rng = np.random.default_rng(0)
    h = jnp.asarray(rng.normal(size=(6, 16, 5)).astype(np.float32))
    w = jnp.asarray(rng.normal(size=(5, 10)).astype(np.float32))
    g = jnp.asarray(rng.normal(size=(6, 10)).astype(np.float32))
    out, vjp = jax.vjp(pointnet.matmul_max_pool, h, w)
    ref, vjp_ref = jax.vjp(_dense_pool, h, w)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-5, atol=1e-5)
    for a, b in zip(vjp(g), vjp_ref(g), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
    # the argument of the max, by hand: the cotangent of w[:, c] is sum_b g[b, c] h[b, n_bc]
    y = np.einsum("bnk,kc->bnc", np.asarray(h), np.asarray(w))
    at = y.argmax(axis=1)
    dw = np.zeros((5, 10), np.float32)
    for b in range(6):
        for c in range(10):
            dw[:, c] += np.asarray(g)[b, c] * np.asarray(h)[b, at[b, c]]
    np.testing.assert_allclose(np.asarray(vjp(g)[1]), dw, rtol=1e-5, atol=1e-5)


def test_pool_block_is_the_largest_divisor_within_the_budget(monkeypatch):
    monkeypatch.setattr(pointnet, "POOL_BLOCK_ELEMENTS", 100)
    assert pointnet._pool_block(12, 5, 5) == 4  # 4 * 25 <= 100, 6 * 25 > 100
    assert pointnet._pool_block(7, 5, 5) == 1  # prime: one sample a block
    assert pointnet._pool_block(3, 20, 20) == 1  # one sample over the budget: still 1
    monkeypatch.setattr(pointnet, "POOL_BLOCK_ELEMENTS", 1 << 21)
    assert pointnet._pool_block(32, 512, 1024) == 4


def test_matmul_max_pool_ties_between_copies_give_jnp_max_parameter_gradients():
    """Padding copies (and duplicated points) tie: the one point that takes the gradient gives
    the kernel the same cotangent as jnp.max's even split, and the copies' input cotangents
    add up to the same total."""
    rng = np.random.default_rng(1)
    base = rng.normal(size=(3, 7, 4)).astype(np.float32)
    h = np.concatenate([base, base[:, :1], base[:, :1], base[:, 3:4]], axis=1)  # 3 copies
    h, w = jnp.asarray(h), jnp.asarray(rng.normal(size=(4, 9)).astype(np.float32))
    g = jnp.asarray(rng.normal(size=(3, 9)).astype(np.float32))
    (dh, dw) = jax.vjp(pointnet.matmul_max_pool, h, w)[1](g)
    (dh_ref, dw_ref) = jax.vjp(_dense_pool, h, w)[1](g)
    np.testing.assert_allclose(np.asarray(dw), np.asarray(dw_ref), rtol=1e-5, atol=1e-5)
    # per sample, the cotangents of a point and its copies summed
    groups = [[0, 7, 8], [3, 9]] + [[i] for i in (1, 2, 4, 5, 6)]
    for grp in groups:
        np.testing.assert_allclose(
            np.asarray(dh)[:, grp].sum(1), np.asarray(dh_ref)[:, grp].sum(1), rtol=1e-5, atol=1e-5
        )
    assert np.abs(np.asarray(dh) - np.asarray(dh_ref)).max() > 0  # not an even split


def test_matmul_max_pool_bf16_operands_accumulate_in_f32():
    rng = np.random.default_rng(2)
    h = jnp.asarray(rng.normal(size=(4, 8, 6)).astype(np.float32)).astype(jnp.bfloat16)
    w = jnp.asarray(rng.normal(size=(6, 5)).astype(np.float32)).astype(jnp.bfloat16)
    out, vjp = jax.vjp(pointnet.matmul_max_pool, h, w)
    assert out.dtype == jnp.float32
    ref = _dense_pool(h.astype(jnp.float32), w.astype(jnp.float32))
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-6, atol=1e-6)
    dh, dw = vjp(jnp.ones((4, 5), jnp.float32))
    assert dh.dtype == dw.dtype == jnp.bfloat16
