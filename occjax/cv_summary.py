"""Tables of several training regimes on every real object of one or more KITTI roots, with
intervals of a bootstrap that resamples groups of frames (e.g. drives), not frames.

``python -m occjax.cv_summary NAME=FOLDER [NAME=FOLDER ...] --roots ROOT [ROOT ...]
[--group-file FILE] [--reference NAME] [--out FILE.md] [--json FILE.json]``

A regime is a folder of runs laid out by the sweep's axes (``<model>/<config>/seed<k>/``):

* **cross-validation**: a folder of ``fold<f>/`` sweeps (one per fold, ``data.folds`` /
  ``data.fold`` in each run's config.json). Per model, input and seed, the real objects of the
  folds' test records (results.json ``test``; frame ids tagged ``<root folder name>:<id>``, or
  untagged for the run's own KITTI root) are pooled into one metrics record
  (``occjax.metrics.pool_records``). A seed counts once every fold of it is finished; an object
  in two folds, or a frame of one fold in another fold's test record, is an error naming both.
* **plain sweep**: a sweep folder whose runs were evaluated on each root (``--eval-kitti ROOT``,
  the cached ``eval_<root>-<hash>.json``; ``occjax.sweep_runs.load_eval``). Per model, input
  and seed, the evaluations on the roots are joined into one record.

Object keys are normalised to (``<root folder name>:<frame id>``, index in the frame), so that
the regimes pair object by object. The real objects of the roots are those of every record of
every regime together; each counted seed of each regime must hold every one of them exactly
once (else an error naming the fold or the evaluation file).

The tables (markdown): (1) per regime, model and input over all real objects: seeds, overall
and mean-class accuracy (mean ± sample std over seeds [95 % interval]), per-class accuracy;
(2) the same per root; (3) paired differences (B minus A on the same objects): every pair of
inputs of a regime and model, and every regime minus the reference regime (default: the
first) per model and input. "A beats B" only where the paired 95 % interval excludes 0.

Intervals: ``occjax.sweep_summary.aggregate`` / ``compare`` (the seed-mean accuracy,
``occjax.bootstrap``'s percentile intervals, 2000 resamples, seed 0) with the groups of
``--group-file`` (``<frame id> <group>`` lines, ``occjax.folds.read_group_file``) as the
resampled units; without a group file, frames. Where some roots have a group per frame (e.g.
``../shared/kitti``, 20 independent frames) and others do not, the paired table also gives the
interval on those roots alone.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from occjax import metrics
from occjax import sweep_summary as ss
from occjax.sweep_runs import Run, eval_path, load_eval

Key = tuple[str, int]  # (<root folder name>:<frame id>, index of the object in its frame)


# ------------------------------------------------------------------------------------ records


def root_tags(roots: Sequence) -> dict[str, Path]:
    """{folder name: root} of the KITTI roots (their tag in object keys); ValueError when one
    has no ``training/`` folder or two share a folder name."""
    tags: dict[str, Path] = {}
    for root in roots:
        path = Path(root)
        if not (path / "training").is_dir():
            raise FileNotFoundError(f"--roots {root}: no training/ folder (a KITTI object root)")
        tag = path.resolve().name
        if tag in tags:
            raise ValueError(f"--roots {tags[tag]} and {root} have the same folder name {tag!r} "
                             "(object keys are <folder name>:<frame id>)")
        tags[tag] = path
    return tags


def frame_key(frame: str, primary: str | None) -> str | None:
    """``<tag>:<id>`` of a record's frame id: tagged ids as they are, untagged ones with the
    ``primary`` tag (None: left out)."""
    frame = str(frame)
    if ":" in frame:
        return frame
    return None if primary is None else f"{primary}:{frame}"


def real_record(record: dict, tags: Mapping[str, Any], primary: str | None, where: str,
                data: Any = None) -> dict:
    """The metrics record (no intervals) of the objects of ``record`` on the roots ``tags``,
    frame ids normalised to ``<tag>:<id>`` (:func:`frame_key`); ValueError naming ``where``
    when it is not a metrics record."""
    p = metrics.read_record(record, where)["predictions"]
    rows = [(k, int(i), int(t), int(q))
            for f, i, t, q in zip(p["frame"], p["index"], p["truth"], p["predicted"], strict=True)
            if (k := frame_key(f, primary)) is not None and k.split(":", 1)[0] in tags]
    frames, index, truth, pred = (list(c) for c in zip(*rows, strict=True)) if rows else ([],) * 4
    return metrics.metrics_record(np.array(truth, np.int64), np.array(pred, np.int64),
                                  record["classes"], np.array(frames, dtype=str),
                                  np.array(index, np.int64), data=data, ci=False)


def subset(record: dict, tags: Sequence[str]) -> dict:
    """The record of the objects of the roots ``tags`` only (keys already normalised)."""
    return real_record(record, set(tags), None, "record", data=record.get("data"))


def objects_of(record: dict) -> set[Key]:
    return set(metrics.record_objects(record))


def _run_dirs(folder: Path) -> list[Run]:
    """Every run folder of a sweep by the axes (``<model>/<config>/seed<k>``), finished or not."""
    return [Run(w.parent.name, int(w.name[4:]), w, w.parent.parent.name)
            for w in sorted(Path(folder).glob("*/*/seed*")) if w.name[4:].isdigit() and w.is_dir()]


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: unreadable ({err})") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a JSON object expected")
    return data


def _describe(run: Run, results: dict) -> dict:
    return {**ss._describe(run.label, results), "class_names": list(results["class_names"])}


def _check_roots(results: dict, tags: Mapping[str, Path], where: Path) -> None:
    """ValueError when the run's frames of a root tag came from another folder than --roots."""
    data = results.get("data") or {}
    used = {Path(str(data["root"])).name: data["root"]} if data.get("root") else {}
    for entry in (data.get("mix") or {}).get("roots", []):
        used[entry["tag"]] = entry["root"]
    for tag, root in tags.items():
        if tag in used and Path(used[tag]).resolve() != root.resolve():
            raise ValueError(f"{where}: its frames tagged {tag!r} come from {used[tag]}, not "
                             f"from --roots {root}")


class Regime:
    """One regime's records: ``records`` {label: {seed: metrics record of the real objects}},
    ``info`` {label: model, input, ...}, ``missing`` (what was left out, in words),
    ``origin`` {label: {seed: {key: where it came from}}} (fold / evaluation file), ``kind``
    ('cross-validation' / 'sweep'), ``folds`` (K, 0 for a sweep) and ``fold_of_frame``."""

    def __init__(self, name: str, folder: Path, kind: str):
        self.name, self.folder, self.kind = name, Path(folder), kind
        self.records: dict[str, dict[int, dict]] = {}
        self.info: dict[str, dict] = {}
        self.missing: list[str] = []
        self.origin: dict[str, dict[int, dict[Key, str]]] = {}
        self.folds = 0
        self.fold_of_frame: dict[str, tuple[int, str]] = {}  # frame key -> (fold, where seen)


def fold_folders(folder: Path) -> dict[int, Path]:
    return {int(d.name[4:]): d for d in sorted(Path(folder).glob("fold*"))
            if d.is_dir() and d.name[4:].isdigit()}


def load_sweep(name: str, folder: Path, tags: Mapping[str, Path]) -> Regime:
    """A plain sweep: per run, its cached evaluations on every root joined into one record."""
    reg = Regime(name, folder, "sweep")
    runs = _run_dirs(folder)
    if not runs:
        raise ValueError(f"{folder}: no run folders (<model>/<config>/seed<k>/) in it")
    for run in runs:
        if not run.finished:
            reg.missing.append(f"{run.label} seed {run.seed}: not finished")
            continue
        parts, origin = [], {}
        for tag, root in tags.items():
            ev = load_eval(run, root)
            path = eval_path(run, root)
            if ev is None:
                reg.missing.append(f"{run.label} seed {run.seed}: no current evaluation on "
                                   f"{root} ({path.name})")
                break
            part = real_record(ev, {tag: root}, tag, str(path))
            origin.update({k: str(path) for k in objects_of(part)})
            parts.append(part)
        else:
            results = _read_json(run.workdir / "results.json")
            reg.info.setdefault(run.label, _describe(run, results))
            reg.records.setdefault(run.label, {})[run.seed] = metrics.pool_records(parts)
            reg.origin.setdefault(run.label, {})[run.seed] = origin
    return reg


def load_cross_validation(name: str, folder: Path, tags: Mapping[str, Path]) -> Regime:
    """A cross-validation: per model, input and seed, the real objects of every fold's test
    record pooled (module docstring)."""
    reg = Regime(name, folder, "cross-validation")
    folds = fold_folders(folder)
    found: dict[tuple[str, int], dict[int, tuple[dict, str]]] = {}
    ks: dict[int, Path] = {}
    for f, fold_dir in folds.items():
        for run in _run_dirs(fold_dir):
            if not run.finished:
                continue
            config_path = run.workdir / "config.json"
            if not config_path.is_file():
                raise FileNotFoundError(f"{config_path}: missing (the run's data.folds and "
                                        "data.fold are read there)")
            data = _read_json(config_path).get("data") or {}
            k, fold = int(data.get("folds", 0) or 0), int(data.get("fold", -1))
            if k < 2 or fold != f:
                raise ValueError(f"{config_path}: data.folds={k}, data.fold={fold}, but it is "
                                 f"in {fold_dir.name}/ (a cross-validation run of fold {f})")
            ks.setdefault(k, config_path)
            if len(ks) > 1:
                (k1, p1), (k2, p2) = list(ks.items())[:2]
                raise ValueError(f"{p1} has data.folds={k1} but {p2} data.folds={k2}")
            path = run.workdir / "results.json"
            results = _read_json(path)
            _check_roots(results, tags, path)
            primary = Path(str((results.get("data") or {}).get("root", ""))).name or None
            rec = real_record(results.get("test"), tags, primary, f"{path} test")
            reg.info.setdefault(run.label, _describe(run, results))
            found.setdefault((run.label, run.seed), {})[f] = (rec, f"{fold_dir.name}/"
                                                          f"{run.label}/seed{run.seed}")
    if not found:
        reg.missing.append("no finished run in its fold<k>/ sweeps")
        return reg
    reg.folds = next(iter(ks))
    absent = [f for f in range(reg.folds) if f not in folds]
    if absent:
        reg.missing.append(f"folds {', '.join(map(str, absent))}: no fold<k>/ folder")
    for (label, seed), by_fold in sorted(found.items()):
        for f, (rec, where) in by_fold.items():
            for key in {k[0] for k in objects_of(rec)}:
                seen = reg.fold_of_frame.setdefault(key, (f, where))
                if seen[0] != f:
                    raise ValueError(f"{folder}: frame {key} is in the test record of fold "
                                     f"{seen[0]} ({seen[1]}) and of fold {f} ({where})")
        lacking = [f for f in range(reg.folds) if f not in by_fold]
        if lacking:
            reg.missing.append(f"{label} seed {seed}: fold{'s' * (len(lacking) > 1)} "
                               f"{', '.join(map(str, lacking))} not finished")
            continue
        origin: dict[Key, str] = {}
        for f in range(reg.folds):
            rec, where = by_fold[f]
            for key in objects_of(rec):
                if key in origin:  # (a frame in two folds is caught above; kept as a guard)
                    raise ValueError(f"{folder}: object {key} is in the test records of "
                                     f"{origin[key]} and {where}")
                origin[key] = where
        reg.records.setdefault(label, {})[seed] = metrics.pool_records(
            [by_fold[f][0] for f in range(reg.folds)])
        reg.origin.setdefault(label, {})[seed] = origin
    reg.info = {k: v for k, v in reg.info.items() if k in reg.records}
    return reg


def load_regime(name: str, folder, tags: Mapping[str, Path]) -> Regime:
    """A cross-validation (``fold<k>/`` sub-sweeps) or a plain sweep folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder (regime {name})")
    return (load_cross_validation if fold_folders(folder) else load_sweep)(name, folder, tags)


def _nothing(reg: Regime) -> str:
    """Why a regime has no record, in words."""
    what = ("seed with every fold finished" if reg.kind == "cross-validation"
            else "finished run evaluated on every root")
    return f"no {what} yet (e.g. {reg.missing[0]})" if reg.missing else f"no {what}"


def check_coverage(regimes: Sequence[Regime]) -> dict[Key, int]:
    """The real objects of the roots (every record of every regime together) -> true class;
    ValueError naming the fold / evaluation file where a counted seed lacks one of them or two
    records disagree on an object's class."""
    truth: dict[Key, tuple[int, str]] = {}
    for reg in regimes:
        for label, seeds in reg.records.items():
            for seed, rec in seeds.items():
                for key, (t, _) in metrics.record_objects(rec).items():
                    seen = truth.setdefault(key, (t, f"{reg.folder} {label} seed {seed}"))
                    if seen[0] != t:
                        raise ValueError(f"object {key} has class {seen[0]} in {seen[1]} but "
                                         f"{t} in {reg.folder} {label} seed {seed}")
    for reg in regimes:
        for label, seeds in reg.records.items():
            for seed, rec in seeds.items():
                lacking = sorted(set(truth) - objects_of(rec))
                if not lacking:
                    continue
                key = lacking[0]
                head = (f"{reg.folder}: {label} seed {seed} lacks {len(lacking)} of the "
                        f"{len(truth)} real objects, e.g. {key}")
                if reg.kind == "sweep":
                    root = key[0].split(":", 1)[0]
                    files = {v for k, v in reg.origin[label][seed].items()
                             if k[0].startswith(root + ":")}
                    raise ValueError(f"{head}: not in its evaluation {', '.join(sorted(files))}")
                fold = reg.fold_of_frame.get(key[0])
                if fold is None:
                    raise ValueError(f"{head}: its frame is in no fold's test record")
                where = f"{reg.folder}/fold{fold[0]}/{label}/seed{seed}"
                raise ValueError(f"{head}: not in the test record of fold {fold[0]} ({where}), "
                                 f"which holds its frame")
    return {k: v[0] for k, v in truth.items()}


def object_groups(frames: Sequence[str], group_file=None) -> dict[str, str] | None:
    """{frame key: group} from a group file (plain frame ids; the roots' ids must then be
    distinct), None without one (frames are resampled)."""
    if not group_file:
        return None
    from occjax.folds import read_group_file

    by_id = read_group_file(group_file)
    out, roots_of = {}, {}
    for key in sorted(frames):
        tag, fid = key.split(":", 1)
        if fid in roots_of and roots_of[fid] != tag:
            raise ValueError(f"{group_file}: frame id {fid} is in {roots_of[fid]} and in {tag}; "
                             "a group file of plain frame ids cannot tell them apart")
        roots_of[fid] = tag
        if fid not in by_id:
            raise ValueError(f"{group_file}: no group for frame {fid} of {tag}")
        out[key] = by_id[fid]
    return out


# ------------------------------------------------------------------------------------ summary


def summarise(regimes: Mapping[str, Any], roots: Sequence, group_file=None,
              reference: str | None = None) -> dict:
    """Everything the tables show (JSON-ready): roots, groups, per regime / model / input the
    aggregates over all roots and per root and each seed's one metrics record of every real
    object ("records"), the paired differences."""
    tags = root_tags(roots)
    regs = [load_regime(name, folder, tags) for name, folder in regimes.items()]
    reference = reference or regs[0].name
    by_name = {r.name: r for r in regs}
    if reference not in by_name:
        raise ValueError(f"--reference {reference}: not one of the regimes "
                         f"({', '.join(by_name)})")
    if not any(r.records for r in regs):
        raise ValueError("; ".join(f"{r.folder}: {_nothing(r)}" for r in regs))
    truth = check_coverage(regs)
    if not truth:
        raise ValueError(f"no real object of {', '.join(map(str, tags.values()))} in the "
                         "records of " + ", ".join(str(r.folder) for r in regs))
    frames = sorted({k[0] for k in truth})
    groups = object_groups(frames, group_file)
    unit_of = groups or {f: f for f in frames}
    root_info = {}
    for tag, root in tags.items():
        fr = [f for f in frames if f.startswith(tag + ":")]
        units = {unit_of[f] for f in fr}
        root_info[tag] = {"root": str(root),
                          "objects": sum(k[0].startswith(tag + ":") for k in truth),
                          "frames": len(fr), "groups": len(units),
                          "independent": len(units) == len(fr)}
    alone = [t for t, v in root_info.items() if v["independent"] and v["frames"]]
    if groups is None or len(alone) in (0, len(tags)):
        alone = []
    out: dict = {"roots": root_info, "group_file": None if group_file is None else str(group_file),
                 "unit": "frame" if groups is None else "group",
                 "groups": len(set(unit_of.values())), "objects": len(truth),
                 "alone": alone, "reference": reference, "regimes": {}, "pairs": []}
    for reg in regs:
        entry = {"folder": str(reg.folder), "kind": reg.kind, "folds": reg.folds,
                 "missing": reg.missing, "groups": {},
                 "empty": None if reg.records else _nothing(reg)}
        for label, seeds in reg.records.items():
            entry["groups"][label] = {
                **reg.info[label],
                "all": ss.aggregate(seeds, groups),
                "per_root": {t: ss.aggregate({s: subset(r, [t]) for s, r in seeds.items()},
                                             groups)
                             for t in tags if root_info[t]["objects"]},
                # the one record of each seed (its frame-bootstrap ci95 left out: see "all")
                "records": {str(s): {**r, "ci95": None} for s, r in sorted(seeds.items())},
            }
        out["regimes"][reg.name] = entry

    def pair(kind, reg_a, reg_b, la, lb):
        a, b = by_name[reg_a].records[la], by_name[reg_b].records[lb]
        row = {"kind": kind, "regime_a": reg_a, "regime_b": reg_b, "a": la, "b": lb,
               "all": ss.compare(a, b, groups)}
        if alone:
            row["alone"] = ss.compare({s: subset(r, alone) for s, r in a.items()},
                                      {s: subset(r, alone) for s, r in b.items()}, groups)
        out["pairs"].append(row)

    for reg in regs:
        for labels in _sections(reg.info).values():
            for i, la in enumerate(labels):
                for lb in labels[i + 1:]:
                    if reg.info[la]["model"] == reg.info[lb]["model"]:
                        pair("inputs", reg.name, reg.name, la, lb)
    ref = by_name[reference]
    for reg in regs:
        if reg.name != reference:
            for label in _ordered(reg.info):
                if label in ref.records and (ref.info[label]["class_names"]
                                             == reg.info[label]["class_names"]):
                    pair("regimes", reference, reg.name, label, label)
    return metrics.nan_to_none(out)


def _ordered(info: Mapping[str, dict]) -> list[str]:
    """Labels by class count, then model (first seen), then the ablation's input order."""
    return [k for n in sorted({c["num_classes"] for c in info.values()}, reverse=True)
            for k in ss._ordered(info, n)]


def _sections(info: Mapping[str, dict]) -> dict[tuple, list[str]]:
    """{class names: labels in order}: the groups that share one table."""
    out: dict[tuple, list[str]] = {}
    for label in _ordered(info):
        out.setdefault(tuple(info[label]["class_names"]), []).append(label)
    return out


# ----------------------------------------------------------------------------------- markdown


def _units(summary: dict, tags: Sequence[str] | None = None) -> str:
    """``22 groups (20 of kitti, 2 of kitti_seq)`` / ``80 frames``."""
    roots = summary["roots"]
    tags = [t for t in (tags or roots) if roots[t]["objects"]]
    word = "groups" if summary["unit"] == "group" else "frames"
    total = sum(roots[t][word] for t in tags)
    if len(tags) == 1:
        return f"{total} {word}"
    return f"{total} {word} ({', '.join(f'{roots[t][word]} of {t}' for t in tags)})"


def _resampling(summary: dict) -> str:
    if summary["unit"] == "frame":
        return (f"a bootstrap resampling the {_units(summary)} (2000 resamples, seed 0; no "
                "group file: each frame its own unit)")
    return (f"a bootstrap resampling the {_units(summary)} of {summary['group_file']} (2000 "
            "resamples, seed 0; a drawn group brings every object of its frames)")


def markdown(summary: dict) -> str:
    """The three tables of :func:`summarise`'s record."""
    roots, regimes = summary["roots"], summary["regimes"]
    lines = ["# Real objects: " + ", ".join(regimes), ""]
    lines.append("Tested on " + "; ".join(
        f"{t} ({v['root']}): {v['objects']} objects of {v['frames']} frames" +
        (f", {v['groups']} groups" if summary["unit"] == "group" else "")
        for t, v in roots.items()) + ". Every regime is tested on every one of these "
        "objects, once per seed:")
    lines.append("")
    for name, r in regimes.items():
        how = (f"{r['folds']}-fold cross-validation, the folds' test objects pooled"
               if r["kind"] == "cross-validation"
               else "a sweep, its evaluations on each root joined")
        if r["empty"]:
            lines.append(f"* {name} ({r['folder']}): not in the tables, {r['empty']}.")
            continue
        lines.append(f"* {name} ({r['folder']}): {how}."
                     + (f" Left out: {'; '.join(r['missing'])}." if r["missing"] else ""))
    lines += ["", "Mean ± sample standard deviation over seeds [95 % interval of "
              f"{_resampling(summary)}, of the seed-mean accuracy]. " + (
                  "Consecutive scans of one drive are not independent, so the groups, not the "
                  "frames, are resampled; with few groups the intervals are wide."
                  if summary["unit"] == "group" else
                  "Consecutive scans of one drive are not independent: where a root holds "
                  "drives, give their groups (--group-file), else these intervals are too "
                  "narrow.")]
    for classes in _all_sections(summary):
        lines += _tables(summary, classes)
    return "\n".join(lines) + "\n"


def _all_sections(summary: dict) -> list[tuple]:
    seen: dict[tuple, None] = {}
    for r in summary["regimes"].values():
        for g in r["groups"].values():
            seen.setdefault(tuple(g["class_names"]), None)
    return list(seen)


def _rows(summary: dict, classes: tuple):
    for name, r in summary["regimes"].items():
        for label in _ordered(r["groups"]):
            g = r["groups"][label]
            if tuple(g["class_names"]) == classes:
                yield name, label, g


def _name(g: dict) -> str:
    return g["input"]


def _tables(summary: dict, classes: tuple) -> list[str]:
    roots = summary["roots"]
    rows = list(_rows(summary, classes))
    first = rows[0][2]["all"]
    counts = {c: first["per_class"][c]["n"] for c in classes}
    n = len(classes)
    lines = ss._table_head(
        f"## 1. All real objects: {first['objects']} objects, {_units(summary)}, {n} classes"
        "\n\nPer-class accuracy: mean over seeds (objects of the class in brackets).",
        ["regime", "model", "input", "seeds", "overall", "mean-class",
         *(f"{c} ({counts[c]})" for c in classes)])
    for name, _, g in rows:
        a = g["all"]
        lines.append("| " + " | ".join([
            name, g["model"], _name(g), str(len(a["seeds"])),
            ss._fmt_ci(a["overall"], a["ci95"], "overall"),
            ss._fmt_ci(a["mean_class"], a["ci95"], "mean_class"),
            *(ss.fmt_accuracy(a["per_class"][c]["acc"]["mean"]) if counts[c] else "-"
              for c in classes)]) + " |")
    tags = [t for t in roots if roots[t]["objects"]]
    lines += ss._table_head(
        f"## 2. Per root ({n} classes)\n\n" + "; ".join(
            f"{t}: {roots[t]['objects']} objects in {_units(summary, [t])}" for t in tags)
        + ". Mean ± std over seeds [95 % interval, the same bootstrap on that root's units].",
        ["regime", "model", "input", "seeds",
         *(f"{t} {s}" for t in tags for s in ("overall", "mean-class"))])
    for name, _, g in rows:
        cells = []
        for t in tags:
            a = g["per_root"].get(t)
            cells += ([ss._fmt_ci(a["overall"], a["ci95"], "overall"),
                       ss._fmt_ci(a["mean_class"], a["ci95"], "mean_class")]
                      if a else ["n/a", "n/a"])
        lines.append("| " + " | ".join([name, g["model"], _name(g),
                                        str(len(g["all"]["seeds"])), *cells]) + " |")
    alone = summary["alone"]
    columns = ["regime", "model", "B", "A", "Δ mean-class", "Δ overall", "verdict"]
    note = ""
    if alone:
        where = ", ".join(alone)
        columns += [f"Δ mean-class, {where} alone", f"Δ overall, {where} alone",
                    f"verdict, {where} alone"]
        note = (f" The last three columns: the same on {where} alone "
                f"({_units(summary, alone)}, each frame its own group: every resampled "
                "unit is independent).")
    lines += ss._table_head(
        f"## 3. Paired differences ({n} classes)\n\nB minus A on the same objects: mean ± std "
        "over the seeds both have [95 % interval of the difference of the seed-mean "
        f"accuracies, {_resampling(summary)}]; a verdict only where that interval excludes "
        f"0.{note}", columns)
    infos = {(name, label): g for name, label, g in rows}
    for p in summary["pairs"]:
        ga, gb = infos.get((p["regime_a"], p["a"])), infos.get((p["regime_b"], p["b"]))
        if ga is None or gb is None:
            continue
        if p["kind"] == "inputs":
            regime, na, nb = p["regime_a"], _name(ga), _name(gb)
            cells = [regime, ga["model"], nb, na]
        else:
            na, nb = p["regime_a"], p["regime_b"]
            cells = [f"{nb} − {na}", ga["model"], f"{_name(gb)} ({nb})", f"{_name(ga)} ({na})"]
        for scope in ("all", "alone") if alone else ("all",):
            comp = p[scope]
            cells += [ss._signed_ci(comp, "mean_class"), ss._signed_ci(comp, "overall"),
                      ss._verdicts(comp, na, nb)]
        lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


# ---------------------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m occjax.cv_summary NAME=FOLDER ... --roots ROOT ...``: the tables of several
    training regimes (cross-validations and sweeps) on every real object of the roots."""
    import argparse

    from occjax.cli import UsageError
    from occjax.files import atomic_write_bytes, atomic_write_json

    parser = argparse.ArgumentParser(prog="python -m occjax.cv_summary",
                                     description=main.__doc__.split("\n")[0])
    parser.add_argument("regimes", nargs="+", metavar="NAME=FOLDER",
                        help="a cross-validation (fold<k>/ sweeps) or a sweep evaluated on "
                             "the roots; the first is the reference unless --reference")
    parser.add_argument("--roots", nargs="+", required=True, metavar="ROOT",
                        help="the KITTI roots whose real objects are tabled")
    parser.add_argument("--group-file", metavar="FILE",
                        help="'<frame id> <group>' lines: the bootstrap resamples these groups "
                             "(default: frames)")
    parser.add_argument("--reference", metavar="NAME",
                        help="the regime every other is compared with (default: the first)")
    parser.add_argument("--out", metavar="FILE.md", help="also write the tables there")
    parser.add_argument("--json", metavar="FILE.json", help="write the figures there")
    args = parser.parse_args(argv)
    regimes: dict[str, Path] = {}
    for item in args.regimes:
        name, sep, folder = item.partition("=")
        if not sep or not name:
            raise UsageError(f"{item!r}: expected NAME=FOLDER")
        if name in regimes:
            raise UsageError(f"regime name {name!r} given twice")
        regimes[name] = Path(folder)
    if args.group_file and not Path(args.group_file).is_file():
        raise FileNotFoundError(f"--group-file {args.group_file}: no such file")
    summary = summarise(regimes, args.roots, args.group_file, args.reference)
    md = markdown(summary)
    if args.out:
        atomic_write_bytes(Path(args.out), md.encode())
    if args.json:
        atomic_write_json(Path(args.json), summary)
    print(md, end="")
    return 0


if __name__ == "__main__":
    from occjax import cli

    cli.run(cli.entry_point(main))
