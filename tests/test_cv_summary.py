"""The cross-validation / multi-root tables (occjax.cv_summary) on hand-made run folders: folds
pooled, keys of the regimes paired, the group bootstrap against enumerated resamples."""

from __future__ import annotations

import itertools
import json
from fractions import Fraction

import numpy as np
import pytest

from occjax import bootstrap, cv_summary, metrics
from occjax.evaluate import EVAL_VERSION
from occjax.sweep_runs import Run, eval_path, run_fingerprint

CLASSES = ["Car", "Pedestrian"]
RAW, OCC = "pointnet/kitti7_raw", "pointnet/kitti7_occ"
KITTI = ["000000", "000001", "000002"]  # each frame its own group
SEQ = {"000010": "drive_a", "000011": "drive_a", "000012": "drive_b", "000013": "drive_b"}
FOLDS = {0: {"kitti": ["000000", "000001"], "kitti_seq": ["000010", "000011"]},
         1: {"kitti": ["000002"], "kitti_seq": ["000012", "000013"]}}
SYNTHETIC = "16f42c1bcab519de"  # a synthetic root's folder name (its frames' tag in a mix)


def _keys(tag, frames):
    return [(f"{tag}:{f}", i) for f in frames for i in (0, 1)]  # object 0 a car, 1 a pedestrian


ALL = _keys("kitti", KITTI) + _keys("kitti_seq", SEQ)
# wrong objects of each (regime, input, seed); every other object is right
WRONG = {
    ("syn", "raw", 0): {("kitti:000000", 1), ("kitti:000001", 1), ("kitti:000002", 1)},
    ("syn", "occ", 0): set(_keys("kitti_seq", ["000010", "000011"])),
    ("mix", "raw", 0): {("kitti_seq:000011", 1), ("kitti_seq:000012", 1),
                        *_keys("kitti_seq", ["000013"])},
    ("mix", "occ", 0): set(),
    ("mix", "raw", 1): set(),
    ("mix", "box_fill", 0): set(),
    ("ft", "raw", 0): set(),
}


def _record(keys, wrong, frame_of=lambda k: k[0]):
    truth = np.array([k[1] for k in keys], np.int64)  # index 0 a car, 1 a pedestrian
    pred = np.array([1 - t if k in wrong else t for k, t in zip(keys, truth, strict=True)])
    return metrics.metrics_record(truth, pred, CLASSES, [frame_of(k) for k in keys],
                                  [k[1] for k in keys], ci=False)


def _results(record, input_mode, data):
    return {"class_names": CLASSES, "input": input_mode, "model": "pointnet", "data": data,
            "test": record}


def _write(workdir, name, obj):
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / name).write_text(json.dumps(obj))


def _world(tmp_path, drop=None, duplicate=False):
    """Roots kitti / kitti_seq, a group file, and the regimes syn (a sweep evaluated on both
    roots), mix (2 folds, synthetic + both roots tagged) and ft (2 folds, kitti the primary
    root, untagged). ``drop``: (input, seed, fold, key) left out of that fold's record."""
    roots = {}
    for tag in ("kitti", "kitti_seq"):
        roots[tag] = tmp_path / "shared" / tag
        (roots[tag] / "training").mkdir(parents=True)
    groups = tmp_path / "groups.txt"
    groups.write_text("# frame group\n" + "".join(f"{f} k{f}\n" for f in KITTI)
                      + "".join(f"{f} {g}\n" for f, g in SEQ.items()))
    syn = tmp_path / "syn"
    for input_mode in ("raw", "occ"):
        run = Run(f"kitti7_{input_mode}", 0, syn / "pointnet" / f"kitti7_{input_mode}" / "seed0",
                  "pointnet")
        # its own (synthetic) test record: ids that also exist on the real roots, untagged
        _write(run.workdir, "results.json", _results(
            _record([("000000", 0), ("000001", 1)], set()), input_mode,
            {"source": "synthetic", "root": f"/data/synthetic/{SYNTHETIC}"}))
        wrong = WRONG[("syn", input_mode, 0)]
        for tag, frames in (("kitti", KITTI), ("kitti_seq", list(SEQ))):
            ev = _record(_keys(tag, frames), wrong, lambda k: k[0].split(":")[1])  # plain ids
            _write(run.workdir, eval_path(run, roots[tag]).name, {
                "version": EVAL_VERSION, "run_fingerprint": run_fingerprint(run),
                "data_fingerprint": "x", "summary": ev})
    mix_roots = [{"root": str(roots[t].resolve()), "tag": t} for t in ("kitti", "kitti_seq")]
    for regime, runs in (("mix", [("raw", 0), ("occ", 0), ("raw", 1), ("box_fill", 0)]),
                         ("ft", [("raw", 0)])):
        for input_mode, seed in runs:
            for fold, frames in FOLDS.items():
                if (regime, seed, fold) == ("mix", 1, 1) or (input_mode, fold) == ("box_fill", 1):
                    continue  # not finished
                keys = _keys("kitti", frames["kitti"]) + _keys("kitti_seq", frames["kitti_seq"])
                if duplicate and fold == 1:
                    keys += _keys("kitti", ["000000"])
                keys = [k for k in keys if (regime, input_mode, seed, fold, k) != drop]
                wrong = WRONG[(regime, input_mode, seed)]
                if regime == "mix":  # synthetic test objects tagged by their folder name
                    keys += [(f"{SYNTHETIC}:00000{fold}", 0), (f"{SYNTHETIC}:00000{fold}", 1)]
                    data = {"source": "synthetic", "root": f"/data/synthetic/{SYNTHETIC}",
                            "mix": {"roots": mix_roots, "share": 0.25}}
                    frame_of = (lambda k: k[0])
                else:  # the primary root's frames untagged
                    data = {"source": "kitti", "root": str(roots["kitti"].resolve()),
                            "mix": {"roots": mix_roots[1:], "share": 0.0}}
                    frame_of = (lambda k: k[0].split(":", 1)[1] if k[0].startswith("kitti:")
                                else k[0])
                workdir = (tmp_path / regime / f"fold{fold}" / "pointnet"
                           / f"kitti7_{input_mode}" / f"seed{seed}")
                _write(workdir, "results.json",
                       _results(_record(keys, wrong, frame_of), input_mode, data))
                _write(workdir, "config.json", {"data": {"folds": 2, "fold": fold}})
    regimes = {"syn": syn, "mix": tmp_path / "mix", "ft": tmp_path / "ft"}
    return regimes, [roots["kitti"], roots["kitti_seq"]], groups


def _pair(summary, kind, a, b, regime_a, regime_b):
    (row,) = [p for p in summary["pairs"] if (p["kind"], p["a"], p["b"], p["regime_a"],
                                              p["regime_b"]) == (kind, a, b, regime_a, regime_b)]
    return row




def test_folds_pool_and_regimes_pair_object_by_object(tmp_path):
    regimes, roots, groups = _world(tmp_path)
    tags = cv_summary.root_tags(roots)
    mix = cv_summary.load_regime("mix", regimes["mix"], tags)
    assert mix.kind == "cross-validation" and mix.folds == 2
    # raw seed 1 and box_fill (its only seed) lack fold 1: left out, and said so
    assert sorted(mix.records[RAW]) == [0] and sorted(mix.records) == [OCC, RAW]
    assert mix.missing == ["pointnet/kitti7_box_fill seed 0: fold 1 not finished",
                           "pointnet/kitti7_raw seed 1: fold 1 not finished"]
    pooled = mix.records[RAW][0]
    assert sorted(metrics.record_objects(pooled)) == sorted(ALL)  # no synthetic object
    assert pooled["overall"] == pytest.approx(10 / 14)
    ft = cv_summary.load_regime("ft", regimes["ft"], tags)  # untagged primary frames tagged
    assert sorted(metrics.record_objects(ft.records[RAW][0])) == sorted(ALL)
    syn = cv_summary.load_regime("syn", regimes["syn"], tags)
    assert syn.kind == "sweep" and sorted(metrics.record_objects(syn.records[RAW][0])) == \
        sorted(ALL)
    assert syn.records[RAW][0]["overall"] == pytest.approx(11 / 14)

    summary = cv_summary.summarise(regimes, roots, groups)
    assert summary["objects"] == 14 and summary["groups"] == 5 and summary["alone"] == ["kitti"]
    assert summary["roots"]["kitti_seq"] == {"root": str(roots[1]), "objects": 8, "frames": 4,
                                             "groups": 2, "independent": False}
    # regimes minus the reference (syn) on all 14 objects, paired by key
    mix_raw = _pair(summary, "regimes", RAW, RAW, "syn", "mix")["all"]
    assert mix_raw["paired"]["objects"] == 14
    assert mix_raw["paired"]["overall"]["diff"] == pytest.approx(10 / 14 - 11 / 14)
    ft_raw = _pair(summary, "regimes", RAW, RAW, "syn", "ft")["all"]
    assert ft_raw["paired"]["overall"]["diff"] == pytest.approx(14 / 14 - 11 / 14)
    assert [p["b"] for p in summary["pairs"] if p["kind"] == "inputs"] == [OCC, OCC]


def test_group_interval_of_two_drives_is_the_range_of_the_drives(tmp_path):
    # kitti_seq: two groups; a resample draws drive_a twice (p 1/4), both (1/2) or drive_b twice
    # (1/4): the 2.5 % and 97.5 % quantiles are the two drives' own accuracies
    regimes, roots, groups = _world(tmp_path)
    summary = cv_summary.summarise(regimes, roots, groups)
    seq = summary["regimes"]["mix"]["groups"][RAW]["per_root"]["kitti_seq"]
    assert seq["overall"]["mean"] == pytest.approx(0.5)
    assert seq["ci95"]["overall"] == pytest.approx([1 / 4, 3 / 4])  # drive_b 1/4, drive_a 3/4
    assert seq["ci95"]["unit"] == "group" and seq["ci95"]["groups"] == 2
    assert seq["ci95"]["frames"] == 4


def test_verdict_only_where_the_paired_interval_excludes_zero(tmp_path):
    regimes, roots, groups = _world(tmp_path)
    summary = cv_summary.summarise(regimes, roots, groups)
    row = _pair(summary, "inputs", RAW, OCC, "syn", "syn")
    # kitti alone (3 independent frames): occ right on 2 of 2 objects of each frame, raw on 1:
    # every resample's difference is +0.5
    alone = row["alone"]["paired"]["overall"]
    assert alone["diff"] == pytest.approx(0.5) and alone["ci95"] == pytest.approx([0.5, 0.5])
    assert alone["excludes_zero"]
    # all objects: occ loses drive_a's 4 objects: -1/14 overall, an interval over 0
    both = row["all"]["paired"]["overall"]
    assert both["diff"] == pytest.approx(-1 / 14)
    assert both["ci95"][0] < 0 < both["ci95"][1] and not both["excludes_zero"]
    md = cv_summary.markdown(summary)
    (line,) = [ln for ln in md.splitlines() if ln.startswith("| syn | pointnet | occ | raw |")]
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[6] == "no difference shown"
    assert cells[9] == "occ beats raw (mean-class); occ beats raw (overall)"
    assert "resampling the 5 groups (3 of kitti, 2 of kitti_seq)" in md
    assert "| ft − syn | pointnet | raw (ft) | raw (syn) |" in md
    assert "Car (7) | Pedestrian (7) |" in md
    assert ("Left out: pointnet/kitti7_box_fill seed 0: fold 1 not finished; "
            "pointnet/kitti7_raw seed 1: fold 1 not finished." in md)


def test_duplicated_or_missing_object_is_an_error_naming_the_fold(tmp_path):
    regimes, roots, groups = _world(tmp_path / "dup", duplicate=True)
    with pytest.raises(ValueError, match=r"frame kitti:000000 is in the test record of fold 0 "
                                         r"\(fold0/.*\) and of fold 1 \(fold1/"):
        cv_summary.summarise(regimes, roots, groups)
    regimes, roots, groups = _world(tmp_path / "gap",
                                    drop=("mix", "occ", 0, 1, ("kitti:000002", 1)))
    with pytest.raises(ValueError, match=r"mix: pointnet/kitti7_occ seed 0 lacks 1 of the 14 "
                                         r"real objects, e.g. \('kitti:000002', 1\): not in the "
                                         r"test record of fold 1 \(.*fold1/pointnet/kitti7_occ"):
        cv_summary.summarise(regimes, roots, groups)


def test_group_file_must_name_every_frame(tmp_path):
    regimes, roots, groups = _world(tmp_path)
    groups.write_text("".join(line + "\n" for line in groups.read_text().splitlines()
                              if not line.startswith("000012")))
    with pytest.raises(ValueError, match=r"groups.txt: no group for frame 000012 of kitti_seq"):
        cv_summary.summarise(regimes, roots, groups)


def test_group_bootstrap_against_every_resample_enumerated():
    # 4 groups (6 frames): a resample is one of 4**4 equally likely ordered draws of groups;
    # the exact distribution of the statistic gives the percentile interval
    frames = np.array(["a", "a", "b", "c", "c", "c", "d", "e", "f", "f"])
    group_of = {"a": "g0", "b": "g0", "c": "g1", "d": "g2", "e": "g3", "f": "g3"}
    groups = np.array([group_of[f] for f in frames])
    labels = np.array([0, 1, 0, 0, 1, 1, 0, 1, 0, 1])
    correct = np.array([1, 1, 0, 1, 0, 1, 0, 1, 1, 0], float)
    names = sorted(set(groups))
    dist: dict[str, dict[Fraction, int]] = {"overall": {}, "mean_class": {}}
    for draw in itertools.product(range(len(names)), repeat=len(names)):
        w = np.array([draw.count(names.index(g)) for g in groups])
        overall = Fraction(int(w @ correct), int(w.sum()))
        accs = [Fraction(int(w[labels == c] @ correct[labels == c]), int(w[labels == c].sum()))
                for c in (0, 1) if w[labels == c].sum()]
        for key, value in (("overall", overall), ("mean_class", sum(accs) / len(accs))):
            dist[key][value] = dist[key].get(value, 0) + 1
    ci = bootstrap.accuracy_ci95(correct, labels, frames, 2, groups=groups, resamples=40000)
    assert ci["unit"] == "group" and ci["groups"] == 4 and ci["frames"] == 6
    for key in ("overall", "mean_class"):
        values = sorted(dist[key])
        cdf = np.cumsum([dist[key][v] for v in values]) / 4 ** 4
        lo, hi = (values[int(np.searchsorted(cdf, q))] for q in (0.025, 0.975))
        # the levels are not at a step of the CDF (else sampling could land either side)
        assert np.min(np.abs(cdf - 0.025)) > 0.004 and np.min(np.abs(cdf - 0.975)) > 0.004
        assert ci[key] == pytest.approx([float(lo), float(hi)])
    frame_ci = bootstrap.accuracy_ci95(correct, labels, frames, 2)
    assert frame_ci["unit"] == "frame" and "groups" not in frame_ci


def test_command_line_writes_tables_and_names_a_bad_folder(tmp_path, capsys):
    regimes, roots, groups = _world(tmp_path)
    out, js = tmp_path / "t.md", tmp_path / "t.json"
    args = [f"{k}={v}" for k, v in regimes.items()] + ["--roots", *map(str, roots),
                                                       "--group-file", str(groups)]
    assert cv_summary.main([*args, "--out", str(out), "--json", str(js)]) == 0
    assert out.read_text() == capsys.readouterr().out
    mix = json.loads(js.read_text())["regimes"]["mix"]
    assert mix["folds"] == 2
    rec = mix["groups"][RAW]["records"]["0"]
    assert sorted(metrics.record_objects(rec)) == sorted(ALL)
    from occjax import cli

    main = cli.entry_point(cv_summary.main)
    assert main([f"x={tmp_path / 'nowhere'}", "--roots", *map(str, roots)]) == 1
    assert f"{tmp_path / 'nowhere'}: no such folder" in capsys.readouterr().err
    assert main(["syn", "--roots", str(roots[0])]) == 2
    assert "expected NAME=FOLDER" in capsys.readouterr().err


def test_a_regime_without_a_complete_seed_or_from_other_roots_is_refused(tmp_path):
    regimes, roots, groups = _world(tmp_path)
    for f in (regimes["syn"] / "pointnet").glob("*/seed0/eval_kitti_seq-*.json"):
        f.unlink()
    with pytest.raises(ValueError, match=r"syn: no finished run evaluated on every root yet "
                                         r"\(e.g. pointnet/kitti7_occ seed 0: no current "
                                         r"evaluation on .*kitti_seq \(eval_kitti_seq-"):
        cv_summary.summarise({"syn": regimes["syn"]}, roots, groups)
    # beside a regime with records, it is named and left out of the tables
    summary = cv_summary.summarise(regimes, roots, groups)
    assert summary["regimes"]["syn"]["groups"] == {}
    assert [p["kind"] for p in summary["pairs"]] == ["inputs"]  # mix occ - raw; no syn to pair
    assert "* syn (" in (md := cv_summary.markdown(summary))
    assert "not in the tables, no finished run evaluated on every root yet" in md
    other = tmp_path / "elsewhere" / "kitti_seq"
    (other / "training").mkdir(parents=True)
    with pytest.raises(ValueError, match=r"mix/fold0/pointnet/kitti7_box_fill/seed0/results"
                                         r".json: its frames tagged 'kitti_seq' come from "
                                         r".*shared/kitti_seq, not from --roots "
                                         r".*elsewhere/kitti_seq"):
        cv_summary.summarise({"mix": regimes["mix"]}, [roots[0], other], groups)
