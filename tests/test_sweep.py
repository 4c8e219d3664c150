"""The sweep's bookkeeping and summary against hand-computed aggregates."""

from __future__ import annotations

import json

import numpy as np
import pytest

from occjax import sweep
from occjax.data import CLASSES_7


def _results(mca, oa, per_class, by_level, confusion_diag):
    names = list(CLASSES_7)
    # 70 test objects, 10 per class in 7 frames; the first confusion_diag of each class right
    # (the predictions feed the bootstrap intervals only; the figures are the given ones)
    truth = [c for c in range(7) for _ in range(10)]
    pred = [c if i % 10 < confusion_diag else (c + 1) % 7 for i, c in enumerate(truth)]
    return {
        "class_names": names,
        "data": {"source": "synthetic", "root": "/tmp/x"},
        "num_objects": {"train": 1, "val": 1, "test": 70},
        "majority_class_share": 1 / 7,
        "test": {
            "objects": 70,
            "mean_class": mca,
            "overall": oa,
            "per_class": {n: {"n": 10, "acc": per_class} for n in names},
            "classes": names,
            "absent_classes": [],
            "confusion": (np.eye(7, dtype=int) * confusion_diag).tolist(),
            "per_occlusion": {str(lv): {"n": 5, "overall": acc, "mean_class": acc}
                              for lv, acc in by_level.items()},
            "ci95": None,
            "data": None,
            "predictions": {"frame": [f"{i % 7:06d}" for i in range(70)],
                            "index": list(range(70)), "truth": truth, "predicted": pred},
        },
    }


def _write(run, results):
    run.workdir.mkdir(parents=True, exist_ok=True)
    (run.workdir / "results.json").write_text(json.dumps(results))


def test_summary_tables_and_paired_differences(tmp_path):
    runs = sweep.plan_runs(tmp_path, ["kitti7_raw", "kitti7_occ"], [0, 1])
    assert [(r.config, r.seed) for r in runs] == [("kitti7_raw", 0), ("kitti7_raw", 1),
                                                   ("kitti7_occ", 0), ("kitti7_occ", 1)]
    _write(runs[0], _results(0.60, 0.80, 0.5, {0: 0.9, 2: 0.5}, 3))
    _write(runs[1], _results(0.64, 0.84, 0.7, {0: 0.9, 2: 0.7}, 4))
    _write(runs[2], _results(0.70, 0.90, 0.6, {0: 0.95, 2: 0.8}, 5))
    _write(runs[3], _results(0.78, 0.92, 0.8, {0: 0.95, 2: 0.9}, 6))
    summary = sweep.summarise_sweep(tmp_path, runs)

    raw = summary["configs"]["kitti7_raw"]
    assert raw["mean_class"]["mean"] == pytest.approx(0.62)
    assert raw["mean_class"]["std"] == pytest.approx(np.std([0.60, 0.64], ddof=1))
    assert raw["per_class"]["Car"]["acc"]["mean"] == pytest.approx(0.6)
    assert raw["confusion"][0][0] == 7 and raw["confusion"][0][1] == 0  # summed over seeds
    comp = summary["comparisons"]["7"]
    assert comp["paired_seeds"] == [0, 1]
    assert comp["mean_class"]["mean"] == pytest.approx(((0.70 - 0.60) + (0.78 - 0.64)) / 2)
    assert comp["mean_class"]["std"] == pytest.approx(np.std([0.10, 0.14], ddof=1))
    assert comp["per_occlusion_overall"]["2"]["mean"] == pytest.approx(0.25)

    md = (tmp_path / "summary.md").read_text()
    assert "| PointNet (3D) | 0.620 ± 0.028 [" in md and "| 0.820 ± 0.028 [" in md
    assert "| Ours (4D) | 0.740 ± 0.057 [" in md
    assert "mean-class +0.120 ± 0.028" in md
    assert "| Car | 10 | 0.143 | 0.626 |" in md  # Table 2 with the paper's share beside it
    for png in ("per_class_accuracy_7.png", "confusion_7.png"):
        assert (tmp_path / png).stat().st_size > 1000
    assert "5 classes" not in md  # no 5-class runs, no Table 3


def test_finished_runs_are_skipped(tmp_path):
    runs = sweep.plan_runs(tmp_path, ["kitti7_occ"], [0])
    _write(runs[0], _results(0.7, 0.9, 0.6, {0: 0.9}, 1))
    assert runs[0].finished
    assert sweep.execute(runs, preset="", overrides=[], jobs=2) == []  # nothing launched


def test_run_command_pins_seed_and_overrides(tmp_path):
    run = sweep.plan_runs(tmp_path, ["kitti5_raw"], [2])[0]
    cmd = sweep._command(run, "small", ["train.epochs=1"])
    assert cmd[1:] == ["-m", "occjax.train", "--config", "kitti5_raw:small", "--workdir",
                       str(tmp_path / "kitti5_raw" / "seed2"), "--set", "seed=2",
                       "--set", "train.epochs=1"]


# ------------------------------------------------------------------ axes, ablation, real KITTI


def _axis_results(model, input_mode, mca, oa, by_level):
    res = _results(mca, oa, 0.5, by_level, 1)
    res.update(input=input_mode, model=model)
    return res


def test_axes_plan_runs_workdirs_and_commands(tmp_path):
    parser = sweep.build_parser()
    args = parser.parse_args(["--inputs", "occ,raw", "box_fill", "--models", "pointnet,dgcnn",
                              "--classes", "5"])
    configs, models = sweep._axes(args, parser)
    assert configs == ["kitti5_occ", "kitti5_raw", "kitti5_box_fill"]
    assert models == ["pointnet", "dgcnn"]
    runs = sweep.plan_runs(tmp_path, configs, [0, 1], models)
    assert len(runs) == 12 and runs[-1].workdir == tmp_path / "dgcnn" / "kitti5_box_fill" / "seed1"
    assert runs[-1].label == "dgcnn/kitti5_box_fill"
    cmd = sweep._command(runs[-1], "small", ["train.epochs=1"])
    assert cmd[3:] == ["--config", "kitti5_box_fill:small", "--workdir", str(runs[-1].workdir),
                       "--set", "seed=1", "--set", "train.epochs=1", "--set", "model.name=dgcnn"]
    # defaults of the other axes; no axis: the paper's four configs in the old layout
    args = parser.parse_args(["--models", "dgcnn"])
    assert sweep._axes(args, parser) == (
        ["kitti7_raw", "kitti7_occ", "kitti5_raw", "kitti5_occ"], ["dgcnn"])
    configs, models = sweep._axes(parser.parse_args([]), parser)
    assert configs == list(sweep.DEFAULT_CONFIGS) and models is None
    assert sweep.plan_runs(tmp_path, configs, [0])[0].workdir == tmp_path / "kitti7_raw" / "seed0"
    for bad in (["--inputs", "occ,nope"], ["--models", "resnet"], ["--classes", "3"],
                ["--configs", "kitti7_occ", "--inputs", "occ"],
                ["--models", "dgcnn", "--set", "model.name=pointnet"]):
        with pytest.raises(SystemExit) as exc:
            sweep._axes(parser.parse_args(bad), parser)
        assert exc.value.code == 2


def test_data_is_prepared_once_per_preprocessing(tmp_path, monkeypatch):
    from occjax import datasets, train

    calls = []
    monkeypatch.setattr(datasets, "prepare_datasets", lambda c, progress: calls.append(c))
    monkeypatch.setattr(train, "enable_compile_cache", lambda c: None)
    runs = sweep.plan_runs(tmp_path, sweep.axis_configs([7, 5], ["occ", "raw", "occ_self"]),
                           [0, 1], ["pointnet", "dgcnn"])
    sweep.prepare_data(runs, "small", [])
    assert len(calls) == 1  # every input, class count, model and seed share one cache
    sweep.prepare_data(runs[:1] + runs[-1:], "small", ["sampling.num_points=32"])
    assert len(calls) == 2


def _eval_rows(correct: int) -> list[dict]:
    """10 objects (6 Car, 4 Pedestrian, KITTI occlusion 0 / 1 alternating), the first
    ``correct`` right, the rest predicted Misc."""
    truth = ["Car"] * 6 + ["Pedestrian"] * 4
    return [{"truth": t, "predicted": t if i < correct else "Misc", "in_metrics": True,
             "kitti_occluded": i % 2, "distance": 10.0 + 5 * i, "frame": f"{i // 2:06d}",
             "index": i % 2} for i, t in enumerate(truth)]


def _fake_kitti(root):
    for sub, ext in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt")):
        (root / "training" / sub).mkdir(parents=True)
        (root / "training" / sub / f"000000.{ext}").write_bytes(b"")
    return root


def test_ablation_and_sim_to_real_tables(tmp_path, monkeypatch):
    import ml_collections

    from occjax import evaluate, predict

    root, kitti = tmp_path / "sweep", _fake_kitti(tmp_path / "kitti")
    runs = sweep.plan_runs(root, ["kitti7_raw", "kitti7_occ", "kitti7_box_fill"], [0, 1],
                           ["pointnet", "dgcnn"])
    runs = [r for r in runs if r.label != "dgcnn/kitti7_box_fill"]  # not run
    test_acc = {  # (model, input) -> per seed (mean-class, overall, occlusion-2 accuracy)
        ("pointnet", "raw"): [(0.60, 0.80, 0.5), (0.64, 0.84, 0.7)],
        ("pointnet", "occ"): [(0.70, 0.90, 0.8), (0.78, 0.92, 0.9)],
        ("pointnet", "box_fill"): [(0.62, 0.81, 0.6), (0.66, 0.86, 0.6)],
        ("dgcnn", "raw"): [(0.50, 0.70, 0.4), (0.52, 0.72, 0.4)],
        ("dgcnn", "occ"): [(0.55, 0.75, 0.5), (0.61, 0.79, 0.6)],
    }
    correct = {("pointnet", "raw"): (5, 6), ("pointnet", "occ"): (8, 9),
               ("pointnet", "box_fill"): (6, 6), ("dgcnn", "raw"): (4, 6),
               ("dgcnn", "occ"): (7, 7)}
    inputs = {"kitti7_raw": "raw", "kitti7_occ": "occ", "kitti7_box_fill": "box_fill"}
    for run in runs:
        mca, oa, lv2 = test_acc[(run.model, inputs[run.config])][run.seed]
        _write(run, _axis_results(run.model, inputs[run.config], mca, oa, {0: 0.9, 2: lv2}))

    calls = []  # the runs evaluate_folder was called for

    def fake_load(workdir):
        config = ml_collections.ConfigDict({"data": {"cache_dir": str(tmp_path),
                                                     "compile_cache": False}})
        return predict.Trained(config, None, None, None, (str(workdir),))

    def fake_eval(trained, where, frames, split, *, batch_size, cache_dir):
        assert (where, list(frames), split) == (kitti, ["000000"], "training")
        assert cache_dir == tmp_path / "preprocessed"
        run = next(r for r in runs if str(r.workdir) == trained.names[0])
        calls.append(run.label)
        rows = _eval_rows(correct[(run.model, inputs[run.config])][run.seed])
        s = evaluate.summarise_objects(rows, CLASSES_7)
        s.update(frames=1, min_points=1)
        return [], s

    monkeypatch.setattr(predict, "load_trained", fake_load)
    monkeypatch.setattr(evaluate, "evaluate_folder", fake_eval)
    assert sweep.evaluate_runs(runs, kitti) == []
    assert len(calls) == len(runs) == 10
    assert sweep.eval_path(runs[0], kitti).name.startswith("eval_kitti-")
    assert sweep.evaluate_runs(runs, kitti) == [] and len(calls) == 10  # cached: nothing run
    _write(runs[0], _axis_results("pointnet", "raw", 0.60, 0.80, {0: 0.9, 2: 0.5}) | {"x": 1})
    assert sweep.evaluate_runs(runs, kitti) == [] and calls[10:] == ["pointnet/kitti7_raw"]

    summary = sweep.summarise_sweep(root, runs, kitti)
    cfgs = summary["configs"]
    assert summary["ablation"]["7"] == ["pointnet/kitti7_raw", "pointnet/kitti7_box_fill",
                                        "pointnet/kitti7_occ", "dgcnn/kitti7_raw",
                                        "dgcnn/kitti7_occ"]
    occ = cfgs["pointnet/kitti7_occ"]["vs_raw"]
    assert occ["mean_class"]["mean"] == pytest.approx((0.10 + 0.14) / 2)
    assert occ["per_occlusion_overall"]["2"]["mean"] == pytest.approx(0.25)
    dg = cfgs["dgcnn/kitti7_occ"]["vs_raw"]  # paired with dgcnn's raw, not PointNet's
    assert dg["overall"]["mean"] == pytest.approx((0.05 + 0.07) / 2)
    assert dg["overall"]["std"] == pytest.approx(np.std([0.05, 0.07], ddof=1))
    assert cfgs["pointnet/kitti7_raw"]["vs_raw"] is None
    assert summary["comparisons"]["7"]["paired_seeds"] == [0, 1]  # Table 1: PointNet's rows

    # real KITTI: hand-computed from _eval_rows
    ev = summary["kitti_eval"]["configs"]

    def mean_class(k):
        return (min(k, 6) / 6 + max(k - 6, 0) / 4) / 2
    raw, occ4 = ev["pointnet/kitti7_raw"], ev["pointnet/kitti7_occ"]
    assert raw["overall"]["values"] == pytest.approx([0.5, 0.6])
    assert raw["mean_class"]["mean"] == pytest.approx((mean_class(5) + mean_class(6)) / 2)
    assert occ4["vs_raw"]["overall"]["mean"] == pytest.approx(0.3)
    assert occ4["vs_raw"]["mean_class"]["mean"] == pytest.approx(
        ((mean_class(8) - mean_class(5)) + (mean_class(9) - mean_class(6))) / 2)
    assert occ4["per_class"]["Pedestrian"]["n"] == 4
    assert occ4["per_class"]["Pedestrian"]["acc"]["values"] == pytest.approx([0.5, 0.75])
    assert list(occ4["per_class"]) == list(CLASSES_7)
    # occlusion level 1 holds the objects 1, 3, 5 (Car) and 7, 9 (Pedestrian)
    assert occ4["per_occlusion"]["1"]["n"] == 5
    assert occ4["per_occlusion"]["1"]["overall"]["values"] == pytest.approx([4 / 5, 4 / 5])
    assert raw["objects"] == 10 and "Van" in raw["absent_classes"]
    dgo = ev["dgcnn/kitti7_occ"]["vs_raw"]
    assert dgo["overall"]["values"] == pytest.approx([0.3, 0.1])

    md = (root / "summary.md").read_text()
    assert "## Ablation: input modes x models, 7 classes" in md
    assert "| occ | pointnet | 2 | 0.740 ± 0.057 [" in md and "| +0.120 ± 0.028 [" in md
    assert "| box_fill | pointnet | 2 |" in md and "dgcnn | kitti7_box_fill" not in md
    assert "occl. 2 (n=5)" in md and "KITTI mean-class" in md
    assert f"tested on real KITTI ({kitti}): 7 classes" in md
    assert "10 objects of 1 labelled frames" in md
    assert "| occ | pointnet | 2 | 0.850 ± 0.071 [" in md  # real KITTI overall: 0.8, 0.9
    assert "| Pedestrian | 4 |" in md and "occ (dgcnn)" in md
    assert "| PointNet (3D) | 0.620 ± 0.028 [" in md and "| 0.820 ± 0.028 [" in md  # Table 1

    # --summary-only reads only the cache; a stale evaluation is reported as missing
    _write(runs[1], _axis_results("pointnet", "raw", 0.64, 0.84, {0: 0.9, 2: 0.7}) | {"x": 2})
    summary = sweep.summarise_sweep(root, runs, kitti)
    assert summary["kitti_eval"]["missing"] == ["pointnet/kitti7_raw seed 1"]
    assert summary["kitti_eval"]["configs"]["pointnet/kitti7_raw"]["seeds"] == [0]


def test_sweep_cli_reports_a_bad_config_without_traceback(tmp_path, capsys):
    code = sweep.cli(["--root", str(tmp_path), "--name", "bad", "--configs", "kitti7_occ",
                      "--seeds", "0", "--set", "train.batch_size=0"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error:") and "train.batch_size=0" in err
