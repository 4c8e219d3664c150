"""evaluate: a tiny run trained on real KITTI frames judged on a folder, through the CLI too."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from occjax import config as config_lib
from occjax import datasets, evaluate, input_pipeline, predict, preprocess, train
from occjax.data import CLASSES_7, ObjectLabel, read_labels

# frames whose ground and occlusion share compiled shapes (after the first frame's compile,
# each takes ~0.1 s; frames 2, 3, 8, 10 each need new ones)
FRAMES = tuple(f"{i:06d}" for i in (0, 1, 4, 5, 6, 7, 9))
PERSON_SITTING = ("Person_sitting 0.00 1 -1.20 600.00 170.00 640.00 260.00 1.20 0.60 0.80 "
                  "1.50 1.60 9.00 -1.50")
DONT_CARE = "DontCare -1 -1 -10 500.00 170.00 520.00 190.00 -1 -1 -1 -1000 -1000 -1000 -10"


@pytest.fixture(scope="module")
def run(kitti_root, tmp_path_factory):
    """(workdir, Trained) of a tiny 4D PointNet trained on FRAMES."""
    cache = tmp_path_factory.mktemp("cache")
    cfg = config_lib.load_config(
        "kitti7_occ:small",
        ["sampling.num_points=32", "sampling.seed=3", "model.width=0.0625", "train.epochs=1",
         "train.batch_size=8", "eval.batch_size=16", "data.compile_cache=False",
         f"data.cache_dir={cache}"],
    )
    arrays = preprocess.preprocess_frames(
        kitti_root, FRAMES, datasets.frame_settings(cfg), cache_dir=cache / "preprocessed",
        progress=False,
    )
    objs = input_pipeline.model_inputs(arrays, input_pipeline.input_mode(cfg.input),
                                       frame=cfg.data.frame, min_points=1)
    out = tmp_path_factory.mktemp("run")
    train.train_and_evaluate(
        cfg, out, datasets={"train": objs, "val": objs, "test": objs}, progress=False
    )
    return out, predict.load_trained(out)


def _json_lines(text: str) -> tuple[list[dict], dict]:
    lines = [json.loads(line) for line in text.strip().splitlines()]
    return lines[:-1], lines[-1]


def test_rows_are_predict_frame_s_predictions(kitti_root, run, tmp_path):
    out, trained = run
    rows, summary = evaluate.evaluate_folder(trained, kitti_root, FRAMES, batch_size=4)
    expected = [dict(r, frame=f) for f in FRAMES
                for r in predict.predict_frame(out, kitti_root, f, trained=trained)]
    assert len(rows) == len(expected) == summary["predicted"] == 18
    for got, want in zip(rows, expected, strict=True):
        assert (got["frame"], got["index"], got["type"]) == (want["frame"], want["index"],
                                                             want["type"])
        assert got["predicted"] == want["class"]
        assert (got["n_points"], got["n_occluded"]) == (want["n_points"], want["n_occluded"])
        np.testing.assert_allclose([got["probs"][n] for n in CLASSES_7],
                                   [want["probs"][n] for n in CLASSES_7], atol=1e-5)
        assert got["truth"] == got["type"]  # the 7 classes are KITTI types
        assert got["in_metrics"] == (got["n_points"] >= 1)
    # through the preprocessing cache: the same arrays, the same predictions
    cached, _ = evaluate.evaluate_folder(trained, kitti_root, FRAMES[:3], cache_dir=tmp_path)
    again, _ = evaluate.evaluate_folder(trained, kitti_root, FRAMES[:3], cache_dir=tmp_path)
    assert len(list((tmp_path).glob("*/frames/*.npz"))) == 3
    for a, b, c in zip(cached, again, rows, strict=False):
        assert a["predicted"] == b["predicted"] == c["predicted"]
        assert a["probability"] == pytest.approx(c["probability"], abs=1e-5)


def test_cli_json_summary_is_the_hand_computed_one(kitti_root, run, tmp_path, capsys):
    out, _ = run
    labels_out, plots_out = tmp_path / "labels", tmp_path / "plots"
    argv = [str(out), str(kitti_root), "--frames", *[str(int(f)) for f in FRAMES], "--json",
            "--write-labels", str(labels_out), "--plot", str(plots_out), "--batch-size", "8"]
    assert evaluate.main(argv) == 0
    rows, summary = _json_lines(capsys.readouterr().out)
    assert set(summary) >= {"objects", "overall", "mean_class", "per_class", "per_occlusion",
                            "per_distance", "confusion", "classes", "absent_classes"}
    assert set(rows[0]) >= {"frame", "index", "type", "kitti_occluded", "distance", "n_points",
                            "n_occluded", "predicted", "probability", "probs"}
    assert summary["classes"] == list(CLASSES_7)

    used = [r for r in rows if r["in_metrics"]]
    assert summary["objects"] == len(used) and summary["predicted"] == len(rows) == 18
    assert summary["too_few_points"] == len(rows) - len(used)
    assert summary["overall"] == pytest.approx(np.mean([r["truth"] == r["predicted"]
                                                        for r in used]))
    accs = {}
    for name in CLASSES_7:
        mine = [r for r in used if r["truth"] == name]
        assert summary["per_class"][name]["n"] == len(mine)
        if mine:
            accs[name] = np.mean([r["predicted"] == name for r in mine])
            assert summary["per_class"][name]["acc"] == pytest.approx(accs[name])
        else:
            assert summary["per_class"][name]["acc"] is None
    assert summary["absent_classes"] == [n for n in CLASSES_7 if n not in accs]
    assert {"Van", "Tram"} <= set(summary["absent_classes"])  # none in FRAMES
    assert summary["mean_class"] == pytest.approx(np.mean(list(accs.values())))
    for level, v in summary["per_occlusion"].items():
        mine = [r for r in used if r["kitti_occluded"] == int(level)]
        assert v["n"] == len(mine)
        if mine:
            assert v["overall"] == pytest.approx(np.mean([r["truth"] == r["predicted"]
                                                          for r in mine]))
    bands = {"0-20": (0, 20), "20-40": (20, 40), "40+": (40, np.inf)}
    assert list(summary["per_distance"]) == list(bands)
    for band, (lo, hi) in bands.items():
        mine = [r for r in used if lo <= r["distance"] < hi]
        assert summary["per_distance"][band]["n"] == len(mine)
    assert sum(v["n"] for v in summary["per_distance"].values()) == len(used)
    cm = np.zeros((7, 7), int)
    for r in used:
        cm[CLASSES_7.index(r["truth"]), CLASSES_7.index(r["predicted"])] += 1
    assert summary["confusion"] == cm.tolist()
    # the frame-bootstrap intervals hold the point figures; the record names its data
    ci = summary["ci95"]
    assert ci["frames"] == len({r["frame"] for r in used}) and ci["unit"] == "frame"
    for key in ("overall", "mean_class"):
        assert ci[key][0] <= summary[key] <= ci[key][1]
    assert summary["data"]["source"] == "kitti" and summary["data"]["root"] == str(kitti_root)
    assert len(summary["predictions"]["frame"]) == len(used)

    # --write-labels: every frame's file, predicted types and a 16th score column
    for fid in FRAMES:
        src = read_labels(kitti_root / "training" / "label_2" / f"{fid}.txt")
        got = read_labels(labels_out / f"{fid}.txt")
        assert len(got) == len(src)
        mine = iter(r for r in rows if r["frame"] == fid)
        for a, b, line in zip(src, got, (labels_out / f"{fid}.txt").read_text().splitlines(),
                              strict=True):
            if a.type == "DontCare":
                assert b == a and len(line.split()) == 15
                continue
            r = next(mine)
            assert b.type == r["predicted"] and len(line.split()) == 16
            assert b.score == pytest.approx(r["probability"], abs=5e-5)
            assert b.location == pytest.approx(a.location, abs=5e-3)
            assert (b.occluded, b.dimensions) == (a.occluded, pytest.approx(a.dimensions,
                                                                            abs=5e-3))
    for png in ("confusion_matrix.png", "per_class_accuracy.png"):
        assert (plots_out / png).stat().st_size > 1000

    # the text table: frames 1 and 4 hold Car, Cyclist and Truck
    assert evaluate.main([str(out), str(kitti_root), "--frames", "1", "4"]) == 0
    text = capsys.readouterr().out
    assert "mean class accuracy" in text and "confusion (rows: true class" in text
    assert "20-40" in text and "absent classes left out" in text


def test_testing_split_takes_a_labels_folder(kitti_root, run, tmp_path, capsys):
    out, _ = run
    det = tmp_path / "det"
    det.mkdir()
    car = (kitti_root / "training" / "label_2" / "000002.txt").read_text().splitlines()[1]
    (det / "000000.txt").write_text(f"{car} 0.87\n{DONT_CARE}\n{PERSON_SITTING}\n")
    (det / "000003.txt").write_text(f"{car}\n")
    argv = [str(out), str(kitti_root), "--split", "testing", "--labels", str(det), "--json",
            "--write-labels", str(tmp_path / "pred")]
    assert evaluate.main(argv) == 0
    rows, summary = _json_lines(capsys.readouterr().out)
    assert [(r["frame"], r["index"], r["type"]) for r in rows] == [
        ("000000", 0, "Car"), ("000000", 1, "Person_sitting"), ("000003", 0, "Car")]
    assert rows[1]["truth"] is None and not rows[1]["in_metrics"]  # dropped Person_sitting
    assert summary["ignored"] == 1 and summary["frames"] == 2 and summary["split"] == "testing"
    assert summary["per_class"]["Car"]["n"] == sum(r["in_metrics"] for r in rows)
    written = read_labels(tmp_path / "pred" / "000000.txt")
    assert [w.type for w in written] == [rows[0]["predicted"], "DontCare", rows[1]["predicted"]]
    assert written[0].score == pytest.approx(rows[0]["probability"], abs=5e-5)  # replaced

    # without --labels the testing split is an error; labels are never overwritten
    assert evaluate.main([str(out), str(kitti_root), "--split", "testing"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error:") and "--labels DIR" in err
    assert evaluate.main(argv[:-1] + [str(det)]) == 1
    assert "the folder the labels are read from" in capsys.readouterr().err
    assert (det / "000003.txt").read_text() == f"{car}\n"


def test_bad_inputs_are_errors_without_traceback(kitti_root, run, tmp_path, capsys):
    out, _ = run
    for argv, what in (
        ([str(tmp_path / "nope"), str(kitti_root)], "not a training workdir"),
        ([str(out), str(tmp_path / "no-root")], "velodyne directory not found"),
        ([str(out), str(kitti_root), "--frames", "999"], "not found"),
        ([str(out), str(kitti_root), "--split", "testing", "--labels", str(tmp_path / "x")],
         "labels folder not found"),
    ):
        assert evaluate.main(argv) == 1, argv
        err = capsys.readouterr().err
        assert err.startswith("error:") and what in err and "Traceback" not in err
    for argv in ([str(out)], [str(out), str(kitti_root), "--batch-size", "0"],
                 [str(out), str(kitti_root), "--frames", "x"]):
        with pytest.raises(SystemExit) as exc:
            evaluate.main(argv)
        assert exc.value.code == 2
        assert "usage: python -m occjax.evaluate" in capsys.readouterr().err
    bad = subprocess.run([sys.executable, "-m", "occjax.evaluate", str(tmp_path / "nope"),
                          str(kitti_root)], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1 and bad.stderr.startswith("error:")
    assert "Traceback" not in bad.stderr


def test_five_class_vehicle_keeps_a_vehicle_type_of_its_label():
    assert evaluate.kitti_type("Vehicle", "Van") == "Van"
    assert evaluate.kitti_type("Vehicle", "Pedestrian") == "Car"
    assert evaluate.kitti_type("Cyclist", "Car") == "Cyclist"
    base = dict(truncated=0.0, occluded=1, alpha=0.5, bbox=(1.0, 2.0, 3.0, 4.0),
                dimensions=(1.5, 1.6, 4.0), location=(1.0, 1.5, 10.0), rotation_y=0.1)
    labels = [ObjectLabel("Truck", **base), ObjectLabel("DontCare", **base),
              ObjectLabel("Misc", **base)]
    rows = [{"frame": "000000", "index": 0, "predicted": "Vehicle", "probability": 0.75},
            {"frame": "000000", "index": 1, "predicted": "Vehicle", "probability": 0.5}]
    out = evaluate.predicted_labels(labels, rows)
    assert [(o.type, o.score) for o in out] == [("Truck", 0.75), ("DontCare", None),
                                                ("Car", 0.5)]
    assert out[0].to_line().split()[1:15] == labels[0].to_line().split()[1:]
    assert out[0].to_line().split()[15] == "0.7500"


def test_the_sweep_evaluates_a_finished_run_once(kitti_root, run, tmp_path, capsys):
    from occjax import sweep

    out, trained = run
    folder = tmp_path / "kitti"  # FRAMES of the real root, linked (not copied)
    for sub, ext in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt")):
        (folder / "training" / sub).mkdir(parents=True)
        for fid in FRAMES[:3]:
            (folder / "training" / sub / f"{fid}.{ext}").symlink_to(
                kitti_root / "training" / sub / f"{fid}.{ext}")
    runs = [sweep.Run("kitti7_occ", 0, out)]
    assert sweep.evaluate_runs(runs, folder) == []
    cached = sweep.load_eval(runs[0], folder)
    _, direct = evaluate.evaluate_folder(trained, folder, FRAMES[:3])
    assert cached == json.loads(json.dumps(direct))
    assert sweep.evaluate_runs(runs, folder) == []
    assert "1 cached, 0 to evaluate" in capsys.readouterr().out


def test_box_noise_moves_every_input_to_the_perturbed_box(kitti_root, run, capsys):
    from occjax.data import labels_to_boxes, load_frame, points_in_boxes
    from occjax.data.boxes import BoxNoise, box_noise_draws, perturb_boxes

    _, trained = run
    frames, noise = FRAMES[:2], BoxNoise(0.3, 0.1, 5.0)
    exact, _ = evaluate.evaluate_folder(trained, kitti_root, frames)
    rows, summary = evaluate.evaluate_folder(trained, kitti_root, frames, box_noise=noise,
                                             box_noise_seed=4)
    assert summary["box_noise"] == {"centre_m": 0.3, "size_frac": 0.1, "yaw_deg": 5.0, "seed": 4}
    for fid in frames:
        frame = load_frame(kitti_root, fid)
        boxes = labels_to_boxes([lab for lab in frame.labels if lab.type != "DontCare"],
                                frame.calib)
        moved = perturb_boxes(boxes, noise, box_noise_draws(4, fid, len(boxes)))
        counts = points_in_boxes(frame.points, moved).sum(axis=1)
        mine = [r for r in rows if r["frame"] == fid]
        # the measured points are those inside the perturbed box (a point at a face may differ:
        # float32 there, float64 here)
        assert np.abs(np.array([r["n_points"] for r in mine]) - counts).max() <= 2
        np.testing.assert_allclose([r["distance"] for r in mine],
                                   np.hypot(moved[:, 0], moved[:, 1]), atol=2e-3)
    assert [r["n_points"] for r in rows] != [r["n_points"] for r in exact]
    zero, summary0 = evaluate.evaluate_folder(trained, kitti_root, frames, box_noise=BoxNoise())
    assert [r["probs"] for r in zero] == [r["probs"] for r in exact]
    assert summary0["box_noise"] is None
    with pytest.raises(ValueError, match="exact boxes"):
        evaluate.evaluate_folder(trained, kitti_root, frames, box_noise=noise, cache_dir="x")
    for bad in ("0.2,0.1", "0.2,0.1,-5"):
        with pytest.raises(SystemExit):
            evaluate.main([str(run[0]), str(kitti_root), "--box-noise", bad])
        assert "--box-noise" in capsys.readouterr().err
