"""The data of a run: find (or generate) it, split it by frames, preprocess it, make model inputs.

:func:`prepare_datasets` is what training calls: :func:`resolve_data` (real KITTI, or the
synthetic scenes generated once), :func:`make_splits` (frame-level train / val / test),
``occjax.preprocess.preprocess_frames`` per split (cached) and
``occjax.input_pipeline.model_inputs`` for ``config.input``. ``data.mix_roots`` adds KITTI
roots (each split on its own; the training set a ``MixedObjects`` with ``data.mix_share`` of
every batch from them), ``data.folds`` / ``data.fold`` make grouped cross-validation splits of
the KITTI roots (``occjax.folds``).

With several processes (``jax.distributed``) each preprocesses only its share of the frames:
see ``occjax.parallel``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import ml_collections
import numpy as np

from occjax import input_pipeline, preprocess
from occjax.data.boxes import BoxNoise
from occjax.data.objects import find_kitti_root, list_frames
from occjax.data.splits import read_split_files, split_frames, unused_split_files
from occjax.parallel import TrainShards, barrier_after, local_shards, num_data_shards
from occjax.settings import frame_settings, scene_settings

SPLITS = ("train", "val", "test")


class DataInfo(NamedTuple):
    """Which data a run uses: source 'kitti' or 'synthetic', its root, and how it was found."""

    source: str
    root: Path
    how: str


def settings_key(obj: Any) -> str:
    """16 hex digits of sha256 over a JSON-able object (sorted keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def resolve_data(
    data_config: ml_collections.ConfigDict, *, progress: bool = True, generate: bool = True
) -> DataInfo:
    """Finds real KITTI or generates (once) the synthetic scenes, per ``config.data.source``.

    'auto': KITTI if ``occjax.data.find_kitti_root(data.kitti_root)`` finds one, else synthetic;
    'kitti': KITTI or an error saying where it was looked for; 'synthetic': always synthetic,
    generated into ``<data.cache_dir>/synthetic/<settings key>/``. ``generate=False``: only the
    folder of the synthetic scenes (another process generates them).
    """
    source = data_config.source
    if source not in ("auto", "kitti", "synthetic"):
        raise ValueError(f"config.data.source must be auto, kitti or synthetic, got {source!r}")
    if source in ("auto", "kitti"):
        root = find_kitti_root(data_config.kitti_root or None)
        if root is not None:
            return DataInfo(
                "kitti", Path(root).resolve(), "data.kitti_root / $KITTI_ROOT / data/kitti"
            )
        if source == "kitti":
            raise FileNotFoundError(
                "config.data.source='kitti' but no KITTI root found: set --set "
                "data.kitti_root=PATH, $KITTI_ROOT, or put it at data/kitti"
            )
    from occjax import synthetic

    syn = data_config.synthetic
    scene = scene_settings(data_config)
    key = settings_key(
        {
            "generator_version": synthetic.GENERATOR_VERSION,
            "num_frames": int(syn.num_frames),
            "seed": int(syn.seed),
            "scene": dataclasses.asdict(scene),
        }
    )
    out = Path(data_config.cache_dir) / "synthetic" / key
    root = (
        synthetic.generate_dataset(
            out, int(syn.num_frames), int(syn.seed), config=scene, progress=progress
        )
        if generate
        else out
    )
    why = "no KITTI root found" if source == "auto" else "data.source='synthetic'"
    return DataInfo("synthetic", Path(root).resolve(), f"generated synthetic scenes ({why})")


def make_splits(root: Path, data_config: ml_collections.ConfigDict, *,
                cross_validate: bool = True, allow_empty: bool = False
                ) -> dict[str, tuple[str, ...]]:
    """Frame-level train / val / test splits of a KITTI root (labelled ``training`` frames).

    * ``ImageSets/{train,val,test}.txt`` all present: used as they are.
    * ``ImageSets/{train,val}.txt`` (the usual KITTI 3DOP split, and the synthetic scenes): val.txt
      is the test split (as in papers reporting on KITTI val) and a ``data.val_fraction`` share
      of train.txt's frames (``split_frames``, seed ``data.split_seed``) is held out for
      validation (checkpoint selection).
    * no split files: all frames -> test share ``data.test_fraction`` then validation share
      ``data.val_fraction`` of the rest, both with ``split_frames``.
    * ``data.folds`` K > 0: grouped cross-validation, fold ``data.fold``
      (``occjax.folds.fold_splits``; groups from ``data.group_file`` or by scan continuity):
      consecutive scans of one drive never straddle train, val and test (not with
      ``cross_validate`` False: the synthetic scenes keep their own split).
    ``data.max_{train,val,test}_frames`` (0 = all) then keep the first frames of each split.
    The splits are pairwise disjoint (a ValueError names a frame in two of them). An empty
    split is a ValueError, except with ``allow_empty`` under cross-validation (a mixed-in root
    with fewer groups than folds: it then only trains, or only validates, in that fold).
    """
    sets = Path(root) / "ImageSets"
    seed = int(data_config.split_seed)
    folds = int(data_config.get("folds", 0)) if cross_validate else 0
    if folds:  # grouped cross-validation: fold data.fold of data.folds (occjax.folds)
        from occjax import folds as folds_lib

        frames = list_frames(root)
        groups = folds_lib.frame_groups(root, frames, data_config.get("group_file", "") or None)
        splits = folds_lib.fold_splits(frames, groups, folds, int(data_config.get("fold", 0)),
                                       float(data_config.val_fraction), seed)
    elif all((sets / f"{n}.txt").is_file() for n in SPLITS):
        splits = read_split_files(sets, SPLITS, list_frames(root))
    elif (sets / "train.txt").is_file() and (sets / "val.txt").is_file():
        files = read_split_files(sets, ("train", "val"), list_frames(root))
        train, val = split_frames(files["train"], data_config.val_fraction, seed)
        splits = {"train": train, "val": val, "test": files["val"]}
    else:
        note = unused_split_files(sets)
        if note:
            print(note, file=sys.stderr, flush=True)
        rest, test = split_frames(list_frames(root), data_config.test_fraction, seed)
        train, val = split_frames(rest, data_config.val_fraction, seed + 1)
        splits = {"train": train, "val": val, "test": test}
    for name in SPLITS:
        cap = int(data_config[f"max_{name}_frames"])
        if cap > 0:
            splits[name] = tuple(splits[name][:cap])
        if not splits[name] and not (allow_empty and folds):
            raise ValueError(f"split {name!r} of {root} has no frames"
                             + (f" (fold {data_config.get('fold', 0)} of {folds})" if folds
                                else ""))
    for i, a in enumerate(SPLITS):
        for b in SPLITS[i + 1 :]:
            both = sorted(set(splits[a]) & set(splits[b]))
            if both:
                raise ValueError(
                    f"{len(both)} frames of {root} are in both the {a} and the {b} "
                    f"split, e.g. {both[0]}"
                )
    return splits


def data_box_noise(data_config: ml_collections.ConfigDict) -> tuple[BoxNoise, int] | None:
    """(BoxNoise, seed) of ``data.box_noise`` (every split's boxes perturbed before
    preprocessing), None where it is zero or absent (configs written without it)."""
    section = data_config.get("box_noise")
    if section is None:
        return None
    noise = BoxNoise(float(section.centre_m), float(section.size_frac), float(section.yaw_deg))
    return None if noise.is_zero else (noise, int(section.seed))


def overflow_note(arrays: dict[str, np.ndarray], name: str) -> tuple[dict, str | None]:
    """(record, warning or None) of the points the occlusion capacities could not hold."""
    overflow = np.asarray(arrays["overflow"])
    record = {"objects": int((overflow > 0).sum()), "points": int(overflow.sum())}
    if not overflow.any():
        return record, None
    return record, (
        f"warning: occlusion capacity overflow in {name}: {record['points']} "
        f"points (measured or occluded) dropped in {record['objects']} of "
        f"{overflow.size} objects (raise config.occlusion.max_* to keep them)"
    )


def prepare_datasets(
    config: ml_collections.ConfigDict,
    *,
    progress: bool = True,
    splits_to_load: tuple[str, ...] = SPLITS,
    num_shards: int | None = None,
    check_data: Callable[[dict], None] | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Finds or generates the data, splits it and preprocesses every split (cached).

    Returns ({'train', 'val', 'test'} -> Objects for ``config.input``, a record of the data
    used: source, root, how it was found, frames per split, cache folder, overflow). With
    ``num_shards`` S > 1 (default :func:`num_data_shards`) or several processes, 'train' is a
    :class:`TrainShards` of this process's shards only (see the module docstring); 'val' and
    'test' are whole on every process. Only process 0 prints; every process writes its own
    frames into the shared preprocessing cache (atomically). ``check_data`` is called with
    {source, root, frame_list (a fingerprint of every split's frame ids)} before any
    preprocessing; its error is raised in every process.
    """
    count, index = jax.process_count(), jax.process_index()
    log = print if progress and index == 0 else (lambda *a, **k: None)
    shards = num_data_shards(config) if num_shards is None else int(num_shards)
    # process 0 finds or generates the data; the others wait for it (and fail with its error)
    info = None
    with barrier_after("occjax.datasets.resolve_data"):
        if index == 0:
            info = resolve_data(config.data, progress=progress)
    if info is None:
        info = resolve_data(config.data, progress=False, generate=False)
    log(f"data: {info.source} at {info.root} ({info.how})")
    splits = make_splits(info.root, config.data, cross_validate=info.source == "kitti")
    data_id = {"source": info.source, "root": str(info.root), "frame_list": settings_key(splits)}
    mix = mix_roots(config.data)
    if mix:  # the mixed-in roots as they resolve from here (a relative path moves with the cwd)
        data_id["mix_roots"] = [str(r.resolve()) for r in mix]
    settings = frame_settings(config)
    mode = input_pipeline.input_mode(config.input)
    cache_dir = Path(config.data.cache_dir) / "preprocessed"
    box_noise = data_box_noise(config.data)
    show = progress and index == 0

    def load_root(root, frames, name: str, shard: tuple[int, int]) -> dict[str, np.ndarray]:
        return preprocess.preprocess_frames(
            root,
            frames,
            settings,
            cache_dir=cache_dir,
            num_classes=int(config.data.num_classes),
            person_sitting=config.data.person_sitting,
            shard=shard,
            progress=show,
            desc=f"preprocess {name}" + (f" shard {shard[0]}/{shard[1]}" if shard[1] > 1 else ""),
            box_noise=box_noise,
        )

    def load(name: str, shard: tuple[int, int]) -> dict[str, np.ndarray]:
        return load_root(info.root, splits[name], name, shard)

    def inputs(arrays: dict[str, np.ndarray]) -> input_pipeline.Objects:
        return input_pipeline.model_inputs(
            arrays, mode, frame=config.data.frame, min_points=int(config.data.min_points)
        )

    sharded_train = shards > 1 or count > 1
    datasets: dict[str, Any] = {}
    loaded: dict[str, list[dict[str, np.ndarray]]] = {}
    # 1. this process's training shards; its share of the other splits' frames (into the cache);
    # an error in one process's share is raised in every process at the barrier
    with barrier_after("occjax.datasets.preprocess"):
        if check_data is not None:
            check_data(data_id)
        for name in splits_to_load:
            if name == "train" and sharded_train:
                mine = local_shards(shards)
                for s in mine:
                    if not splits[name][s::shards]:
                        raise ValueError(
                            f"data shard {s} of {shards} has no frames: the train split has only "
                            f"{len(splits[name])} frames"
                        )
                loaded[name] = [load(name, (s, shards)) for s in mine]
                datasets[name] = TrainShards(
                    shards, {s: inputs(a) for s, a in zip(mine, loaded[name], strict=True)}
                )
            elif count > 1 and splits[name][index::count]:
                load(name, (index, count))
    # 2. the whole validation and test splits on every process (read from the cache)
    for name in splits_to_load:
        if name not in datasets:
            loaded[name] = [load(name, (0, 1))]
            datasets[name] = inputs(loaded[name][0])
    sources = None
    if mix:
        if sharded_train:
            raise ValueError("data.mix_roots needs one data shard and one process (the mixed "
                             "training batches are drawn on one host)")
        datasets, sources = _add_mix_sources(datasets, mix, config, primary_tag=info.root.name,
                                             load_root=load_root, inputs=inputs, log=log)
    cache = preprocess.preprocess_frames.last_stats.get("folder")
    overflow_record = {}
    for name in splits_to_load:
        merged = {"overflow": np.concatenate([a["overflow"] for a in loaded[name]])}
        overflow_record[name], warning = overflow_note(merged, name)
        if warning:
            log(warning)
    record = {
        "source": info.source,
        "root": str(info.root),
        "how": info.how,
        "frames": {k: len(v) for k, v in splits.items()},
        "frame_list": data_id["frame_list"],
        **({"mix_roots": data_id["mix_roots"]} if mix else {}),
        "preprocess_cache": cache,
        "occlusion_overflow": overflow_record,
        "data_shards": shards,
        "processes": count,
        "mix": sources,
    }
    return {name: datasets[name] for name in splits_to_load}, record


def mix_roots(data_config: ml_collections.ConfigDict) -> list[Path]:
    """The KITTI roots of ``data.mix_roots`` (comma-separated; '' = none), each checked to
    hold labelled frames (FileNotFoundError naming the field and the folder)."""
    roots = [Path(r.strip()) for r in str(data_config.get("mix_roots", "")).split(",")
             if r.strip()]
    for root in roots:
        if not (root / "training" / "label_2").is_dir():
            raise FileNotFoundError(f"data.mix_roots: {root} has no training/label_2 folder "
                                    "(a KITTI object root with labelled frames)")
    if float(data_config.get("mix_share", 0.0)) > 0 and not roots:
        raise ValueError("data.mix_share > 0 needs data.mix_roots (the sources to mix in)")
    return roots


def tag_frames(objects: input_pipeline.Objects, tag: str) -> input_pipeline.Objects:
    """``objects`` with frame ids ``"<tag>:<frame id>"`` (frames of two roots never collide)."""
    return dataclasses.replace(objects, frame_ids=np.array(
        [f"{tag}:{f}" for f in objects.frame_ids]))


def _add_mix_sources(datasets, roots, config, *, primary_tag, load_root, inputs, log):
    """The splits with the frames of every mix root added (each root split by frames on its own,
    :func:`make_splits`); the training set a MixedObjects when ``data.mix_share`` > 0."""
    share = float(config.data.get("mix_share", 0.0))
    extra: dict[str, list] = {name: [] for name in datasets}
    record = []
    for root in roots:
        splits = make_splits(root, config.data, allow_empty=True)
        tag = root.resolve().name
        objects = {}
        for name in datasets:
            if splits[name]:  # a fold of a root with few groups can leave a split empty
                objs = tag_frames(inputs(load_root(root, splits[name], f"{tag} {name}", (0, 1))),
                                  tag)
                extra[name].append(objs)
            objects[name] = len(objs) if splits[name] else 0
        record.append({"root": str(root.resolve()), "tag": tag,
                       "frames": {k: len(v) for k, v in splits.items()},
                       "objects": objects})
        log(f"mixed in: {root} ({', '.join(f'{k} {len(v)}' for k, v in splits.items())} frames)")
    if share > 0 and "train" in extra and not extra["train"]:
        raise ValueError(f"data.mix_share={share}: the mixed-in roots have no training frames "
                         f"in this fold (data.fold={config.data.get('fold', 0)})")
    out = {}
    for name, objs in datasets.items():
        parts = (tag_frames(objs, primary_tag),
                 *((input_pipeline.concat_objects(extra[name]),) if extra[name] else ()))
        out[name] = (input_pipeline.MixedObjects(parts, (1.0 - share, share))
                     if name == "train" and share > 0 else input_pipeline.concat_objects(parts))
    return out, {"roots": record, "share": share}
