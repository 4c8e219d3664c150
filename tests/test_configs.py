"""Configs: every one loads, round-trips through JSON, maps onto the dataclasses; names and
overrides fail clearly."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from occjax import config as config_lib
from occjax import datasets, preprocess

MODES = ("box_fill", "occ", "occ_obstacle", "occ_self", "raw", "raw_box")
EXPERIMENTS = tuple(sorted(f"kitti{n}_{m}" for n in (5, 7) for m in MODES))


def test_available_configs_are_the_experiments():
    assert config_lib.available_configs() == EXPERIMENTS


@pytest.mark.parametrize("name", EXPERIMENTS)
@pytest.mark.parametrize("arg", ["", "small", "paper"])
def test_config_loads_round_trips_and_maps_onto_dataclasses(name, arg):
    spec = f"{name}:{arg}" if arg else name
    cfg = config_lib.load_config(spec)
    assert cfg.config_name == name and cfg.config_arg == arg
    n, mode = int(name[5]), name.split("_", 1)[1]
    assert cfg.data.num_classes == n and cfg.input == mode
    assert cfg.model.matmul_dtype == "float32"  # the f32 model unless asked otherwise
    config_lib.validate_config(cfg)
    data = config_lib.to_json_dict(cfg)
    text = json.dumps(data)
    back = config_lib.from_json_dict(json.loads(text))
    assert config_lib.to_json_dict(back) == data
    # every ground / occlusion number of the config is a field of the dataclasses, and back
    settings = datasets.frame_settings(back)
    assert dataclasses.asdict(settings.ground) == cfg.ground.to_dict()
    assert dataclasses.asdict(settings.occlusion) == cfg.occlusion.to_dict()
    assert settings.num_points == cfg.sampling.num_points


def test_presets_differ_and_paper_is_full_width():
    default = config_lib.load_config("kitti7_occ")
    small = config_lib.load_config("kitti7_occ:small")
    paper = config_lib.load_config("kitti7_occ:paper")
    assert paper.model.width == 1.0 and paper.train.lr_decay_every_samples == 200_000
    assert small.train.epochs < default.train.epochs < paper.train.epochs


def test_unknown_name_lists_valid_ones():
    with pytest.raises(
        config_lib.ConfigError, match="unknown config 'kitti9'.*kitti5_occ, .*kitti7_raw"
    ):
        config_lib.load_config("kitti9")
    with pytest.raises(config_lib.ConfigError, match="unknown config 'common'"):
        config_lib.load_config("common")
    with pytest.raises(config_lib.ConfigError, match="unknown preset 'huge'"):
        config_lib.load_config("kitti7_occ:huge")


def test_unknown_name_at_cli_is_a_clear_error_without_traceback():
    proc = subprocess.run(
        [sys.executable, "-m", "occjax.train", "--config", "nope", "--workdir", "/tmp/unused"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "unknown config 'nope'" in proc.stderr and "kitti7_occ" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_overrides():
    cfg = config_lib.load_config(
        "kitti7_occ",
        [
            "train.epochs=3",
            "train.lr=1",
            "data.source='synthetic'",
            "occlusion.step=0.25",
            "train.augment.rotate=False",
            "data.kitti_root=/x/y",
        ],
    )
    assert cfg.train.epochs == 3 and cfg.train.lr == 1.0 and isinstance(cfg.train.lr, float)
    assert cfg.data.source == "synthetic" and cfg.occlusion.step == 0.25
    assert cfg.train.augment.rotate is False and cfg.data.kitti_root == "/x/y"
    with pytest.raises(
        config_lib.ConfigError, match="no key 'epoch' in train; keys there: .*epochs"
    ):
        config_lib.load_config("kitti7_occ", ["train.epoch=3"])
    with pytest.raises(config_lib.ConfigError, match="train.epochs is a int"):
        config_lib.load_config("kitti7_occ", ["train.epochs=many"])
    with pytest.raises(config_lib.ConfigError, match="not of the form"):
        config_lib.load_config("kitti7_occ", ["train.epochs"])


def test_command_line_both_override_styles():
    parser = config_lib.argument_parser("prog", "test")
    args, cfg = config_lib.parse_args(
        parser, ["--config", "kitti7_occ", "--set", "train.epochs=3", "--config.seed=2"])
    assert cfg.train.epochs == 3 and cfg.seed == 2 and args.config == "kitti7_occ"


def test_one_input_field_and_derived_keys_are_refused():
    """3D vs 4D is config.input alone: the keys that used to encode it are errors naming
    both keys; raw and occ share one preprocessing cache."""
    with pytest.raises(config_lib.ConfigError, match="model.input_dim.*input"):
        config_lib.load_config("kitti7_occ", ["model.input_dim=3"])
    with pytest.raises(config_lib.ConfigError, match="sampling.measured_only.*input"):
        config_lib.load_config("kitti7_occ", ["sampling.measured_only=True"])
    with pytest.raises(config_lib.ConfigError, match="input='bogus'"):
        config_lib.validate_config(config_lib.load_config("kitti7_occ", ["input='bogus'"]))
    raw, occ = config_lib.load_config("kitti7_raw"), config_lib.load_config("kitti5_occ")
    assert preprocess.cache_key("r", "training", datasets.frame_settings(raw)) == (
        preprocess.cache_key("r", "training", datasets.frame_settings(occ)))
    legacy = config_lib.to_json_dict(raw)
    del legacy["input"]
    legacy["model"]["input_dim"], legacy["sampling"]["measured_only"] = 3, True
    assert config_lib.from_json_dict(legacy).input == "raw"


@pytest.mark.parametrize("override, message", [
    ("train.batch_size=0", r"train.batch_size=0: must lie in \[1, inf\]"),
    ("train.batch_size=-1", "train.batch_size=-1"),
    ("train.epochs=0", "train.epochs=0"),
    ("train.epochs=2.5", "train.epochs=2.5: must be an integer"),
    ("eval.batch_size=0", "eval.batch_size=0"),
    ("sampling.num_points=0", "sampling.num_points=0"),
    ("train.lr=-1.0", "train.lr=-1.0"),
    ("sampling.occluded_fraction=1.5", r"sampling.occluded_fraction=1.5: must lie in \[0.0, 1.0\]"),
    ("model.width=0.0", "model.width"),
    ("occlusion.step=0.0", "occlusion.step"),
    ("occlusion.max_pool_rays=0", "occlusion.max_pool_rays"),
    ("train.augment.scale_min=1.5", "scale_min=1.5 exceeds"),
    ("data.source='nas'", "data.source='nas'"),
    ("model.name='resnet'", "model.name='resnet'"),
    ("model.matmul_dtype='float16'", "model.matmul_dtype='float16': must be one of float32, "
                                     "bfloat16"),
])
def test_bad_numbers_are_refused_before_any_work(override, message):
    cfg = config_lib.load_config("kitti7_occ", [override])
    with pytest.raises(config_lib.ConfigError, match=message):
        config_lib.validate_config(cfg)


def test_train_cli_exits_2_fast_on_a_bad_config(tmp_path):
    import time

    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "occjax.train", "--config", "kitti7_occ",
                           "--workdir", str(tmp_path), "--set", "train.batch_size=0"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "train.batch_size=0" in proc.stderr
    assert "Traceback" not in proc.stderr and time.perf_counter() - t0 < 30
    assert not any(tmp_path.iterdir())  # nothing written


def test_matmul_dtype_is_pointnet_only():
    """model.matmul_dtype='bfloat16' is PointNet's; DGCNN with it is a ConfigError naming the
    field from validate_config; make_model (below the config) raises a ValueError naming it."""
    import jax

    from occjax.models import make_model

    cfg = config_lib.load_config("kitti7_occ:small", ["model.matmul_dtype=bfloat16"])
    assert cfg.model.matmul_dtype == "bfloat16"
    config_lib.validate_config(cfg)
    cfg = config_lib.load_config("kitti7_occ:small", ["model.name=dgcnn",
                                                      "model.matmul_dtype=bfloat16"])
    with pytest.raises(config_lib.ConfigError, match="model.matmul_dtype='bfloat16'.*dgcnn"):
        config_lib.validate_config(cfg)
    with pytest.raises(ValueError, match="model.matmul_dtype"):
        make_model(cfg.model, input_dim=4, num_classes=7, global_dim=0, key=jax.random.key(0))
    with pytest.raises(config_lib.ConfigError, match="model.matmul_dtype is a str"):
        config_lib.load_config("kitti7_occ", ["model.matmul_dtype=16"])


def test_bfloat16_config_builds_and_trains_one_step():
    """A config with model.matmul_dtype='bfloat16' builds through occjax.train and takes one
    train step (width 0.125, batch 4, 64 points): finite loss, f32 parameters that moved."""
    import jax
    import numpy as np

    sys.path.insert(0, str(Path(__file__).parent))
    from train_helpers import shapes_dataset

    from occjax import input_pipeline, parallel, train

    cfg = config_lib.load_config("kitti7_occ:small", ["model.matmul_dtype=bfloat16"])
    config_lib.validate_config(cfg)
    assert (cfg.model.width, cfg.sampling.num_points) == (0.125, 64)
    model_def, params, stats = train.build_model(cfg, jax.random.key(0))
    assert model_def.train_graph is not None
    tx, _ = train.make_optimizer(cfg.train)
    step = jax.jit(train.make_train_step(
        model_def, tx, augment=input_pipeline.AugmentConfig(**cfg.train.augment.to_dict()),
        regularizer_weight=float(cfg.model.regularizer_weight), weights=np.ones(7, np.float32)))
    mesh = parallel.make_mesh(jax.devices()[:1])
    state = parallel.put_replicated(mesh, train.init_state(params, stats, tx))
    objs = shapes_dataset(4, 64, 0)
    batch = {"points": objs.points, "mask": objs.mask, "labels": objs.labels}
    new, out = step(state, parallel.put_batch(mesh, batch), jax.random.key(1))
    assert np.isfinite(float(out["loss"])) and int(out["count"]) == 4
    leaves = jax.tree.leaves(new.params)
    assert {x.dtype for x in leaves} == {np.dtype("float32")}
    assert any(not np.array_equal(a, b)
               for a, b in zip(jax.tree.leaves(params), leaves, strict=True))


def test_workdir_made_before_a_field_was_added_resumes(tmp_path):
    """A run's config.json from before ``model.matmul_dtype`` existed resumes with the same
    config (the field's neutral default), and not with another value of it."""
    from occjax.workdir import check_workdir_config

    current = json.loads(config_lib.load_config("kitti7_occ").to_json())
    old = json.loads(json.dumps(current))
    del old["model"]["matmul_dtype"]
    (tmp_path / "config.json").write_text(json.dumps(old))
    check_workdir_config(tmp_path, current)  # no error
    other = json.loads(json.dumps(current))
    other["model"]["matmul_dtype"] = "bfloat16"
    with pytest.raises(ValueError, match="differs at model.matmul_dtype"):
        check_workdir_config(tmp_path, other)


def test_box_noise_fields_are_checked_and_old_workdirs_resume(tmp_path):
    from occjax import datasets
    from occjax.data.boxes import BoxNoise
    from occjax.workdir import check_workdir_config

    cfg = config_lib.load_config("kitti7_occ", [
        "data.box_noise.centre_m=0.2", "data.box_noise.yaw_deg=5", "data.box_noise.seed=3"])
    config_lib.validate_config(cfg)
    assert datasets.data_box_noise(cfg.data) == (BoxNoise(0.2, 0.0, 5.0), 3)
    assert datasets.data_box_noise(config_lib.load_config("kitti7_occ").data) is None
    with pytest.raises(config_lib.ConfigError, match="data.box_noise.size_frac=-0.1"):
        config_lib.validate_config(config_lib.load_config("kitti7_occ",
                                                          ["data.box_noise.size_frac=-0.1"]))
    current = json.loads(config_lib.load_config("kitti7_occ").to_json())
    old = json.loads(json.dumps(current))
    del old["data"]["box_noise"]
    (tmp_path / "config.json").write_text(json.dumps(old))
    check_workdir_config(tmp_path, current)  # a run made without the field: exact boxes
    noisy = json.loads(cfg.to_json())
    with pytest.raises(ValueError, match="differs at data.box_noise"):
        check_workdir_config(tmp_path, noisy)
