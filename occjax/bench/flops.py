"""The cost of a compiled step: XLA's flop count, its largest matmul (parsed from the lowered
StableHLO) and what a plain jitted ``dot_general`` of that matmul's shape and dtypes reaches on
this machine (the step's dominant operation alone).

Used by ``python -m occjax.bench train`` for both models (``flops_per_step``, ``gflops_per_s``,
``matmul_shape``, ``matmul_peak_gflops_per_s``, ``matmul_peak_dtype``).
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable
from typing import Any

_DOT_RE = re.compile(
    r"stablehlo\.dot_general[^\n]*?"
    r"(?:batching_dims = \[([\d, ]*)\] x \[([\d, ]*)\],\s*)?"
    r"contracting_dims = \[([\d, ]*)\] x \[([\d, ]*)\]"
    r"[^\n]*?:\s*\(tensor<([\dx]+)x(\w+)>, tensor<([\dx]+)x(\w+)>\)\s*->\s*tensor<([\dx]+)x(\w+)>"
)


def _dims(text: str) -> tuple[int, ...]:
    return tuple(int(t) for t in text.replace(" ", "").split(",") if t)


def largest_matmul(stablehlo: str) -> dict[str, Any] | None:
    """The ``dot_general`` with the most flops in a lowered program's StableHLO text:
    {lhs, rhs (shapes), batch and contracting dims of each, dtype (the lhs element type, e.g.
    ``f32``, ``bf16``), rhs_dtype, out_dtype, flops (2 * output size * contracted size)}, or
    None without one. Ties: the first in program order."""
    best = None
    for m in _DOT_RE.finditer(stablehlo):
        lb, rb, lc, rc = (_dims(g or "") for g in m.group(1, 2, 3, 4))
        lhs, rhs, out = (_dims(m.group(i).replace("x", ",")) for i in (5, 7, 9))
        flops = 2 * math.prod(out) * math.prod(lhs[d] for d in lc)
        if best is None or flops > best["flops"]:
            best = dict(lhs=lhs, rhs=rhs, lhs_batch=lb, rhs_batch=rb, lhs_contract=lc)
            best.update(
                rhs_contract=rc,
                dtype=m.group(6),
                rhs_dtype=m.group(8),
                out_dtype=m.group(10),
                flops=flops,
            )
    return best


def compile_with_cost(
    jitted: Callable, *args, count_context: Callable[[], Any] | None = None
) -> tuple[Callable, dict[str, Any]]:
    """``jitted`` compiled ahead of time for ``args`` (the executable that is then timed) and
    its cost: XLA's flop count and the program's largest matmul (:func:`largest_matmul`).

    XLA's cost analysis counts the body of a loop once, whatever its trip count. With
    ``count_context`` (a context manager factory, e.g.
    :func:`occjax.models.pointnet.unblocked_pools`), the flops and the largest matmul come
    from the same function traced again inside that context (a program with the same
    arithmetic and no loop over blocks), lowered but not compiled (``Lowered.cost_analysis``),
    and ``flops_compiled`` keeps the executable's own count."""
    lowered = jitted.lower(*args)
    compiled = lowered.compile()
    flops = _flops(compiled.cost_analysis())
    text = lowered.as_text()
    out: dict[str, Any] = {"flops": flops}
    if count_context is not None:
        import jax

        fun = getattr(jitted, "__wrapped__", jitted)
        with count_context():  # a new function: traced again, not taken from a trace cache
            counted = jax.jit(lambda *a: fun(*a)).lower(*args)
            out["flops"] = _flops(counted.cost_analysis())
            text = counted.as_text()
        out["flops_compiled"] = flops
    out["matmul"] = largest_matmul(text)
    return compiled, out


def _flops(cost) -> float:
    if isinstance(cost, list | tuple):  # older JAX: one dict per computation
        cost = cost[0] if cost else {}
    return float((cost or {}).get("flops", float("nan")))


def step_cost(jitted: Callable, *args) -> dict[str, Any]:
    """The cost half of :func:`compile_with_cost`."""
    return compile_with_cost(jitted, *args)[1]


def matmul_peak_gflops(spec: dict[str, Any] | None, seconds: float = 1.0) -> float:
    """GFLOP/s of a plain jitted ``lax.dot_general`` of shape ``spec`` (from
    :func:`largest_matmul`) on random inputs of its operand dtypes, with its result dtype as
    ``preferred_element_type`` (a ``bf16 x bf16 -> f32`` dot stays one): the best of repeated
    blocks over ``seconds``."""
    import jax
    import jax.numpy as jnp

    from occjax.xla_cpu import jit

    if spec is None:
        return float("nan")
    dims = ((spec["lhs_contract"], spec["rhs_contract"]), (spec["lhs_batch"], spec["rhs_batch"]))
    lhs_dtype, rhs_dtype, out_dtype = (
        _JNP_DTYPES.get(spec.get(k) or spec["dtype"], jnp.float32)
        for k in ("dtype", "rhs_dtype", "out_dtype")
    )
    k1, k2 = jax.random.split(jax.random.key(0))
    lhs = jax.random.normal(k1, spec["lhs"], jnp.float32).astype(lhs_dtype)
    rhs = jax.random.normal(k2, spec["rhs"], jnp.float32).astype(rhs_dtype)
    # compiled as occjax compiles the train step (occjax.xla_cpu.jit)
    dot = jit(lambda a, b: jax.lax.dot_general(a, b, dims, preferred_element_type=out_dtype))
    jax.block_until_ready(dot(lhs, rhs))
    best, t_end = float("inf"), time.perf_counter() + seconds
    reps = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(reps):
            out = dot(lhs, rhs)
        jax.block_until_ready(out)
        dt = (time.perf_counter() - t0) / reps
        best = min(best, dt)
        if time.perf_counter() > t_end:
            break
        reps = min(64, max(1, int(0.05 / max(dt, 1e-6))))
    return spec["flops"] / best / 1e9


_JNP_DTYPES = {"bf16": "bfloat16", "f16": "float16", "f32": "float32", "f64": "float64"}


def peak_dtype_str(spec: dict[str, Any] | None) -> str | None:
    """``'bf16 x bf16 -> f32'``: the operand and result dtypes the peak was measured with."""
    if spec is None:
        return None
    lhs = spec["dtype"]
    return f"{lhs} x {spec.get('rhs_dtype') or lhs} -> {spec.get('out_dtype') or lhs}"


def matmul_str(spec: dict[str, Any] | None) -> str | None:
    if spec is None:
        return None
    return (
        f"{spec['dtype']}{list(spec['lhs'])} x {list(spec['rhs'])} "
        f"(contract {list(spec['lhs_contract'])} x {list(spec['rhs_contract'])}, "
        f"batch {list(spec['lhs_batch'])} x {list(spec['rhs_batch'])})"
    )


def cost_fields(cost: dict[str, Any], train_steps_per_s: float) -> dict[str, Any]:
    """The result fields of a train step's ``cost`` (:func:`compile_with_cost`) at
    ``train_steps_per_s``: flops_per_step, gflops_per_s, the step's largest matmul and the
    GFLOP/s a plain jitted dot of that shape reaches now (measured here, ~1 s)."""
    matmul = cost["matmul"]
    return {
        "flops_per_step": cost["flops"],
        # XLA's count of the timed executable itself (a loop's body once), where it differs
        **({"flops_compiled": cost["flops_compiled"]} if "flops_compiled" in cost else {}),
        "gflops_per_s": cost["flops"] * train_steps_per_s / 1e9,
        "matmul_shape": matmul_str(matmul),
        "matmul_flops": None if matmul is None else matmul["flops"],
        "matmul_peak_gflops_per_s": matmul_peak_gflops(matmul),
        "matmul_peak_dtype": peak_dtype_str(matmul),
    }


def cost_line(result: dict[str, Any]) -> str:
    """One line of :func:`cost_fields`' fields of ``result`` for the text report."""
    b = result
    return (
        f"train step {b['flops_per_step'] / 1e9:.2f} GFLOP -> {b['gflops_per_s']:.1f} GFLOP/s; "
        f"largest matmul {b['matmul_shape']}: {b['matmul_peak_gflops_per_s']:.1f} GFLOP/s alone "
        f"({b['matmul_peak_dtype']})"
    )
