"""Multi-process training: 2 local processes (``jax.distributed``, CPU, gloo collectives) train
the same epoch as one process with the same data shards.

The data goes through the real ``occjax.datasets.prepare_datasets`` (splits from ImageSets
files, data shards by frame, the multi-process preprocessing phases) with
``occjax.preprocess.preprocess_frames`` replaced by a fake that serves a small in-memory set
and records which frames each process asked for: each process must load only its share of the
training frames.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import shapes_dataset, tiny_config  # noqa: E402
from xla_options import xla_flags  # noqa: E402

from occjax import input_pipeline, parallel, preprocess, train  # noqa: E402

SHARDS = 2
SPLIT_SIZES = {"train": 96, "val": 48, "test": 48}  # objects; 4 per frame
FIRST_FRAME = {"train": 0, "val": 100, "test": 200}


def toy_splits() -> dict[str, input_pipeline.Objects]:
    """The three splits, 4 objects per frame, frame ids disjoint between splits."""
    out = {}
    for seed, (name, n) in enumerate(SPLIT_SIZES.items()):
        objs = shapes_dataset(n, 32, seed)
        ids = np.array([f"{FIRST_FRAME[name] + i // 4:06d}" for i in range(n)])
        out[name] = dataclasses.replace(objs, frame_ids=ids)
    return out


def write_kitti_root(root: Path) -> Path:
    """A KITTI-format folder with just the ImageSets the splits come from."""
    (root / "training" / "velodyne").mkdir(parents=True, exist_ok=True)
    (root / "ImageSets").mkdir(exist_ok=True)
    for name, objs in toy_splits().items():
        frames = list(dict.fromkeys(objs.frame_ids.tolist()))
        (root / "ImageSets" / f"{name}.txt").write_text("\n".join(frames) + "\n")
        for frame in frames:  # the split files must name frames with a scan
            (root / "training" / "velodyne" / f"{frame}.bin").touch()
    return root


def fake_preprocess(calls: list):
    """A stand-in for preprocess_frames: the toy objects of the requested frames
    (``shard=(i, n)``: frames [i::n]) as the cache's per-object arrays; calls are recorded."""
    by_frame: dict[str, list[tuple[input_pipeline.Objects, int]]] = {}
    for objs in toy_splits().values():
        for i, fid in enumerate(objs.frame_ids.tolist()):
            by_frame.setdefault(fid, []).append((objs, i))

    def fake(root, frame_ids, settings, *, cache_dir, shard=(0, 1), desc="", **kwargs):
        index, count = shard
        mine = list(frame_ids)[index::count]
        calls.append({"frames": mine, "shard": list(shard), "desc": desc})
        rows = [r for fid in mine for r in by_frame[fid]]
        pick = lambda attr: np.stack([getattr(o, attr)[i] for o, i in rows])  # noqa: E731
        m = len(rows)
        fake.last_stats = {"computed": 0, "cached": len(mine), "folder": str(cache_dir)}
        return {
            "points_occ": pick("points"),
            "mask_occ": pick("mask"),
            "class_id": pick("labels"),
            "occluded": pick("occluded"),
            "frame_id": pick("frame_ids"),
            "index": pick("index"),
            "box": np.zeros((m, 7), np.float32),
            "n_points": np.full(m, 10, np.int32),
            "overflow": np.zeros(m, np.int32),
        }

    fake.last_stats = {}
    return fake


def make_config(root: Path, cache_dir: Path):
    """tiny_config with the data, ground, occlusion and sampling sections prepare_datasets reads."""
    import ml_collections

    from occjax.ground import GroundConfig
    from occjax.occlusion import OcclusionConfig

    cfg = tiny_config(num_classes=5, epochs=1)  # a KITTI source takes 5 or 7 classes
    cfg.train.lr = 1e-4  # Adam's first steps are ~lr * sign(g): keep last-bit sign flips small
    cfg.data.update(
        {
            "source": "kitti",
            "kitti_root": str(root),
            "cache_dir": str(cache_dir),
            "person_sitting": "drop",
            "split_seed": 0,
            "val_fraction": 0.15,
            "test_fraction": 0.25,
            "max_train_frames": 0,
            "max_val_frames": 0,
            "max_test_frames": 0,
            "shards": SHARDS,
        }
    )
    cfg.ground_method = "gp"
    cfg.ground = ml_collections.ConfigDict(dataclasses.asdict(GroundConfig()))
    cfg.occlusion = ml_collections.ConfigDict(dataclasses.asdict(OcclusionConfig()))
    cfg.sampling = ml_collections.ConfigDict(
        {"num_points": 32, "occluded_fraction": 0.5, "seed": 0}
    )
    return cfg


WORKER = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    sys.path.insert(0, {tests!r})
    import jax
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # jax 0.10's default
    import test_distributed as t
    from occjax import preprocess, train
    pid = int(sys.argv[1])
    calls = []
    preprocess.preprocess_frames = t.fake_preprocess(calls)
    cfg = t.make_config(Path({root!r}), Path({cache!r}))
    cfg.data.shards = 0  # S = the process count
    cfg.distributed.update(initialize=True, coordinator_address={address!r}, num_processes=2,
                           process_id=pid)
    out = train.train_and_evaluate(cfg, {workdir!r}, stop_after_epoch=1, progress=False)
    assert out == {{}}
    assert jax.process_count() == 2 and len(jax.devices()) == 2, jax.devices()
    print("RESULT" + json.dumps(calls))
    """
)


LATE = textwrap.dedent(
    """
    import sys, time
    import jax
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize({address!r}, num_processes=2, process_id=int(sys.argv[1]))
    import jax.numpy as jnp
    from jax.experimental import multihost_utils
    from occjax import parallel
    jnp.zeros(1).block_until_ready()  # the backend started (as an import or the data may)
    with parallel.barrier_after("data"):
        if jax.process_index() == 0:
            time.sleep({late_s})  # e.g. generating the data the others wait for
            if {fail!r}:
                raise FileNotFoundError({fail!r})
    total = multihost_utils.process_allgather(jnp.ones(1) * (jax.process_index() + 1))
    print("RESULT", float(total.sum()))
    """
)


def start_processes(code: str, count: int = 2) -> list[subprocess.Popen]:
    """``python -c code <process id>`` for each process, on one CPU device each (no device
    count from the caller's XLA_FLAGS; the suite's compiler options), without the XLA cache."""
    env = dict(os.environ, XLA_FLAGS=xla_flags(), JAX_PLATFORMS="cpu",
               JAX_ENABLE_COMPILATION_CACHE="false")
    return [subprocess.Popen([sys.executable, "-c", code, str(pid)], env=env, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            for pid in range(count)]


def run_late(late_s: float, fail: str = "") -> list[tuple[int, str, str]]:
    """(exit code, stdout, stderr) of the two LATE processes."""
    procs = start_processes(
        LATE.format(address=f"127.0.0.1:{free_port()}", late_s=late_s, fail=fail))
    try:
        outs = [proc.communicate(timeout=150) for proc in procs]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
    return [(proc.returncode, out, err) for proc, (out, err) in zip(procs, outs, strict=True)]


def test_a_barrier_waits_for_a_process_longer_than_the_collectives_set_up():
    """Process 0 reaches the barrier 35 s after the other (it generates the data, say): a device
    collective as the barrier fails its gloo set-up after 30 s (``DEADLINE_EXCEEDED``, what
    this test gave with ``multihost_utils.sync_global_devices``); ``parallel.barrier`` waits,
    and the collectives work after it."""
    for pid, (code, out, err) in enumerate(run_late(35)):
        assert code == 0, f"process {pid}:\n{err[-3000:]}"
        assert out.split("RESULT", 1)[1].split() == ["3.0"], out


def test_an_error_before_a_barrier_is_raised_in_every_process():
    """Process 0 fails before the barrier (a missing KITTI folder, say): the other raises its
    error at the barrier at once, instead of waiting for it."""
    t0 = time.perf_counter()
    (code0, _, err0), (code1, out1, err1) = run_late(0, fail="no KITTI at /nowhere")
    assert code0 != 0 and "FileNotFoundError: no KITTI at /nowhere" in err0
    assert code1 != 0 and "RESULT" not in out1
    assert ("process 0 failed: FileNotFoundError: no KITTI at /nowhere (before barrier 'data')"
            in err1), err1[-3000:]
    assert time.perf_counter() - t0 < 60  # not a heartbeat's or the shutdown's timeout


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def saved_params(workdir: Path, cfg) -> dict[str, np.ndarray]:
    from occjax.checkpoints import Checkpoints, named_leaves

    model_def, params, stats = train.build_model(cfg, jax.random.key(0))
    tx, _ = train.make_optimizer(cfg.train)
    ckpt = Checkpoints(workdir, read_only=True)
    try:
        state, meta = ckpt.restore(1, train.init_state(params, stats, tx))
    finally:
        ckpt.close()
    assert meta["epoch"] == 1
    return {
        k: np.asarray(v)
        for part in (state.params, state.batch_stats)
        for k, v in named_leaves(part).items()
    }


def metrics_lines(workdir: Path) -> list[dict]:
    return [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]


def test_shard_batches_do_not_depend_on_the_process_count():
    """Global batch i = the shards' batches i, in shard order; S = 1 is train_batches."""
    objs = toy_splits()["train"]
    one = list(parallel.sharded_train_batches(parallel.TrainShards(1, {0: objs}), 16, 3, 2))
    ref = list(input_pipeline.train_batches(objs, 16, 3, 2))
    assert len(one) == len(ref) == 6
    for a, b in zip(one, ref, strict=True):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    parts = parallel.shard_objects(objs, SHARDS)
    frames = list(dict.fromkeys(objs.frame_ids.tolist()))
    for s, part in enumerate(parts):
        assert set(part.frame_ids.tolist()) == set(frames[s::SHARDS])
    whole = list(parallel.sharded_train_batches(parallel.train_shards(objs, SHARDS), 16, 3, 2))
    per_process = [
        list(parallel.sharded_train_batches(parallel.TrainShards(SHARDS, {s: parts[s]}), 16, 3, 2,
                                         sizes=[len(p) for p in parts]))
        for s in range(SHARDS)
    ]
    assert len(whole) == 6
    for i, batch in enumerate(whole):
        for k in batch:
            np.testing.assert_array_equal(
                batch[k], np.concatenate([per_process[s][i][k] for s in range(SHARDS)])
            )
    with pytest.raises(ValueError, match="does not split into 2 data shards"):
        next(parallel.sharded_train_batches(parallel.train_shards(objs, SHARDS), 15, 3, 2))


def test_two_processes_train_the_single_process_epoch(tmp_path, monkeypatch):
    root = write_kitti_root(tmp_path / "kitti")
    cache = tmp_path / "cache"
    # two processes, each loading only its shard of the training frames (started first: they
    # compile while this process runs the single-process reference)
    address = f"127.0.0.1:{free_port()}"
    workdir = tmp_path / "two"
    code = WORKER.format(tests=str(Path(__file__).parent), root=str(root), cache=str(cache),
                         address=address, workdir=str(workdir))
    t0 = time.perf_counter()
    procs = start_processes(code)
    try:
        # one process, the same two data shards
        calls: list = []
        monkeypatch.setattr(preprocess, "preprocess_frames", fake_preprocess(calls))
        cfg = make_config(root, cache)
        assert train.train_and_evaluate(cfg, tmp_path / "one", stop_after_epoch=1,
                                        progress=False) == {}
        one_s = time.perf_counter() - t0
        outs = [proc.communicate(timeout=300) for proc in procs]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
    two_s = time.perf_counter() - t0
    failed = [f"process {pid} (exit {proc.returncode}):\n{err[-3000:]}"
              for pid, (proc, (_, err)) in enumerate(zip(procs, outs, strict=True))
              if proc.returncode != 0]
    assert not failed, "\n".join(failed)  # every failing process's error: one may cause another's
    train_frames = (root / "ImageSets" / "train.txt").read_text().split()
    assert [c["shard"] for c in calls if c["desc"].startswith("preprocess train")] == [
        [0, 2], [1, 2]]
    worker_calls = [json.loads(out.split("RESULT", 1)[1]) for out, _ in outs]
    for pid, wcalls in enumerate(worker_calls):
        trained = [f for c in wcalls if c["desc"].startswith("preprocess train") for f in
                   c["frames"]]
        assert trained == train_frames[pid::2], pid  # only its share of the training frames
        for name in ("val", "test"):
            frames = (root / "ImageSets" / f"{name}.txt").read_text().split()
            mine = [c for c in wcalls if c["desc"].startswith(f"preprocess {name}")]
            # its share into the cache, then the whole split (from the cache)
            assert [c["frames"] for c in mine] == [frames[pid::2], frames], (pid, name)

    # the same epoch: parameters and batch statistics to float tolerance. The sums over the
    # batch are associated differently (one device / two processes), and Adam's normalised
    # step turns last-bit differences of a gradient that is ~0 (biases ahead of a batch norm)
    # into up to lr per step: those may differ by 2 lr steps, everything else must agree.
    a, b = saved_params(tmp_path / "one", cfg), saved_params(workdir, cfg)
    assert a.keys() == b.keys() and len(a) > 10
    (la,), (lb,) = metrics_lines(tmp_path / "one"), metrics_lines(workdir)
    steps = la["train_steps"]
    assert steps == lb["train_steps"] == 6
    bound = 2 * cfg.train.lr * steps
    close = total = 0
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=0, atol=bound + 1e-6, err_msg=k)
        close += int(np.sum(np.abs(b[k] - a[k]) <= 1e-6 + 1e-5 * np.abs(a[k])))
        total += a[k].size
    assert close >= 0.95 * total, (close, total)
    for k in ("train_loss", "train_accuracy", "val_overall_accuracy"):
        np.testing.assert_allclose(lb[k], la[k], rtol=1e-5, err_msg=k)
    # only process 0 wrote the workdir's files
    assert sorted(p.name for p in workdir.iterdir()) == sorted(
        p.name for p in (tmp_path / "one").iterdir())
    print(f"single process done after {one_s:.1f} s, two processes after {two_s:.1f} s")
