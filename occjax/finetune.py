"""Fine-tuning: a run that starts from another run's best checkpoint (``train.init_from``),
optionally with some layers kept fixed (``train.freeze``).

The new run keeps its own data, schedule, epochs and a fresh optimiser; only the parameters and
batch statistics come from the checkpoint, which must fit this run's network
(:data:`INIT_FROM_MUST_MATCH`, then the arrays' shapes). ``occjax.train`` calls these.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections

from occjax import config as config_lib
from occjax.checkpoints import CheckpointMismatch, Checkpoints, TrainState, named_leaves


class InitFromMismatch(ValueError):
    """``train.init_from`` names a run whose checkpoint does not fit this run's model."""


# What must equal between a run and the run it is fine-tuned from (the network's structure).
INIT_FROM_MUST_MATCH = ("input", "model.name", "model.width", "model.k", "data.num_classes")


def _get(config, key: str):
    node = config
    for part in key.split("."):
        node = node.get(part) if hasattr(node, "get") else None
    return node


def init_from_workdir(config: ml_collections.ConfigDict) -> Path:
    """The workdir of ``train.init_from`` with ``{config}``, ``{seed}``, ``{model}`` and
    ``{input}`` replaced by this run's config name, seed, model.name and input (so that one
    override serves every run of a sweep, e.g. ``experiments/syn/{model}/{config}/seed{seed}``)."""
    text = str(config.train.init_from)
    try:
        return Path(text.format(config=config.get("config_name"), seed=int(config.seed),
                                model=config.model.name, input=config.input))
    except (KeyError, IndexError, ValueError) as err:
        raise InitFromMismatch(f"train.init_from={text!r}: only {{config}}, {{seed}}, "
                               f"{{model}} and {{input}} can be filled in ({err})") from err


def init_from_checkpoint(config: ml_collections.ConfigDict, like: TrainState
                         ) -> tuple[Any, Any, dict[str, Any]]:
    """(params, batch_stats, record) of the best checkpoint of the workdir
    ``config.train.init_from``, with the structure of ``like``.

    InitFromMismatch (a ValueError) naming the field or the arrays when that run's input,
    model or class count differ from this one's or its checkpoint does not fit; the record
    (workdir, epoch, config, val_mean_class_accuracy) goes to results.json.
    """
    src = init_from_workdir(config)
    path = src / "config.json"
    if not path.is_file():
        raise InitFromMismatch(f"train.init_from={src}: {path} not found (not a training "
                               "workdir)")
    source = config_lib.from_json_dict(json.loads(path.read_text()))
    for key in INIT_FROM_MUST_MATCH:
        mine, theirs = _get(config, key), _get(source, key)
        if mine != theirs:
            raise InitFromMismatch(f"train.init_from={src}: that run has {key}={theirs!r}, this "
                                   f"one {key}={mine!r}; fine-tuning needs the same input and "
                                   "model")
    if not (src / "checkpoints").is_dir():
        raise InitFromMismatch(f"train.init_from={src}: no checkpoints folder")
    ckpt = Checkpoints(src, read_only=True)
    try:
        epoch = ckpt.best_epoch()
        if epoch is None:
            raise InitFromMismatch(f"train.init_from={src}: the run saved no epoch")
        restored = ckpt.restore(epoch, like)
    except CheckpointMismatch as err:
        raise InitFromMismatch(f"train.init_from={src}: {err}") from err
    finally:
        ckpt.close()
    state, meta = restored
    return state.params, state.batch_stats, {
        "workdir": str(src.resolve()), "epoch": int(epoch), "config": source.get("config_name"),
        "val_mean_class_accuracy": meta.get("best", {}).get("val_mean_class_accuracy")}


def trainable_mask(params: Any, freeze: str) -> Any | None:
    """A pytree like ``params`` of 1.0 (trained) / 0.0 (kept: the name equals or starts with a
    prefix of the comma-separated ``freeze`` followed by '.'), or None when nothing is frozen.
    ValueError naming a prefix that matches no parameter, with the valid top-level names."""
    prefixes = [p.strip() for p in str(freeze).split(",") if p.strip()]
    if not prefixes:
        return None
    names = list(named_leaves(params))
    leaves, treedef = jax.tree_util.tree_flatten(params)

    def frozen(name):
        return any(name == p or name.startswith(p + ".") for p in prefixes)

    for p in prefixes:
        if not any(name == p or name.startswith(p + ".") for name in names):
            top = sorted({n.split(".")[0] for n in names})
            raise ValueError(f"train.freeze={freeze!r}: {p!r} names no parameter; top-level "
                             f"names: {', '.join(top)}")
    return jax.tree_util.tree_unflatten(
        treedef, [jnp.float32(0.0 if frozen(n) else 1.0) for n, _ in zip(names, leaves,
                                                                            strict=True)])
