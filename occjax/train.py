"""Training and evaluation of the PointNet object classifier (big_vision style, top to bottom).

``python -m occjax.train --config NAME[:ARG] --workdir DIR [--set key.path=value ...]``
(``--config.key.path=value`` works as well). ``make exp CONFIG=kitti7_occ`` runs it.

What :func:`train_and_evaluate` does, in order:

1. workdir: writes ``config.json`` (a rerun with a different config in the same workdir stops
   with an error; only ``train.epochs`` may change, to extend a run).
2. data: real KITTI (``occjax.data.find_kitti_root``) or the synthetic scenes
   (``occjax.data.synthetic.generate_dataset``, generated once into
   ``<data.cache_dir>/synthetic/<settings key>/``); see :func:`resolve_data` and
   :func:`make_splits`.
3. preprocessing (ground, occlusion, sampling; cached on disk): :mod:`occjax.preprocess`.
4. model, optimiser (Adam, step-decayed learning rate), train state, device mesh, jit steps.
5. orbax checkpoints ``checkpoints/latest`` and ``checkpoints/best`` (by validation mean class
   accuracy); an existing ``latest`` is restored and the run continues from the epoch after it
   with the same data order and PRNG stream, so an interrupted and resumed run equals an
   uninterrupted one. Lines of ``metrics.jsonl`` past the restored epoch are dropped first.
6. epochs: train (per-step losses are checked; a non-finite one raises FloatingPointError
   naming the step), validate, append a line to ``metrics.jsonl``, checkpoint.
7. test: the best checkpoint on the test split -> ``results.json``, ``confusion_matrix.png``,
   ``per_class_accuracy.png``; a summary table on stdout.

The train step is a pure function of (state, batch, rng) compiled with ``jax.jit`` over a
``Mesh`` of all local devices with a ``'data'`` axis: the batch is sharded along it, the state
replicated (batch norm statistics are over the global batch, so the result does not depend on
the number of devices). PRNG: the step's key is ``fold_in(rng, step)`` with ``rng`` derived from
``config.seed``; it is split into augmentation and dropout keys.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from occjax import config as config_lib
from occjax import input_pipeline, metrics
from occjax.data.classes import class_names
from occjax.files import append_json_line, atomic_write_bytes, atomic_write_json
from occjax.models.pointnet import PointNet, feature_transform_regularizer

# ------------------------------------------------------------------------------- model and state


class TrainState(NamedTuple):
    """Everything that changes during training (a pytree; replicated over the mesh).

    step: () int32 optimiser steps done. params / batch_stats: nnx.State of the model's
    Params and BatchStats. opt_state: optax state of ``params``.
    """

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any


class ModelDef(NamedTuple):
    """Static parts of the model: graph definitions in train and eval mode, non-trained state."""

    train_graph: Any
    eval_graph: Any
    other: Any  # rng streams etc. (not trained, not updated: dropout keys come from the step)


def make_model(
    model_config: ml_collections.ConfigDict, num_classes: int, key: jax.Array
) -> PointNet:
    """PointNet from ``config.model`` (input_dim, width, dropout_rate), initialised from ``key``."""
    if model_config.name != "pointnet":
        raise ValueError(
            f"config.model.name: only 'pointnet' is implemented, got {model_config.name!r}"
        )
    return PointNet(
        int(model_config.input_dim),
        num_classes,
        width=float(model_config.width),
        dropout_rate=float(model_config.dropout_rate),
        rngs=nnx.Rngs(params=key, dropout=jax.random.fold_in(key, 1)),
    )


def split_model(model: PointNet) -> tuple[ModelDef, Any, Any]:
    """(ModelDef, params, batch_stats) of a model."""
    model.eval()
    eval_graph, _, _, _ = nnx.split(model, nnx.Param, nnx.BatchStat, ...)
    model.train()
    train_graph, params, batch_stats, other = nnx.split(model, nnx.Param, nnx.BatchStat, ...)
    return ModelDef(train_graph, eval_graph, other), params, batch_stats


def learning_rate_schedule(
    train_config: ml_collections.ConfigDict, steps_per_epoch: int
) -> optax.Schedule:
    """Step decay: ``lr * decay_rate ** floor(samples / decay_every_samples)``, floored at lr_min.

    ``train.lr_decay_every_samples`` (PointNet: 200000) counts training samples; the decay
    happens every ``max(1, round(samples / batch_size))`` steps. 0 disables the decay.
    """
    del steps_per_epoch
    every = int(train_config.lr_decay_every_samples)
    if every <= 0:
        return optax.constant_schedule(float(train_config.lr))
    steps = max(1, round(every / int(train_config.batch_size)))
    decay = optax.exponential_decay(
        float(train_config.lr),
        transition_steps=steps,
        decay_rate=float(train_config.lr_decay_rate),
        staircase=True,
    )
    floor = float(train_config.lr_min)
    return lambda step: jnp.maximum(decay(step), floor)


def make_optimizer(train_config: ml_collections.ConfigDict, steps_per_epoch: int):
    """(optax Adam with the step-decayed learning rate, the schedule)."""
    schedule = learning_rate_schedule(train_config, steps_per_epoch)
    return optax.adam(schedule), schedule


def init_state(params: Any, batch_stats: Any, tx: optax.GradientTransformation) -> TrainState:
    return TrainState(jnp.zeros((), jnp.int32), params, batch_stats, tx.init(params))


def class_weights(labels: np.ndarray, num_classes: int, mode: str) -> np.ndarray:
    """(C,) float32 loss weight per class.

    'none': all 1. 'inverse': ``n / (C_present * n_c)`` (balanced; mean over samples is 1).
    'sqrt_inverse': the square root of that, renormalised the same way. Absent classes get 0.
    """
    counts = np.bincount(labels, minlength=num_classes).astype(np.float64)
    if mode == "none":
        return np.ones(num_classes, np.float32)
    if mode not in ("inverse", "sqrt_inverse"):
        raise ValueError(
            f"train.class_weighting must be none, inverse or sqrt_inverse, got {mode!r}"
        )
    w = np.where(counts > 0, 1.0 / np.maximum(counts, 1), 0.0)
    if mode == "sqrt_inverse":
        w = np.sqrt(w)
    w = w * counts.sum() / max((w * counts).sum(), 1e-12)
    return w.astype(np.float32)


def make_train_step(
    model_def: ModelDef,
    tx: optax.GradientTransformation,
    *,
    augment: input_pipeline.AugmentConfig,
    regularizer_weight: float,
    weights: np.ndarray,
) -> Callable:
    """Pure train step ``(state, batch, rng) -> (state, metrics)`` (not yet jit-compiled).

    ``batch``: points (B, P, D) f32, mask (B, P) bool, labels (B,) int32. ``metrics``: loss (total),
    ce, reg, correct (number right), count (B), all scalars. Batch norm uses the batch statistics
    and its running averages come out updated; dropout and augmentation keys are derived from
    ``fold_in(rng, state.step)``.
    """
    weights = jnp.asarray(weights, jnp.float32)

    def train_step(state: TrainState, batch: dict, rng: jax.Array):
        key = jax.random.fold_in(rng, state.step)
        k_aug, k_drop = jax.random.split(key)
        points = input_pipeline.augment(k_aug, batch["points"], batch["mask"], augment)
        labels = batch["labels"]

        def loss_fn(params):
            model = nnx.merge(
                model_def.train_graph, params, state.batch_stats, model_def.other, copy=True
            )
            logits, transform = model(points, batch["mask"], dropout_key=k_drop)
            ce = optax.softmax_cross_entropy_with_integer_labels(logits, labels)
            w = weights[labels]
            ce = jnp.sum(w * ce) / jnp.maximum(jnp.sum(w), 1e-12)
            reg = feature_transform_regularizer(transform, regularizer_weight)
            new_stats = nnx.state(model, nnx.BatchStat)
            return ce + reg, (logits, new_stats, ce, reg)

        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        (loss, (logits, new_stats, ce, reg)), grads = grad_fn(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        out = {
            "loss": loss,
            "ce": ce,
            "reg": reg,
            "correct": jnp.sum(jnp.argmax(logits, -1) == labels),
            "count": jnp.asarray(labels.shape[0]),
        }
        return TrainState(state.step + 1, params, new_stats, opt_state), out

    return train_step


def make_eval_step(model_def: ModelDef) -> Callable:
    """Pure eval step ``(state, batch) -> probabilities (B, C)``: running batch-norm averages,
    no dropout."""

    def eval_step(state: TrainState, batch: dict):
        model = nnx.merge(
            model_def.eval_graph, state.params, state.batch_stats, model_def.other, copy=True
        )
        logits, _ = model(batch["points"], batch["mask"])
        return jax.nn.softmax(logits, axis=-1)

    return eval_step


# ----------------------------------------------------------------------------------------- mesh


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """1-D mesh with axis 'data' over ``devices`` (default: all devices)."""
    devices = list(jax.devices() if devices is None else devices)
    return Mesh(np.array(devices), ("data",))


def compile_steps(
    mesh: Mesh, train_step: Callable, eval_step: Callable
) -> tuple[Callable, Callable]:
    """jit-compiled steps: batch sharded over 'data', state and rng replicated, state donated."""
    replicated = NamedSharding(mesh, PartitionSpec())
    batched = NamedSharding(mesh, PartitionSpec("data"))
    train = jax.jit(
        train_step,
        in_shardings=(replicated, batched, replicated),
        out_shardings=(replicated, replicated),
        donate_argnums=(0,),
    )
    evaluate = jax.jit(eval_step, in_shardings=(replicated, batched), out_shardings=replicated)
    return train, evaluate


def put_batch(mesh: Mesh, batch: dict) -> dict:
    """Places a global host batch on the mesh, sharded along its leading axis.

    Every process holds the same global batch (the order is a function of (seed, epoch)); with
    several processes (``jax.distributed``) each contributes its contiguous share of the rows.
    """
    n = mesh.devices.size
    for k, v in batch.items():
        if v.shape[0] % n:
            raise ValueError(f"batch {k!r} of {v.shape[0]} rows does not split over {n} devices")
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    pid, count = jax.process_index(), jax.process_count()

    def local(v):
        rows = v.shape[0] // count
        return jax.make_array_from_process_local_data(
            sharding, v[pid * rows : (pid + 1) * rows], v.shape
        )

    return {k: local(v) for k, v in batch.items()}


def put_replicated(mesh: Mesh, tree: Any) -> Any:
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


# ------------------------------------------------------------------------------------ loops


def check_finite(losses: Sequence[float], first_step: int, epoch: int) -> None:
    """Raises FloatingPointError naming the first step whose loss is NaN or infinite."""
    for i, loss in enumerate(losses):
        if not math.isfinite(loss):
            raise FloatingPointError(
                f"non-finite training loss {loss} at step {first_step + i} (epoch {epoch}); "
                "lower train.lr or check the input data"
            )


def train_epoch(
    train_fn: Callable,
    state: TrainState,
    objects: input_pipeline.Objects,
    mesh: Mesh,
    rng: jax.Array,
    *,
    batch_size: int,
    seed: int,
    epoch: int,
    log_every: int,
) -> tuple[TrainState, dict[str, float]]:
    """One epoch over ``objects`` (order from (seed, epoch)). Returns (state, mean metrics)."""
    step0 = int(jax.device_get(state.step))
    pending, losses, correct, count, steps = [], [], 0, 0, 0
    t0 = time.perf_counter()

    def flush():
        nonlocal correct, count
        host = jax.device_get(pending)
        check_finite([float(m["loss"]) for m in host], step0 + len(losses), epoch)
        losses.extend(float(m["loss"]) for m in host)
        correct += sum(int(m["correct"]) for m in host)
        count += sum(int(m["count"]) for m in host)
        pending.clear()

    for batch in input_pipeline.train_batches(objects, batch_size, seed, epoch):
        state, out = train_fn(state, put_batch(mesh, batch), rng)
        pending.append(out)
        steps += 1
        if len(pending) >= log_every:
            flush()
    if pending:
        flush()
    seconds = time.perf_counter() - t0
    return state, {
        "train_loss": float(np.mean(losses)) if losses else float("nan"),
        "train_accuracy": correct / max(count, 1),
        "train_steps": steps,
        "train_seconds": seconds,
        "samples_per_second": count / max(seconds, 1e-9),
    }


def predict(
    eval_fn: Callable,
    state: TrainState,
    objects: input_pipeline.Objects,
    mesh: Mesh,
    batch_size: int,
) -> np.ndarray:
    """(N, C) float32 class probabilities of every object."""
    out = []
    for batch in input_pipeline.eval_batches(objects, batch_size):
        valid = batch.pop("valid")
        probs = np.asarray(jax.device_get(eval_fn(state, put_batch(mesh, batch))))
        out.append(probs[valid])
    if not out:
        return np.zeros((0, 0), np.float32)
    return np.concatenate(out)


def evaluate(
    eval_fn, state, objects, mesh, batch_size, num_classes, names
) -> tuple[dict, np.ndarray]:
    """classification_report of ``objects`` and their (N, C) probabilities."""
    probs = predict(eval_fn, state, objects, mesh, batch_size)
    preds = probs.argmax(-1) if len(objects) else np.zeros(0, np.int64)
    report = metrics.classification_report(
        objects.labels, preds, num_classes, names, occluded=objects.occluded
    )
    return report, probs


# ------------------------------------------------------------------------------------------ data


class DataInfo(NamedTuple):
    """Which data a run uses: source 'kitti' or 'synthetic', its root, and how it was found."""

    source: str
    root: Path
    how: str


def _settings_key(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def resolve_data(data_config: ml_collections.ConfigDict, *, progress: bool = True) -> DataInfo:
    """Finds real KITTI or generates (once) the synthetic scenes, per ``config.data.source``.

    'auto': KITTI if ``occjax.data.find_kitti_root(data.kitti_root)`` finds one, else synthetic;
    'kitti': KITTI or an error saying where it was looked for; 'synthetic': always synthetic.
    """
    from occjax.data.dataset import find_kitti_root

    source = data_config.source
    if source not in ("auto", "kitti", "synthetic"):
        raise ValueError(f"config.data.source must be auto, kitti or synthetic, got {source!r}")
    if source in ("auto", "kitti"):
        root = find_kitti_root(data_config.kitti_root or None)
        if root is not None:
            how = "data.kitti_root / $KITTI_ROOT / data/kitti"
            return DataInfo("kitti", Path(root).resolve(), how)
        if source == "kitti":
            raise FileNotFoundError(
                "config.data.source='kitti' but no KITTI root found: set --set "
                "data.kitti_root=PATH, $KITTI_ROOT, or put it at data/kitti"
            )
    from occjax.data import synthetic

    syn = data_config.synthetic
    scene = synthetic.SceneConfig.from_dict(syn.scene.to_dict())
    key = _settings_key(
        {
            "generator_version": synthetic.GENERATOR_VERSION,
            "num_frames": int(syn.num_frames),
            "seed": int(syn.seed),
            "scene": dataclasses.asdict(scene),
        }
    )
    out = Path(data_config.cache_dir) / "synthetic" / key
    root = synthetic.generate_dataset(
        out, int(syn.num_frames), int(syn.seed), config=scene, progress=progress
    )
    why = "no KITTI root found" if source == "auto" else "data.source='synthetic'"
    return DataInfo("synthetic", Path(root).resolve(), f"generated synthetic scenes ({why})")


def _tuplify(v: Any) -> Any:
    return tuple(_tuplify(x) for x in v) if isinstance(v, (list, tuple)) else v


def make_splits(root: Path, data_config: ml_collections.ConfigDict) -> dict[str, tuple[str, ...]]:
    """Frame-level train / val / test splits of a KITTI root (labelled ``training`` frames).

    * ``ImageSets/{train,val,test}.txt`` all present: used as they are.
    * ``ImageSets/{train,val}.txt`` (the usual KITTI 3DOP split, and the synthetic scenes): val.txt
      is the test split (as in papers reporting on KITTI val) and a ``data.val_fraction`` share
      of train.txt's frames (``split_frames``, seed ``data.split_seed``) is held out for
      validation (checkpoint selection).
    * no split files: all frames -> test share ``data.test_fraction`` then validation share
      ``data.val_fraction`` of the rest, both with ``split_frames``.
    ``data.max_{train,val,test}_frames`` (0 = all) then keep the first frames of each split.
    """
    from occjax.data.dataset import list_frames
    from occjax.data.splits import read_split_file, split_frames

    sets = root / "ImageSets"
    seed = int(data_config.split_seed)
    if all((sets / f"{n}.txt").is_file() for n in ("train", "val", "test")):
        splits = {n: read_split_file(sets / f"{n}.txt") for n in ("train", "val", "test")}
    elif (sets / "train.txt").is_file() and (sets / "val.txt").is_file():
        train, val = split_frames(
            read_split_file(sets / "train.txt"), data_config.val_fraction, seed
        )
        splits = {"train": train, "val": val, "test": read_split_file(sets / "val.txt")}
    else:
        rest, test = split_frames(list_frames(root), data_config.test_fraction, seed)
        train, val = split_frames(rest, data_config.val_fraction, seed + 1)
        splits = {"train": train, "val": val, "test": test}
    for name in ("train", "val", "test"):
        cap = int(data_config[f"max_{name}_frames"])
        if cap > 0:
            splits[name] = tuple(splits[name][:cap])
        if not splits[name]:
            raise ValueError(f"split {name!r} of {root} has no frames")
    overlap = (set(splits["train"]) & set(splits["test"])) | (
        set(splits["val"]) & set(splits["test"])
    )
    if overlap:
        raise ValueError(
            f"{len(overlap)} frames are in test and another split, e.g. {sorted(overlap)[0]}"
        )
    return splits


def to_objects(
    arrays: dict[str, np.ndarray], config: ml_collections.ConfigDict
) -> input_pipeline.Objects:
    """Preprocessed arrays -> model inputs.

    Keeps objects with at least ``data.min_points`` measured points (the same objects for the
    3D and 4D inputs), takes the measured-only sample when ``sampling.measured_only`` (3D raw
    input) and the occlusion sample otherwise, normalises (``data.frame``) and keeps
    ``model.input_dim`` channels.
    """
    keep = arrays["n_points"] >= int(config.data.min_points)
    raw = bool(config.sampling.measured_only)
    points = arrays["points_raw" if raw else "points"][keep]
    mask = arrays["mask_raw" if raw else "mask"][keep]
    pts = input_pipeline.normalise(points, arrays["box"][keep], config.data.frame)
    return input_pipeline.Objects(
        points=input_pipeline.select_channels(pts, int(config.model.input_dim)),
        mask=mask,
        labels=arrays["class_id"][keep].astype(np.int32),
        occluded=arrays["occluded"][keep].astype(np.int8),
        frame_ids=arrays["frame_id"][keep],
        index=arrays["index"][keep].astype(np.int32),
    )


def prepare_datasets(
    config: ml_collections.ConfigDict, *, progress: bool = True
) -> tuple[dict[str, input_pipeline.Objects], dict[str, Any]]:
    """Finds or generates the data, splits it and preprocesses every split (cached).

    Returns ({'train', 'val', 'test'} -> Objects, a record of the data used: source, root, how
    it was found, frames per split, preprocessing cache folder).
    """
    from occjax import preprocess

    log = print if progress else (lambda *a, **k: None)
    info = resolve_data(config.data, progress=progress)
    log(f"data: {info.source} at {info.root} ({info.how})")
    splits = make_splits(info.root, config.data)
    settings = preprocess.settings_from_config(config)
    datasets, cache, overflow_record = {}, None, {}
    for name, ids in splits.items():
        arrays = preprocess.preprocess_frames(
            info.root,
            ids,
            settings,
            cache_dir=Path(config.data.cache_dir) / "preprocessed",
            num_classes=int(config.data.num_classes),
            person_sitting=config.data.person_sitting,
            progress=progress,
            desc=f"preprocess {name}",
        )
        cache = preprocess.preprocess_frames.last_stats.get("folder")
        # Fixed occlusion capacities never truncate silently: what overflowed is reported.
        overflow = np.asarray(arrays["overflow"])
        overflow_record[name] = {
            "objects": int((overflow > 0).sum()),
            "points": int(overflow.sum()),
        }
        if overflow.any():
            log(
                f"warning: occlusion capacity overflow in {name}: "
                f"{overflow_record[name]['points']} occluded points dropped in "
                f"{overflow_record[name]['objects']} of {overflow.size} "
                "objects (raise config.occlusion.max_* to keep them)"
            )
        datasets[name] = to_objects(arrays, config)
    record = {
        "source": info.source,
        "root": str(info.root),
        "how": info.how,
        "frames": {k: len(v) for k, v in splits.items()},
        "preprocess_cache": cache,
        "occlusion_overflow": overflow_record,
    }
    return datasets, record


# ----------------------------------------------------------------------------------- checkpoints


def _flat(state: TrainState) -> dict[str, Any]:
    return {f"{i:05d}": leaf for i, leaf in enumerate(jax.tree_util.tree_leaves(state))}


def _unflat(flat: dict[str, Any], like: TrainState) -> TrainState:
    treedef = jax.tree_util.tree_structure(like)
    return jax.tree_util.tree_unflatten(treedef, [flat[k] for k in sorted(flat)])


class Checkpoints:
    """orbax CheckpointManagers ``<workdir>/checkpoints/{latest,best}`` (one checkpoint each).

    A checkpoint is a Composite of ``state`` (StandardSave of the TrainState's leaves) and
    ``meta`` (JsonSave: epoch, best validation metric, and the metrics line of the epoch).
    """

    def __init__(self, workdir: Path):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        opts = ocp.CheckpointManagerOptions(max_to_keep=1, create=True)
        base = (workdir / "checkpoints").resolve()
        self.latest = ocp.CheckpointManager(base / "latest", options=opts)
        self.best = ocp.CheckpointManager(base / "best", options=opts)

    def save(self, manager, epoch: int, state: TrainState, meta: dict) -> None:
        ocp = self._ocp
        manager.save(
            epoch,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(_flat(jax.device_get(state))),
                meta=ocp.args.JsonSave(meta),
            ),
            force=True,
        )
        manager.wait_until_finished()

    def restore(self, manager, like: TrainState) -> tuple[TrainState, dict] | None:
        step = manager.latest_step()
        if step is None:
            return None
        ocp = self._ocp
        abstract = jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype),
            _flat(jax.device_get(like)),
        )
        got = manager.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
            ),
        )
        return _unflat(dict(got["state"]), like), dict(got["meta"])

    def close(self) -> None:
        self.latest.close()
        self.best.close()


def _read_metrics(path: Path, up_to_epoch: int) -> list[dict]:
    """Lines of metrics.jsonl with epoch <= up_to_epoch (later ones are from a lost epoch)."""
    if not path.is_file():
        return []
    lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return [x for x in lines if x["epoch"] <= up_to_epoch]


def _check_config(workdir: Path, config_json: dict) -> None:
    path = workdir / "config.json"
    if not path.is_file():
        return
    old = json.loads(path.read_text())
    a = {k: v for k, v in old.items()}
    b = {k: v for k, v in config_json.items()}
    a.get("train", {}).pop("epochs", None)
    b.get("train", {}).pop("epochs", None)
    if a != b:
        diff = sorted(_diff_keys(a, b))
        raise ValueError(
            f"{path} holds a run with a different config (differs at {', '.join(diff[:8])}); "
            "use another --workdir or delete that one"
        )


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in set(a) | set(b):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


# ------------------------------------------------------------------------------------ main loop


def train_and_evaluate(
    config: ml_collections.ConfigDict,
    workdir: str | Path,
    *,
    datasets: dict[str, input_pipeline.Objects] | None = None,
    stop_after_epoch: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Runs (or resumes) one experiment; returns the results dict also written to results.json.

    ``datasets`` ({'train', 'val', 'test'} -> Objects) skips data resolution and preprocessing
    (tests pass small in-memory sets). ``stop_after_epoch`` ends the run after that epoch as an
    interruption would (no test evaluation; returns {}), for resume tests.
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    log = print if progress else (lambda *a, **k: None)

    # --- 1. workdir and config ------------------------------------------------------------
    if config.distributed.initialize:
        jax.distributed.initialize(
            coordinator_address=config.distributed.coordinator_address or None,
            num_processes=config.distributed.num_processes or None,
            process_id=config.distributed.process_id
            if config.distributed.process_id >= 0
            else None,
        )
    main_process = jax.process_index() == 0  # only process 0 writes logs, results and figures
    config_json = config_lib.to_json_dict(config)
    _check_config(workdir, config_json)
    if main_process:
        atomic_write_json(workdir / "config.json", config_json)
    num_classes = int(config.data.num_classes)
    names = run_class_names(num_classes)

    # --- 2./3. data and preprocessing -----------------------------------------------------
    t_data = time.perf_counter()
    if datasets is None:
        datasets, data_record = prepare_datasets(config, progress=progress)
    else:
        data_record = {
            "source": "in-memory",
            "root": None,
            "how": "datasets argument",
            "frames": {},
        }
    data_seconds = time.perf_counter() - t_data
    for name, objs in datasets.items():
        counts = np.bincount(objs.labels, minlength=num_classes)
        shares = ", ".join(f"{n} {c}" for n, c in zip(names, counts, strict=True))
        log(f"{name}: {len(objs)} objects: {shares}")

    # --- 4. model, optimiser, state, mesh, steps --------------------------------------------
    train_cfg = config.train
    root_key = jax.random.key(int(config.seed))
    init_key, rng = jax.random.split(root_key)
    model = make_model(config.model, num_classes, init_key)
    model_def, params, batch_stats = split_model(model)
    steps_per_epoch = input_pipeline.num_train_steps(
        len(datasets["train"]), int(train_cfg.batch_size)
    )
    tx, schedule = make_optimizer(train_cfg, steps_per_epoch)
    aug = input_pipeline.AugmentConfig(**train_cfg.augment.to_dict())
    weights = class_weights(datasets["train"].labels, num_classes, train_cfg.class_weighting)
    mesh = make_mesh()
    train_fn, eval_fn = compile_steps(
        mesh,
        make_train_step(
            model_def,
            tx,
            augment=aug,
            regularizer_weight=float(config.model.regularizer_weight),
            weights=weights,
        ),
        make_eval_step(model_def),
    )
    state = put_replicated(mesh, init_state(params, batch_stats, tx))
    rng = put_replicated(mesh, rng)

    # --- 5. checkpoints: resume ------------------------------------------------------------
    ckpt = Checkpoints(workdir)
    metrics_path = workdir / "metrics.jsonl"
    start_epoch, best = 1, {"epoch": 0, "val_mean_class_accuracy": -1.0}
    restored = ckpt.restore(ckpt.latest, state)
    if restored is not None:
        state, meta = restored
        state = put_replicated(mesh, state)
        start_epoch, best = int(meta["epoch"]) + 1, meta["best"]
        kept = _read_metrics(metrics_path, int(meta["epoch"]))
        if main_process:
            text = "".join(json.dumps(x, sort_keys=True) + "\n" for x in kept)
            atomic_write_bytes(metrics_path, text.encode())
        log(f"resumed from {workdir}/checkpoints/latest at epoch {meta['epoch']}")
    elif metrics_path.exists() and main_process:
        metrics_path.unlink()

    # --- 6. epochs -----------------------------------------------------------------------------
    epochs = int(train_cfg.epochs)
    eval_bs = int(config.eval.batch_size)
    seed = int(config.seed)
    try:
        for epoch in range(start_epoch, epochs + 1):
            state, line = train_epoch(
                train_fn,
                state,
                datasets["train"],
                mesh,
                rng,
                batch_size=int(train_cfg.batch_size),
                seed=seed,
                epoch=epoch,
                log_every=int(train_cfg.log_every_steps),
            )
            val, _ = evaluate(eval_fn, state, datasets["val"], mesh, eval_bs, num_classes, names)
            step = int(jax.device_get(state.step))
            line.update(
                epoch=epoch,
                step=step,
                lr=float(schedule(max(step - 1, 0))),
                val_overall_accuracy=val["overall_accuracy"],
                val_mean_class_accuracy=val["mean_class_accuracy"],
            )
            line = metrics.nan_to_none(line)
            if main_process:
                append_json_line(metrics_path, line)
            val_mca = line["val_mean_class_accuracy"] or 0.0
            if val_mca > best["val_mean_class_accuracy"]:
                best = {"epoch": epoch, "val_mean_class_accuracy": val_mca}
                ckpt.save(ckpt.best, epoch, state, {"epoch": epoch, "best": best})
            ckpt.save(ckpt.latest, epoch, state, {"epoch": epoch, "best": best})
            log(
                f"epoch {epoch:3d}/{epochs} loss {line['train_loss']:.4f} train acc "
                f"{line['train_accuracy']:.3f} val acc {_fmt(line['val_overall_accuracy'])} "
                f"val mean-class {_fmt(line['val_mean_class_accuracy'])} lr {line['lr']:.2e} "
                f"{line['samples_per_second']:.0f} samples/s"
            )
            if stop_after_epoch is not None and epoch >= stop_after_epoch:
                ckpt.close()
                return {}
    except KeyboardInterrupt:
        ckpt.close()
        log(
            f"\ninterrupted; the last finished epoch is checkpointed in {workdir}/checkpoints. "
            "Run the same command again to resume."
        )
        raise

    # --- 7. test with the best checkpoint ----------------------------------------------------
    best_restored = ckpt.restore(ckpt.best, state)
    ckpt.close()
    if best_restored is None:
        raise RuntimeError(f"no best checkpoint in {workdir}/checkpoints/best")
    best_state = put_replicated(mesh, best_restored[0])
    test, _ = evaluate(eval_fn, best_state, datasets["test"], mesh, eval_bs, num_classes, names)
    majority = float(max(test["class_shares"].values())) if test["count"] else float("nan")
    results = {
        "config": config.config_name if "config_name" in config else None,
        "config_arg": config.config_arg if "config_arg" in config else None,
        "data": data_record,
        "data_seconds": data_seconds,
        "best_epoch": best["epoch"],
        "best_val_mean_class_accuracy": best["val_mean_class_accuracy"],
        "class_names": list(names),
        "num_objects": {k: len(v) for k, v in datasets.items()},
        "majority_class_share": majority,
        "test": test,
        "devices": [str(d) for d in mesh.devices.flat],
    }
    results = metrics.nan_to_none(results)
    if not main_process:
        return results
    atomic_write_json(workdir / "results.json", results)
    from occjax import plots

    title = f"{results['config'] or 'run'} (test, {data_record['source']})"
    plots.plot_confusion(
        np.array(test["confusion"]), names, workdir / "confusion_matrix.png", title=title
    )
    plots.plot_per_class_accuracy(
        {title: test["per_class_accuracy"]}, names, workdir / "per_class_accuracy.png"
    )
    log(summary_table(results, workdir))
    return results


def run_class_names(num_classes: int) -> tuple[str, ...]:
    """The paper's names for 7 or 5 classes; 'class0'.. for other counts (in-memory tests)."""
    if num_classes in (5, 7):
        return class_names(num_classes)
    return tuple(f"class{i}" for i in range(num_classes))


def _fmt(x: float | None) -> str:
    return "  n/a" if x is None else f"{x:.3f}"


def summary_table(results: dict, workdir: Path) -> str:
    """Human-readable summary of results.json."""
    test = results["test"]
    names = results["class_names"]
    rows = [
        f"\n== {results['config']} on {results['data']['source']} data ({results['data']['root']})",
        "objects: " + ", ".join(f"{k} {v}" for k, v in results["num_objects"].items()),
        f"best epoch {results['best_epoch']} (val mean-class acc "
        f"{_fmt(results['best_val_mean_class_accuracy'])})",
        f"test overall accuracy     {_fmt(test['overall_accuracy'])}",
        f"test mean class accuracy  {_fmt(test['mean_class_accuracy'])}",
        f"majority-class share      {_fmt(results['majority_class_share'])}",
        "",
        f"{'class':12s} {'count':>6s} {'share':>6s} {'acc':>6s}",
    ]
    for n in names:
        rows.append(
            f"{n:12s} {test['class_counts'][n]:6d} {test['class_shares'][n]:6.3f} "
            f"{_fmt(test['per_class_accuracy'][n]):>6s}"
        )
    rows.append("")
    rows.append(f"{'occlusion':12s} {'count':>6s} {'acc':>6s} {'mean-cls':>8s}")
    for level, v in test.get("by_occlusion", {}).items():
        rows.append(
            f"{level:12s} {v['count']:6d} {_fmt(v['overall_accuracy']):>6s} "
            f"{_fmt(v['mean_class_accuracy']):>8s}"
        )
    rows.append("")
    rows.append(
        f"outputs in {workdir}/: config.json metrics.jsonl results.json "
        "confusion_matrix.png per_class_accuracy.png checkpoints/{latest,best}"
    )
    return "\n".join(rows)


# ------------------------------------------------------------------------------------------ CLI

USAGE = """usage: python -m occjax.train --config NAME[:ARG] --workdir DIR [--set key=value ...]

  --config NAME[:ARG]   a config in configs/ (e.g. kitti7_occ, kitti7_occ:small) or a .py path
  --workdir DIR         outputs and checkpoints; rerunning continues an interrupted run
  --set key.path=value  override a config value (repeatable); --config.key.path=value also works
"""


def enable_compile_cache(config) -> None:
    """With ``config.data.compile_cache``, JAX keeps compiled programs in
    ``<data.cache_dir>/jax_cache`` between processes (command-line runs only: it is global state).
    Each new shape of the preprocessing and the train step otherwise compiles again (~1-3 s)."""
    if config.data.get("compile_cache", False):
        jax.config.update("jax_compilation_cache_dir",
                          str(Path(config.data.cache_dir) / "jax_cache"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help") for a in argv):
        print(USAGE)
        return 0
    try:
        overrides, rest = config_lib.split_overrides(argv)
        opts: dict[str, str] = {}
        it = iter(rest)
        for item in it:
            key, eq, value = item.partition("=")
            if key not in ("--config", "--workdir"):
                raise config_lib.ConfigError(f"unknown argument {item!r}\n{USAGE}")
            opts[key] = value if eq else next(it, "")
        if not opts.get("--config") or not opts.get("--workdir"):
            raise config_lib.ConfigError(f"--config and --workdir are required\n{USAGE}")
        config = config_lib.load_config(opts["--config"], overrides)
    except config_lib.ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    enable_compile_cache(config)
    try:
        train_and_evaluate(config, opts["--workdir"])
    except KeyboardInterrupt:
        return 130
    except (FloatingPointError, FileNotFoundError, ImportError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
