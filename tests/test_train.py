"""Training: learning on a separable toy set, resume equivalence, non-finite losses, sharding."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import shapes_dataset, tiny_config  # noqa: E402

from occjax import input_pipeline, parallel, train  # noqa: E402

TIMING = ("samples_per_second", "train_seconds")


def _datasets(num_points: int = 32):
    return {
        "train": shapes_dataset(96, num_points, 0),
        "val": shapes_dataset(48, num_points, 1),
        "test": shapes_dataset(48, num_points, 2),
    }


def _lines(workdir: Path) -> list[dict]:
    rows = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("full")
    results = train.train_and_evaluate(
        tiny_config(epochs=6), workdir, datasets=_datasets(), progress=False
    )
    return workdir, results


def test_training_learns_separable_shapes(full_run):
    workdir, results = full_run
    lines = _lines(workdir)
    assert [x["epoch"] for x in lines] == [1, 2, 3, 4, 5, 6]
    assert lines[-1]["train_loss"] < 0.8 * lines[0]["train_loss"]
    # 3 balanced classes: chance is 1/3
    assert results["test"]["overall"] >= 0.75
    assert results["test"]["mean_class"] >= 0.75
    assert results["majority_class_share"] == pytest.approx(1 / 3)
    for name in ("config.json", "results.json", "confusion_matrix.png", "per_class_accuracy.png"):
        assert (workdir / name).is_file(), name
    saved = json.loads((workdir / "results.json").read_text())
    assert saved["test"]["confusion"] == results["test"]["confusion"]
    assert sum(map(sum, saved["test"]["confusion"])) == 48


def test_interrupted_and_resumed_run_equals_uninterrupted(full_run, tmp_path):
    workdir, results = full_run
    cfg = tiny_config(epochs=6)
    assert (
        train.train_and_evaluate(
            cfg, tmp_path, datasets=_datasets(), stop_after_epoch=3, progress=False
        )
        == {}
    )
    assert [x["epoch"] for x in _lines(tmp_path)] == [1, 2, 3]
    # A crash after the metrics line of epoch 4 but before its checkpoint: the line is dropped.
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"epoch": 4, "train_loss": 123.0}) + "\n")
    resumed = train.train_and_evaluate(cfg, tmp_path, datasets=_datasets(), progress=False)
    assert _lines(tmp_path) == _lines(workdir)
    assert resumed["test"] == results["test"]
    assert resumed["best_epoch"] == results["best_epoch"]


def test_config_change_in_same_workdir_is_refused(full_run):
    workdir, _ = full_run
    cfg = tiny_config(epochs=6)
    cfg.train.lr = 0.5
    with pytest.raises(ValueError, match="different config.*train.lr"):
        train.train_and_evaluate(cfg, workdir, datasets=_datasets(), progress=False)


def test_non_finite_loss_names_the_step(tmp_path):
    with pytest.raises(FloatingPointError, match="at step 12 "):
        train.check_finite([1.0, 0.5, float("nan"), 0.1], first_step=10, epoch=3)
    data = _datasets()
    bad = dataclasses.replace(data["train"], points=np.full_like(data["train"].points, np.nan))
    with pytest.raises(
        FloatingPointError, match=r"non-finite training loss nan at step 0 \(epoch 1\)"
    ):
        train.train_and_evaluate(
            tiny_config(epochs=1), tmp_path, progress=False, datasets={**data, "train": bad}
        )


def test_class_weights_by_hand():
    labels = np.array([0, 0, 0, 1])  # counts 3, 1, 0
    np.testing.assert_allclose(train.class_weights(labels, 3, "none"), [1, 1, 1])
    # inverse: w_c ~ 1/n_c, normalised so that the mean weight over samples is 1: 4 / (2 n_c)
    np.testing.assert_allclose(train.class_weights(labels, 3, "inverse"), [4 / 6, 2.0, 0.0])
    w = train.class_weights(labels, 3, "sqrt_inverse")
    assert (w[:2] * [3, 1]).sum() == pytest.approx(4.0) and w[1] / w[0] == pytest.approx(3**0.5)


def test_learning_rate_step_decay_with_floor():
    cfg = tiny_config().train
    cfg.lr, cfg.batch_size, cfg.lr_decay_every_samples, cfg.lr_decay_rate = 1e-3, 10, 100, 0.1
    cfg.lr_min = 2e-6
    sched = train.learning_rate_schedule(cfg)
    got = [float(sched(s)) for s in (0, 9, 10, 19, 20, 30, 1000)]
    np.testing.assert_allclose(got, [1e-3, 1e-3, 1e-4, 1e-4, 1e-5, 2e-6, 2e-6], rtol=1e-5)


def test_augment_touches_only_valid_xyz():
    objs = shapes_dataset(8, 16, 0)
    pts, mask = jnp.asarray(objs.points), jnp.asarray(objs.mask)
    cfg = input_pipeline.AugmentConfig(rotate=True, scale_min=1.0, scale_max=1.0, jitter_sigma=0.0)
    out = np.asarray(input_pipeline.augment(jax.random.key(0), pts, mask, cfg))
    np.testing.assert_array_equal(out[..., 3], objs.points[..., 3])  # o never changes
    np.testing.assert_array_equal(out[~objs.mask], objs.points[~objs.mask])  # padding unchanged
    np.testing.assert_allclose(out[..., 2], objs.points[..., 2], atol=1e-6)  # rotation about z
    np.testing.assert_allclose(
        np.linalg.norm(out[..., :2], axis=-1),
        np.linalg.norm(objs.points[..., :2], axis=-1),
        atol=1e-5,
    )
    full = input_pipeline.AugmentConfig(
        rotate=True, scale_min=0.5, scale_max=2.0, jitter_sigma=0.05, jitter_clip=0.02
    )
    a = np.asarray(input_pipeline.augment(jax.random.key(1), pts, mask, full))
    b = np.asarray(input_pipeline.augment(jax.random.key(1), pts, mask, full))
    np.testing.assert_array_equal(a, b)  # explicit keys: reproducible
    np.testing.assert_array_equal(a[..., 3], objs.points[..., 3])
    assert not np.allclose(a[..., :3][objs.mask], objs.points[..., :3][objs.mask])


def test_batch_norm_train_vs_eval(full_run):
    """Train steps update running averages; eval uses them (a sample's output does not depend
    on the other samples of its batch)."""
    cfg = tiny_config()
    model_def, params, stats = train.build_model(cfg, jax.random.key(0))
    tx, _ = train.make_optimizer(cfg.train)
    aug = input_pipeline.AugmentConfig(**cfg.train.augment.to_dict())
    mesh = parallel.make_mesh()
    step, ev = train.compile_steps(
        mesh,
        train.make_train_step(
            model_def, tx, augment=aug, regularizer_weight=0.001, weights=np.ones(3)
        ),
        train.make_eval_step(model_def),
    )
    state = parallel.put_replicated(mesh, train.init_state(params, stats, tx))
    old_leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(state.batch_stats)]
    objs = shapes_dataset(16, 32, 0)
    batch = {"points": objs.points, "mask": objs.mask, "labels": objs.labels}
    new, out = step(state, parallel.put_batch(mesh, batch), jax.random.key(1))
    new_leaves = jax.tree_util.tree_leaves(new.batch_stats)
    assert any(not np.allclose(a, b) for a, b in zip(old_leaves, new_leaves, strict=True))
    assert int(new.step) == 1 and int(out["count"]) == 16
    a, b = shapes_dataset(32, 32, 0), shapes_dataset(32, 32, 9)
    mixed = {
        "points": np.concatenate([a.points[:4], b.points[4:]]),
        "mask": np.concatenate([a.mask[:4], b.mask[4:]]),
    }
    pa = np.asarray(ev(new, parallel.put_batch(mesh, {"points": a.points, "mask": a.mask})))
    pm = np.asarray(ev(new, parallel.put_batch(mesh, mixed)))
    np.testing.assert_allclose(pa[:4], pm[:4], atol=1e-5)
    assert not np.allclose(pa[4:], pm[4:], atol=1e-3)
    np.testing.assert_allclose(pa.sum(-1), 1.0, atol=1e-5)


SHARDED = textwrap.dedent(
    """
    import json, sys
    import jax, numpy as np
    sys.path.insert(0, {tests!r})
    from train_helpers import shapes_dataset, tiny_config
    from occjax import input_pipeline, parallel, train
    assert len(jax.devices()) == 4, jax.devices()
    cfg = tiny_config()
    cfg.train.lr = 1e-4  # Adam's first steps are ~lr * sign(g): keep last-bit sign flips small
    objs = shapes_dataset(64, 32, 0)
    out = {{}}
    for name, devices in (("one", jax.devices()[:1]), ("four", jax.devices())):
        model_def, params, stats = train.build_model(cfg, jax.random.key(0))
        tx, _ = train.make_optimizer(cfg.train)
        aug = input_pipeline.AugmentConfig(**cfg.train.augment.to_dict())
        mesh = parallel.make_mesh(devices)
        step, ev = train.compile_steps(
            mesh, train.make_train_step(model_def, tx, augment=aug, regularizer_weight=1e-3,
                                        weights=np.ones(3)), train.make_eval_step(model_def))
        state = parallel.put_replicated(mesh, train.init_state(params, stats, tx))
        rng = parallel.put_replicated(mesh, jax.random.key(5))
        losses = []
        for epoch in (1, 2):
            for batch in input_pipeline.train_batches(objs, 16, 0, epoch):
                batch = parallel.put_batch(mesh, batch)
                if name == "four":
                    assert len(batch["points"].sharding.device_set) == 4
                state, m = step(state, batch, rng)
                losses.append(float(m["loss"]))
        probs = train.probabilities(ev, state, objs, mesh, 16)
        out[name] = {{"losses": losses, "probs": probs.tolist()}}
    print("RESULT" + json.dumps(out))
    """
)


def test_sharded_and_single_device_training_agree():
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    code = SHARDED.format(tests=str(Path(__file__).parent))
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.split("RESULT", 1)[1])
    one, four = out["one"], out["four"]
    assert len(one["losses"]) == 8
    np.testing.assert_allclose(four["losses"][0], one["losses"][0], rtol=1e-5)
    np.testing.assert_allclose(four["losses"], one["losses"], rtol=1e-3)
    # Reassociated sums differ in the last bits; Adam's normalised steps and batch norm's running
    # variances amplify that a little in the final probabilities, never in the decisions.
    np.testing.assert_allclose(four["probs"], one["probs"], atol=2e-2)
    assert (np.argmax(four["probs"], 1) == np.argmax(one["probs"], 1)).all()
