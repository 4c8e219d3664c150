"""Bad input and faults named, not silently wrong: config files loaded without touching
``sys.path``, nothing of a run written before its checks pass, the data a run trains on pinned,
per-process config fields never compared, one ``error: ...`` line per entry point."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import shapes_dataset, tiny_config  # noqa: E402

from occjax import cli, train  # noqa: E402
from occjax import config as config_lib  # noqa: E402
from occjax import workdir as workdir_lib  # noqa: E402

CONFIG_TEXT = """
from configs import common


def get_config(arg=""):
    return common.get_base(num_classes=7, input_mode="occ", arg=arg)
"""


def test_a_config_file_by_path_leaves_sys_path_alone(tmp_path):
    """A config beside a module that shadows an installed one (DIR/cfg/x.py, DIR/matplotlib.py):
    loading it adds neither folder to sys.path, so that module is never imported."""
    (tmp_path / "cfg").mkdir()
    (tmp_path / "cfg" / "x.py").write_text(CONFIG_TEXT)
    for folder in (tmp_path, tmp_path / "cfg"):
        (folder / "occjax_shadow_probe.py").write_text("raise SystemExit('shadow imported')\n")
    before = list(sys.path)
    config = config_lib.load_config(str(tmp_path / "cfg" / "x.py"), ["train.epochs=2"])
    assert sys.path == before
    assert config.train.epochs == 2 and config.config_name == "x"
    import importlib.util

    assert importlib.util.find_spec("occjax_shadow_probe") is None


@pytest.mark.parametrize("text, fragment", [
    ("def get_config(arg=None:\n    pass\n", ":1: syntax error"),
    ("import no_such_module_occjax\n", ":1 could not be run: ModuleNotFoundError"),
    ("def get_config(arg=None):\n    return 1 / 0\n", ":2: get_config('') failed: "
                                                      "ZeroDivisionError"),
    ("x = 1\n", "has no get_config"),
])
def test_a_broken_config_file_is_named(tmp_path, text, fragment):
    path = tmp_path / "broken.py"
    path.write_text(text)
    with pytest.raises(config_lib.ConfigError) as info:
        config_lib.load_config(str(path))
    assert str(path) in str(info.value) and fragment in str(info.value), str(info.value)


def test_a_config_that_is_not_python_is_named(tmp_path):
    path = tmp_path / "hostname"
    path.write_text("myhost\n")
    with pytest.raises(config_lib.ConfigError, match=f"{path} is not a Python file"):
        config_lib.load_config(str(path))


@pytest.mark.parametrize("override, fragment", [
    ("data.num_classes=6", "data.num_classes=6: must be one of 5, 7"),
    ("ground.num_sectors=0", "ground.num_sectors must be >= 1, got 0"),
    ("ground.fuse_sectors=200", "ground.fuse_sectors=200 must be in"),
    ("data.synthetic.scene.crossing_probability=2.0", "crossing_probability must be in [0, 1]"),
])
def test_train_cli_rejects_every_settings_error_before_any_work(tmp_path, capsys, override,
                                                                fragment):
    """Every settings dataclass is built from the config first: exit 2, one error line naming
    the key, and no workdir."""
    workdir = tmp_path / "run"
    code = train.main(["--config", "kitti7_occ:small", "--workdir", str(workdir),
                       "--set", override])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("error: ") and fragment in err and len(err.splitlines()) == 1, err
    assert not workdir.exists()


def _datasets(n_train: int = 48):
    return {"train": shapes_dataset(n_train, 32, 0), "val": shapes_dataset(24, 32, 1),
            "test": shapes_dataset(24, 32, 2)}


def test_a_start_that_fails_its_checks_writes_nothing(tmp_path):
    """train.batch_size larger than the train set: the run stops before writing config.json,
    so the corrected command is not refused; a workdir the run created is removed again."""
    config = tiny_config()
    config.train.batch_size = 64
    fresh, given = tmp_path / "fresh", tmp_path / "given"
    given.mkdir()
    for workdir in (fresh, given):
        with pytest.raises(ValueError, match="fewer than train.batch_size=64"):
            train.train_and_evaluate(config, workdir, datasets=_datasets(), progress=False)
    assert not fresh.exists()
    assert not (given / "config.json").exists()
    config.train.batch_size = 16
    workdir_lib.check_workdir_config(given, config_lib.to_json_dict(config))  # not refused


def _pinned(workdir: Path, pin: dict) -> None:
    config = config_lib.to_json_dict(tiny_config())
    workdir_lib.write_run_config(workdir, config, pin)


def test_a_rerun_whose_data_resolves_elsewhere_is_refused(tmp_path):
    """config.json pins the data (source, root, frame list); a rerun that finds other data is
    refused naming both roots, before any training."""
    pin = {"source": "kitti", "root": "/data/kitti_a", "frame_list": "0123456789abcdef"}
    _pinned(tmp_path, pin)
    workdir_lib.check_data_pin(tmp_path, dict(pin))  # the same data
    workdir_lib.check_data_pin(tmp_path, {"source": "kitti", "root": "/data/kitti_a"})
    with pytest.raises(ValueError, match="/data/kitti_a.*synthetic data at /cache/syn"):
        workdir_lib.check_data_pin(tmp_path, {"source": "synthetic", "root": "/cache/syn"})
    with pytest.raises(ValueError, match="its frames differ"):
        workdir_lib.check_data_pin(tmp_path, {**pin, "frame_list": "fedcba9876543210"})
    # through training: in-memory data is not the pinned KITTI root
    with pytest.raises(ValueError, match="pins the run's data to kitti data at /data/kitti_a"):
        train.train_and_evaluate(tiny_config(), tmp_path, datasets=_datasets(), progress=False)
    assert not (tmp_path / "checkpoints").exists()


def test_prepare_datasets_pins_the_resolved_root_and_frame_list(kitti_root, tmp_path,
                                                                monkeypatch):
    """The data is found through $KITTI_ROOT: the pin holds its resolved root and a fingerprint
    of the frame list, and is checked before any frame is preprocessed."""
    from occjax import datasets

    monkeypatch.setenv("KITTI_ROOT", str(kitti_root))
    config = config_lib.load_config("kitti7_occ:small", [f"data.cache_dir='{tmp_path}'"])
    seen = []

    class Stop(Exception):
        pass

    def check(pin):
        seen.append(pin)
        raise Stop

    for _ in range(2):
        with pytest.raises(Stop):
            datasets.prepare_datasets(config, progress=False, check_data=check)
    assert seen[0] == seen[1]
    assert seen[0]["source"] == "kitti" and seen[0]["root"] == str(kitti_root.resolve())
    assert len(seen[0]["frame_list"]) == 16
    assert not (tmp_path / "preprocessed").exists()  # nothing preprocessed before the check
    config.data.max_train_frames = 3  # another frame list, another fingerprint
    with pytest.raises(Stop):
        datasets.prepare_datasets(config, progress=False, check_data=check)
    assert seen[2]["frame_list"] != seen[0]["frame_list"]
    # mixed-in roots are pinned as they resolve from the working directory
    monkeypatch.chdir(kitti_root.parent)
    config.data.mix_roots = kitti_root.name
    with pytest.raises(Stop):
        datasets.prepare_datasets(config, progress=False, check_data=check)
    assert seen[3]["mix_roots"] == [str(kitti_root.resolve())]
    assert "mix_roots" not in seen[2]


def test_a_rerun_whose_mixed_in_roots_resolve_elsewhere_is_refused(tmp_path):
    pin = {"source": "synthetic", "root": "/cache/syn", "frame_list": "0123456789abcdef",
           "mix_roots": ["/data/a/kitti_seq"]}
    _pinned(tmp_path, workdir_lib.data_pin(pin))
    workdir_lib.check_data_pin(tmp_path, workdir_lib.data_pin(pin))
    with pytest.raises(ValueError, match="mix_roots resolve to .*/data/b/kitti_seq"):
        workdir_lib.check_data_pin(tmp_path, {**pin, "mix_roots": ["/data/b/kitti_seq"]})


def test_per_process_fields_are_never_compared(tmp_path):
    """Process 0 has written config.json (process_id 0) before process 1 looks: the other
    process's fields do not make it a different run (the order that failed at random)."""
    config = config_lib.load_config("kitti7_occ:small")
    first = config_lib.to_json_dict(config)
    first["distributed"]["process_id"] = 0
    workdir_lib.write_run_config(tmp_path, first, {"source": "kitti"})
    other = config_lib.to_json_dict(config)
    other["distributed"].update(process_id=1, coordinator_address="10.0.0.2:1234")
    workdir_lib.check_workdir_config(tmp_path, other)
    other["distributed"]["num_processes"] = 4  # a field all processes share still counts
    with pytest.raises(ValueError, match="differs at distributed.num_processes"):
        workdir_lib.check_workdir_config(tmp_path, other)


@pytest.mark.parametrize("name", ["config.json", "metrics.jsonl"])
def test_corrupt_run_files_are_named(tmp_path, name):
    path = tmp_path / name
    if name == "config.json":
        path.write_text('{"seed": 0, "train": {"epo')
        with pytest.raises(ValueError, match=f"{path} is not valid JSON \\(line 1"):
            workdir_lib.check_workdir_config(tmp_path, {})
    else:
        path.write_text('{"epoch": 1}\n{"epoch": "3"}\n{"epoch": 4}\n')
        with pytest.raises(ValueError, match=f"{path} line 2: .*epoch='3'"):
            workdir_lib.read_metrics(path, 9)
        path.write_text('{"epoch": 1}\n{"epoch": 2, "tr')  # a kill during the append
        assert workdir_lib.read_metrics(path, 9) == [{"epoch": 1}]


def test_entry_point_errors_are_one_line_with_the_exit_status(capsys):
    def boom(exc):
        @cli.entry_point
        def main(argv=None):
            raise exc
        return main()

    assert boom(KeyboardInterrupt()) == 130
    assert capsys.readouterr().err.strip() == "interrupted; run the same command to resume"
    assert boom(config_lib.ConfigError("train.epochs=0: must lie in [1, inf]")) == 2
    assert boom(OSError(28, "No space left on device", "/w/run/config.json")) == 1
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "error: train.epochs=0: must lie in [1, inf]"
    assert err[1].startswith("error: /w/run/config.json: No space left on device") and len(err) == 2


def _frames_root(tmp_path: Path, n: int = 6) -> Path:
    velodyne = tmp_path / "root" / "training" / "velodyne"
    velodyne.mkdir(parents=True)
    for i in range(n):
        (velodyne / f"{i:06d}.bin").write_bytes(b"")  # splits look at the names only
    (tmp_path / "root" / "ImageSets").mkdir()
    return tmp_path / "root"


def test_split_files_that_are_ignored_or_name_a_missing_frame(tmp_path, capsys):
    """train.txt without val.txt is ignored with a warning; a listed frame without a scan is
    named with its file and line before any preprocessing."""
    from occjax.data.kitti import KittiFormatError
    from occjax.datasets import make_splits

    root = _frames_root(tmp_path)
    data = config_lib.load_config("kitti7_occ:small").data
    (root / "ImageSets" / "train.txt").write_text("0\n1\n2\n")
    splits = make_splits(root, data)
    assert sum(len(v) for v in splits.values()) == 6  # drawn from all frames
    assert "train.txt: ignored" in capsys.readouterr().err
    (root / "ImageSets" / "val.txt").write_text("3\n\n9\n")
    with pytest.raises(KittiFormatError, match=r"val.txt:3: 1 listed frame\(s\) have no "
                                               r"velodyne scan, first 000009"):
        make_splits(root, data)
    (root / "ImageSets" / "val.txt").write_text("3\n4\n")
    assert make_splits(root, data)["test"] == ("000003", "000004")
    assert capsys.readouterr().err == ""


def test_a_damaged_results_file_is_not_a_finished_run(tmp_path):
    """``{}`` or a cut-short results.json: the sweep runs the run again (which resumes and
    rewrites it) instead of counting it as finished."""
    from occjax import sweep

    run = sweep.Run("kitti7_occ", 0, tmp_path)
    assert not run.finished
    for text in ("{}", '{"test": {"overall', "[1, 2]"):
        (tmp_path / "results.json").write_text(text)
        assert not run.finished, text
    (tmp_path / "results.json").write_text(json.dumps({"test": {"overall_accuracy": 0.5}}))
    assert run.finished


def test_write_labels_into_an_unwritable_folder_fails_before_the_evaluation(
        kitti_root, tmp_path, monkeypatch, capsys):
    from occjax import evaluate, predict

    def no_model(workdir):
        raise AssertionError("the model was loaded before the output folder was checked")

    monkeypatch.setattr(predict, "load_trained", no_model)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    code = evaluate.main([str(tmp_path), str(kitti_root), "--frames", "0",
                          "--write-labels", str(blocker / "labels")])
    err = capsys.readouterr().err
    assert code == 1 and err.startswith(f"error: {blocker / 'labels'}") and len(
        err.splitlines()) == 1, err
