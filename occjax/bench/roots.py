"""The real KITTI folder a benchmark reads when none is named (one policy for every bench)."""

from __future__ import annotations

import os
from pathlib import Path

from occjax.data import find_kitti_root

# ``shared/kitti`` beside the checkout: the real sample frames the project's tests also read
SHARED_KITTI = Path(__file__).resolve().parents[2].parent / "shared" / "kitti"


def default_kitti_root(explicit: str | os.PathLike | None = None) -> Path | None:
    """``explicit``, else ``$KITTI_ROOT``, else ``data/kitti`` (``occjax.data.find_kitti_root``,
    which raises a named KittiFormatError for a given root without ``training/velodyne``), else
    ``../shared/kitti`` beside the checkout; None when there is none."""
    root = find_kitti_root(explicit)
    if root is not None:
        return root
    return SHARED_KITTI if (SHARED_KITTI / "training" / "velodyne").is_dir() else None
