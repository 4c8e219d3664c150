"""Classify the objects of one frame with a trained workdir's best checkpoint.

``python -m occjax.predict WORKDIR KITTI_ROOT FRAME_ID [--split training] [--labels FILE]``

The boxes come from the frame's ``label_2`` file, or from ``--labels FILE`` (KITTI label format,
e.g. a detector's output; needed for ``--split testing``, which has no labels). Each object goes
through the run's own preprocessing (ground, occlusion, sampling; settings from
``WORKDIR/config.json``) and the best checkpoint's model. Prints one line per object: its index,
KITTI type (from the label file), measured / occluded point counts, predicted class and its
probability, and the runner-up.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from occjax import cli, input_pipeline, metrics, train
from occjax import config as config_lib
from occjax.checkpoints import Checkpoints
from occjax.data.kitti import Frame, load_frame, read_labels
from occjax.datasets import frame_settings
from occjax.frame import process_frame
from occjax.xla_cpu import jit


class Trained(NamedTuple):
    """A trained run ready to classify: its config, jitted eval step, best state, input mode."""

    config: Any
    eval_fn: Any
    state: Any
    mode: input_pipeline.InputMode
    names: tuple[str, ...]


def load_trained(workdir: str | Path) -> Trained:
    """The best checkpoint of a training workdir (single device), checked against its config:
    a checkpoint that does not fit the model the config builds raises CheckpointMismatch
    naming the arrays."""
    workdir = Path(workdir)
    path = workdir / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: not a training workdir")
    try:
        config = config_lib.from_json_dict(json.loads(path.read_text()))
        config_lib.validate_config(config)
    except (json.JSONDecodeError, config_lib.ConfigError) as err:
        raise config_lib.ConfigError(f"{path}: {err}") from err
    model_def, params, stats = train.build_model(config, jax.random.key(0))
    tx, _ = train.make_optimizer(config.train)
    like = train.init_state(params, stats, tx)
    if not (workdir / "checkpoints").is_dir():
        raise FileNotFoundError(f"{workdir}/checkpoints not found: the run saved no epoch yet")
    ckpt = Checkpoints(workdir, read_only=True)
    try:
        restored = ckpt.restore(ckpt.best_epoch(), like)
    finally:
        ckpt.close()
    if restored is None:
        raise FileNotFoundError(f"{workdir}/checkpoints has no checkpoint")
    eval_fn = jit(train.make_eval_step(model_def))
    return Trained(config, eval_fn, restored[0], input_pipeline.input_mode(config.input),
                   metrics.run_class_names(int(config.data.num_classes)))


def frame_with_labels(root, frame_id: str, split: str, labels_file=None) -> Frame:
    """A frame with its own labels, or with ``labels_file``'s (a detector's output); a frame
    of the unlabelled testing split needs ``labels_file``."""
    if labels_file is None and split != "training":
        raise ValueError(f"split {split!r} has no labels: pass --labels FILE (KITTI label "
                         "format, e.g. a detector's output)")
    frame = load_frame(root, frame_id, split, labels=labels_file is None)
    if labels_file is not None:
        frame = Frame(frame.frame_id, frame.points, frame.calib, read_labels(labels_file))
    return frame


def classify(trained: Trained, arrays: dict[str, np.ndarray], batch_size: int = 128
             ) -> np.ndarray:
    """(M, C) class probabilities of preprocessed per-object arrays (``process_frame``, or
    the concatenation of several frames'), every object kept."""
    points, mask, glob = input_pipeline.network_inputs(arrays, trained.mode,
                                                       trained.config.data.frame)
    out = []
    for start in range(0, len(points), batch_size):
        sl = slice(start, start + batch_size)
        n = len(points[sl])
        batch = {k: np.concatenate([a[sl], np.repeat(a[sl][:1], batch_size - n, 0)])
                 for k, a in (("points", points), ("mask", mask), ("globals", glob))}
        out.append(np.asarray(jax.device_get(trained.eval_fn(trained.state, batch)))[:n])
    if not out:
        return np.zeros((0, len(trained.names)), np.float32)
    return np.concatenate(out)


def prediction_rows(trained: Trained, arrays: dict[str, np.ndarray], probs: np.ndarray
                    ) -> list[dict[str, Any]]:
    """One dict per object: index, type, point counts, predicted class and probabilities."""
    names, min_points = trained.names, int(trained.config.data.min_points)
    rows = []
    for i in range(len(probs)):
        order = np.argsort(-probs[i])
        rows.append({
            "index": int(arrays["index"][i]),
            "type": str(arrays["type"][i]),
            "n_points": int(arrays["n_points"][i]),
            "n_occluded": int(arrays["n_obstacle"][i] + arrays["n_self"][i]),
            "n_overflow": int(arrays["overflow"][i]),
            "class": names[order[0]],
            "probability": float(probs[i, order[0]]),
            "runner_up": names[order[1]],
            "runner_up_probability": float(probs[i, order[1]]),
            "probs": dict(zip(names, probs[i].tolist(), strict=True)),
            "too_few_points": bool(arrays["n_points"][i] < min_points),
        })
    return rows


def predict_frame(workdir: str | Path, root: str | Path, frame_id: str, *,
                  split: str = "training", labels_file: str | Path | None = None,
                  trained: Trained | None = None) -> list[dict[str, Any]]:
    """One dict per object of a frame (see :func:`prediction_rows`), through the run's own
    per-frame processing (``occjax.frame.process_frame``) and best checkpoint."""
    trained = load_trained(workdir) if trained is None else trained
    frame = frame_with_labels(root, f"{int(frame_id):06d}", split, labels_file)
    arrays = process_frame(frame, frame_settings(trained.config))
    if arrays["index"].size == 0:
        return []
    return prediction_rows(trained, arrays, classify(trained, arrays))


def format_predictions(rows: list[dict[str, Any]], frame_id: str) -> str:
    lines = [
        f"frame {frame_id}: {len(rows)} objects",
        f"{'idx':>3s} {'label':14s} {'meas':>6s} {'occl':>6s}  {'predicted':12s} {'prob':>5s}"
        f"  {'runner-up':12s} {'prob':>5s}",
    ]
    for r in rows:
        note = "  (fewer measured points than the run's data.min_points)" if r[
            "too_few_points"] else ""
        if r["n_overflow"]:
            note += f"  ({r['n_overflow']} points beyond the occlusion capacities)"
        lines.append(
            f"{r['index']:3d} {r['type']:14s} {r['n_points']:6d} {r['n_occluded']:6d}  "
            f"{r['class']:12s} {r['probability']:5.3f}  {r['runner_up']:12s} "
            f"{r['runner_up_probability']:5.3f}{note}"
        )
    return "\n".join(lines)


@cli.entry_point
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m occjax.predict",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("workdir", help="a training workdir (config.json, checkpoints/)")
    parser.add_argument("root", help="KITTI object root")
    parser.add_argument("frame_id", help="frame id, e.g. 000042 or 42")
    parser.add_argument("--split", default="training", help="training (default) or testing")
    parser.add_argument("--labels", default=None, metavar="FILE",
                        help="boxes from this KITTI label file (required for --split testing)")
    args = parser.parse_args(argv)
    try:
        frame_id = f"{int(args.frame_id):06d}"
    except ValueError:
        parser.error(f"frame_id takes a frame number, got {args.frame_id!r}")
    rows = predict_frame(args.workdir, args.root, frame_id, split=args.split,
                         labels_file=args.labels)
    print(format_predictions(rows, frame_id))
    return 0


if __name__ == "__main__":
    cli.run(main)
