"""KITTI 7 classes: 3D input (x, y, z) of the measured points plus the box's l, w, h
given to the classifier head. Control: the strongest 3D baseline that knows the box extent.

Run (CPU preset): `make exp CONFIG=kitti7_raw_box`
  = `python -m occjax.train --config kitti7_raw_box --workdir experiments/kitti7_raw_box`.
Presets: `:small` (smoke run), `:paper` (the paper's setting). All fields: configs/common.py.
"""

from configs import common


def get_config(arg: str = ""):
    return common.get_base(num_classes=7, input_mode="raw_box", arg=arg)
