"""How the suite compiles: every program with occjax's CPU compiler options.

occjax's own top-level programs (the per-frame stages, the train and eval steps) are compiled
with ``occjax.xla_cpu.CPU_COMPILER_OPTIONS``; the public kernels the tests call directly are
plain ``jax.jit``. ``conftest.py`` puts the same options into ``XLA_FLAGS`` (before the backend
starts; subprocesses inherit them) so the tests compile what training compiles, in about half
the compile time (most of the suite's time). The tests that compare occjax's options with XLA's
defaults compile their reference with :data:`XLA_DEFAULTS` explicitly (a program's own
``compiler_options`` override ``XLA_FLAGS``).
"""

from __future__ import annotations

from occjax.xla_cpu import CPU_COMPILER_OPTIONS

# XLA's defaults for the options occjax sets (XLA's DebugOptions: MLIR fusion emitters on,
# LLVM -O3).
XLA_DEFAULTS = {"xla_cpu_use_fusion_emitters": True, "xla_backend_optimization_level": 3}
assert XLA_DEFAULTS.keys() == CPU_COMPILER_OPTIONS.keys()


def xla_flags(options=CPU_COMPILER_OPTIONS) -> str:
    """``options`` as XLA_FLAGS, e.g. ``--xla_backend_optimization_level=2``."""
    value = lambda v: str(v).lower() if isinstance(v, bool) else str(v)  # noqa: E731
    return " ".join(f"--{name}={value(v)}" for name, v in options.items())
