"""Mask-aware DGCNN classifier (Wang et al. 2019, *Dynamic Graph CNN for Learning on Point
Clouds*) in Flax NNX, beside :class:`occjax.models.pointnet.PointNet`.

Architecture (hidden widths multiplied by ``width``; the paper's at ``width=1``)::

    points (B, N, D)
    EdgeConv 64 -> EdgeConv 64 -> EdgeConv 128 -> EdgeConv 256    (k nearest neighbours each)
    concat (B, N, 512) -> shared Linear 1024 + BN + LeakyReLU
    masked max pool and masked mean pool over points -> (B, 2048)  [+ global_features (B, G)]
    FC 512 + BN + LeakyReLU + dropout, FC 256 + BN + LeakyReLU + dropout, FC num_classes

An EdgeConv layer maps point features x (B, N, C) to ``x'_i = max_{j in kNN(i)} LeakyReLU(BN(
[x_i, x_j - x_i] W))`` with W (2C, C') and no bias (BN's bias replaces it), LeakyReLU slope 0.2.
The graph is dynamic: each layer's k-NN is recomputed in the feature space of its input
(Euclidean distance); the first layer's graph is built on x, y, z only (the first
``GRAPH_CHANNELS`` input channels: the occlusion flag o is a feature of every point, not a
coordinate). Every point is its own nearest neighbour, as in the reference implementation.

Mask awareness: padded points (``mask`` False) never change a logit. They are replaced by a copy
of a valid point on entry (:func:`~occjax.models.pointnet.fill_padding`, so NaN never enters),
are never anyone's neighbour (their distances are +inf), are left out of every batch-norm
statistic (train mode: the EdgeConv statistics cover the k edges of each valid point, the
shared 1024 layer's the valid points) and out of both pools. A sample with fewer than ``k``
valid points repeats its neighbours in order of distance (slot r takes the (r mod n)-th
nearest), so every point keeps k edges; a sample without valid points pools to zeros.

Speed (CPU): nothing of size (B, N, k, C) is ever materialised.

* ``[x_i, x_j - x_i] W = x_i (W_a - W_b) + x_j W_b`` with ``W = [W_a; W_b]``: one (B N, C) x
  (C, 2C') matmul per layer instead of one on B N k edges (k = 20 times fewer flops).
* The batch-norm scale is folded into that matmul (``s > 0`` or not, ``max_j`` of the scaled
  term is taken), so ``x'_i = LeakyReLU(a_i + t + max_j b_j)``: the neighbour max is k fused
  row gathers with a running max (:func:`neighbour_max`), whose custom VJP scatters each output
  gradient to its one arg-max neighbour (one scalar scatter of B N C' entries per layer; autodiff
  would scatter k rows per point).
* Train-mode edge statistics (mean and variance of every channel over the valid edges) come
  from the input's moments (:func:`edge_moments`: the masked mean and covariance of x over the
  query points, over the neighbours weighted by their in-degree, and their cross-covariance via
  the (B, N, N) neighbour-count matrix), never from a pass over the edges.
* The k-NN uses ``|x_i|^2 + |x_j|^2 - 2 x_i . x_j`` of features centred on their masked mean
  (one batched matmul) and ``lax.top_k`` (ties: the lower index first).

Cost: the four ``lax.top_k`` calls (B N rows of N distances each) are the largest part of a step
on the CPU, about half of a train step and most of an inference at the CPU preset (batch 32,
128 points, width 0.25); ``python -m occjax.bench train --model dgcnn`` measures the step against
PointNet's. ``lax.top_k`` is used because the exact alternatives (a bitonic selection network, k
passes of minimum extraction, a radix select on the distance bits) are slower on XLA:CPU.

Functional use is as for PointNet: ``nnx.split`` / ``nnx.merge(..., copy=True)`` in a jitted
step, new batch statistics from ``nnx.state(model, nnx.BatchStat)``, ``dropout_key`` passed
explicitly. ``tests/test_dgcnn.py`` checks the neighbourhood op against a NumPy brute-force
k-NN and an EdgeConv layer (values, batch statistics, gradients) against a naive loop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from occjax.models.pointnet import (
    BN_EPSILON,
    BN_MOMENTUM,
    MaskedBatchNorm,
    fill_padding,
    pool_max,
    scaled_width,
)

__all__ = [
    "DGCNN",
    "EdgeConv",
    "EdgeBatchNorm",
    "adjacency_counts",
    "edge_moments",
    "knn",
    "neighbour_max",
    "EDGE_CONV",
    "EMBED_DIM",
    "HEAD_FC",
    "GRAPH_CHANNELS",
    "LEAKY_SLOPE",
]

# Paper widths (before the width multiplier).
EDGE_CONV = (64, 64, 128, 256)
EMBED_DIM = 1024
HEAD_FC = (512, 256)
LEAKY_SLOPE = 0.2
GRAPH_CHANNELS = 3  # the first layer's graph: x, y, z


def _leaky(x: jax.Array) -> jax.Array:
    return jax.nn.leaky_relu(x, LEAKY_SLOPE)


# ------------------------------------------------------------------------------ neighbourhood


def pairwise_sq_distances(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Squared Euclidean distances between the points of each sample, (B, N, C) -> (B, N, N).

    Computed as ``|x_i|^2 + |x_j|^2 - 2 x_i . x_j`` on features centred on the sample's masked
    mean (less cancellation), clamped at 0. Rows and columns of padded points are computed too
    (from whatever finite values they hold); :func:`knn` excludes the columns.
    """
    valid = mask.astype(x.dtype)[..., None]
    n = jnp.maximum(jnp.sum(valid, axis=1, keepdims=True), 1.0)
    xc = x - jnp.sum(x * valid, axis=1, keepdims=True) / n
    sq = jnp.sum(xc * xc, axis=-1)
    d = sq[:, :, None] + sq[:, None, :] - 2.0 * jnp.einsum("bic,bjc->bij", xc, xc)
    return jnp.maximum(d, 0.0)


def knn(x: jax.Array, mask: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """The k nearest valid neighbours of every point (itself included), per sample.

    Args:
      x: (B, N, C) f32 finite features (padded rows too: see ``fill_padding``).
      mask: (B, N) bool, valid points.
      k: neighbours per point, >= 1.
    Returns:
      idx (B, N, k) int32 indices into the sample's N points, nearest first (equal distances:
      the lower index first), only ever of valid points; dist (B, N, k) f32 their squared
      distances. With n < k valid points, slot r holds the (r mod n)-th nearest; with none,
      idx is 0 and dist +inf. Padded rows (queries) get valid neighbours too.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    b, n, _ = x.shape
    mask = mask.astype(bool)
    d = jnp.where(mask[:, None, :], pairwise_sq_distances(x, mask), jnp.inf)
    k0 = min(k, n)
    neg, idx = jax.lax.top_k(-d, k0)
    n_valid = jnp.sum(mask, axis=1, dtype=jnp.int32)  # (B,)

    # Slot r takes the (r mod n_valid)-th nearest: the identity unless a sample has fewer
    # than k valid points, whose neighbours then repeat (skipped when no sample needs it).
    def repeat(pair):
        slots = jnp.arange(k, dtype=jnp.int32)[None, :] % jnp.maximum(n_valid, 1)[:, None]
        slots = jnp.broadcast_to(slots[:, None, :], (b, n, k))
        return tuple(jnp.take_along_axis(a, slots, axis=2) for a in pair)

    if k0 < k:
        idx, neg = repeat((idx, neg))
    else:
        idx, neg = jax.lax.cond(jnp.all(n_valid >= k), lambda p: p, repeat, (idx, neg))
    has_any = (n_valid > 0)[:, None, None]
    return jnp.where(has_any, idx, 0).astype(jnp.int32), -neg


def adjacency_counts(idx: jax.Array) -> jax.Array:
    """(B, N, k) neighbour indices -> (B, N, N) f32 counts: ``A[b, i, j]`` = how many of point
    i's k slots hold j (a repeated neighbour counts repeatedly); each row sums to k."""
    b, n, k = idx.shape
    rows = (jnp.arange(b, dtype=jnp.int32)[:, None, None] * n + jnp.arange(n)[None, :, None]) * n
    flat = (rows + idx).reshape(-1)
    ones = jnp.ones(flat.shape, jnp.float32)
    return jnp.zeros((b * n * n,), jnp.float32).at[flat].add(ones).reshape(b, n, n)


def _global_rows(idx: jax.Array) -> jax.Array:
    """(B, N, k) per-sample indices -> (B * N, k) row indices into (B * N, C)."""
    b, n, k = idx.shape
    offset = jnp.arange(b, dtype=idx.dtype)[:, None, None] * n
    return (idx + offset).reshape(b * n, k)


@jax.custom_vjp
def neighbour_max(values: jax.Array, idx: jax.Array) -> jax.Array:
    """``out[b, i, c] = max_s values[b, idx[b, i, s], c]``: (B, N, C), (B, N, k) -> (B, N, C).

    k row gathers with a running maximum in one fused loop. The gradient goes to the first
    neighbour slot holding the maximum, found again in the backward pass by a second fused
    loop (only the output is stored); a repeated neighbour is the same point either way.
    """
    return _neighbour_max_fwd(values, idx)[0]


def _fused(fn, *args):
    """``fn(*args)`` inside a conditional whose predicate always holds: XLA:CPU compiles the
    branch on its own, so its k gathers fuse into one loop instead of being materialised one
    by one and shared with (CSE'd into) the backward pass."""
    out = jax.eval_shape(fn, *args)
    rows = args[1]
    return jax.lax.cond(rows[0, 0] >= 0, fn, lambda *_: jnp.zeros(out.shape, out.dtype), *args)


def _gather_max(flat, rows):
    best = flat.at[rows[:, 0]].get(mode="promise_in_bounds")
    for s in range(1, rows.shape[-1]):
        best = jnp.maximum(best, flat.at[rows[:, s]].get(mode="promise_in_bounds"))
    return best


def _gather_argmax_row(flat, rows, best):
    # Scanned backwards, so the first slot holding the maximum is the last assignment.
    k = rows.shape[-1]
    src = jnp.broadcast_to(rows[:, k - 1 : k], best.shape)
    for s in range(k - 2, -1, -1):
        hit = flat.at[rows[:, s]].get(mode="promise_in_bounds") == best
        src = jnp.where(hit, rows[:, s : s + 1], src)
    return src


def _neighbour_max_fwd(values, idx):
    b, n, c = values.shape
    rows = _global_rows(idx)
    best = _fused(_gather_max, values.reshape(b * n, c), rows)
    return best.reshape(b, n, c), (values, rows, best)


def _neighbour_max_bwd(res, g):
    values, rows, best = res
    b, n, c = values.shape
    src = _fused(_gather_argmax_row, values.reshape(b * n, c), rows, best)  # (B N, C)
    index = (src * c + jnp.arange(c, dtype=jnp.int32)).reshape(-1)
    out = jnp.zeros((b * n * c,), g.dtype).at[index].add(g.reshape(-1), mode="promise_in_bounds")
    return out.reshape(b, n, c), None


neighbour_max.defvjp(_neighbour_max_fwd, _neighbour_max_bwd)


def edge_moments(
    x: jax.Array,
    valid: jax.Array,
    adjacency: jax.Array,
    k: int,
    u: jax.Array,
    v: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Per-channel mean and (biased) variance of the edge values ``x_i u + x_j v`` over the k
    edges (i, j) of every valid point i, computed from the moments of ``x``.

    Args:
      x: (B, N, C) f32 point features.
      valid: (B, N) f32, 1 for valid points.
      adjacency: (B, N, N) f32 neighbour counts (:func:`adjacency_counts`).
      k: edges per point (the rows of ``adjacency`` sum to k).
      u, v: (C, C') f32: the query and neighbour kernels.
    Returns:
      mean (C',), var (C',): ``var = u^T C_qq u + v^T C_nn v + 2 u^T C_qn v`` with C_qq the
      covariance of x over the valid points, C_nn over the neighbours (weighted by in-degree)
      and C_qn their cross-covariance over the edges (centred two-pass moments).
    """
    b, n, c = x.shape
    n_q = jnp.maximum(jnp.sum(valid), 1.0)
    n_e = n_q * k
    wq = valid.reshape(b * n, 1)
    deg = jnp.einsum("bi,bij->bj", valid, adjacency).reshape(b * n, 1)  # in-degree
    xf = x.reshape(b * n, c)
    mu_q = (wq.T @ xf)[0] / n_q
    mu_n = (deg.T @ xf)[0] / n_e
    xq = (xf - mu_q) * wq
    xn = xf - mu_n
    s = jnp.einsum("bij,bjc->bic", adjacency, xn.reshape(b, n, c)).reshape(b * n, c)
    c_qq = (xq.T @ xq) / n_q
    c_nn = ((xn * deg).T @ xn) / n_e
    c_qn = (xq.T @ s) / n_e
    var = (
        jnp.sum(u * (c_qq @ u), axis=0)
        + jnp.sum(v * (c_nn @ v), axis=0)
        + 2.0 * jnp.sum(u * (c_qn @ v), axis=0)
    )
    return mu_q @ u + mu_n @ v, jnp.maximum(var, 0.0)


# -------------------------------------------------------------------------------------- layers


class EdgeBatchNorm(MaskedBatchNorm):
    """:class:`MaskedBatchNorm` (same variables and train / eval switch) fed with precomputed
    train-mode moments: the edge statistics of an EdgeConv layer or the masked statistics of a
    layer's output."""

    def from_moments(self, mean: jax.Array, var: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(s, t), each (C,), with ``BN(y) = y * s + t`` for a pre-BN value y whose batch mean
        and variance are ``mean``, ``var`` (ignored with ``use_running_average``)."""
        if self.use_running_average:
            mean, var = self.mean[...], self.var[...]
        else:
            self.mean[...] = jax.lax.stop_gradient(
                self.momentum * self.mean[...] + (1.0 - self.momentum) * mean
            )
            self.var[...] = jax.lax.stop_gradient(
                self.momentum * self.var[...] + (1.0 - self.momentum) * var
            )
        s = self.scale[...] * jax.lax.rsqrt(var + self.epsilon)
        return s, self.bias[...] - mean * s


class EdgeConv(nnx.Module):
    """``x'_i = max_{s < k} LeakyReLU(BN([x_i, x_{idx[i, s]} - x_i] W))``.

    ``__call__(x (B, N, C), mask (B, N) bool, idx (B, N, k) int32) -> (B, N, C')``. ``linear``
    holds W (2C, C') without bias: rows ``[:C]`` act on x_i, rows ``[C:]`` on x_j - x_i.
    Train mode: batch statistics over the k edges of every valid point.
    """

    def __init__(self, in_features: int, out_features: int, *, rngs: nnx.Rngs):
        self.in_features = in_features
        self.linear = nnx.Linear(2 * in_features, out_features, use_bias=False, rngs=rngs)
        self.norm = EdgeBatchNorm(out_features)

    def __call__(self, x: jax.Array, mask: jax.Array, idx: jax.Array) -> jax.Array:
        b, n, c = x.shape
        kernel = self.linear.kernel[...]
        w_a, w_b = kernel[:c], kernel[c:]
        u = w_a - w_b  # acts on x_i
        if self.norm.use_running_average:
            s, t = self.norm.from_moments(None, None)
        else:
            valid = mask.astype(jnp.float32)
            adjacency = adjacency_counts(idx)
            mean, var = edge_moments(x, valid, adjacency, idx.shape[-1], u, w_b)
            s, t = self.norm.from_moments(mean, var)
        ab = x.reshape(b * n, c) @ jnp.concatenate([u * s, w_b * s], axis=1)
        a, bn = jnp.split(ab.reshape(b, n, -1), 2, axis=-1)
        return _leaky(a + t + neighbour_max(bn, idx))


class SharedEmbedding(nnx.Module):
    """Per-point Linear (no bias) + masked BatchNorm + LeakyReLU, then masked max and mean
    pools: (B, N, C_in), (B, N) -> (B, 2 C). Statistics over valid points, from the output."""

    def __init__(self, in_features: int, out_features: int, *, rngs: nnx.Rngs):
        self.linear = nnx.Linear(in_features, out_features, use_bias=False, rngs=rngs)
        self.norm = EdgeBatchNorm(out_features)

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        b, n, _ = x.shape
        y = x.reshape(b * n, -1) @ self.linear.kernel[...]
        valid = mask.reshape(b * n, 1).astype(jnp.float32)
        count = jnp.maximum(jnp.sum(valid), 1.0)
        if self.norm.use_running_average:
            s, t = self.norm.from_moments(None, None)
        else:
            mean = jnp.sum(y * valid, axis=0) / count
            var = jnp.sum(jnp.square(y - mean) * valid, axis=0) / count
            s, t = self.norm.from_moments(mean, var)
        h = _leaky(y * s + t).reshape(b, n, -1)
        m = mask[..., None]
        any_valid = jnp.any(mask, axis=1)[:, None]
        pooled_max = jnp.where(any_valid, pool_max(jnp.where(m, h, -jnp.inf)), 0.0)
        n_pts = jnp.maximum(jnp.sum(mask, axis=1, dtype=jnp.float32), 1.0)[:, None]
        pooled_mean = jnp.sum(jnp.where(m, h, 0.0), axis=1) / n_pts
        return jnp.concatenate([pooled_max, pooled_mean], axis=-1)


class DGCNN(nnx.Module):
    """DGCNN classifier (dynamic-graph EdgeConv) on masked fixed-length point arrays.

    Args:
      input_dim: D, channels per point (3: x, y, z; 4: x, y, z, occlusion flag).
      num_classes: C.
      width: multiplier for every hidden width (1.0 = paper widths; 0.25 is the CPU preset).
      dropout_rate: dropout probability after both classifier FC layers (paper: 0.5).
      k: neighbours per point (paper: 20).
      global_dim: G, per-sample features (e.g. the box's l, w, h) concatenated to the pooled
        feature before the classifier head; 0 = none.
      rngs: ``nnx.Rngs`` with a ``params`` and a ``dropout`` stream (or a default one).

    ``__call__(points (B, N, D) f32, mask (B, N) bool, *, global_features (B, G) | None,
    dropout_key=None) -> (logits (B, C) f32, None)`` (PointNet returns its feature transform in
    the second place). ``model.train()`` / ``model.eval()`` switch batch norm and dropout.
    """

    def __init__(
        self,
        input_dim: int,
        num_classes: int,
        *,
        width: float = 1.0,
        dropout_rate: float = 0.5,
        k: int = 20,
        global_dim: int = 0,
        rngs: nnx.Rngs,
    ):
        if input_dim < 1 or num_classes < 2:
            raise ValueError(
                f"need input_dim >= 1 and num_classes >= 2, got {input_dim}, {num_classes}"
            )
        if width <= 0 or k < 1 or global_dim < 0:
            raise ValueError(f"need width > 0, k >= 1, global_dim >= 0: {width}, {k}, {global_dim}")
        self.input_dim = input_dim
        self.num_classes = num_classes
        self.width = width
        self.k = int(k)
        self.global_dim = int(global_dim)
        edge = tuple(scaled_width(c, width) for c in EDGE_CONV)
        embed = scaled_width(EMBED_DIM, width)
        head = tuple(scaled_width(c, width) for c in HEAD_FC)
        dims = (input_dim, *edge)
        self.edge_convs = nnx.List(
            [EdgeConv(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:], strict=True)]
        )
        self.embed = SharedEmbedding(sum(edge), embed, rngs=rngs)
        # Head as in the reference code: Linear without bias before BN, then with bias.
        self.fc1 = nnx.Linear(2 * embed + self.global_dim, head[0], use_bias=False, rngs=rngs)
        self.bn1 = nnx.BatchNorm(head[0], momentum=BN_MOMENTUM, epsilon=BN_EPSILON, rngs=rngs)
        self.fc2 = nnx.Linear(head[0], head[1], rngs=rngs)
        self.bn2 = nnx.BatchNorm(head[1], momentum=BN_MOMENTUM, epsilon=BN_EPSILON, rngs=rngs)
        self.dropout = nnx.Dropout(dropout_rate, rngs=rngs)
        self.classifier = nnx.Linear(head[1], num_classes, rngs=rngs)

    def __call__(
        self,
        points: jax.Array,
        mask: jax.Array,
        *,
        global_features: jax.Array | None = None,
        dropout_key: jax.Array | None = None,
    ) -> tuple[jax.Array, None]:
        if points.ndim != 3 or points.shape[-1] != self.input_dim:
            raise ValueError(f"points must be (B, N, {self.input_dim}), got {points.shape}")
        if mask.shape != points.shape[:2]:
            raise ValueError(f"mask must be {points.shape[:2]}, got {mask.shape}")
        b = points.shape[0]
        if self.global_dim:
            if global_features is None or global_features.shape != (b, self.global_dim):
                got = None if global_features is None else global_features.shape
                raise ValueError(f"global_features must be ({b}, {self.global_dim}), got {got}")
        elif global_features is not None:
            raise ValueError("global_features given to a model built with global_dim=0")
        mask = mask.astype(bool)
        x = fill_padding(points.astype(jnp.float32), mask)
        features = []
        graph = x[..., : min(GRAPH_CHANNELS, self.input_dim)]
        for conv in self.edge_convs:
            idx, _ = knn(graph, mask, self.k)
            x = conv(x, mask, idx)
            features.append(x)
            graph = x
        g = self.embed(jnp.concatenate(features, axis=-1), mask)
        if self.global_dim:
            g = jnp.concatenate([g, global_features.astype(jnp.float32)], axis=-1)
        h = g
        for i, (fc, bn) in enumerate(((self.fc1, self.bn1), (self.fc2, self.bn2))):
            h = _leaky(bn(fc(h)))
            key = None if dropout_key is None else jax.random.fold_in(dropout_key, i)
            h = self.dropout(h, rngs=key)
        return self.classifier(h), None
