"""occjax.metrics against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occjax import metrics

# 10 objects, 3 classes (0: 5 objects, 1: 3, 2: 2), hand-checked below.
LABELS = np.array([0, 0, 0, 0, 0, 1, 1, 1, 2, 2])
PREDS = np.array([0, 0, 0, 1, 2, 1, 1, 0, 2, 2])
OCCL = np.array([0, 0, 1, 1, 2, 0, 1, 2, 3, 3])


def test_confusion_matrix_by_hand():
    cm = metrics.confusion_matrix(LABELS, PREDS, 3)
    np.testing.assert_array_equal(cm, [[3, 1, 1], [1, 2, 0], [0, 0, 2]])


def test_accuracies_by_hand():
    assert metrics.overall_accuracy(LABELS, PREDS) == pytest.approx(7 / 10)
    np.testing.assert_allclose(metrics.per_class_accuracy(LABELS, PREDS, 3), [3 / 5, 2 / 3, 1.0])
    assert metrics.mean_class_accuracy(LABELS, PREDS, 3) == pytest.approx((3 / 5 + 2 / 3 + 1) / 3)


def test_absent_class_is_nan_and_not_averaged():
    # 4 classes declared, class 3 never occurs; class 3 predicted once (a false positive).
    labels, preds = np.array([0, 0, 1, 2]), np.array([0, 3, 1, 1])
    acc = metrics.per_class_accuracy(labels, preds, 4)
    assert acc[:3].tolist() == [0.5, 1.0, 0.0] and math.isnan(acc[3])
    assert metrics.mean_class_accuracy(labels, preds, 4) == pytest.approx(0.5)


# frame of each object: frames "a" (objects 0-3), "b" (4-7), "c" (8, 9)
FRAMES = np.array(["a"] * 4 + ["b"] * 4 + ["c"] * 2)


def test_record_by_occlusion_by_hand():
    rec = metrics.metrics_record(LABELS, PREDS, ("a", "b", "c"), FRAMES, occluded=OCCL, ci=False)
    out = rec["per_occlusion"]
    # level 0: objects 0, 1, 5 all right; level 1: objects 2 (right), 3 (wrong), 6 (right);
    # level 2: objects 4 (wrong), 7 (wrong); level 3: objects 8, 9 right.
    assert [out[str(k)]["n"] for k in range(4)] == [3, 3, 2, 2]
    assert out["0"]["overall"] == 1.0
    assert out["1"]["overall"] == pytest.approx(2 / 3)
    assert out["1"]["mean_class"] == pytest.approx((1 / 2 + 1) / 2)  # class 0: 1/2, class 1: 1/1
    assert out["2"]["overall"] == 0.0
    assert out["3"]["mean_class"] == 1.0


def test_empty_and_invalid_inputs():
    empty = np.zeros(0, int)
    assert math.isnan(metrics.overall_accuracy(empty, empty))
    assert math.isnan(metrics.mean_class_accuracy(empty, empty, 3))
    with pytest.raises(ValueError, match="preds must lie in"):
        metrics.confusion_matrix(np.array([0]), np.array([3]), 3)
    with pytest.raises(ValueError, match="shapes"):
        metrics.confusion_matrix(np.array([0, 1]), np.array([0]), 3)


def test_record_matches_parts_and_is_json_safe():
    import json

    rec = metrics.metrics_record(LABELS, PREDS, ("a", "b", "c"), FRAMES, occluded=OCCL,
                                 distance=np.array([5, 15, 25, 35, 45, 5, 5, 5, 50, 60]),
                                 data={"source": "test"}, resamples=200)
    json.dumps(rec, allow_nan=False)
    assert metrics.read_record(rec) is rec
    assert rec["objects"] == 10 and rec["data"] == {"source": "test"}
    assert rec["per_class"] == {"a": {"n": 5, "acc": pytest.approx(3 / 5)},
                                "b": {"n": 3, "acc": pytest.approx(2 / 3)},
                                "c": {"n": 2, "acc": 1.0}}
    assert rec["confusion"] == [[3, 1, 1], [1, 2, 0], [0, 0, 2]]
    assert rec["per_distance"]["40+"]["n"] == 3 and rec["per_distance"]["0-20"]["n"] == 5
    assert rec["ci95"]["frames"] == 3 and rec["ci95"]["resamples"] == 200
    lo, hi = rec["ci95"]["overall"]
    assert lo <= rec["overall"] <= hi
    assert metrics.majority_share(rec) == pytest.approx(0.5)
    assert metrics.record_objects(rec)[("b", 4)] == (0, 2)  # object 4: class 0 read as 2
    # a level without objects gives None (NaN) rather than a number
    rec2 = metrics.metrics_record(LABELS, PREDS, ("a", "b", "c"), FRAMES, occluded=np.zeros(10),
                                  ci=False)
    assert rec2["per_occlusion"]["3"]["overall"] is None and rec2["ci95"] is None


def test_read_record_names_missing_keys():
    with pytest.raises(ValueError, match="results.json.*missing.*ci95"):
        metrics.read_record({"objects": 1, "overall": 1.0}, "results.json")


def test_pooled_folds_equal_the_record_of_all_objects():
    names = ("a", "b", "c")
    whole = metrics.metrics_record(LABELS, PREDS, names, FRAMES, ci=False)
    parts = [metrics.metrics_record(LABELS[s], PREDS[s], names, FRAMES[s], np.arange(10)[s],
                                    ci=False) for s in (slice(0, 4), slice(4, 10))]
    pooled = metrics.pool_records(parts)
    for key in ("objects", "overall", "mean_class", "per_class", "confusion"):
        assert pooled[key] == whole[key]
    assert pooled["ci95"]["frames"] == 3
    with pytest.raises(ValueError, match="in two of the pooled"):
        metrics.pool_records([parts[0], parts[0]])
