"""python -m occjax.inspect on a real frame: JSON fields against independent computations."""

from __future__ import annotations

import json

import numpy as np
from test_occlusion import march, np_ground

from occjax import inspect as inspector
from occjax.data.boxes import labels_to_boxes, points_in_boxes
from occjax.data.kitti import load_frame
from occjax.frame import FrameSettings, frame_key, occlude_frame


def test_inspect_json_matches_independent_computation(kitti_root, capsys, tmp_path):
    assert inspector.main([str(kitti_root), "--frames", "10", "--json", "--plot",
                           str(tmp_path)]) == 0
    captured = capsys.readouterr()
    records = [json.loads(line) for line in captured.out.splitlines()]
    assert "summary" in captured.err

    frame = load_frame(kitti_root, "000010")
    labels = [lab for lab in frame.labels if lab.type != "DontCare"]
    assert [r["type"] for r in records] == [lab.type for lab in labels]  # label-file order
    assert [r["index"] for r in records] == list(range(len(labels)))
    assert all(r["frame"] == "000010" for r in records)
    assert [r["kitti_occluded"] for r in records] == [lab.occluded for lab in labels]
    for key in inspector.FIELDS:
        assert all(key in r for r in records)

    boxes = labels_to_boxes(labels, frame.calib)
    n_in = points_in_boxes(frame.points.astype(np.float64), boxes).sum(axis=1)
    assert [r["n_points"] for r in records] == n_in.tolist()
    bottom = boxes[:, 2] - boxes[:, 5] / 2  # box centre z minus half the height
    np.testing.assert_allclose([r["box_bottom_z"] for r in records], bottom, atol=1e-3)
    # bottom from the label directly: camera y of the bottom centre, mapped to the velodyne frame
    loc = np.array([lab.location for lab in labels])
    velo = loc @ frame.calib.rect_to_velo[:3, :3].T + frame.calib.rect_to_velo[:3, 3]
    np.testing.assert_allclose(bottom, velo[:, 2], atol=2e-2)  # calib tilt: small

    ground = occlude_frame(frame.points, boxes.astype(np.float32), FrameSettings(),
                           frame_key(0, "000010")).ground
    np.testing.assert_allclose([r["ground_z"] for r in records],
                               np_ground(ground, boxes[:, :2]), atol=1e-3)
    # the estimated ground lies near the box bottoms (the lowest of these boxes stand on it)
    assert np.median(np.abs(np.array([r["ground_z"] for r in records]) - bottom)) < 0.25

    _, found = march(frame.points, boxes, ground)
    for r, f in zip(records, found, strict=True):
        assert abs(r["n_occluded_obstacle"] - int((f[:, 5] == 0).sum())) <= 2
        assert abs(r["n_occluded_self"] - int((f[:, 5] == 1).sum())) <= 2
    # --self-margin 0: the paper's literal split, against the reference with no margin
    assert inspector.main([str(kitti_root), "--frames", "10", "--json",
                           "--self-margin", "0"]) == 0
    literal = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    _, found = march(frame.points, boxes, ground, self_margin=0.0)
    for r, f in zip(literal, found, strict=True):
        assert abs(r["n_occluded_obstacle"] - int((f[:, 5] == 0).sum())) <= 2
        assert abs(r["n_occluded_self"] - int((f[:, 5] == 1).sum())) <= 2
    assert sum(r["n_occluded_self"] for r in literal) < sum(r["n_occluded_self"] for r in records)
    assert len(list(tmp_path.glob("000010_*.png"))) == len(records)


def test_spearman_and_summary():
    assert inspector.spearman([0, 1, 2, 3], [0.1, 0.2, 0.3, 0.9]) == 1.0
    assert inspector.spearman([0, 1, 2], [3.0, 2.0, 1.0]) == -1.0
    # ties get average ranks: ranks [0.5, 0.5, 2, 3] and [0, 1.5, 1.5, 3], Pearson = 3.75 / 4.5
    assert abs(inspector.spearman([0, 0, 1, 2], [1, 2, 2, 3]) - 3.75 / 4.5) < 1e-12
    recs = [{"kitti_occluded": k, "obstacle_fraction": f, "n_overflow": 0}
            for k, f in ((0, 0.0), (1, 0.5), (2, 0.9), (3, 0.1))]
    s = inspector.occlusion_summary(recs)
    assert s["objects"] == 3 and s["spearman"] == 1.0 and s["count"] == {"0": 1, "1": 1, "2": 1}


def test_inspect_errors_are_named_not_tracebacks(tmp_path, capsys):
    (tmp_path / "training" / "velodyne").mkdir(parents=True)
    assert inspector.main([str(tmp_path)]) == 1
    assert "no frames" in capsys.readouterr().err
    (tmp_path / "training" / "velodyne" / "000000.bin").write_bytes(b"\0" * 32)
    (tmp_path / "training" / "label_2").mkdir()
    (tmp_path / "training" / "calib").mkdir()
    (tmp_path / "training" / "label_2" / "000000.txt").write_text("Car 0 0 0\n")
    assert inspector.main([str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error:") and "Traceback" not in err
