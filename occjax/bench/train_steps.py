"""What ``python -m occjax.bench train`` times, for every model: occjax's own compiled train and
eval steps on a fixed device batch (:class:`JaxRunner`), the one interleaved timing loop
(:func:`time_interleaved`) and the input pipeline's rate (:func:`time_input_pipeline`).

The train step is the one training runs: the model from :func:`occjax.models.make_model`, split
by ``occjax.train.split_model``, stepped by ``occjax.train.make_train_step`` and compiled by
``occjax.train.compile_steps`` (donated state, ``fold_in(rng, step)``, on-device augmentation,
class-weighted cross-entropy + PointNet's feature-transform regulariser, Adam). The eval step is
``occjax.train.make_eval_step`` (eval-mode forward + softmax).
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import numpy as np

from occjax.bench.flops import compile_with_cost
from occjax.bench.torch_pointnet import AUGMENT, LEARNING_RATE, REGULARIZER_WEIGHT
from occjax.models.pointnet import unblocked_pools

# Dropout of each model as its paper trains it (the models' defaults).
DROPOUT = {"pointnet": 0.3, "dgcnn": 0.5}


class Runner(Protocol):
    """A timed network: ``train(steps)`` / ``infer(steps)`` run that many steps and wait for
    them; ``last_loss`` is the loss of the last train step."""

    num_params: int
    last_loss: float

    def train(self, steps: int) -> None: ...

    def infer(self, steps: int) -> None: ...


def make_batch(seed: int, batch: int, points: int, input_dim: int, num_classes: int):
    """A random batch: points (B, N, D) f32 (channel 3, when there is one, 0 / 1 like the
    occlusion flag), mask (B, N) all True, labels (B,) int32."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(batch, points, input_dim)).astype(np.float32)
    if input_dim >= 4:
        pts[..., 3] = (rng.random((batch, points)) < 0.5).astype(np.float32)
    labels = rng.integers(0, num_classes, size=batch).astype(np.int32)
    return pts, np.ones((batch, points), bool), labels


def model_config(args, model: str):
    """``config.model`` of ``model`` ('pointnet' | 'dgcnn') at the bench's ``args`` (width;
    ``matmul_dtype`` for PointNet, ``k`` for DGCNN)."""
    import ml_collections

    fields: dict[str, Any] = dict(name=model, width=args.width, dropout_rate=DROPOUT[model])
    if model == "pointnet":
        fields["matmul_dtype"] = getattr(args, "matmul_dtype", "float32")
    else:
        fields["k"] = args.k
    return ml_collections.ConfigDict(fields)


class JaxRunner:
    """occjax's compiled train and eval steps of ``model`` ('pointnet' | 'dgcnn', built by
    :func:`occjax.models.make_model` from :func:`model_config`) on one fixed device batch."""

    def __init__(self, args, pts, mask, labels, *, model: str = "pointnet"):
        import jax
        import optax
        from flax import nnx

        from occjax import input_pipeline, parallel
        from occjax import train as occ_train
        from occjax.models import make_model

        network = make_model(
            model_config(args, model),
            input_dim=args.input_dim,
            num_classes=args.classes,
            global_dim=0,
            key=jax.random.key(0),
        )
        self.model = model
        self.num_params = sum(x.size for x in jax.tree.leaves(nnx.state(network, nnx.Param)))
        model_def, params, stats = occ_train.split_model(network)
        tx = optax.adam(LEARNING_RATE)
        step = occ_train.make_train_step(
            model_def,
            tx,
            augment=input_pipeline.AugmentConfig(**AUGMENT),
            regularizer_weight=REGULARIZER_WEIGHT,  # PointNet only: DGCNN has no transform
            weights=np.ones(args.classes, np.float32),
        )
        mesh = parallel.make_mesh(jax.devices()[:1])
        train_fn, eval_fn = occ_train.compile_steps(mesh, step, occ_train.make_eval_step(model_def))
        self.state = parallel.put_replicated(mesh, occ_train.init_state(params, stats, tx))
        self.rng = parallel.put_replicated(mesh, jax.random.key(1))
        self.batch = parallel.put_batch(mesh, {"points": pts, "mask": mask, "labels": labels})
        self.eval_batch = parallel.put_batch(mesh, {"points": pts, "mask": mask})
        # compiled ahead of time, once each: the executables timed are the ones whose cost is
        # reported
        # (flops counted on the same step with PointNet's pooled layers in one block: XLA
        # counts a loop's body once)
        self.train_fn, self._cost = compile_with_cost(
            train_fn, self.state, self.batch, self.rng, count_context=unblocked_pools
        )
        self.eval_fn, _ = compile_with_cost(eval_fn, self.state, self.eval_batch)
        self.jax = jax
        self.device = str(jax.devices()[0].device_kind)
        self.last_loss = float("nan")

    def cost(self) -> dict[str, Any]:
        """:func:`occjax.bench.flops.compile_with_cost`'s cost of the train step."""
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


def warm_up(runner: Runner) -> Runner:
    """One train and one eval step (first-call dispatch), untimed."""
    runner.train(1)
    runner.infer(1)
    return runner


def _rate(run_block: Callable[[int], None], steps: int) -> float:
    t0 = time.perf_counter()
    run_block(steps)
    return steps / (time.perf_counter() - t0)


def time_interleaved(
    runners: Mapping[str, Runner], *, repeats: int, warmup: int, steps: int, infer_steps: int
) -> tuple[dict[str, list[float]], list[float]]:
    """Steps/s of every runner's train and infer blocks, interleaved so all see the same machine
    load: ``repeats`` rounds over the runners (every other one in reverse order), each block
    after ``warmup`` untimed steps. Returns ({"NAME_train" | "NAME_infer": [steps/s per
    repeat]}, the 1-minute load average before the first and after every repeat)."""
    rates: dict[str, list[float]] = {}
    load = [os.getloadavg()[0]]
    for rep in range(repeats):
        order = list(runners.items())
        if rep % 2:
            order.reverse()
        for name, runner in order:
            for mode, n in (("train", steps), ("infer", infer_steps)):
                block = getattr(runner, mode)
                block(warmup)
                rates.setdefault(f"{name}_{mode}", []).append(_rate(block, n))
        load.append(os.getloadavg()[0])
    return rates, load


def medians(rates: Mapping[str, list[float]]) -> dict[str, float]:
    return {k: float(statistics.median(v)) for k, v in rates.items()}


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


def usable_cpus() -> int:
    """CPUs this process may run on (``os.cpu_count()`` narrowed by the affinity mask), the
    number XLA's CPU thread pool uses too."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def machine_fields(runner: Any, threads: int) -> dict[str, Any]:
    """``device`` (CPU: processor and usable cores; else the accelerator's kind) and
    ``jax_platform`` of the result."""
    import platform

    import jax

    on_cpu = jax.devices()[0].platform == "cpu"
    return {
        "device": f"{platform.processor() or platform.machine()} cpu x{threads}"
        if on_cpu
        else runner.device,
        "jax_platform": jax.devices()[0].platform,
    }
