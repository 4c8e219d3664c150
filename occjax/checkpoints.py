"""Checkpoints of a training run: one orbax CheckpointManager, latest and best in one folder.

``<workdir>/checkpoints/<epoch>/`` holds the train state as a *named* pytree (``step``,
``params``, ``batch_stats``, ``opt_state``; parameters by their module paths, so a checkpoint
stays readable when the state grows a field) and a JSON ``meta`` item (epoch, best so far, the
epoch's metrics line). Each epoch is one save, i.e. one atomic commit of orbax (written to a
temporary folder, renamed when complete). The preservation policy keeps the two newest epochs
(the one before the latest is the fallback when the latest is found damaged) and the best one
by validation mean-class accuracy (earliest epoch on ties; the training loop names it), so
"latest" and "best" can never disagree with each other after a kill: there is nothing to update
twice. Temporary folders of a save cut short (SIGKILL) are removed when the manager opens.

Verification: the meta item holds a BLAKE2b digest of every saved array (its dtype, shape and
bytes) and of itself, written in the same commit. Every restore checks the arrays it gives back
against them (what orbax and tensorstore check does not cover the array data: without these
digests a flipped bit in a data file restores as a changed parameter), so a damaged file is a
:class:`CheckpointCorrupt` naming the epoch's folder and the arrays, or the metadata file that
cannot be read; a resume (:meth:`Checkpoints.restore_latest`) then takes the newest intact
epoch and names the ones it skipped. A Ctrl-C during a save is held back until the epoch is
committed; a failed save (a full disk) is one error naming its folder.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import shutil
import signal
import threading
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp


class _OrbaxNoise(logging.Filter):
    """Drops orbax's notice that a checkpoint folder opened for reading is read-only (evaluate
    and predict open it so on purpose) and, while a save reports its own error, the tracebacks
    its writer threads log for the same failure."""

    saving = False
    failed = False  # a save failed: its threads' late reports of that failure are dropped too

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if "Given directory is read only" in message:
            return False
        return not ((self.saving or self.failed) and "raised an exception" in message)


_ORBAX_NOISE = _OrbaxNoise()
logging.getLogger("absl").addFilter(_ORBAX_NOISE)


@contextlib.contextmanager
def _orbax_thread_errors_quiet():
    """Within: orbax's writer threads' failures are not logged (the save raises one error); a
    thread that fails after (its event loop closed by the failure) prints nothing."""
    _ORBAX_NOISE.saving = True
    try:
        yield
    except BaseException:
        _ORBAX_NOISE.failed = True
        previous = threading.excepthook

        def quiet(args):
            if not (isinstance(args.exc_value, RuntimeError)
                    and "Event loop is closed" in str(args.exc_value)):
                previous(args)

        threading.excepthook = quiet
        raise
    finally:
        _ORBAX_NOISE.saving = False


@contextlib.contextmanager
def _interrupts_deferred():
    """Within: SIGINT (Ctrl-C) is held back and raised as KeyboardInterrupt at the end (main
    thread only; elsewhere nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if received:
        raise KeyboardInterrupt


def _save_error(err: Exception, where: Path) -> Exception:
    """One error naming the epoch's folder for a failed save: an OSError with its errno where
    the cause is one (tensorstore reports it as ``os_error_code='27'``), else a RuntimeError."""
    code = getattr(err, "errno", None)
    if code is None:
        found = re.search(r"os_error_code='?(\d+)", str(err))
        code = int(found.group(1)) if found else None
    if code is not None:
        return OSError(code, f"saving the checkpoint failed: {os.strerror(code)}", str(where))
    return RuntimeError(f"{where}: saving the checkpoint failed: {_first_line(err)}")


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


class CheckpointCorrupt(ValueError):
    """A saved epoch cannot be read back as it was written (a damaged or unreadable file, an
    array whose BLAKE2b digest differs from the one saved with it); the message names the
    epoch's folder and, where known, the file or array."""


def _digest(data: bytes) -> str:
    return hashlib.blake2b(data, digest_size=16).hexdigest()


def state_digests(tree: dict[str, Any]) -> dict[str, str]:
    """{'params/mlp1.kernel': BLAKE2b hex, ...} of every array of a saved tree (its dtype,
    shape and bytes): what a restore must give back exactly."""
    out = {}
    for name, leaf in named_leaves(tree).items():
        arr = np.ascontiguousarray(np.asarray(leaf))
        out[name] = _digest(f"{arr.dtype.str}{arr.shape}".encode() + arr.tobytes())
    return out


def meta_digest(meta: dict) -> str:
    """BLAKE2b of a meta item's JSON (its own ``meta_blake2b`` left out)."""
    rest = {k: v for k, v in meta.items() if k != "meta_blake2b"}
    return _digest(json.dumps(rest, sort_keys=True).encode())


class KeepLatestAndBest:
    """Preservation policy: the two newest steps (the one before the newest is what a resume
    falls back to when the newest is damaged) and ``best`` (set by the training loop before
    each save); every step while ``best`` is unknown."""

    def __init__(self):
        self.best: int | None = None

    def should_preserve(self, checkpoints, *, context) -> list[bool]:
        if self.best is None or not checkpoints:
            return [True] * len(checkpoints)
        newest = sorted((info.step for info in checkpoints), reverse=True)[:2]
        return [info.step in (*newest, self.best) for info in checkpoints]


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
        tree = state_to_tree(state)
        # the digests travel in the meta item: one commit with the arrays they describe
        meta = {**meta, "state_blake2b": state_digests(tree)}
        meta["meta_blake2b"] = meta_digest(meta)
        # a Ctrl-C waits for the commit (a second or so): no half-saved epoch, no orbax thread
        # left writing; a failed write (a full disk) is one error naming the epoch's folder
        with _interrupts_deferred(), _orbax_thread_errors_quiet():
            try:
                self.manager.save(
                    epoch,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta)
                    ),
                    force=True,
                )
                self.manager.wait_until_finished()
            except Exception as err:
                raise _save_error(err, self.directory / str(epoch)) from None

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
        """The meta item of ``epoch``, checked against its digest; CheckpointCorrupt naming its
        file otherwise."""
        path = self.directory / str(epoch) / "meta" / "metadata"
        try:
            got = self.manager.restore(
                epoch, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
            meta = dict(got["meta"])
        except Exception as err:  # orbax raises many kinds for a damaged file
            raise CheckpointCorrupt(f"{path} cannot be read: {_first_line(err)}") from None
        if "meta_blake2b" in meta and meta["meta_blake2b"] != meta_digest(meta):
            raise CheckpointCorrupt(f"{path} is damaged: its content differs from its BLAKE2b "
                                    "digest")
        if not isinstance(meta.get("metrics"), dict) or "epoch" not in meta:
            raise CheckpointCorrupt(f"{path} is damaged: no epoch or metrics in it")
        return meta

    def saved_shapes(self, epoch: int) -> dict[str, tuple]:
        """Shapes of the saved params and batch_stats arrays, by name; CheckpointCorrupt naming
        the state's ``_METADATA`` when it cannot be read."""
        try:
            meta = self.manager.item_metadata(epoch)["state"]
            if meta is None:
                raise ValueError("no metadata")
        except Exception as err:  # orbax raises many kinds for a damaged file
            path = self.directory / str(epoch) / "state" / "_METADATA"
            raise CheckpointCorrupt(f"{path} cannot be read: {_first_line(err)}") from None
        return {
            f"{part}/{name}": tuple(m.shape)
            for part in ("params", "batch_stats")
            for name, m in dict(meta[part]).items()
        }

    def restore(self, epoch: int | None, like: TrainState) -> tuple[TrainState, dict] | None:
        """(state, meta) of ``epoch`` (None: nothing saved) with the structure and dtypes of
        ``like``; CheckpointMismatch naming the arrays that do not fit the config,
        CheckpointCorrupt naming what is damaged (every array is checked against the BLAKE2b
        digest saved with it)."""
        if epoch is None:
            return None
        where = self.directory / str(epoch)
        target = state_to_tree(like)
        meta = self._meta(epoch)
        check_shapes(self.saved_shapes(epoch), _shapes(target), str(where))
        abstract = jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), target
        )
        try:
            got = self.manager.restore(
                epoch, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
            tree = got["state"]
        except Exception as err:  # orbax / tensorstore raise many kinds for a damaged file
            raise CheckpointCorrupt(f"{where}/state cannot be read: {_first_line(err)}") from None
        saved = meta.get("state_blake2b")
        if saved is not None:  # checkpoints written before digests were saved: not checked
            got_digests = state_digests(tree)
            bad = sorted(k for k in set(saved) | set(got_digests)
                         if saved.get(k) != got_digests.get(k))
            if bad:
                raise CheckpointCorrupt(
                    f"{where}/state is damaged: {len(bad)} array(s) differ from the BLAKE2b "
                    f"digests saved with them ({', '.join(bad[:4])})")
        meta = {k: v for k, v in meta.items() if k not in ("state_blake2b", "meta_blake2b")}
        return tree_to_state(tree, like), meta

    def restore_latest(self, like: TrainState) -> tuple[tuple[TrainState, dict] | None,
                                                         list[str]]:
        """((state, meta) of the newest intact epoch or None, why each newer one was skipped).

        A damaged epoch (CheckpointCorrupt) is skipped for the one before it; if every saved
        epoch is damaged, CheckpointCorrupt naming them. CheckpointMismatch is raised as is."""
        skipped = []
        for epoch in sorted(self.manager.all_steps(), reverse=True):
            try:
                return self.restore(epoch, like), skipped
            except CheckpointCorrupt as err:
                skipped.append(str(err))
        if skipped:
            raise CheckpointCorrupt(
                "every saved epoch is damaged: " + "; ".join(skipped)
                + f". Delete {self.directory} to train afresh")
        return None, skipped

    def set_aside(self, after_epoch: int) -> Path | None:
        """Moves the saved epochs after ``after_epoch`` (damaged ones, skipped by a resume) to
        ``<workdir>/checkpoints_damaged/`` so that the run can save those epochs again; the
        folder they went to (None when there were none)."""
        later = [e for e in self.manager.all_steps() if e > after_epoch]
        if not later:
            return None
        aside = self.directory.parent / "checkpoints_damaged"
        aside.mkdir(exist_ok=True)
        for epoch in later:
            target = aside / str(epoch)
            if target.exists():
                shutil.rmtree(target)
            (self.directory / str(epoch)).rename(target)
        self.manager.reload()
        return aside

    def close(self) -> None:
        self.manager.close()


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}"[:300]
