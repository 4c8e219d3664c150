"""Classification metrics (pure NumPy): overall, mean-class, per-class accuracy, confusion matrix,
and accuracy per KITTI occlusion level.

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


def accuracy_by_occlusion(
    labels: np.ndarray, preds: np.ndarray, occluded: np.ndarray, num_classes: int
) -> dict[int, dict[str, float]]:
    """Per KITTI occlusion level 0..3: count, overall and mean-class accuracy of those objects."""
    labels, preds = _check(labels, preds, num_classes)
    occluded = np.asarray(occluded)
    if occluded.shape != labels.shape:
        raise ValueError(f"occluded {occluded.shape} must match labels {labels.shape}")
    out = {}
    for level in OCCLUSION_LEVELS:
        sel = occluded == level
        out[level] = {
            "count": int(sel.sum()),
            "overall_accuracy": overall_accuracy(labels[sel], preds[sel]),
            "mean_class_accuracy": mean_class_accuracy(labels[sel], preds[sel], num_classes),
        }
    return out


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


def classification_report(
    labels: np.ndarray,
    preds: np.ndarray,
    num_classes: int,
    class_names: Sequence[str],
    occluded: np.ndarray | None = None,
) -> dict[str, Any]:
    """Every metric above in one JSON-ready dict (NaN -> None).

    Keys: count, overall_accuracy, mean_class_accuracy, per_class_accuracy {name: acc},
    class_counts {name: n}, class_shares {name: fraction}, confusion (C x C lists),
    and by_occlusion {"0".."3": {...}} when ``occluded`` is given.
    """
    if len(class_names) != num_classes:
        raise ValueError(f"{len(class_names)} class names for {num_classes} classes")
    cm = confusion_matrix(labels, preds, num_classes)
    counts = cm.sum(axis=1)
    n = int(counts.sum())
    report: dict[str, Any] = {
        "count": n,
        "overall_accuracy": overall_accuracy(labels, preds),
        "mean_class_accuracy": mean_class_accuracy(labels, preds, num_classes),
        "per_class_accuracy": dict(
            zip(class_names, per_class_accuracy(labels, preds, num_classes).tolist(), strict=True)
        ),
        "class_counts": dict(zip(class_names, counts.tolist(), strict=True)),
        "class_shares": dict(zip(class_names, (counts / max(n, 1)).tolist(), strict=True)),
        "confusion": cm.tolist(),
    }
    if occluded is not None:
        by_level = accuracy_by_occlusion(labels, preds, occluded, num_classes)
        report["by_occlusion"] = {str(k): v for k, v in by_level.items()}
    return nan_to_none(report)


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
    """Human-readable summary of a run's results.json."""
    test = results["test"]
    names = results["class_names"]
    rows = [
        f"\n== {results['config']} on {results['data']['source']} data ({results['data']['root']})",
        "objects: " + ", ".join(f"{k} {v}" for k, v in results["num_objects"].items()),
        f"best epoch {results['best_epoch']} (val mean-class acc "
        f"{fmt(results['best_val_mean_class_accuracy'])})",
        f"test overall accuracy     {fmt(test['overall_accuracy'])}",
        f"test mean class accuracy  {fmt(test['mean_class_accuracy'])}",
        f"majority-class share      {fmt(results['majority_class_share'])}",
        "",
        f"{'class':12s} {'count':>6s} {'share':>6s} {'acc':>6s}",
    ]
    for n in names:
        rows.append(f"{n:12s} {test['class_counts'][n]:6d} {test['class_shares'][n]:6.3f} "
                    f"{fmt(test['per_class_accuracy'][n]):>6s}")
    rows.append("")
    rows.append(f"{'occlusion':12s} {'count':>6s} {'acc':>6s} {'mean-cls':>8s}")
    for level, v in test.get("by_occlusion", {}).items():
        rows.append(f"{level:12s} {v['count']:6d} {fmt(v['overall_accuracy']):>6s} "
                    f"{fmt(v['mean_class_accuracy']):>8s}")
    rows.append("")
    rows.append(f"outputs in {workdir}/: config.json metrics.jsonl results.json "
                "confusion_matrix.png per_class_accuracy.png checkpoints/")
    return "\n".join(rows)
