"""Every settings dataclass of an experiment config, built once from it (:func:`from_config`).

The config (an ``ml_collections.ConfigDict``) is what a user edits and what ``config.json``
records; the code below it takes frozen dataclasses. Each is built here, through
``occjax.config.dataclass_from``, so that a value a dataclass rejects is a ``ConfigError``
naming its key, the value and what is allowed, raised by ``validate_config`` before any work.
"""

from __future__ import annotations

import dataclasses

import ml_collections

from occjax.config_fields import ConfigError, dataclass_from
from occjax.frame import FrameSettings
from occjax.ground import GroundConfig
from occjax.input_pipeline import AugmentConfig
from occjax.occlusion import OcclusionConfig


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """frame: what every frame's arrays depend on (ground, occlusion, sampling). augment: the
    train step's augmentation. scene: the synthetic scenes' settings."""

    frame: FrameSettings
    augment: AugmentConfig | None
    scene: object | None  # occjax.synthetic.SceneConfig


def frame_settings(config: ml_collections.ConfigDict) -> FrameSettings:
    """FrameSettings of an experiment config (sections ground, occlusion, sampling)."""
    try:
        sampling = config.sampling
        return FrameSettings(
            ground=dataclass_from(GroundConfig, config.ground, "ground"),
            ground_method=str(config.ground_method),
            occlusion=dataclass_from(OcclusionConfig, config.occlusion, "occlusion"),
            num_points=int(sampling.num_points),
            occluded_fraction=float(sampling.occluded_fraction),
            seed=int(sampling.seed),
        )
    except (AttributeError, KeyError) as err:
        raise ConfigError(f"the config lacks a section or key: {err}") from None


def scene_settings(data_config: ml_collections.ConfigDict):
    """The SceneConfig of ``data.synthetic.scene`` (``data_config``: the config's data section)."""
    from occjax.synthetic import SceneConfig

    return dataclass_from(SceneConfig, data_config.synthetic.scene, "data.synthetic.scene")


def augment_settings(config: ml_collections.ConfigDict) -> AugmentConfig:
    """The AugmentConfig of ``train.augment``."""
    return dataclass_from(AugmentConfig, config.train.augment, "train.augment")


def from_config(config: ml_collections.ConfigDict) -> RunSettings:
    """Every settings dataclass of ``config``; ConfigError naming the first bad key."""
    train = config.get("train")
    data = config.get("data")
    has_scene = data is not None and "synthetic" in data and "scene" in data.synthetic
    return RunSettings(
        frame=frame_settings(config),
        augment=augment_settings(config) if train is not None and "augment" in train else None,
        scene=scene_settings(data) if has_scene else None,
    )
