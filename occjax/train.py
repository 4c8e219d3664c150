"""Training and evaluation of the object classifier (big_vision style, top to bottom).

``python -m occjax.train --config NAME[:ARG] --workdir DIR [--set key.path=value ...]``
(``--config.key.path=value`` works as well). ``make exp CONFIG=kitti7_occ`` runs it.

What :func:`train_and_evaluate` does, in order:

1. workdir: takes its lock (a second run on the same workdir stops with an error); a rerun
   with a different config than the workdir's ``config.json`` stops with an error (only
   ``train.epochs`` may change, to extend a run).
2. data: ``occjax.datasets.prepare_datasets`` (find or generate, split by frames, preprocess
   with the cache of ``occjax.preprocess``, model inputs for ``config.input``). A rerun whose
   data resolves to another root or frame list than the one ``config.json`` pins stops with an
   error before preprocessing. The batch size is checked against the training objects.
3. model (``occjax.models``, by ``model.name``), optimiser (Adam, step-decayed learning rate),
   train state, device mesh, jitted steps. With ``train.init_from`` the parameters and batch
   statistics are those of that run's best checkpoint (:func:`init_from_checkpoint`: same
   input and model, else InitFromMismatch); ``train.freeze`` keeps parameters by name prefix.
4. every check has passed: ``config.json`` (the config and its data pin) is written; nothing
   of the run is written before (a start that fails its checks leaves no trace).
   Checkpoints (``occjax.checkpoints``): the latest epoch is restored and the run continues
   after it with the same data order and PRNG stream, so an interrupted and resumed run equals
   an uninterrupted one. Lines of ``metrics.jsonl`` past the restored epoch are dropped first.
5. epochs: train (a non-finite loss raises FloatingPointError naming the step), validate,
   append a line to ``metrics.jsonl``, then save the epoch (one atomic commit).
6. test: the best epoch on the test split -> ``results.json``, ``confusion_matrix.png``,
   ``per_class_accuracy.png``; a summary table on stdout.

The train step is a pure function of (state, batch, rng) compiled with ``jax.jit`` over a
``Mesh`` of all devices with a ``'data'`` axis: the batch is sharded along it, the state
replicated (batch norm statistics are over the global batch, so the result does not depend on
the number of devices). PRNG: the step's key is ``fold_in(rng, step)`` with ``rng`` derived from
``config.seed``; it is split into augmentation and dropout keys.

Training order and processes: ``occjax.parallel`` (data shards by frame, the same order
whatever the number of processes; only process 0 writes the workdir, orbax coordinates
the checkpoints).
"""

from __future__ import annotations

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

from occjax import cli, input_pipeline, metrics
from occjax import config as config_lib
from occjax import settings as settings_lib
from occjax.checkpoints import Checkpoints, TrainState
from occjax.files import append_json_line, atomic_write_bytes, atomic_write_json
from occjax.finetune import (
    init_from_checkpoint,
    trainable_mask,
)
from occjax.models import feature_transform_regularizer, make_model
from occjax.parallel import (
    TrainShards,
    barrier_after,
    check_batch_size,
    init_distributed,
    label_counts,
    make_mesh,
    num_data_shards,
    put_batch,
    put_local_batch,
    put_replicated,
    shard_sizes,
    sharded_train_batches,
    train_shards,
)
from occjax.workdir import (
    WorkdirLock,
    check_data_pin,
    check_workdir_config,
    data_pin,
    read_metrics,
    write_run_config,
)
from occjax.xla_cpu import jit

# ------------------------------------------------------------------------------- model and state


class ModelDef(NamedTuple):
    """Static parts of the model: graph definitions in train and eval mode, non-trained state."""

    train_graph: Any
    eval_graph: Any
    other: Any  # rng streams etc. (not trained, not updated: dropout keys come from the step)


def split_model(model: nnx.Module) -> tuple[ModelDef, Any, Any]:
    """(ModelDef, params, batch_stats) of a model."""
    model.eval()
    eval_graph, _, _, _ = nnx.split(model, nnx.Param, nnx.BatchStat, ...)
    model.train()
    train_graph, params, batch_stats, other = nnx.split(model, nnx.Param, nnx.BatchStat, ...)
    return ModelDef(train_graph, eval_graph, other), params, batch_stats


def build_model(config: ml_collections.ConfigDict, key: jax.Array) -> tuple[ModelDef, Any, Any]:
    """The config's network (``model.*``, ``input``, ``data.num_classes``), split.

    The initialisation runs as one compiled program (op by op it compiles every operation on
    its own: ~6 s of a fresh process for PointNet on 2 CPU cores)."""
    mode = input_pipeline.input_mode(config.input)

    def create(key):
        return make_model(
            config.model,
            input_dim=mode.channels,
            num_classes=int(config.data.num_classes),
            global_dim=mode.global_dim,
            key=key,
        )

    return split_model(nnx.merge(*jit(lambda k: nnx.split(create(k)))(key)))


def learning_rate_schedule(train_config: ml_collections.ConfigDict) -> optax.Schedule:
    """Step decay: ``lr * decay_rate ** floor(samples / decay_every_samples)``, floored at lr_min.

    ``train.lr_decay_every_samples`` (PointNet: 200000) counts training samples; the decay
    happens every ``max(1, round(samples / batch_size))`` steps. 0 disables the decay.
    """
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


def make_optimizer(train_config: ml_collections.ConfigDict):
    """(optax Adam with the step-decayed learning rate, the schedule)."""
    schedule = learning_rate_schedule(train_config)
    return optax.adam(schedule), schedule


def init_state(params: Any, batch_stats: Any, tx: optax.GradientTransformation) -> TrainState:
    return TrainState(jnp.zeros((), jnp.int32), params, batch_stats, tx.init(params))


def class_weights(labels: np.ndarray, num_classes: int, mode: str) -> np.ndarray:
    """(C,) float32 loss weight per class.

    'none': all 1. 'inverse': ``n / (C_present * n_c)`` (balanced; mean over samples is 1).
    'sqrt_inverse': the square root of that, renormalised the same way. Absent classes get 0.
    """
    return class_weights_from_counts(np.bincount(labels, minlength=num_classes), mode)


def class_weights_from_counts(counts: np.ndarray, mode: str) -> np.ndarray:
    """:func:`class_weights` from the (C,) objects per class."""
    counts = np.asarray(counts).astype(np.float64)
    num_classes = counts.shape[0]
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


def _model_call(model, batch: dict, points, box_size=None, dropout_key=None):
    globals_ = batch.get("globals") if box_size is None else box_size
    if globals_ is not None and globals_.shape[-1] == 0:
        globals_ = None
    return model(points, batch["mask"], global_features=globals_, dropout_key=dropout_key)


def make_train_step(
    model_def: ModelDef,
    tx: optax.GradientTransformation,
    *,
    augment: input_pipeline.AugmentConfig,
    regularizer_weight: float,
    weights: np.ndarray,
    trainable: Any | None = None,
) -> Callable:
    """Pure train step ``(state, batch, rng) -> (state, metrics)`` (not yet jit-compiled).

    ``batch``: points (B, P, D) f32, mask (B, P) bool, globals (B, G) f32, labels (B,) int32.
    ``metrics``: loss (total), ce, reg, correct (number right), count (B), all scalars. Batch
    norm uses the batch statistics and its running averages come out updated; dropout and
    augmentation keys are derived from ``fold_in(rng, state.step)``. ``trainable``
    (:func:`trainable_mask`): the updates of parameters with 0 are dropped (kept as they are).
    """
    weights = jnp.asarray(weights, jnp.float32)

    def train_step(state: TrainState, batch: dict, rng: jax.Array):
        key = jax.random.fold_in(rng, state.step)
        k_aug, k_drop = jax.random.split(key)
        globals_ = batch.get("globals")
        with jax.named_scope("augment"):  # the parts of a profile (python -m occjax.bench train)
            if globals_ is not None and globals_.shape[-1]:
                points, globals_ = input_pipeline.augment(
                    k_aug, batch["points"], batch["mask"], augment, box_size=globals_
                )
            else:
                points = input_pipeline.augment(k_aug, batch["points"], batch["mask"], augment)
        labels = batch["labels"]

        def loss_fn(params):
            model = nnx.merge(
                model_def.train_graph, params, state.batch_stats, model_def.other, copy=True
            )
            logits, transform = _model_call(model, batch, points, globals_, k_drop)
            with jax.named_scope("loss"):
                ce = optax.softmax_cross_entropy_with_integer_labels(logits, labels)
                w = weights[labels]
                ce = jnp.sum(w * ce) / jnp.maximum(jnp.sum(w), 1e-12)
                reg = (
                    jnp.zeros((), jnp.float32)
                    if transform is None
                    else feature_transform_regularizer(transform, regularizer_weight)
                )
            return ce + reg, (logits, nnx.state(model, nnx.BatchStat), ce, reg)

        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        (loss, (logits, new_stats, ce, reg)), grads = grad_fn(state.params)
        with jax.named_scope("optimizer"):
            updates, opt_state = tx.update(grads, state.opt_state, state.params)
            if trainable is not None:
                updates = jax.tree_util.tree_map(lambda u, m: u * m, updates, trainable)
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
        logits, _ = _model_call(model, batch, batch["points"])
        return jax.nn.softmax(logits, axis=-1)

    return eval_step


# ----------------------------------------------------------------------------------------- steps


def compile_steps(
    mesh: Mesh, train_step: Callable, eval_step: Callable
) -> tuple[Callable, Callable]:
    """jit-compiled steps (``occjax.xla_cpu.jit``): batch sharded over 'data', state and rng
    replicated, state donated."""
    replicated = NamedSharding(mesh, PartitionSpec())
    batched = NamedSharding(mesh, PartitionSpec("data"))
    train = jit(
        train_step,
        in_shardings=(replicated, batched, replicated),
        out_shardings=(replicated, replicated),
        donate_argnums=(0,),
    )
    evaluate = jit(eval_step, in_shardings=(replicated, batched), out_shardings=replicated)
    return train, evaluate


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
    objects: input_pipeline.Objects | TrainShards | input_pipeline.MixedObjects,
    mesh: Mesh,
    rng: jax.Array,
    *,
    batch_size: int,
    seed: int,
    epoch: int,
    host_sync_every: int,
    sizes: Sequence[int] | None = None,
) -> tuple[TrainState, dict[str, float]]:
    """One epoch over ``objects`` (Objects: one shard; TrainShards: this process's shards, with
    ``sizes`` those of all shards) in the order of :func:`sharded_train_batches`; losses reach
    the host every ``host_sync_every`` steps (and are checked). Returns (state, mean metrics)."""
    if isinstance(objects, input_pipeline.MixedObjects):
        batches = input_pipeline.mixed_train_batches(objects, batch_size, seed, epoch)
    else:
        if not isinstance(objects, TrainShards):
            objects = TrainShards(1, {0: objects})
        batches = sharded_train_batches(objects, batch_size, seed, epoch, sizes)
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

    for batch in batches:
        state, out = train_fn(state, put_local_batch(mesh, batch), rng)
        pending.append(out)
        steps += 1
        if len(pending) >= host_sync_every:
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


def probabilities(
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


def score_objects(
    eval_fn, state, objects, mesh, batch_size, num_classes, names, *, data=None, ci=False
) -> tuple[dict, np.ndarray]:
    """The metrics record (``occjax.metrics.metrics_record``; bootstrap intervals with ``ci``)
    of ``objects`` and their (N, C) probabilities."""
    probs = probabilities(eval_fn, state, objects, mesh, batch_size)
    preds = probs.argmax(-1) if len(objects) else np.zeros(0, np.int64)
    record = metrics.metrics_record(
        objects.labels, preds, names, objects.frame_ids, objects.index,
        occluded=objects.occluded, data=data, ci=ci,
    )
    return record, probs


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
    config_lib.validate_config(config)  # a bad config writes nothing, not even the workdir
    init_distributed(config)
    created = not workdir.exists()
    workdir.mkdir(parents=True, exist_ok=True)
    lock = WorkdirLock(workdir) if jax.process_index() == 0 else None
    try:
        return _train_and_evaluate(config, workdir, datasets, stop_after_epoch, progress)
    except BaseException:
        if created and lock is not None and _only_lock(workdir):
            lock.release()
            lock = None
            _remove_empty_workdir(workdir)  # a start that failed its checks leaves nothing
        raise
    finally:
        if lock is not None:
            lock.release()


def _only_lock(workdir: Path) -> bool:
    return sorted(p.name for p in workdir.iterdir()) == [".lock"]


def _remove_empty_workdir(workdir: Path) -> None:
    try:
        (workdir / ".lock").unlink()
        workdir.rmdir()
    except OSError:
        pass  # another run took it meanwhile: leave it


def _train_and_evaluate(config, workdir: Path, datasets, stop_after_epoch, progress):
    log = print if progress else (lambda *a, **k: None)

    # --- 1. the config must match the run already in the workdir (nothing is written yet) ------
    main_process = jax.process_index() == 0  # only process 0 writes logs, results and figures
    if not main_process:
        log = lambda *a, **k: None  # noqa: E731
    config_json = config_lib.to_json_dict(config)
    # process 0 alone checks (and later writes) the run's config; its error stops them all
    with barrier_after("occjax.train.workdir_config"):
        if main_process:
            check_workdir_config(workdir, config_json)
            if datasets is None:  # the data's root, before generating or preprocessing any
                from occjax.datasets import resolve_data

                info = resolve_data(config.data, progress=False, generate=False)
                check_data_pin(workdir, {"source": info.source, "root": str(info.root)})
    num_classes = int(config.data.num_classes)
    names = metrics.run_class_names(num_classes)

    def check_data(pin: dict) -> None:  # before preprocessing: the rerun finds the run's data
        if main_process:
            check_data_pin(workdir, data_pin(pin))

    # --- 2. data and preprocessing -----------------------------------------------------------
    t_data = time.perf_counter()
    num_shards = num_data_shards(config)
    if datasets is None:
        from occjax.datasets import prepare_datasets

        datasets, data_record = prepare_datasets(
            config, progress=progress and main_process, num_shards=num_shards,
            check_data=check_data,
        )
    else:
        data_record = {
            "source": "in-memory",
            "root": None,
            "how": "datasets argument",
            "frames": {},
        }
        check_data(data_record)
    data_seconds = time.perf_counter() - t_data
    batch_size = int(config.train.batch_size)
    if isinstance(datasets["train"], input_pipeline.MixedObjects):  # mixed sources, 1 shard
        train_data, sizes = datasets["train"], None
        # the batch checks of the mixture, before anything is written (draws one batch)
        next(input_pipeline.mixed_train_batches(train_data, batch_size, int(config.seed), 1))
        train_counts = np.bincount(train_data.labels, minlength=num_classes)[:num_classes]
    else:
        train_data = train_shards(datasets["train"], num_shards)
        sizes = shard_sizes(train_data)
        check_batch_size(sizes, batch_size)
        train_counts = label_counts(train_data, num_classes)
    num_objects = {}
    for name, objs in datasets.items():
        counts = (
            train_counts
            if name == "train"
            else np.bincount(objs.labels, minlength=num_classes)[:num_classes]
        )
        num_objects[name] = int(counts.sum())
        shard_note = f" in {num_shards} data shards" if name == "train" and num_shards > 1 else ""
        log(
            f"{name}: {num_objects[name]} objects{shard_note}: "
            + ", ".join(f"{n} {c}" for n, c in zip(names, counts, strict=True))
        )

    # --- 3. model, optimiser, state, mesh, steps ---------------------------------------------
    train_cfg = config.train
    init_key, rng = jax.random.split(jax.random.key(int(config.seed)))
    model_def, params, batch_stats = build_model(config, init_key)
    tx, schedule = make_optimizer(train_cfg)
    init_record = None
    if train_cfg.get("init_from", ""):  # fine-tuning (a resumed run restores its own below)
        params, batch_stats, init_record = init_from_checkpoint(
            config, init_state(params, batch_stats, tx))
        log(f"initialised from {init_record['workdir']} epoch {init_record['epoch']}")
    trainable = trainable_mask(params, train_cfg.get("freeze", ""))
    weights = class_weights_from_counts(train_counts, train_cfg.class_weighting)
    mesh = make_mesh()
    train_fn, eval_fn = compile_steps(
        mesh,
        make_train_step(
            model_def,
            tx,
            augment=settings_lib.augment_settings(config),
            regularizer_weight=float(config.model.regularizer_weight),
            weights=weights,
            trainable=trainable,
        ),
        make_eval_step(model_def),
    )
    state = put_replicated(mesh, init_state(params, batch_stats, tx))
    rng = put_replicated(mesh, rng)

    # --- 4. every check has passed: the run's config (with its data pin), then resume ----------
    if main_process:
        write_run_config(workdir, config_json, data_pin(data_record))
    ckpt = Checkpoints(workdir)
    metrics_path = workdir / "metrics.jsonl"
    start_epoch, best = 1, {"epoch": 0, "val_mean_class_accuracy": -1.0}
    # the newest intact epoch: a damaged one (its BLAKE2b digests differ, a file unreadable)
    # is skipped with a warning and set aside, so that the run saves that epoch again
    restored, skipped = ckpt.restore_latest(state)
    for why in skipped:
        if main_process:
            print(f"warning: skipped a damaged checkpoint: {why}", file=sys.stderr, flush=True)
    if skipped:
        kept = int(restored[1]["epoch"])
        with barrier_after("occjax.train.set_aside_damaged"):
            aside = ckpt.set_aside(kept) if main_process else None
        if aside is not None:
            print(f"warning: moved the damaged epochs after epoch {kept} to {aside}",
                  file=sys.stderr, flush=True)
        if not main_process:
            ckpt.manager.reload()
    if restored is not None:
        state, meta = restored
        state = put_replicated(mesh, state)
        start_epoch, best = int(meta["epoch"]) + 1, meta["best"]
        if main_process:
            kept = read_metrics(metrics_path, int(meta["epoch"]))
            text = "".join(json.dumps(x, sort_keys=True) + "\n" for x in kept)
            atomic_write_bytes(metrics_path, text.encode())
        log(f"resumed from {workdir}/checkpoints at epoch {meta['epoch']}")
    elif metrics_path.exists() and main_process:
        metrics_path.unlink()

    # --- 5. epochs -------------------------------------------------------------------------------
    epochs, eval_bs, seed = int(train_cfg.epochs), int(config.eval.batch_size), int(config.seed)
    try:
        for epoch in range(start_epoch, epochs + 1):
            state, line = train_epoch(
                train_fn,
                state,
                train_data,
                mesh,
                rng,
                batch_size=int(train_cfg.batch_size),
                seed=seed,
                epoch=epoch,
                host_sync_every=int(train_cfg.host_sync_every_steps),
                sizes=sizes,
            )
            val, _ = score_objects(
                eval_fn, state, datasets["val"], mesh, eval_bs, num_classes, names)
            step = int(jax.device_get(state.step))
            line.update(
                epoch=epoch,
                step=step,
                lr=float(schedule(max(step - 1, 0))),
                val_overall_accuracy=val["overall"],
                val_mean_class_accuracy=val["mean_class"],
            )
            line = metrics.nan_to_none(line)
            val_mca = line["val_mean_class_accuracy"] or 0.0
            if val_mca > best["val_mean_class_accuracy"]:
                best = {"epoch": epoch, "val_mean_class_accuracy": val_mca}
            if main_process:
                append_json_line(metrics_path, line)
            ckpt.save(
                epoch,
                state,
                {
                    "epoch": epoch,
                    "best": best,
                    "metrics": {**line, "val_mean_class_accuracy": val_mca},
                },
            )
            log(
                f"epoch {epoch:3d}/{epochs} loss {line['train_loss']:.4f} train acc "
                f"{line['train_accuracy']:.3f} val acc {metrics.fmt(line['val_overall_accuracy'])}"
                f" val mean-class {metrics.fmt(line['val_mean_class_accuracy'])} lr "
                f"{line['lr']:.2e} {line['samples_per_second']:.0f} samples/s"
            )
            if stop_after_epoch is not None and epoch >= stop_after_epoch:
                ckpt.close()
                return {}
    except KeyboardInterrupt:  # the entry point says so (occjax.cli); every epoch is kept
        ckpt.close()
        raise

    # --- 6. test with the best checkpoint ----------------------------------------------------
    best_restored = ckpt.restore(best["epoch"] or ckpt.best_epoch(), state)
    ckpt.close()
    if best_restored is None:
        raise RuntimeError(f"no checkpoint in {workdir}/checkpoints")
    best_state = put_replicated(mesh, best_restored[0])
    test, _ = score_objects(
        eval_fn, best_state, datasets["test"], mesh, eval_bs, num_classes, names,
        data={"source": data_record["source"], "root": data_record["root"], "split": "test"},
        ci=True)
    majority = metrics.majority_share(test)
    results = metrics.nan_to_none(
        {
            "config": config.get("config_name"),
            "config_arg": config.get("config_arg"),
            "input": config.input,
            "model": config.model.name,
            "data": data_record,
            "init_from": init_record,
            "data_seconds": data_seconds,
            "best_epoch": best["epoch"],
            "best_val_mean_class_accuracy": best["val_mean_class_accuracy"],
            "class_names": list(names),
            "num_objects": num_objects,
            "data_shards": num_shards,
            "processes": jax.process_count(),
            "majority_class_share": majority,
            "test": test,
            "devices": [str(d) for d in mesh.devices.flat],
        }
    )
    if not main_process:
        return results
    atomic_write_json(workdir / "results.json", results)
    from occjax import plots

    title = f"{results['config'] or 'run'} (test, {data_record['source']})"
    plots.plot_confusion(
        np.array(test["confusion"]), names, workdir / "confusion_matrix.png", title=title
    )
    plots.plot_per_class_accuracy(
        {title: {n: v["acc"] for n, v in test["per_class"].items()}}, names,
        workdir / "per_class_accuracy.png"
    )
    log(metrics.summary_table(results, workdir))
    return results


# ------------------------------------------------------------------------------------------ CLI


# An entry written this recently may be one that another process is writing at this moment (JAX
# writes entries in place): it is left alone, and checked again by the next run.
_ENTRY_MIN_AGE_S = 10.0


def _compile_cache_format():
    """(the suffix of JAX's entry files, of their access-time files, the function that
    decompresses an entry) of the installed JAX, or a RuntimeError naming what is missing."""
    try:
        from jax._src.compilation_cache import decompress_executable
        from jax._src.lru_cache import _ATIME_SUFFIX, _CACHE_SUFFIX
    except ImportError as e:
        raise RuntimeError(
            f"jax {jax.__version__}: {e} (occjax checks the entries of the compiled-program "
            "cache with jax._src.compilation_cache.decompress_executable and the file suffixes "
            "of jax._src.lru_cache); run with --set data.compile_cache=False"
        ) from e
    return _CACHE_SUFFIX, _ATIME_SUFFIX, decompress_executable


def remove_damaged_compile_cache_entries(folder: str | Path) -> list[Path]:
    """Removes the entries of JAX's compiled-program cache in ``folder`` that do not decompress
    (truncated by a full disk or a kill while JAX wrote them: JAX then warns on every read and
    never rewrites an entry whose file exists), with one warning naming them; the removed files.
    Entries written in the last ``_ENTRY_MIN_AGE_S`` seconds are left for the next run."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    suffix, atime_suffix, decompress = _compile_cache_format()
    removed = []
    for path in sorted(folder.glob(f"*{suffix}")):
        try:
            if time.time() - path.stat().st_mtime < _ENTRY_MIN_AGE_S:
                continue
            blob = path.read_bytes()
        except FileNotFoundError:  # removed meanwhile (another process, JAX's eviction)
            continue
        try:
            intact = len(decompress(blob)) > 4  # a 4-byte compile time, then the program
        except Exception:  # zlib.error, zstd's ZstdError: what JAX's read would warn about
            intact = False
        if intact:
            continue
        try:
            path.unlink()
        except FileNotFoundError:
            continue
        (folder / (path.name[: -len(suffix)] + atime_suffix)).unlink(missing_ok=True)
        removed.append(path)
    if removed:
        print(
            f"warning: removed {len(removed)} damaged compiled-program cache "
            f"entr{'y' if len(removed) == 1 else 'ies'} (not decompressing, e.g. cut short by a "
            f"full disk; compiled again and rewritten on use): {', '.join(map(str, removed))}",
            file=sys.stderr, flush=True,
        )
    return removed


def enable_compile_cache(config) -> None:
    """With ``config.data.compile_cache``, JAX keeps compiled programs in
    ``<data.cache_dir>/jax_cache`` between processes (command-line runs only: it is global state).
    Each new shape of the preprocessing and the train step otherwise compiles again (~1-3 s).

    Damaged entries are removed first (:func:`remove_damaged_compile_cache_entries`). XLA's
    per-fusion autotuning cache (GPU only), which JAX turns on by default in a folder inside the
    cache folder, stays off: JAX passes that folder's path to XLA in the compile options, which
    are part of every program's cache key, so that a copied or moved cache folder would match no
    program. Without it a program's key does not depend on where the folder is."""
    if config.data.get("compile_cache", False):
        folder = Path(config.data.cache_dir) / "jax_cache"
        remove_damaged_compile_cache_entries(folder)
        jax.config.update("jax_compilation_cache_dir", str(folder))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        jax.config.update("jax_persistent_cache_enable_xla_caches", None)


@cli.entry_point
def main(argv: Sequence[str] | None = None) -> int:
    """The command line: exit 0 done, 1 an error, 2 a bad config, 130 interrupted
    (``occjax.cli``)."""
    parser = config_lib.argument_parser("python -m occjax.train", __doc__.split("\n")[0])
    parser.add_argument(
        "--workdir",
        required=True,
        help="outputs and checkpoints; rerunning continues an interrupted run",
    )
    args, config = config_lib.parse_args(parser, argv)
    enable_compile_cache(config)
    train_and_evaluate(config, args.workdir)
    return 0


if __name__ == "__main__":
    cli.run(main)
