"""`python -m occjax.sweep`: configs x seeds (x models), resumable, the paper's tables and the
ablations, optionally each run tested on a real KITTI folder.

Each run is ``python -m occjax.train`` with ``seed=k``: a run with a ``results.json`` is finished
and skipped, any other resumes from its last checkpoint. Data and preprocessing are prepared
before the runs start, once per distinct preprocessing (every input mode, class count, model
and seed of one data setting share one preprocessing cache). Runs go ``--jobs`` at a time, each
pinned to its own share of the CPU cores.

Two ways to name the runs:

* ``--configs`` (default: the paper's four, ``kitti{7,5}_{raw,occ}``), all with the config's
  model (PointNet); workdirs ``experiments/<sweep>/<config>/seed<k>/``.
* the axes ``--inputs`` (``occjax.input_pipeline.INPUT_MODES``; default raw,occ), ``--models``
  (``occjax.models.MODELS``; default pointnet) and ``--classes`` (7 and / or 5; default 7,5):
  runs ``kitti{n}_{input}`` with ``--set model.name=<model>``, workdirs
  ``experiments/<sweep>/<model>/kitti{n}_{input}/seed<k>/``.

``--eval-kitti ROOT`` then judges every finished run on the labelled frames of ROOT
(``occjax.evaluate.evaluate_folder``: the run's own preprocessing, the best checkpoint), cached
as ``<run workdir>/eval_<name>.json`` (reused while the run, the folder and the evaluation code
are unchanged; ``--summary-only`` uses only what is cached).

The summary (``summary.md``, ``summary.json`` and PNGs in the sweep folder) holds the paper's
Table 1 (7 classes) and Table 3 (5 classes) with both rows, PointNet (3D) and Ours (4D) -- mean
and spread over seeds -- Table 2 (class shares of the test data), accuracy per KITTI occlusion
level, per-class accuracy bars (Fig. 6 / 10) and the confusion matrices side by side (Fig. 7 / 11);
with the axes an ablation table per class count (input mode x model: mean-class and overall
accuracy, the difference to ``raw`` of the same model paired by seed, accuracy per KITTI
occlusion level, and the real-KITTI figures with ``--eval-kitti``); with ``--eval-kitti`` a
sim-to-real table per class count (overall and mean-class accuracy on ROOT, paired difference to
``raw``, per class and per KITTI occlusion level, with the object counts).

    python -m occjax.sweep                       # 4 configs x 3 seeds, CPU preset
    python -m occjax.sweep --preset small --seeds 0 --name smoke
    make sweep-ablation                          # every input mode x PointNet, DGCNN x 7, 5
    python -m occjax.sweep --inputs raw,occ,box_fill --models pointnet,dgcnn --classes 7 \\
        --eval-kitti ../shared/kitti --name abl7
    python -m occjax.sweep --summary-only        # rebuild the summary from finished runs
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from occjax.files import atomic_write_bytes, atomic_write_json

DEFAULT_CONFIGS = ("kitti7_raw", "kitti7_occ", "kitti5_raw", "kitti5_occ")
DEFAULT_SEEDS = (0, 1, 2)
# The paper's "Ours" on real KITTI (mean-class, overall accuracy), for reference only.
PAPER_OURS = {7: (0.784, 0.920), 5: (0.808, 0.962)}
PAPER_TEST_SHARES = {
    "Car": 0.626,
    "Van": 0.108,
    "Truck": 0.038,
    "Pedestrian": 0.142,
    "Cyclist": 0.036,
    "Tram": 0.026,
    "Misc": 0.024,
}
ROW_NAMES = {"raw": "PointNet (3D)", "occ": "Ours (4D)"}
# The axes' defaults where some axis is given.
DEFAULT_INPUTS = ("raw", "occ")
DEFAULT_MODELS = ("pointnet",)
DEFAULT_CLASSES = (7, 5)
# Row order of the ablation tables: the baseline first, the paper's input last; others after.
INPUT_ORDER = ("raw", "raw_box", "box_fill", "occ_self", "occ_obstacle", "occ")
# config.data fields applied after the preprocessing cache (they do not change what is prepared)
_AFTER_CACHE = ("num_classes", "person_sitting", "min_points", "frame", "compile_cache")


@dataclasses.dataclass(frozen=True)
class Run:
    config: str  # e.g. "kitti7_occ"
    seed: int
    workdir: Path
    model: str | None = None  # --set model.name=<model>; None: the config's own (PointNet)

    @property
    def finished(self) -> bool:
        return (self.workdir / "results.json").is_file()

    @property
    def label(self) -> str:
        """The run's group (seeds apart): ``<config>`` or ``<model>/<config>``."""
        return self.config if self.model is None else f"{self.model}/{self.config}"


def plan_runs(root: Path, configs: Sequence[str], seeds: Sequence[int],
              models: Sequence[str] | None = None) -> list[Run]:
    """One run per (model, config, seed), seeds innermost. Without ``models``: the configs' own
    model in ``root/<config>/seed<k>``; with them: ``root/<model>/<config>/seed<k>``."""
    if models is None:
        return [Run(c, s, root / c / f"seed{s}") for c in configs for s in seeds]
    return [Run(c, s, root / m / c / f"seed{s}", m) for m in models for c in configs
            for s in seeds]


def axis_configs(classes: Sequence[int], inputs: Sequence[str]) -> list[str]:
    """The configs ``kitti{n}_{input}`` of the class counts x input modes, in that order."""
    return [f"kitti{n}_{i}" for n in classes for i in inputs]


def _spec(config: str, preset: str) -> str:
    return f"{config}:{preset}" if preset else config


def _run_overrides(run: Run, overrides: Sequence[str]) -> list[str]:
    return [*overrides, *([f"model.name={run.model}"] if run.model is not None else [])]


def preprocessing_key(config) -> str:
    """What the data preparation of a config depends on: the data section (less the fields
    applied after the cache) and the per-frame settings; equal keys share one preparation."""
    from occjax import datasets

    data = {k: v for k, v in config.data.to_dict().items() if k not in _AFTER_CACHE}
    return datasets.settings_key({"data": data,
                                  "frame": datasets.frame_settings(config).to_json()})


def prepare_data(runs: Sequence[Run], preset: str, overrides: Sequence[str]) -> None:
    """Checks every run's config, then generates / finds the data and fills the preprocessing
    cache once per distinct preprocessing (:func:`preprocessing_key`)."""
    from occjax import config as config_lib
    from occjax import datasets, train

    todo: dict[str, tuple[str, object]] = {}
    for run in runs:
        config = config_lib.load_config(_spec(run.config, preset), _run_overrides(run, overrides))
        config_lib.validate_config(config)
        todo.setdefault(preprocessing_key(config), (run.label, config))
    for label, config in todo.values():
        train.enable_compile_cache(config)
        print(f"[sweep] preparing data for {label}", flush=True)
        datasets.prepare_datasets(config, progress=True)


def _core_groups(jobs: int) -> list[set[int]]:
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if not cores or jobs <= 1:
        return [set(cores)] if cores else [set()]
    return [set(cores[i::jobs]) for i in range(jobs)]


def _command(run: Run, preset: str, overrides: Sequence[str]) -> list[str]:
    """The run's train command: its config, workdir, seed, the overrides, then its model."""
    cmd = [
        sys.executable,
        "-m",
        "occjax.train",
        "--config",
        _spec(run.config, preset),
        "--workdir",
        str(run.workdir),
        "--set",
        f"seed={run.seed}",
    ]
    for item in _run_overrides(run, overrides):
        cmd += ["--set", item]
    return cmd


def execute(runs: Sequence[Run], preset: str, overrides: Sequence[str], jobs: int) -> list[Run]:
    """Runs the unfinished runs, ``jobs`` at a time; returns the runs that failed."""
    pending = [r for r in runs if not r.finished]
    groups = _core_groups(max(1, min(jobs, len(pending) or 1)))
    free = list(range(len(groups)))
    active: list[tuple[subprocess.Popen, Run, int, object]] = []
    failed: list[Run] = []
    while pending or active:
        while pending and free:
            run, slot = pending.pop(0), free.pop(0)
            run.workdir.mkdir(parents=True, exist_ok=True)
            log = open(run.workdir / "train.log", "a")  # noqa: SIM115 (closed when it ends)
            cores = groups[slot]
            env = dict(os.environ)
            env.setdefault("PYTHONUNBUFFERED", "1")
            proc = subprocess.Popen(
                _command(run, preset, overrides), stdout=log, stderr=subprocess.STDOUT, env=env
            )
            if cores:
                # Pinned from here (no preexec_fn: forking a process that imported JAX can
                # deadlock). The child's worker threads start long after, and inherit it.
                os.sched_setaffinity(proc.pid, cores)
            print(
                f"[sweep] start {run.label} seed {run.seed} on cores {sorted(cores)} "
                f"-> {run.workdir}/train.log",
                flush=True,
            )
            active.append((proc, run, slot, log))
        time.sleep(1.0)
        for item in list(active):
            proc, run, slot, log = item
            if proc.poll() is None:
                continue
            active.remove(item)
            log.close()
            free.append(slot)
            status = (
                "done" if proc.returncode == 0 and run.finished else f"FAILED ({proc.returncode})"
            )
            print(f"[sweep] {status}: {run.label} seed {run.seed}", flush=True)
            if status != "done":
                failed.append(run)
    return failed


# ----------------------------------------------------------------------- real-KITTI evaluation


def eval_name(root) -> str:
    """``<folder name>-<8 hex digits of its resolved path>``: names a run's evaluation file."""
    path = Path(root).resolve()
    slug = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in path.name) or "root"
    return f"{slug}-{hashlib.sha256(str(path).encode()).hexdigest()[:8]}"


def eval_path(run: Run, root) -> Path:
    """``<run workdir>/eval_<name>.json``: the cached evaluation of a run on ``root``."""
    return run.workdir / f"eval_{eval_name(root)}.json"


def _run_fingerprint(run: Run) -> str:
    return hashlib.sha256((run.workdir / "results.json").read_bytes()).hexdigest()[:16]


def load_eval(run: Run, root, data_fingerprint: str | None = None) -> dict | None:
    """The cached evaluation summary of a finished run on ``root``; None when there is none or
    it is stale: another evaluation version, a run trained again (its results.json changed) or,
    given ``data_fingerprint``, a folder that changed."""
    from occjax.evaluate import EVAL_VERSION

    path = eval_path(run, root)
    if not (run.finished and path.is_file()):
        return None
    try:
        record = json.loads(path.read_text())
        fresh = (record["version"] == EVAL_VERSION
                 and record["run_fingerprint"] == _run_fingerprint(run)
                 and data_fingerprint in (None, record["data_fingerprint"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return record["summary"] if fresh else None


def evaluate_runs(runs: Sequence[Run], root, batch_size: int = 128) -> list[Run]:
    """Evaluates every finished run on the labelled frames of ``root`` (training split) with
    ``occjax.evaluate.evaluate_folder``, unless a fresh evaluation is cached; writes
    :func:`eval_path`. The frames' arrays go through the run's preprocessing cache
    (``<data.cache_dir>/preprocessed``), so runs with the same settings compute them once.
    Returns the runs whose evaluation failed."""
    from occjax import evaluate, predict, train
    from occjax.evaluate import EVAL_VERSION

    frames = evaluate.labelled_frames(root, "training")
    if not frames:
        raise ValueError(f"no frame of {Path(root) / 'training'} has a label file")
    data_fp = evaluate.folder_fingerprint(root, "training", frames)
    done = [r for r in runs if r.finished]
    todo = [r for r in done if load_eval(r, root, data_fp) is None]
    print(f"[sweep] evaluation on {root} ({len(frames)} frames): {len(done) - len(todo)} "
          f"cached, {len(todo)} to evaluate", flush=True)
    failed = []
    for run in todo:
        t0 = time.perf_counter()
        try:
            trained = predict.load_trained(run.workdir)
            train.enable_compile_cache(trained.config)
            cache = Path(trained.config.data.cache_dir) / "preprocessed"
            _, summary = evaluate.evaluate_folder(trained, root, frames, "training",
                                                  batch_size=batch_size, cache_dir=cache)
        except (OSError, ValueError) as err:
            print(f"[sweep] evaluation FAILED: {run.label} seed {run.seed}: {err}",
                  file=sys.stderr, flush=True)
            failed.append(run)
            continue
        atomic_write_json(eval_path(run, root), {
            "version": EVAL_VERSION,
            "root": str(Path(root).resolve()),
            "split": "training",
            "frames": list(frames),
            "data_fingerprint": data_fp,
            "run_fingerprint": _run_fingerprint(run),
            "summary": summary,
        })
        print(f"[sweep] evaluated {run.label} seed {run.seed}: overall "
              f"{_num(summary['overall'])}, mean-class {_num(summary['mean_class'])} "
              f"({summary['objects']} objects, {time.perf_counter() - t0:.0f} s)", flush=True)
    return failed


def _num(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


# ------------------------------------------------------------------------------------ summary


def _stats(values: Sequence[float | None]) -> dict:
    vals = np.array([v for v in values if v is not None], dtype=np.float64)
    if vals.size == 0:
        return {"mean": None, "std": None, "n": 0, "values": []}
    std = float(vals.std(ddof=1)) if vals.size > 1 else 0.0
    return {"mean": float(vals.mean()), "std": std, "n": int(vals.size), "values": vals.tolist()}


def _fmt(stat: dict) -> str:
    if stat["mean"] is None:
        return "n/a"
    return f"{stat['mean']:.3f} ± {stat['std']:.3f}" if stat["n"] > 1 else f"{stat['mean']:.3f}"


def _load_results(runs: Sequence[Run]) -> dict[str, list[tuple[int, dict]]]:
    out: dict[str, list[tuple[int, dict]]] = {}
    for run in runs:
        if run.finished:
            out.setdefault(run.label, []).append(
                (run.seed, json.loads((run.workdir / "results.json").read_text()))
            )
    return out


def _describe(label: str, results: dict) -> dict:
    """input, model and class count of a group, from its results.json ("input" and "model",
    which train writes; the config's name and the label for runs made before)."""
    config = label.rsplit("/", 1)[-1]
    model = label.split("/")[0] if "/" in label else "pointnet"
    return {
        "config": config,
        "input": results.get("input") or config.split("_", 1)[-1],
        "model": results.get("model") or model,
        "num_classes": len(results["class_names"]),
    }


def _find(cfgs: dict, n_cls: int, input_mode: str, model: str = "pointnet") -> str | None:
    """The label of the group with that class count, input and model (None if none ran)."""
    for label, c in cfgs.items():
        if (c["num_classes"], c["input"], c["model"]) == (n_cls, input_mode, model):
            return label
    return None


def _ordered(cfgs: dict, n_cls: int) -> list[str]:
    """Labels of the groups with ``n_cls`` classes: by model (first seen), then INPUT_ORDER."""
    labels = [k for k, c in cfgs.items() if c["num_classes"] == n_cls]
    models = list(dict.fromkeys(cfgs[k]["model"] for k in labels))
    rank = {m: i for i, m in enumerate(INPUT_ORDER)}
    return sorted(labels, key=lambda k: (models.index(cfgs[k]["model"]),
                                         rank.get(cfgs[k]["input"], len(rank)),
                                         cfgs[k]["input"]))


def summarise(root: Path, runs: Sequence[Run], eval_root=None) -> dict:
    """Writes summary.json, summary.md and the figures under ``root``; returns the summary.

    With ``eval_root``, the runs' cached evaluations on it (:func:`load_eval`) make the
    sim-to-real tables. The ablation tables come with the axes (runs with a ``model``).
    """
    from occjax import plots

    results = _load_results(runs)
    summary: dict = {"sweep": str(root), "configs": {}, "comparisons": {}}
    for label, items in results.items():
        tests = [r["test"] for _, r in items]
        names = items[0][1]["class_names"]
        levels = sorted({lv for t in tests for lv in t.get("by_occlusion", {})})
        summary["configs"][label] = {
            **_describe(label, items[0][1]),
            "seeds": [s for s, _ in items],
            "class_names": names,
            "data": items[0][1]["data"],
            "num_objects": items[0][1]["num_objects"],
            "majority_class_share": items[0][1]["majority_class_share"],
            "mean_class_accuracy": _stats([t["mean_class_accuracy"] for t in tests]),
            "overall_accuracy": _stats([t["overall_accuracy"] for t in tests]),
            "per_class_accuracy": {
                n: _stats([t["per_class_accuracy"][n] for t in tests]) for n in names
            },
            "class_shares": tests[0]["class_shares"],
            "class_counts": tests[0]["class_counts"],
            "confusion": np.sum([np.array(t["confusion"]) for t in tests], axis=0).tolist(),
            "by_occlusion": {
                str(lv): {
                    "count": tests[0]["by_occlusion"][lv]["count"],
                    "overall_accuracy": _stats(
                        [t["by_occlusion"][lv]["overall_accuracy"] for t in tests]
                    ),
                    "mean_class_accuracy": _stats(
                        [t["by_occlusion"][lv]["mean_class_accuracy"] for t in tests]
                    ),
                }
                for lv in levels
            },
        }
    cfgs = summary["configs"]
    for label, c in cfgs.items():
        raw = _find(cfgs, c["num_classes"], "raw", c["model"])
        c["vs_raw"] = (_compare(results[raw], results[label])
                       if raw is not None and raw != label else None)
    for n_cls in (7, 5):
        raw, occ = _find(cfgs, n_cls, "raw"), _find(cfgs, n_cls, "occ")
        if raw and occ:
            summary["comparisons"][str(n_cls)] = _compare(results[raw], results[occ])
    if any(run.model is not None for run in runs):
        summary["ablation"] = {str(n): _ordered(cfgs, n) for n in (7, 5) if _ordered(cfgs, n)}
    if eval_root is not None:
        summary["kitti_eval"] = _kitti_eval(runs, eval_root, cfgs)

    md = _markdown(summary)
    atomic_write_bytes(root / "summary.md", md.encode())
    atomic_write_json(root / "summary.json", summary)
    for n_cls in (7, 5):
        kinds = {k: _find(cfgs, n_cls, k) for k in ("raw", "occ")}
        have = {k: c for k, c in kinds.items() if c is not None}
        if not have:
            continue
        names = cfgs[next(iter(have.values()))]["class_names"]
        plots.plot_per_class_accuracy(
            {
                ROW_NAMES[k]: {n: s["mean"] for n, s in cfgs[c]["per_class_accuracy"].items()}
                for k, c in have.items()
            },
            names,
            root / f"per_class_accuracy_{n_cls}.png",
            title=f"per-class test accuracy, {n_cls} classes (mean over seeds)",
        )
        plots.plot_confusions(
            {ROW_NAMES[k]: np.array(cfgs[c]["confusion"]) for k, c in have.items()},
            names,
            root / f"confusion_{n_cls}.png",
        )
    print(md)
    return summary


def _kitti_eval(runs: Sequence[Run], eval_root, cfgs: dict) -> dict:
    """Per group: the evaluations on ``eval_root`` over seeds, and paired differences to raw."""
    by_label: dict[str, dict[int, dict]] = {}
    missing = []
    for run in runs:
        if not run.finished:
            continue
        ev = load_eval(run, eval_root)
        if ev is None:
            missing.append(f"{run.label} seed {run.seed}")
        else:
            by_label.setdefault(run.label, {})[run.seed] = ev
    out: dict = {"root": str(eval_root), "configs": {}, "missing": missing}
    for label, evs in by_label.items():
        first = evs[min(evs)]
        seeds = sorted(evs)
        out["configs"][label] = {
            "seeds": seeds,
            **{k: first.get(k) for k in ("objects", "frames", "predicted", "ignored",
                                         "too_few_points", "absent_classes", "min_points")},
            "overall": _stats([evs[s]["overall"] for s in seeds]),
            "mean_class": _stats([evs[s]["mean_class"] for s in seeds]),
            # in class order (the cached JSON has its keys sorted)
            "per_class": {n: {"n": first["per_class"][n]["n"],
                              "acc": _stats([evs[s]["per_class"][n]["acc"] for s in seeds])}
                          for n in first["classes"]},
            "per_occlusion": {lv: {"n": v["n"],
                                   "overall": _stats([evs[s]["per_occlusion"][lv]["overall"]
                                                      for s in seeds])}
                              for lv, v in first["per_occlusion"].items()},
        }
    for label, e in out["configs"].items():
        c = cfgs.get(label)
        raw = _find(cfgs, c["num_classes"], "raw", c["model"]) if c else None
        if raw is None or raw == label or raw not in by_label:
            e["vs_raw"] = None
            continue
        a, b = by_label[raw], by_label[label]
        paired = sorted(set(a) & set(b))
        e["vs_raw"] = {"paired_seeds": paired, **{
            key: _stats([_sub(b[s][key], a[s][key]) for s in paired])
            for key in ("overall", "mean_class")}}
    return out


def _compare(raw_items: list[tuple[int, dict]], occ_items: list[tuple[int, dict]]) -> dict:
    """The second group minus the first (e.g. Ours (4D) minus PointNet (3D)), paired by seed
    where both ran."""
    raw, occ = dict(raw_items), dict(occ_items)
    paired = sorted(set(raw) & set(occ))
    out = {"paired_seeds": paired}
    for key in ("mean_class_accuracy", "overall_accuracy"):
        out[key] = _stats([_sub(occ[s]["test"][key], raw[s]["test"][key]) for s in paired])
    levels = sorted({lv for s in paired for lv in occ[s]["test"].get("by_occlusion", {})})
    out["by_occlusion_overall_accuracy"] = {
        lv: _stats(
            [
                _sub(
                    occ[s]["test"]["by_occlusion"][lv]["overall_accuracy"],
                    raw[s]["test"]["by_occlusion"][lv]["overall_accuracy"],
                )
                for s in paired
                if lv in raw[s]["test"].get("by_occlusion", {})
                and lv in occ[s]["test"].get("by_occlusion", {})
            ]
        )
        for lv in levels
    }
    return out


def _sub(a, b):
    return None if a is None or b is None else a - b


def _markdown(summary: dict) -> str:
    cfgs = summary["configs"]
    lines = [f"# Sweep summary: {summary['sweep']}", ""]
    sources = sorted({str(c["data"]["source"]) for c in cfgs.values()})
    roots = sorted({str(c["data"]["root"]) for c in cfgs.values()})
    lines += [
        f"Data: {', '.join(sources)} ({', '.join(roots)}). "
        "Mean ± sample standard deviation over seeds; test split, best-validation checkpoint.",
        "",
    ]
    for n_cls, table in ((7, "Table 1"), (5, "Table 3")):
        rows = [(k, c) for k in ("raw", "occ") if (c := _find(cfgs, n_cls, k)) is not None]
        if not rows:
            continue
        lines += [
            f"## {table}: {n_cls} classes",
            "",
            "| method | accuracy avg. class | accuracy overall | seeds |",
            "|---|---|---|---|",
        ]
        for kind, c in rows:
            lines.append(
                f"| {ROW_NAMES[kind]} | {_fmt(cfgs[c]['mean_class_accuracy'])} | "
                f"{_fmt(cfgs[c]['overall_accuracy'])} | {len(cfgs[c]['seeds'])} |"
            )
        mca, oa = PAPER_OURS[n_cls]
        lines.append(f"| *paper, Ours (4D), real KITTI* | *{mca:.3f}* | *{oa:.3f}* | |")
        majority = cfgs[rows[0][1]]["majority_class_share"]
        lines += ["", f"Majority-class share of the test objects: {majority:.3f}."]
        comp = summary["comparisons"].get(str(n_cls))
        if comp:
            d_mca, d_oa = comp["mean_class_accuracy"], comp["overall_accuracy"]
            lines += [
                f"Ours − PointNet, paired by seed ({len(comp['paired_seeds'])}): "
                f"mean-class {_signed(d_mca)}, overall {_signed(d_oa)}."
            ]
        methods = [ROW_NAMES[k] for k, _ in rows]
        lines += _table_head(
            f"Accuracy overall per KITTI occlusion level ({n_cls} classes):",
            ["level", "objects", *methods],
        )
        for lv, v in cfgs[rows[0][1]]["by_occlusion"].items():
            cells = [_fmt(cfgs[c]["by_occlusion"][lv]["overall_accuracy"]) if lv in
                     cfgs[c]["by_occlusion"] else "n/a" for _, c in rows]
            lines.append(f"| {lv} | {v['count']} | " + " | ".join(cells) + " |")
        lines += _table_head(
            f"Per-class accuracy ({n_cls} classes):", ["class", "test objects", *methods]
        )
        for name in cfgs[rows[0][1]]["class_names"]:
            cells = [_fmt(cfgs[c]["per_class_accuracy"][name]) for _, c in rows]
            lines.append(
                f"| {name} | {cfgs[rows[0][1]]['class_counts'][name]} | " + " | ".join(cells) + " |"
            )
        lines += [
            "",
            f"Figures: `per_class_accuracy_{n_cls}.png` (Fig. {6 if n_cls == 7 else 10}), "
            f"`confusion_{n_cls}.png` (Fig. {7 if n_cls == 7 else 11}).",
            "",
        ]
    seven = next((cfgs[c] for k in ("raw", "occ") if (c := _find(cfgs, 7, k))), None)
    if seven:
        lines += [
            "## Table 2: class shares of the test data (7 classes)",
            "",
            "| class | test objects | share | paper (KITTI test) |",
            "|---|---|---|---|",
        ]
        for name in seven["class_names"]:
            lines.append(
                f"| {name} | {seven['class_counts'][name]} | {seven['class_shares'][name]:.3f} | "
                f"{PAPER_TEST_SHARES[name]:.3f} |"
            )
        lines.append("")
    for n_cls, labels in summary.get("ablation", {}).items():
        lines += _ablation_markdown(summary, int(n_cls), labels)
    if "kitti_eval" in summary:
        for n_cls in (7, 5):
            lines += _kitti_markdown(summary, n_cls)
    return "\n".join(lines)


def _ablation_markdown(summary: dict, n_cls: int, labels: Sequence[str]) -> list[str]:
    """The ablation table of one class count: a row per input mode x model."""
    cfgs = summary["configs"]
    kitti = summary.get("kitti_eval", {}).get("configs", {})
    levels = sorted({lv for k in labels for lv in cfgs[k]["by_occlusion"]})
    counts = {lv: next(cfgs[k]["by_occlusion"][lv]["count"] for k in labels
                       if lv in cfgs[k]["by_occlusion"]) for lv in levels}
    columns = ["input", "model", "seeds", "mean-class", "overall", "Δ mean-class", "Δ overall",
               *(f"occl. {lv} (n={counts[lv]})" for lv in levels)]
    if kitti:
        columns += ["KITTI mean-class", "KITTI overall", "KITTI Δ mean-class"]
    lines = [
        f"## Ablation: input modes x models, {n_cls} classes",
        "",
        "Test split; mean ± sample standard deviation over seeds. Δ: minus `raw` of the same "
        "model, paired by seed. `occl. L`: accuracy overall on the test objects of KITTI "
        "occlusion level L."
        + (" KITTI: on the real frames of the sim-to-real table below." if kitti else ""),
    ]
    lines += _table_head("", columns)[2:]
    for k in labels:
        c, comp = cfgs[k], cfgs[k].get("vs_raw")
        cells = [c["input"], c["model"], str(len(c["seeds"])), _fmt(c["mean_class_accuracy"]),
                 _fmt(c["overall_accuracy"]),
                 _signed(comp["mean_class_accuracy"]) if comp else "",
                 _signed(comp["overall_accuracy"]) if comp else ""]
        cells += [_fmt(c["by_occlusion"][lv]["overall_accuracy"]) if lv in c["by_occlusion"]
                  else "n/a" for lv in levels]
        if kitti:
            e = kitti.get(k)
            cells += ([_fmt(e["mean_class"]), _fmt(e["overall"]),
                       _signed(e["vs_raw"]["mean_class"]) if e["vs_raw"] else ""]
                      if e else ["n/a", "n/a", ""])
        lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


def _kitti_markdown(summary: dict, n_cls: int) -> list[str]:
    """The sim-to-real tables of one class count (empty without evaluated runs)."""
    ev, cfgs = summary["kitti_eval"], summary["configs"]
    labels = [k for k in _ordered(cfgs, n_cls) if k in ev["configs"]]
    if not labels:
        return []
    several = len({cfgs[k]["model"] for k in labels}) > 1
    method = {k: f"{cfgs[k]['input']} ({cfgs[k]['model']})" if several else cfgs[k]["input"]
              for k in labels}
    first = ev["configs"][labels[0]]
    sources = sorted({str(cfgs[k]["data"]["source"]) for k in labels})
    trained_on = sorted({str(Path(cfgs[k]["data"]["root"]).resolve()) for k in labels
                         if cfgs[k]["data"].get("root")})
    absent = first["absent_classes"] or []
    lines = [
        f"## Trained on {', '.join(sources)}, tested on real KITTI ({ev['root']}): "
        f"{n_cls} classes",
        "",
        f"{first['objects']} objects of {first['frames']} labelled frames "
        f"({first['predicted']} classified; left out: {first['ignored']} of a type without a "
        f"class, {first['too_few_points']} with fewer than data.min_points="
        f"{first['min_points']} measured points). Classes without objects there (left out of "
        f"the mean-class accuracy): {', '.join(absent) if absent else 'none'}. Best-validation "
        "checkpoint of each run, its own preprocessing; mean ± sample standard deviation over "
        "seeds; Δ: minus `raw` of the same model, paired by seed.",
    ]
    if str(Path(ev["root"]).resolve()) in trained_on:
        lines += ["", "Note: the runs were trained on this folder; these figures include "
                  "their training frames."]
    lines += _table_head("", ["input", "model", "seeds", "overall", "mean-class", "Δ overall",
                              "Δ mean-class"])[2:]
    for k in labels:
        e = ev["configs"][k]
        comp = e["vs_raw"]
        lines.append("| " + " | ".join([
            cfgs[k]["input"], cfgs[k]["model"], str(len(e["seeds"])), _fmt(e["overall"]),
            _fmt(e["mean_class"]), _signed(comp["overall"]) if comp else "",
            _signed(comp["mean_class"]) if comp else ""]) + " |")
    lines += _table_head(f"Per-class accuracy on real KITTI ({n_cls} classes):",
                         ["class", "objects", *(method[k] for k in labels)])
    for name, v in first["per_class"].items():
        cells = [_fmt(ev["configs"][k]["per_class"][name]["acc"]) for k in labels]
        lines.append(f"| {name} | {v['n']} | " + " | ".join(cells) + " |")
    lines += _table_head(f"Accuracy overall per KITTI occlusion level on real KITTI "
                         f"({n_cls} classes):", ["level", "objects", *(method[k] for k in labels)])
    for lv, v in first["per_occlusion"].items():
        cells = [_fmt(ev["configs"][k]["per_occlusion"][lv]["overall"]) for k in labels]
        lines.append(f"| {lv} | {v['n']} | " + " | ".join(cells) + " |")
    if ev["missing"]:
        lines += ["", "Not evaluated yet (run the sweep without --summary-only): "
                  + ", ".join(ev["missing"]) + "."]
    return [*lines, ""]


def _table_head(title: str, columns: Sequence[str]) -> list[str]:
    """Markdown lines: a blank line, the title, a blank line, a table header."""
    return ["", title, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]


def _signed(stat: dict) -> str:
    if stat["mean"] is None:
        return "n/a"
    return f"{stat['mean']:+.3f} ± {stat['std']:.3f}" if stat["n"] > 1 else f"{stat['mean']:+.3f}"


# ---------------------------------------------------------------------------------------- CLI


def _csv(values: Sequence[str] | None) -> list[str] | None:
    """``["occ,raw", "box_fill"]`` -> ``["occ", "raw", "box_fill"]`` (order kept, no repeats)."""
    if values is None:
        return None
    return list(dict.fromkeys(v.strip() for item in values for v in item.split(",") if v.strip()))


def _axes(args, parser) -> tuple[list[str], list[str] | None]:
    """(configs, models or None) of the command line: --configs, or the axes."""
    inputs, models, classes = _csv(args.inputs), _csv(args.models), _csv(args.classes)
    if inputs is None and models is None and classes is None:
        return list(args.configs or DEFAULT_CONFIGS), None
    if args.configs:
        parser.error("--configs and --inputs / --models / --classes are exclusive")
    if any(o.replace(" ", "").startswith("model.name=") for o in args.overrides):
        parser.error("--set model.name=... and the axes are exclusive: use --models")
    from occjax.input_pipeline import INPUT_MODES
    from occjax.models import MODELS

    for what, given, valid in (("--inputs", inputs, tuple(INPUT_MODES)),
                               ("--models", models, tuple(MODELS)),
                               ("--classes", classes, ("7", "5"))):
        bad = [v for v in given or () if v not in valid]
        if bad or given == []:
            parser.error(f"{what}: {', '.join(bad) or 'nothing given'}; choose from "
                         f"{', '.join(valid)}")
    configs = axis_configs([int(c) for c in classes or DEFAULT_CLASSES],
                           inputs or list(DEFAULT_INPUTS))
    return configs, models or list(DEFAULT_MODELS)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m occjax.sweep", description=__doc__.split("\n")[0]
    )
    parser.add_argument(
        "--name", default="sweep", help="folder under experiments/ (default: sweep)"
    )
    parser.add_argument("--root", default="experiments", help="parent folder of the sweep")
    parser.add_argument("--configs", nargs="+", default=None,
                        help=f"configs (default: {' '.join(DEFAULT_CONFIGS)}); not with the "
                        "axes below")
    parser.add_argument("--inputs", nargs="+", default=None, metavar="MODE[,MODE]",
                        help="axis: input modes, e.g. occ,raw,raw_box,box_fill,occ_self,"
                        f"occ_obstacle (default with an axis: {','.join(DEFAULT_INPUTS)})")
    parser.add_argument("--models", nargs="+", default=None, metavar="MODEL[,MODEL]",
                        help="axis: models, e.g. pointnet,dgcnn (default with an axis: "
                        "pointnet); workdirs <sweep>/<model>/kitti<n>_<input>/seed<k>")
    parser.add_argument("--classes", nargs="+", default=None, metavar="N[,N]",
                        help="axis: class counts 7 and / or 5 (default with an axis: 7,5)")
    parser.add_argument("--seeds", nargs="+", type=int, default=list(DEFAULT_SEEDS))
    parser.add_argument("--preset", default="", help="config argument, e.g. small or paper")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override for every run (repeatable)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        help="runs at a time, each on its own cores (default: one per core)",
    )
    parser.add_argument("--eval-kitti", default=None, metavar="ROOT",
                        help="then test every finished run on the labelled frames of this "
                        "KITTI root (cached per run as eval_<name>.json)")
    parser.add_argument("--summary-only", action="store_true", help="only rebuild the summary")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configs, models = _axes(args, parser)

    root = Path(args.root) / args.name
    runs = plan_runs(root, configs, args.seeds, models)
    eval_root = None if args.eval_kitti is None else Path(args.eval_kitti)
    if eval_root is not None and not (eval_root / "training" / "label_2").is_dir():
        print(f"error: --eval-kitti {eval_root}: no training/label_2 folder (a KITTI object "
              "root with labelled frames)", file=sys.stderr)
        return 1
    failed: list[Run] = []
    eval_failed: list[Run] = []
    if not args.summary_only:
        # The record of what ran (--summary-only runs nothing and leaves it alone).
        atomic_write_json(
            root / "sweep.json",
            {
                "configs": configs,
                "models": models,
                "seeds": args.seeds,
                "preset": args.preset,
                "overrides": args.overrides,
                "jobs": args.jobs,
                "eval_kitti": args.eval_kitti,
                "command": "python -m occjax.sweep "
                + " ".join(sys.argv[1:] if argv is None else argv),
            },
        )
        todo = [r for r in runs if not r.finished]
        print(
            f"[sweep] {len(runs)} runs, {len(runs) - len(todo)} finished, {len(todo)} to run",
            flush=True,
        )
        if todo:
            try:
                prepare_data(todo, args.preset, args.overrides)
            except (OSError, ValueError) as err:
                print(f"error: {err}", file=sys.stderr)
                return 1
            t0 = time.perf_counter()
            failed = execute(runs, args.preset, args.overrides, args.jobs)
            print(f"[sweep] runs took {time.perf_counter() - t0:.0f} s", flush=True)
        if eval_root is not None:
            try:
                eval_failed = evaluate_runs(runs, eval_root)
            except (OSError, ValueError) as err:
                print(f"error: {err}", file=sys.stderr)
                return 1
    summarise(root, runs, eval_root)
    print(f"[sweep] summary: {root}/summary.md", flush=True)
    if failed or eval_failed:
        if failed:
            print("[sweep] failed runs (see their train.log): "
                  + ", ".join(f"{r.label}/seed{r.seed}" for r in failed), file=sys.stderr)
        if eval_failed:
            print("[sweep] failed evaluations: "
                  + ", ".join(f"{r.label}/seed{r.seed}" for r in eval_failed), file=sys.stderr)
        return 1
    return 0


def cli(argv: Sequence[str] | None = None) -> int:
    """``main`` with the errors a user can cause (bad config, missing or malformed data) printed
    as ``error: ...`` (exit 1) instead of a traceback."""
    try:
        return main(argv)
    except (OSError, ValueError) as err:  # ConfigError, KittiFormatError are ValueErrors
        print(f"error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(cli())
