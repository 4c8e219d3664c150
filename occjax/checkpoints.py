"""Checkpoints of a training run: one orbax CheckpointManager, latest and best in one folder.

``<workdir>/checkpoints/<epoch>/`` holds the train state as a *named* pytree (``step``,
``params``, ``batch_stats``, ``opt_state``; parameters by their module paths, so a checkpoint
stays readable when the state grows a field) and a JSON ``meta`` item (epoch, best so far, the
epoch's metrics line). Each epoch is one save, i.e. one atomic commit of orbax (written to a
temporary folder, renamed when complete). The preservation policy keeps the latest epoch and
the best one by validation mean-class accuracy (earliest epoch on ties; the training loop names
it), so "latest" and "best" can never disagree with each other after a kill: there is nothing
to update twice. Temporary
folders of a save cut short (SIGKILL) are removed when the manager opens.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp


class TrainState(NamedTuple):
    """Everything that changes during training (a pytree; replicated over the mesh).

    step: () int32 optimiser steps done. params / batch_stats: nnx.State of the model's
    Params and BatchStats. opt_state: optax state of ``params``.
    """

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any


class CheckpointMismatch(ValueError):
    """A checkpoint's arrays do not fit the model the config builds; the message names them."""


class KeepLatestAndBest:
    """Preservation policy: the newest step and ``best`` (set by the training loop before each
    save); every step while ``best`` is unknown."""

    def __init__(self):
        self.best: int | None = None

    def should_preserve(self, checkpoints, *, context) -> list[bool]:
        if self.best is None or not checkpoints:
            return [True] * len(checkpoints)
        newest = max(info.step for info in checkpoints)
        return [info.step in (newest, self.best) for info in checkpoints]


def _rank(metrics: dict) -> tuple[float, int]:
    # higher validation mean-class accuracy first, then the earlier epoch (ties keep the first)
    return (float(metrics["val_mean_class_accuracy"]), -int(metrics["epoch"]))


def _name(path) -> str:
    parts = []
    for k in path:
        for attr in ("key", "idx", "name"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return ".".join(parts)


def named_leaves(tree) -> dict[str, Any]:
    """{'mlp1.linears.0.kernel': leaf, ...}: a pytree's leaves by their paths."""
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {_name(path): leaf for path, leaf in flat}


def state_to_tree(state: TrainState) -> dict[str, Any]:
    """A TrainState as the named tree that is saved (host arrays)."""
    state = jax.device_get(state)
    return {
        "step": np.asarray(state.step),
        "params": named_leaves(state.params),
        "batch_stats": named_leaves(state.batch_stats),
        "opt_state": named_leaves(state.opt_state),
    }


def tree_to_state(tree: dict[str, Any], like: TrainState) -> TrainState:
    """Inverse of :func:`state_to_tree`, with the pytree structure of ``like``."""

    def fill(target, values):
        paths, treedef = jax.tree_util.tree_flatten_with_path(target)
        return jax.tree_util.tree_unflatten(treedef, [values[_name(p)] for p, _ in paths])

    return TrainState(
        np.asarray(tree["step"]),
        fill(like.params, tree["params"]),
        fill(like.batch_stats, tree["batch_stats"]),
        fill(like.opt_state, tree["opt_state"]),
    )


def _shapes(tree: dict[str, Any]) -> dict[str, tuple]:
    return {
        f"{part}/{name}": tuple(np.shape(leaf))
        for part in ("params", "batch_stats")
        for name, leaf in tree[part].items()
    }


def check_shapes(saved: dict[str, tuple], expected: dict[str, tuple], where: str) -> None:
    """Raises CheckpointMismatch naming the first arrays whose shapes (or presence) differ."""
    problems = []
    for key in sorted(set(saved) | set(expected)):
        a, b = saved.get(key), expected.get(key)
        if a != b:
            problems.append(
                f"{key}: checkpoint {a if a is not None else 'absent'}, "
                f"config {b if b is not None else 'absent'}"
            )
    if problems:
        raise CheckpointMismatch(
            f"{where} does not fit the model its config builds ({len(problems)} arrays differ; "
            f"check input / model.* / data.num_classes): " + "; ".join(problems[:4])
        )


class Checkpoints:
    """The run's CheckpointManager (``<workdir>/checkpoints``): ``save`` one epoch, ``restore``
    the latest or the best."""

    def __init__(self, workdir: str | Path, *, read_only: bool = False):
        self.directory = (Path(workdir) / "checkpoints").resolve()
        self.policy = KeepLatestAndBest()
        options = ocp.CheckpointManagerOptions(
            preservation_policy=self.policy,
            create=not read_only,
            read_only=read_only,
            cleanup_tmp_directories=not read_only,
            enable_async_checkpointing=False,
        )
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=options,
            item_handlers={
                "state": ocp.StandardCheckpointHandler(),
                "meta": ocp.JsonCheckpointHandler(),
            },
        )

    def save(self, epoch: int, state: TrainState, meta: dict) -> None:
        """Saves epoch ``epoch`` (one atomic commit); ``meta['best']['epoch']`` is the best
        epoch so far (kept with the newest one), ``meta['metrics']`` the epoch's metrics."""
        self.policy.best = int(meta["best"]["epoch"])
        self.manager.save(
            epoch,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state_to_tree(state)), meta=ocp.args.JsonSave(meta)
            ),
            force=True,
        )
        self.manager.wait_until_finished()

    def latest_epoch(self) -> int | None:
        return self.manager.latest_step()

    def best_epoch(self) -> int | None:
        """The best saved epoch (by the validation metric, earliest on ties)."""
        steps = self.manager.all_steps()
        if not steps:
            return None
        metas = {s: self._meta(s) for s in steps}
        return max(steps, key=lambda s: _rank(metas[s]["metrics"]))

    def _meta(self, epoch: int) -> dict:
        got = self.manager.restore(epoch, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        return dict(got["meta"])

    def saved_shapes(self, epoch: int) -> dict[str, tuple]:
        """Shapes of the saved params and batch_stats arrays, by name."""
        meta = self.manager.item_metadata(epoch)["state"]
        return {
            f"{part}/{name}": tuple(m.shape)
            for part in ("params", "batch_stats")
            for name, m in dict(meta[part]).items()
        }

    def restore(self, epoch: int | None, like: TrainState) -> tuple[TrainState, dict] | None:
        """(state, meta) of ``epoch`` (None: nothing saved) with the structure and dtypes of
        ``like``; CheckpointMismatch naming the arrays that do not fit."""
        if epoch is None:
            return None
        target = state_to_tree(like)
        try:
            saved = self.saved_shapes(epoch)
        except (KeyError, TypeError, ValueError, AttributeError):
            saved = None  # metadata not readable: the restore below reports what is wrong
        if saved is not None:
            check_shapes(saved, _shapes(target), f"{self.directory}/{epoch}")
        abstract = jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), target
        )
        got = self.manager.restore(
            epoch,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
            ),
        )
        return tree_to_state(got["state"], like), dict(got["meta"])

    def close(self) -> None:
        self.manager.close()
