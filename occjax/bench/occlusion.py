"""Benchmark: ground + occlusion of every labelled object of real scans, against a fixed
baseline and the literal NumPy reference.

``python -m occjax.bench occlusion [--kitti ROOT] [--json] [--frames N] [--reference-frames R]
[--repeats K] [--no-baseline] [--ground-variants]``

For each of the first N frames of ROOT (default: ``$KITTI_ROOT``, ``data/kitti`` or
``../shared/kitti`` beside the repository, as every bench (``occjax.bench.roots``); else a
synthetic dataset from ``occjax.synthetic.generate_dataset``):

* ``occjax.frame.occlude_frame`` -- the function training's preprocessing calls, with its
  capacity ladders -- is timed per frame (median of ``--repeats``; ground + occlusion, padding
  and transfers included: ``ms_per_frame`` is the mean over frames of those medians) after a
  first pass that compiles every shape (``compile_s``, ``programs``);
* the fixed baseline (``occjax.bench.baseline_f3bb188.baseline_frame``: a frozen copy of the
  per-frame path of commit f3bb188, its own ground and occlusion) is timed the same way in the
  same run, each repeat right after occlude_frame's (``baseline_ms_per_frame``,
  ``speedup_vs_baseline`` = baseline / occlude_frame, both means over the same frames);
* the two paths split alike (``stage_ms_grouped`` for occlude_frame,
  ``baseline_stage_ms_per_frame`` for the baseline): the ground fit of the padded scan (for
  occlude_frame both passes of the stage split; for the baseline its ``fit_ground`` timed alone)
  and the rest of the frame (occlusion, padding and transfers: the frame's mean time less the
  ground); ``stage_ratio_vs_baseline`` = baseline / occlude_frame for each;
* with ``--ground-variants``, the ground fit of the same frames with each of its rules turned
  off in turn (``ground_variants_ms_per_frame``: no second pass, no lateral rule, no robust
  fusion, and all three off, the f3bb188 ground's rules; the envelope stays), so that the cost
  of each rule is measured rather than guessed;
* the split of a frame's time (``stage_ms_per_frame``, mean over frames and repeats) comes from
  separate runs that wait for each stage (``occjax.frame.StageTimer``): padding and transfer to
  the device, the ground's first pass (the fit without ``second_pass``, timed on its own) and
  the rest of the ground fit (``ground_second_pass``: the full fit less the first pass), the
  candidate rays, the pool with each box's compacted rays, the host-side slicing of those rows
  per chunk, the packing, and the samples of ``occjax.frame.process_frame``; with the
  host<->device transfers per frame (``transfers_per_frame``; on the CPU backend mostly views);
* the literal NumPy reference (``occjax.reference.reference_counts``: march every ray until below
  the ground or past max_range, with the ground from the same fitted model) runs on the first R
  frames and its counts are compared with the JAX ones (``reference_abs_count_diff``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from occjax.bench.roots import default_kitti_root
from occjax.data.kitti import load_frame
from occjax.data.objects import frame_objects, list_frames
from occjax.frame import FrameSettings, StageTimer, frame_key, occlude_frame, process_frame
from occjax.ground import GroundConfig
from occjax.reference import reference_counts

TIMED = f"{occlude_frame.__module__}.{occlude_frame.__qualname__}"


_PROGRAMS = [0]


def _on_duration(event: str, duration: float, **kwargs) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        _PROGRAMS[0] += 1


def count_programs() -> int:
    """Programs XLA compiled (or loaded from the persistent cache) so far in this process."""
    return _PROGRAMS[0]


jax.monitoring.register_event_duration_secs_listener(_on_duration)


def default_root() -> Path:
    """``bench.roots.default_kitti_root()``, else a synthetic dataset of 8 frames."""
    real = default_kitti_root()
    if real is not None:
        return real
    try:
        from occjax.synthetic import generate_dataset
    except ImportError as err:  # pragma: no cover - depends on the checkout
        raise SystemExit(f"no ../shared/kitti and no synthetic generator ({err}); pass --kitti "
                         "ROOT") from err
    out = Path(tempfile.gettempdir()) / "occjax_bench_synthetic"
    return Path(generate_dataset(out, 8, seed=0, progress=False))


def _jax_frame(frame_id: str, points, boxes, settings: FrameSettings):
    """(FrameOcclusion, seconds) of the training path's ground + occlusion of one frame."""
    t0 = time.perf_counter()
    occ = jax.block_until_ready(occlude_frame(points, boxes, settings,
                                              frame_key(settings.seed, frame_id)))
    return occ, time.perf_counter() - t0


def _baseline_frame(points, boxes):
    """Seconds of the frozen f3bb188 path on one frame (imported on first use: its module
    compiles nothing until called)."""
    from occjax.bench.baseline_f3bb188 import baseline_frame

    t0 = time.perf_counter()
    jax.block_until_ready(baseline_frame(points, boxes))
    return time.perf_counter() - t0


def _baseline_ground(points) -> float:
    """Seconds of the frozen f3bb188 ground fit alone on one (padded) frame."""
    from occjax.bench.baseline_f3bb188 import GroundConfig, fit_ground, pad_scan

    scan = jax.block_until_ready(pad_scan(points))
    t0 = time.perf_counter()
    jax.block_until_ready(fit_ground(scan.points, scan.mask, GroundConfig()))
    return time.perf_counter() - t0


def ground_variants(config: GroundConfig) -> dict[str, GroundConfig]:
    """``config`` and, by name, ``config`` with one rule of the polar ground turned off (the
    second pass, the lateral rule, the robust fusion), then all three (the rules of the f3bb188
    ground, which had none of them)."""
    off = {"no_second_pass": {"second_pass": False}, "no_lateral_rule": {"lateral_sectors": 0},
           "no_robust_fusion": {"fuse_above_scale": 0.0}}
    out = {"default": config}
    out.update({name: dataclasses.replace(config, **fields) for name, fields in off.items()})
    everything = {k: v for fields in off.values() for k, v in fields.items()}
    out["all_three_off"] = dataclasses.replace(config, **everything)
    return out


def ground_variant_ms(loaded, settings: FrameSettings, repeats: int) -> dict[str, float]:
    """Mean over frames of the median ms of the ground fit of the padded scan (as the stage
    split and the baseline's ground are timed) of each of :func:`ground_variants`, the variants
    alternated."""
    from occjax.data.objects import pad_scan
    from occjax.frame import SCAN_BUCKET

    variants = ground_variants(settings.ground)
    times = {name: [[] for _ in loaded] for name in variants}
    scans = [pad_scan(frame.points, SCAN_BUCKET) for _, frame, _ in loaded]
    keys = [frame_key(settings.seed, frame_id) for frame_id, _, _ in loaded]
    for config in variants.values():  # compile each first
        _ground_seconds(scans[0], keys[0], config, settings.ground_method)
    for _ in range(repeats):
        for i in range(len(loaded)):
            for name, config in variants.items():
                times[name][i].append(
                    _ground_seconds(scans[i], keys[i], config, settings.ground_method))
    return {name: float(np.mean([1000 * np.median(t) for t in per])) for name, per in
            times.items()}


def _ground_seconds(scan, key, config: GroundConfig, method: str) -> float:
    """Seconds of training's ground fit (``occjax.frame._ground``) of a padded scan."""
    from occjax.frame import _ground

    t0 = time.perf_counter()
    jax.block_until_ready(_ground(scan.points, scan.mask, key, ground_config=config,
                                  ground_method=method))
    return time.perf_counter() - t0


def _first_pass_ground(frame_id: str, points, settings: FrameSettings) -> float:
    """Seconds of the ground fit of one frame without its second pass."""
    from occjax.data.objects import pad_scan
    from occjax.frame import SCAN_BUCKET

    first = dataclasses.replace(settings.ground, second_pass=False)
    return _ground_seconds(pad_scan(points, SCAN_BUCKET), frame_key(settings.seed, frame_id),
                           first, settings.ground_method)


def stage_split(loaded, settings: FrameSettings, repeats: int) -> dict:
    """Mean ms per frame of each stage (see the module docstring) and the transfers."""
    for frame_id, frame, _ in loaded:  # compile the programs only the split uses
        process_frame(frame, settings)
        _first_pass_ground(frame_id, frame.points, settings)
    timer, first = StageTimer(), 0.0
    for _ in range(repeats):
        for frame_id, frame, _ in loaded:
            timer._t = time.perf_counter()
            process_frame(frame, settings, timer)
            first += _first_pass_ground(frame_id, frame.points, settings)
    n = repeats * len(loaded)
    ms = {name: 1000 * sec / n for name, sec in timer.seconds.items()}
    ground = ms.pop("ground", 0.0)
    ordered = {"pad_and_h2d": ms.pop("pad", 0.0), "ground_first_pass": 1000 * first / n}
    ordered["ground_second_pass"] = ground - ordered["ground_first_pass"]
    ordered.update(ms)
    transfers = {"h2d": timer.h2d / n, "h2d_bytes": timer.h2d_bytes / n,
                 "d2h": timer.d2h / n, "d2h_bytes": timer.d2h_bytes / n}
    return {"stage_ms_per_frame": ordered, "transfers_per_frame": transfers}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m occjax.bench occlusion")
    parser.add_argument("--kitti", type=Path, default=None, help="KITTI object root")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--frames", type=int, default=20, help="frames to time (first N)")
    parser.add_argument("--reference-frames", type=int, default=None,
                        help="frames (first R) the NumPy reference runs on (default: all; "
                             "about 1.2 s per frame)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-baseline", action="store_true",
                        help="skip the frozen f3bb188 baseline (it compiles ~1 min)")
    parser.add_argument("--ground-variants", action="store_true",
                        help="also time the ground with each of its rules turned off")
    args = parser.parse_args(argv)
    root = args.kitti if args.kitti is not None else default_root()
    settings = FrameSettings()
    config = settings.occlusion
    frames, loaded = [], []
    for frame_id in list_frames(root)[: args.frames]:
        frame = load_frame(root, frame_id)
        objs = frame_objects(frame)
        if objs:
            boxes = np.array([o.box for o in objs], np.float32)
            frames.append((frame_id, frame.points, boxes))
            loaded.append((frame_id, frame, boxes))
    if not frames:
        raise SystemExit(f"no labelled frames under {root}")

    t0 = time.perf_counter()
    programs0 = count_programs()
    for frame_id, points, boxes in frames:  # compile every shape first
        _jax_frame(frame_id, points, boxes, settings)
    compile_s = time.perf_counter() - t0
    programs = count_programs() - programs0

    baseline = not args.no_baseline
    if baseline:
        t0 = time.perf_counter()
        programs0 = count_programs()
        for _, points, boxes in frames:
            _baseline_frame(points, boxes)
        baseline_compile_s = time.perf_counter() - t0
        baseline_programs = count_programs() - programs0

    ms, base_ms, results = [], [], []
    for frame_id, points, boxes in frames:  # occlude_frame and the baseline alternated
        times, base_times = [], []
        for _ in range(args.repeats):
            occ, seconds = _jax_frame(frame_id, points, boxes, settings)
            times.append(seconds)
            if baseline:
                base_times.append(_baseline_frame(points, boxes))
        ms.append(float(1000 * np.median(times)))
        if baseline:
            base_ms.append(float(1000 * np.median(base_times)))
        results.append((occ.ground, jax.device_get(occ.objects)))
    split = stage_split(loaded, settings, args.repeats)
    stages = split["stage_ms_per_frame"]
    ground_ms = stages["ground_first_pass"] + stages["ground_second_pass"]
    grouped = {"ground": ground_ms, "rest": float(np.mean(ms)) - ground_ms}
    base_split, ratios = {}, {}
    if baseline:
        base_ground = []
        for _ in range(args.repeats):
            base_ground.append([1000 * _baseline_ground(points) for _, points, _ in frames])
        base_ground_ms = float(np.mean(np.median(np.array(base_ground), axis=0)))
        base_split = {"ground": base_ground_ms,
                      "rest": float(np.mean(base_ms)) - base_ground_ms}
        ratios = {k: base_split[k] / grouped[k] for k in grouped}
    variants = (ground_variant_ms(loaded, settings, args.repeats) if args.ground_variants
                else {})

    ref_ms, ref_objects, diffs = [], 0, []
    n_ref = len(frames) if args.reference_frames is None else args.reference_frames
    for (_, points, boxes), (ground, out) in list(zip(frames, results, strict=True))[:n_ref]:
        t = time.perf_counter()
        ref = reference_counts(points, boxes, ground, config)
        ref_ms.append(1000 * (time.perf_counter() - t))
        m = len(boxes)
        ours = np.stack([np.asarray(out.n_measured[:m]), np.asarray(out.n_obstacle[:m]),
                         np.asarray(out.n_self[:m])], axis=1)
        diffs.append(np.abs(ours - ref).sum(axis=0))
        ref_objects += m

    n_ref = len(ref_ms)
    jax_ref_ms = float(np.mean(ms[:n_ref])) if n_ref else float("nan")
    reference_ms = float(np.mean(ref_ms)) if n_ref else float("nan")
    overflow = int(sum(int(np.asarray(o.n_overflow).sum()) for _, o in results))
    summary = {
        "root": str(root),
        "device": str(jax.devices()[0]),
        "frames": len(frames),
        "objects": int(sum(len(b) for _, _, b in frames)),
        "points_per_frame": float(np.mean([len(p) for _, p, _ in frames])),
        "ms_per_frame": float(np.mean(ms)),
        "ms_per_frame_median": float(np.median(ms)),
        "ms_per_frame_max": float(np.max(ms)),
        "timed_function": TIMED,
        "compile_s": compile_s,
        "programs": programs,
        **split,
        "baseline": "occjax.bench.baseline_f3bb188.baseline_frame (frozen f3bb188 path)",
        "baseline_ms_per_frame": float(np.mean(base_ms)) if baseline else float("nan"),
        "baseline_ms_per_frame_median": float(np.median(base_ms)) if baseline else float("nan"),
        "baseline_ms_per_frame_max": float(np.max(base_ms)) if baseline else float("nan"),
        "speedup_vs_baseline": (float(np.mean(base_ms) / np.mean(ms)) if baseline
                                else float("nan")),
        "baseline_stage_ms_per_frame": base_split,
        "stage_ms_grouped": grouped,
        "stage_ratio_vs_baseline": ratios,
        "ground_variants_ms_per_frame": variants,
        "baseline_compile_s": baseline_compile_s if baseline else float("nan"),
        "baseline_programs": baseline_programs if baseline else 0,
        "reference_frames": n_ref,
        "reference_objects": ref_objects,
        "reference_ms_per_frame": reference_ms,
        "jax_ms_on_reference_frames": jax_ref_ms,
        "speedup": reference_ms / jax_ref_ms if n_ref else float("nan"),
        "reference_abs_count_diff": {
            k: int(sum(d[i] for d in diffs)) for i, k in enumerate(("measured", "obstacle", "self"))
        },
        "n_overflow": overflow,
        "n_occluded_points": int(sum(
            int(np.asarray(o.n_obstacle).sum() + np.asarray(o.n_self).sum()) for _, o in results
        )),
        "note": (f"timings are {TIMED} (ground + occlusion, as preprocessing runs it) and the "
                 "frozen f3bb188 baseline, alternated per repeat in one process; the NumPy "
                 f"reference ran on the first {n_ref} of {len(frames)} frames, speedup "
                 "compares the same frames"),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        for key, value in summary.items():
            print(f"{key:28s} {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
