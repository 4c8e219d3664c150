"""Frame-level splits: pairwise disjoint, covering every frame, with and without ImageSets."""

from __future__ import annotations

import ml_collections
import pytest

from occjax.data.splits import write_split_file
from occjax.datasets import SPLITS, make_splits


def _root(tmp_path, n):
    velo = tmp_path / "training" / "velodyne"
    velo.mkdir(parents=True)
    for i in range(n):
        (velo / f"{i:06d}.bin").write_bytes(b"")
    return tmp_path, [f"{i:06d}" for i in range(n)]


def _cfg(**kw):
    base = dict(split_seed=0, val_fraction=0.15, test_fraction=0.25, max_train_frames=0,
                max_val_frames=0, max_test_frames=0)
    base.update(kw)
    return ml_collections.ConfigDict(base)


def _check_partition(splits, frames):
    seen = [f for name in SPLITS for f in splits[name]]
    assert sorted(seen) == sorted(frames)  # covering, and each frame once: pairwise disjoint
    assert all(splits[name] for name in SPLITS)


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_random_frame_splits_partition_the_frames(tmp_path, seed):
    root, frames = _root(tmp_path, 41)
    splits = make_splits(root, _cfg(split_seed=seed))
    _check_partition(splits, frames)
    assert len(splits["test"]) == round(0.25 * 41) or abs(len(splits["test"]) - 0.25 * 41) <= 1
    assert make_splits(root, _cfg(split_seed=seed)) == splits  # reproducible
    assert make_splits(root, _cfg(split_seed=seed + 100)) != splits


def test_train_and_val_files_hold_out_validation_from_train(tmp_path):
    root, frames = _root(tmp_path, 30)
    write_split_file(root / "ImageSets" / "train.txt", frames[:20])
    write_split_file(root / "ImageSets" / "val.txt", frames[20:])
    splits = make_splits(root, _cfg())
    assert splits["test"] == tuple(frames[20:])  # val.txt is the test split
    assert sorted(splits["train"] + splits["val"]) == frames[:20]
    _check_partition(splits, frames)


def test_all_three_files_are_used_and_overlaps_refused(tmp_path):
    root, frames = _root(tmp_path, 12)
    for name, part in zip(SPLITS, (frames[:6], frames[6:9], frames[9:]), strict=True):
        write_split_file(root / "ImageSets" / f"{name}.txt", part)
    _check_partition(make_splits(root, _cfg()), frames)
    # a validation frame inside the training frames: named, refused
    write_split_file(root / "ImageSets" / "val.txt", [frames[0], *frames[6:9]])
    with pytest.raises(ValueError, match="both the train and the val split, e.g. 000000"):
        make_splits(root, _cfg())
    write_split_file(root / "ImageSets" / "val.txt", frames[6:9])
    write_split_file(root / "ImageSets" / "test.txt", [*frames[9:], frames[1]])
    with pytest.raises(ValueError, match="both the train and the test split, e.g. 000001"):
        make_splits(root, _cfg())


def test_frame_caps_and_empty_splits(tmp_path):
    root, frames = _root(tmp_path, 40)
    capped = make_splits(root, _cfg(max_train_frames=5, max_test_frames=3))
    assert len(capped["train"]) == 5 and len(capped["test"]) == 3
    full = make_splits(root, _cfg())
    assert capped["train"] == full["train"][:5]
    tiny, _ = _root(tmp_path / "tiny", 1)
    with pytest.raises(ValueError, match="has no frames"):
        make_splits(tiny, _cfg())


def test_a_mixed_in_root_with_fewer_groups_than_folds_may_have_empty_splits(tmp_path):
    root, frames = _root(tmp_path, 10)
    group_file = tmp_path / "groups.txt"
    group_file.write_text("".join(f"{f} {'a' if i < 8 else 'b'}\n" for i, f in enumerate(frames)))
    cfg = _cfg(folds=5, fold=3, group_file=str(group_file))
    with pytest.raises(ValueError, match=r"split 'test' of .* has no frames \(fold 3 of 5\)"):
        make_splits(root, cfg)
    splits = make_splits(root, cfg, allow_empty=True)  # fold 3 holds no group: it only trains
    assert splits["test"] == () and sorted(splits["train"] + splits["val"]) == frames
    assert len(splits["val"]) == 2  # the 2-frame group, nearest 15 % of 10 frames
    with pytest.raises(ValueError, match="has no frames"):  # only under cross-validation
        make_splits(root, _cfg(max_test_frames=0, test_fraction=0.0), allow_empty=True)
