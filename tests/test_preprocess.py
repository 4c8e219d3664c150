"""Preprocessing of real KITTI frames: per-object arrays against the data layer, cache reuse,
resumption after an interruption, and the 3D raw (measured only) mode."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from occjax import preprocess
from occjax.data import class_index, frame_objects, load_frame, points_in_boxes
from occjax.data.classes import IGNORED
from occjax.data.dataset import pad_scan
from occjax.inspect import fit_frame_ground
from occjax.occlusion import occlude_scan

FRAMES = ("000001", "000002", "000003")
SETTINGS = preprocess.PreprocessSettings(num_points=32, occluded_fraction=0.5, seed=3)


@pytest.fixture(scope="module")
def cached(kitti_root, tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    arrays = preprocess.preprocess_frames(
        kitti_root, FRAMES, SETTINGS, cache_dir=cache, progress=False
    )
    return cache, arrays, dict(preprocess.preprocess_frames.last_stats)


def test_objects_match_the_data_layer(kitti_root, cached):
    _, arrays, stats = cached
    assert stats["computed"] == len(FRAMES) and stats["cached"] == 0
    expected = []
    for fid in FRAMES:
        frame = load_frame(kitti_root, fid)
        recs = [r for r in frame_objects(frame, 7) if r.class_id != IGNORED]
        inside = points_in_boxes(frame.points, np.array([r.box for r in recs]))
        expected += [
            (fid, r.index, r.class_id, r.occluded, int(m.sum()))
            for r, m in zip(recs, inside, strict=True)
        ]
    got = list(
        zip(
            arrays["frame_id"].tolist(),
            arrays["index"].tolist(),
            arrays["class_id"].tolist(),
            arrays["occluded"].tolist(),
            arrays["n_points"].tolist(),
            strict=True,
        )
    )
    assert got == expected
    m = len(expected)
    assert arrays["points"].shape == (m, 32, 4) and arrays["mask"].shape == (m, 32)
    assert arrays["box"].shape == (m, 7)
    for key in ("n_obstacle", "n_self", "overflow"):
        assert arrays[key].shape == (m,) and (arrays[key] >= 0).all()
    assert (arrays["overflow"] == 0).all()
    # the staged, sized computation gives the counts of occlude_scan at fixed capacities
    for fid in FRAMES:
        frame = load_frame(kitti_root, fid)
        recs = [r for r in frame_objects(frame, 7) if r.class_id != IGNORED]
        scan = pad_scan(frame.points)
        fixed = occlude_scan(scan.points, scan.mask, np.array([r.box for r in recs]), None,
                             fit_frame_ground(scan), SETTINGS.occlusion)
        mine = arrays["frame_id"] == fid
        for key, ref in (("n_obstacle", fixed.n_obstacle), ("n_self", fixed.n_self)):
            np.testing.assert_array_equal(arrays[key][mine], np.asarray(ref), key)
    assert set(np.unique(arrays["points"][..., 3][arrays["mask"]])) <= {0.0, 1.0}


def test_sampled_points_lie_in_their_boxes(cached):
    _, arrays, _ = cached
    for pts, mask, box in zip(arrays["points"], arrays["mask"], arrays["box"], strict=True):
        if mask.any():
            inside = points_in_boxes(pts[mask][:, :3], box[None], margin=1e-3)[0]
            assert inside.all()
    # objects with both measured and occluded points show both kinds in their sample
    both = (arrays["n_points"] >= 16) & (arrays["n_obstacle"] + arrays["n_self"] >= 16)
    assert both.any()
    o = arrays["points"][both][..., 3]
    assert (o == 0).any(axis=1).all() and (o == 1).any(axis=1).all()


def test_second_call_reads_the_cache_only(kitti_root, cached, monkeypatch):
    cache, arrays, _ = cached

    def fail(*a, **k):
        raise AssertionError("compute_frame called although the cache is complete")

    monkeypatch.setattr(preprocess, "compute_frame", fail)
    again = preprocess.preprocess_frames(
        kitti_root, FRAMES, SETTINGS, cache_dir=cache, progress=False
    )
    assert preprocess.preprocess_frames.last_stats["cached"] == len(FRAMES)
    for k in arrays:
        np.testing.assert_array_equal(again[k], arrays[k], err_msg=k)
    # 5 classes from the same cache: same objects, Car / Van / Truck merged
    five = preprocess.preprocess_frames(
        kitti_root, FRAMES, SETTINGS, cache_dir=cache, num_classes=5, progress=False
    )
    assert five["class_id"].tolist() == [class_index(t, 5) for t in arrays["type"]]


def test_interrupted_run_resumes_with_missing_frames_only(kitti_root, cached, tmp_path):
    cache, arrays, _ = cached
    folder = cache / preprocess.cache_key(kitti_root, SETTINGS)
    copy = tmp_path / folder.name / "frames"
    copy.mkdir(parents=True)
    for fid in FRAMES[:2]:
        (copy / f"{fid}.npz").write_bytes((folder / "frames" / f"{fid}.npz").read_bytes())
    # a frame file cut short by a crash is not trusted
    data = (folder / "frames" / f"{FRAMES[1]}.npz").read_bytes()
    (copy / f"{FRAMES[1]}.npz").write_bytes(data[: len(data) // 2])
    out = preprocess.preprocess_frames(
        kitti_root, FRAMES, SETTINGS, cache_dir=tmp_path, progress=False
    )
    assert preprocess.preprocess_frames.last_stats == {
        "computed": 2,
        "cached": 1,
        "folder": str(tmp_path / folder.name),
    }
    for k in arrays:  # recomputed frames are identical (fixed per-object keys)
        np.testing.assert_array_equal(out[k], arrays[k], err_msg=k)


def test_settings_change_the_cache_key(kitti_root):
    base = preprocess.cache_key(kitti_root, SETTINGS)
    assert preprocess.cache_key(kitti_root, dataclasses.replace(SETTINGS, num_points=64)) != base
    occ = dataclasses.replace(SETTINGS.occlusion, step=0.2)
    assert preprocess.cache_key(kitti_root, dataclasses.replace(SETTINGS, occlusion=occ)) != base
    assert preprocess.cache_key(kitti_root, dataclasses.replace(SETTINGS)) == base


def test_raw_sample_keeps_measured_points_only(cached):
    _, arrays, _ = cached
    pts, mask = arrays["points_raw"], arrays["mask_raw"]
    assert (pts[..., 3] == 0).all()
    has = arrays["n_points"] > 0
    assert mask[has].any(axis=1).all() and not mask[~has].any()
    for p, m, box in zip(pts, mask, arrays["box"], strict=True):
        if m.any():
            assert points_in_boxes(p[m][:, :3], box[None], margin=1e-3)[0].all()
    # the measured points of the 4D sample are measured points too: o = 0 there
    occ_o = arrays["points"][..., 3][arrays["mask"]]
    assert (occ_o == 0).any() and (occ_o == 1).any()
