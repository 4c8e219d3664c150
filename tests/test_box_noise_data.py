"""Training data with box noise: frames perturbed before the per-frame pipeline, own cache."""

from __future__ import annotations

import numpy as np

from occjax import preprocess
from occjax.data import load_frame
from occjax.data.boxes import BoxNoise, perturb_frame
from occjax.frame import FrameSettings

NOISE = BoxNoise(0.2, 0.1, 5.0)


def test_box_noise_has_its_own_cache_and_zero_noise_shares_the_exact_one(tmp_path):
    s = FrameSettings()
    exact = preprocess.cache_key("r", "training", s)
    assert preprocess.cache_key("r", "training", s, None) == exact
    assert preprocess.cache_key("r", "training", s, (NOISE, 0)) != exact
    assert preprocess.cache_key("r", "training", s, (NOISE, 1)) != preprocess.cache_key(
        "r", "training", s, (NOISE, 0))
    assert preprocess.cache_folder("r", "training", s, tmp_path, (BoxNoise(), 5)) == \
        preprocess.cache_folder("r", "training", s, tmp_path)


def test_cached_frame_processes_the_perturbed_frame(kitti_root, tmp_path, monkeypatch):
    seen = []

    def fake_process_frame(frame, settings):  # the pipeline's input, recorded
        seen.append(frame)
        return {"index": np.zeros(0, np.int32)}

    monkeypatch.setattr(preprocess, "process_frame", fake_process_frame)
    s = FrameSettings()
    folder = preprocess.cache_folder(kitti_root, "training", s, tmp_path, (NOISE, 2))
    preprocess.cached_frame(folder, kitti_root, "training", "000001", s, box_noise=(NOISE, 2))
    frame = load_frame(kitti_root, "000001")
    assert seen[0].labels == perturb_frame(frame, NOISE, 2).labels != frame.labels
    preprocess.cached_frame(folder, kitti_root, "training",
                            "000002", s)
    assert seen[1].labels == load_frame(kitti_root, "000002").labels
