"""XLA:CPU specifics: how occjax's programs are compiled, and array primitives that XLA:CPU
compiles slowly in their plain form, rewritten to be fast.

:func:`jit` is ``jax.jit`` with :data:`CPU_COMPILER_OPTIONS` where the default backend is the
CPU: the top-level programs occjax runs (the per-frame stages of ``occjax.frame``, the train and
eval steps) are compiled through it; the public kernels stay plain ``jax.jit`` so that they nest
in a caller's jit (JAX accepts compiler options on top-level programs only). The primitives are
used by the ground and occlusion kernels; each gives exactly the result of the plain form
(tests/test_xla_cpu.py checks them against NumPy).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

# XLA:CPU's loop emitters (those before its MLIR fusion emitters) at LLVM -O2 (of 3): about half
# the compile time of occjax's programs and the same results as the default compilation up to
# rounding (a fused value recomputed in a consumer may round differently): the preprocessed
# samples are bit for bit those of the defaults, the train step's gradients round differently.
# The ground, candidates and samples run as fast, the ray pool and packing a little slower.
# Either option alone gains less; -O1 would change the samples' bits. CPU only: elsewhere XLA's
# defaults.
CPU_COMPILER_OPTIONS: dict[str, Any] = {
    "xla_cpu_use_fusion_emitters": False,
    "xla_backend_optimization_level": 2,
}


def compiler_options(backend: str | None = None) -> dict[str, Any] | None:
    """The compiler options of occjax's programs on ``backend`` (default: JAX's default)."""
    backend = jax.default_backend() if backend is None else backend
    return dict(CPU_COMPILER_OPTIONS) if backend == "cpu" else None


class _BackendJit:
    """``jax.jit(fun, **kwargs)`` with :func:`compiler_options`, built on first use (so that
    importing occjax does not start a backend, e.g. before ``jax.distributed.initialize``).
    A top-level program: called inside another jit, JAX raises (use the plain function)."""

    def __init__(self, fun: Callable, kwargs: dict[str, Any]):
        functools.update_wrapper(self, fun)
        self._fun, self._kwargs, self._jitted = fun, kwargs, None

    def _compiled(self):
        if self._jitted is None:
            self._jitted = jax.jit(
                self._fun, compiler_options=compiler_options(), **self._kwargs
            )
        return self._jitted

    def __call__(self, *args, **kwargs):
        return self._compiled()(*args, **kwargs)

    def __getattr__(self, name: str):  # lower, trace, eval_shape, clear_cache, ...
        if name.startswith("_"):  # own fields not set yet (e.g. a copy): no recursion
            raise AttributeError(name)
        return getattr(self._compiled(), name)


def jit(fun: Callable | None = None, **kwargs):
    """``jax.jit`` (same keyword arguments) of a top-level program, compiled with occjax's
    :func:`compiler_options`; as ``jit(f, ...)`` or ``@functools.partial(jit, ...)``. ``fun`` may
    itself be jitted (it is then inlined into this program)."""
    if fun is None:
        return functools.partial(jit, **kwargs)
    if "compiler_options" in kwargs:
        raise TypeError("occjax.xla_cpu.jit sets compiler_options itself; use jax.jit")
    return _BackendJit(fun, kwargs)


def cumsum(x, axis: int = -1, block: int = 16):
    """Inclusive cumulative sum of int32 ``x`` along ``axis`` (XLA:CPU's cumsum is slow).

    A short unrolled running sum inside blocks of ``block`` entries, then the same over the
    block totals, recursively. Several rows are summed as one flat row (XLA:CPU
    scans a batch of rows ~2x slower) and each row's start subtracted, exact as long as the
    total of all rows fits in int32. Same result as ``jnp.cumsum``.
    """
    x = jnp.moveaxis(jnp.asarray(x, jnp.int32), axis, -1)
    if x.size:
        x = _stored(x)  # else XLA:CPU recomputes x's producers in each of the block columns
    if x.ndim > 1 and x.size:
        flat = _cumsum_1d(x.reshape(-1), block).reshape(x.shape)
        ends = flat[..., -1].reshape(-1)  # running total at the end of each row
        start = jnp.concatenate([jnp.zeros((1,), jnp.int32), ends[:-1]])
        return jnp.moveaxis(flat - start.reshape(*x.shape[:-1], 1), -1, axis)
    return jnp.moveaxis(_cumsum_1d(x, block), -1, axis)


def _cumsum_1d(x, block: int):
    n = x.shape[-1]
    pad = (-n) % block
    y = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, pad)])
    y = y.reshape(*y.shape[:-1], -1, block)
    cols = [y[..., 0]]
    for i in range(1, block):
        cols.append(cols[-1] + y[..., i])
    inner = jnp.stack(cols, axis=-1)
    tot = inner[..., -1]
    # the block totals are summed the same way, recursively: log_block(n) levels of a few
    # fusions each, where an associative scan has log_2(n / block) levels (compile time)
    outer = (_cumsum_1d(tot, block) if tot.shape[-1] > 1 else tot) - tot
    return (inner + outer[..., None]).reshape(*x.shape[:-1], n + pad)[..., :n]


def _stored(x):
    """int array ``x`` computed once and stored (see ``materialize``); the predicate, ``x``'s first
    entry as a float times 0 equals 0, holds for every integer."""
    pred = x.reshape(-1)[0].astype(jnp.float32) * 0.0 == 0.0
    return jax.lax.cond(pred, lambda t: t, jnp.zeros_like, x)


def materialize(tree, count):
    """``tree`` itself, computed once and stored (``count``: any int32 >= 0 from the data).

    XLA:CPU fuses a cheap-looking producer into each of its consumers, recomputing it (here up to
    ~10 times for the slab/step arrays), and drops ``optimization_barrier`` before fusion. A
    conditional is a fusion boundary; the predicate ``count >= 0`` always holds, but XLA can't
    prove it, so the branch stays.
    """
    return jax.lax.cond(count >= 0, lambda t: t,
                        lambda t: jax.tree_util.tree_map(jnp.zeros_like, t), tree)


def first_true(flags, size: int, counts=None):
    """Indices of the first ``size`` True entries of flags (n,), in order.

    ``counts``: ``cumsum(flags)`` where the caller has it already.
    Returns (idx (size,) int32 (0 past the end), valid (size,) bool, count () int32 of all True).
    """
    n = flags.shape[0]
    rank = (cumsum(flags.astype(jnp.int32)) if counts is None else counts) - 1
    target = jnp.where(flags & (rank < size), rank, size)
    idx = jnp.zeros((size,), jnp.int32).at[target].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    count = (rank[-1] + 1).astype(jnp.int32)
    valid = jnp.arange(size) < count
    return jnp.where(valid, idx, 0), valid, count


def min_cols(x):
    """Minimum over the last axis by halving (XLA:CPU reduces short minor axes slowly)."""
    while x.shape[-1] > 1:
        n = x.shape[-1]
        h = n // 2
        m = jnp.minimum(x[..., :h], x[..., h: 2 * h])
        x = jnp.concatenate([m, x[..., 2 * h:]], axis=-1) if n % 2 else m
    return x[..., 0]


def any_rows(flags):
    """(M, C) bool -> (C,) any over rows (a matrix product: XLA:CPU reduces major axes slowly)."""
    return (jnp.ones((1, flags.shape[0]), jnp.float32) @ flags.astype(jnp.float32))[0] > 0
