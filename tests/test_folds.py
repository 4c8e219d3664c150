"""Grouped cross-validation: folds never split a group; groups by scan continuity."""

from __future__ import annotations

import numpy as np
import pytest

from occjax import folds


def _street(rng, n_boxes=40):
    """Points on random box-shaped structures along a street (velodyne frame, m)."""
    centres = np.stack([rng.uniform(-60, 60, n_boxes), rng.choice([-1, 1], n_boxes)
                        * rng.uniform(4, 30, n_boxes)], 1)
    pts = [np.column_stack([c + rng.uniform(-1.5, 1.5, (60, 2)), rng.uniform(-1.2, 1.0, 60)])
           for c in centres]
    ground = np.column_stack([rng.uniform(-40, 40, (3000, 2)), np.full(3000, -1.73)])
    return np.concatenate([*pts, ground])


def test_scans_of_one_drive_link_and_other_places_do_not():
    rng = np.random.default_rng(0)
    grids = {}
    for drive, steps in (("a", 6), ("b", 4)):
        street = _street(rng)
        for i in range(steps):  # the ego vehicle drives 2 m along x between scans
            grids[f"{drive}{i}"] = folds.occupancy(street - [2.0 * i, 0, 0])
    for i in range(3):
        grids[f"x{i}"] = folds.occupancy(_street(rng))
    groups = folds.link_groups(grids)
    assert len({groups[f"a{i}"] for i in range(6)}) == 1
    assert len({groups[f"b{i}"] for i in range(4)}) == 1
    assert len(set(groups.values())) == 5  # a, b and the three others alone
    assert groups["a0"] == "g0"


def test_folds_never_split_a_group():
    rng = np.random.default_rng(1)
    for seed in range(5):
        frames = [f"{i:06d}" for i in range(60)]
        sizes = rng.integers(1, 12, 30)
        label = np.repeat(np.arange(30), sizes)[:60]
        label = np.concatenate([label, np.full(60 - label.size, 30)])
        groups = {f: f"d{g}" for f, g in zip(frames, rng.permutation(label), strict=True)}
        k = 4
        fs = folds.grouped_folds(frames, groups, k, seed)
        assert sorted(f for fold in fs for f in fold) == frames  # a partition
        home = {}
        for i, fold in enumerate(fs):
            for f in fold:
                assert home.setdefault(groups[f], i) == i  # a group in one fold only
        for fold in range(k):
            sp = folds.fold_splits(frames, groups, k, fold, 0.2, seed)
            assert sorted(sp["train"] + sp["val"] + sp["test"]) == frames
            where = {}
            for name, part in sp.items():
                for f in part:
                    assert where.setdefault(groups[f], name) == name
            assert sp["test"] == fs[fold] and sp["val"]


def test_folds_balance_frames_and_name_bad_input(tmp_path):
    frames = [f"{i:06d}" for i in range(10)]
    groups = {f: "big" if i < 5 else f"s{i}" for i, f in enumerate(frames)}
    fs = folds.grouped_folds(frames, groups, 2)
    assert sorted(map(len, fs)) == [5, 5]  # the big group alone in one fold
    with pytest.raises(ValueError, match="data.fold must be in"):
        folds.fold_splits(frames, groups, 2, 2, 0.1)
    path = tmp_path / "groups.txt"
    path.write_text("# frame group\n0 drive1\n1 drive1\n2\n")
    with pytest.raises(ValueError, match=r"groups.txt:4: expected"):
        folds.read_group_file(path)
    path.write_text("0 drive1\n1 drive2  # the other drive\n")
    assert folds.read_group_file(path) == {"000000": "drive1", "000001": "drive2"}
    with pytest.raises(ValueError, match="no group for 1 frames"):
        folds.frame_groups(tmp_path, ["000000", "000002"], path)


def test_validation_takes_the_part_nearest_its_share():
    # two drives of 51 and 9 frames: the 9 (15 % of 60) validate, not the 51 (dealt first)
    frames = [f"{i:06d}" for i in range(60)]
    groups = {f: "a" if i < 51 else "b" for i, f in enumerate(frames)}
    sp = folds.fold_splits(frames, groups, 5, 3, 0.15)  # fold 3 is empty: 2 groups, 5 folds
    assert sp["test"] == () and len(sp["val"]) == 9 and len(sp["train"]) == 51
    # 16 single frames, 7 parts of 3, 3, 2, ...: 2 frames are nearest 15 % of 16 (2.4)
    singles = {f: f for f in frames[:16]}
    sp = folds.fold_splits(frames[:16], singles, 2, 0, 0.15)
    assert len(sp["test"]) == 8 and len(sp["val"]) == 1  # 8 left: 7 parts, nearest 1.2 is 1
