"""Fine-tuning (train.init_from, train.freeze) and mixed training batches (data.mix_share)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import shapes_dataset, tiny_config  # noqa: E402

from occjax import finetune, input_pipeline, train  # noqa: E402
from occjax.checkpoints import Checkpoints, named_leaves  # noqa: E402


def _datasets(seed: int = 0):
    return {"train": shapes_dataset(48, 16, seed), "val": shapes_dataset(24, 16, seed + 1),
            "test": shapes_dataset(24, 16, seed + 2)}


def _best_params(workdir: Path, config) -> dict[str, np.ndarray]:
    model_def, params, stats = train.build_model(config, jax.random.key(0))
    tx, _ = train.make_optimizer(config.train)
    ckpt = Checkpoints(workdir, read_only=True)
    try:
        state, _ = ckpt.restore(ckpt.best_epoch(), train.init_state(params, stats, tx))
    finally:
        ckpt.close()
    return {k: np.asarray(v) for k, v in named_leaves(state.params).items()}


@pytest.fixture(scope="module")
def source_run(tmp_path_factory):
    """A workdir holding a config and one checkpoint of a model initialised with seed 1 (as a
    training run would save it; no training needed to test what is read back)."""
    from occjax import config as config_lib

    workdir = tmp_path_factory.mktemp("source")
    config = tiny_config(epochs=1)
    config.seed = 1
    _, params, stats = train.build_model(config, jax.random.key(1))
    state = train.init_state(params, stats, train.make_optimizer(config.train)[0])
    (workdir / "config.json").write_text(json.dumps(config_lib.to_json_dict(config)))
    ckpt = Checkpoints(workdir)
    ckpt.save(1, state, {"epoch": 1, "best": {"epoch": 1, "val_mean_class_accuracy": 0.5},
                         "metrics": {"epoch": 1, "val_mean_class_accuracy": 0.5}})
    ckpt.close()
    return workdir


def test_finetuned_run_starts_from_the_checkpoint_exactly(source_run, tmp_path):
    source = _best_params(source_run, tiny_config())
    # everything frozen: the fine-tuned run's parameters stay its initial ones, so its
    # checkpoint holds exactly the parameters it started from
    config = tiny_config(epochs=1)
    config.seed = 7  # another seed: a random initialisation would differ
    config.train.init_from = str(source_run)
    names = sorted({n.split(".")[0] for n in source})
    config.train.freeze = ",".join(names)
    results = train.train_and_evaluate(config, tmp_path / "all", datasets=_datasets(3),
                                       progress=False)
    tuned = _best_params(tmp_path / "all", config)
    assert tuned.keys() == source.keys()
    for k in source:
        np.testing.assert_array_equal(tuned[k], source[k], err_msg=k)
    assert results["init_from"]["workdir"] == str(source_run.resolve())
    saved = json.loads((tmp_path / "all" / "config.json").read_text())
    assert saved["train"]["init_from"] == str(source_run)


def test_a_checkpoint_that_does_not_fit_is_refused_by_name(source_run, tmp_path):
    config = tiny_config(epochs=1)
    config.train.init_from = str(source_run)
    config.model.width = 0.125
    _, params, stats = train.build_model(config, jax.random.key(0))
    like = train.init_state(params, stats, train.make_optimizer(config.train)[0])
    with pytest.raises(finetune.InitFromMismatch, match="model.width=0.0625, this one "
                                                     "model.width=0.125"):
        finetune.init_from_checkpoint(config, like)
    config.train.init_from = str(source_run.parent / "{config}{seed}")  # a template
    config.seed = 3
    assert finetune.init_from_workdir(config) == source_run.parent / "tiny3"
    config.train.init_from = str(tmp_path / "nowhere")
    with pytest.raises(finetune.InitFromMismatch, match="not a training workdir"):
        finetune.init_from_checkpoint(config, like)
    with pytest.raises(ValueError, match="'mlp9' names no parameter"):
        finetune.trainable_mask(params, "mlp1, mlp9")
    mask = named_leaves(finetune.trainable_mask(params, "mlp1"))
    assert {k for k, v in mask.items() if v == 0} == {k for k in mask if k.startswith("mlp1.")}


def _tagged(objects, tag):
    return input_pipeline.Objects(**{**objects.__dict__, "labels": np.full(len(objects), tag,
                                                                            np.int32)})


def test_mixed_batches_hold_the_stated_share():
    synthetic = _tagged(shapes_dataset(50, 8, 0), 0)  # label 0: synthetic, 1: real
    real = _tagged(shapes_dataset(7, 8, 1), 1)
    mixed = input_pipeline.MixedObjects((synthetic, real), (0.75, 0.25))
    assert input_pipeline.mixed_batch_counts(mixed.shares, 16) == [12, 4]
    batches = list(input_pipeline.mixed_train_batches(mixed, 16, seed=0, epoch=1))
    assert len(batches) == 50 // 12  # one pass over the synthetic objects
    for b in batches:
        assert (b["labels"] == 1).sum() == 4 and b["points"].shape == (16, 8, 4)
    # the real objects cycle: 4 passes' worth drawn, each pass a permutation of all 7
    assert list(input_pipeline.mixed_train_batches(mixed, 16, 0, 1))[0]["points"].tobytes() \
        == batches[0]["points"].tobytes()
    with pytest.raises(ValueError, match="too small"):
        input_pipeline.mixed_batch_counts((0.99, 0.01), 16)
    with pytest.raises(ValueError, match="sum to 1"):
        input_pipeline.MixedObjects((synthetic, real), (0.5, 0.25))
