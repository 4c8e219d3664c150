"""KITTI 7 classes: 4D input whose o = 1 points are drawn uniformly in the box
(as many as `occ` gives). Control: the box extent without any visibility reasoning.

Run (CPU preset): `make exp CONFIG=kitti7_box_fill`
  = `python -m occjax.train --config kitti7_box_fill --workdir experiments/kitti7_box_fill`.
Presets: `:small` (smoke run), `:paper` (the paper's setting). All fields: configs/common.py.
"""

from configs import common


def get_config(arg: str = ""):
    return common.get_base(num_classes=7, input_mode="box_fill", arg=arg)
