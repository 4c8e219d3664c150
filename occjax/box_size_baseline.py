"""A classifier on the box's length, width and height alone: what the box size gives by itself.

``python -m occjax.box_size_baseline --config NAME[:ARG] [--set key=value ...] --eval-kitti ROOT
[--frames ID ...] [--box-noise C,S,Y] [--box-noise-seed N] [--hidden H] [--json] [--out DIR]``

A control for the point-cloud classifiers: whatever an input encodes about the labelled box's
extent (``box_fill``'s points drawn in the box, ``raw_box``'s box size, the occluded points
filling the box), a model that sees only (l, w, h) gets from the box alone.

* Training objects: those of the config's training split (``occjax.datasets.resolve_data`` and
  ``make_splits``: the synthetic scenes of the config's preset, or a KITTI root), each
  non-DontCare object of a class (``data.num_classes``, ``data.person_sitting``) with at least
  ``data.min_points`` scan points in its box, the same objects the PointNet runs train on; with
  ``data.box_noise`` their boxes are perturbed as the runs' are (``occjax.data.boxes``).
* Model: features ``log(l), log(w), log(h)`` standardised over the training objects, then a
  multinomial logistic regression (``--hidden 0``) or an MLP with one hidden layer of ``H`` ReLU
  units (default 32), fitted full-batch by Adam (learning rate 0.01, :data:`STEPS` steps, weight
  decay 1e-4) on the unweighted cross-entropy; seeded by ``config.seed``.
* Test: every labelled object of ``ROOT/training`` (or ``--frames``), boxes perturbed with
  ``--box-noise`` as ``occjax.evaluate``'s are (the same draws for the same seed), in the
  metrics as ``evaluate``'s are (a class, and at least ``data.min_points`` scan points inside
  the, possibly perturbed, box).

Output: the same rows and summary as ``python -m occjax.evaluate`` (``--json``: one JSON line per
object, the summary last; ``input`` is ``box_size``), a text table otherwise; ``--out DIR``
writes ``rows.jsonl`` and ``summary.json`` there.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from occjax import cli, datasets, evaluate, metrics
from occjax import config as config_lib
from occjax.data.boxes import BoxNoise, parse_box_noise, perturb_frame, points_in_boxes
from occjax.data.classes import IGNORED, class_index
from occjax.data.kitti import load_frame
from occjax.data.objects import frame_objects
from occjax.files import atomic_write_bytes, atomic_write_json

STEPS = 3000
LEARNING_RATE = 0.01
WEIGHT_DECAY = 1e-4


class BoxObjects(NamedTuple):
    """Labelled objects of some frames: frame (M,) str, index (M,) int (among the frame's
    non-DontCare labels), type (M,) str, occluded (M,) int, box (M, 7) f64, n_points (M,) int
    (scan points inside the box)."""

    frame: np.ndarray
    index: np.ndarray
    type: np.ndarray
    occluded: np.ndarray
    box: np.ndarray
    n_points: np.ndarray


class BoxSizeModel(NamedTuple):
    """A fitted model: feature mean / std (3,), layer parameters, class names."""

    mean: np.ndarray
    std: np.ndarray
    params: Any
    names: tuple[str, ...]


# ------------------------------------------------------------------------------- objects


def frame_box_objects(frame, box_noise: BoxNoise | None = None, seed: int = 0) -> BoxObjects:
    """A frame's non-DontCare objects with their (perturbed) boxes and in-box point counts."""
    if box_noise is not None:
        frame = perturb_frame(frame, box_noise, seed)
    records = frame_objects(frame, 7, "misc")
    boxes = np.array([r.box for r in records], np.float64).reshape(-1, 7)
    # float32 as the per-frame pipeline counts them
    inside = (points_in_boxes(frame.points.astype(np.float32), boxes.astype(np.float32))
              if len(boxes) else np.zeros((0, len(frame.points)), bool))
    return BoxObjects(
        frame=np.full(len(records), frame.frame_id, dtype="U16"),
        index=np.array([r.index for r in records], np.int64),
        type=np.array([r.type for r in records], dtype="U16"),
        occluded=np.array([r.occluded for r in records], np.int64),
        box=boxes,
        n_points=inside.sum(axis=1).astype(np.int64),
    )


def concat_objects(parts: Sequence[BoxObjects]) -> BoxObjects:
    if not parts:
        raise ValueError("no frames")
    return BoxObjects(*(np.concatenate([getattr(p, f) for p in parts])
                        for f in BoxObjects._fields))


def folder_objects(root, frame_ids: Sequence[str], box_noise: BoxNoise | None = None,
                   seed: int = 0, split: str = "training") -> BoxObjects:
    """:func:`frame_box_objects` of every frame of ``root/split``, concatenated."""
    return concat_objects([frame_box_objects(load_frame(root, f, split), box_noise, seed)
                           for f in frame_ids])


def class_ids(types: np.ndarray, num_classes: int, person_sitting: str) -> np.ndarray:
    return np.array([class_index(str(t), num_classes, person_sitting) for t in types],
                    np.int64).reshape(-1)


# --------------------------------------------------------------------------------- model


def features(dims: np.ndarray) -> np.ndarray:
    """(M, 3) box sizes (l, w, h, m) -> (M, 3) their logs."""
    return np.log(np.maximum(np.asarray(dims, np.float64), 1e-3))


def init_params(key: jax.Array, num_classes: int, hidden: int) -> list[dict[str, jax.Array]]:
    """Layers (3 -> hidden -> C, or 3 -> C for ``hidden`` 0), Glorot-normal weights."""
    sizes = [3, *([hidden] if hidden else []), num_classes]
    layers = []
    for k, a, b in zip(jax.random.split(key, len(sizes) - 1), sizes[:-1], sizes[1:],
                       strict=True):
        layers.append({"w": jax.random.normal(k, (a, b)) * jnp.sqrt(2.0 / (a + b)),
                       "b": jnp.zeros(b)})
    return layers


def logits(params, x: jax.Array) -> jax.Array:
    """(M, C) logits of standardised features x (M, 3)."""
    for layer in params[:-1]:
        x = jax.nn.relu(x @ layer["w"] + layer["b"])
    return x @ params[-1]["w"] + params[-1]["b"]


def fit(dims: np.ndarray, labels: np.ndarray, names: Sequence[str], *, hidden: int = 32,
        seed: int = 0, steps: int = STEPS) -> BoxSizeModel:
    """A :class:`BoxSizeModel` fitted to (M, 3) box sizes and (M,) class ids (module docstring).
    """
    x = features(dims)
    if len(x) == 0:
        raise ValueError("no training objects")
    mean, std = x.mean(axis=0), np.maximum(x.std(axis=0), 1e-6)
    xs = jnp.asarray((x - mean) / std, jnp.float32)
    y = jnp.asarray(labels, jnp.int32)
    tx = optax.adamw(LEARNING_RATE, weight_decay=WEIGHT_DECAY)
    params = init_params(jax.random.key(seed), len(names), int(hidden))

    def loss(p):
        return optax.softmax_cross_entropy_with_integer_labels(logits(p, xs), y).mean()

    @jax.jit
    def run(p):
        def step(carry, _):
            p, state = carry
            grads = jax.grad(loss)(p)
            updates, state = tx.update(grads, state, p)
            return (optax.apply_updates(p, updates), state), None

        (p, _), _ = jax.lax.scan(step, (p, tx.init(p)), None, length=steps)
        return p

    return BoxSizeModel(mean, std, jax.device_get(run(params)), tuple(names))


def predict_probs(model: BoxSizeModel, dims: np.ndarray) -> np.ndarray:
    """(M, C) class probabilities of (M, 3) box sizes."""
    xs = (features(dims).reshape(-1, 3) - model.mean) / model.std
    return np.asarray(jax.nn.softmax(logits(model.params, jnp.asarray(xs, jnp.float32))))


# ------------------------------------------------------------------------- train and test


def training_objects(config) -> BoxObjects:
    """The objects of the config's training split (module docstring), boxes perturbed by
    ``data.box_noise`` where it is set; objects of every type (filter with :func:`usable`)."""
    info = datasets.resolve_data(config.data, progress=False)
    splits = datasets.make_splits(info.root, config.data)
    noise = datasets.data_box_noise(config.data)
    return folder_objects(info.root, splits["train"], *(noise or (None, 0)))


def usable(objects: BoxObjects, num_classes: int, person_sitting: str, min_points: int
           ) -> tuple[np.ndarray, np.ndarray]:
    """((M,) bool objects with a class and >= min_points points, (M,) class ids)."""
    ids = class_ids(objects.type, num_classes, person_sitting)
    return (ids != IGNORED) & (objects.n_points >= min_points), ids


def prediction_rows(model: BoxSizeModel, objects: BoxObjects, num_classes: int, person_sitting: str,
              min_points: int) -> list[dict[str, Any]]:
    """One row per object, with ``occjax.evaluate``'s keys (n_occluded and n_overflow 0)."""
    probs = predict_probs(model, objects.box[:, 3:6])
    keep, ids = usable(objects, num_classes, person_sitting, min_points)
    rows = []
    for j in range(len(probs)):
        k = int(np.argmax(probs[j]))
        rows.append({
            "frame": str(objects.frame[j]),
            "index": int(objects.index[j]),
            "type": str(objects.type[j]),
            "truth": None if ids[j] == IGNORED else model.names[ids[j]],
            "kitti_occluded": int(objects.occluded[j]),
            "distance": round(float(np.hypot(*objects.box[j, :2])), 3),
            "n_points": int(objects.n_points[j]),
            "n_occluded": 0,
            "n_overflow": 0,
            "in_metrics": bool(keep[j]),
            "predicted": model.names[k],
            "probability": float(probs[j, k]),
            "probs": dict(zip(model.names, probs[j].tolist(), strict=True)),
        })
    return rows


def train_and_test(config, root, frame_ids: Sequence[str] | None = None, *, hidden: int = 32,
                   box_noise: BoxNoise | None = None, box_noise_seed: int = 0
                   ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """(rows, summary as ``occjax.evaluate``'s) of the box-size model fitted on the config's
    training objects and tested on the labelled frames of ``root``."""
    num_classes, person_sitting = int(config.data.num_classes), str(config.data.person_sitting)
    min_points = int(config.data.min_points)
    names = metrics.run_class_names(num_classes)
    ids = evaluate._frame_ids(root, "training", frame_ids, None)
    train = training_objects(config)
    train_noise = datasets.data_box_noise(config.data)
    keep, labels = usable(train, num_classes, person_sitting, min_points)
    model = fit(train.box[keep, 3:6], labels[keep], names, hidden=hidden,
                seed=int(config.seed))
    noise = None if box_noise is None or box_noise.is_zero else box_noise
    test = folder_objects(root, ids, noise, box_noise_seed)
    rows = prediction_rows(model, test, num_classes, person_sitting, min_points)
    box_record = None if noise is None else {**noise._asdict(), "seed": int(box_noise_seed)}
    summary = evaluate.summarise_objects(rows, names, data={
        "source": "kitti", "root": str(root), "split": "training", "labels": None,
        **({"box_noise": box_record} if noise is not None else {})})
    summary.update(frames=len(ids), root=str(root), split="training", labels=None,
                   input="box_size", model="logreg" if hidden == 0 else f"mlp{hidden}",
                   num_classes=num_classes, min_points=min_points,
                   config=config.get("config_name"), train_objects=int(keep.sum()),
                   box_noise=box_record,
                   train_box_noise=(None if train_noise is None else
                                    {**train_noise[0]._asdict(), "seed": train_noise[1]}))
    return rows, summary


def write_results(out_dir, rows: Sequence[dict[str, Any]], summary: dict[str, Any]) -> None:
    """``out_dir/rows.jsonl`` and ``out_dir/summary.json``, each written atomically."""
    out = Path(out_dir)
    text = "".join(json.dumps(metrics.nan_to_none(r)) + "\n" for r in rows)
    atomic_write_bytes(out / "rows.jsonl", text.encode())
    atomic_write_json(out / "summary.json", summary)


@cli.entry_point
def main(argv: Sequence[str] | None = None) -> int:
    parser = config_lib.argument_parser("python -m occjax.box_size_baseline",
                                        __doc__.split("\n")[0])
    parser.add_argument("--eval-kitti", required=True, metavar="ROOT",
                        help="KITTI object root whose labelled training frames are the test set")
    parser.add_argument("--frames", nargs="+", default=None, metavar="ID",
                        help="frame ids (default: every frame with a label file)")
    parser.add_argument("--box-noise", default=None, metavar="C,S,Y",
                        help="perturb every test box first, as evaluate --box-noise does")
    parser.add_argument("--box-noise-seed", type=int, default=0, metavar="N")
    parser.add_argument("--hidden", type=int, default=32, metavar="H",
                        help="hidden ReLU units (0: multinomial logistic regression)")
    parser.add_argument("--json", action="store_true",
                        help="one JSON line per object, the summary as the last line")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="write rows.jsonl and summary.json here")
    try:
        args, config = config_lib.parse_args(parser, argv)
    except config_lib.ConfigError as err:
        parser.error(str(err))
    if args.hidden < 0:
        parser.error(f"--hidden must be >= 0, got {args.hidden}")
    try:
        box_noise = None if args.box_noise is None else parse_box_noise(args.box_noise)
        frames = None if args.frames is None else [f"{int(f):06d}" for f in args.frames]
    except ValueError as err:
        parser.error(str(err))
    rows, summary = train_and_test(config, args.eval_kitti, frames, hidden=args.hidden,
                                   box_noise=box_noise, box_noise_seed=args.box_noise_seed)
    if args.out is not None:
        write_results(args.out, rows, summary)
    if args.json:
        for r in rows:
            print(json.dumps(metrics.nan_to_none(r)))
        print(json.dumps(summary))
    else:
        print(evaluate.format_summary(summary, "box-size baseline"))
    return 0


if __name__ == "__main__":
    cli.run(main)
