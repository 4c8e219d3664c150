"""The box-size-only control: fitted on box sizes, rows and summary as evaluate's, CLI errors."""

from __future__ import annotations

import numpy as np
import pytest

from occjax import box_size_baseline as bsb
from occjax.data import CLASSES_7, labels_to_boxes, load_frame, points_in_boxes
from occjax.data.boxes import BoxNoise, box_noise_draws, perturb_boxes

NAMES = ("Small", "Long", "Tall")
# (l, w, h) centres of three classes told apart by their size only
CENTRES = np.array([[1.0, 1.0, 1.0], [6.0, 2.0, 2.0], [1.0, 1.0, 4.0]])


def _sizes(n, seed):
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 3, n)
    return CENTRES[labels] * rng.uniform(0.85, 1.15, (n, 3)), labels


@pytest.mark.parametrize("hidden", [0, 8])
def test_fit_separates_classes_by_size(hidden):
    dims, labels = _sizes(300, 0)
    model = bsb.fit(dims, labels, NAMES, hidden=hidden, steps=500)
    test, truth = _sizes(200, 1)
    probs = bsb.predict_probs(model, test)
    assert probs.shape == (200, 3)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, rtol=1e-5)
    assert (probs.argmax(axis=1) == truth).mean() == 1.0
    # the sizes alone decide: twice the size of a small box reads as no longer small
    assert bsb.predict_probs(model, [[1.0, 1.0, 1.0]])[0].argmax() == 0


def test_rows_are_evaluate_s_and_count_points_in_the_perturbed_box(kitti_root):
    frame = load_frame(kitti_root, "000001")
    noise = BoxNoise(0.2, 0.1, 5.0)
    objs = bsb.frame_box_objects(frame, noise, seed=3)
    labels = [lab for lab in frame.labels if lab.type != "DontCare"]
    moved = perturb_boxes(labels_to_boxes(labels, frame.calib), noise,
                          box_noise_draws(3, "000001", len(labels)))
    np.testing.assert_allclose(objs.box[:, :6], moved[:, :6], atol=1e-6)
    counts = points_in_boxes(frame.points, objs.box).sum(axis=1)
    assert np.abs(objs.n_points - counts).max() <= 2
    model = bsb.fit(*_sizes(60, 0), CLASSES_7, hidden=0, steps=50)
    rows = bsb.prediction_rows(model, objs, 7, "drop", min_points=5)
    assert {"frame", "index", "type", "truth", "kitti_occluded", "distance", "n_points",
            "n_occluded", "in_metrics", "predicted", "probability", "probs"} <= set(rows[0])
    for r, n, lab in zip(rows, objs.n_points, labels, strict=True):
        assert r["type"] == lab.type
        assert r["truth"] == (None if lab.type == "Person_sitting" else lab.type)
        assert r["in_metrics"] == (r["truth"] is not None and n >= 5)
    assert any(r["in_metrics"] for r in rows) and not all(r["in_metrics"] for r in rows)


def test_cli_errors(tmp_path, capsys):
    assert bsb.main(["--config", "kitti7_occ", "--eval-kitti", str(tmp_path)]) == 1
    assert capsys.readouterr().err.startswith("error:")
    for bad in (["--hidden", "-1"], ["--box-noise", "1,2"]):
        with pytest.raises(SystemExit) as exc:
            bsb.main(["--config", "kitti7_occ", "--eval-kitti", str(tmp_path), *bad])
        assert exc.value.code == 2
