"""Point-cloud classifiers, chosen by ``config.model.name`` (:data:`MODELS`).

Every model is an NNX module built as ``cls(input_dim, num_classes, *, width, dropout_rate,
global_dim, rngs, **extra)`` and called as ``model(points (B, N, D), mask (B, N), *,
global_features=None (B, G), dropout_key=None) -> (logits (B, C), aux)``; ``aux`` is PointNet's
feature transform (for its orthogonality regulariser) or None. Padding (mask False) never
changes a logit.

``config.model.matmul_dtype`` (``"float32"`` | ``"bfloat16"``, default ``"float32"`` when a
config lacks it) is PointNet's shared-MLP matmul dtype (:class:`PointNet`); DGCNN takes only
``"float32"`` (a ValueError naming the field otherwise, which ``occjax.config`` reports as a
ConfigError).
"""

from __future__ import annotations

import importlib

import jax
import ml_collections
from flax import nnx

from occjax.models.pointnet import (
    MATMUL_DTYPES,
    PointNet,
    TNet,
    feature_transform_regularizer,
    scaled_width,
)

# name -> "module:class", imported when first built
MODELS = {"pointnet": "occjax.models.pointnet:PointNet", "dgcnn": "occjax.models.dgcnn:DGCNN"}
# fields of config.model each model takes beyond the common ones
_EXTRA = {"pointnet": ("matmul_dtype",), "dgcnn": ("k",)}


def make_model(model_config: ml_collections.ConfigDict, *, input_dim: int, num_classes: int,
               global_dim: int, key: jax.Array) -> nnx.Module:
    """The ``config.model.name`` network, initialised from ``key`` (its dropout stream from
    ``fold_in(key, 1)``)."""
    name = model_config.name
    if name not in MODELS:
        raise ValueError(f"config.model.name must be one of {', '.join(MODELS)}, got {name!r}")
    check_matmul_dtype_field(model_config)
    extra = {k: model_config[k] for k in _EXTRA[name] if k in model_config}
    module, cls = MODELS[name].split(":")
    return getattr(importlib.import_module(module), cls)(
        int(input_dim), int(num_classes), width=float(model_config.width),
        dropout_rate=float(model_config.dropout_rate), global_dim=int(global_dim),
        rngs=nnx.Rngs(params=key, dropout=jax.random.fold_in(key, 1)), **extra)


def check_matmul_dtype_field(model_config: ml_collections.ConfigDict) -> None:
    """ValueError unless ``model.matmul_dtype`` (``"float32"`` when absent) is one of
    :data:`MATMUL_DTYPES` and, for a model other than PointNet, ``"float32"``."""
    value = model_config.get("matmul_dtype", "float32")
    if value not in MATMUL_DTYPES:
        raise ValueError(f"model.matmul_dtype={value!r}: must be one of "
                          f"{', '.join(MATMUL_DTYPES)}")
    if value != "float32" and "matmul_dtype" not in _EXTRA.get(model_config.get("name"), ()):
        raise ValueError(f"model.matmul_dtype={value!r}: only pointnet takes it; "
                          f"model.name={model_config.get('name')!r} needs 'float32'")


__all__ = ["MATMUL_DTYPES", "MODELS", "PointNet", "TNet", "feature_transform_regularizer",
           "check_matmul_dtype_field", "make_model", "scaled_width"]
