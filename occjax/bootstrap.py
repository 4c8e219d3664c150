"""Bootstrap 95 % intervals of accuracies, resampling frames (a cluster bootstrap; pure NumPy).

The objects of one frame are not independent (same scene, same sensor pass, often the same
parked row of cars), so a resample draws the test *frames* with replacement, each drawn frame
bringing all its objects. A resample is a (F,) vector of multiplicities (how often each frame
was drawn, summing to F); an object's weight is its frame's multiplicity.

The per-object score is ``correct`` in [0, 1]: 1 / 0 for one model's prediction, or the share of
seeds that got the object right (then the statistic is the mean over seeds of the accuracy,
since every seed is tested on the same objects). Statistics of a resample:

* overall: ``sum(w * correct) / sum(w)``;
* mean_class: the mean over the classes present in the resample of
  ``sum(w * correct * [label = c]) / sum(w * [label = c])`` (the paper's accuracy avg. class).

With ``groups`` (one label per object, e.g. the drive of its frame) the resampled units are the
groups instead: a drawn group brings all its frames' objects (consecutive scans of one drive
are not independent either); the records then say ``"unit": "group"`` and how many groups.

Paired differences of two inputs / models tested on the same objects (B minus A) use the same
resamples for both, so the interval is that of the difference, not of two separate figures.
The interval is the percentile interval: the 2.5 % and 97.5 % quantiles of the statistic over
the resamples, each the smallest value whose empirical CDF reaches the level (NumPy's
``inverted_cdf``), so an interval endpoint is always a value some resample took.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

DEFAULT_RESAMPLES = 2000
DEFAULT_SEED = 0
LEVEL = 0.95
STATISTICS = ("overall", "mean_class")


def frame_index(frames: Sequence) -> tuple[np.ndarray, int]:
    """((N,) int64 index of each object's frame among the distinct frames, F)."""
    _, inverse = np.unique(np.asarray(frames).astype(str), return_inverse=True)
    inverse = inverse.reshape(-1).astype(np.int64)
    return inverse, int(inverse.max()) + 1 if inverse.size else 0


def resample_counts(num_frames: int, resamples: int = DEFAULT_RESAMPLES,
                    seed: int = DEFAULT_SEED) -> np.ndarray:
    """(R, F) int64 multiplicities of F frames drawn with replacement, R times (seeded)."""
    if num_frames < 1:
        raise ValueError("a bootstrap needs at least one frame")
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    rng = np.random.default_rng(seed)
    return rng.multinomial(num_frames, np.full(num_frames, 1.0 / num_frames), size=resamples)


def resampled_statistics(correct: np.ndarray, labels: np.ndarray, frames: np.ndarray,
                         counts: np.ndarray, num_classes: int) -> dict[str, np.ndarray]:
    """{statistic: (R,) float64} of every resample (rows of ``counts``, (R, F) multiplicities).

    correct: (N,) float in [0, 1]; labels: (N,) int class; frames: (N,) int frame index < F.
    A class absent from a resample is left out of its mean_class; NaN where no class is present.
    """
    correct = np.asarray(correct, np.float64)
    labels = np.asarray(labels, np.int64)
    frames = np.asarray(frames, np.int64)
    counts = np.asarray(counts, np.float64)
    # per frame and class: objects and correct sums, so a resample is a (R, F) @ (F, C) product
    f = counts.shape[1]
    objects = np.zeros((f, num_classes))
    right = np.zeros((f, num_classes))
    np.add.at(objects, (frames, labels), 1.0)
    np.add.at(right, (frames, labels), correct)
    n_class = counts @ objects  # (R, C)
    r_class = counts @ right
    with np.errstate(invalid="ignore", divide="ignore"):
        overall = r_class.sum(1) / n_class.sum(1)
        acc = np.where(n_class > 0, r_class / np.where(n_class > 0, n_class, 1.0), np.nan)
        present = (n_class > 0).sum(1)
        mean_class = np.where(present > 0, np.nansum(acc, 1) / np.maximum(present, 1), np.nan)
    return {"overall": overall, "mean_class": mean_class}


def percentile_interval(values: np.ndarray, level: float = LEVEL) -> list[float | None]:
    """[low, high] percentile interval of the finite values (``inverted_cdf``); Nones if none."""
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return [None, None]
    tail = (1.0 - level) / 2.0
    lo, hi = np.quantile(values, [tail, 1.0 - tail], method="inverted_cdf")
    return [float(lo), float(hi)]


def _prepare(labels, frames, *corrects, groups=None):
    """(labels, (N,) index of each object's resampled unit, number of units, record fields)."""
    labels = np.asarray(labels, np.int64)
    for c in corrects:
        if np.shape(c) != labels.shape or labels.ndim != 1:
            raise ValueError(f"correct {np.shape(c)} and labels {labels.shape} must be equal (N,)")
    if len(frames) != labels.size:
        raise ValueError(f"{len(frames)} frames for {labels.size} objects")
    index, num_frames = frame_index(frames)
    fields = {"frames": num_frames, "unit": "frame"}
    if groups is not None:
        if len(groups) != labels.size:
            raise ValueError(f"{len(groups)} groups for {labels.size} objects")
        index, num_groups = frame_index(groups)
        fields = {"frames": num_frames, "groups": num_groups, "unit": "group"}
        return labels, index, num_groups, fields
    return labels, index, num_frames, fields


def accuracy_ci95(correct, labels, frames, num_classes: int, *,
                  resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED,
                  groups=None) -> dict:
    """Frame-bootstrap 95 % intervals of overall and mean-class accuracy.

    Args: correct (N,) in [0, 1]; labels (N,) int; frames (N,) frame ids (any hashable as str);
    groups: (N,) group of each object's frame, resampled instead of the frames (None: frames).
    Returns {"overall": [lo, hi], "mean_class": [lo, hi], "resamples", "seed", "frames",
    "unit": "frame"} (with groups: also "groups", their number, and "unit": "group");
    intervals of Nones for no object.
    """
    labels, index, units, fields = _prepare(labels, frames, correct, groups=groups)
    out = {"resamples": int(resamples), "seed": int(seed), **fields}
    if units == 0:
        return {**{s: [None, None] for s in STATISTICS}, **out}
    stats = resampled_statistics(correct, labels, index,
                                 resample_counts(units, resamples, seed), num_classes)
    return {**{s: percentile_interval(stats[s]) for s in STATISTICS}, **out}


def paired_difference_ci95(correct_a, correct_b, labels, frames, num_classes: int, *,
                           resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED,
                           groups=None) -> dict:
    """B minus A on the same objects: the difference of each statistic and its frame-bootstrap
    95 % interval (the same resamples for both; ``groups`` as in :func:`accuracy_ci95`).

    Returns {"overall": {"diff", "ci95": [lo, hi], "excludes_zero"}, "mean_class": {...},
    "resamples", "seed", "frames", "unit"} (and "groups"). ``excludes_zero`` is True where the
    interval lies entirely above or below 0 (only then does one beat the other).
    """
    labels, index, units, fields = _prepare(labels, frames, correct_a, correct_b, groups=groups)
    out: dict = {"resamples": int(resamples), "seed": int(seed), **fields}
    if units == 0:
        return {**{s: {"diff": None, "ci95": [None, None], "excludes_zero": False}
                   for s in STATISTICS}, **out}
    counts = resample_counts(units, resamples, seed)
    ones = np.ones((1, units), np.int64)  # the test set itself
    a = resampled_statistics(correct_a, labels, index, counts, num_classes)
    b = resampled_statistics(correct_b, labels, index, counts, num_classes)
    a0 = resampled_statistics(correct_a, labels, index, ones, num_classes)
    b0 = resampled_statistics(correct_b, labels, index, ones, num_classes)
    for s in STATISTICS:
        lo, hi = percentile_interval(b[s] - a[s])
        out[s] = {"diff": float(b0[s][0] - a0[s][0]), "ci95": [lo, hi],
                  "excludes_zero": lo is not None and (lo > 0 or hi < 0)}
    return out


def verdict(name_a: str, name_b: str, paired: dict, statistic: str = "mean_class") -> str:
    """'B beats A' / 'A beats B' where the paired interval of B minus A excludes 0, else
    'no difference shown'."""
    d = paired[statistic]
    if not d["excludes_zero"]:
        return "no difference shown"
    return f"{name_b} beats {name_a}" if d["ci95"][0] > 0 else f"{name_a} beats {name_b}"
