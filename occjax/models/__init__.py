"""Point-cloud classifiers, chosen by ``config.model.name`` (:data:`MODELS`).

Every model is an NNX module built as ``cls(input_dim, num_classes, *, width, dropout_rate,
global_dim, rngs, **extra)`` and called as ``model(points (B, N, D), mask (B, N), *,
global_features=None (B, G), dropout_key=None) -> (logits (B, C), aux)``; ``aux`` is PointNet's
feature transform (for its orthogonality regulariser) or None. Padding (mask False) never
changes a logit.
"""

from __future__ import annotations

import importlib

import jax
import ml_collections
from flax import nnx

from occjax.models.pointnet import PointNet, TNet, feature_transform_regularizer, scaled_width

# name -> "module:class", imported when first built
MODELS = {"pointnet": "occjax.models.pointnet:PointNet", "dgcnn": "occjax.models.dgcnn:DGCNN"}
# fields of config.model each model takes beyond the common ones
_EXTRA = {"pointnet": (), "dgcnn": ("k",)}


def make_model(model_config: ml_collections.ConfigDict, *, input_dim: int, num_classes: int,
               global_dim: int, key: jax.Array) -> nnx.Module:
    """The ``config.model.name`` network, initialised from ``key`` (its dropout stream from
    ``fold_in(key, 1)``)."""
    name = model_config.name
    if name not in MODELS:
        raise ValueError(f"config.model.name must be one of {', '.join(MODELS)}, got {name!r}")
    extra = {k: model_config[k] for k in _EXTRA[name] if k in model_config}
    module, cls = MODELS[name].split(":")
    return getattr(importlib.import_module(module), cls)(
        int(input_dim), int(num_classes), width=float(model_config.width),
        dropout_rate=float(model_config.dropout_rate), global_dim=int(global_dim),
        rngs=nnx.Rngs(params=key, dropout=jax.random.fold_in(key, 1)), **extra)


__all__ = ["MODELS", "PointNet", "TNet", "feature_transform_regularizer",
           "make_model", "scaled_width"]
