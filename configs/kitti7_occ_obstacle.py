"""KITTI 7 classes: 4D input with only the obstacle-occluded points.
Control: which of the paper's two occlusion sources carries the gain.

Run (CPU preset): `make exp CONFIG=kitti7_occ_obstacle`
  = `python -m occjax.train --config kitti7_occ_obstacle --workdir experiments/kitti7_occ_obstacle`.
Presets: `:small` (smoke run), `:paper` (the paper's setting). All fields: configs/common.py.
"""

from configs import common


def get_config(arg: str = ""):
    return common.get_base(num_classes=7, input_mode="occ_obstacle", arg=arg)
