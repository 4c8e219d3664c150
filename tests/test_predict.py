"""predict: a tiny workdir trained on real KITTI frames classifies a frame's objects."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from occjax import config as config_lib
from occjax import datasets, input_pipeline, metrics, predict, preprocess, train
from occjax.data import frame_objects, load_frame

FRAMES = tuple(f"{i:06d}" for i in range(8))


@pytest.fixture(scope="module")
def workdir(kitti_root, tmp_path_factory):
    cfg = config_lib.load_config(
        "kitti7_occ:small",
        [
            "sampling.num_points=32",
            "sampling.seed=3",
            "model.width=0.0625",
            "train.epochs=2",
            "train.batch_size=8",
            "eval.batch_size=16",
            "data.min_points=0",
        ],
    )
    settings = datasets.frame_settings(cfg)
    arrays = preprocess.preprocess_frames(
        kitti_root, FRAMES, settings, cache_dir=tmp_path_factory.mktemp("cache"), progress=False
    )
    objs = input_pipeline.model_inputs(arrays, input_pipeline.input_mode(cfg.input),
                                       frame=cfg.data.frame, min_points=0)
    out = tmp_path_factory.mktemp("run")
    train.train_and_evaluate(
        cfg, out, datasets={"train": objs, "val": objs, "test": objs}, progress=False
    )
    return out, cfg, objs


def test_predict_frame_matches_the_training_pipeline(kitti_root, workdir):
    out, cfg, objs = workdir
    fid = "000002"
    rows = predict.predict_frame(out, kitti_root, fid)
    recs = frame_objects(load_frame(kitti_root, fid), 7, "misc")
    assert [r["index"] for r in rows] == [r.index for r in recs]
    assert [r["type"] for r in rows] == [r.type for r in recs]
    # the same probabilities as the best checkpoint on the cached training arrays
    trained = predict.load_trained(out)
    sel = objs.frame_ids == fid
    probs = np.asarray(trained.eval_fn(trained.state, {"points": objs.points[sel],
                                                       "mask": objs.mask[sel]}))
    by_index = {int(i): p for i, p in zip(objs.index[sel], probs, strict=True)}
    names = metrics.run_class_names(7)
    for r in rows:
        assert sum(r["probs"].values()) == pytest.approx(1.0, abs=1e-5)
        assert r["probability"] == max(r["probs"].values())
        if r["index"] in by_index:
            np.testing.assert_allclose(
                [r["probs"][n] for n in names], by_index[r["index"]], atol=1e-5
            )


def test_predict_cli_prints_one_line_per_object(kitti_root, workdir, capsys):
    out, _, _ = workdir
    # main() in-process (the preprocessing compiled above is reused; `python -m occjax.predict`
    # only adds the sys.exit around it)
    assert predict.main([str(out), str(kitti_root), "2", "--split", "training"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    n = len(frame_objects(load_frame(kitti_root, "000002"), 7, "misc"))
    assert lines[0] == f"frame 000002: {n} objects" and len(lines) == n + 2
    assert lines[2].split()[1] == load_frame(kitti_root, "000002").labels[0].type
    assert predict.main([str(out / "nope"), str(kitti_root), "2"]) == 1
    assert "not a training workdir" in capsys.readouterr().err
    bad = subprocess.run(
        [sys.executable, "-m", "occjax.predict", "only-one-arg"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "usage: python -m occjax.predict" in bad.stderr
    # the unlabelled testing split needs --labels
    assert predict.main([str(out), str(kitti_root), "0", "--split", "testing"]) == 1
    assert "--labels" in capsys.readouterr().err


def test_predict_names_a_config_that_no_longer_fits_its_checkpoint(workdir, tmp_path, capsys):
    import json
    import shutil

    out, _, _ = workdir
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    cfg = json.loads((copy / "config.json").read_text())
    cfg["input"] = "raw"  # 3 input channels; the checkpoint has 4
    (copy / "config.json").write_text(json.dumps(cfg))
    assert predict.main([str(copy), "unused-root", "2"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error:") and "input_tnet" in err and "Traceback" not in err
