"""The preprocessing cache on real KITTI frames: the arrays training reads against the data layer
and the literal reference, every input mode's sample, cache reuse, content fingerprints and
resumption after an interruption."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from occjax import preprocess
from occjax.data import class_index, frame_objects, load_frame, points_in_boxes
from occjax.data.classes import IGNORED
from occjax.data.kitti import KittiFormatError
from occjax.frame import SAMPLE_MODES, FrameSettings, frame_key, occlude_frame
from occjax.reference import reference_counts

FRAMES = ("000001", "000002", "000003")
SETTINGS = FrameSettings(num_points=32, occluded_fraction=0.5, seed=3)


@pytest.fixture(scope="module")
def cached(kitti_root, tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    arrays = preprocess.preprocess_frames(kitti_root, FRAMES, SETTINGS, cache_dir=cache,
                                          progress=False)
    return cache, arrays, dict(preprocess.preprocess_frames.last_stats)


def test_objects_match_the_data_layer_and_the_reference(kitti_root, cached):
    """What training reads (the cache) equals the reference-checked path: the objects and
    measured counts of the data layer, the occluded counts of the literal NumPy marching."""
    _, arrays, stats = cached
    assert stats["computed"] == len(FRAMES) and stats["cached"] == 0
    expected = []
    for fid in FRAMES:
        frame = load_frame(kitti_root, fid)
        recs = [r for r in frame_objects(frame, 7) if r.class_id != IGNORED]
        inside = points_in_boxes(frame.points, np.array([r.box for r in recs]))
        expected += [(fid, r.index, r.class_id, r.occluded, int(m.sum()))
                     for r, m in zip(recs, inside, strict=True)]
    got = list(zip(arrays["frame_id"].tolist(), arrays["index"].tolist(),
                   arrays["class_id"].tolist(), arrays["occluded"].tolist(),
                   arrays["n_points"].tolist(), strict=True))
    assert got == expected
    m = len(expected)
    for mode in SAMPLE_MODES:
        assert arrays[f"points_{mode}"].shape == (m, 32, 4)
        assert arrays[f"mask_{mode}"].shape == (m, 32)
    assert (arrays["overflow"] == 0).all()
    for fid in FRAMES:
        frame = load_frame(kitti_root, fid)
        recs = [r for r in frame_objects(frame, 7) if r.class_id != IGNORED]
        boxes = np.array([r.box for r in recs], np.float32)
        ground = occlude_frame(frame.points, boxes, SETTINGS, frame_key(SETTINGS.seed, fid)).ground
        ref = reference_counts(frame.points, boxes, ground, SETTINGS.occlusion)
        mine = arrays["frame_id"] == fid
        np.testing.assert_array_equal(arrays["n_points"][mine], ref[:, 0])
        np.testing.assert_array_equal(arrays["n_obstacle"][mine], ref[:, 1])
        np.testing.assert_array_equal(arrays["n_self"][mine], ref[:, 2])


def test_samples_of_every_mode(cached):
    """Every sample lies in its box; raw has o = 0 only; occ_self / occ_obstacle draw their
    occluded points only where that source exists; box_fill keeps occ's measured points and
    its count of o = 1 points."""
    _, arrays, _ = cached
    for mode in SAMPLE_MODES:
        pts, mask = arrays[f"points_{mode}"], arrays[f"mask_{mode}"]
        assert set(np.unique(pts[..., 3][mask])) <= {0.0, 1.0}, mode
        for p, m, box in zip(pts, mask, arrays["box"], strict=True):
            if m.any():
                assert points_in_boxes(p[m][:, :3], box[None], margin=1e-3)[0].all(), mode
    has = arrays["n_points"] > 0
    raw, raw_mask = arrays["points_raw"], arrays["mask_raw"]
    assert (raw[..., 3] == 0).all() and raw_mask[has].any(axis=1).all()
    assert not raw_mask[~has].any()
    o = lambda mode: (arrays[f"points_{mode}"][..., 3] * arrays[f"mask_{mode}"]).sum(1)  # noqa: E731
    assert (o("occ_self")[arrays["n_self"] == 0] == 0).all()
    assert (o("occ_obstacle")[arrays["n_obstacle"] == 0] == 0).all()
    assert o("occ").sum() > 0 and o("occ_self").sum() > 0 and o("occ_obstacle").sum() > 0
    np.testing.assert_array_equal(o("box_fill"), o("occ"))
    measured = arrays["mask_occ"] & (arrays["points_occ"][..., 3] == 0)
    np.testing.assert_array_equal(arrays["points_box_fill"][measured],
                                  arrays["points_occ"][measured])
    # the in-box draws are not the ray-cast points
    occluded = arrays["mask_occ"] & (arrays["points_occ"][..., 3] == 1)
    assert not np.allclose(arrays["points_box_fill"][occluded], arrays["points_occ"][occluded])


def test_second_call_reads_the_cache_only(kitti_root, cached, monkeypatch):
    cache, arrays, _ = cached

    def fail(*a, **k):
        raise AssertionError("process_frame called although the cache is complete")

    monkeypatch.setattr(preprocess, "process_frame", fail)
    again = preprocess.preprocess_frames(kitti_root, FRAMES, SETTINGS, cache_dir=cache,
                                         progress=False)
    assert preprocess.preprocess_frames.last_stats["cached"] == len(FRAMES)
    for k in arrays:
        np.testing.assert_array_equal(again[k], arrays[k], err_msg=k)
    # 5 classes from the same cache: same objects, Car / Van / Truck merged
    five = preprocess.preprocess_frames(kitti_root, FRAMES, SETTINGS, cache_dir=cache,
                                        num_classes=5, progress=False)
    assert five["class_id"].tolist() == [class_index(t, 5) for t in arrays["type"]]


def _copy_root(kitti_root, dest, frames):
    for sub, ext in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt")):
        (dest / "training" / sub).mkdir(parents=True)
        for fid in frames:
            shutil.copy(kitti_root / "training" / sub / f"{fid}.{ext}",
                        dest / "training" / sub / f"{fid}.{ext}")
    return dest


def test_a_scan_rewritten_in_place_is_recomputed(kitti_root, tmp_path):
    """Same size, other bytes: the content fingerprint changes, the frame is recomputed."""
    root = _copy_root(kitti_root, tmp_path / "kitti", FRAMES[:1])
    settings = dataclasses.replace(SETTINGS, num_points=16)
    first = preprocess.preprocess_frames(root, FRAMES[:1], settings, cache_dir=tmp_path / "c",
                                         progress=False)
    scan = root / "training" / "velodyne" / f"{FRAMES[0]}.bin"
    pts = np.fromfile(scan, np.float32).reshape(-1, 4)
    pts[:, :3] *= 0.5  # every object loses its points
    size = scan.stat().st_size
    pts.tofile(scan)
    assert scan.stat().st_size == size
    again = preprocess.preprocess_frames(root, FRAMES[:1], settings, cache_dir=tmp_path / "c",
                                         progress=False)
    assert preprocess.preprocess_frames.last_stats["computed"] == 1
    assert not np.array_equal(again["n_points"], first["n_points"])
    # the label too
    label = root / "training" / "label_2" / f"{FRAMES[0]}.txt"
    label.write_text(label.read_text().replace("Car", "Van", 1))
    preprocess.preprocess_frames(root, FRAMES[:1], settings, cache_dir=tmp_path / "c",
                                 progress=False)
    assert preprocess.preprocess_frames.last_stats["computed"] == 1


def test_interrupted_run_resumes_with_missing_frames_only(kitti_root, cached, tmp_path):
    cache, arrays, _ = cached
    folder = cache / preprocess.cache_key(kitti_root, "training", SETTINGS)
    copy = tmp_path / folder.name / "frames"
    copy.mkdir(parents=True)
    for fid in FRAMES[:2]:
        (copy / f"{fid}.npz").write_bytes((folder / "frames" / f"{fid}.npz").read_bytes())
    # a frame file cut short by a crash is not trusted
    data = (folder / "frames" / f"{FRAMES[1]}.npz").read_bytes()
    (copy / f"{FRAMES[1]}.npz").write_bytes(data[: len(data) // 2])
    out = preprocess.preprocess_frames(kitti_root, FRAMES, SETTINGS, cache_dir=tmp_path,
                                       progress=False)
    assert preprocess.preprocess_frames.last_stats == {
        "computed": 2, "cached": 1, "folder": str(tmp_path / folder.name)}
    for k in arrays:  # recomputed frames are identical (fixed per-object keys)
        np.testing.assert_array_equal(out[k], arrays[k], err_msg=k)


def test_a_bad_file_or_a_failed_frame_loses_no_frame_before_it(kitti_root, cached, tmp_path,
                                                             monkeypatch):
    """The reader and writer threads beside the computation: a label file that does not parse
    (read ahead) is raised at its frame, naming the file and line, after every earlier frame's
    file is written; so is an error in a frame's computation. The files hold the frame's arrays
    only (the frame_id added afterwards is not written), equal to those of a run without
    the error."""
    cache, _, _ = cached
    clean = cache / preprocess.cache_key(kitti_root, "training", SETTINGS) / "frames"
    root = _copy_root(kitti_root, tmp_path / "kitti", FRAMES)
    label = root / "training" / "label_2" / f"{FRAMES[2]}.txt"
    label.write_text(label.read_text() + "Car 0.00 0 -1.5 not-a-number\n")
    bad_line = len(label.read_text().splitlines())
    with pytest.raises(KittiFormatError, match=rf"{FRAMES[2]}\.txt:{bad_line}: expected 15 fields"):
        preprocess.preprocess_frames(root, FRAMES, SETTINGS, cache_dir=tmp_path / "c",
                                     progress=False)
    (folder,) = (tmp_path / "c").iterdir()
    written = sorted(p.name for p in (folder / "frames").glob("*.npz"))
    assert written == [f"{fid}.npz" for fid in FRAMES[:2]]
    for name in written:
        with np.load(folder / "frames" / name) as got, np.load(clean / name) as want:
            assert sorted(got.files) == sorted(want.files) and "frame_id" not in got.files
            for k in want.files:
                np.testing.assert_array_equal(got[k], want[k], err_msg=k)

    real = preprocess.process_frame

    def fail_on_third(frame, settings):
        if frame.frame_id == FRAMES[2]:
            raise RuntimeError("computation failed")
        return real(frame, settings)

    shutil.rmtree(tmp_path / "c")
    monkeypatch.setattr(preprocess, "process_frame", fail_on_third)
    with pytest.raises(RuntimeError, match="computation failed"):
        preprocess.preprocess_frames(kitti_root, FRAMES, SETTINGS, cache_dir=tmp_path / "c",
                                     progress=False)
    (folder,) = (tmp_path / "c").iterdir()
    assert sorted(p.name for p in (folder / "frames").glob("*.npz")) == [
        f"{fid}.npz" for fid in FRAMES[:2]]


def test_shards_split_the_frames(kitti_root, cached):
    cache, arrays, _ = cached
    parts = [preprocess.preprocess_frames(kitti_root, FRAMES, SETTINGS, cache_dir=cache,
                                          shard=(i, 2), progress=False) for i in range(2)]
    assert sorted(np.concatenate([p["frame_id"] for p in parts]).tolist()) == sorted(
        arrays["frame_id"].tolist())
    with pytest.raises(ValueError, match="shard"):
        preprocess.preprocess_frames(kitti_root, FRAMES, SETTINGS, cache_dir=cache,
                                     shard=(2, 2), progress=False)


def test_settings_change_the_cache_key(kitti_root):
    base = preprocess.cache_key(kitti_root, "training", SETTINGS)
    key = lambda s: preprocess.cache_key(kitti_root, "training", s)  # noqa: E731
    assert key(dataclasses.replace(SETTINGS, num_points=64)) != base
    occ = dataclasses.replace(SETTINGS.occlusion, step=0.2)
    assert key(dataclasses.replace(SETTINGS, occlusion=occ)) != base
    assert key(dataclasses.replace(SETTINGS)) == base
    assert preprocess.cache_key(kitti_root, "testing", SETTINGS) != base
