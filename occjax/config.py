"""Experiment configs: ``configs/<name>.py`` files with ``get_config(arg)``, loaded by name.

A config is named ``NAME`` or ``NAME:ARG`` (big_vision style), e.g. ``kitti7_occ``,
``kitti7_occ:small``, ``kitti5_raw:paper``; ``NAME`` may also be a path to a ``.py`` file.
``configs/`` is the folder beside the ``occjax`` package (the repository root's).

Overrides are ``key.path=value`` strings (from ``--set train.epochs=3`` or
``--config.train.epochs=3`` on the command line). The value is parsed as a Python literal
(``3``, ``1e-3``, ``True``, ``None``, ``'auto'``, ``(1, 2)``) and falls back to a plain string;
it must fit the type of the field it replaces (an int field takes ``3`` but not ``'x'``; a float
field takes ``3``). Unknown keys are errors naming the key and the valid keys beside it.
"""

from __future__ import annotations

import ast
import importlib.machinery
import importlib.util
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import ml_collections

from occjax.config_fields import ConfigError, dataclass_from  # noqa: F401  (re-exported)

CONFIGS_DIR = Path(__file__).resolve().parents[1] / "configs"
_NOT_CONFIGS = {"common", "__init__"}


# Fields that older configs held and that now follow from ``config.input`` alone.
DERIVED = {
    "model.input_dim": "the input channels follow from input (occ, box_fill, occ_*: 4; raw, "
                       "raw_box: 3)",
    "sampling.measured_only": "the sample follows from input (raw, raw_box: measured only)",
}


def upgrade_legacy(data: dict[str, Any]) -> dict[str, Any]:
    """A config.json of a run made before ``config.input`` existed, with ``input`` set from its
    ``sampling.measured_only`` / ``model.input_dim`` (which are dropped)."""
    if "input" in data:
        return data
    data = json.loads(json.dumps(data))
    raw = bool(data.get("sampling", {}).pop("measured_only", False))
    dim = data.get("model", {}).pop("input_dim", 3 if raw else 4)
    if raw != (dim == 3):
        raise ConfigError(f"legacy config: sampling.measured_only={raw} contradicts "
                          f"model.input_dim={dim}")
    data["input"] = "raw" if raw else "occ"
    return data


def available_configs(configs_dir: str | os.PathLike = CONFIGS_DIR) -> tuple[str, ...]:
    """Names of the configs in ``configs_dir`` (``common.py`` is the shared base, not a config)."""
    return tuple(
        sorted(p.stem for p in Path(configs_dir).glob("*.py") if p.stem not in _NOT_CONFIGS)
    )


def _config_path(name: str, configs_dir: Path) -> Path:
    if name.endswith(".py") or os.sep in name or "/" in name:
        path = Path(name)
        if not path.is_file():
            raise ConfigError(f"config file {path} not found")
        if path.suffix != ".py":
            raise ConfigError(f"config file {path} is not a Python file (.py) with get_config()")
        return path
    path = configs_dir / f"{name}.py"
    if name in _NOT_CONFIGS or not path.is_file():
        valid = ", ".join(available_configs(configs_dir)) or "(none)"
        raise ConfigError(f"unknown config {name!r}; valid configs in {configs_dir}: {valid}")
    return path


def _register_configs_package() -> None:
    """Makes ``from configs import common`` find the project's ``configs/`` folder, through
    ``sys.modules`` only: ``sys.path`` is left as it is, so loading a config file never lets
    modules beside it (a ``matplotlib.py`` there) shadow installed ones."""
    existing = sys.modules.get("configs")
    if existing is not None and str(CONFIGS_DIR) in list(getattr(existing, "__path__", [])):
        return
    spec = importlib.machinery.ModuleSpec("configs", None, is_package=True)
    spec.submodule_search_locations = [str(CONFIGS_DIR)]
    sys.modules["configs"] = importlib.util.module_from_spec(spec)


def _load_module(path: Path):
    """The config file at ``path`` as a module (not added to ``sys.modules``); ConfigError
    naming the file (and line) when it cannot be run."""
    _register_configs_package()
    spec = importlib.util.spec_from_file_location(f"occjax_config_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ConfigError(f"config file {path} cannot be loaded as a Python module")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except SyntaxError as err:
        raise ConfigError(f"{path}:{err.lineno}: syntax error: {err.msg}") from None
    except Exception as err:  # any error of the user's file: named, not a traceback
        raise ConfigError(f"{path}:{_error_line(err, path)} could not be run: "
                          f"{type(err).__name__}: {err}") from err
    if not hasattr(module, "get_config"):
        raise ConfigError(f"{path} has no get_config(arg) function")
    return module


def _error_line(err: BaseException, path: Path) -> str:
    """The line of ``path`` where ``err`` was raised ('?' when not in that file)."""
    import traceback

    lines = [f.lineno for f in traceback.extract_tb(err.__traceback__)
             if Path(f.filename) == path]
    return str(lines[-1]) if lines else "?"


def load_config(
    spec: str,
    overrides: Sequence[str] = (),
    *,
    configs_dir: str | os.PathLike = CONFIGS_DIR,
) -> ml_collections.ConfigDict:
    """Loads ``NAME[:ARG]`` (or ``path.py[:ARG]``), applies ``overrides``; records name and arg.

    The result has ``config_name`` and ``config_arg`` set (unless the config already sets them).
    """
    name, _, arg = spec.partition(":")
    path = _config_path(name, Path(configs_dir))
    module = _load_module(path)
    try:
        config = module.get_config(arg) if arg else module.get_config()
    except Exception as err:  # the user's code: named, not a traceback
        raise ConfigError(f"{path}:{_error_line(err, path)}: get_config({arg!r}) failed: "
                          f"{type(err).__name__}: {err}") from err
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigError(f"{path}: get_config must return an ml_collections.ConfigDict")
    with config.unlocked():
        config.config_name = path.stem
        config.config_arg = arg
    apply_overrides(config, overrides)
    return config


def parse_value(text: str) -> Any:
    """A Python literal from ``text``; the text itself when it is not one."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def apply_overrides(config: ml_collections.ConfigDict, overrides: Sequence[str]) -> None:
    """Applies ``key.path=value`` overrides in place; raises ConfigError naming a bad one."""
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"override {item!r} is not of the form key.path=value")
        if key in DERIVED and "input" in config:
            raise ConfigError(f"override {item!r}: {key} is not a config field: "
                              f"{DERIVED[key]}; set input=... instead (now {config.input!r})")
        *parents, leaf = key.split(".")
        node = config
        for depth, part in enumerate(parents):
            if part not in node or not isinstance(node[part], ml_collections.ConfigDict):
                where = ".".join(parents[:depth]) or "<top>"
                raise ConfigError(
                    f"override {item!r}: {where!s} has no section {part!r}; "
                    f"keys there: {', '.join(sorted(node.keys()))}"
                )
            node = node[part]
        if leaf not in node:
            where = ".".join(parents) or "<top>"
            raise ConfigError(
                f"override {item!r}: no key {leaf!r} in {where}; keys there: "
                f"{', '.join(sorted(node.keys()))}"
            )
        value = parse_value(text.strip())
        old = node[leaf]
        if isinstance(old, ml_collections.ConfigDict):
            raise ConfigError(f"override {item!r}: {key} is a section, not a value")
        if isinstance(old, bool) and not isinstance(value, bool):
            raise ConfigError(f"override {item!r}: {key} is a bool (True/False)")
        if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if isinstance(old, tuple) and isinstance(value, list):
            value = tuple(value)
        if old is not None and value is not None and not isinstance(value, type(old)):
            if not (isinstance(old, (int, float)) and isinstance(value, (int, float))):
                raise ConfigError(
                    f"override {item!r}: {key} is a {type(old).__name__}, got "
                    f"{type(value).__name__} {value!r}"
                )
        try:
            with node.ignore_type():
                node[leaf] = value
        except (TypeError, ValueError) as err:
            raise ConfigError(f"override {item!r}: {err}") from err


def to_json_dict(config: ml_collections.ConfigDict) -> dict[str, Any]:
    """The config as a plain JSON-serialisable dict (tuples become lists)."""
    return json.loads(config.to_json_best_effort(sort_keys=True))


def from_json_dict(data: dict[str, Any]) -> ml_collections.ConfigDict:
    """Inverse of :func:`to_json_dict` (lists stay lists; consumers accept either); a legacy
    config gets its ``input`` (:func:`upgrade_legacy`). A run's ``config.json`` also pins its
    data (``data_pin``, see ``occjax.workdir``): that is not part of the config."""
    data = {k: v for k, v in data.items() if k != "data_pin"}
    return ml_collections.ConfigDict(upgrade_legacy(data))


def argument_parser(prog: str, description: str, *, config_required: bool = True):
    """An argparse parser with the config options every entry point shares: ``--config
    NAME[:ARG]`` and ``--set key.path=value`` (repeatable; ``--config.key.path=value`` too)."""
    import argparse

    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--config", required=config_required, metavar="NAME[:ARG]",
                        help="a config in configs/ (e.g. kitti7_occ, kitti7_occ:small) or a .py")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        dest="overrides", help="override a config value (repeatable)")
    return parser


def parse_args(parser, argv: Sequence[str] | None = None):
    """(argparse namespace, loaded and validated config) of ``argument_parser``'s options;
    ConfigError for a bad config, name or override."""
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    dotted = [a[len("--config."):] for a in argv if a.startswith("--config.") and "=" in a]
    args = parser.parse_args([a for a in argv if not (a.startswith("--config.") and "=" in a)])
    config = load_config(args.config, [*dotted, *args.overrides])
    validate_config(config)
    return args, config


# (key, kind, low, high): kind 'int' rejects floats and bools; bounds inclusive, None = open.
RANGES = (
    ("seed", "int", 0, None),
    ("data.num_classes", "int", 2, None),
    ("data.val_fraction", "float", 0.0, 0.9),
    ("data.test_fraction", "float", 0.0, 0.9),
    ("data.mix_share", "float", 0.0, 0.95),
    ("data.folds", "int", 0, 100),
    ("data.fold", "int", 0, 99),
    ("data.split_seed", "int", 0, None),
    ("data.max_train_frames", "int", 0, None),
    ("data.max_val_frames", "int", 0, None),
    ("data.max_test_frames", "int", 0, None),
    ("data.min_points", "int", 0, None),
    ("data.box_noise.centre_m", "float", 0.0, 10.0),
    ("data.box_noise.size_frac", "float", 0.0, 0.5),
    ("data.box_noise.yaw_deg", "float", 0.0, 180.0),
    ("data.box_noise.seed", "int", 0, None),
    ("data.synthetic.num_frames", "int", 4, None),
    ("data.synthetic.seed", "int", 0, None),
    ("sampling.num_points", "int", 1, 65536),
    ("sampling.occluded_fraction", "float", 0.0, 1.0),
    ("sampling.seed", "int", 0, None),
    ("occlusion.step", "float", 1e-3, 100.0),
    ("occlusion.max_range", "float", 1e-3, None),
    ("occlusion.min_point_distance", "float", 0.0, None),
    ("occlusion.self_margin", "float", 0.0, 10.0),
    ("occlusion.ground_clearance", "float", 0.0, 9.99),
    ("occlusion.max_pool_rays", "int", 1, None),
    ("occlusion.max_rays_per_object", "int", 1, None),
    ("occlusion.max_steps_per_ray", "int", 1, None),
    ("occlusion.max_occluded_per_object", "int", 1, None),
    ("occlusion.ground_window", "int", 1, None),
    ("occlusion.max_long_rays", "int", 1, None),
    ("model.width", "float", 1e-3, 64.0),
    ("model.dropout_rate", "float", 0.0, 0.99),
    ("model.regularizer_weight", "float", 0.0, None),
    ("model.k", "int", 1, 1024),
    ("train.epochs", "int", 1, None),
    ("train.batch_size", "int", 1, None),
    ("train.lr", "float", 1e-12, 10.0),
    ("train.lr_decay_rate", "float", 1e-6, 1.0),
    ("train.lr_decay_every_samples", "int", 0, None),
    ("train.lr_min", "float", 0.0, 10.0),
    ("train.host_sync_every_steps", "int", 1, None),
    ("train.augment.scale_min", "float", 1e-3, None),
    ("train.augment.scale_max", "float", 1e-3, None),
    ("train.augment.jitter_sigma", "float", 0.0, 1.0),
    ("train.augment.jitter_clip", "float", 0.0, 10.0),
    ("eval.batch_size", "int", 1, None),
)
CHOICES = (
    ("data.source", ("auto", "kitti", "synthetic")),
    ("data.person_sitting", ("drop", "pedestrian", "misc")),
    ("data.frame", ("centred", "box")),
    ("ground_method", ("gp", "plane")),
    ("train.class_weighting", ("none", "inverse", "sqrt_inverse")),
)


def _lookup(config: ml_collections.ConfigDict, key: str):
    node = config
    for part in key.split("."):
        if not isinstance(node, ml_collections.ConfigDict) or part not in node:
            return _MISSING
        node = node[part]
    return node


_MISSING = object()


def validate_config(config: ml_collections.ConfigDict) -> None:
    """Checks every field's type and range before any work starts; ConfigError naming the key,
    the value and what is allowed. Fields a config does not have are not checked."""
    from occjax.input_pipeline import INPUT_MODES
    from occjax.models import MODELS, check_matmul_dtype_field

    if "input" in config and config.input not in INPUT_MODES:
        raise ConfigError(f"input={config.input!r}: must be one of {', '.join(INPUT_MODES)}")
    for key in DERIVED:
        if _lookup(config, key) is not _MISSING and "input" in config:
            raise ConfigError(f"{key} is set, but {DERIVED[key]}; remove it and set input")
    name = _lookup(config, "model.name")
    if name is not _MISSING and name not in MODELS:
        raise ConfigError(f"model.name={name!r}: must be one of {', '.join(MODELS)}")
    if isinstance(_lookup(config, "model"), ml_collections.ConfigDict):
        # one of occjax.models.MATMUL_DTYPES, and 'float32' for a model without the option
        try:
            check_matmul_dtype_field(config.model)
        except ValueError as err:
            raise ConfigError(str(err)) from None
    for key, allowed in CHOICES:
        value = _lookup(config, key)
        if value is not _MISSING and value not in allowed:
            raise ConfigError(f"{key}={value!r}: must be one of {', '.join(map(str, allowed))}")
    for key, kind, low, high in RANGES:
        value = _lookup(config, key)
        if value is _MISSING:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}={value!r}: must be a number ({kind})")
        if kind == "int" and not isinstance(value, int):
            raise ConfigError(f"{key}={value!r}: must be an integer")
        if not math.isfinite(value) or (low is not None and value < low) or (
                high is not None and value > high):
            bounds = f"[{low}, {high if high is not None else 'inf'}]"
            raise ConfigError(f"{key}={value!r}: must lie in {bounds}")
    pairs = (("train.augment.scale_min", "train.augment.scale_max"), ("train.lr_min", "train.lr"))
    for lo_key, hi_key in pairs:
        lo, hi = _lookup(config, lo_key), _lookup(config, hi_key)
        if lo is not _MISSING and hi is not _MISSING and lo > hi:
            raise ConfigError(f"{lo_key}={lo!r} exceeds {hi_key}={hi!r}")
    classes = _lookup(config, "data.num_classes")
    if _lookup(config, "data.source") is not _MISSING and classes not in (5, 7):
        # occjax.data.classes: the paper's 7 KITTI classes, or 5 with Car, Van, Truck merged
        raise ConfigError(f"data.num_classes={classes!r}: must be one of 5, 7 (the KITTI and "
                          "synthetic data's class sets)")
    if all(_lookup(config, k) is not _MISSING for k in ("ground", "occlusion", "sampling")):
        from occjax import settings  # the settings dataclasses' own checks, ground.* included

        settings.from_config(config)
