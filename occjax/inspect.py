"""Inspector: measured and occluded point counts of every labelled object of KITTI frames.

``python -m occjax.inspect KITTI_ROOT [--split training] [--frames ID ...] [--json] [--plot DIR]
[--html OUT.html]``

One record per non-DontCare object, in label-file order (frame by frame): the frame id, the
object's index among the frame's non-DontCare labels, its type and KITTI occlusion label, the
numbers of measured points in its box (no margin) and of occluded points from obstacles and from
itself (``occjax.occlusion``, ground from ``occjax.ground.fit_ground``), the estimated ground
height under the box centre and the box's bottom height (velodyne frame, m). ``--json`` prints one
JSON object per line, else a table; a summary (Spearman rank correlation of the obstacle-occluded
fraction with the KITTI occlusion label 0-2) goes to stderr. ``--plot DIR`` writes one PNG per
object: bird's-eye and side views with the points coloured by source. ``--html OUT.html`` (with
one ``--frames ID``) writes the frame's 3D view, one self-contained page (``occjax.view3d``: scan,
estimated ground, boxes, each object's measured / obstacle- / self-occluded points; on a synthetic
frame also the exact terrain). ``--self-margin M`` sets
``OcclusionConfig.self_margin`` (0: the paper's literal obstacle / self split).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occjax import cli
from occjax.data.kitti import load_frame
from occjax.data.objects import frame_objects, list_frames
from occjax.frame import FrameSettings, frame_key, occlude_frame
from occjax.ground import ground_height
from occjax.occlusion import OccludedObject
from occjax.synthetic.generate import groundtruth_path, load_groundtruth

DEFAULT_SETTINGS = FrameSettings()
FIELDS = ("frame", "index", "type", "kitti_occluded", "n_points", "n_occluded_obstacle",
          "n_occluded_self", "ground_z", "box_bottom_z")


class InspectedFrame(NamedTuple):
    """One frame through ``occjax.frame.occlude_frame`` (host arrays).

    records: one dict per non-DontCare object (FIELDS and a few more), in label order.
    points: (N, 4) f32 scan. boxes: (M, 7) f32 velodyne boxes. objects: OccludedObject, row i
    = box i (None without boxes). ground: the scan's PolarGround / PlaneGround (None when the
    frame has no boxes and ``always_occlude`` was not set).
    """

    records: list[dict]
    points: np.ndarray
    boxes: np.ndarray
    objects: OccludedObject | None
    ground: Any


def inspect_frame(root, frame_id: str, split: str = "training", *,
                  settings: FrameSettings = DEFAULT_SETTINGS,
                  always_occlude: bool = False) -> InspectedFrame:
    """Ground, occlusion and records of one frame, from ``occjax.frame.occlude_frame`` (the
    training path's ground and occlusion); ``always_occlude`` fits the ground of a frame
    without boxes too."""
    frame = load_frame(root, frame_id, split)
    objects = frame_objects(frame)
    boxes = np.array([o.box for o in objects], np.float32).reshape(-1, 7)
    records = []
    out = ground = None
    if objects or always_occlude:
        occ = occlude_frame(frame.points, boxes, settings, frame_key(settings.seed, frame_id))
        out, ground = jax.device_get((occ.objects, occ.ground))
    if objects:
        gz = np.asarray(ground_height(ground, jnp.asarray(boxes[:, :2])), np.float64)
        for i, obj in enumerate(objects):
            n_meas, n_obs, n_self = (
                int(v[i]) for v in (out.n_measured, out.n_obstacle, out.n_self)
            )
            total = n_meas + n_obs + n_self
            records.append({
                "frame": frame.frame_id,
                "index": obj.index,
                "type": obj.type,
                "kitti_occluded": int(obj.occluded),
                "truncated": float(obj.truncated),
                "n_points": n_meas,
                "n_occluded_obstacle": n_obs,
                "n_occluded_self": n_self,
                "obstacle_fraction": n_obs / total if total else 0.0,
                "n_overflow": int(out.n_overflow[i]),
                "n_rays": int(out.n_rays[i]),
                "ground_z": round(float(gz[i]), 4),
                "box_bottom_z": round(float(boxes[i, 2] - boxes[i, 5] / 2), 4),
                "distance": round(float(np.hypot(boxes[i, 0], boxes[i, 1])), 3),
            })
    return InspectedFrame(records, frame.points, boxes, out if objects else None, ground)


def frame_records(root, frame_id: str, split: str = "training", *,
                  settings: FrameSettings = DEFAULT_SETTINGS) -> list[dict]:
    """Records (dicts with FIELDS and a few more) of one frame's objects, in label order
    (:func:`inspect_frame`)."""
    return inspect_frame(root, frame_id, split, settings=settings).records


def frame_figure(root, frame_id: str, split: str = "training", *,
                 settings: FrameSettings = DEFAULT_SETTINGS):
    """The 3D view of one frame (``occjax.view3d.frame_figure``): its scan, estimated ground,
    boxes and per object the measured, obstacle- and self-occluded points of
    :func:`inspect_frame`; on a synthetic frame (a ``training/groundtruth/<id>.npz`` beside it)
    also the exact terrain and each object's hidden surface points."""
    from occjax import view3d

    seen = inspect_frame(root, frame_id, split, settings=settings, always_occlude=True)
    true_height = hidden = None
    truth_file = groundtruth_path(root, frame_id)
    kind = "KITTI"
    if truth_file.is_file():
        truth = load_groundtruth(root, frame_id)
        true_height, kind = truth.ground_height, "synthetic"
        # objects 0..L-1 of the ground truth are the labels, in label-file order
        hidden = [truth.hidden_points(r["index"]) for r in seen.records]

    def estimated(xy):
        return np.asarray(ground_height(seen.ground, jnp.asarray(xy, jnp.float32)))

    title = (f"{kind} frame {frame_id} ({split}) - {len(seen.records)} objects, "
             f"ground '{settings.ground_method}', self_margin {settings.occlusion.self_margin} m")
    return view3d.frame_figure(seen.points, seen.boxes, seen.objects, estimated, seen.records,
                               title=title, true_height=true_height, hidden=hidden,
                               seed=settings.seed)


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman rank correlation (average ranks for ties); nan for fewer than 2 values."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 2:
        return float("nan")

    def ranks(v):
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v))
        r[order] = np.arange(len(v), dtype=np.float64)
        for value in np.unique(v):  # ties: average rank
            tie = v == value
            r[tie] = r[tie].mean()
        return r

    rx, ry = ranks(x), ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = np.sqrt((rx * rx).sum() * (ry * ry).sum())
    return float((rx * ry).sum() / den) if den > 0 else float("nan")


def occlusion_summary(records: Sequence[dict]) -> dict:
    """Spearman correlation of the obstacle-occluded fraction with the KITTI label (0-2)."""
    rows = [r for r in records if r["kitti_occluded"] in (0, 1, 2)]
    by_label = {
        lab: [r["obstacle_fraction"] for r in rows if r["kitti_occluded"] == lab]
        for lab in (0, 1, 2)
    }
    return {
        "objects": len(rows),
        "spearman": spearman([r["kitti_occluded"] for r in rows],
                             [r["obstacle_fraction"] for r in rows]),
        "mean_obstacle_fraction": {
            str(k): (float(np.mean(v)) if v else None) for k, v in by_label.items()
        },
        "count": {str(k): len(v) for k, v in by_label.items()},
        "overflow": int(sum(r["n_overflow"] for r in records)),
    }


def plot_object(path: Path, points: np.ndarray, box: np.ndarray, obj: OccludedObject,
                i: int, title: str) -> None:
    """PNG: bird's-eye (x, y) and side (distance along the box heading, z) views of one object."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from occjax.data.boxes import box_corners
    from occjax.files import atomic_write_bytes

    mask = np.asarray(obj.mask[i])
    pts, src = np.asarray(obj.points[i])[mask], np.asarray(obj.source[i])[mask]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    corners = box_corners(box[None].astype(np.float64))[0]
    c, s = np.cos(box[6]), np.sin(box[6])
    rel = points[:, :3] - box[:3]
    near = (np.abs(rel[:, 0]) < box[3] + 4) & (np.abs(rel[:, 1]) < box[3] + 4)
    colours = {0: ("tab:blue", "measured"), 1: ("tab:red", "occluded: obstacle"),
               2: ("tab:orange", "occluded: self")}
    for ax, view in zip(axes, ("bev", "side"), strict=True):
        def xy(p, view=view):
            if view == "bev":
                return p[:, 0], p[:, 1]
            along = c * (p[:, 0] - box[0]) + s * (p[:, 1] - box[1])
            return along, p[:, 2]

        u, v = xy(points[near])
        ax.scatter(u, v, s=1, c="lightgrey", label="scan")
        for code in (1, 2, 0):
            sel = src == code
            if sel.any():
                u, v = xy(pts[sel])
                ax.scatter(u, v, s=2 if code else 4, c=colours[code][0],
                           label=f"{colours[code][1]} ({sel.sum()})")
        ring = corners[[0, 1, 2, 3, 0]] if view == "bev" else corners[[0, 1, 5, 4, 0]]
        u, v = xy(ring)
        ax.plot(u, v, "k-", lw=1)
        ax.set_aspect("equal")
        ax.set_title("bird's-eye view (x, y)" if view == "bev" else "side view (along heading, z)")
        ax.legend(loc="best", fontsize=7, markerscale=3)
    fig.suptitle(title)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def iter_records(root, frames: Sequence[str], split: str, plot_dir: Path | None,
                 settings: FrameSettings = DEFAULT_SETTINGS) -> Iterator[dict]:
    for frame_id in frames:
        seen = inspect_frame(root, frame_id, split, settings=settings)
        for i, rec in enumerate(seen.records):
            if plot_dir is not None:
                title = (f"{rec['frame']} #{rec['index']} {rec['type']} (KITTI occluded "
                         f"{rec['kitti_occluded']}, {rec['distance']:.1f} m)")
                plot_object(plot_dir / f"{rec['frame']}_{rec['index']:02d}_{rec['type']}.png",
                            seen.points, seen.boxes[i], seen.objects, i, title)
            yield rec


@cli.entry_point
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m occjax.inspect",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("root", help="KITTI object root (with training/velodyne, label_2, calib)")
    parser.add_argument("--split", default="training")
    parser.add_argument("--frames", nargs="*", default=None, help="frame ids (default: all)")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--plot", type=Path, default=None, metavar="DIR", help="write PNGs here")
    parser.add_argument("--html", type=Path, default=None, metavar="OUT.html",
                        help="write the frame's 3D view (one self-contained page; one frame)")
    parser.add_argument("--ground", choices=("gp", "plane"), default="gp")
    parser.add_argument("--self-margin", type=float,
                        default=DEFAULT_SETTINGS.occlusion.self_margin,
                        metavar="M", help="rays through points within M m of a box self-occlude "
                        "(default %(default)s; 0: the paper's literal split)")
    args = parser.parse_args(argv)
    try:
        frames = [f"{int(f):06d}" for f in args.frames] if args.frames else None
    except ValueError:
        parser.error(f"--frames takes frame numbers, got {' '.join(args.frames)}")
    try:
        occlusion = dataclasses.replace(DEFAULT_SETTINGS.occlusion, self_margin=args.self_margin)
    except ValueError as err:
        parser.error(f"--self-margin: {err}")
    settings = dataclasses.replace(DEFAULT_SETTINGS, occlusion=occlusion,
                                   ground_method=args.ground)
    frames = frames or list(list_frames(args.root, args.split))
    if not frames:
        raise FileNotFoundError(f"no frames under {Path(args.root) / args.split / 'velodyne'}")
    if args.html is not None and len(frames) != 1:
        raise cli.UsageError(f"--html draws one frame; name it with --frames ID ({len(frames)} "
                             "given)")
    if args.plot is not None:
        args.plot.mkdir(parents=True, exist_ok=True)
    code = _print_records(args, frames, settings)
    if args.html is not None:
        from occjax.view3d import write_html

        path = write_html(frame_figure(args.root, frames[0], args.split, settings=settings),
                          args.html)
        print(f"wrote {path}", file=sys.stderr)
    return code


def _print_records(args, frames: Sequence[str], settings: FrameSettings) -> int:
    records = []
    if not args.json:
        print(f"{'frame':6s} {'idx':>3s} {'type':14s} {'occ':>3s} {'dist':>6s} {'points':>7s} "
              f"{'obstacle':>8s} {'self':>7s} {'frac':>5s} {'ground_z':>8s} {'bottom_z':>8s}")
    for rec in iter_records(args.root, frames, args.split, args.plot, settings):
        records.append(rec)
        if args.json:
            print(json.dumps(rec), flush=True)
        else:
            print(f"{rec['frame']:6s} {rec['index']:3d} {rec['type']:14s} "
                  f"{rec['kitti_occluded']:3d} {rec['distance']:6.1f} {rec['n_points']:7d} "
                  f"{rec['n_occluded_obstacle']:8d} "
                  f"{rec['n_occluded_self']:7d} {rec['obstacle_fraction']:5.2f} "
                  f"{rec['ground_z']:8.3f} {rec['box_bottom_z']:8.3f}", flush=True)
    print("summary " + json.dumps(occlusion_summary(records)), file=sys.stderr)
    return 0


if __name__ == "__main__":
    cli.run(main)
