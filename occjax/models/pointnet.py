"""Mask-aware PointNet classifier (Qi et al. 2017) in Flax NNX.

Architecture (hidden widths multiplied by ``width``; paper widths at ``width=1``)::

    points (B, N, D) --input T-Net--> A_in (B, D, D);   x = points @ A_in
    shared MLP D-64-64                                  (per point: Linear + BN + ReLU)
    --feature T-Net--> A_feat (B, F, F), F = 64w;       x = x @ A_feat
    shared MLP 64-128-1024, masked max pool over points -> (B, 1024w)
    FC 512 + BN + ReLU + dropout, FC 256 + BN + ReLU + dropout, FC num_classes -> logits

A T-Net(k) is a shared MLP k-64-128-1024, masked max pool, FC 512-256 (BN + ReLU) and a final
Linear to k*k whose kernel is zero and whose bias is the flattened identity, so every transform
is exactly the identity at initialisation. Dropout follows both classifier FC layers (the
original TensorFlow PointNet, keep probability 0.7).

Mask awareness: points whose ``mask`` is False never change the output. On entry they are
replaced by a copy of their sample's first valid point (so garbage or NaN padding never enters,
and a copy cannot change a max pool), and they are excluded from the per-point batch norm
statistics in train mode (masked mean / variance over valid points only). All shared-MLP layers
are dense matmuls on the flattened ``(B * N, C)`` points.

Speed (CPU): per-point batch norm is a per-channel affine map ``BN(x W + b) = x (W s) + t``, so
each layer is one matmul with ``s`` folded into the kernel, plus bias and ReLU (the Linear bias
folds into ``t``). The train-mode statistics come from the layer *input* (masked mean and
centred covariance, ``var = w^T Cov(x) w``), never from a pass over the wide output, and the
last layer of every pooled shared MLP (the 1024-wide layers: nearly all of the FLOPs) is pooled
before the affine tail: ``max_n relu(y_n + t) = relu(max_n y_n + t)``. That layer is
:func:`matmul_max_pool`: its product is formed and max-pooled a block of samples at a time (the
block stays in the cache; the (B, N, 1024) product is never stored), and its backward pass
sends each (sample, channel)'s cotangent to the one point attaining the max, a gather and a
scatter of rows instead of the two dense products of a (B * N, 1024) cotangent (the parameter
gradients are those of ``jnp.max``, ties between padding copies included).
``tests/test_pointnet.py`` checks values and gradients against a naive, fully materialised
implementation.

Functional use (``jax.jit`` train step): ``graphdef, params, rest = nnx.split(model, nnx.Param,
...)`` and inside the step ``nnx.merge(graphdef, params, rest, copy=True)`` (``copy=True`` so
batch-norm statistics can be updated under ``jax.grad``), then read the new statistics with
``nnx.state(model, nnx.BatchStat)``; pass ``dropout_key`` explicitly.

Batch norm uses PyTorch's conventions (momentum 0.1 on the new batch, i.e. Flax
``momentum=0.9``; epsilon 1e-5) so the model matches the usual PyTorch PointNet.

Mixed precision (``matmul_dtype``, opt-in, a CPU / GPU throughput trial): with ``"bfloat16"``
every shared-MLP layer's product ``h (B * N, C_in) @ (W * s) (C_in, C_out)`` (main MLPs and
both T-Nets' MLPs: nearly all the FLOPs) casts both operands to bfloat16 and runs as
``lax.dot_general(..., preferred_element_type=float32)``, so it accumulates and returns f32.
Nothing else changes: parameters are stored in f32 (``W * s`` is formed in f32, then cast),
batch-norm statistics (:func:`linear_moments`, from the f32 layer input), bias + ReLU, pooling,
the T-Net transforms applied to the points, the FC layers, logits and loss all stay f32. The
default ``"float32"`` is the plain f32 ``h @ (W * s)``, bit for bit the model without the option.
Under ``jax.grad`` only that forward product is a bf16 matmul: JAX's transpose of
``dot_general`` forms the two backward products (input and kernel cotangents) as f32 matmuls of
the bf16-rounded operands and rounds the cotangents of the cast operands to bf16 (the pooled
layers' backward is the f32 gather / scatter of :func:`matmul_max_pool`, its cotangents rounded
to bf16 the same way).
Whether bf16 helps depends on the hardware: GPUs and CPUs with native bf16 dot units (AMX,
AVX512-BF16) may gain; on a CPU without them XLA may emulate bf16 (convert to f32 around the
dot) and be slower. Compare with ``python -m occjax.bench train --matmul-dtype bfloat16``
(figures on the 2-core Xeon of this project, AVX-512 without AVX512-BF16: slower;
``experiments/README.md``, section 6).
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
from flax import nnx

__all__ = [
    "MATMUL_DTYPES",
    "PointNet",
    "check_matmul_dtype",
    "TNet",
    "MaskedBatchNorm",
    "feature_transform_regularizer",
    "fill_padding",
    "linear_moments",
    "matmul_max_pool",
    "unblocked_pools",
    "pool_max",
    "scaled_width",
    "BN_MOMENTUM",
    "BN_EPSILON",
    "REGULARIZER_WEIGHT",
]

BN_MOMENTUM = 0.9  # Flax convention: running = 0.9 * running + 0.1 * batch (PyTorch momentum 0.1)
BN_EPSILON = 1e-5
REGULARIZER_WEIGHT = 0.001

# Paper widths of every block (before the width multiplier).
TNET_MLP = (64, 128, 1024)
TNET_FC = (512, 256)
MLP1 = (64, 64)
MLP2 = (64, 128, 1024)  # first entry is the feature width F (input of MLP2), not a layer
HEAD_FC = (512, 256)

# Allowed ``matmul_dtype`` values (operand dtype of the shared-MLP matmuls; f32 accumulation).
MATMUL_DTYPES = ("float32", "bfloat16")


def check_matmul_dtype(matmul_dtype: str) -> str:
    """``matmul_dtype`` if it is one of :data:`MATMUL_DTYPES`, else a ValueError."""
    if not isinstance(matmul_dtype, str) or matmul_dtype not in MATMUL_DTYPES:
        raise ValueError(
            f"matmul_dtype must be one of {', '.join(MATMUL_DTYPES)}, got {matmul_dtype!r}"
        )
    return matmul_dtype


def scaled_width(channels: int, width: float) -> int:
    """``round(channels * width)``, at least 1: the hidden width used for multiplier ``width``."""
    return max(1, int(round(channels * width)))


def feature_transform_regularizer(
    transform: jax.Array, weight: float = REGULARIZER_WEIGHT
) -> jax.Array:
    """Orthogonality loss ``weight * mean_b ||I - A_b A_b^T||_F^2``.

    Args:
      transform: (B, F, F) f32 feature transforms A_b.
      weight: loss weight (PointNet: 0.001).
    Returns:
      scalar f32.
    """
    if transform.ndim != 3 or transform.shape[1] != transform.shape[2]:
        raise ValueError(f"transform must be (B, F, F), got shape {transform.shape}")
    f = transform.shape[-1]
    gram = jnp.einsum("bij,bkj->bik", transform, transform)
    diff = jnp.eye(f, dtype=transform.dtype) - gram
    return weight * jnp.mean(jnp.sum(jnp.square(diff), axis=(1, 2)))


def linear_moments(
    x: jax.Array, valid: jax.Array, kernel: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Per-channel mean and (biased) variance of ``x @ kernel`` over valid rows, from ``x``.

    Args:
      x: (R, C_in) f32 layer inputs.
      valid: (R, 1) f32, 1 for valid rows, 0 for padding.
      kernel: (C_in, C) f32.
    Returns:
      mean (C,), var (C,). Computed from the inputs' masked mean and centred covariance
      (``var_c = w_c^T Cov(x) w_c``), a two-pass variance that never reads the (R, C) output.
    """
    n = jnp.maximum(jnp.sum(valid), 1.0)
    x_mean = (valid.T @ x)[0] / n  # (C_in,)
    xc = (x - x_mean) * valid
    cov = (xc.T @ xc) / n  # (C_in, C_in)
    var = jnp.sum(kernel * (cov @ kernel), axis=0)
    return x_mean @ kernel, jnp.maximum(var, 0.0)


@jax.custom_vjp
def pool_max(y: jax.Array) -> jax.Array:
    """Max over axis 1: (B, N, C) -> (B, C). The gradient is split evenly between tied points
    (like ``jnp.max``) but recomputed from ``y`` in the backward pass instead of stored."""
    return jnp.max(y, axis=1)


def _pool_max_fwd(y):
    ymax = jnp.max(y, axis=1)
    return ymax, (y, ymax)


def _pool_max_bwd(res, g):
    y, ymax = res
    at_max = y == ymax[:, None, :]
    count = jnp.sum(at_max, axis=1, dtype=y.dtype)
    return (jnp.where(at_max, (g / count)[:, None, :], 0.0),)


pool_max.defvjp(_pool_max_fwd, _pool_max_bwd)



# Elements of one block of a pooled layer's (samples, N, C) product (8 MiB of f32): the product
# is formed and pooled one block of samples at a time, so it stays in the cache instead of
# being written to and read back from memory as one (B, N, C) array.
POOL_BLOCK_ELEMENTS = 1 << 21


@contextlib.contextmanager
def unblocked_pools():
    """Within it, :func:`matmul_max_pool` traces as one block (no loop over blocks of
    samples): the same arithmetic, for counting a program's flops (XLA counts a loop's body
    once). Not thread-safe; for tracing only."""
    global POOL_BLOCK_ELEMENTS
    saved, POOL_BLOCK_ELEMENTS = POOL_BLOCK_ELEMENTS, 1 << 62
    try:
        yield
    finally:
        POOL_BLOCK_ELEMENTS = saved


def _pool_block(b: int, n: int, c: int) -> int:
    """Samples per block of :func:`matmul_max_pool`: the largest divisor of ``b`` whose block
    of ``(samples, n, c)`` products holds at most :data:`POOL_BLOCK_ELEMENTS` (at least 1)."""
    per_sample = max(1, n * c)
    best = 1
    for s in range(1, b + 1):
        if b % s == 0 and s * per_sample <= POOL_BLOCK_ELEMENTS:
            best = s
    return best


def _blocked_pool(h: jax.Array, w: jax.Array, with_index: bool):
    """max_n (h @ w) per sample, (B, C) f32, and with ``with_index`` the (B, C) int32 index of
    a point attaining it (the last one), one block of samples at a time."""
    b, n, k = h.shape
    c = w.shape[1]
    s = _pool_block(b, n, c)
    points = jnp.arange(n, dtype=jnp.float32)  # exact for n < 2**24

    def block(hb):
        y = jax.lax.dot_general(
            hb.reshape(s * n, k), w, (((1,), (0,)), ((), ())),
            preferred_element_type=jnp.float32,
        ).reshape(s, n, c)
        ymax = jnp.max(y, axis=1)
        if not with_index:
            return ymax
        at = jnp.max(jnp.where(y == ymax[:, None, :], points[None, :, None], -1.0), axis=1)
        # -1 only where the max is NaN (no entry equals it): any point, the gradient is NaN
        return ymax, jnp.clip(at, 0, n - 1).astype(jnp.int32)

    if s == b:
        out = block(h)
    else:
        out = jax.lax.map(block, h.reshape(b // s, s, n, k))
        out = jax.tree.map(lambda x: x.reshape(b, c), out)
    return out


@jax.custom_vjp
def matmul_max_pool(h: jax.Array, w: jax.Array) -> jax.Array:
    """``max_n (h @ w)``: (B, N, K), (K, C) -> (B, C) f32, the product accumulated in f32
    (``preferred_element_type``; ``h`` and ``w`` may be bf16) and never stored whole.

    The gradient is that of ``jnp.max(h @ w, axis=1)`` routed through one point per (sample,
    channel): the (last) point attaining the max. Without ties that is exactly ``jnp.max``'s
    gradient; a tie between copies of the same point (:func:`fill_padding`'s padding, duplicated
    points) gives the same parameter gradients as ``jnp.max``'s even split, since the copies
    have the same Jacobians (only which copy receives the input cotangent differs). The
    backward pass is then a gather and a scatter of rows instead of two dense
    (B * N, C) x K products: ``dw[:, c] = sum_b g[b, c] h[b, n_bc]`` and
    ``dh[b, n_bc] += g[b, c] w[:, c]``.
    """
    return _blocked_pool(h, w, with_index=False)


def _matmul_max_pool_fwd(h, w):
    ymax, at = _blocked_pool(h, w, with_index=True)
    return ymax, (h, w, at)


def _matmul_max_pool_bwd(res, g):
    h, w, at = res
    b, n, k = h.shape
    g = g.astype(jnp.float32)
    # dw: the input row of each (sample, channel)'s max point, weighted by its cotangent
    rows = (at + (jnp.arange(b, dtype=jnp.int32) * n)[:, None]).reshape(-1)
    h_at = jnp.take(h.reshape(b * n, k), rows, axis=0).reshape(b, -1, k)
    dw = jnp.einsum("bck,bc->kc", h_at.astype(jnp.float32), g)
    # dh: the (B, C, K) rows g[b, c] w[:, c] added at their max points (formed once, not
    # inside the scatter's per-row loop)
    rows_bc = g[:, :, None] * w.T.astype(jnp.float32)[None]

    dh = jnp.zeros((b * n, k), jnp.float32).at[rows].add(rows_bc.reshape(-1, k))
    dh = dh.reshape(b, n, k)
    return dh.astype(h.dtype), dw.astype(w.dtype)


matmul_max_pool.defvjp(_matmul_max_pool_fwd, _matmul_max_pool_bwd)


def fill_padding(points: jax.Array, mask: jax.Array) -> jax.Array:
    """Replaces padded points by a copy of their sample's first valid point (zeros when a sample
    has none): (B, N, D), (B, N) -> (B, N, D).

    A copy computes exactly the features of the point it copies, so max pooling needs no mask,
    and gradients with respect to parameters are unchanged (ties split evenly); garbage or NaN
    padding never enters the computation.
    """
    first = jnp.argmax(mask, axis=1)  # first valid point (0 when there is none)
    fill = jnp.take_along_axis(points, first[:, None, None], axis=1)  # (B, 1, D)
    fill = jnp.where(jnp.any(mask, axis=1)[:, None, None], fill, 0.0)
    return jnp.where(mask[..., None], points, fill)


class MaskedBatchNorm(nnx.Module):
    """Batch norm of per-point features whose train-mode statistics cover valid points only.

    Same variables as ``nnx.BatchNorm`` (Param scale, bias; BatchStat mean, var) and the same
    ``use_running_average`` switch, but it returns the per-channel affine map ``(s, t)`` with
    ``BN(x @ W + b) = x @ (W * s) + t``, so the caller folds ``s`` into the matmul (the Linear
    bias ``b`` folds into ``t``).
    """

    def __init__(
        self,
        num_features: int,
        *,
        momentum: float = BN_MOMENTUM,
        epsilon: float = BN_EPSILON,
        use_running_average: bool = False,
    ):
        self.scale = nnx.Param(jnp.ones((num_features,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((num_features,), jnp.float32))
        self.mean = nnx.BatchStat(jnp.zeros((num_features,), jnp.float32))
        self.var = nnx.BatchStat(jnp.ones((num_features,), jnp.float32))
        self.num_features = num_features
        self.momentum = momentum
        self.epsilon = epsilon
        self.use_running_average = use_running_average

    def affine(
        self, x: jax.Array, valid: jax.Array, kernel: jax.Array, linear_bias: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """(s, t), each (C,), for the layer ``x (R, C_in) @ kernel + linear_bias``; ``valid``
        (R, 1) f32 selects the rows of the batch statistics."""
        if self.use_running_average:
            mean, var = self.mean[...], self.var[...]
        else:
            mean_xw, var = linear_moments(x, valid, kernel)
            mean = mean_xw + linear_bias
            self.mean[...] = jax.lax.stop_gradient(
                self.momentum * self.mean[...] + (1.0 - self.momentum) * mean
            )
            self.var[...] = jax.lax.stop_gradient(
                self.momentum * self.var[...] + (1.0 - self.momentum) * var
            )
        s = self.scale[...] * jax.lax.rsqrt(var + self.epsilon)
        return s, self.bias[...] + (linear_bias - mean) * s


class SharedMLP(nnx.Module):
    """Per-point Linear + masked BatchNorm + ReLU layers as dense matmuls on (B * N, C).

    ``__call__(x (B, N, C_in), mask (B, N) bool, pool=False)`` -> (B, N, C_out), or with
    ``pool=True`` the max over points (B, C_out), 0 for a sample without valid points. Padded
    points must be copies of valid ones (:func:`fill_padding`); they are left out of the batch
    statistics. Each layer is one matmul
    ``relu(x @ (W * s) + t)``; the pooled layer is ``relu(max_n (x @ (W * s)) + t)``, so its
    (B, N, C_out) output is never normalised point by point.

    ``matmul_dtype="bfloat16"``: that matmul's operands ``x`` (R, C_in) and ``W * s``
    (C_in, C_out), both f32, are cast to bf16 and multiplied with f32 accumulation and f32
    output (``preferred_element_type``); the batch statistics still come from the f32 ``x``.
    """

    def __init__(
        self,
        in_features: int,
        widths: tuple[int, ...],
        *,
        matmul_dtype: str = "float32",
        rngs: nnx.Rngs,
    ):
        self.matmul_dtype = check_matmul_dtype(matmul_dtype)
        dims = (in_features, *widths)
        self.linears = nnx.List(
            [nnx.Linear(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:], strict=True)]
        )
        self.norms = nnx.List([MaskedBatchNorm(b) for b in widths])

    def __call__(self, x: jax.Array, mask: jax.Array, pool: bool = False) -> jax.Array:
        b, n, _ = x.shape
        valid = mask.reshape(b * n, 1).astype(jnp.float32)
        h = x.reshape(b * n, -1)
        last = len(self.linears) - 1
        for i, (linear, norm) in enumerate(zip(self.linears, self.norms, strict=True)):
            kernel = linear.kernel[...]
            with jax.named_scope("batch_norm"):
                s, t = norm.affine(h, valid, kernel, linear.bias[...])
            lhs, rhs = h, kernel * s
            if self.matmul_dtype != "float32":
                lhs, rhs = lhs.astype(jnp.bfloat16), rhs.astype(jnp.bfloat16)
            if pool and i == last:
                with jax.named_scope("pooled_layer"):
                    pooled = jax.nn.relu(matmul_max_pool(lhs.reshape(b, n, -1), rhs) + t)
                    return jnp.where(jnp.any(mask, axis=1)[:, None], pooled, 0.0)
            if self.matmul_dtype == "float32":
                y = lhs @ rhs
            else:
                y = jax.lax.dot_general(
                    lhs, rhs, (((1,), (0,)), ((), ())), preferred_element_type=jnp.float32
                )
            h = jax.nn.relu(y + t)
        return h.reshape(b, n, -1)


class FCStack(nnx.Module):
    """Per-sample Linear + BatchNorm + ReLU (+ optional dropout) layers: (B, C_in) -> (B, C_out)."""

    def __init__(
        self,
        in_features: int,
        widths: tuple[int, ...],
        *,
        dropout_rate: float | None,
        rngs: nnx.Rngs,
    ):
        dims = (in_features, *widths)
        self.linears = nnx.List(
            [nnx.Linear(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:], strict=True)]
        )
        self.norms = nnx.List(
            [nnx.BatchNorm(b, momentum=BN_MOMENTUM, epsilon=BN_EPSILON, rngs=rngs) for b in widths]
        )
        self.dropout = (
            nnx.Dropout(dropout_rate, rngs=rngs) if dropout_rate is not None else nnx.data(None)
        )

    def __call__(self, x: jax.Array, dropout_key: jax.Array | None = None) -> jax.Array:
        for i, (linear, norm) in enumerate(zip(self.linears, self.norms, strict=True)):
            x = jax.nn.relu(norm(linear(x)))
            if self.dropout is not None:
                key = None if dropout_key is None else jax.random.fold_in(dropout_key, i)
                x = self.dropout(x, rngs=key)
        return x


class TNet(nnx.Module):
    """Predicts a (k, k) transform per sample; exactly the identity at initialisation.

    ``__call__(x (B, N, k), mask (B, N) bool) -> (B, k, k)``. ``matmul_dtype``: that of its
    shared MLP (:class:`SharedMLP`); the FC layers and the output stay f32.
    """

    def __init__(
        self, k: int, *, width: float = 1.0, matmul_dtype: str = "float32", rngs: nnx.Rngs
    ):
        self.k = k
        mlp = tuple(scaled_width(c, width) for c in TNET_MLP)
        fc = tuple(scaled_width(c, width) for c in TNET_FC)
        self.mlp = SharedMLP(k, mlp, matmul_dtype=matmul_dtype, rngs=rngs)
        self.fc = FCStack(mlp[-1], fc, dropout_rate=None, rngs=rngs)
        identity = jnp.eye(k, dtype=jnp.float32).reshape(-1)
        self.out = nnx.Linear(
            fc[-1],
            k * k,
            kernel_init=nnx.initializers.zeros_init(),
            bias_init=lambda key, shape, dtype=jnp.float32: identity.astype(dtype),
            rngs=rngs,
        )

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        g = self.mlp(x, mask, pool=True)
        return self.out(self.fc(g)).reshape(x.shape[0], self.k, self.k)


class PointNet(nnx.Module):
    """PointNet classifier with input and feature T-Nets.

    Args:
      input_dim: D, channels per point (3: x, y, z; 4: x, y, z, occlusion flag).
      num_classes: C.
      width: multiplier for every hidden width (1.0 = paper widths).
      dropout_rate: dropout probability after the classifier FC layers (paper: 0.3).
      global_dim: G, per-sample global features (e.g. the box's l, w, h) concatenated to the
        pooled feature before the classifier head; 0 = none.
      matmul_dtype: ``"float32"`` (default) or ``"bfloat16"``: operand dtype of every
        shared-MLP matmul (main MLPs and both T-Nets', f32 accumulation and output via
        ``lax.dot_general(preferred_element_type=float32)``); see the module docstring.
        Parameters, batch-norm statistics, FC layers, logits and loss stay f32 either way.
        A ValueError for any other value.
      rngs: ``nnx.Rngs`` with a ``params`` and a ``dropout`` stream (or a default one).

    ``__call__(points (B, N, D) f32, mask (B, N) bool, *, global_features=None (B, G) f32,
    dropout_key=None)`` returns ``(logits (B, C) f32, feature_transform (B, F, F) f32)`` with
    F = ``self.feature_dim``.
    ``dropout_key`` (a PRNG key) overrides the model's own dropout stream, which lets a
    functional train step pass ``fold_in(rng, step)``. ``model.train()`` / ``model.eval()``
    switch batch norm (batch vs running statistics) and dropout.
    """

    def __init__(
        self,
        input_dim: int,
        num_classes: int,
        *,
        width: float = 1.0,
        dropout_rate: float = 0.3,
        global_dim: int = 0,
        matmul_dtype: str = "float32",
        rngs: nnx.Rngs,
    ):
        check_matmul_dtype(matmul_dtype)
        if input_dim < 1 or num_classes < 2:
            raise ValueError(
                f"need input_dim >= 1 and num_classes >= 2, got {input_dim}, {num_classes}"
            )
        if width <= 0:
            raise ValueError(f"width must be > 0, got {width}")
        self.input_dim = input_dim
        self.num_classes = num_classes
        self.width = width
        self.global_dim = int(global_dim)
        self.matmul_dtype = matmul_dtype
        mlp1 = tuple(scaled_width(c, width) for c in MLP1)
        mlp2 = tuple(scaled_width(c, width) for c in MLP2[1:])
        head = tuple(scaled_width(c, width) for c in HEAD_FC)
        self.feature_dim = mlp1[-1]
        md = matmul_dtype
        self.input_tnet = TNet(input_dim, width=width, matmul_dtype=md, rngs=rngs)
        self.mlp1 = SharedMLP(input_dim, mlp1, matmul_dtype=md, rngs=rngs)
        self.feature_tnet = TNet(self.feature_dim, width=width, matmul_dtype=md, rngs=rngs)
        self.mlp2 = SharedMLP(self.feature_dim, mlp2, matmul_dtype=md, rngs=rngs)
        self.head = FCStack(mlp2[-1] + self.global_dim, head, dropout_rate=dropout_rate, rngs=rngs)
        self.classifier = nnx.Linear(head[-1], num_classes, rngs=rngs)

    def __call__(
        self,
        points: jax.Array,
        mask: jax.Array,
        *,
        global_features: jax.Array | None = None,
        dropout_key: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        if points.ndim != 3 or points.shape[-1] != self.input_dim:
            raise ValueError(f"points must be (B, N, {self.input_dim}), got {points.shape}")
        if mask.shape != points.shape[:2]:
            raise ValueError(f"mask must be {points.shape[:2]}, got {mask.shape}")
        mask = mask.astype(bool)
        # Padded points become copies of valid ones: garbage (even NaN) never enters.
        points = fill_padding(points.astype(jnp.float32), mask)

        # named scopes: the parts of a profile (python -m occjax.bench train --profile)
        with jax.named_scope("input_tnet"):
            input_transform = self.input_tnet(points, mask)  # (B, D, D)
        with jax.named_scope("transforms"):
            x = jnp.einsum("bnd,bde->bne", points, input_transform)
        with jax.named_scope("mlp1"):
            x = self.mlp1(x, mask)

        with jax.named_scope("feature_tnet"):
            feature_transform = self.feature_tnet(x, mask)  # (B, F, F)
        with jax.named_scope("transforms"):
            x = jnp.einsum("bnf,bfg->bng", x, feature_transform)
        with jax.named_scope("mlp2"):
            g = self.mlp2(x, mask, pool=True)
        if self.global_dim:
            if global_features is None or global_features.shape != (g.shape[0], self.global_dim):
                raise ValueError(f"global_features must be (B, {self.global_dim})")
            g = jnp.concatenate([g, global_features.astype(jnp.float32)], axis=-1)
        with jax.named_scope("head"):
            logits = self.classifier(self.head(g, dropout_key))
        return logits, feature_transform

    def input_transform(self, points: jax.Array, mask: jax.Array) -> jax.Array:
        """The input T-Net's (B, D, D) transform of the masked points."""
        mask = mask.astype(bool)
        return self.input_tnet(fill_padding(points.astype(jnp.float32), mask), mask)
