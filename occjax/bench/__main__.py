"""Dispatches `python -m occjax.bench NAME [ARGS...]` to ``occjax.bench.NAME.main(ARGS)``."""

from __future__ import annotations

import importlib
import sys

from occjax import cli

BENCHMARKS = {
    "ground": "ground-model accuracy under labelled boxes, ground-point F1 and ms per scan",
    "occlusion": "ground + occlusion of every labelled object against the NumPy reference",
    "train": "PointNet train / inference throughput against a PyTorch reference",
    "quality": "occlusion augmentation against the synthetic scenes' hidden ground truth",
    "realism": "synthetic scenes against real KITTI: box sizes, point counts, shapes per class",
    "preprocess": "the training path's per-frame preprocessing, cold (fresh process, compiles)",
    "gpu_check": "on an NVIDIA GPU: install jax[cuda12], run the train and occlusion benchmarks",
}


@cli.entry_point
def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in BENCHMARKS:
        lines = [f"  {name:10s} {text}" for name, text in BENCHMARKS.items()]
        print("usage: python -m occjax.bench NAME [ARGS...]\n\nbenchmarks:\n" + "\n".join(lines))
        if argv and argv[0] not in ("-h", "--help"):
            print(f"\nunknown benchmark {argv[0]!r}", file=sys.stderr)
            return 2
        return 0
    module = importlib.import_module(f"occjax.bench.{argv[0]}")
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    cli.run(main)
