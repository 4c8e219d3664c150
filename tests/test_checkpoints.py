"""Checkpoints and workdirs: a SIGKILL at any instant never wedges a run, reruns keep
config.json, a checkpoint that does not fit its config is named, one run per workdir."""

from __future__ import annotations

import json
import os
import signal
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

from occjax import train  # noqa: E402
from occjax.checkpoints import CheckpointMismatch, Checkpoints  # noqa: E402

RUN = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_compilation_cache_dir", {cache!r})
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    sys.path.insert(0, {tests!r})
    from train_helpers import shapes_dataset, tiny_config
    from occjax import train
    data = {{"train": shapes_dataset(96, 32, 0), "val": shapes_dataset(48, 32, 1),
             "test": shapes_dataset(48, 32, 2)}}
    res = train.train_and_evaluate(tiny_config(epochs={epochs}), {workdir!r}, datasets=data,
                                   progress=False)
    print("RESULT" + json.dumps(res["test"]))
    """
)


def _script(workdir: Path, cache: Path, epochs: int) -> list[str]:
    code = RUN.format(cache=str(cache), tests=str(Path(__file__).parent), epochs=epochs,
                      workdir=str(workdir))
    return [sys.executable, "-c", code]


def _epochs_logged(workdir: Path) -> int:
    try:
        return len((workdir / "metrics.jsonl").read_text().splitlines())
    except FileNotFoundError:  # not written yet, or just removed by a run starting afresh
        return 0


def test_sigkill_anywhere_then_rerun_equals_uninterrupted(tmp_path):
    """A real training process is SIGKILLed at many points of its epoch loop (mid-epoch, while
    saving, between the metrics line and the checkpoint); each rerun resumes, and the final
    results equal an uninterrupted run's."""
    cache, epochs = tmp_path / "xla", 4
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
    ref = subprocess.run(_script(tmp_path / "ref", cache, epochs), env=env, capture_output=True,
                         text=True, timeout=300)
    assert ref.returncode == 0, ref.stderr[-3000:]
    expected = json.loads(ref.stdout.split("RESULT", 1)[1])

    workdir = tmp_path / "killed"
    kills = 0
    # (epochs logged before the kill, then a delay in s): spread over the loop and the saves
    for after, delay in ((0, 0.0), (1, 0.02), (2, 0.0), (2, 0.05)):
        proc = subprocess.Popen(_script(workdir, cache, epochs), env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        deadline = time.time() + 120
        while _epochs_logged(workdir) <= after and proc.poll() is None and time.time() < deadline:
            time.sleep(0.002)
        time.sleep(delay)
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.communicate(timeout=60)
    assert kills >= 3
    final = subprocess.run(_script(workdir, cache, epochs), env=env, capture_output=True,
                           text=True, timeout=300)
    assert final.returncode == 0, final.stderr[-3000:]
    assert json.loads(final.stdout.split("RESULT", 1)[1]) == expected
    lines = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == list(range(1, epochs + 1))


def _data():
    return {"train": shapes_dataset(48, 16, 0), "val": shapes_dataset(16, 16, 1),
            "test": shapes_dataset(16, 16, 2)}


def test_rerun_keeps_config_json_and_extends_epochs(tmp_path):
    cfg = tiny_config(epochs=2)
    train.train_and_evaluate(cfg, tmp_path, datasets=_data(), progress=False)
    before = (tmp_path / "config.json").read_text()
    train.train_and_evaluate(cfg, tmp_path, datasets=_data(), progress=False)
    assert (tmp_path / "config.json").read_text() == before
    assert json.loads(before)["train"]["epochs"] == 2
    longer = tiny_config(epochs=3)  # only train.epochs may change: the run is extended
    train.train_and_evaluate(longer, tmp_path, datasets=_data(), progress=False)
    assert json.loads((tmp_path / "config.json").read_text())["train"]["epochs"] == 3
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 3
    # the two newest (3, 2) and best are what is kept, nothing else
    ckpt = Checkpoints(tmp_path, read_only=True)
    steps = ckpt.manager.all_steps()
    best = max(json.loads(x)["val_mean_class_accuracy"]
               for x in (tmp_path / "metrics.jsonl").read_text().splitlines())
    assert {2, 3} <= set(steps) and ckpt.best_epoch() in steps and len(steps) <= 3
    assert ckpt._meta(ckpt.best_epoch())["metrics"]["val_mean_class_accuracy"] == best
    ckpt.close()


def test_checkpoint_that_does_not_fit_the_config_is_named(tmp_path):
    cfg = tiny_config(epochs=1)
    train.train_and_evaluate(cfg, tmp_path, datasets=_data(), progress=False)
    other = tiny_config(epochs=1)
    other.input = "raw"  # 3 input channels instead of 4
    model_def, params, stats = train.build_model(other, jax.random.key(0))
    tx, _ = train.make_optimizer(other.train)
    ckpt = Checkpoints(tmp_path, read_only=True)
    with pytest.raises(CheckpointMismatch, match=r"input_tnet.*\(4, .*config \(3, "):
        ckpt.restore(ckpt.best_epoch(), train.init_state(params, stats, tx))
    ckpt.close()


def test_a_second_run_on_a_locked_workdir_is_refused(tmp_path):
    lock = train.WorkdirLock(tmp_path)
    try:
        with pytest.raises(RuntimeError, match="in use by another run"):
            train.train_and_evaluate(tiny_config(epochs=1), tmp_path, datasets=_data(),
                                     progress=False)
    finally:
        lock.release()
    train.train_and_evaluate(tiny_config(epochs=1), tmp_path, datasets=_data(), progress=False)


def test_eval_output_does_not_depend_on_dropout(tmp_path):
    """Eval mode uses no dropout: the same parameters give the same probabilities whatever the
    dropout rate (dropout active at evaluation would change them)."""
    objs = shapes_dataset(16, 16, 0)
    batch = {"points": objs.points, "mask": objs.mask, "globals": objs.globals}
    probs = []
    for rate in (0.0, 0.3, 0.9):
        cfg = tiny_config()
        cfg.model.dropout_rate = rate
        model_def, params, stats = train.build_model(cfg, jax.random.key(0))
        tx, _ = train.make_optimizer(cfg.train)
        state = train.init_state(params, stats, tx)
        probs.append(np.asarray(jax.jit(train.make_eval_step(model_def))(state, batch)))
    np.testing.assert_array_equal(probs[0], probs[1])
    np.testing.assert_array_equal(probs[0], probs[2])
    assert not np.allclose(probs[0], probs[0][:1])  # not a constant output


def _two_saved_epochs(root: Path):
    from occjax.checkpoints import TrainState

    rng = np.random.default_rng(0)
    state = TrainState(np.int32(3), {"a": rng.normal(size=4000).astype(np.float32)},
                       {"m": np.ones(4, np.float32)},
                       {"mu": rng.normal(size=4000).astype(np.float32)})
    ckpt = Checkpoints(root)
    for epoch in (1, 2):  # epoch 1 the best: both kept
        ckpt.save(epoch, state, {"epoch": epoch, "best": {"epoch": 1},
                                 "metrics": {"epoch": epoch, "val_mean_class_accuracy": 0.5}})
    ckpt.close()
    return state


def _flip_bit(path: Path, pos: int) -> None:
    data = bytearray(path.read_bytes())
    data[pos] ^= 0x10
    path.write_bytes(bytes(data))


def test_a_flipped_bit_in_the_latest_epoch_is_detected_and_skipped(tmp_path):
    """One flipped bit in the array data of the newest epoch: its restore raises
    CheckpointCorrupt naming the epoch and the array; a resume takes the epoch before, says
    which one it skipped, and setting that epoch aside lets the run save it again."""
    from occjax.checkpoints import CheckpointCorrupt

    state = _two_saved_epochs(tmp_path)
    data = tmp_path / "checkpoints" / "2" / "state" / "ocdbt.process_0" / "d"
    biggest = max(data.iterdir(), key=lambda p: p.stat().st_size)
    _flip_bit(biggest, biggest.stat().st_size // 2)
    ckpt = Checkpoints(tmp_path)
    with pytest.raises(CheckpointCorrupt, match=r"checkpoints/2/state is damaged: 1 array\(s\)"
                                                r" differ from the BLAKE2b digests"):
        ckpt.restore(2, state)
    (restored, meta), skipped = ckpt.restore_latest(state)
    assert meta["epoch"] == 1 and len(skipped) == 1 and "checkpoints/2/state" in skipped[0]
    np.testing.assert_array_equal(restored.params["a"], state.params["a"])
    assert ckpt.set_aside(1) == tmp_path / "checkpoints_damaged"
    assert ckpt.manager.all_steps() == [1] and (tmp_path / "checkpoints_damaged" / "2").is_dir()
    ckpt.close()


@pytest.mark.parametrize("name", ["meta/metadata", "state/_METADATA"])
def test_damaged_checkpoint_metadata_is_named(tmp_path, name):
    """A metadata file cut short: the error names it; a resume falls back to the epoch before;
    every epoch damaged is an error naming them, not a fresh start."""
    from occjax.checkpoints import CheckpointCorrupt

    state = _two_saved_epochs(tmp_path)
    for epoch in (2, 1):
        path = tmp_path / "checkpoints" / str(epoch) / name
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
        ckpt = Checkpoints(tmp_path, read_only=True)
        with pytest.raises(CheckpointCorrupt, match=f"{path} cannot be read"):
            ckpt.restore(epoch, state)
        if epoch == 2:
            assert ckpt.restore_latest(state)[0][1]["epoch"] == 1
        else:
            with pytest.raises(CheckpointCorrupt, match="every saved epoch is damaged"):
                ckpt.restore_latest(state)
        ckpt.close()


def test_ctrl_c_during_a_save_waits_for_the_commit(tmp_path, monkeypatch):
    """SIGINT arriving while orbax writes an epoch: the epoch is committed whole, then the
    KeyboardInterrupt is raised (no half-written epoch, no writer thread left behind)."""
    state = _two_saved_epochs(tmp_path)
    ckpt = Checkpoints(tmp_path)
    real_save = ckpt.manager.save

    def save_interrupted(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)  # delivered at once to the main thread
        time.sleep(0.05)
        return real_save(*args, **kwargs)

    monkeypatch.setattr(ckpt.manager, "save", save_interrupted)
    with pytest.raises(KeyboardInterrupt):
        ckpt.save(3, state, {"epoch": 3, "best": {"epoch": 1},
                             "metrics": {"epoch": 3, "val_mean_class_accuracy": 0.5}})
    assert 3 in ckpt.manager.all_steps()
    assert ckpt.restore(3, state)[1]["epoch"] == 3
    ckpt.close()


def test_a_full_disk_during_a_save_is_one_error_naming_the_epoch(tmp_path, monkeypatch):
    """A write failing with EFBIG / ENOSPC inside orbax: one OSError naming the epoch's folder
    with its errno."""
    import errno

    state = _two_saved_epochs(tmp_path)
    ckpt = Checkpoints(tmp_path)

    def full(*args, **kwargs):
        raise ValueError("OUT_OF_RANGE: Error writing ... Failed to write 80186 bytes to file 4: "
                         "File too large [os_error_code='27']")

    monkeypatch.setattr(ckpt.manager, "save", full)
    with pytest.raises(OSError) as info:
        ckpt.save(3, state, {"epoch": 3, "best": {"epoch": 1},
                             "metrics": {"epoch": 3, "val_mean_class_accuracy": 0.5}})
    assert info.value.errno == errno.EFBIG and info.value.filename == str(
        tmp_path / "checkpoints" / "3")
    ckpt.close()
