"""python -m occjax.inspect on a real frame: JSON fields and the 3D view (``--html``) against
independent computations; the view in a headless browser where one is installed."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest
from test_occlusion import march, np_ground

from occjax import inspect as inspector
from occjax.data.boxes import labels_to_boxes, points_in_boxes
from occjax.data.kitti import load_frame
from occjax.frame import FrameSettings, frame_key, occlude_frame

CHECK_SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "check_html_view.py"


def _load_check_script():
    """experiments/check_html_view.py (the browser check the README names) as a module."""
    spec = importlib.util.spec_from_file_location("check_html_view", CHECK_SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


check_view = _load_check_script()


def run_inspect(argv: list[str]) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of ``python -m occjax.inspect ARGV``, in this process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = inspector.main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def inspected(kitti_root, tmp_path_factory):
    """``inspect ROOT --frames 10 --json --plot DIR --html DIR/view.html``, run once:
    (records, stderr, DIR)."""
    out = tmp_path_factory.mktemp("inspect")
    code, stdout, stderr = run_inspect([str(kitti_root), "--frames", "10", "--json", "--plot",
                                        str(out), "--html", str(out / "view.html")])
    assert code == 0, stderr
    return [json.loads(line) for line in stdout.splitlines()], stderr, out


@pytest.fixture(scope="module")
def frame10(kitti_root):
    """Frame 10, its boxes from the labels and its ground from occlude_frame."""
    frame = load_frame(kitti_root, "000010")
    labels = [lab for lab in frame.labels if lab.type != "DontCare"]
    boxes = labels_to_boxes(labels, frame.calib)
    ground = occlude_frame(frame.points, boxes.astype(np.float32), FrameSettings(),
                           frame_key(0, "000010")).ground
    return frame, labels, boxes, ground


def test_inspect_json_matches_independent_computation(kitti_root, capsys, inspected, frame10):
    records, err, tmp_path = inspected
    assert "summary" in err
    frame, labels, boxes, ground = frame10
    assert [r["type"] for r in records] == [lab.type for lab in labels]  # label-file order
    assert [r["index"] for r in records] == list(range(len(labels)))
    assert all(r["frame"] == "000010" for r in records)
    assert [r["kitti_occluded"] for r in records] == [lab.occluded for lab in labels]
    for key in inspector.FIELDS:
        assert all(key in r for r in records)

    n_in = points_in_boxes(frame.points.astype(np.float64), boxes).sum(axis=1)
    assert [r["n_points"] for r in records] == n_in.tolist()
    bottom = boxes[:, 2] - boxes[:, 5] / 2  # box centre z minus half the height
    np.testing.assert_allclose([r["box_bottom_z"] for r in records], bottom, atol=1e-3)
    # bottom from the label directly: camera y of the bottom centre, mapped to the velodyne frame
    loc = np.array([lab.location for lab in labels])
    velo = loc @ frame.calib.rect_to_velo[:3, :3].T + frame.calib.rect_to_velo[:3, 3]
    np.testing.assert_allclose(bottom, velo[:, 2], atol=2e-2)  # calib tilt: small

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


# ---------------------------------------------------------------------------------- 3D view


def _corners(box: np.ndarray) -> np.ndarray:
    """(8, 3) corners of a (7,) box, from its centre, size and yaw (hand-written rotation)."""
    c, s = np.cos(box[6]), np.sin(box[6])
    out = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sz in (-1, 1):
                lx, ly, lz = sx * box[3] / 2, sy * box[4] / 2, sz * box[5] / 2
                out.append([box[0] + c * lx - s * ly, box[1] + s * lx + c * ly, box[2] + lz])
    return np.array(out)


def _rows(points: np.ndarray) -> set[tuple[float, float, float]]:
    return {tuple(p) for p in np.asarray(points, np.float32)[:, :3].tolist()}


def _traces(page: Path) -> list[dict]:
    traces, _ = check_view.page_figure(page.read_text())
    return traces


def _of(traces, kind, index=None) -> list[dict]:
    return [t for t in traces if t["meta"]["kind"] == kind
            and (index is None or t["meta"]["object"] == index)]


def _xyz(trace) -> np.ndarray:
    return np.stack([np.asarray(trace[a], np.float64) for a in "xyz"], axis=-1)


def test_view_page_holds_the_frame(inspected, frame10):
    records, err, out = inspected
    frame, labels, boxes, ground = frame10
    page = out / "view.html"
    assert f"wrote {page}" in err
    text = page.read_text()
    # self-contained: plotly.js embedded, nothing fetched
    assert re.search(r"plotly\.js v\d", text) and not re.search(r"<script[^>]+src=", text)
    traces = _traces(page)
    assert [t["meta"]["kind"] for t in traces[:2]] == ["scan", "ground"]
    assert len(traces) == 2 + 4 * len(records)

    scan = _of(traces, "scan")[0]
    drawn = _xyz(scan)
    assert len(drawn) == min(len(frame.points), 40000) == scan["meta"]["count"]
    assert len(_rows(drawn)) == len(drawn) and _rows(drawn) <= _rows(frame.points)

    surface = _of(traces, "ground")[0]
    xy = np.stack([np.ravel(surface["x"]), np.ravel(surface["y"])], -1)
    np.testing.assert_allclose(np.ravel(surface["z"]), np_ground(ground, xy), atol=2e-3)

    inside = points_in_boxes(frame.points.astype(np.float64), boxes)
    for i, rec in enumerate(records):
        box_trace = _of(traces, "box", i)[0]
        assert box_trace["legendgroup"] == f"object {i}" and rec["type"] in box_trace["name"]
        wire = np.array([[np.nan if v is None else v for v in box_trace[a]] for a in "xyz"]).T
        corners = np.unique(np.round(wire[np.isfinite(wire[:, 0])][:-2], 4), axis=0)
        np.testing.assert_allclose(corners, np.unique(np.round(_corners(boxes[i]), 4), axis=0),
                                   atol=2e-3)
        measured, obstacle, self_ = (_of(traces, k, i)[0] for k in
                                     ("measured", "obstacle-occluded", "self-occluded"))
        # the measured points are exactly the scan's points in the box
        assert _rows(_xyz(measured)) == _rows(frame.points[inside[i]])
        for trace, n in ((measured, rec["n_points"]), (obstacle, rec["n_occluded_obstacle"]),
                         (self_, rec["n_occluded_self"])):
            assert len(trace["x"]) == n == trace["meta"]["count"]
            assert trace["name"].endswith(f"({n})")
        occluded = np.concatenate([_xyz(obstacle), _xyz(self_)])
        if len(occluded):  # the occluded points lie in the box (float32 rounding at the faces)
            assert points_in_boxes(occluded, boxes[i : i + 1], margin=1e-3).all()
    assert sum(len(t["x"]) for t in _of(traces, "obstacle-occluded")) > 0


def test_view_of_a_synthetic_frame_has_its_exact_terrain(tmp_path):
    from occjax.synthetic.generate import generate_dataset, load_groundtruth
    from occjax.synthetic.terrain import terrain_height

    root = generate_dataset(tmp_path / "syn", 1, 7, progress=False, workers=1)
    page = tmp_path / "view.html"
    code, stdout, err = run_inspect([str(root), "--frames", "0", "--json", "--html", str(page)])
    assert code == 0, err
    records = [json.loads(line) for line in stdout.splitlines()]
    truth = load_groundtruth(root, "000000")
    traces = _traces(page)
    terrain = _of(traces, "terrain")
    assert len(terrain) == 1
    x, y = np.asarray(terrain[0]["x"], np.float64), np.asarray(terrain[0]["y"], np.float64)
    np.testing.assert_allclose(terrain[0]["z"], terrain_height(truth["terrain"], x, y), atol=1e-4)
    # the estimated ground follows the exact terrain near the sensor (within 30 m)
    ground = _of(traces, "ground")[0]
    near = np.hypot(x, y) < 30
    error = np.asarray(ground["z"])[near] - np.asarray(terrain[0]["z"])[near]
    assert np.median(np.abs(error)) < 0.1
    for rec in records:
        hidden = _of(traces, "hidden", rec["index"])
        assert len(hidden) == 1 and hidden[0]["visible"] == "legendonly"
        assert len(hidden[0]["x"]) == int((truth["hidden_object"] == rec["index"]).sum())
        assert len(_of(traces, "measured", rec["index"])[0]["x"]) == rec["n_points"]


def test_view_needs_one_frame(kitti_root):
    code, _, err = run_inspect([str(kitti_root), "--frames", "10", "11", "--html", "x.html"])
    assert code == 2 and err.startswith("error: --html draws one frame")


@pytest.mark.slow
def test_view_renders_in_a_headless_browser(inspected):
    browser = check_view.find_browser()
    if browser is None:
        pytest.skip("no headless browser (chromium on PATH or $CHROME): the page's rendering is "
                    "not checked; on Debian, apt-get install chromium")
    page = inspected[2] / "view.html"
    problems = check_view.check_dom(check_view.dump_dom(browser, page), _traces(page))
    assert problems == []
