"""The sweep's summary: the paper's tables, the ablation and sim-to-real tables, and figures,
from the finished runs of ``occjax.sweep`` (``summary.md``, ``summary.json``, PNGs).

Every run's test figures are a metrics record (``occjax.metrics.metrics_record``: its
results.json ``test``, or its cached evaluation on a real folder), aggregated the same way for
both: over the seeds of a group, mean and sample standard deviation (training noise) and a 95 %
interval of a bootstrap resampling the test frames (``occjax.bootstrap``) of the seed-mean
accuracy (test-set noise). Differences between two groups (to ``raw`` of the same model, and
every pair of inputs of a model) are paired: by seed for the spread, by object for the
interval; "A beats B" is written only where that paired interval excludes 0. Runs without a
``results.json`` are left out (a summary of a partly finished sweep says how many seeds each
row has).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from occjax import bootstrap, metrics
from occjax.data.classes import PAPER_TEST_SHARES
from occjax.files import atomic_write_bytes, atomic_write_json
from occjax.sweep_runs import Run, load_eval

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
            path = run.workdir / "results.json"
            results = json.loads(path.read_text())
            metrics.read_record(results.get("test"), f"{path} test")
            out.setdefault(run.label, []).append((run.seed, results))
    return out


def frame_groups_of(frames, groups: Mapping[str, str] | None):
    """The group of each frame id (``groups`` {frame: group}), None without ``groups``;
    ValueError naming a frame that has none."""
    if groups is None:
        return None
    missing = sorted({str(f) for f in frames} - set(groups))
    if missing:
        raise ValueError(f"no group for frame {missing[0]} ({len(missing)} frames without one)")
    return [groups[str(f)] for f in frames]


def aggregate(records: dict[int, dict], groups: Mapping[str, str] | None = None) -> dict:
    """The figures of one group from its metrics records by seed: overall, mean_class,
    per_class {name: {n, acc}}, per_occlusion {level: {n, overall, mean_class}} as seed
    statistics (mean, std, n, values), confusion summed over seeds, objects, and ci95: the
    frame-bootstrap interval of the seed-mean accuracy on the objects all seeds have (with
    ``groups`` {frame id: group}, a bootstrap resampling those groups instead)."""
    seeds = sorted(records)
    recs = [records[s] for s in seeds]
    first = recs[0]
    _, frames, truth, correct = metrics.seed_mean_correct(recs)
    ci = bootstrap.accuracy_ci95(correct, truth, frames, len(first["classes"]),
                                 groups=frame_groups_of(frames, groups))
    return {
        "seeds": seeds,
        "objects": first["objects"],
        "overall": _stats([r["overall"] for r in recs]),
        "mean_class": _stats([r["mean_class"] for r in recs]),
        "ci95": ci,
        "per_class": {n: {"n": first["per_class"][n]["n"],
                          "acc": _stats([r["per_class"][n]["acc"] for r in recs])}
                      for n in first["classes"]},
        "per_occlusion": {lv: {"n": v["n"],
                               "overall": _stats([r["per_occlusion"][lv]["overall"] for r in recs]),
                               "mean_class": _stats([r["per_occlusion"][lv]["mean_class"]
                                                     for r in recs])}
                          for lv, v in first["per_occlusion"].items()},
        "confusion": np.sum([np.array(r["confusion"]) for r in recs], axis=0).tolist(),
        "absent_classes": first["absent_classes"],
    }


def compare(a: dict[int, dict], b: dict[int, dict],
            groups: Mapping[str, str] | None = None) -> dict:
    """Group B minus group A (metrics records by seed): the seed-paired differences (mean, std)
    of overall and mean_class and per KITTI occlusion level, and ``paired``: the frame-bootstrap
    interval of the difference of the seed-mean accuracies on the objects both have
    (``bootstrap.paired_difference_ci95``), with ``excludes_zero`` (with ``groups`` {frame id:
    group}, a bootstrap resampling those groups instead)."""
    paired = sorted(set(a) & set(b))
    out: dict = {"paired_seeds": paired}
    for key in ("overall", "mean_class"):
        out[key] = _stats([_sub(b[s][key], a[s][key]) for s in paired])
    levels = sorted({lv for s in paired for lv in b[s]["per_occlusion"]})
    out["per_occlusion_overall"] = {
        lv: _stats([_sub(b[s]["per_occlusion"][lv]["overall"], a[s]["per_occlusion"][lv]["overall"])
                    for s in paired if lv in a[s]["per_occlusion"]])
        for lv in levels}
    ra, rb = [a[s] for s in sorted(a)], [b[s] for s in sorted(b)]
    keys = sorted(set.intersection(*(set(metrics.record_objects(r)) for r in (*ra, *rb))))
    _, frames, truth, ca = metrics.seed_mean_correct(ra, keys)
    _, _, _, cb = metrics.seed_mean_correct(rb, keys)
    out["paired"] = bootstrap.paired_difference_ci95(ca, cb, truth, frames,
                                                     len(ra[0]["classes"]),
                                                     groups=frame_groups_of(frames, groups))
    out["paired"]["objects"] = len(keys)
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


def summarise_sweep(root: Path, runs: Sequence[Run], eval_root=None) -> dict:
    """Writes summary.json, summary.md and the figures under ``root``; returns the summary.

    With ``eval_root``, the runs' cached evaluations on it (``sweep_runs.load_eval``) make the
    sim-to-real tables. The ablation tables come with the axes (runs with a ``model``).
    """
    from occjax import plots

    results = _load_results(runs)
    tests = {label: {s: r["test"] for s, r in items} for label, items in results.items()}
    summary: dict = {"sweep": str(root), "configs": {}, "comparisons": {}}
    for label, items in results.items():
        first = items[0][1]
        summary["configs"][label] = {
            **_describe(label, first),
            "class_names": first["class_names"],
            "data": first["data"],
            "num_objects": first["num_objects"],
            "majority_class_share": first["majority_class_share"],
            **aggregate(tests[label]),
        }
    cfgs = summary["configs"]
    for label, c in cfgs.items():
        raw = _find(cfgs, c["num_classes"], "raw", c["model"])
        c["vs_raw"] = (compare(tests[raw], tests[label])
                       if raw is not None and raw != label else None)
    for n_cls in (7, 5):
        raw, occ = _find(cfgs, n_cls, "raw"), _find(cfgs, n_cls, "occ")
        if raw and occ:
            summary["comparisons"][str(n_cls)] = compare(tests[raw], tests[occ])
    if any(run.model is not None for run in runs):
        summary["ablation"] = {str(n): _ordered(cfgs, n) for n in (7, 5) if _ordered(cfgs, n)}
        summary["pairs"] = _pairs(cfgs, tests)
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
                ROW_NAMES[k]: {n: s["acc"]["mean"] for n, s in cfgs[c]["per_class"].items()}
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


def _pairs(cfgs: dict, records: dict[str, dict[int, dict]]) -> dict:
    """Every pair of inputs of one model and class count: ``"<b> - <a>"`` -> :func:`compare`
    (b later in the ablation order)."""
    out: dict = {}
    for n_cls in (7, 5):
        labels = [k for k in _ordered(cfgs, n_cls) if k in records]
        for i, a in enumerate(labels):
            for b in labels[i + 1:]:
                if cfgs[a]["model"] == cfgs[b]["model"]:
                    out[f"{b} - {a}"] = {"a": a, "b": b, **compare(records[a], records[b])}
    return out


def _kitti_eval(runs: Sequence[Run], eval_root, cfgs: dict) -> dict:
    """Per group: the evaluations on ``eval_root`` over seeds (:func:`aggregate`), paired
    differences to raw and between every pair of inputs of a model (:func:`compare`)."""
    by_label: dict[str, dict[int, dict]] = {}
    missing = []
    for run in runs:
        if not run.finished:
            continue
        ev = load_eval(run, eval_root)
        if ev is None:
            missing.append(f"{run.label} seed {run.seed}")
        else:
            by_label.setdefault(run.label, {})[run.seed] = metrics.read_record(
                ev, f"{run.workdir} evaluation on {eval_root}")
    out: dict = {"root": str(eval_root), "configs": {}, "missing": missing}
    for label, evs in by_label.items():
        first = evs[min(evs)]
        out["configs"][label] = {
            **{k: first.get(k) for k in ("frames", "predicted", "ignored", "too_few_points",
                                         "min_points")},
            **aggregate(evs),
        }
    for label, e in out["configs"].items():
        c = cfgs.get(label)
        raw = _find(cfgs, c["num_classes"], "raw", c["model"]) if c else None
        e["vs_raw"] = (compare(by_label[raw], by_label[label])
                       if raw is not None and raw != label and raw in by_label else None)
    out["pairs"] = _pairs({k: v for k, v in cfgs.items() if k in by_label}, by_label)
    return out


def _sub(a, b):
    return None if a is None or b is None else a - b


def _ci(interval) -> str:
    lo, hi = interval or (None, None)
    return "" if lo is None else f" [{lo:.3f}, {hi:.3f}]"


def _fmt_ci(stat: dict, ci: dict | None, key: str) -> str:
    """``mean ± std [lo, hi]``: seed spread and the frame-bootstrap interval."""
    return _fmt(stat) + _ci((ci or {}).get(key))


def _signed_ci(comp: dict | None, key: str) -> str:
    """A paired difference: ``+mean ± std [lo, hi]`` (interval of the seed-mean difference)."""
    if not comp:
        return ""
    lo, hi = comp["paired"][key]["ci95"]
    interval = "" if lo is None else f" [{lo:+.3f}, {hi:+.3f}]"
    return _signed(comp[key]) + interval


def _verdicts(comp: dict | None, name_a: str, name_b: str) -> str:
    """"B beats A" per statistic whose paired interval excludes 0, else "-"."""
    if not comp:
        return ""
    said = [f"{bootstrap.verdict(name_a, name_b, comp['paired'], key)} ({short})"
            for key, short in (("mean_class", "mean-class"), ("overall", "overall"))
            if comp["paired"][key]["excludes_zero"]]
    return "; ".join(said) or "no difference shown"


def _pairs_markdown(pairs: dict, cfgs: dict, n_cls: int, where: str) -> list[str]:
    rows = [(k, v) for k, v in pairs.items() if cfgs[v["a"]]["num_classes"] == n_cls]
    if not rows:
        return []
    several = len({cfgs[v["a"]]["model"] for _, v in rows}) > 1

    def name(label):
        c = cfgs[label]
        return f"{c['input']} ({c['model']})" if several else c["input"]

    lines = _table_head(
        f"Paired differences between inputs {where} ({n_cls} classes): B minus A, mean ± std "
        "over seeds [95 % interval of a bootstrap resampling frames, on the seed-mean "
        "accuracy]; a verdict only where the interval excludes 0:",
        ["B", "A", "Δ mean-class", "Δ overall", "verdict"])
    for _, v in rows:
        lines.append("| " + " | ".join([
            name(v["b"]), name(v["a"]), _signed_ci(v, "mean_class"), _signed_ci(v, "overall"),
            _verdicts(v, name(v["a"]), name(v["b"]))]) + " |")
    return lines


def _markdown(summary: dict) -> str:
    cfgs = summary["configs"]
    lines = [f"# Sweep summary: {summary['sweep']}", ""]
    sources = sorted({str(c["data"]["source"]) for c in cfgs.values()})
    roots = sorted({str(c["data"]["root"]) for c in cfgs.values()})
    lines += [
        f"Data: {', '.join(sources)} ({', '.join(roots)}). "
        "Mean ± sample standard deviation over seeds [95 % interval of a bootstrap resampling "
        "the test frames, of the seed-mean accuracy]; test split, best-validation checkpoint.",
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
            g = cfgs[c]
            lines.append(
                f"| {ROW_NAMES[kind]} | {_fmt_ci(g['mean_class'], g['ci95'], 'mean_class')} | "
                f"{_fmt_ci(g['overall'], g['ci95'], 'overall')} | {len(g['seeds'])} |"
            )
        mca, oa = PAPER_OURS[n_cls]
        lines.append(f"| *paper, Ours (4D), real KITTI* | *{mca:.3f}* | *{oa:.3f}* | |")
        majority = cfgs[rows[0][1]]["majority_class_share"]
        lines += ["", f"Majority-class share of the test objects: {fmt_accuracy(majority)}."]
        comp = summary["comparisons"].get(str(n_cls))
        if comp:
            lines += [
                f"Ours − PointNet, paired by seed ({len(comp['paired_seeds'])}): "
                f"mean-class {_signed_ci(comp, 'mean_class')}, overall "
                f"{_signed_ci(comp, 'overall')}: {_verdicts(comp, 'PointNet', 'Ours')}."
            ]
        methods = [ROW_NAMES[k] for k, _ in rows]
        lines += _table_head(
            f"Accuracy overall per KITTI occlusion level ({n_cls} classes):",
            ["level", "objects", *methods],
        )
        for lv, v in cfgs[rows[0][1]]["per_occlusion"].items():
            cells = [_fmt(cfgs[c]["per_occlusion"][lv]["overall"]) if lv in
                     cfgs[c]["per_occlusion"] else "n/a" for _, c in rows]
            lines.append(f"| {lv} | {v['n']} | " + " | ".join(cells) + " |")
        lines += _table_head(
            f"Per-class accuracy ({n_cls} classes):", ["class", "test objects", *methods]
        )
        for name in cfgs[rows[0][1]]["class_names"]:
            cells = [_fmt(cfgs[c]["per_class"][name]["acc"]) for _, c in rows]
            lines.append(
                f"| {name} | {cfgs[rows[0][1]]['per_class'][name]['n']} | "
                + " | ".join(cells) + " |"
            )
        lines += [
            "",
            f"Figures: `per_class_accuracy_{n_cls}.png` (Fig. {6 if n_cls == 7 else 10}), "
            f"`confusion_{n_cls}.png` (Fig. {7 if n_cls == 7 else 11}).",
            "",
        ]
    seven = next((cfgs[c] for k in ("raw", "occ") if (c := _find(cfgs, 7, k))), None)
    if seven:
        total = max(sum(v["n"] for v in seven["per_class"].values()), 1)
        lines += [
            "## Table 2: class shares of the test data (7 classes)",
            "",
            "| class | test objects | share | paper (KITTI test) |",
            "|---|---|---|---|",
        ]
        for name in seven["class_names"]:
            n = seven["per_class"][name]["n"]
            lines.append(f"| {name} | {n} | {n / total:.3f} | {PAPER_TEST_SHARES[name]:.3f} |")
        lines.append("")
    for n_cls, labels in summary.get("ablation", {}).items():
        lines += _ablation_markdown(summary, int(n_cls), labels)
        lines += [*_pairs_markdown(summary["pairs"], cfgs, int(n_cls), "on the test split"), ""]
    if "kitti_eval" in summary:
        for n_cls in (7, 5):
            lines += _kitti_markdown(summary, n_cls)
    return "\n".join(lines)


def _ablation_markdown(summary: dict, n_cls: int, labels: Sequence[str]) -> list[str]:
    """The ablation table of one class count: a row per input mode x model."""
    cfgs = summary["configs"]
    kitti = summary.get("kitti_eval", {}).get("configs", {})
    levels = sorted({lv for k in labels for lv in cfgs[k]["per_occlusion"]})
    counts = {lv: next(cfgs[k]["per_occlusion"][lv]["n"] for k in labels
                       if lv in cfgs[k]["per_occlusion"]) for lv in levels}
    columns = ["input", "model", "seeds", "mean-class", "overall", "Δ mean-class", "Δ overall",
               *(f"occl. {lv} (n={counts[lv]})" for lv in levels)]
    if kitti:
        columns += ["KITTI mean-class", "KITTI overall", "KITTI Δ mean-class"]
    lines = [
        f"## Ablation: input modes x models, {n_cls} classes",
        "",
        "Test split; mean ± sample standard deviation over seeds [95 % frame-bootstrap "
        "interval]. Δ: minus `raw` of the same model, paired by seed [paired interval]. "
        "`occl. L`: accuracy overall on the test objects of KITTI occlusion level L."
        + (" KITTI: on the real frames of the sim-to-real table below." if kitti else ""),
    ]
    lines += _table_head("", columns)[2:]
    for k in labels:
        c, comp = cfgs[k], cfgs[k].get("vs_raw")
        cells = [c["input"], c["model"], str(len(c["seeds"])),
                 _fmt_ci(c["mean_class"], c["ci95"], "mean_class"),
                 _fmt_ci(c["overall"], c["ci95"], "overall"),
                 _signed_ci(comp, "mean_class"), _signed_ci(comp, "overall")]
        cells += [_fmt(c["per_occlusion"][lv]["overall"]) if lv in c["per_occlusion"]
                  else "n/a" for lv in levels]
        if kitti:
            e = kitti.get(k)
            cells += ([_fmt_ci(e["mean_class"], e["ci95"], "mean_class"),
                       _fmt_ci(e["overall"], e["ci95"], "overall"),
                       _signed_ci(e["vs_raw"], "mean_class")]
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
    sources = sorted({_source_name(cfgs[k]["data"]) for k in labels})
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
        "seeds [95 % interval of a bootstrap resampling the frames, of the seed-mean accuracy]; "
        "Δ: minus `raw` of the same model, paired by seed [paired interval].",
    ]
    if str(Path(ev["root"]).resolve()) in trained_on:
        lines += ["", "Note: the runs were trained on this folder; these figures include "
                  "their training frames."]
    lines += _table_head("", ["input", "model", "seeds", "overall", "mean-class", "Δ overall",
                              "Δ mean-class", "vs raw"])[2:]
    for k in labels:
        e = ev["configs"][k]
        comp = e["vs_raw"]
        lines.append("| " + " | ".join([
            cfgs[k]["input"], cfgs[k]["model"], str(len(e["seeds"])),
            _fmt_ci(e["overall"], e["ci95"], "overall"),
            _fmt_ci(e["mean_class"], e["ci95"], "mean_class"), _signed_ci(comp, "overall"),
            _signed_ci(comp, "mean_class"), _verdicts(comp, "raw", cfgs[k]["input"])]) + " |")
    lines += _pairs_markdown(ev["pairs"], cfgs, n_cls, "on real KITTI")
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


def _source_name(data: dict) -> str:
    """A run's training data in words: its source, and the mixed-in roots with their share."""
    mix = data.get("mix")
    if not mix:
        return str(data["source"])
    tags = " + ".join(r["tag"] for r in mix["roots"])
    share = f", {mix['share']:.2f} of each batch" if mix.get("share") else ""
    return f"{data['source']} + {tags}{share}"


def _table_head(title: str, columns: Sequence[str]) -> list[str]:
    """Markdown lines: a blank line, the title, a blank line, a table header."""
    return ["", title, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]


def _signed(stat: dict) -> str:
    if stat["mean"] is None:
        return "n/a"
    return f"{stat['mean']:+.3f} ± {stat['std']:.3f}" if stat["n"] > 1 else f"{stat['mean']:+.3f}"


# ------------------------------------------------------------------ regimes (several sweeps)


def sweep_runs(folder: Path) -> list[Run]:
    """The finished runs of a sweep folder laid out by the axes (``<model>/<config>/seed<k>``)."""
    runs = []
    for workdir in sorted(Path(folder).glob("*/*/seed*")):
        if workdir.name[4:].isdigit():
            run = Run(workdir.parent.name, int(workdir.name[4:]), workdir,
                      workdir.parent.parent.name)
            if run.finished:
                runs.append(run)
    return runs


def regime_tables(regimes: dict[str, Path], eval_root, reference: str | None = None) -> str:
    """Markdown: every group of every regime (a sweep folder each, e.g. trained on synthetic
    scenes only / then fine-tuned / mixed) on ``eval_root`` (the cached evaluations), the
    paired differences between the inputs of each regime, and each regime minus ``reference``
    (default: the first) per group; intervals from the frame bootstrap."""
    evals: dict[str, dict[str, dict[int, dict]]] = {}
    for name, folder in regimes.items():
        for run in sweep_runs(folder):
            ev = load_eval(run, eval_root)
            if ev is not None:
                evals.setdefault(name, {}).setdefault(run.label, {})[run.seed] = ev
    if not evals:
        raise ValueError(f"no cached evaluation on {eval_root} in "
                         f"{', '.join(map(str, regimes.values()))}")
    reference = reference or next(iter(regimes))
    rank = {m: i for i, m in enumerate(INPUT_ORDER)}

    def key(label):
        model, config = label.split("/")
        return (model, rank.get(config.split("_", 1)[1], 99))

    first = next(iter(next(iter(evals.values())).values()))
    rec = first[min(first)]
    frames = len(set(rec["predictions"]["frame"]))
    lines = [f"Tested on {eval_root}: {rec['objects']} objects of {frames} frames. Mean ± std "
             "over seeds [95 % interval of a bootstrap resampling frames, of the seed-mean "
             "accuracy].", ""]
    lines += ["| regime | model | input | seeds | overall | mean-class | " +
              " | ".join(rec["classes"]) + " |", "|" + "---|" * (6 + len(rec["classes"]))]
    for name, groups in evals.items():
        for label in sorted(groups, key=key):
            g = aggregate(groups[label])
            model, config = label.split("/")
            lines.append("| " + " | ".join([
                name, model, config.split("_", 1)[1], str(len(g["seeds"])),
                _fmt_ci(g["overall"], g["ci95"], "overall"),
                _fmt_ci(g["mean_class"], g["ci95"], "mean_class"),
                *(_fmt(g["per_class"][c]["acc"]) if g["per_class"][c]["n"] else "-"
                  for c in rec["classes"])]) + " |")
    lines += ["", "Paired differences (B minus A, the same test objects; a verdict only "
              "where the 95 % paired interval excludes 0):", "",
              "| regime | B | A | Δ mean-class | Δ overall | verdict |",
              "|---|---|---|---|---|---|"]
    for name, groups in evals.items():
        labels = sorted(groups, key=key)
        for i, a in enumerate(labels):
            for b in labels[i + 1:]:
                if a.split("/")[0] != b.split("/")[0]:
                    continue
                comp = compare(groups[a], groups[b])
                na, nb = a.split("_", 1)[1], b.split("_", 1)[1]
                lines.append(f"| {name} | {b} | {a} | {_signed_ci(comp, 'mean_class')} | "
                             f"{_signed_ci(comp, 'overall')} | {_verdicts(comp, na, nb)} |")
    for name, groups in evals.items():
        if name == reference:
            continue
        for label in sorted(groups, key=key):
            if label in evals[reference]:
                comp = compare(evals[reference][label], groups[label])
                lines.append(f"| {name} − {reference} | {label} | {label} | "
                             f"{_signed_ci(comp, 'mean_class')} | {_signed_ci(comp, 'overall')} | "
                             f"{_verdicts(comp, reference, name)} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m occjax.sweep_summary --eval-kitti ROOT NAME=SWEEP_FOLDER ...``: the regime
    tables (:func:`regime_tables`) of several sweeps' cached evaluations on ROOT."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m occjax.sweep_summary",
                                     description=main.__doc__.split("\n")[0])
    parser.add_argument("regimes", nargs="+", metavar="NAME=SWEEP_FOLDER")
    parser.add_argument("--eval-kitti", required=True, metavar="ROOT")
    args = parser.parse_args(argv)
    regimes = {}
    for item in args.regimes:
        name, sep, folder = item.partition("=")
        if not sep or not Path(folder).is_dir():
            parser.error(f"{item!r}: expected NAME=SWEEP_FOLDER (an existing folder)")
        regimes[name] = Path(folder)
    print(regime_tables(regimes, Path(args.eval_kitti)))
    return 0


if __name__ == "__main__":
    from occjax import cli

    cli.run(cli.entry_point(main))
