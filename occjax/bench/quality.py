"""How well the occlusion augmentation stands in for what the scene hides (synthetic scenes only).

``python -m occjax.bench quality [--frames N] [--root DIR] [--seed S] [--ground gp|plane|true]
[--json]``

A synthetic scene is known completely, so for every labelled object we have its *hidden surface*:
cast alone (nothing in front, the ground kept), the sensor would measure it at points that, in the
scene, something else hides (``groundtruth/<id>.npz`` ``hidden_points``, noise-free, one per lidar
ray). The augmentation (:func:`occjax.frame.occlude_frame` of the scan with the labelled boxes and
a ground model fitted to the scan: the per-frame path preprocessing runs) adds *occluded points*
(o = 1) inside each box. Two measures, per class and per KITTI occlusion level:

* recall of the hidden surface: the share of hidden points within one step ``s`` (the occlusion
  model's ``OcclusionConfig.step``) of some added occluded point of the object;
* precision: the share of added occluded points that lie inside the object's true solid (the union
  of its primitives) rather than in the empty rest of its box. ``chance`` is the precision of
  points spread uniformly through the box (the solid's share of the box volume), the level an
  augmentation that knew nothing would reach. Precision is also split by the source of the
  occluded points (behind an obstacle / behind the object's own surface).

Sums are over all objects of a group (micro averages); ``objects`` counts the objects, and
recall only involves objects with at least one hidden point. ``--ground true`` replaces the
fitted ground by the true one sampled on the GP model's polar grid (isolating ground errors).
Without ``--root`` the frames are generated into a temporary directory first.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

CHANCE_SAMPLES = 4096


# ------------------------------------------------------------------------------------ metrics


def hidden_recall_count(hidden: np.ndarray, added: np.ndarray, step: float) -> int:
    """How many hidden points (H, 3) have an added point (A, 3) within ``step`` m (inclusive)."""
    hidden = np.asarray(hidden, np.float64).reshape(-1, 3)
    added = np.asarray(added, np.float64).reshape(-1, 3)
    if not len(hidden) or not len(added):
        return 0
    dist, _ = cKDTree(added).query(hidden, k=1, distance_upper_bound=step * (1 + 1e-9))
    return int(np.sum(np.isfinite(dist)))


def solid_precision_count(added: np.ndarray, inside: Callable[[np.ndarray], np.ndarray]) -> int:
    """How many added points (A, 3) ``inside`` (points -> (A,) bool) puts in the true solid."""
    added = np.asarray(added, np.float64).reshape(-1, 3)
    return int(np.sum(inside(added))) if len(added) else 0


def chance_precision(
    box: np.ndarray,
    inside: Callable[[np.ndarray], np.ndarray],
    rng: np.random.Generator,
    samples: int = CHANCE_SAMPLES,
) -> float:
    """Share of uniform random points in the box (7,) that lie in the solid (its volume share)."""
    local = (rng.random((samples, 3)) - 0.5) * box[3:6]
    c, s = np.cos(box[6]), np.sin(box[6])
    pts = (
        np.column_stack(
            [c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]]
        )
        + box[:3]
    )
    return float(np.mean(inside(pts)))


class ObjectQuality(NamedTuple):
    """Counts of one labelled object (see the module docstring)."""

    frame_id: str
    index: int
    type: str
    occluded: int
    n_hidden: int  # hidden surface points (ground truth)
    n_hidden_close: int  # of those, within one step of an added occluded point
    n_added: int  # added occluded points
    n_added_inside: int  # of those, inside the true solid
    n_obstacle: int
    n_obstacle_inside: int
    n_self: int
    n_self_inside: int
    chance: float  # solid share of the box volume
    n_overflow: int


def object_quality(
    frame_id,
    index,
    type_,
    occluded,
    hidden,
    points,
    source,
    mask,
    box,
    inside,
    step,
    rng,
    n_overflow=0,
) -> ObjectQuality:
    """Counts for one object from its occlusion output (points (K, 4), source (K,), mask (K,))."""
    occ = mask & (points[:, 3] > 0.5)
    added = points[occ, :3]
    src = source[occ]
    ins = inside(added) if len(added) else np.zeros(0, bool)
    return ObjectQuality(
        frame_id=frame_id,
        index=int(index),
        type=type_,
        occluded=int(occluded),
        n_hidden=len(hidden),
        n_hidden_close=hidden_recall_count(hidden, added, step),
        n_added=len(added),
        n_added_inside=int(ins.sum()),
        n_obstacle=int(np.sum(src == 1)),
        n_obstacle_inside=int(np.sum(ins & (src == 1))),
        n_self=int(np.sum(src == 2)),
        n_self_inside=int(np.sum(ins & (src == 2))),
        chance=chance_precision(np.asarray(box, np.float64), inside, rng),
        n_overflow=int(n_overflow),
    )


def _ratio(a, b):
    return float(a / b) if b else None


def summarize(rows: Sequence[ObjectQuality]) -> dict:
    """Micro-averaged recall / precision of a group of objects."""
    tot = {f: sum(getattr(r, f) for r in rows) for f in ObjectQuality._fields if f.startswith("n_")}
    with_hidden = [r for r in rows if r.n_hidden > 0]
    return {
        "objects": len(rows),
        "objects_with_hidden": len(with_hidden),
        "hidden_points": tot["n_hidden"],
        "recall": _ratio(tot["n_hidden_close"], tot["n_hidden"]),
        "occluded_points": tot["n_added"],
        "precision": _ratio(tot["n_added_inside"], tot["n_added"]),
        "precision_obstacle": _ratio(tot["n_obstacle_inside"], tot["n_obstacle"]),
        "precision_self": _ratio(tot["n_self_inside"], tot["n_self"]),
        "chance": _ratio(sum(r.chance * r.n_added for r in rows), tot["n_added"]),
        "overflow": tot["n_overflow"],
    }


def report(rows: Sequence[ObjectQuality]) -> dict:
    """{"overall", "by_class", "by_occlusion"} summaries."""
    by_class = {}
    for t in sorted({r.type for r in rows}):
        by_class[t] = summarize([r for r in rows if r.type == t])
    by_occ = {str(k): summarize([r for r in rows if r.occluded == k]) for k in range(4)}
    return {"overall": summarize(rows), "by_class": by_class, "by_occlusion": by_occ}


# ---------------------------------------------------------------------------------- pipeline


def true_polar_ground(terrain: np.ndarray, config):
    """The true ground on the GP model's polar grid: a PolarGround with exact heights at the
    sector-centre azimuths and bin-centre ranges (the model's own interpolation in between)."""
    import jax.numpy as jnp

    from occjax.ground import PolarGround
    from occjax.synthetic.terrain import terrain_height

    edges = np.asarray(config.bin_edges(), np.float64)
    centres = 0.5 * (edges[1:] + edges[:-1])
    s = config.num_sectors
    az = -np.pi + (np.arange(s) + 0.5) * 2 * np.pi / s
    h = terrain_height(
        terrain, np.cos(az)[:, None] * centres[None], np.sin(az)[:, None] * centres[None]
    )
    return PolarGround(
        heights=jnp.asarray(h, jnp.float32),
        valid=jnp.ones(h.shape, bool),
        variance=jnp.zeros(h.shape, jnp.float32),
        bin_edges=jnp.asarray(edges, jnp.float32),
        bin_centres=jnp.asarray(centres, jnp.float32),
    )


def evaluate_frame(
    root,
    frame_id: str,
    *,
    ground: str = "gp",
    ground_config=None,
    occlusion_config=None,
    seed: int = 0,
) -> list[ObjectQuality]:
    """Runs ground + occlusion on one synthetic frame and scores every labelled object.

    ``ground``: "gp" or "plane" (fitted to the scan with occjax.ground.fit), "true" (the true
    ground on the GP model's grid), or a ground model (PolarGround / PlaneGround) to use as is.
    """
    from occjax import ground as gr
    from occjax import occlusion
    from occjax.data.boxes import labels_to_boxes
    from occjax.data.kitti import load_frame
    from occjax.frame import FrameSettings, frame_key, occlude_frame
    from occjax.synthetic import load_groundtruth

    ground_config = ground_config or gr.GroundConfig()
    occlusion_config = occlusion_config or occlusion.OcclusionConfig()
    frame = load_frame(root, frame_id)
    gt = load_groundtruth(root, frame_id)
    labels = [lab for lab in frame.labels if lab.type != "DontCare"]
    if not labels:
        return []
    boxes = labels_to_boxes(labels, frame.calib)
    settings = FrameSettings(
        ground=ground_config,
        ground_method=ground if ground in ("gp", "plane") else "gp",
        occlusion=occlusion_config,
        seed=seed,
    )
    if not isinstance(ground, str):
        model = ground
    elif ground == "true":
        model = true_polar_ground(gt["terrain"], ground_config)
    else:
        model = None  # fitted by occlude_frame, as preprocessing does
    occ = occlude_frame(
        frame.points, boxes, settings, frame_key(seed, frame_id), ground=model
    ).objects
    pts, src, msk = np.asarray(occ.points), np.asarray(occ.source), np.asarray(occ.mask)
    overflow = np.asarray(occ.n_overflow)
    rng = np.random.default_rng([seed, int(frame_id)])
    rows = []
    for i, lab in enumerate(labels):

        def inside(p, i=i):
            return gt.inside_object(i, p)

        rows.append(
            object_quality(
                frame_id,
                i,
                lab.type,
                lab.occluded,
                gt.hidden_points(i),
                pts[i],
                src[i],
                msk[i],
                boxes[i],
                inside,
                occlusion_config.step,
                rng,
                overflow[i],
            )
        )
    return rows


def _fmt(v, pct=True):
    if v is None:
        return "   -  "
    return f"{100 * v:5.1f}%" if pct else f"{v:6d}"


def format_report(rep: dict) -> str:
    head = (
        f"{'group':12s} {'objects':>7s} {'hidden':>8s} {'recall':>7s} {'occluded':>9s} "
        f"{'precis.':>7s} {'obst.':>7s} {'self':>7s} {'chance':>7s}"
    )
    lines = [head, "-" * len(head)]

    def line(name, s):
        lines.append(
            f"{name:12s} {s['objects']:7d} {s['hidden_points']:8d} {_fmt(s['recall']):>7s} "
            f"{s['occluded_points']:9d} {_fmt(s['precision']):>7s} "
            f"{_fmt(s['precision_obstacle']):>7s} {_fmt(s['precision_self']):>7s} "
            f"{_fmt(s['chance']):>7s}"
        )

    line("all", rep["overall"])
    for name, s in rep["by_class"].items():
        line(name, s)
    for k, s in rep["by_occlusion"].items():
        line(f"occluded={k}", s)
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m occjax.bench quality", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--frames", type=int, default=20, help="frames to score (default 20)")
    parser.add_argument(
        "--root", default=None, help="existing synthetic KITTI root (else generated)"
    )
    parser.add_argument("--seed", type=int, default=0, help="dataset seed when generating")
    parser.add_argument("--ground", choices=("gp", "plane", "true"), default="gp")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("--out", default=None, help="also write the JSON report here")
    parser.add_argument(
        "--occlusion-set",
        action="append",
        default=[],
        metavar="KEY=INT|FLOAT",
        help="override an OcclusionConfig field, e.g. max_pool_rays=131072 (repeatable)",
    )
    args = parser.parse_args(argv)

    from occjax.ground import GroundConfig
    from occjax.occlusion import OcclusionConfig
    from occjax.synthetic import MANIFEST_NAME, generate_dataset, read_manifest

    start = time.perf_counter()
    tmp = None
    if args.root is None:
        tmp = tempfile.TemporaryDirectory(prefix="occjax-quality-")
        root = generate_dataset(Path(tmp.name) / "kitti", args.frames, args.seed, progress=False)
    else:
        root = Path(args.root)
        if not (root / MANIFEST_NAME).is_file():
            print(
                f"{root}: not a synthetic dataset (no {MANIFEST_NAME}); ground truth is needed",
                file=sys.stderr,
            )
            return 2
    manifest = read_manifest(root)
    from occjax.synthetic.generate import frame_complete

    ids = [f"{i:06d}" for i in range(args.frames) if frame_complete(root, f"{i:06d}")]
    gen_seconds = time.perf_counter() - start
    rows: list[ObjectQuality] = []
    gcfg = GroundConfig()
    overrides = {}
    for item in args.occlusion_set:
        key, _, value = item.partition("=")
        if key not in OcclusionConfig.__dataclass_fields__:
            parser.error(f"--occlusion-set {item!r}: unknown OcclusionConfig field {key!r}")
        overrides[key] = float(value) if "." in value or "e" in value else int(value)
    ocfg = OcclusionConfig(**overrides)
    for fid in ids:
        rows.extend(
            evaluate_frame(
                root,
                fid,
                ground=args.ground,
                ground_config=gcfg,
                occlusion_config=ocfg,
                seed=manifest["seed"],
            )
        )
    rep = report(rows)
    rep["settings"] = {
        "frames": len(ids),
        "root": str(root) if tmp is None else "(generated)",
        "dataset_seed": manifest["seed"],
        "ground": args.ground,
        "step": ocfg.step,
        "generator_version": manifest["version"],
        "occlusion_config": dataclasses.asdict(ocfg),
    }
    rep["seconds"] = {"generate": gen_seconds, "total": time.perf_counter() - start}
    if args.out:
        from occjax.files import atomic_write_json

        atomic_write_json(args.out, rep)
    if args.json:
        print(json.dumps(rep, indent=2, sort_keys=True))
    else:
        print(
            f"occlusion quality on {len(ids)} synthetic frames, ground={args.ground}, "
            f"step s={ocfg.step} m"
        )
        print(format_report(rep))
    if tmp is not None:
        tmp.cleanup()
    return 0
