"""Classification metrics (pure NumPy): overall, mean-class, per-class accuracy, confusion matrix,
and the one metrics record (:func:`metrics_record`) that training, evaluation and the sweep write
and read: those figures per class, per KITTI occlusion level and distance band, with
frame-bootstrap 95 % intervals (``occjax.bootstrap``) and the predictions themselves.

Conventions:
  * ``labels`` and ``preds`` are (N,) integer class indices in ``[0, num_classes)``.
  * ``confusion[i, j]`` counts objects of true class ``i`` predicted as ``j`` (rows = truth).
  * Per-class accuracy of a class absent from the evaluated set is NaN; the mean class accuracy
    (the paper's "accuracy avg. class") averages over the classes present only.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

OCCLUSION_LEVELS = (
    0,
    1,
    2,
    3,
)  # KITTI label field: 0 fully visible .. 2 largely occluded, 3 unknown


def _check(
    labels: np.ndarray, preds: np.ndarray, num_classes: int
) -> tuple[np.ndarray, np.ndarray]:
    labels = np.asarray(labels)
    preds = np.asarray(preds)
    if labels.shape != preds.shape or labels.ndim != 1:
        raise ValueError(f"labels {labels.shape} and preds {preds.shape} must be equal (N,) shapes")
    for name, arr in (("labels", labels), ("preds", preds)):
        if arr.size and (arr.min() < 0 or arr.max() >= num_classes):
            raise ValueError(
                f"{name} must lie in [0, {num_classes}), got [{arr.min()}, {arr.max()}]"
            )
    return labels.astype(np.int64), preds.astype(np.int64)


def confusion_matrix(labels: np.ndarray, preds: np.ndarray, num_classes: int) -> np.ndarray:
    """(C, C) int64 counts: ``[true, predicted]``."""
    labels, preds = _check(labels, preds, num_classes)
    cm = np.zeros((num_classes, num_classes), np.int64)
    np.add.at(cm, (labels, preds), 1)
    return cm


def overall_accuracy(labels: np.ndarray, preds: np.ndarray) -> float:
    """Fraction of correct predictions; NaN for an empty set."""
    labels, preds = np.asarray(labels), np.asarray(preds)
    if labels.size == 0:
        return float("nan")
    return float(np.mean(labels == preds))


def per_class_accuracy(labels: np.ndarray, preds: np.ndarray, num_classes: int) -> np.ndarray:
    """(C,) float64 recall of each class (correct / objects of the class); NaN where absent."""
    cm = confusion_matrix(labels, preds, num_classes)
    support = cm.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(support > 0, np.diag(cm) / np.maximum(support, 1), np.nan)


def mean_class_accuracy(labels: np.ndarray, preds: np.ndarray, num_classes: int) -> float:
    """Mean of the per-class accuracies over the classes present in ``labels``; NaN if none."""
    acc = per_class_accuracy(labels, preds, num_classes)
    present = ~np.isnan(acc)
    return float(acc[present].mean()) if present.any() else float("nan")


def nan_to_none(x: Any) -> Any:
    """JSON-safe copy of nested dicts / lists / floats: NaN -> None (JSON has no NaN)."""
    if isinstance(x, dict):
        return {k: nan_to_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [nan_to_none(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return None if np.isnan(x) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


# (name, lower bound, upper bound) in m of the distance from the sensor in the ground plane
DISTANCE_BANDS = (("0-20", 0.0, 20.0), ("20-40", 20.0, 40.0), ("40+", 40.0, float("inf")))
# Keys every metrics record has (``read_record`` checks them).
RECORD_KEYS = ("objects", "overall", "mean_class", "per_class", "confusion", "classes",
               "absent_classes", "per_occlusion", "ci95", "data", "predictions")


def _scores(truth: np.ndarray, pred: np.ndarray, num_classes: int) -> dict[str, Any]:
    return {"n": int(truth.size), "overall": overall_accuracy(truth, pred),
            "mean_class": mean_class_accuracy(truth, pred, num_classes)}


def metrics_record(labels: np.ndarray, preds: np.ndarray, class_names: Sequence[str],
                   frames: Sequence, index: Sequence[int] | None = None, *,
                   occluded: np.ndarray | None = None, distance: np.ndarray | None = None,
                   data: Any = None, ci: bool = True,
                   resamples: int | None = None, seed: int | None = None) -> dict[str, Any]:
    """The one metrics record of a classified set (what train's results.json ``test``,
    ``evaluate --json``'s summary and the sweep's summary hold); JSON-ready (NaN -> None).

    Args:
      labels, preds: (N,) int class indices; class_names: the C names.
      frames: (N,) frame id of each object (the bootstrap resamples frames); index: (N,) the
        object's index in its frame (with the frame, it names the object for paired
        comparisons; default 0..N-1).
      occluded: (N,) KITTI occlusion level 0..3; distance: (N,) m from the sensor in the ground
        plane (per_distance bands of DISTANCE_BANDS).
      data: what the objects are (e.g. {"source": "kitti", "root": ...}), recorded as given.
      ci: the frame-bootstrap 95 % intervals (``occjax.bootstrap``); off: ``ci95`` None.
    Keys: objects, overall, mean_class (over the classes present), per_class {name: {n, acc}},
    confusion [true][predicted], classes, absent_classes, per_occlusion {"0".."3": {n, overall,
    mean_class}} ({} without ``occluded``), per_distance {band: {...}} (with ``distance``),
    ci95 {overall: [lo, hi], mean_class: [lo, hi], resamples, seed, frames, unit}, data, and
    predictions {frame, index, truth, predicted} (lists, class indices).
    """
    from occjax import bootstrap

    names = list(class_names)
    c = len(names)
    labels, preds = _check(labels, preds, c)
    frames = np.asarray(frames).astype(str).reshape(-1)
    if frames.shape != labels.shape:
        raise ValueError(f"frames {frames.shape} must match labels {labels.shape}")
    index = np.arange(labels.size) if index is None else np.asarray(index, np.int64)
    cm = confusion_matrix(labels, preds, c)
    support = cm.sum(axis=1)
    acc = per_class_accuracy(labels, preds, c)
    record: dict[str, Any] = {
        "objects": int(labels.size),
        "overall": overall_accuracy(labels, preds),
        "mean_class": mean_class_accuracy(labels, preds, c),
        "per_class": {n: {"n": int(support[i]), "acc": float(acc[i])}
                      for i, n in enumerate(names)},
        "confusion": cm.tolist(),
        "classes": names,
        "absent_classes": [n for i, n in enumerate(names) if support[i] == 0],
        "per_occlusion": {},
        "ci95": None,
        "data": data,
        "predictions": {"frame": frames.tolist(), "index": index.tolist(),
                        "truth": labels.tolist(), "predicted": preds.tolist()},
    }
    if occluded is not None:
        level = np.asarray(occluded)
        if level.shape != labels.shape:
            raise ValueError(f"occluded {level.shape} must match labels {labels.shape}")
        record["per_occlusion"] = {str(lv): _scores(labels[level == lv], preds[level == lv], c)
                                   for lv in OCCLUSION_LEVELS}
    if distance is not None:
        dist = np.asarray(distance, np.float64)
        record["per_distance"] = {band: _scores(labels[(dist >= lo) & (dist < hi)],
                                                preds[(dist >= lo) & (dist < hi)], c)
                                  for band, lo, hi in DISTANCE_BANDS}
    if ci:
        kw = {k: v for k, v in (("resamples", resamples), ("seed", seed)) if v is not None}
        record["ci95"] = bootstrap.accuracy_ci95((labels == preds).astype(np.float64), labels,
                                                 frames, c, **kw)
    return nan_to_none(record)


def read_record(record: dict[str, Any], where: str = "metrics record") -> dict[str, Any]:
    """The record itself after checking it has every key of RECORD_KEYS (ValueError naming
    ``where`` and the missing keys, e.g. a results.json written by an older occjax)."""
    if not isinstance(record, dict):
        raise ValueError(f"{where}: not a metrics record (a JSON object expected)")
    missing = [k for k in RECORD_KEYS if k not in record]
    if missing:
        raise ValueError(f"{where}: not a metrics record of this occjax, missing "
                         f"{', '.join(missing)} (train or evaluate the run again)")
    return record


def record_objects(record: dict[str, Any]) -> dict[tuple[str, int], tuple[int, int]]:
    """{(frame, index): (truth, predicted)} of a record's predictions."""
    p = read_record(record)["predictions"]
    return {(f, int(i)): (int(t), int(q))
            for f, i, t, q in zip(p["frame"], p["index"], p["truth"], p["predicted"],
                                  strict=True)}


def majority_share(record: dict[str, Any]) -> float | None:
    """Share of the most frequent true class among a record's objects (None when empty)."""
    n = [v["n"] for v in record["per_class"].values()]
    return max(n) / sum(n) if sum(n) else None


# ------------------------------------------------------------------------------------ tables


def run_class_names(num_classes: int) -> tuple[str, ...]:
    """The paper's names for 7 or 5 classes; 'class0'.. for other counts (in-memory tests)."""
    from occjax.data.classes import class_names

    if num_classes in (5, 7):
        return class_names(num_classes)
    return tuple(f"class{i}" for i in range(num_classes))


def fmt(x: float | None) -> str:
    """A 3-decimal accuracy, 'n/a' for None."""
    return "  n/a" if x is None else f"{x:.3f}"


def summary_table(results: dict, workdir) -> str:
    """Human-readable summary of a run's results.json (its ``test`` a metrics record)."""
    test = read_record(results["test"], f"{workdir}/results.json test")
    names = results["class_names"]
    ci = test.get("ci95") or {}

    def interval(key):
        lo, hi = ci.get(key) or (None, None)
        return "" if lo is None else f"  (95 % CI {lo:.3f}-{hi:.3f}, frames resampled)"

    n_all = max(test["objects"], 1)
    rows = [
        f"\n== {results['config']} on {results['data']['source']} data ({results['data']['root']})",
        "objects: " + ", ".join(f"{k} {v}" for k, v in results["num_objects"].items()),
        f"best epoch {results['best_epoch']} (val mean-class acc "
        f"{fmt(results['best_val_mean_class_accuracy'])})",
        f"test overall accuracy     {fmt(test['overall'])}{interval('overall')}",
        f"test mean class accuracy  {fmt(test['mean_class'])}{interval('mean_class')}",
        f"majority-class share      {fmt(results['majority_class_share'])}",
        "",
        f"{'class':12s} {'count':>6s} {'share':>6s} {'acc':>6s}",
    ]
    for n in names:
        v = test["per_class"][n]
        rows.append(f"{n:12s} {v['n']:6d} {v['n'] / n_all:6.3f} {fmt(v['acc']):>6s}")
    rows.append("")
    rows.append(f"{'occlusion':12s} {'count':>6s} {'acc':>6s} {'mean-cls':>8s}")
    for level, v in test.get("per_occlusion", {}).items():
        rows.append(f"{level:12s} {v['n']:6d} {fmt(v['overall']):>6s} "
                    f"{fmt(v['mean_class']):>8s}")
    rows.append("")
    rows.append(f"outputs in {workdir}/: config.json metrics.jsonl results.json "
                "confusion_matrix.png per_class_accuracy.png checkpoints/")
    return "\n".join(rows)


def seed_mean_correct(records: Sequence[dict[str, Any]], keys: Sequence | None = None
                      ) -> tuple[list[tuple[str, int]], np.ndarray, np.ndarray, np.ndarray]:
    """The objects that every record holds, with the share of records that got each right.

    ``records``: metrics records of the same test objects (e.g. one per seed). ``keys``: the
    (frame, index) objects to use (default: those of every record, in sorted order); ValueError
    when a record lacks one or two records disagree on an object's true class.
    Returns (keys, (N,) frame ids, (N,) true class, (N,) float share correct in [0, 1]).
    """
    objects = [record_objects(r) for r in records]
    if not objects:
        raise ValueError("no metrics record given")
    if keys is None:
        keys = sorted(set.intersection(*(set(o) for o in objects)))
    keys = list(keys)
    truth = np.array([objects[0][k][0] for k in keys], np.int64)
    correct = np.zeros(len(keys))
    for o in objects:
        missing = [k for k in keys if k not in o]
        if missing:
            raise ValueError(f"object {missing[0]} is not in every metrics record")
        t = np.array([o[k][0] for k in keys], np.int64)
        if not np.array_equal(t, truth):
            raise ValueError("the metrics records disagree on the true class of their objects")
        correct += np.array([o[k][1] for k in keys], np.int64) == truth
    frames = np.array([k[0] for k in keys], dtype=str)
    return keys, frames, truth, correct / len(objects)


def pool_records(records: Sequence[dict[str, Any]], data: Any = None) -> dict[str, Any]:
    """One metrics record of the objects of several records of disjoint test sets (e.g. the
    folds of a cross-validation), recomputed from their predictions (per_occlusion is not kept:
    the predictions do not hold the levels). ValueError when the classes differ or an object
    (frame, index) is in two of them."""
    if not records:
        raise ValueError("no metrics record to pool")
    names = read_record(records[0])["classes"]
    seen: set = set()
    cols: dict[str, list] = {"frame": [], "index": [], "truth": [], "predicted": []}
    for r in records:
        if read_record(r)["classes"] != names:
            raise ValueError("the records to pool have different classes")
        keys = set(record_objects(r))
        if keys & seen:
            raise ValueError(f"object {sorted(keys & seen)[0]} is in two of the pooled records")
        seen |= keys
        for k in cols:
            cols[k] += list(r["predictions"][k])
    return metrics_record(np.array(cols["truth"], np.int64), np.array(cols["predicted"], np.int64),
                          names, np.array(cols["frame"], dtype=str),
                          np.array(cols["index"], np.int64), data=data)
