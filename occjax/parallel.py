"""Devices, processes and data shards: the mesh, batch placement, ``jax.distributed``.

The train step runs over a ``Mesh`` of all devices (of all processes) with one ``'data'`` axis:
the batch sharded along it, the state replicated (:func:`make_mesh`, :func:`put_batch`,
:func:`put_replicated`).

Training order (:func:`sharded_train_batches`), the same whatever the number of processes: the
training split is cut by frames into S data shards (S = ``data.shards`` where set, else the
process count, :func:`num_data_shards`), shard s holding frames ``train[s::S]`` (the frames of
``preprocess_frames(shard=(s, S))``). Each shard is shuffled per epoch from (seed, epoch, shard)
and global batch i is the concatenation, in shard order, of every shard's batch i of
``batch_size / S`` objects (steps per epoch: the smallest shard's count of full batches). With
S = 1 this is the single shuffled order of ``input_pipeline.train_batches`` (seed, epoch).

Processes (:func:`init_distributed`): a run on P processes holds S / P shards per process
(:func:`local_shards`, a contiguous block: its rows of every global batch, placed with
:func:`put_local_batch`) and gives the same training as one process with ``data.shards`` = S
(``tests/test_distributed.py``). ``occjax.datasets.prepare_datasets`` preprocesses only this
process's training frames; the validation and test splits are preprocessed in parallel (each
process its share ``shard=(p, P)`` into the one shared cache folder, then every process reads
them whole). Only process 0 writes the workdir; orbax coordinates the checkpoints.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from occjax import input_pipeline

# ------------------------------------------------------------------------------ mesh and placement


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """1-D mesh with axis 'data' over ``devices`` (default: all devices of all processes,
    process by process, so that each process's devices hold a contiguous block of rows)."""
    if devices is None:
        devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
    return Mesh(np.array(list(devices)), ("data",))


def put_batch(mesh: Mesh, batch: dict) -> dict:
    """Places a global host batch on the mesh, sharded along its leading axis.

    Every process holds the same global batch (evaluation: every process holds the whole split);
    with several processes (``jax.distributed``) each contributes its contiguous share of the
    rows. Training batches are process-local (:func:`put_local_batch`).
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


def put_local_batch(mesh: Mesh, batch: dict) -> dict:
    """Places this process's rows of a global batch (process p: rows ``[p B/P, (p+1) B/P)``,
    the shape of every process's part the same) on the mesh as the global batch."""
    count = jax.process_count()
    if count == 1:
        return put_batch(mesh, batch)
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    n = mesh.devices.size
    out = {}
    for k, v in batch.items():
        shape = (v.shape[0] * count, *v.shape[1:])
        if shape[0] % n:
            raise ValueError(f"batch {k!r} of {shape[0]} rows does not split over {n} devices")
        out[k] = jax.make_array_from_process_local_data(sharding, v, shape)
    return out


def put_replicated(mesh: Mesh, tree: Any) -> Any:
    """``tree`` replicated over the mesh. With several processes every process passes the same
    values; they are placed from host copies (arrays committed to a process's own device cannot
    be moved to another process's)."""
    sharding = NamedSharding(mesh, PartitionSpec())
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def put(x):
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            data = jax.device_put(np.asarray(jax.random.key_data(x)), sharding)
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return jax.device_put(x, sharding)
        return jax.device_put(np.asarray(x), sharding)

    return jax.tree_util.tree_map(put, tree)

# ------------------------------------------------------------------------------------ processes


def init_distributed(config: ml_collections.ConfigDict) -> None:
    """``jax.distributed.initialize`` with ``config.distributed`` (``initialize`` False: nothing;
    done once per process). Empty address / 0 processes / process id -1 leave it to JAX's
    cluster auto-detection (SLURM, Open MPI, Kubernetes JobSet, Cloud TPU). Cross-process
    collectives on CPU use gloo (jax 0.10's default, set explicitly)."""
    dist = config.get("distributed")
    if dist is None or not dist.initialize or jax.distributed.is_initialized():
        return
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=dist.coordinator_address or None,
        num_processes=dist.num_processes or None,
        process_id=dist.process_id if dist.process_id >= 0 else None,
    )


# ------------------------------------------------------------------------------------ data shards


class TrainShards(NamedTuple):
    """The shards of the training split that this process holds.

    num_shards: S, the number of shards of the whole split (by frame, see the module docstring).
    shards: {shard index: Objects} for this process's shards (all S of them in one process).
    """

    num_shards: int
    shards: dict[int, input_pipeline.Objects]

    @property
    def num_objects(self) -> int:
        """Objects of this process's shards."""
        return sum(len(v) for v in self.shards.values())


def num_data_shards(config: ml_collections.ConfigDict) -> int:
    """S: ``config.data.shards`` where it is set and > 0, else the process count (1 without
    ``jax.distributed``); S must be a multiple of the process count."""
    data = config.get("data") if hasattr(config, "get") else None
    shards = int((data.get("shards", 0) if data is not None else 0) or 0)
    count = jax.process_count()
    shards = shards if shards > 0 else count
    if shards % count:
        raise ValueError(
            f"data.shards={shards} is not a multiple of the {count} processes of this run"
        )
    return shards


def local_shards(num_shards: int) -> range:
    """The shards process p of P holds: the contiguous block ``[p S/P, (p+1) S/P)`` (its rows
    of every global batch, so that the batch can be assembled from process-local data)."""
    count, index = jax.process_count(), jax.process_index()
    if num_shards % count:
        raise ValueError(f"{num_shards} data shards do not split over {count} processes")
    k = num_shards // count
    return range(index * k, (index + 1) * k)


def take_objects(objects: input_pipeline.Objects, idx) -> input_pipeline.Objects:
    """The objects at ``idx`` (an index array or a boolean mask)."""
    return dataclasses.replace(
        objects,
        **{f.name: getattr(objects, f.name)[idx] for f in dataclasses.fields(objects)},
    )


def shard_objects(
    objects: input_pipeline.Objects, num_shards: int, frames=None
) -> list[input_pipeline.Objects]:
    """``objects`` cut into ``num_shards`` shards by frame: shard s holds the objects of frames
    ``frames[s::num_shards]`` (``frames``: the split's frame list; default: the frames of
    ``objects`` in the order of their first object)."""
    ids = np.asarray(objects.frame_ids)
    if frames is None:
        _, first = np.unique(ids, return_index=True)
        frames = ids[np.sort(first)]
    position = {str(f): i for i, f in enumerate(frames)}
    try:
        shard = np.array([position[str(f)] % num_shards for f in ids], np.int64)
    except KeyError as err:
        raise ValueError(f"an object of frame {err.args[0]!r}, not in the frame list") from None
    return [take_objects(objects, shard == s) for s in range(num_shards)]


# How long a barrier waits for the other processes: process 0 may be generating the data, and
# each process preprocesses its share of a large KITTI folder before the next one.
BARRIER_TIMEOUT_S = 6 * 3600
_barrier_calls = itertools.count()  # every process passes the same barriers in the same order
_collectives_ready = False  # the devices' collectives set up (by a barrier's end)


def barrier(name: str, timeout_s: float = BARRIER_TIMEOUT_S, error: str | None = None) -> None:
    """All processes wait here, up to ``timeout_s`` (no-op in a single process). ``error``: this
    process failed before the barrier (the message): it does not wait, and every other process
    raises the message at the barrier instead of waiting for it.

    Keys of ``jax.distributed``'s coordination service, not a device collective: on CPU the
    first collective over the devices (once every process has started its backend) sets up
    its gloo context waiting only 30 s for the others, which a process still generating or
    reading data outlasts (``Gloo context initialization failed: DEADLINE_EXCEEDED``;
    tests/test_distributed.py, the same error as in CI). That context is set up at the first
    barrier's end, every process there, and kept for the training's collectives (later ones
    wait longer).
    """
    if jax.process_count() == 1:
        return
    from jax._src import distributed  # the service's client: JAX has no public handle
    from jax.experimental import multihost_utils

    global _collectives_ready
    client = distributed.global_state.client
    if client is None:  # several processes without jax.distributed (a TPU runtime)
        if error is None:
            multihost_utils.sync_global_devices(name)
        return
    # ids must not repeat within a run (a process may train several times)
    key = f"occjax/barrier/{name}/{next(_barrier_calls)}"
    client.key_value_set(f"{key}/{jax.process_index()}",
                         "ok" if error is None else f"failed: {error}")
    if error is not None:
        return
    deadline = time.monotonic() + timeout_s
    for process in range(jax.process_count()):
        left_ms = max(1, int(1000 * (deadline - time.monotonic())))
        state = client.blocking_key_value_get(f"{key}/{process}", left_ms)
        if state != "ok":
            raise RuntimeError(f"process {process} {state} (before barrier {name!r})")
    if not _collectives_ready:
        multihost_utils.sync_global_devices(name)
        _collectives_ready = True


@contextlib.contextmanager
def barrier_after(name: str, timeout_s: float = BARRIER_TIMEOUT_S):
    """``with barrier_after(name): ...`` runs the block, then :func:`barrier` ``name``; an error
    in the block is raised here and, at the barrier, in every other process (which would
    otherwise wait for this one)."""
    try:
        yield
    except Exception as err:
        barrier(name, timeout_s, error=f"{type(err).__name__}: {err}")
        raise
    barrier(name, timeout_s)


def train_shards(train: Any, num_shards: int) -> TrainShards:
    """This process's :class:`TrainShards` of ``train``: kept as they are when
    ``train`` is one (checked against S and this process's shards), else ``train`` (Objects:
    the whole training split) cut by frame (:func:`shard_objects`)."""
    mine = local_shards(num_shards)
    if isinstance(train, TrainShards):
        if train.num_shards != num_shards or sorted(train.shards) != list(mine):
            raise ValueError(
                f"the training data holds shards {sorted(train.shards)} of "
                f"{train.num_shards}; process {jax.process_index()} of "
                f"{jax.process_count()} needs shards {list(mine)} of {num_shards}"
            )
        return train
    if num_shards == 1:
        return TrainShards(1, {0: train})
    parts = shard_objects(train, num_shards)
    return TrainShards(num_shards, {s: parts[s] for s in mine})


def global_sum(x: np.ndarray) -> np.ndarray:
    """The sum over processes of a host array (the array itself in one process)."""
    if jax.process_count() == 1:
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(np.asarray(x))).sum(axis=0)


def shard_sizes(shards: TrainShards) -> np.ndarray:
    """(S,) int64 objects of every shard of the run (gathered from all processes)."""
    local = np.zeros(shards.num_shards, np.int64)
    for s, objs in shards.shards.items():
        local[s] = len(objs)
    return global_sum(local)


def label_counts(shards: TrainShards, num_classes: int) -> np.ndarray:
    """(C,) int64 training objects per class over all shards of the run."""
    local = np.zeros(num_classes, np.int64)
    for objs in shards.shards.values():
        local += np.bincount(objs.labels, minlength=num_classes)[:num_classes]
    return global_sum(local)


def check_batch_size(sizes: Sequence[int], batch_size: int) -> None:
    """ValueError unless every global batch of ``batch_size`` can be drawn from data shards of
    ``sizes`` training objects (each shard gives ``batch_size / len(sizes)`` rows); the checks
    :func:`sharded_train_batches` makes, before any work."""
    count = len(sizes)
    if batch_size % count:
        raise ValueError(
            f"train.batch_size={batch_size} does not split into {count} data shards"
        )
    if count == 1:
        if sizes[0] < batch_size:
            raise ValueError(
                f"train set has {sizes[0]} objects, fewer than train.batch_size={batch_size}; "
                "lower the batch size or use more frames"
            )
        return
    per_shard = batch_size // count
    smallest = int(np.argmin(sizes))
    if sizes[smallest] < per_shard:
        raise ValueError(
            f"data shard {smallest} has {sizes[smallest]} training objects, fewer than "
            f"train.batch_size / {count} shards = {per_shard}; lower the batch size or the "
            "number of shards, or use more frames"
        )


def sharded_train_batches(
    shards: TrainShards,
    batch_size: int,
    seed: int,
    epoch: int,
    sizes: Sequence[int] | None = None,
):
    """This process's rows of every global training batch of one epoch (see the module
    docstring): shard s is shuffled from ``(seed, epoch, s)`` (S = 1: ``(seed, epoch)``, the
    order of ``input_pipeline.train_batches``), global batch i is the concatenation over s of
    shard s's batch i of ``batch_size / S`` objects, and a process yields the part of its
    shards (consecutive in s). ``sizes``: every shard's object count (default: this process's
    shards, which must then be all of them)."""
    count = shards.num_shards
    if batch_size % count:
        raise ValueError(
            f"train.batch_size={batch_size} does not split into {count} data shards"
        )
    if count == 1:
        yield from input_pipeline.train_batches(shards.shards[0], batch_size, seed, epoch)
        return
    if sizes is None:
        if len(shards.shards) != count:
            raise ValueError("sizes of the shards of the other processes are needed")
        sizes = [len(shards.shards[s]) for s in range(count)]
    per_shard = batch_size // count
    smallest = int(np.argmin(sizes))
    if sizes[smallest] < per_shard:
        raise ValueError(
            f"data shard {smallest} has {sizes[smallest]} training objects, fewer than "
            f"train.batch_size / {count} shards = {per_shard}; lower the batch size or the "
            "number of shards, or use more frames"
        )
    steps = int(min(sizes)) // per_shard
    mine = sorted(shards.shards)
    orders = {
        s: np.random.default_rng([seed, epoch, s]).permutation(len(shards.shards[s]))
        for s in mine
    }
    for i in range(steps):
        parts = [
            take_objects(shards.shards[s], orders[s][i * per_shard : (i + 1) * per_shard])
            for s in mine
        ]
        yield {
            k: np.concatenate([getattr(p, attr) for p in parts])
            for k, attr in (
                ("points", "points"),
                ("mask", "mask"),
                ("globals", "globals"),
                ("labels", "labels"),
            )
        }
