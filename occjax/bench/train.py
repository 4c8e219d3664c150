"""PointNet train / inference throughput: occjax (JAX) against the same network in PyTorch;
DGCNN (``--model dgcnn``, JAX only) against occjax's PointNet.

``python -m occjax.bench train [--json] [--model pointnet|dgcnn] [--k 20] [--batch 32]
[--points 512] [--input-dim 4] [--width 1.0] [--classes 7] [--steps N] [--repeats R]
[--preset full|small] [--torch-impl linear|conv1d|both] [--matmul-dtype float32|bfloat16]
[--profile]``

``--profile`` times no PyTorch: it traces occjax's PointNet train step and prints where its time
goes (:mod:`occjax.bench.train_profile`).

What is timed, in one process on the same machine, after warm-up:

* JAX: occjax's own jit-compiled train step of the model ``occjax.models.make_model`` builds
  (``occjax.train.make_train_step`` compiled by ``occjax.train.compile_steps``: donated state,
  ``fold_in(rng, step)``, on-device augmentation (rotation, scaling, jitter), class-weighted
  cross-entropy + feature-transform regulariser, Adam) and its eval step (eval-mode forward +
  softmax); :mod:`occjax.bench.train_steps`.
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

``--model dgcnn`` times :class:`occjax.models.dgcnn.DGCNN` instead, through the same train and
eval steps as above (``occjax.train.make_train_step`` of the model ``occjax.models`` builds; no
regulariser, DGCNN has no feature transform), and occjax's JAX PointNet of the same shape in
interleaved blocks as the reference (``cost_vs_pointnet``: DGCNN's time per training sample over
PointNet's); no PyTorch (:mod:`occjax.bench.train_dgcnn`).

Both modes report the compiled train step's cost (:mod:`occjax.bench.flops`):
``flops_per_step`` (XLA's cost analysis of the compiled step), ``gflops_per_s`` (that over the
median step time) and, measured in the same run, ``matmul_peak_gflops_per_s``: a plain jitted
``dot_general`` of the step's largest matmul (``matmul_shape``), i.e. what this machine reaches
on the step's dominant operation, with that matmul's own operand and result dtypes
(``matmul_peak_dtype``, e.g. ``f32 x f32 -> f32``).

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
import os
import platform
import sys
import time
from typing import Any

from occjax.bench.flops import cost_fields, cost_line, largest_matmul, matmul_peak_gflops, step_cost
from occjax.bench.torch_pointnet import TorchRunner, torch_available
from occjax.bench.train_dgcnn import print_dgcnn, run_dgcnn
from occjax.bench.train_profile import print_profile, profile_step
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

# The cost helpers live in occjax.bench.flops; importable from here too.
__all__ = ["largest_matmul", "main", "matmul_peak_gflops", "parse_args", "run", "step_cost"]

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


def _best(rates: dict[str, list[float]], impls: list[str], batch: int) -> dict[str, float]:
    out = {}
    for mode, suffix in (("train", ""), ("infer", "infer_")):
        jax_best = max(rates[f"jax_{mode}"])
        torch_best = max(max(rates[f"torch_{i}_{mode}"]) for i in impls)
        out[f"jax_{suffix}samples_per_s"] = jax_best * batch
        out[f"torch_{suffix}samples_per_s"] = torch_best * batch
        out[f"{suffix}ratio"] = jax_best / torch_best
    return out


def run_profile(args) -> dict[str, Any]:
    """``--profile``: the breakdown of occjax's PointNet train step
    (:func:`occjax.bench.train_profile.profile_step`), no PyTorch."""
    import jax

    pts, mask, labels = make_batch(0, args.batch, args.points, args.input_dim, args.classes)
    runner = warm_up(JaxRunner(args, pts, mask, labels, model="pointnet"))
    runner.train(args.warmup)
    prof = profile_step(runner, steps=args.steps)
    return {
        "model": "pointnet",
        "mode": "profile",
        "matmul_dtype": getattr(args, "matmul_dtype", "float32"),
        "batch": args.batch,
        "points": args.points,
        "input_dim": args.input_dim,
        "width": args.width,
        "classes": args.classes,
        **prof,
        **machine_fields(runner, usable_cpus()),
        "versions": {"jax": jax.__version__},
        "loadavg_1min": os.getloadavg()[0],
    }


def run(args) -> dict[str, Any]:
    if getattr(args, "model", "pointnet") == "dgcnn":
        return run_dgcnn(args)
    if getattr(args, "profile", False):
        return run_profile(args)
    import jax
    import torch

    threads = usable_cpus()
    torch.set_num_threads(args.torch_threads or threads)
    pts, mask, labels = make_batch(0, args.batch, args.points, args.input_dim, args.classes)
    impls = ["linear", "conv1d"] if args.torch_impl == "both" else [args.torch_impl]

    t0 = time.perf_counter()
    jax_runner = warm_up(JaxRunner(args, pts, mask, labels, model="pointnet"))
    compile_s = time.perf_counter() - t0
    torch_runners = {impl: TorchRunner(args, pts, labels, impl) for impl in impls}
    for r in torch_runners.values():
        if r.num_params != jax_runner.num_params:
            raise AssertionError(
                f"torch twin has {r.num_params} parameters, the JAX model {jax_runner.num_params}"
            )

    runners = {"jax": jax_runner, **{f"torch_{k}": v for k, v in torch_runners.items()}}
    rates, load = time_interleaved(
        runners,
        repeats=args.repeats,
        warmup=args.warmup,
        steps=args.steps,
        infer_steps=args.infer_steps,
    )
    med = medians(rates)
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
        **machine_fields(jax_runner, threads),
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
    result.update(cost_fields(jax_runner.cost(), med["jax_train"]))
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
        "--profile",
        action="store_true",
        help="pointnet: only the JAX train step, traced: where its time goes (parts of the "
        "step, batch norm, pooled layers, forward / backward; occjax.bench.train_profile)",
    )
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
    if args.model == "dgcnn" and args.profile:
        p.error("--profile applies to --model pointnet only")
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
    if args.model == "pointnet" and not args.profile and not torch_available():
        print(INSTALL_HINT, file=sys.stderr)
        return 2
    _maybe_reexec(argv, args.malloc)
    result = run(args)
    if args.json:
        print(json.dumps(result, indent=None, sort_keys=True))
        return 0
    b = result
    if args.model == "dgcnn":
        print_dgcnn(b)
        return 0
    if args.profile:
        print(
            f"PointNet D={b['input_dim']} width={b['width']} batch={b['batch']} "
            f"points={b['points']} on {b['device']} (load {b['loadavg_1min']:.2f})"
        )
        print_profile(b)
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
    print(cost_line(b))
    print(f"threads {b['threads']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
