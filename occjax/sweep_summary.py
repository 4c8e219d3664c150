"""The sweep's summary: the paper's tables, the ablation and sim-to-real tables, and figures,
from the finished runs of ``occjax.sweep`` (``summary.md``, ``summary.json``, PNGs).

Every figure is over the seeds of a group (mean and sample standard deviation); differences to
``raw`` are paired by seed. Runs without a ``results.json`` are left out (a summary of a
partly finished sweep says how many seeds each row has).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from occjax.data.classes import PAPER_TEST_SHARES
from occjax.files import atomic_write_bytes, atomic_write_json

if TYPE_CHECKING:
    from occjax.sweep import Run


# The paper's "Ours" on real KITTI (mean-class, overall accuracy), for reference only.
PAPER_OURS = {7: (0.784, 0.920), 5: (0.808, 0.962)}
ROW_NAMES = {"raw": "PointNet (3D)", "occ": "Ours (4D)"}
# Row order of the ablation tables: the baseline first, the paper's input last; others after.
INPUT_ORDER = ("raw", "raw_box", "box_fill", "occ_self", "occ_obstacle", "occ")

def fmt_accuracy(x) -> str:
    """An accuracy to 3 decimals, ``n/a`` for None."""
    return "n/a" if x is None else f"{x:.3f}"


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
    from occjax import sweep  # the cached evaluations (sweep imports this module)

    by_label: dict[str, dict[int, dict]] = {}
    missing = []
    for run in runs:
        if not run.finished:
            continue
        ev = sweep.load_eval(run, eval_root)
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
