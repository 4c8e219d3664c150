"""Class maps: KITTI object types -> the paper's 7 or 5 classes.

7 classes: Car, Van, Truck, Pedestrian, Cyclist, Tram, Misc.
5 classes: Vehicle (Car + Van + Truck), Pedestrian, Cyclist, Tram, Misc.
DontCare is never a class. ``Person_sitting`` is not among the paper's classes; what happens to it
is the ``person_sitting`` option: "drop" (default: not used for training or testing, counted by
the dataset index), "pedestrian" (merged into Pedestrian) or "misc".

The dataset constants that the simulator, the benchmarks and the summaries share live here too:
the paper's test-set class shares and KITTI's published per-class box sizes.
"""

from __future__ import annotations

CLASSES_7 = ("Car", "Van", "Truck", "Pedestrian", "Cyclist", "Tram", "Misc")
CLASSES_5 = ("Vehicle", "Pedestrian", "Cyclist", "Tram", "Misc")
PERSON_SITTING_OPTIONS = ("drop", "pedestrian", "misc")
IGNORED = -1  # class index of objects that take no part (DontCare, dropped Person_sitting)

# Class shares of the paper's 7-class KITTI test set (Zhang, Fu, Dai), summing to 1.
PAPER_TEST_SHARES = {
    "Car": 0.626,
    "Van": 0.108,
    "Truck": 0.038,
    "Pedestrian": 0.142,
    "Cyclist": 0.036,
    "Tram": 0.026,
    "Misc": 0.024,
}

# KITTI trainval per-class box statistics, (class, (mean, std) of h, (mean, std) of w, (mean,
# std) of l) in m: the means are the per-class averages commonly quoted for KITTI's 7481 training
# frames, the stds approximate.
KITTI_SIZE_STATS = (
    ("Car", (1.53, 0.14), (1.63, 0.10), (3.88, 0.43)),
    ("Van", (2.21, 0.32), (1.90, 0.14), (5.08, 0.60)),
    ("Truck", (3.25, 0.45), (2.59, 0.18), (10.11, 3.0)),
    ("Pedestrian", (1.76, 0.11), (0.66, 0.14), (0.84, 0.23)),
    ("Cyclist", (1.74, 0.09), (0.60, 0.12), (1.76, 0.18)),
    ("Tram", (3.53, 0.18), (2.54, 0.19), (16.09, 5.0)),
    ("Misc", (1.91, 0.86), (1.51, 0.56), (3.58, 2.4)),
)

# The same means as (l, w, h) per class, m.
KITTI_SIZE_MEANS = {c: (l[0], w[0], h[0]) for c, h, w, l in KITTI_SIZE_STATS}

# Frustum PointNets' per-class mean sizes (l, w, h) in m over KITTI train (Qi et al., CVPR 2018,
# github.com/charlesq34/frustum-pointnets, models/model_util.py g_type_mean_size): an independent
# computation of KITTI_SIZE_MEANS (they agree to within 0.1 m).
FRUSTUM_SIZE_MEANS = {
    "Car": (3.883, 1.629, 1.526),
    "Van": (5.068, 1.901, 2.205),
    "Truck": (10.136, 2.585, 3.252),
    "Pedestrian": (0.844, 0.661, 1.763),
    "Cyclist": (1.763, 0.597, 1.737),
    "Tram": (16.172, 2.532, 3.531),
    "Misc": (3.643, 1.543, 1.923),
}

_TO_7 = {t: i for i, t in enumerate(CLASSES_7)}
_7_TO_5 = {"Car": "Vehicle", "Van": "Vehicle", "Truck": "Vehicle"}


def class_names(num_classes: int) -> tuple[str, ...]:
    """The class names for 7 or 5 classes, in index order."""
    if num_classes == 7:
        return CLASSES_7
    if num_classes == 5:
        return CLASSES_5
    raise ValueError(f"num_classes must be 7 or 5, got {num_classes}")


def class_index(kitti_type: str, num_classes: int, person_sitting: str = "drop") -> int:
    """Index of a KITTI type among ``class_names(num_classes)``, or IGNORED (-1).

    Raises ValueError for a type KITTI does not define or an unknown ``person_sitting`` option.
    """
    if person_sitting not in PERSON_SITTING_OPTIONS:
        raise ValueError(
            f"person_sitting must be one of {PERSON_SITTING_OPTIONS}, got {person_sitting!r}"
        )
    names = class_names(num_classes)
    if kitti_type == "DontCare":
        return IGNORED
    if kitti_type == "Person_sitting":
        if person_sitting == "drop":
            return IGNORED
        kitti_type = "Pedestrian" if person_sitting == "pedestrian" else "Misc"
    if kitti_type not in _TO_7:
        raise ValueError(f"unknown KITTI object type {kitti_type!r}")
    if num_classes == 5:
        kitti_type = _7_TO_5.get(kitti_type, kitti_type)
    return names.index(kitti_type)
