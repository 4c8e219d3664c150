"""Grouped K-fold cross-validation over frames: consecutive scans of one drive stay in one fold.

KITTI object frame ids do not tell drives apart (the frames of one drive are scattered over
the ids), and consecutive scans of a drive see the same cars, so a fold split by frame would
test on near-copies of training objects. Frames are therefore grouped first, and a fold takes
whole groups:

* a group file (``data.group_file``): one ``<frame id> <group>`` per line, ``#`` comments;
* else by scan continuity (:func:`scan_groups`): each scan's elevated points (0.3-3 m above the
  sensor's ground, ``z`` in [-1.4, 1.3] m velodyne) as a bird's-eye occupancy grid of 1 m cells
  within 40 m; two frames are linked when, over ego shifts of up to +-8 m along x, the grids'
  overlap (intersection over union) reaches ``min_overlap`` (0.5); groups are the connected
  components of the links. Consecutive scans of one drive (0.1-0.5 s apart) overlap far above
  that, scans of different places far below (``python -m occjax.folds ROOT`` prints the groups
  and the best overlap between groups).

:func:`grouped_folds` deals the groups (largest first, ties in a seeded order) to the fold with
the fewest frames; :func:`fold_splits` makes fold ``k``'s train / val / test frames (val: whole
groups of the other folds, about ``val_fraction`` of their frames).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

CELL_M = 1.0
EXTENT_M = 40.0
Z_RANGE_M = (-1.4, 1.3)
MAX_SHIFT_CELLS = 8
MIN_OVERLAP = 0.5


def read_group_file(path) -> dict[str, str]:
    """{frame id (6 digits): group} of a group file; ValueError naming file and line."""
    groups: dict[str, str] = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        parts = text.split()
        if len(parts) != 2 or not parts[0].isdigit():
            raise ValueError(f"{path}:{n}: expected '<frame id> <group>', got {line!r}")
        fid = f"{int(parts[0]):06d}"
        if fid in groups:
            raise ValueError(f"{path}:{n}: frame {fid} given twice")
        groups[fid] = parts[1]
    return groups


def occupancy(points: np.ndarray) -> np.ndarray:
    """(G, G) bool bird's-eye grid of a scan's elevated points ((N, >=3) velodyne, m)."""
    size = int(round(2 * EXTENT_M / CELL_M))
    xyz = np.asarray(points)[:, :3]
    keep = ((xyz[:, 2] >= Z_RANGE_M[0]) & (xyz[:, 2] <= Z_RANGE_M[1])
            & (np.abs(xyz[:, 0]) < EXTENT_M) & (np.abs(xyz[:, 1]) < EXTENT_M))
    ij = np.floor((xyz[keep, :2] + EXTENT_M) / CELL_M).astype(np.int64)
    grid = np.zeros((size, size), bool)
    grid[np.clip(ij[:, 0], 0, size - 1), np.clip(ij[:, 1], 0, size - 1)] = True
    return grid


def overlap(a: np.ndarray, b: np.ndarray, max_shift: int = MAX_SHIFT_CELLS) -> float:
    """The best intersection over union of two grids over shifts of ``a`` along x (rows) of
    up to ``max_shift`` cells (the ego vehicle drives along x)."""
    best = 0.0
    n = a.shape[0]
    for d in range(-max_shift, max_shift + 1):
        sa = a[max(0, -d):n - max(0, d)]
        sb = b[max(0, d):n - max(0, -d)]
        union = np.logical_or(sa, sb).sum()
        if union:
            best = max(best, float(np.logical_and(sa, sb).sum() / union))
    return best


def link_groups(grids: dict[str, np.ndarray], min_overlap: float = MIN_OVERLAP
                ) -> dict[str, str]:
    """{frame: group} of the connected components of frames whose grids overlap by at least
    ``min_overlap``; groups named ``g0``, ``g1``, ... in the order of their first frame."""
    ids = sorted(grids)
    parent = {f: f for f in ids}

    def root(f):
        while parent[f] != f:
            parent[f] = parent[parent[f]]
            f = parent[f]
        return f

    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            if root(a) != root(b) and overlap(grids[a], grids[b]) >= min_overlap:
                parent[root(b)] = root(a)
    names: dict[str, str] = {}
    return {f: names.setdefault(root(f), f"g{len(names)}") for f in ids}


def scan_groups(root, frame_ids: Sequence[str], split: str = "training",
                min_overlap: float = MIN_OVERLAP) -> dict[str, str]:
    """{frame: group} of the frames of ``root/split`` by scan continuity (module docstring)."""
    from occjax.data.kitti import frame_paths, read_velodyne

    return link_groups({f: occupancy(read_velodyne(frame_paths(root, split, f)["velodyne"]))
                        for f in frame_ids}, min_overlap)


def frame_groups(root, frame_ids: Sequence[str], group_file=None) -> dict[str, str]:
    """{frame: group}: from ``group_file`` (every frame must be in it) or :func:`scan_groups`."""
    if not group_file:
        return scan_groups(root, frame_ids)
    groups = read_group_file(group_file)
    missing = [f for f in frame_ids if f not in groups]
    if missing:
        raise ValueError(f"{group_file}: no group for {len(missing)} frames of {root}, e.g. "
                         f"{missing[0]}")
    return {f: groups[f] for f in frame_ids}


def grouped_folds(frame_ids: Sequence[str], groups: dict[str, str], k: int, seed: int = 0
                  ) -> list[tuple[str, ...]]:
    """K tuples of test frames (sorted), whole groups each, balanced by frame count. A fold is
    empty when there are fewer groups than K (its root then only trains in that fold)."""
    if k < 2:
        raise ValueError(f"data.folds must be >= 2 for cross-validation, got {k}")
    members: dict[str, list[str]] = {}
    for f in frame_ids:
        members.setdefault(groups[f], []).append(f)
    names = sorted(members)
    order = np.random.default_rng(seed).permutation(len(names))
    ranked = sorted((names[i] for i in order), key=lambda g: -len(members[g]))  # stable
    folds: list[list[str]] = [[] for _ in range(k)]
    for g in ranked:
        smallest = min(range(k), key=lambda i: (len(folds[i]), i))
        folds[smallest] += members[g]
    return [tuple(sorted(f)) for f in folds]


def fold_splits(frame_ids: Sequence[str], groups: dict[str, str], k: int, fold: int,
                val_fraction: float, seed: int = 0) -> dict[str, tuple[str, ...]]:
    """Fold ``fold``'s train / val / test frames: test the fold's groups, val whole groups of
    the rest (dealt by :func:`grouped_folds` into round(1 / val_fraction) parts: the part whose
    frame count is nearest val_fraction of the rest, the first on a tie; none when
    ``val_fraction`` is 0 or one group is left), train the others."""
    if not 0 <= fold < k:
        raise ValueError(f"data.fold must be in [0, {k}), got {fold}")
    test = set(grouped_folds(frame_ids, groups, k, seed)[fold])
    rest = [f for f in frame_ids if f not in test]
    val: set[str] = set()
    if val_fraction > 0 and len({groups[f] for f in rest}) > 1:
        parts = max(2, int(round(1.0 / val_fraction)))
        # Nearest the target, not simply the first part: that one holds the largest group, so
        # a root of two drives (51 + 9 frames) would validate on 85 % of its frames.
        dealt = grouped_folds(rest, groups, parts, seed + 1)
        target = val_fraction * len(rest)
        val = set(min(dealt, key=lambda part: (abs(len(part) - target) if part else np.inf,
                                               dealt.index(part))))
    train = [f for f in rest if f not in val]
    return {"train": tuple(sorted(train)), "val": tuple(sorted(val)),
            "test": tuple(sorted(test))}


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m occjax.folds ROOT``: the scan-continuity groups of ROOT's labelled frames."""
    import argparse

    from occjax.data.objects import list_frames

    parser = argparse.ArgumentParser(prog="python -m occjax.folds",
                                     description=main.__doc__.split("\n")[0])
    parser.add_argument("root", metavar="KITTI_ROOT", help="KITTI object root (training/)")
    root = parser.parse_args(argv).root
    ids = list_frames(root)
    grids = {f: occupancy(_read(root, f)) for f in ids}
    groups = link_groups(grids)
    by_group: dict[str, list[str]] = {}
    for f, g in groups.items():
        by_group.setdefault(g, []).append(f)
    for g, frames in by_group.items():
        others = [f for f in ids if groups[f] != g]
        cross = max((overlap(grids[a], grids[b]) for a in frames[:5] for b in others[:40]),
                    default=0.0)
        print(f"{g}: {len(frames)} frames ({frames[0]} .. {frames[-1]}); best overlap with "
              f"another group (first 5 x 40 frames): {cross:.2f}")
    return 0


def _read(root, fid):
    from occjax.data.kitti import frame_paths, read_velodyne

    return read_velodyne(frame_paths(root, "training", fid)["velodyne"])


if __name__ == "__main__":
    from occjax import cli

    cli.run(cli.entry_point(main))
