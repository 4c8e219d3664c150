"""``python -m occjax.bench train --model dgcnn``: :class:`occjax.models.dgcnn.DGCNN`'s train /
eval throughput against occjax's PointNet of the same shape (JAX only, no PyTorch).

Both networks are timed through the same code as training runs them
(:class:`occjax.bench.train_steps.JaxRunner`: ``occjax.train.make_train_step`` of the model from
``occjax.models``), in interleaved blocks. ``cost_vs_pointnet`` is DGCNN's time per training
sample over PointNet's (> 1: DGCNN costs more); ``--no-reference`` skips PointNet.
"""

from __future__ import annotations

import os
import time
from typing import Any

from occjax.bench.flops import cost_fields, cost_line
from occjax.bench.train_steps import (
    JaxRunner,
    machine_fields,
    make_batch,
    medians,
    time_input_pipeline,
    time_interleaved,
    usable_cpus,
    warm_up,
)


def run_dgcnn(args) -> dict[str, Any]:
    """The ``--model dgcnn`` result (JSON keys as documented in :mod:`occjax.bench.train`)."""
    import jax

    threads = usable_cpus()
    pts, mask, labels = make_batch(0, args.batch, args.points, args.input_dim, args.classes)
    t0 = time.perf_counter()
    dgcnn = warm_up(JaxRunner(args, pts, mask, labels, model="dgcnn"))
    compile_s = time.perf_counter() - t0
    runners: dict[str, Any] = {"dgcnn": dgcnn}
    if not args.no_reference:
        runners["pointnet"] = warm_up(JaxRunner(args, pts, mask, labels, model="pointnet"))

    rates, load = time_interleaved(
        runners,
        repeats=args.repeats,
        warmup=args.warmup,
        steps=args.steps,
        infer_steps=args.infer_steps,
    )
    med = medians(rates)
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
        **machine_fields(dgcnn, threads),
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
        fields, best = _against_pointnet(runners["pointnet"], rates, med, b)
        result.update(fields)
        result["best"].update(best)
    result.update(cost_fields(dgcnn.cost(), med["dgcnn_train"]))
    if "pointnet" in runners:
        ref_cost = runners["pointnet"].cost()
        result["pointnet_flops_per_step"] = ref_cost["flops"]
        result["pointnet_gflops_per_s"] = ref_cost["flops"] * med["pointnet_train"] / 1e9
    if not args.no_pipeline:
        result.update(time_input_pipeline(args))
    return result


def _against_pointnet(pointnet, rates, med, batch: int) -> tuple[dict, dict]:
    """The reference's result fields (medians) and its ``best`` fields (best blocks)."""
    best = {
        "cost_vs_pointnet": max(rates["pointnet_train"]) / max(rates["dgcnn_train"]),
        "infer_cost_vs_pointnet": max(rates["pointnet_infer"]) / max(rates["dgcnn_infer"]),
    }
    fields = {
        "pointnet_num_params": pointnet.num_params,
        "pointnet_samples_per_s": med["pointnet_train"] * batch,
        "pointnet_infer_samples_per_s": med["pointnet_infer"] * batch,
        # time per sample of DGCNN over PointNet's (> 1: DGCNN costs more)
        "cost_vs_pointnet": med["pointnet_train"] / med["dgcnn_train"],
        "infer_cost_vs_pointnet": med["pointnet_infer"] / med["dgcnn_infer"],
    }
    return fields, best


def print_dgcnn(b: dict[str, Any]) -> None:
    """The text report of :func:`run_dgcnn`'s result."""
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
    print(cost_line(b))
