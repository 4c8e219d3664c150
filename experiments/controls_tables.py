"""The controls' tables from evaluate / box_size_baseline --json outputs (rows then summary).

    .venv/bin/python experiments/controls_tables.py experiments/controls/eval
Files: <model>_<root>_<exact|noisy>.jsonl. Intervals: occjax.bootstrap (frames resampled, 2000
resamples, seed 0). Objects: those in the metrics of every compared file (same (frame, index)).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from occjax import bootstrap

MODELS = [("boxsize_exact", "box size only (l, w, h)"), ("syn_raw", "PointNet raw"),
          ("syn_box_fill", "PointNet box_fill"), ("syn_occ", "PointNet occ"),
          ("boxsize_noise", "box size only, trained with box noise"),
          ("synnoise_box_fill", "PointNet box_fill, trained with box noise"),
          ("synnoise_occ", "PointNet occ, trained with box noise")]


# exact: the labelled boxes; noisy / noisy1: boxes perturbed 0.2 m / 10 % / 5 deg, noise seed 0 / 1
CONDS = ("exact", "noisy", "noisy1")


def load(path: Path):
    lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    rows, summary = lines[:-1], lines[-1]
    return {(r["frame"], r["index"]): r for r in rows if r["in_metrics"]}, summary


def f3(x):
    return "-" if x is None else f"{x:.3f}"


def ci(lo_hi):
    return f"[{f3(lo_hi[0])}, {f3(lo_hi[1])}]"


def main(folder):
    folder = Path(folder)
    for root in ("kitti", "kitti_seq"):
        runs = {}
        for m, _ in MODELS:
            for cond in CONDS:
                p = folder / f"{m}_{root}_{cond}.jsonl"
                if p.is_file():
                    runs[m, cond] = load(p)
        if not runs:
            continue
        names = next(iter(runs.values()))[1]["classes"]
        # objects in the metrics of every file (a perturbed box may hold no point)
        keys = sorted(set.intersection(*(set(r[0]) for r in runs.values())))
        truth = np.array([names.index(runs[next(iter(runs))][0][k]["truth"]) for k in keys])
        frames = np.array([k[0] for k in keys])
        present = [c for c in range(len(names)) if (truth == c).any()]
        counts = ", ".join(f"{names[c]} {(truth == c).sum()}" for c in present)
        print(f"\n### real ../shared/{root}: {len(keys)} objects of {len(set(frames))} frames "
              f"({counts})\n")
        print("| model | boxes | overall [95 % CI] | mean-class [95 % CI] | "
              + " | ".join(names[c] for c in present) + " |")
        print("|---|---|---|---|" + "---|" * len(present))
        correct = {}
        for m, label in MODELS:
            for cond in CONDS:
                if (m, cond) not in runs:
                    continue
                rows = runs[m, cond][0]
                ok = np.array([rows[k]["predicted"] == rows[k]["truth"] for k in keys], float)
                correct[m, cond] = ok
                c = bootstrap.accuracy_ci95(ok, truth, frames, len(names))
                acc = [ok[truth == cl].mean() if (truth == cl).any() else np.nan
                       for cl in range(len(names))]
                mc = np.mean([acc[cl] for cl in present])
                print(f"| {label} | {cond} | {f3(ok.mean())} {ci(c['overall'])} | {f3(mc)} "
                      f"{ci(c['mean_class'])} | " + " | ".join(f"{acc[cl]:.2f}" for cl in present)
                      + " |")
        for m, label in MODELS:  # noisy boxes, both draws: the share of draws right
            if (m, "noisy") in correct and (m, "noisy1") in correct:
                ok = (correct[m, "noisy"] + correct[m, "noisy1"]) / 2
                correct[m, "pooled"] = ok
                c = bootstrap.accuracy_ci95(ok, truth, frames, len(names))
                acc = [ok[truth == cl].mean() if (truth == cl).any() else np.nan
                       for cl in range(len(names))]
                mc = np.mean([acc[cl] for cl in present])
                print(f"| {label} | noisy, draws 0+1 | {f3(ok.mean())} {ci(c['overall'])} | "
                      f"{f3(mc)} {ci(c['mean_class'])} | "
                      + " | ".join(f"{acc[cl]:.2f}" for cl in present) + " |")
        print("\nPaired differences (same objects, frame bootstrap; B minus A):\n")
        print("| A | B | overall diff [95 % CI] | mean-class diff [95 % CI] "
              "| verdict (mean-class) |")
        print("|---|---|---|---|---|")
        pairs = [((m, "exact"), (m, c)) for m, _ in MODELS for c in ("noisy", "noisy1", "pooled")]
        base = "boxsize_exact"
        for cond in ("exact", "pooled"):
            pairs += [((base, cond), (m, cond)) for m, _ in MODELS[1:4]]
            pairs += [(("syn_raw", cond), ("syn_box_fill", cond)),
                      (("syn_raw", cond), ("syn_occ", cond)),
                      (("syn_box_fill", cond), ("syn_occ", cond))]
        for cond in ("exact", "pooled"):
            pairs += [(("syn_box_fill", cond), ("synnoise_box_fill", cond)),
                      (("syn_occ", cond), ("synnoise_occ", cond)),
                      (("boxsize_exact", cond), ("boxsize_noise", cond))]
        label = dict(MODELS)
        for a, b in pairs:
            if a not in correct or b not in correct:
                continue
            d = bootstrap.paired_difference_ci95(correct[a], correct[b], truth, frames,
                                                 len(names))
            na, nb = f"{label[a[0]]} ({a[1]})", f"{label[b[0]]} ({b[1]})"
            print(f"| {na} | {nb} | {d['overall']['diff']:+.3f} {ci(d['overall']['ci95'])} | "
                  f"{d['mean_class']['diff']:+.3f} {ci(d['mean_class']['ci95'])} | "
                  f"{bootstrap.verdict(na, nb, d)} |")


if __name__ == "__main__":
    main(sys.argv[1])
