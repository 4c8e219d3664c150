"""Benchmark: ground + occlusion of every labelled object of real scans, against NumPy.

``python -m occjax.bench occlusion [--kitti ROOT] [--json] [--frames N] [--reference-frames R]``

For each of the first N frames of ROOT (default ``../shared/kitti`` beside the repository where
present, else a synthetic dataset from ``occjax.data.synthetic.generate_dataset``): the JAX path
(``fit_ground`` + ``occlude_scan`` of all non-DontCare boxes, compiled beforehand, scans padded
to shared shapes) is timed per frame (median of ``--repeats``); the literal NumPy reference of
the paper's procedure (march every point of the scan k = 1, 2, ... until below the ground or past
max_range, keep the steps inside each box; the ground from the same fitted model) runs on the
first R frames (it takes seconds per frame) and its counts are compared with the JAX ones.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from occjax.data.dataset import frame_objects, list_frames, pad_scan
from occjax.data.kitti import load_frame
from occjax.ground import PolarGround
from occjax.inspect import fit_frame_ground, occlude_frame
from occjax.occlusion import OcclusionConfig

REPO = Path(__file__).resolve().parents[2]


# --------------------------------------------------------------------------- NumPy reference


def reference_ground_height(model, xy: np.ndarray) -> np.ndarray:
    """Ground height of a PolarGround / PlaneGround at xy (..., 2), float64 NumPy."""
    if not isinstance(model, PolarGround):
        c = np.asarray(model.coef, np.float64)
        return c[0] * xy[..., 0] + c[1] * xy[..., 1] + c[2]
    h = np.asarray(model.heights, np.float64)
    centres = np.asarray(model.bin_centres, np.float64)
    sectors = h.shape[0]
    r = np.hypot(xy[..., 0], xy[..., 1])
    u = (np.arctan2(xy[..., 1], xy[..., 0]) + np.pi) * (sectors / (2 * np.pi)) - 0.5
    f = np.floor(u)
    w = u - f
    s0 = np.mod(f.astype(np.int64), sectors)
    s1 = np.mod(s0 + 1, sectors)
    b0 = np.clip(np.searchsorted(centres, r, side="right") - 1, 0, len(centres) - 2)
    t = np.clip((r - centres[b0]) / (centres[b0 + 1] - centres[b0]), 0.0, 1.0)
    return (1 - w) * ((1 - t) * h[s0, b0] + t * h[s0, b0 + 1]) + w * (
        (1 - t) * h[s1, b0] + t * h[s1, b0 + 1]
    )


def _in_boxes(q: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    rel = q[None, :, :] - boxes[:, None, :3]
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    u = c * rel[..., 0] + s * rel[..., 1]
    v = -s * rel[..., 0] + c * rel[..., 1]
    return ((np.abs(u) <= boxes[:, 3, None] / 2 + margin)
            & (np.abs(v) <= boxes[:, 4, None] / 2 + margin)
            & (np.abs(rel[..., 2]) <= boxes[:, 5, None] / 2 + margin))


def reference_counts(points: np.ndarray, boxes: np.ndarray, ground,
                     config: OcclusionConfig | None = None) -> np.ndarray:
    """(M, 3) measured, obstacle-occluded and self-occluded counts by marching every ray.

    A ray self-occludes where its point lies in the box grown by ``config.self_margin``."""
    config = OcclusionConfig() if config is None else config
    p = np.asarray(points, np.float64)[:, :3]
    boxes = np.asarray(boxes, np.float64)
    dist = np.linalg.norm(p, axis=1)
    inside0 = _in_boxes(p, boxes, config.self_margin)  # rays that self-occlude
    counts = np.zeros((len(boxes), 3), np.int64)
    counts[:, 0] = _in_boxes(p, boxes).sum(axis=1)
    alive = np.nonzero(dist >= config.min_point_distance)[0]
    k = 1
    while len(alive):
        t = dist[alive] + k * config.step
        q = p[alive] * (t / dist[alive])[:, None]
        ok = (q[:, 2] >= reference_ground_height(ground, q[:, :2])) & (t <= config.max_range)
        alive, q = alive[ok], q[ok]
        hit = _in_boxes(q, boxes)
        for m in range(len(boxes)):
            own = inside0[m, alive[hit[m]]]
            counts[m, 1] += int((~own).sum())
            counts[m, 2] += int(own.sum())
        k += 1
    return counts


# --------------------------------------------------------------------------- benchmark


def default_root() -> Path:
    shared = REPO.parent / "shared" / "kitti"
    if (shared / "training" / "velodyne").is_dir():
        return shared
    try:
        from occjax.data.synthetic import generate_dataset
    except ImportError as err:  # pragma: no cover - depends on the checkout
        raise SystemExit(
            f"no ../shared/kitti and no synthetic generator ({err}); pass --kitti ROOT"
        ) from err
    out = Path(tempfile.gettempdir()) / "occjax_bench_synthetic"
    return Path(generate_dataset(out, 8, seed=0, progress=False))


def _jax_frame(points, boxes, config):
    """(ground, OccludedObject, seconds in padding + transfer + ground fit, in the occlusion).

    The scan is padded and put on the device once for both (``pad_scan``)."""
    t0 = time.perf_counter()
    scan = pad_scan(points)
    ground = jax.block_until_ready(fit_frame_ground(scan))
    t1 = time.perf_counter()
    out = jax.block_until_ready(occlude_frame(scan, boxes, ground, config))
    return ground, out, t1 - t0, time.perf_counter() - t1


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m occjax.bench occlusion")
    parser.add_argument("--kitti", type=Path, default=None, help="KITTI object root")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--frames", type=int, default=20, help="frames to time (first N)")
    parser.add_argument("--reference-frames", type=int, default=None,
                        help="frames (first R) the NumPy reference runs on (default: all; "
                             "about 1.2 s per frame)")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    root = args.kitti if args.kitti is not None else default_root()
    config = OcclusionConfig()
    frames = []
    for frame_id in list_frames(root)[: args.frames]:
        frame = load_frame(root, frame_id)
        objs = frame_objects(frame)
        if objs:
            frames.append((frame_id, frame.points, np.array([o.box for o in objs], np.float32)))
    if not frames:
        raise SystemExit(f"no labelled frames under {root}")

    t0 = time.perf_counter()
    for _, points, boxes in frames:  # compile every shape first
        _jax_frame(points, boxes, config)
    compile_s = time.perf_counter() - t0

    ms, ground_ms, occ_ms, results = [], [], [], []
    for _, points, boxes in frames:
        times = []
        for _ in range(args.repeats):
            ground, out, t_ground, t_occ = _jax_frame(points, boxes, config)
            times.append((t_ground + t_occ, t_ground, t_occ))
        med = 1000 * np.median(np.array(times), axis=0)
        ms.append(float(med[0]))
        ground_ms.append(float(med[1]))
        occ_ms.append(float(med[2]))
        results.append((ground, jax.device_get(out)))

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
        "ground_ms_per_frame": float(np.mean(ground_ms)),
        "occlusion_ms_per_frame": float(np.mean(occ_ms)),
        "compile_s": compile_s,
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
        "note": (f"timings include ground fitting; the NumPy reference ran on the first {n_ref} "
                 f"of {len(frames)} frames, speedup compares the same frames"),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        for key, value in summary.items():
            print(f"{key:28s} {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
