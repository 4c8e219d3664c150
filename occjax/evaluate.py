"""Judge a trained run on a KITTI-format folder: every object classified, then the metrics.

``python -m occjax.evaluate WORKDIR KITTI_ROOT [--split training] [--frames ID ...]
[--labels DIR] [--json] [--plot DIR] [--write-labels DIR] [--batch-size N] [--cache DIR]``

The run (``WORKDIR``: config.json and the best checkpoint) is loaded once; every frame (all
frames of ``KITTI_ROOT/<split>`` with a label file, or the ``--frames`` named) goes through the
run's own per-frame processing (``occjax.frame.process_frame`` with
``occjax.datasets.frame_settings`` of the run's config: ground, occlusion, sampling) and the
objects of all frames are classified in batches of ``--batch-size`` (``predict.classify``).

Boxes and ground truth: the frame's ``label_2`` file, or with ``--labels DIR`` the file
``DIR/<frame id>.txt`` (KITTI label format, e.g. a detector's output; required for the
unlabelled ``testing`` split). A label's type is the object's true class
(``occjax.data.classes.class_index`` for the run's class count and ``data.person_sitting``);
types without a class (a dropped ``Person_sitting``) and objects with fewer measured points than
the run's ``data.min_points`` (training leaves those out of its test split too) are predicted
but left out of the metrics (``in_metrics`` false). DontCare boxes are not objects.

Output: a summary table (overall and mean-class accuracy, per class with counts, per KITTI
occlusion level, per distance band 0-20 / 20-40 / 40+ m from the sensor in the ground plane,
the confusion matrix). Classes without an object in the folder are left out of the mean-class
accuracy and listed as absent. ``--json`` prints one JSON line per object (frame, index, type,
truth, kitti_occluded, distance, n_points, n_occluded, in_metrics, predicted, probability,
probs) and as the LAST line the summary (objects, overall, mean_class, per_class {name: {n,
acc}}, per_occlusion, per_distance {band: {n, overall, mean_class}}, confusion (rows: true
class), classes, absent_classes, ci95 {overall: [lo, hi], mean_class: [lo, hi]: 95 % intervals
of a bootstrap resampling frames, ``occjax.bootstrap``}, data, predictions, and counts of what
was left out: the metrics record of ``occjax.metrics.metrics_record``).

``--plot DIR`` writes ``confusion_matrix.png`` and ``per_class_accuracy.png`` there (as
``make exp`` does). ``--write-labels DIR`` writes each frame's label file to ``DIR/<id>.txt``:
every non-DontCare line with the predicted class as its type and the predicted probability as a
16th (score) column, the other fields copied from the input label (written with the devkit's
2 decimals), DontCare lines unchanged. With 5 classes the ``Vehicle`` class has no KITTI type:
an object predicted ``Vehicle`` keeps its input type when that is Car, Van or Truck (the model
does not tell those apart) and is written ``Car`` otherwise. ``--cache DIR`` reads and fills the
preprocessing cache there (``occjax.preprocess``; frames with their own labels only).

``--box-noise CENTRE_M,SIZE_FRAC,YAW_DEG`` (e.g. ``0.2,0.1,5``) perturbs every box before the
per-frame processing, as a detector's boxes would be (``occjax.data.boxes.perturb_frame``:
Gaussian errors with these standard deviations, seeded by ``--box-noise-seed`` and the frame):
the object's points are those inside the perturbed box, and every input is computed from it.
The summary records the noise (``box_noise``); without the flag the boxes are the labels'.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
from collections.abc import Sequence
from contextlib import closing
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from occjax import cli, metrics, predict, preprocess
from occjax.data.boxes import BoxNoise, parse_box_noise, perturb_frame
from occjax.data.classes import IGNORED, class_index
from occjax.data.kitti import (
    KittiFormatError,
    ObjectLabel,
    frame_paths,
    read_labels,
    write_labels,
)
from occjax.data.objects import list_frames
from occjax.datasets import frame_settings
from occjax.files import check_writable_folder
from occjax.frame import process_frame

# Bumped when the evaluation's results change for the same run and data (the sweep's cache).
EVAL_VERSION = 2
DISTANCE_BANDS = metrics.DISTANCE_BANDS
VEHICLE_TYPES = ("Car", "Van", "Truck")
# objects classified at a time (a multiple of the batch size), so that a whole dataset's
# samples are never held at once
CHUNK_BATCHES = 8
_KEEP = ("type", "occluded", "index", "box", "n_points", "n_obstacle", "n_self", "overflow")


# ------------------------------------------------------------------------------------ frames


def label_file(root, split: str, frame_id: str, labels_dir=None) -> Path:
    """The label file giving a frame's boxes: ``labels_dir/<id>.txt`` or its own label_2."""
    if labels_dir is not None:
        return Path(labels_dir) / f"{frame_id}.txt"
    return frame_paths(root, split, frame_id)["label"]


def labelled_frames(root, split: str = "training", labels_dir=None) -> tuple[str, ...]:
    """The frames of ``root/split`` (velodyne scans) that have a label file."""
    return tuple(f for f in list_frames(root, split)
                 if label_file(root, split, f, labels_dir).is_file())


def folder_fingerprint(root, split: str, frame_ids: Sequence[str], labels_dir=None) -> str:
    """16 hex digits over the size and modification time of each frame's scan, calibration and
    label file (cheap: no file is read), to tell a changed folder from the one evaluated."""
    h = hashlib.sha256()
    for fid in frame_ids:
        paths = frame_paths(root, split, fid)
        for path in (paths["velodyne"], paths["calib"], label_file(root, split, fid, labels_dir)):
            st = Path(path).stat()
            h.update(f"{path}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def _frame_ids(root, split: str, frame_ids, labels_dir) -> list[str]:
    if labels_dir is not None and not Path(labels_dir).is_dir():
        raise FileNotFoundError(f"{labels_dir}: labels folder not found")
    if labels_dir is None and split != "training":
        raise ValueError(f"split {split!r} has no labels: pass --labels DIR (a folder of KITTI "
                         "label files <frame id>.txt, e.g. a detector's output)")
    if frame_ids is None:
        ids = list(labelled_frames(root, split, labels_dir))
        where = labels_dir if labels_dir is not None else Path(root) / split / "label_2"
        if not ids:
            raise ValueError(f"no frame of {Path(root) / split} has a label file in {where}")
        return ids
    ids = list(dict.fromkeys(f"{int(f):06d}" for f in frame_ids))
    if not ids:
        raise ValueError("no frames given")
    for fid in ids:  # before any work: a missing file names itself
        for path, what in ((frame_paths(root, split, fid)["velodyne"], "velodyne scan"),
                           (label_file(root, split, fid, labels_dir), "label file")):
            if not path.is_file():
                raise KittiFormatError(path, f"{what} not found")
    return ids


# -------------------------------------------------------------------------------- evaluation


def evaluate_folder(trained: predict.Trained, root, frame_ids: Sequence[str] | None = None,
                    split: str = "training", labels_dir=None, batch_size: int = 128, *,
                    cache_dir=None, progress: bool = False, box_noise: BoxNoise | None = None,
                    box_noise_seed: int = 0) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Every object of the frames classified by ``trained`` (see the module docstring).

    Args:
      trained: ``predict.load_trained(workdir)``.
      root: KITTI object root; frame_ids: frames of ``root/split`` (None: all with labels).
      labels_dir: folder of ``<id>.txt`` label files used instead of the frames' own.
      cache_dir: read / fill the preprocessing cache there (``occjax.preprocess``; the same
        arrays as ``process_frame``); only without ``labels_dir``.
      box_noise: every box perturbed first (``perturb_frame`` with ``box_noise_seed``); not
        with ``cache_dir`` (the cache holds the exact boxes' arrays).
    Returns:
      (rows, summary): one dict per object in frame then label order, and :func:`summarise_objects`.
    """
    config = trained.config
    num_classes, person_sitting = int(config.data.num_classes), str(config.data.person_sitting)
    min_points = int(config.data.min_points)
    if int(batch_size) < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    ids = _frame_ids(root, split, frame_ids, labels_dir)
    noisy = box_noise is not None and not box_noise.is_zero
    if noisy and cache_dir is not None:
        raise ValueError("the preprocessing cache holds the exact boxes: leave out the cache "
                         "with box noise")
    settings = frame_settings(config)
    folder = (preprocess.cache_folder(root, split, settings, cache_dir)
              if cache_dir is not None and labels_dir is None else None)
    keep = (*_KEEP, f"points_{trained.mode.sample}", f"mask_{trained.mode.sample}")
    rows: list[dict[str, Any]] = []
    pending: list[tuple[str, dict[str, np.ndarray]]] = []

    def flush():
        if not pending:
            return
        arrays = {k: np.concatenate([a[k] for _, a in pending]) for k in keep}
        frames = [fid for fid, a in pending for _ in range(len(a["index"]))]
        probs = predict.classify(trained, arrays, batch_size)
        found = predict.prediction_rows(trained, arrays, probs)
        for j, (fid, r) in enumerate(zip(frames, found, strict=True)):
            box = arrays["box"][j]
            class_id = class_index(r["type"], num_classes, person_sitting)
            truth = None if class_id == IGNORED else trained.names[class_id]
            rows.append({
                "frame": fid,
                "index": r["index"],
                "type": r["type"],
                "truth": truth,
                "kitti_occluded": int(arrays["occluded"][j]),
                "distance": round(float(np.hypot(box[0], box[1])), 3),
                "n_points": r["n_points"],
                "n_occluded": r["n_occluded"],
                "n_overflow": r["n_overflow"],
                "in_metrics": truth is not None and r["n_points"] >= min_points,
                "predicted": r["class"],
                "probability": r["probability"],
                "probs": r["probs"],
            })
        pending.clear()

    queued = 0
    # with a cache, each frame's files are read while the one before is computed (closed on
    # leaving, an error included: the read under way is waited for)
    frames = (preprocess.read_ahead(folder, root, split, ids) if folder is not None
              else ((fid, None) for fid in ids))
    with closing(frames):
        for fid, files in tqdm(frames, total=len(ids), desc="evaluate", unit="frame",
                               disable=not progress):
            if folder is not None:
                arrays, _ = preprocess.cached_frame(folder, root, split, fid, settings, files)
            else:
                labels = None if labels_dir is None else label_file(root, split, fid, labels_dir)
                frame = predict.frame_with_labels(root, fid, split, labels)
                if noisy:
                    frame = perturb_frame(frame, box_noise, box_noise_seed)
                arrays = process_frame(frame, settings)
            if len(arrays["index"]):
                pending.append((fid, {k: arrays[k] for k in keep}))
                queued += len(arrays["index"])
            if queued >= CHUNK_BATCHES * int(batch_size):
                flush()
                queued = 0
    flush()
    box_record = {**box_noise._asdict(), "seed": int(box_noise_seed)} if noisy else None
    summary = summarise_objects(rows, trained.names, data={
        "source": "kitti", "root": str(root), "split": split,
        "labels": None if labels_dir is None else str(labels_dir),
        **({"box_noise": box_record} if noisy else {})})
    summary.update(frames=len(ids), root=str(root), split=split,
                   labels=None if labels_dir is None else str(labels_dir),
                   input=str(config.input), model=str(config.model.name),
                   num_classes=num_classes, min_points=min_points,
                   config=config.get("config_name"),
                   box_noise=box_record)
    return rows, summary


def summarise_objects(rows: Sequence[dict[str, Any]], names: Sequence[str], data: Any = None
              ) -> dict[str, Any]:
    """The metrics record (``occjax.metrics.metrics_record``: overall, mean_class, per_class,
    per_occlusion, per_distance, confusion, ci95, predictions, ...) of the rows with
    ``in_metrics``, plus what was left out: predicted (all objects), ignored (types without a
    class), too_few_points (fewer measured points than data.min_points), overflow {objects,
    points} (points beyond the occlusion capacities, dropped). JSON-ready (NaN -> None).
    """
    names = list(names)
    used = [r for r in rows if r["in_metrics"]]
    summary = metrics.metrics_record(
        np.array([names.index(r["truth"]) for r in used], np.int64),
        np.array([names.index(r["predicted"]) for r in used], np.int64),
        names,
        np.array([r["frame"] for r in used], dtype=str),
        np.array([r["index"] for r in used], np.int64),
        occluded=np.array([r["kitti_occluded"] for r in used], np.int64),
        distance=np.array([r["distance"] for r in used], np.float64),
        data=data,
    )
    summary.update({
        "predicted": len(rows),
        "ignored": sum(r["truth"] is None for r in rows),
        "too_few_points": sum(r["truth"] is not None and not r["in_metrics"] for r in rows),
        # points (measured or occluded) beyond the run's occlusion capacities, dropped
        "overflow": {"objects": sum(r.get("n_overflow", 0) > 0 for r in rows),
                     "points": sum(r.get("n_overflow", 0) for r in rows)},
    })
    return summary


# ------------------------------------------------------------------------------ label files


def kitti_type(predicted: str, original: str) -> str:
    """The KITTI type written for a predicted class: the class itself (the 7 classes are KITTI
    types); for 5 classes' ``Vehicle`` the input type when it is Car, Van or Truck, else Car."""
    if predicted != "Vehicle":
        return predicted
    return original if original in VEHICLE_TYPES else "Car"


def predicted_labels(labels: Sequence[ObjectLabel], rows: Sequence[dict[str, Any]]
                     ) -> list[ObjectLabel]:
    """A frame's labels with each non-DontCare object's predicted type and probability as its
    score (``rows``: that frame's rows; ``index`` counts the non-DontCare labels)."""
    by_index = {r["index"]: r for r in rows}
    out, i = [], 0
    for label in labels:
        if label.type == "DontCare":
            out.append(label)
            continue
        r = by_index.get(i)
        if r is None:
            raise ValueError(f"no prediction for object {i} ({label.type}) of frame "
                             f"{rows[0]['frame'] if rows else '?'}")
        out.append(dataclasses.replace(label, type=kitti_type(r["predicted"], label.type),
                                       score=float(r["probability"])))
        i += 1
    return out


def check_output_folder(out_dir, root, split: str, labels_dir=None) -> None:
    """ValueError when ``out_dir`` is the folder the labels are read from (never overwritten)."""
    source = Path(labels_dir) if labels_dir is not None else Path(root) / split / "label_2"
    if Path(out_dir).resolve() == source.resolve():
        raise ValueError(f"--write-labels {out_dir} is the folder the labels are read from; "
                         "choose another folder")


def write_predicted_labels(out_dir, root, split: str, frame_ids: Sequence[str],
                           rows: Sequence[dict[str, Any]], labels_dir=None) -> list[Path]:
    """``out_dir/<id>.txt`` for every frame: :func:`predicted_labels` of its label file."""
    check_output_folder(out_dir, root, split, labels_dir)
    by_frame: dict[str, list[dict]] = {}
    for r in rows:
        by_frame.setdefault(r["frame"], []).append(r)
    out = []
    for fid in frame_ids:
        labels = read_labels(label_file(root, split, fid, labels_dir))
        path = Path(out_dir) / f"{fid}.txt"
        write_labels(path, predicted_labels(labels, by_frame.get(fid, [])))
        out.append(path)
    return out


# ----------------------------------------------------------------------------------- output


def _interval(summary: dict[str, Any], key: str) -> str:
    lo, hi = (summary.get("ci95") or {}).get(key) or (None, None)
    return "" if lo is None else f"  (95 % CI {lo:.3f}-{hi:.3f}, frames resampled)"


def format_summary(summary: dict[str, Any], workdir="") -> str:
    """The summary as text tables."""
    f = metrics.fmt
    names = summary["classes"]
    where = Path(summary["root"]) / summary["split"]
    labels = f" with labels from {summary['labels']}" if summary.get("labels") else ""
    if summary.get("box_noise"):
        labels += " and boxes perturbed by {centre_m:g} m / {size_frac:g} / {yaw_deg:g} deg " \
            "(seed {seed})".format(**summary["box_noise"])
    lines = [
        f"== {workdir or summary.get('config') or 'run'} ({summary['config']}, input "
        f"{summary['input']}, {summary['model']}, {summary['num_classes']} classes) on {where}"
        f"{labels}: {summary['frames']} frames",
        f"objects: {summary['predicted']} predicted, {summary['objects']} in the metrics "
        f"({summary['ignored']} of a type without a class, {summary['too_few_points']} with "
        f"fewer than data.min_points={summary['min_points']} measured points)",
        *([f"warning: {summary['overflow']['points']} points beyond the run's occlusion "
             f"capacities dropped in {summary['overflow']['objects']} objects (raise "
             "config.occlusion.max_*)"] if summary.get("overflow", {}).get("points") else []),
        f"overall accuracy     {f(summary['overall'])}{_interval(summary, 'overall')}",
        f"mean class accuracy  {f(summary['mean_class'])}{_interval(summary, 'mean_class')}"
        + (f"  (absent classes left out: {', '.join(summary['absent_classes'])})"
           if summary["absent_classes"] else ""),
        "",
        f"{'class':12s} {'count':>6s} {'acc':>6s}",
    ]
    for n in names:
        v = summary["per_class"][n]
        lines.append(f"{n:12s} {v['n']:6d} {f(v['acc']):>6s}")
    for title, table in (("occlusion", summary["per_occlusion"]),
                         ("distance m", summary["per_distance"])):
        lines += ["", f"{title:12s} {'count':>6s} {'acc':>6s} {'mean-cls':>8s}"]
        for key, v in table.items():
            lines.append(f"{key:12s} {v['n']:6d} {f(v['overall']):>6s} "
                         f"{f(v['mean_class']):>8s}")
    width = max(6, *(len(n) + 1 for n in names))
    lines += ["", "confusion (rows: true class, columns: predicted)",
              " " * 12 + "".join(f"{n[:width - 1]:>{width}s}" for n in names)]
    for n, row in zip(names, summary["confusion"], strict=True):
        lines.append(f"{n:12s}" + "".join(f"{v:{width}d}" for v in row))
    return "\n".join(lines)


def plot_summary(summary: dict[str, Any], out_dir, title: str) -> list[Path]:
    """confusion_matrix.png and per_class_accuracy.png under ``out_dir`` (occjax.plots)."""
    from occjax import plots

    names = summary["classes"]
    out = Path(out_dir)
    return [
        plots.plot_confusion(np.array(summary["confusion"]), names, out / "confusion_matrix.png",
                             title=title),
        plots.plot_per_class_accuracy({title: {n: v["acc"] for n, v in
                                               summary["per_class"].items()}},
                                      names, out / "per_class_accuracy.png"),
    ]


@cli.entry_point
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m occjax.evaluate", description=__doc__.split("\n")[0],
        epilog="With 5 classes, --write-labels writes Vehicle as the input label's type when "
        "that is Car, Van or Truck, else as Car.")
    parser.add_argument("workdir", help="a training workdir (config.json, checkpoints/)")
    parser.add_argument("root", help="KITTI object root (<split>/velodyne, calib, label_2)")
    parser.add_argument("--split", default="training", help="training (default) or testing")
    parser.add_argument("--frames", nargs="+", default=None, metavar="ID",
                        help="frame ids (default: every frame with a label file)")
    parser.add_argument("--labels", default=None, metavar="DIR",
                        help="boxes and types from DIR/<id>.txt (KITTI label format, e.g. a "
                        "detector's output) instead of label_2; required for --split testing")
    parser.add_argument("--json", action="store_true",
                        help="one JSON line per object, the summary as the last line")
    parser.add_argument("--plot", default=None, metavar="DIR",
                        help="write confusion_matrix.png and per_class_accuracy.png here")
    parser.add_argument("--write-labels", default=None, metavar="DIR",
                        help="write the label files with the predicted types and a score column")
    parser.add_argument("--batch-size", type=int, default=128, metavar="N",
                        help="objects per classifier batch (default 128)")
    parser.add_argument("--cache", default=None, metavar="DIR",
                        help="read / fill the preprocessing cache under DIR (e.g. "
                        "data/preprocessed; not with --labels)")
    parser.add_argument("--box-noise", default=None, metavar="C,S,Y",
                        help="perturb every box first: Gaussian centre (m per axis), relative "
                        "size and yaw (degrees) errors, e.g. 0.2,0.1,5 (not with --cache)")
    parser.add_argument("--box-noise-seed", type=int, default=0, metavar="N",
                        help="seed of the box noise (default 0; with the frame number)")
    args = parser.parse_args(argv)
    try:
        box_noise = None if args.box_noise is None else parse_box_noise(args.box_noise)
    except ValueError as err:
        parser.error(f"--box-noise: {err}")
    if box_noise is not None and not box_noise.is_zero and args.cache is not None:
        parser.error("--cache holds the exact boxes; leave it out with --box-noise")
    if args.batch_size < 1:
        parser.error(f"--batch-size must be >= 1, got {args.batch_size}")
    try:
        frames = None if args.frames is None else [f"{int(f):06d}" for f in args.frames]
    except ValueError:
        parser.error(f"--frames takes frame numbers, got {' '.join(args.frames)}")
    if args.cache is not None and args.labels is not None:
        parser.error("--cache holds the frames' own labels only; leave it out with --labels")
    # the folder first (cheap), then the model
    ids = _frame_ids(args.root, args.split, frames, args.labels)
    for folder in (args.write_labels, args.plot):
        if folder is not None:
            check_writable_folder(folder)
    if args.write_labels is not None:
        check_output_folder(args.write_labels, args.root, args.split, args.labels)
    trained = predict.load_trained(args.workdir)
    from occjax import train

    train.enable_compile_cache(trained.config)
    rows, summary = evaluate_folder(trained, args.root, ids, args.split, args.labels,
                                    args.batch_size, cache_dir=args.cache,
                                    progress=not args.json, box_noise=box_noise,
                                    box_noise_seed=args.box_noise_seed)
    summary["workdir"] = str(args.workdir)
    if args.write_labels is not None:
        write_predicted_labels(args.write_labels, args.root, args.split, ids, rows,
                               args.labels)
    if args.plot is not None:
        title = (f"{summary['config'] or 'run'} on {Path(args.root).name}/{args.split} "
                 f"({summary['objects']} objects)")
        plot_summary(summary, args.plot, title)
    if args.json:
        for r in rows:
            print(json.dumps(metrics.nan_to_none(r)))
        print(json.dumps(summary))
    else:
        print(format_summary(summary, args.workdir))
    return 0


if __name__ == "__main__":
    cli.run(main)
