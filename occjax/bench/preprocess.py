"""Benchmark: the training path's per-frame cost from a cold start (compilation included).

``python -m occjax.bench preprocess [--kitti ROOT | --synthetic DIR] [--frames N] [--config NAME]
[--json]``

What is timed: ``occjax.preprocess.preprocess_frames`` of N frames into an empty temporary cache
folder -- what ``make exp`` runs before training (per frame: read the files, fingerprint them,
``occjax.frame.process_frame``, write the ``.npz``; the reading of the next frame and the
writing of the previous one run in threads beside the computation) -- with the per-frame
settings of ``--config`` (default ``kitti7_occ``, the config of ``make exp``). The measurement
runs in a fresh subprocess with no persistent XLA compilation cache, so every program it needs
is compiled there: this is the cost of a first run on a new machine (the data generation is
not included).

Data: ``--kitti ROOT`` (real KITTI, first N frames, default all), ``--synthetic DIR`` (a
KITTI-format folder, e.g. one written by ``python -m occjax.synthetic``), or by default the
synthetic benchmark of the config (``data.synthetic``: 160 frames, seed 0, the scenes ``make
exp`` generates), written once to a temporary folder and reused by later runs.

Keys of ``--json``: frames, objects, total_s (the whole ``preprocess_frames`` call), compile_s
(tracing + lowering + XLA compilation, summed over the programs), programs (XLA programs
compiled, counted by a ``jax.monitoring`` listener as in ``occjax.bench.occlusion``),
ms_per_frame_steady (mean over the frames that compiled nothing of ``cached_frame``, the main
thread's work of a frame: the file reading ahead is not in it; null if none), frames_per_s
(frames / total_s, cold: everything), and details: the programs and compile seconds by jitted
function, the process's CPU seconds (cpu_s: less sensitive to other load on the machine than
the wall-clock figures), the median steady frame, the machine's load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

IN_PROCESS_FLAG = "--in-process"
COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)
BACKEND_EVENT = COMPILE_EVENTS[2]
# the malloc settings of `make exp` (Makefile RUN_ENV), under which its preprocessing runs
MALLOC_TUNABLES = (
    "glibc.malloc.arena_max=1:glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=17179869184"
)


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="python -m occjax.bench preprocess")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--kitti", type=Path, default=None, help="KITTI object root")
    src.add_argument("--synthetic", type=Path, default=None,
                     help="a KITTI-format folder (default: the config's synthetic benchmark, "
                          "generated once into a temporary folder)")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames (first N; default: all of --kitti / --synthetic, the "
                             "config's data.synthetic.num_frames otherwise)")
    parser.add_argument("--config", default="kitti7_occ",
                        help="config whose per-frame settings are used (default kitti7_occ)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(IN_PROCESS_FLAG, action="store_true",
                        help="measure in this process (used by the subprocess; the persistent "
                             "XLA cache must be off)")
    return parser.parse_args(argv)


def _load_config(name: str):
    from occjax import config as config_lib

    return config_lib.load_config(name)


def synthetic_root(config_name: str, frames: int | None) -> Path:
    """The config's synthetic benchmark (``frames`` frames), generated once under the temporary
    folder (``occjax.datasets.resolve_data`` with ``data.source='synthetic'``)."""
    from occjax.datasets import resolve_data

    config = _load_config(config_name)
    with config.unlocked():
        config.data.source = "synthetic"
        config.data.cache_dir = str(Path(tempfile.gettempdir()) / "occjax_bench_preprocess")
        if frames is not None:
            config.data.synthetic.num_frames = int(frames)
    return resolve_data(config.data, progress=False).root


def _load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover - platform without getloadavg
        return None


def measure(root: Path, frames: int | None, config_name: str) -> dict:
    """Runs in the fresh process: preprocess the frames cold and time it."""
    import jax
    import numpy as np

    if jax.config.jax_compilation_cache_dir:
        raise SystemExit("the persistent XLA cache is on (jax_compilation_cache_dir="
                         f"{jax.config.jax_compilation_cache_dir}); measure in a fresh process")
    from occjax import preprocess
    from occjax.data.objects import list_frames
    from occjax.datasets import frame_settings

    compiles: list[tuple[str, str, float]] = []

    def on_duration(event: str, duration: float, **kwargs) -> None:
        if event in COMPILE_EVENTS:
            compiles.append((event, str(kwargs.get("fun_name", "?")), float(duration)))

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    settings = frame_settings(_load_config(config_name))
    ids = list(list_frames(root))
    ids = ids[:frames] if frames is not None else ids
    if not ids:
        raise SystemExit(f"no frames under {root}")

    per_frame: list[tuple[float, int]] = []  # (seconds, programs compiled during the frame)
    inner = preprocess.cached_frame

    def timed(*args, **kwargs):
        n0, t0 = _programs(compiles), time.perf_counter()
        out = inner(*args, **kwargs)
        per_frame.append((time.perf_counter() - t0, _programs(compiles) - n0))
        return out

    load_before = _load_average()
    preprocess.cached_frame = timed
    try:
        with tempfile.TemporaryDirectory(prefix="occjax_bench_cache_") as cache:
            t0, c0 = time.perf_counter(), time.process_time()
            arrays = preprocess.preprocess_frames(root, ids, settings, cache_dir=cache,
                                                  progress=False, num_classes=7)
            total_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    finally:
        preprocess.cached_frame = inner
    steady = [s for s, n in per_frame if n == 0]
    nan_none = lambda x: None if x != x else x  # noqa: E731 (JSON has no NaN)
    by_fun = Counter(name for event, name, _ in compiles if event == BACKEND_EVENT)
    seconds_by_fun: dict[str, float] = {}
    for _, name, d in compiles:
        seconds_by_fun[name] = seconds_by_fun.get(name, 0.0) + d
    return {
        "root": str(root),
        "config": config_name,
        "device": str(jax.devices()[0]),
        "frames": len(ids),
        "objects": int(len(arrays["class_id"])),
        "total_s": total_s,
        "compile_s": float(sum(d for _, _, d in compiles)),
        "backend_compile_s": float(sum(d for e, _, d in compiles if e == BACKEND_EVENT)),
        "programs": _programs(compiles),
        "programs_by_function": dict(by_fun.most_common()),
        "compile_s_by_function": {k: round(v, 3) for k, v in sorted(
            seconds_by_fun.items(), key=lambda kv: -kv[1])},
        "cpu_s": cpu_s,
        "frames_compiling": sum(1 for _, n in per_frame if n),
        "ms_per_frame_steady": nan_none(1000 * float(np.mean(steady))) if steady else None,
        "ms_per_frame_steady_median": 1000 * float(np.median(steady)) if steady else None,
        "steady_frames": len(steady),
        "frames_per_s": len(ids) / total_s,
        "n_overflow": int(np.asarray(arrays["overflow"]).sum()),
        "load_average_before": load_before,
        "load_average_after": _load_average(),
        "cpu_count": os.cpu_count(),
        "note": ("cold: fresh process, empty cache folder, no persistent XLA cache; "
                 "per frame (ms_per_frame_steady) = occjax.preprocess.cached_frame: "
                 "process_frame and handing its arrays to the writer; the file reading runs "
                 "ahead in a thread"),
    }


def _programs(compiles) -> int:
    return sum(1 for event, _, _ in compiles if event == BACKEND_EVENT)


def fresh_env() -> dict[str, str]:
    """The subprocess's environment: no persistent XLA cache, make exp's malloc settings."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE"))}
    env["JAX_ENABLE_COMPILATION_CACHE"] = "false"
    env.setdefault("GLIBC_TUNABLES", MALLOC_TUNABLES)
    return env


def run_fresh(root: Path, frames: int | None, config_name: str, timeout: float | None = None
              ) -> dict:
    """:func:`measure` in a fresh Python process; its summary dict."""
    cmd = [sys.executable, "-m", "occjax.bench", "preprocess", IN_PROCESS_FLAG, "--json",
           "--synthetic", str(root), "--config", config_name]
    if frames is not None:
        cmd += ["--frames", str(frames)]
    proc = subprocess.run(cmd, env=fresh_env(), capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"the measuring process failed ({proc.returncode}):\n"
                           f"{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if args.kitti is not None:
        root, frames = args.kitti, args.frames
    elif args.synthetic is not None:
        root, frames = args.synthetic, args.frames
    else:
        root, frames = synthetic_root(args.config, args.frames), args.frames
    if args.in_process:
        summary = measure(Path(root), frames, args.config)
    else:
        summary = run_fresh(Path(root), frames, args.config)
        summary["source"] = ("kitti" if args.kitti is not None else "synthetic")
    if args.json:
        print(json.dumps(summary))
    else:
        for key, value in summary.items():
            print(f"{key:28s} {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
