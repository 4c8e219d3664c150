"""occjax.xla_cpu: the fast forms give exactly the plain results (NumPy references); its jit
picks the CPU options on the CPU only and gives the default compilation's results. Which
emitters compiled a program shows in its optimised HLO; the compile times are benchmarks'."""

from __future__ import annotations

import hashlib
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from xla_options import XLA_DEFAULTS

from occjax import xla_cpu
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


def _mixed_ops(x, w, key):
    """The kinds of operation occjax's programs are made of: elementwise transcendentals, a
    matrix product, reductions over either axis, a cumulative sum, a sort, random bits."""
    y = jnp.tanh(x @ w) + jnp.exp(-x[:, :1] ** 2) * jnp.log1p(jnp.abs(x[:, 1:2]))
    y = y + jnp.sqrt(jnp.abs(jnp.sin(3.0 * x[:, 2:3]))) - jax.scipy.special.erf(x[:, 3:4])
    u = jax.random.uniform(key, y.shape)
    return {
        "y": y,
        "rows": y.max(axis=0) - y.min(axis=0),
        "cols": jnp.mean(y * u, axis=1),
        "sorted": jnp.sort(y[:, 0]),
        "count": cumsum((y[:, 0] > 0).astype(jnp.int32)),
    }


def test_jit_with_cpu_options_gives_the_default_compilations_results():
    """Equal to float rounding, integers exactly. Not bit for bit in general: XLA recomputes a
    fused value inside a consumer (here the sort's input) and the two emitters may round that
    copy differently (1 ulp seen); test_ladder_capacities_equal_fixed_capacities compares
    ``occlude_frame`` (these options) with ``occlude_scan`` (the defaults) on real frames. The
    suite compiles with occjax's options (tests/xla_options.py): the reference here is given
    XLA's defaults explicitly."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(257, 4)).astype(np.float32)
    w = rng.normal(size=(4, 33)).astype(np.float32)
    key = jax.random.key(3)
    plain = jax.jit(_mixed_ops, compiler_options=XLA_DEFAULTS)(x, w, key)
    fast = xla_cpu.jit(_mixed_ops)(x, w, key)
    np.testing.assert_array_equal(np.asarray(fast["count"]), np.asarray(plain["count"]))
    for name in ("y", "rows", "cols", "sorted"):
        np.testing.assert_allclose(np.asarray(fast[name]), np.asarray(plain[name]),
                                   rtol=1e-6, atol=1e-7, err_msg=name)
    # jitted functions may be wrapped (their program inlined); static arguments pass through
    scaled = xla_cpu.jit(jax.jit(lambda v, k: v * k, static_argnums=1), static_argnums=1)
    np.testing.assert_array_equal(np.asarray(scaled(x, 3)), x * np.float32(3))
    lowered = xla_cpu.jit(_mixed_ops).lower(x, w, key)  # jax.jit's methods are forwarded
    np.testing.assert_array_equal(np.asarray(lowered.compile()(x, w, key)["y"]), fast["y"])


_OPTIMISED_TEXT = """
import hashlib, sys
sys.path.insert(0, {tests!r})
import jax, numpy as np
import test_xla_cpu as t
compiled = jax.jit(t._mixed_ops).lower(*t._mixed_args()).compile()
print(hashlib.sha256(t._program(compiled).encode()).hexdigest())
"""


def _program(compiled) -> str:
    """The optimised HLO of ``compiled`` without its source locations (the tables of files and
    stack frames and each instruction's metadata: they differ with the caller)."""
    text = re.sub(r"(?m)^(FileNames|FunctionNames|FileLocations|StackFrames)\n(?:.+\n)*", "",
                  compiled.as_text())
    return re.sub(r", metadata=\{[^}]*\}", "", text)


def _mixed_args():
    rng = np.random.default_rng(0)
    return (rng.normal(size=(257, 4)).astype(np.float32),
            rng.normal(size=(4, 33)).astype(np.float32), jax.random.key(3))


def test_which_options_compile_the_suite_and_occjax_s_programs():
    """By the optimised HLO: occjax's jit compiles with CPU_COMPILER_OPTIONS, so does the suite's
    plain jax.jit (conftest's XLA_FLAGS), and XLA_DEFAULTS compile what a process without
    XLA_FLAGS compiles. (The HLO shows the fusion emitters; the LLVM level acts after it.)"""
    lowered = jax.jit(_mixed_ops).lower(*_mixed_args())
    options = _program(lowered.compile(compiler_options=xla_cpu.CPU_COMPILER_OPTIONS))
    defaults = _program(lowered.compile(compiler_options=XLA_DEFAULTS))
    assert "metadata=" not in defaults and "StackFrames" not in defaults
    assert defaults != options
    assert _program(lowered.compile()) == options
    assert _program(xla_cpu.jit(_mixed_ops).lower(*_mixed_args()).compile()) == options
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run(
        [sys.executable, "-c", _OPTIMISED_TEXT.format(tests=str(Path(__file__).parent))],
        env=dict(env, JAX_PLATFORMS="cpu"), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split()[-1] == hashlib.sha256(defaults.encode()).hexdigest()


def test_jit_options_are_cpu_only_and_top_level_only():
    assert xla_cpu.compiler_options("cpu") == xla_cpu.CPU_COMPILER_OPTIONS
    assert xla_cpu.compiler_options("gpu") is None and xla_cpu.compiler_options("tpu") is None
    with pytest.raises(TypeError, match="compiler_options"):
        xla_cpu.jit(jnp.sin, compiler_options={})
    inner = xla_cpu.jit(jnp.sin)
    with pytest.raises(ValueError, match="top-level"):  # JAX's rule: options on the outer jit only
        jax.jit(lambda v: inner(v) + 1.0)(np.ones(3, np.float32))
