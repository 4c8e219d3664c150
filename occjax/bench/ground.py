"""Ground-model benchmark: `python -m occjax.bench ground [--root DIR] [--synthetic DIR]`.

Measures, for the polar GP model and the RANSAC plane:
* on real KITTI (``training`` of ``--root``): the error of the ground height at each labelled box
  centre (non-DontCare objects within ``--max-range`` m) against the box bottom: MAE, bias, the
  largest error and the ``--worst`` largest ones (frame, index, type, distance, error);
* the ground-point F1 of ``ground_mask`` on the SemanticKITTI scan (unlabelled points excluded);
* the time per scan after compilation (median of ``--repeats`` runs per frame);

Every scan is zero-padded (masked) to a multiple of ``occjax.frame.SCAN_BUCKET`` points, as the
per-frame path pads it, so each model compiles once per padded size (KITTI: one), and the
masked rows change nothing in the fit.
* on synthetic scenes (``occjax.synthetic``), whose ground is known exactly: the error of the
  ground height at the centre of every polar-grid cell (the sector's centre direction at the bin
  centre, i.e. ``PolarGround.heights`` itself) within ``--max-range`` m against the exact terrain
  height: MAE and 95th percentile over all those cells, and over the cells that hold at least one
  lidar return of the ground (``seen``; the others lie behind buildings and objects, where the
  terrain is not observable); and the error at the labelled objects' box centres (the ground under
  objects, exact here). ``--synthetic DIR`` reads an existing dataset; by default
  ``--synthetic-frames`` frames (seed ``--synthetic-seed``) are generated into a temporary
  directory; ``--synthetic-frames 0`` skips this part.

Prints one JSON line per model and a short table of the worst boxes; ``--json`` also writes all of
it to a file.
"""

from __future__ import annotations

import argparse
import ast
import json
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from occjax import ground
from occjax.bench.roots import default_kitti_root
from occjax.config_fields import dataclass_from
from occjax.data.boxes import box_bottom_z, labels_to_boxes
from occjax.data.kitti import load_frame, read_velodyne
from occjax.data.objects import list_frames, pad_scan
from occjax.frame import SCAN_BUCKET

# SemanticKITTI classes that are ground.
GROUND_CLASSES = (40, 44, 48, 49, 60, 72)


def box_error_rows(root, frame_ids, fit_fn, max_range: float = 50.0) -> list[dict]:
    """Per labelled object in range: frame, index (in the label file, DontCare excluded), type,
    distance (m, horizontal, of the box centre) and signed error ground_height(box centre) - box
    bottom (m)."""
    rows = []
    for fid in frame_ids:
        frame = load_frame(root, fid)
        labels = [lab for lab in frame.labels if lab.type != "DontCare"]
        if not labels:
            continue
        boxes = labels_to_boxes(labels, frame.calib)
        dist = np.hypot(boxes[:, 0], boxes[:, 1])
        near = dist <= max_range
        if not near.any():
            continue
        model = fit_fn(frame.points)
        h = np.asarray(ground.ground_height(model, boxes[near, :2].astype(np.float32)))
        err = h - box_bottom_z(boxes[near])
        for i, e in zip(np.flatnonzero(near), err, strict=True):
            rows.append({"frame": fid, "index": int(i), "type": labels[i].type,
                         "distance": round(float(dist[i]), 2), "error": float(e)})
    return rows


def box_errors(root, frame_ids, fit_fn, max_range: float = 50.0) -> np.ndarray:
    """Signed errors ground_height(box centre) - box bottom (m) of all objects in range."""
    rows = box_error_rows(root, frame_ids, fit_fn, max_range)
    return np.array([r["error"] for r in rows], np.float64)


def box_summary(rows: list[dict], worst: int = 5) -> dict:
    """MAE, bias, largest absolute error and the ``worst`` rows (largest |error| first)."""
    err = np.array([r["error"] for r in rows], np.float64)
    if err.size == 0:
        return {"objects": 0, "mae": float("nan"), "bias": float("nan"), "max_abs": float("nan"),
                "worst": []}
    order = np.argsort(-np.abs(err), kind="stable")[:worst]
    return {
        "objects": int(err.size),
        "mae": float(np.abs(err).mean()),
        "bias": float(err.mean()),
        "max_abs": float(np.abs(err).max()),
        "worst": [rows[i] | {"error": round(rows[i]["error"], 4)} for i in order],
    }


def semantic_f1(scan: Path, label: Path, fit_fn, threshold: float) -> dict:
    """Ground-point precision / recall / F1 of ``ground_mask`` on one SemanticKITTI scan."""
    pts = read_velodyne(scan)
    cls = np.fromfile(label, dtype=np.uint32) & 0xFFFF
    model = fit_fn(pts)
    pred = np.asarray(ground.ground_mask(model, pts, threshold))
    keep = cls != 0
    truth = np.isin(cls, GROUND_CLASSES)
    tp = int((pred & truth & keep).sum())
    fp = int((pred & ~truth & keep).sum())
    fn = int((~pred & truth & keep).sum())
    prec, rec = tp / max(tp + fp, 1), tp / max(tp + fn, 1)
    return {"precision": prec, "recall": rec, "f1": 2 * prec * rec / max(prec + rec, 1e-12)}


def time_fit(root, frame_ids, fit_fn, repeats: int) -> float:
    """Median ms per scan of ``fit_fn`` (compiled beforehand) over frames x repeats."""
    times = []
    for fid in frame_ids:
        pts = load_frame(root, fid, labels=False).points
        jax.block_until_ready(fit_fn(pts))
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fit_fn(pts))
            times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times))


def cell_centres(config: ground.GroundConfig) -> tuple[np.ndarray, np.ndarray]:
    """(S, B, 2) f32 xy of the polar cells' centres (sector centre direction, bin centre range)
    and (S, B) their range, m."""
    edges = config.bin_edges().astype(np.float64)
    centres = 0.5 * (edges[1:] + edges[:-1])
    az = -np.pi + (np.arange(config.num_sectors) + 0.5) * (2 * np.pi / config.num_sectors)
    r, a = np.meshgrid(centres, az)
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=-1).astype(np.float32), r


def synthetic_errors(root, fit_fn, config: ground.GroundConfig, max_range: float = 50.0) -> dict:
    """Ground error against the exact terrain of a synthetic dataset (see the module docstring).

    Returns cells (all cells within max_range), seen (those with a ground return) and objects
    (labelled box centres within max_range): each n, mae, p95, max of |error| (m), and frames.
    """
    from occjax.synthetic import load_groundtruth

    root = Path(root)
    fids = sorted(p.stem for p in (root / "training" / "velodyne").glob("*.bin"))
    xy, rng = cell_centres(config)
    S, B = config.num_sectors, config.num_bins
    cells, seen, objs = [], [], []
    for fid in fids:
        pts = read_velodyne(root / "training" / "velodyne" / f"{fid}.bin")
        gt = load_groundtruth(root, fid)
        model = fit_fn(pts)
        err = np.asarray(ground.ground_height(model, xy), np.float64) - gt.ground_height(
            xy[..., 0].astype(np.float64), xy[..., 1].astype(np.float64)
        )
        cell, _, _, ok = (np.asarray(a) for a in ground._cells(pts, None, config))
        is_ground = ok & (np.asarray(gt["point_object"]) == -1)
        hit = np.zeros(S * B + 1, bool)
        hit[cell[is_ground]] = True
        inside = rng <= max_range
        cells.append(err[inside])
        seen.append(err[inside & hit[: S * B].reshape(S, B)])
        box = np.asarray(gt["object_box"])[np.asarray(gt["object_labelled"], bool)]
        box = box[np.hypot(box[:, 0], box[:, 1]) <= max_range]
        if len(box):
            h = np.asarray(ground.ground_height(model, box[:, :2].astype(np.float32)), np.float64)
            objs.append(h - gt.ground_height(box[:, 0], box[:, 1]))

    def stats(parts):
        e = np.abs(np.concatenate(parts)) if parts else np.zeros(0)
        if e.size == 0:
            return {"n": 0, "mae": float("nan"), "p95": float("nan"), "max": float("nan")}
        return {"n": int(e.size), "mae": float(e.mean()), "p95": float(np.percentile(e, 95)),
                "max": float(e.max())}

    return {"frames": len(fids), "cells": stats(cells), "seen": stats(seen), "objects": stats(objs)}


def padded(fit):
    """``fit(points, mask)`` -> ``fn(points)`` that pads the scan as the per-frame path does
    (``pad_scan(points, SCAN_BUCKET)``): one compiled program per padded size."""

    def fn(points):
        scan = pad_scan(points, SCAN_BUCKET)
        return fit(scan.points, scan.mask)

    return fn


def _print_worst(name: str, summary: dict) -> None:
    print(f"{name}: box bottoms MAE {summary['mae']:.4f} m, bias {summary['bias']:+.4f} m, "
          f"max {summary['max_abs']:.3f} m over {summary['objects']} objects; worst:")
    for w in summary["worst"]:
        print(f"  {w['frame']} #{w['index']:<2d} {w['type']:<10s} {w['distance']:5.1f} m "
              f"{w['error']:+.3f} m")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m occjax.bench ground", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--root", default=None, help="KITTI root (default: ../shared/kitti, $KITTI_ROOT)"
    )
    ap.add_argument("--max-range", type=float, default=50.0)
    ap.add_argument("--threshold", type=float, default=None, help="ground_mask threshold, m")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--time-frames", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--worst", type=int, default=5, help="worst boxes listed")
    ap.add_argument("--synthetic", default=None,
                    help="synthetic dataset to read (default: generate --synthetic-frames)")
    ap.add_argument("--synthetic-frames", type=int, default=4,
                    help="synthetic frames generated into a temporary directory (0: skip)")
    ap.add_argument("--synthetic-seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a GroundConfig field, repeatable (e.g. --set fuse_above_scale=1.0)")
    args = ap.parse_args(argv)
    try:
        overrides = {k.strip(): ast.literal_eval(v.strip())
                     for k, _, v in (item.partition("=") for item in args.set)}
    except (ValueError, SyntaxError) as err:
        ap.error(f"--set {args.set}: FIELD=VALUE with a Python literal value ({err})")

    root = default_kitti_root(args.root)
    if root is None:
        print("no KITTI root found (use --root or $KITTI_ROOT)")
        return 2
    root = Path(root)
    config = dataclass_from(ground.GroundConfig, overrides, "--set")
    threshold = ground.DEFAULT_MASK_THRESHOLD if args.threshold is None else args.threshold
    key = jax.random.key(args.seed)
    fits = {
        "gp": padded(lambda p, m: ground.fit_ground(p, m, config)),
        "plane": padded(lambda p, m: ground.fit_ground_plane(p, m, key, config)),
    }
    frames = list_frames(root, "training")
    results: dict = {"root": str(root), "frames": len(frames), "threshold": threshold,
                     "max_range": args.max_range, "ground_overrides": overrides}

    with tempfile.TemporaryDirectory(prefix="occjax-ground-bench-") as tmp:
        syn_root = None
        if args.synthetic is not None:
            syn_root = Path(args.synthetic)
        elif args.synthetic_frames > 0:
            from occjax.synthetic import generate_dataset

            syn_root = generate_dataset(
                Path(tmp) / "synthetic", args.synthetic_frames, args.synthetic_seed,
                progress=False, workers=1,
            )
        if syn_root is not None:
            results["synthetic"] = (
                {"root": str(syn_root)} if args.synthetic is not None
                else {"generated_frames": args.synthetic_frames, "seed": args.synthetic_seed}
            )

        worst = {}
        for name, fn in fits.items():
            rows = box_error_rows(root, frames, fn, args.max_range)
            summary = box_summary(rows, args.worst)
            res = {k: summary[k] for k in ("objects", "mae", "bias", "max_abs")}
            res["ms_per_scan"] = time_fit(root, frames[: args.time_frames], fn, args.repeats)
            sk = root / "semantickitti" / "sequences" / "00"
            scan, lab = sk / "velodyne" / "000000.bin", sk / "labels" / "000000.label"
            if scan.is_file() and lab.is_file():
                res.update(semantic_f1(scan, lab, fn, threshold))
            if syn_root is not None:
                res["synthetic"] = synthetic_errors(syn_root, fn, config, args.max_range)
            print(name, json.dumps(res))
            res["worst"] = summary["worst"]
            worst[name] = summary
            results[name] = res
    for name, summary in worst.items():
        _print_worst(name, summary)
    if args.json:
        from occjax.files import atomic_write_json

        atomic_write_json(args.json, results)
    return 0
