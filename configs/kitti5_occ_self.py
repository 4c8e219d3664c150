"""KITTI 5 classes: 4D input with only the self-occluded points.
Control: which of the paper's two occlusion sources carries the gain.

Run (CPU preset): `make exp CONFIG=kitti5_occ_self`
  = `python -m occjax.train --config kitti5_occ_self --workdir experiments/kitti5_occ_self`.
Presets: `:small` (smoke run), `:paper` (the paper's setting). All fields: configs/common.py.
"""

from configs import common


def get_config(arg: str = ""):
    return common.get_base(num_classes=5, input_mode="occ_self", arg=arg)
