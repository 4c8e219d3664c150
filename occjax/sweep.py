"""`python -m occjax.sweep`: configs x seeds, resumable, and the paper's tables and figures.

Each run is ``python -m occjax.train`` in ``experiments/<sweep>/<config>/seed<k>/`` with
``seed=k``: a run with a ``results.json`` is finished and skipped, any other resumes from its
last checkpoint. Data and preprocessing are prepared once per config before the runs start (the
seeds share them; only initialisation, batch order, dropout and augmentation change with the
seed). Runs go ``--jobs`` at a time, each pinned to its own share of the CPU cores.

The summary (``summary.md``, ``summary.json`` and PNGs in the sweep folder) holds the paper's
Table 1 (7 classes) and Table 3 (5 classes) with both rows, PointNet (3D) and Ours (4D) -- mean
and spread over seeds -- Table 2 (class shares of the test data), accuracy per KITTI occlusion
level, per-class accuracy bars (Fig. 6 / 10) and the confusion matrices side by side (Fig. 7 / 11).

    python -m occjax.sweep                       # 4 configs x 3 seeds, CPU preset
    python -m occjax.sweep --preset small --seeds 0 --name smoke
    python -m occjax.sweep --summary-only        # rebuild the summary from finished runs
"""

from __future__ import annotations

import argparse
import dataclasses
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


@dataclasses.dataclass(frozen=True)
class Run:
    config: str  # e.g. "kitti7_occ"
    seed: int
    workdir: Path

    @property
    def finished(self) -> bool:
        return (self.workdir / "results.json").is_file()


def plan_runs(root: Path, configs: Sequence[str], seeds: Sequence[int]) -> list[Run]:
    """One run per (config, seed), seeds innermost."""
    return [Run(c, s, root / c / f"seed{s}") for c in configs for s in seeds]


def _spec(config: str, preset: str) -> str:
    return f"{config}:{preset}" if preset else config


def prepare_data(configs: Sequence[str], preset: str, overrides: Sequence[str]) -> None:
    """Generates / finds the data and fills the preprocessing cache of each config, once."""
    from occjax import config as config_lib
    from occjax import datasets, train

    for name in configs:
        config = config_lib.load_config(_spec(name, preset), overrides)
        config_lib.validate_config(config)
        train.enable_compile_cache(config)
        print(f"[sweep] preparing data for {name}", flush=True)
        datasets.prepare_datasets(config, progress=True)


def _core_groups(jobs: int) -> list[set[int]]:
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if not cores or jobs <= 1:
        return [set(cores)] if cores else [set()]
    return [set(cores[i::jobs]) for i in range(jobs)]


def _command(run: Run, preset: str, overrides: Sequence[str]) -> list[str]:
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
    for item in overrides:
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
                f"[sweep] start {run.config} seed {run.seed} on cores {sorted(cores)} "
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
            print(f"[sweep] {status}: {run.config} seed {run.seed}", flush=True)
            if status != "done":
                failed.append(run)
    return failed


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
            out.setdefault(run.config, []).append(
                (run.seed, json.loads((run.workdir / "results.json").read_text()))
            )
    return out


def summarise(root: Path, runs: Sequence[Run]) -> dict:
    """Writes summary.json, summary.md and the figures under ``root``; returns the summary."""
    from occjax import plots

    results = _load_results(runs)
    summary: dict = {"sweep": str(root), "configs": {}, "comparisons": {}}
    for config, items in results.items():
        tests = [r["test"] for _, r in items]
        names = items[0][1]["class_names"]
        levels = sorted({lv for t in tests for lv in t.get("by_occlusion", {})})
        summary["configs"][config] = {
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
    for n_cls in (7, 5):
        raw, occ = f"kitti{n_cls}_raw", f"kitti{n_cls}_occ"
        if raw in results and occ in results:
            summary["comparisons"][str(n_cls)] = _compare(results[raw], results[occ])

    md = _markdown(summary)
    atomic_write_bytes(root / "summary.md", md.encode())
    atomic_write_json(root / "summary.json", summary)
    for n_cls in (7, 5):
        raw, occ = f"kitti{n_cls}_raw", f"kitti{n_cls}_occ"
        have = [c for c in (raw, occ) if c in summary["configs"]]
        if not have:
            continue
        names = summary["configs"][have[0]]["class_names"]
        kind = {raw: "raw", occ: "occ"}
        plots.plot_per_class_accuracy(
            {
                ROW_NAMES[kind[c]]: {
                    n: s["mean"] for n, s in summary["configs"][c]["per_class_accuracy"].items()
                }
                for c in have
            },
            names,
            root / f"per_class_accuracy_{n_cls}.png",
            title=f"per-class test accuracy, {n_cls} classes (mean over seeds)",
        )
        plots.plot_confusions(
            {ROW_NAMES[kind[c]]: np.array(summary["configs"][c]["confusion"]) for c in have},
            names,
            root / f"confusion_{n_cls}.png",
        )
    print(md)
    return summary


def _compare(raw_items: list[tuple[int, dict]], occ_items: list[tuple[int, dict]]) -> dict:
    """Ours (4D) minus PointNet (3D): unpaired means, and paired by seed where both ran."""
    raw, occ = dict(raw_items), dict(occ_items)
    paired = sorted(set(raw) & set(occ))
    out = {"paired_seeds": paired}
    for key in ("mean_class_accuracy", "overall_accuracy"):
        out[key] = _stats([occ[s]["test"][key] - raw[s]["test"][key] for s in paired])
    levels = sorted({lv for s in paired for lv in occ[s]["test"].get("by_occlusion", {})})
    out["by_occlusion_overall_accuracy"] = {
        lv: _stats(
            [
                _sub(
                    occ[s]["test"]["by_occlusion"][lv]["overall_accuracy"],
                    raw[s]["test"]["by_occlusion"][lv]["overall_accuracy"],
                )
                for s in paired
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
        rows = [(k, f"kitti{n_cls}_{k}") for k in ("raw", "occ") if f"kitti{n_cls}_{k}" in cfgs]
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
            cells = [_fmt(cfgs[c]["by_occlusion"][lv]["overall_accuracy"]) for _, c in rows]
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
    seven = next((cfgs[c] for c in ("kitti7_raw", "kitti7_occ") if c in cfgs), None)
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
    return "\n".join(lines)


def _table_head(title: str, columns: Sequence[str]) -> list[str]:
    """Markdown lines: a blank line, the title, a blank line, a table header."""
    return ["", title, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]


def _signed(stat: dict) -> str:
    if stat["mean"] is None:
        return "n/a"
    return f"{stat['mean']:+.3f} ± {stat['std']:.3f}" if stat["n"] > 1 else f"{stat['mean']:+.3f}"


# ---------------------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m occjax.sweep", description=__doc__.split("\n")[0]
    )
    parser.add_argument(
        "--name", default="sweep", help="folder under experiments/ (default: sweep)"
    )
    parser.add_argument("--root", default="experiments", help="parent folder of the sweep")
    parser.add_argument("--configs", nargs="+", default=list(DEFAULT_CONFIGS))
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
    parser.add_argument("--summary-only", action="store_true", help="only rebuild the summary")
    args = parser.parse_args(argv)

    root = Path(args.root) / args.name
    runs = plan_runs(root, args.configs, args.seeds)
    failed: list[Run] = []
    if not args.summary_only:
        # The record of what ran (--summary-only runs nothing and leaves it alone).
        atomic_write_json(
            root / "sweep.json",
            {
                "configs": args.configs,
                "seeds": args.seeds,
                "preset": args.preset,
                "overrides": args.overrides,
                "jobs": args.jobs,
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
            prepare_data(sorted({r.config for r in todo}), args.preset, args.overrides)
            t0 = time.perf_counter()
            failed = execute(runs, args.preset, args.overrides, args.jobs)
            print(f"[sweep] runs took {time.perf_counter() - t0:.0f} s", flush=True)
    summarise(root, runs)
    print(f"[sweep] summary: {root}/summary.md", flush=True)
    if failed:
        print(
            "[sweep] failed runs (see their train.log): "
            + ", ".join(f"{r.config}/seed{r.seed}" for r in failed),
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
