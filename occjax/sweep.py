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
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from occjax import cli as cli_lib
from occjax.files import atomic_write_json
from occjax.sweep_runs import (  # noqa: F401 (re-exported)
    Run,
    eval_name,
    eval_path,
    load_eval,
    results_problem,
)
from occjax.sweep_runs import run_fingerprint as _run_fingerprint
from occjax.sweep_summary import fmt_accuracy, summarise_sweep

DEFAULT_CONFIGS = ("kitti7_raw", "kitti7_occ", "kitti5_raw", "kitti5_occ")
DEFAULT_SEEDS = (0, 1, 2)
# The axes' defaults where some axis is given.
DEFAULT_INPUTS = ("raw", "occ")
DEFAULT_MODELS = ("pointnet",)
DEFAULT_CLASSES = (7, 5)
# config.data fields applied after the preprocessing cache (they do not change what is prepared)
_AFTER_CACHE = ("num_classes", "person_sitting", "min_points", "frame", "compile_cache")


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
    for run in pending:
        problem = results_problem(run.workdir / "results.json")
        if problem != "missing":
            print(f"[sweep] {run.workdir / 'results.json'} is damaged ({problem}): running "
                  f"{run.label} seed {run.seed} again (it resumes from its checkpoints)",
                  file=sys.stderr, flush=True)
    groups = _core_groups(max(1, min(jobs, len(pending) or 1)))
    free = list(range(len(groups)))
    active: list[tuple[subprocess.Popen, Run, int, object]] = []
    failed: list[Run] = []
    try:
        _run_pending(pending, active, failed, groups, free, preset, overrides)
    finally:  # interrupted (Ctrl-C, SIGTERM) or failed: the training children stop too
        _stop_children(active)
    return failed


def _stop_children(active: list) -> None:
    """Interrupts the running training processes (each keeps its finished epochs), waits for
    them (then kills those that do not end within a minute)."""
    for proc, _, _, _ in active:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    for proc, _, _, log in active:
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
    active.clear()


def _run_pending(pending, active, failed, groups, free, preset, overrides) -> None:
    while pending or active:
        while pending and free:
            run, slot = pending.pop(0), free.pop(0)
            run.workdir.mkdir(parents=True, exist_ok=True)
            log = open(run.workdir / "train.log", "a")  # noqa: SIM115 (closed when it ends)
            cores = groups[slot]
            env = dict(os.environ)
            env.setdefault("PYTHONUNBUFFERED", "1")
            env[cli_lib.END_WITH_PARENT] = str(os.getpid())  # the run stops if the sweep is killed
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


# ----------------------------------------------------------------------- real-KITTI evaluation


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
              f"{fmt_accuracy(summary['overall'])}, "
              f"mean-class {fmt_accuracy(summary['mean_class'])} "
              f"({summary['objects']} objects, {time.perf_counter() - t0:.0f} s)", flush=True)
    return failed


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
    """The sweep; errors and interrupts as ``occjax.cli`` says (:func:`cli`)."""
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
            prepare_data(todo, args.preset, args.overrides)
            t0 = time.perf_counter()
            failed = execute(runs, args.preset, args.overrides, args.jobs)
            print(f"[sweep] runs took {time.perf_counter() - t0:.0f} s", flush=True)
        if eval_root is not None:
            eval_failed = evaluate_runs(runs, eval_root)
    summarise_sweep(root, runs, eval_root)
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


def _interrupt(signum, frame):
    raise KeyboardInterrupt


@cli_lib.entry_point
def cli(argv: Sequence[str] | None = None) -> int:
    """``main`` with the errors a user can cause printed as one ``error: ...`` line (exit 1; 2
    for a bad config) instead of a traceback; SIGTERM and Ctrl-C stop the training children
    too and exit 130 (``occjax.cli``)."""
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        return main(argv)
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    cli_lib.run(cli)
