"""PointNet train / inference throughput: occjax (JAX) against the same network in PyTorch;
DGCNN (``--model dgcnn``, JAX only) against occjax's PointNet.

``python -m occjax.bench train [--json] [--model pointnet|dgcnn] [--k 20] [--batch 32]
[--points 512] [--input-dim 4] [--width 1.0] [--classes 7] [--steps N] [--repeats R]
[--preset full|small] [--torch-impl linear|conv1d|both] [--matmul-dtype float32|bfloat16]``

What is timed, in one process on the same machine, after warm-up:

* JAX: occjax's own jit-compiled train step (``occjax.train.make_train_step`` compiled by
  ``occjax.train.compile_steps``: donated state, ``fold_in(rng, step)``, on-device augmentation
  (rotation, scaling, jitter), class-weighted cross-entropy + feature-transform regulariser, Adam)
  and its eval step (eval-mode forward + softmax).
* PyTorch: the same network written here (same widths, T-Nets with identity initialisation,
  batch norm, dropout, regulariser), the same augmentation, cross-entropy + regulariser and
  ``torch.optim.Adam``; inference is ``model.eval()`` under ``torch.inference_mode()`` + softmax.
  ``--torch-impl linear`` runs the shared MLPs as ``nn.Linear`` on (B*N, C) points, ``conv1d``
  as ``nn.Conv1d(kernel_size=1)`` on (B, C, N) (the layout of the popular PyTorch PointNet
  ports); ``both`` times both and compares against the faster one.

Every sample holds ``--points`` valid points (the PyTorch network does not take a mask; the JAX
one pays for its mask handling). Both frameworks use every core: ``torch.set_num_threads
(os.cpu_count())`` and XLA's default CPU thread pool. Rates are medians over ``--repeats``
blocks of ``--steps`` steps, the frameworks' blocks interleaved so both see the same machine
load. The input pipeline (cached objects -> shuffled host batches -> device) is timed too.

``--model dgcnn`` times :class:`occjax.models.dgcnn.DGCNN` instead (built here, with a train
step of the same structure as occjax's: augmentation, cross-entropy, Adam; no regulariser) and
occjax's JAX PointNet of the same shape in interleaved blocks as the reference
(``cost_vs_pointnet``: DGCNN's time per training sample over PointNet's); no PyTorch.

Both modes report the compiled train step's cost: ``flops_per_step`` (XLA's cost analysis of the
compiled step), ``gflops_per_s`` (that over the median step time) and, measured in the same
run, ``matmul_peak_gflops_per_s``: a plain jitted ``dot_general`` of the step's largest matmul
(``matmul_shape``), i.e. what this machine reaches on the step's dominant operation, with
that matmul's own operand and result dtypes (``matmul_peak_dtype``, e.g. ``f32 x f32 -> f32``).

``--matmul-dtype bfloat16`` builds occjax's PointNet with ``matmul_dtype="bfloat16"`` (its
shared-MLP matmuls with bf16 operands and f32 accumulation; :mod:`occjax.models.pointnet`),
recorded as ``matmul_dtype`` in the result; the PyTorch twin stays f32. The step's largest
matmul is then the forward bf16 product (ties of equal flops: the first in program order; the
backward products of the same size are f32), so ``matmul_peak_gflops_per_s`` times a
``bf16 x bf16 -> f32`` dot. PointNet only (``--model dgcnn`` refuses it).

PyTorch is an optional extra: ``make install-bench`` (or ``pip install -e '.[bench]'``).
Exit status 2 when it is missing (PointNet mode only).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from occjax.bench.torch_pointnet import (
    AUGMENT,
    LEARNING_RATE,
    REGULARIZER_WEIGHT,
    TorchRunner,
    torch_available,
)

PRESETS = {
    # name: (batch, points, input_dim, width)
    "full": (32, 512, 4, 1.0),
    "small": (32, 512, 4, 0.25),
}
INSTALL_HINT = (
    "PyTorch is needed for this benchmark (optional 'bench' extra): run `make install-bench` "
    "(or `.venv/bin/pip install -e '.[bench]'`; a CPU build is enough)"
)
# glibc malloc settings for both frameworks (same process): keep freed memory in the process
# instead of handing every large temporary back to the kernel (mmap / munmap), which costs a
# page fault per 4 KiB page and zeroing on every step. Set by re-executing the CLI.
MALLOC_TUNABLES = (
    "glibc.malloc.arena_max=1:glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=17179869184"
)
REEXEC_ENV = "OCCJAX_BENCH_REEXEC"


# ------------------------------------------------------------------------------------ timing


def _batch(seed: int, batch: int, points: int, input_dim: int, num_classes: int):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(batch, points, input_dim)).astype(np.float32)
    if input_dim >= 4:
        pts[..., 3] = (rng.random((batch, points)) < 0.5).astype(np.float32)
    labels = rng.integers(0, num_classes, size=batch).astype(np.int32)
    return pts, np.ones((batch, points), bool), labels


def _rate(run_block: Callable[[int], None], steps: int) -> float:
    t0 = time.perf_counter()
    run_block(steps)
    return steps / (time.perf_counter() - t0)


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


def compile_with_cost(jitted: Callable, *args) -> tuple[Callable, dict[str, Any]]:
    """``jitted`` compiled ahead of time for ``args`` (the executable that is then timed) and
    its cost: XLA's flop count of that executable and its largest matmul
    (:func:`largest_matmul`)."""
    lowered = jitted.lower(*args)
    compiled = lowered.compile()
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):  # older JAX: one dict per computation
        cost = cost[0] if cost else {}
    flops = float((cost or {}).get("flops", float("nan")))
    return compiled, {"flops": flops, "matmul": largest_matmul(lowered.as_text())}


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


def _peak_dtype_str(spec: dict[str, Any] | None) -> str | None:
    """``'bf16 x bf16 -> f32'``: the operand and result dtypes the peak was measured with."""
    if spec is None:
        return None
    lhs = spec["dtype"]
    return f"{lhs} x {spec.get('rhs_dtype') or lhs} -> {spec.get('out_dtype') or lhs}"


def _matmul_str(spec: dict[str, Any] | None) -> str | None:
    if spec is None:
        return None
    return (
        f"{spec['dtype']}{list(spec['lhs'])} x {list(spec['rhs'])} "
        f"(contract {list(spec['lhs_contract'])} x {list(spec['rhs_contract'])}, "
        f"batch {list(spec['lhs_batch'])} x {list(spec['rhs_batch'])})"
    )


class JaxRunner:
    """occjax's compiled train and eval steps on a fixed device batch."""

    def __init__(self, args, pts, mask, labels):
        import jax
        import ml_collections
        import optax
        from flax import nnx

        from occjax import input_pipeline, parallel
        from occjax import train as occ_train
        from occjax.models import make_model

        model_cfg = ml_collections.ConfigDict(
            dict(
                name="pointnet",
                width=args.width,
                dropout_rate=0.3,
                matmul_dtype=getattr(args, "matmul_dtype", "float32"),
            )
        )
        model = make_model(
            model_cfg,
            input_dim=args.input_dim,
            num_classes=args.classes,
            global_dim=0,
            key=jax.random.key(0),
        )

        self.num_params = sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
        model_def, params, stats = occ_train.split_model(model)
        tx = optax.adam(LEARNING_RATE)
        step = occ_train.make_train_step(
            model_def,
            tx,
            augment=input_pipeline.AugmentConfig(**AUGMENT),
            regularizer_weight=REGULARIZER_WEIGHT,
            weights=np.ones(args.classes, np.float32),
        )
        mesh = parallel.make_mesh(jax.devices()[:1])
        train_fn, eval_fn = occ_train.compile_steps(mesh, step, occ_train.make_eval_step(model_def))
        self.state = parallel.put_replicated(mesh, occ_train.init_state(params, stats, tx))
        self.rng = parallel.put_replicated(mesh, jax.random.key(1))
        self.batch = parallel.put_batch(mesh, {"points": pts, "mask": mask, "labels": labels})
        self.eval_batch = parallel.put_batch(mesh, {"points": pts, "mask": mask})
        self._compile(train_fn, eval_fn)
        self.jax = jax
        self.device = str(jax.devices()[0].device_kind)
        self.last_loss = float("nan")

    def _compile(self, train_fn: Callable, eval_fn: Callable) -> None:
        """Compiles both steps ahead of time (one compilation each: the executables timed are
        the ones whose cost is reported)."""
        self.train_fn, self._cost = compile_with_cost(train_fn, self.state, self.batch, self.rng)
        self.eval_fn, _ = compile_with_cost(eval_fn, self.state, self.eval_batch)

    def cost(self) -> dict[str, Any]:
        """:func:`compile_with_cost`'s cost of the train step."""
        return self._cost

    def train(self, steps: int) -> None:
        if steps == 0:
            return
        for _ in range(steps):
            self.state, out = self.train_fn(self.state, self.batch, self.rng)
        self.last_loss = float(self.jax.device_get(out["loss"]))

    def infer(self, steps: int) -> None:
        if steps == 0:
            return
        for _ in range(steps):
            probs = self.eval_fn(self.state, self.eval_batch)
        self.jax.block_until_ready(probs)


class DgcnnRunner:
    """:class:`occjax.models.dgcnn.DGCNN`'s compiled train and eval steps on a fixed device batch.

    Built here, not through ``occjax.train``; the step has the structure of
    ``occjax.train.make_train_step``: ``fold_in(rng, step)`` split into augmentation and dropout
    keys, on-device augmentation, ``nnx.merge(..., copy=True)`` of the train-mode graph under
    ``jax.value_and_grad``, cross-entropy (DGCNN has no regulariser), Adam, new batch
    statistics, donated state. Eval: the eval-mode graph, softmax.
    """

    def __init__(self, args, pts, mask, labels):
        import jax
        import jax.numpy as jnp
        import optax
        from flax import nnx

        from occjax import input_pipeline
        from occjax.models.dgcnn import DGCNN
        from occjax.xla_cpu import jit

        key = jax.random.key(0)
        model = DGCNN(
            args.input_dim,
            args.classes,
            width=args.width,
            dropout_rate=0.5,
            k=args.k,
            rngs=nnx.Rngs(params=key, dropout=jax.random.fold_in(key, 1)),
        )
        self.num_params = sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
        model.eval()
        eval_graph, _, _, _ = nnx.split(model, nnx.Param, nnx.BatchStat, ...)
        model.train()
        train_graph, params, stats, other = nnx.split(model, nnx.Param, nnx.BatchStat, ...)
        tx = optax.adam(LEARNING_RATE)
        augment = input_pipeline.AugmentConfig(**AUGMENT)

        def train_step(state, batch, rng):
            step, params, stats, opt_state = state
            k_aug, k_drop = jax.random.split(jax.random.fold_in(rng, step))
            points = input_pipeline.augment(k_aug, batch["points"], batch["mask"], augment)
            labels = batch["labels"]

            def loss_fn(params):
                m = nnx.merge(train_graph, params, stats, other, copy=True)
                logits, _ = m(points, batch["mask"], dropout_key=k_drop)
                ce = optax.softmax_cross_entropy_with_integer_labels(logits, labels).mean()
                return ce, (logits, nnx.state(m, nnx.BatchStat))

            (loss, (logits, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
            updates, opt_state = tx.update(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
            out = {"loss": loss, "correct": jnp.sum(jnp.argmax(logits, -1) == labels)}
            return (step + 1, params, new_stats, opt_state), out

        def eval_step(state, batch):
            _, params, stats, _ = state
            m = nnx.merge(eval_graph, params, stats, other, copy=True)
            logits, _ = m(batch["points"], batch["mask"])
            return jax.nn.softmax(logits, axis=-1)

        self.state = jax.device_put((jnp.zeros((), jnp.int32), params, stats, tx.init(params)))
        self.rng = jax.random.key(1)
        self.batch = jax.device_put({"points": pts, "mask": mask, "labels": labels})
        self.eval_batch = jax.device_put({"points": pts, "mask": mask})
        self._compile(jit(train_step, donate_argnums=(0,)), jit(eval_step))
        self.jax = jax
        self.device = str(jax.devices()[0].device_kind)
        self.last_loss = float("nan")

    _compile = JaxRunner._compile
    cost = JaxRunner.cost
    train = JaxRunner.train
    infer = JaxRunner.infer


def time_input_pipeline(args, seconds: float = 2.0) -> dict[str, float]:
    """Samples/s of occjax.input_pipeline.train_batches over cached objects, placed on device."""
    import jax

    from occjax import input_pipeline, parallel

    n = max(8 * args.batch, 256)
    rng = np.random.default_rng(0)
    objects = input_pipeline.Objects(
        points=rng.normal(size=(n, args.points, args.input_dim)).astype(np.float32),
        mask=np.ones((n, args.points), bool),
        labels=rng.integers(0, args.classes, n).astype(np.int32),
        occluded=np.zeros(n, np.int8),
        frame_ids=np.array([f"{i:06d}" for i in range(n)]),
        index=np.zeros(n, np.int32),
    )
    mesh = parallel.make_mesh(jax.devices()[:1])
    samples, epoch, t0 = 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for batch in input_pipeline.train_batches(objects, args.batch, seed=0, epoch=epoch):
            jax.block_until_ready(parallel.put_batch(mesh, batch))
            samples += args.batch
        epoch += 1
    return {"pipeline_samples_per_s": samples / (time.perf_counter() - t0)}


def _usable_cpus() -> int:
    """CPUs this process may run on (``os.cpu_count()`` narrowed by the affinity mask), the
    number XLA's CPU thread pool uses too."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _best(rates: dict[str, list[float]], impls: list[str], batch: int) -> dict[str, float]:
    out = {}
    for mode, suffix in (("train", ""), ("infer", "infer_")):
        jax_best = max(rates[f"jax_{mode}"])
        torch_best = max(max(rates[f"torch_{i}_{mode}"]) for i in impls)
        out[f"jax_{suffix}samples_per_s"] = jax_best * batch
        out[f"torch_{suffix}samples_per_s"] = torch_best * batch
        out[f"{suffix}ratio"] = jax_best / torch_best
    return out


def _median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def _cost_fields(runner, train_steps_per_s: float) -> dict[str, Any]:
    """flops_per_step, gflops_per_s (at the given step rate), the step's largest matmul and
    the GFLOP/s a plain jitted dot of that shape reaches now."""
    cost = runner.cost()
    return {
        "flops_per_step": cost["flops"],
        "gflops_per_s": cost["flops"] * train_steps_per_s / 1e9,
        "matmul_shape": _matmul_str(cost["matmul"]),
        "matmul_flops": None if cost["matmul"] is None else cost["matmul"]["flops"],
        "matmul_peak_gflops_per_s": matmul_peak_gflops(cost["matmul"]),
        "matmul_peak_dtype": _peak_dtype_str(cost["matmul"]),
    }


def run(args) -> dict[str, Any]:
    if getattr(args, "model", "pointnet") == "dgcnn":
        return run_dgcnn(args)
    import jax
    import torch

    threads = _usable_cpus()
    torch.set_num_threads(args.torch_threads or threads)
    pts, mask, labels = _batch(0, args.batch, args.points, args.input_dim, args.classes)
    impls = ["linear", "conv1d"] if args.torch_impl == "both" else [args.torch_impl]

    t0 = time.perf_counter()
    jax_runner = JaxRunner(args, pts, mask, labels)
    jax_runner.train(1)  # compile
    jax_runner.infer(1)
    compile_s = time.perf_counter() - t0
    torch_runners = {impl: TorchRunner(args, pts, labels, impl) for impl in impls}
    for r in torch_runners.values():
        if r.num_params != jax_runner.num_params:
            raise AssertionError(
                f"torch twin has {r.num_params} parameters, the JAX model {jax_runner.num_params}"
            )

    rates: dict[str, list[float]] = {}
    runners = {"jax": jax_runner, **{f"torch_{k}": v for k, v in torch_runners.items()}}
    load = [os.getloadavg()[0]]
    for rep in range(args.repeats):
        order = list(runners.items())
        if rep % 2:
            order.reverse()
        for name, runner in order:
            for mode in ("train", "infer"):
                block = getattr(runner, mode)
                block(args.warmup)
                steps = args.steps if mode == "train" else args.infer_steps
                rates.setdefault(f"{name}_{mode}", []).append(_rate(block, steps))
        load.append(os.getloadavg()[0])

    med = {k: _median(v) for k, v in rates.items()}
    best_train = max(impls, key=lambda i: med[f"torch_{i}_train"])
    best_infer = max(impls, key=lambda i: med[f"torch_{i}_infer"])
    b = args.batch
    result: dict[str, Any] = {
        "model": "pointnet",
        "matmul_dtype": getattr(args, "matmul_dtype", "float32"),
        "preset": args.preset or "custom",
        "batch": b,
        "points": args.points,
        "input_dim": args.input_dim,
        "width": args.width,
        "classes": args.classes,
        "num_params": jax_runner.num_params,
        "jax_steps_per_s": med["jax_train"],
        "jax_samples_per_s": med["jax_train"] * b,
        "torch_steps_per_s": med[f"torch_{best_train}_train"],
        "torch_samples_per_s": med[f"torch_{best_train}_train"] * b,
        "torch_impl": best_train,
        "ratio": med["jax_train"] / med[f"torch_{best_train}_train"],
        "jax_infer_samples_per_s": med["jax_infer"] * b,
        "torch_infer_samples_per_s": med[f"torch_{best_infer}_infer"] * b,
        "torch_infer_impl": best_infer,
        "infer_ratio": med["jax_infer"] / med[f"torch_{best_infer}_infer"],
        "per_impl": {
            i: {
                "train_samples_per_s": med[f"torch_{i}_train"] * b,
                "infer_samples_per_s": med[f"torch_{i}_infer"] * b,
                "ratio": med["jax_train"] / med[f"torch_{i}_train"],
                "infer_ratio": med["jax_infer"] / med[f"torch_{i}_infer"],
            }
            for i in impls
        },
        # Best block of each (torch: its fastest implementation): on a shared, busy machine the
        # least disturbed measurement.
        "best": _best(rates, impls, b),
        "samples_per_s_runs": {k: [x * b for x in v] for k, v in rates.items()},
        "steps": args.steps,
        "infer_steps": args.infer_steps,
        "repeats": args.repeats,
        "jax_compile_s": compile_s,
        "final_loss": {"jax": jax_runner.last_loss}
        | {f"torch_{k}": v.last_loss for k, v in torch_runners.items()},
        "device": f"{platform.processor() or platform.machine()} cpu x{threads}"
        if jax.devices()[0].platform == "cpu"
        else jax_runner.device,
        "jax_platform": jax.devices()[0].platform,
        "threads": {
            "cpu_count": os.cpu_count(),
            "usable_cpus": threads,
            "torch_num_threads": torch.get_num_threads(),
            "torch_interop_threads": torch.get_num_interop_threads(),
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
        },
        "versions": {"jax": jax.__version__, "torch": torch.__version__},
        "loadavg_1min": load,
    }
    result.update(_cost_fields(jax_runner, med["jax_train"]))
    if not args.no_pipeline:
        result.update(time_input_pipeline(args))
    return result


def run_dgcnn(args) -> dict[str, Any]:
    """``--model dgcnn``: DGCNN's JAX train / eval steps and, in interleaved blocks, occjax's JAX
    PointNet of the same shape (the reference; no PyTorch)."""
    import jax

    threads = _usable_cpus()
    pts, mask, labels = _batch(0, args.batch, args.points, args.input_dim, args.classes)
    t0 = time.perf_counter()
    dgcnn = DgcnnRunner(args, pts, mask, labels)
    dgcnn.train(1)  # compile
    dgcnn.infer(1)
    compile_s = time.perf_counter() - t0
    runners: dict[str, Any] = {"dgcnn": dgcnn}
    if not args.no_reference:
        runners["pointnet"] = ref = JaxRunner(args, pts, mask, labels)
        ref.train(1)
        ref.infer(1)

    rates: dict[str, list[float]] = {}
    load = [os.getloadavg()[0]]
    for rep in range(args.repeats):
        order = list(runners.items())
        if rep % 2:
            order.reverse()
        for name, runner in order:
            for mode in ("train", "infer"):
                block = getattr(runner, mode)
                block(args.warmup)
                steps = args.steps if mode == "train" else args.infer_steps
                rates.setdefault(f"{name}_{mode}", []).append(_rate(block, steps))
        load.append(os.getloadavg()[0])

    med = {k: _median(v) for k, v in rates.items()}
    b = args.batch
    result: dict[str, Any] = {
        "model": "dgcnn",
        "k": args.k,
        "preset": args.preset or "custom",
        "batch": b,
        "points": args.points,
        "input_dim": args.input_dim,
        "width": args.width,
        "classes": args.classes,
        "num_params": dgcnn.num_params,
        "jax_steps_per_s": med["dgcnn_train"],
        "jax_samples_per_s": med["dgcnn_train"] * b,
        "jax_infer_samples_per_s": med["dgcnn_infer"] * b,
        "best": {
            "jax_samples_per_s": max(rates["dgcnn_train"]) * b,
            "jax_infer_samples_per_s": max(rates["dgcnn_infer"]) * b,
        },
        "samples_per_s_runs": {k: [x * b for x in v] for k, v in rates.items()},
        "steps": args.steps,
        "infer_steps": args.infer_steps,
        "repeats": args.repeats,
        "jax_compile_s": compile_s,
        "final_loss": {name: r.last_loss for name, r in runners.items()},
        "device": f"{platform.processor() or platform.machine()} cpu x{threads}"
        if jax.devices()[0].platform == "cpu"
        else dgcnn.device,
        "jax_platform": jax.devices()[0].platform,
        "threads": {
            "cpu_count": os.cpu_count(),
            "usable_cpus": threads,
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
        },
        "versions": {"jax": jax.__version__},
        "loadavg_1min": load,
    }
    if "pointnet" in runners:
        result.update(
            {
                "pointnet_num_params": runners["pointnet"].num_params,
                "pointnet_samples_per_s": med["pointnet_train"] * b,
                "pointnet_infer_samples_per_s": med["pointnet_infer"] * b,
                # time per sample of DGCNN over PointNet's (> 1: DGCNN costs more)
                "cost_vs_pointnet": med["pointnet_train"] / med["dgcnn_train"],
                "infer_cost_vs_pointnet": med["pointnet_infer"] / med["dgcnn_infer"],
            }
        )
        result["best"]["cost_vs_pointnet"] = max(rates["pointnet_train"]) / max(
            rates["dgcnn_train"]
        )
        result["best"]["infer_cost_vs_pointnet"] = max(rates["pointnet_infer"]) / max(
            rates["dgcnn_infer"]
        )
    result.update(_cost_fields(dgcnn, med["dgcnn_train"]))
    if "pointnet" in runners:
        ref_cost = runners["pointnet"].cost()
        result["pointnet_flops_per_step"] = ref_cost["flops"]
        result["pointnet_gflops_per_s"] = ref_cost["flops"] * med["pointnet_train"] / 1e9
    if not args.no_pipeline:
        result.update(time_input_pipeline(args))
    return result


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m occjax.bench train", description=__doc__.split("\n")[0]
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--model",
        choices=("pointnet", "dgcnn"),
        default="pointnet",
        help="pointnet: JAX against PyTorch; dgcnn: JAX DGCNN against JAX PointNet",
    )
    p.add_argument("--k", type=int, default=20, help="dgcnn: neighbours per point")
    p.add_argument(
        "--no-reference",
        action="store_true",
        help="dgcnn: skip timing the JAX PointNet reference",
    )
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default=None,
        help="full: batch 32, 512 points, 4D, width 1; small: the same at width 0.25",
    )
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--points", type=int, default=None)
    p.add_argument("--input-dim", type=int, default=None, choices=(3, 4))
    p.add_argument("--width", type=float, default=None)
    p.add_argument("--classes", type=int, default=7)
    p.add_argument("--steps", type=int, default=5, help="timed train steps per block")
    p.add_argument("--infer-steps", type=int, default=None, help="timed forwards per block")
    p.add_argument("--warmup", type=int, default=1, help="untimed steps before every block")
    p.add_argument("--repeats", type=int, default=3, help="blocks per framework (median)")
    p.add_argument("--torch-impl", choices=("linear", "conv1d", "both"), default="both")
    p.add_argument(
        "--torch-threads",
        type=int,
        default=0,
        help="torch.set_num_threads (default 0: every usable CPU, like XLA)",
    )
    p.add_argument(
        "--matmul-dtype",
        choices=("float32", "bfloat16"),
        default="float32",
        help="JAX PointNet's shared-MLP matmul operands (bfloat16: f32 accumulation; "
        "config model.matmul_dtype); the PyTorch twin stays float32",
    )
    p.add_argument("--no-pipeline", action="store_true", help="skip timing the input pipeline")
    p.add_argument(
        "--malloc",
        choices=("tuned", "default"),
        default="tuned",
        help="tuned (CLI only): re-run with GLIBC_TUNABLES that keep freed memory "
        "(both frameworks); default: the process's malloc settings as they are",
    )
    args = p.parse_args(argv)
    batch, points, dim, width = PRESETS[args.preset or "full"]
    args.batch = batch if args.batch is None else args.batch
    args.points = points if args.points is None else args.points
    args.input_dim = dim if args.input_dim is None else args.input_dim
    args.width = width if args.width is None else args.width
    args.infer_steps = 2 * args.steps if args.infer_steps is None else args.infer_steps
    for name in ("batch", "points", "steps", "infer_steps", "repeats"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.warmup < 0 or args.width <= 0 or args.k < 1:
        p.error("--warmup must be >= 0, --width > 0 and --k >= 1")
    if args.model == "dgcnn" and args.matmul_dtype != "float32":
        p.error("--matmul-dtype bfloat16 applies to --model pointnet only")
    return args


def _maybe_reexec(argv: list[str], malloc: str) -> None:
    """Re-executes ``python -m occjax.bench train ARGV`` with :data:`MALLOC_TUNABLES` when run
    from the command line on glibc Linux (glibc reads them only at process start). Never from
    an in-process call (tests), never twice."""
    if malloc != "tuned" or os.environ.get(REEXEC_ENV) or not sys.platform.startswith("linux"):
        return
    if platform.libc_ver()[0] != "glibc":
        return
    main_file = os.path.join("occjax", "bench", "__main__.py")
    if not sys.argv or not sys.argv[0].endswith(main_file):
        return
    env = dict(os.environ)
    env[REEXEC_ENV] = "1"
    old = env.get("GLIBC_TUNABLES", "")
    env["GLIBC_TUNABLES"] = f"{old}:{MALLOC_TUNABLES}" if old else MALLOC_TUNABLES
    sys.stdout.flush()
    os.execve(sys.executable, [sys.executable, "-m", "occjax.bench", "train", *argv], env)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    if args.model == "pointnet" and not torch_available():
        print(INSTALL_HINT, file=sys.stderr)
        return 2
    _maybe_reexec(argv, args.malloc)
    result = run(args)
    if args.json:
        print(json.dumps(result, indent=None, sort_keys=True))
        return 0
    b = result
    if args.model == "dgcnn":
        _print_dgcnn(b)
        return 0
    print(
        f"PointNet D={b['input_dim']} width={b['width']} batch={b['batch']} points={b['points']} "
        f"params={b['num_params']} matmul {b['matmul_dtype']} on {b['device']} "
        f"(load {b['loadavg_1min'][0]:.2f} -> "
        f"{b['loadavg_1min'][-1]:.2f})"
    )
    print(
        f"train  jax {b['jax_samples_per_s']:8.1f} samples/s   torch[{b['torch_impl']}] "
        f"{b['torch_samples_per_s']:8.1f} samples/s   ratio {b['ratio']:.2f}"
    )
    print(
        f"infer  jax {b['jax_infer_samples_per_s']:8.1f} samples/s   "
        f"torch[{b['torch_infer_impl']}] "
        f"{b['torch_infer_samples_per_s']:8.1f} samples/s   ratio {b['infer_ratio']:.2f}"
    )
    best = b["best"]
    print(
        f"best blocks: train ratio {best['ratio']:.2f} ({best['jax_samples_per_s']:.1f} vs "
        f"{best['torch_samples_per_s']:.1f}), infer ratio {best['infer_ratio']:.2f} "
        f"({best['jax_infer_samples_per_s']:.1f} vs {best['torch_infer_samples_per_s']:.1f})"
    )
    for impl, v in b["per_impl"].items():
        print(
            f"  torch[{impl}] train {v['train_samples_per_s']:.1f}  infer "
            f"{v['infer_samples_per_s']:.1f} samples/s"
        )
    if "pipeline_samples_per_s" in b:
        print(f"input pipeline {b['pipeline_samples_per_s']:.0f} samples/s")
    _print_cost(b)
    print(f"threads {b['threads']}")
    return 0


def _print_cost(b: dict[str, Any]) -> None:
    print(
        f"train step {b['flops_per_step'] / 1e9:.2f} GFLOP -> {b['gflops_per_s']:.1f} GFLOP/s; "
        f"largest matmul {b['matmul_shape']}: {b['matmul_peak_gflops_per_s']:.1f} GFLOP/s alone "
        f"({b['matmul_peak_dtype']})"
    )


def _print_dgcnn(b: dict[str, Any]) -> None:
    print(
        f"DGCNN k={b['k']} D={b['input_dim']} width={b['width']} batch={b['batch']} "
        f"points={b['points']} params={b['num_params']} on {b['device']} "
        f"(load {b['loadavg_1min'][0]:.2f} -> {b['loadavg_1min'][-1]:.2f})"
    )
    line = f"train  dgcnn {b['jax_samples_per_s']:8.1f} samples/s"
    iline = f"infer  dgcnn {b['jax_infer_samples_per_s']:8.1f} samples/s"
    if "pointnet_samples_per_s" in b:
        line += (
            f"   pointnet {b['pointnet_samples_per_s']:8.1f} samples/s   "
            f"cost per sample x{b['cost_vs_pointnet']:.2f}"
        )
        iline += (
            f"   pointnet {b['pointnet_infer_samples_per_s']:8.1f} samples/s   "
            f"cost per sample x{b['infer_cost_vs_pointnet']:.2f}"
        )
    print(line)
    print(iline)
    if "pipeline_samples_per_s" in b:
        print(f"input pipeline {b['pipeline_samples_per_s']:.0f} samples/s")
    _print_cost(b)


if __name__ == "__main__":
    sys.exit(main())
