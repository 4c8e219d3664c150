"""Occlusion statistics of real and synthetic objects, per class and distance band.

Part of ``python -m occjax.bench realism`` (``--occlusion``). Every labelled object of the seven
classes goes through the training pipeline's own per-frame path (:func:`occjax.frame.occlude_frame`
with the default preset's ground and occlusion settings, :func:`default_settings`), and is
described by

* its measured, obstacle-occluded and self-occluded point counts (``n_measured``, ``n_obstacle``,
  ``n_self``) and the obstacle / self shares of all its points (``obstacle_fraction``,
  ``self_fraction``: occluded points over measured + occluded);
* where its occluded points lie in the box, as medians over the object's points of each source:
  the depth along the ray behind the ray's entry into the box as a share of the ray's chord
  through the box (``*_depth``: 0 at the entry face, 1 at the exit face) and the height above the
  box bottom as a share of the box height (``*_height``); also the measured points' height;
* the median height of its obstacle-occluded points above the fitted ground under them, m
  (``obstacle_above_ground``): near 0 where the occluding rays are road returns that run on
  just above the ground estimate into the box (``OcclusionConfig.ground_clearance`` stops them).

Real against synthetic, per class and distance band (:data:`BANDS`, and all distances): each
quantity's median over the objects, the two-sample Kolmogorov-Smirnov statistic ``ks`` (largest
gap of the two empirical CDFs) and the Wasserstein-1 distance ``w1`` (area between them, in the
quantity's unit), with the number of real objects and of the frames they come from. A cell is
*judged* where it has at least :data:`MIN_JUDGED` real and synthetic objects, and *matches* when
``|median difference| <= tol`` and ``ks <= KS_TOLERANCE`` (tolerances in :data:`QUANTITIES`).
Consecutive real scans show the same physical objects again (``../shared/kitti_seq``: one tram in
51 frames), so a cell's real objects are fewer independent samples than their count says.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from occjax.data.classes import CLASSES_7

BANDS = ((0.0, 20.0), (20.0, 40.0), (40.0, 90.0))  # horizontal distance, m
MIN_JUDGED = 10  # real (and synthetic) objects a cell needs to be judged
# The two-sample KS 5 % critical value for 30 against 30 objects (1.36 sqrt(2 / 30)): about the
# independent objects a judged real cell holds (consecutive scans repeat objects), so a larger KS
# is a difference these real frames can show.
KS_TOLERANCE = 0.35

# quantity -> (what it is, tolerance of |median real - median synthetic| in its unit): 0.1 of the
# box for shares and positions, 0.2 in log10 (a factor 1.6) for counts, 0.3 for the obstacle
# count, which varies most from scene to scene
QUANTITIES = {
    "log_measured": ("log10(1 + measured points)", 0.20),
    "log_obstacle": ("log10(1 + obstacle-occluded points)", 0.30),
    "log_self": ("log10(1 + self-occluded points)", 0.20),
    "obstacle_fraction": ("obstacle-occluded share of the object's points", 0.10),
    "self_fraction": ("self-occluded share of the object's points", 0.10),
    "self_depth": ("self-occluded points: depth behind the box entry / chord", 0.10),
    "self_height": ("self-occluded points: height above the box bottom / box height", 0.10),
    "obstacle_depth": ("obstacle-occluded points: depth behind the box entry / chord", 0.10),
    "obstacle_height": ("obstacle-occluded points: height above the box bottom / box height", 0.10),
    "measured_height": ("measured points: height above the box bottom / box height", 0.10),
    "obstacle_above_ground": ("obstacle-occluded points: height above the fitted ground, m", 0.10),
}


class ObjectOcclusion(NamedTuple):
    """One object's occlusion descriptors (shares NaN where the object has no such point)."""

    cls: str
    frame_id: str
    distance: float  # horizontal, m
    n_measured: int
    n_obstacle: int
    n_self: int
    self_depth: float
    self_height: float
    obstacle_depth: float
    obstacle_height: float
    measured_height: float
    obstacle_above_ground: float = float("nan")

    @property
    def n_total(self) -> int:
        return self.n_measured + self.n_obstacle + self.n_self

    def value(self, name: str) -> float:
        """The quantity ``name`` of :data:`QUANTITIES`."""
        if name.startswith("log_"):
            return float(np.log10(1 + getattr(self, "n_" + name[4:])))
        if name.endswith("_fraction"):
            total = self.n_total
            part = getattr(self, "n_" + name[: -len("_fraction")])
            return part / total if total else float("nan")
        return float(getattr(self, name))


# ------------------------------------------------------------------------------- geometry


def ray_box_position(points: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(depth share, height share) of points inside a box, on the rays from the sensor origin.

    Args:
      points: (K, 3) points inside the box, velodyne frame, m; box: (7,) x, y, z, l, w, h, yaw.
    Returns:
      depth: (K,) the distance from where the ray through the point enters the box to the point,
      over the ray's chord through the box (0 entry face, 1 exit face); height: (K,) the point's
      height above the box bottom over the box height.
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    centre, half, yaw = box[:3], np.asarray(box[3:6], np.float64) / 2, float(box[6])
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # velodyne -> box axes
    local = (p - centre) @ rot.T
    origin = (-np.asarray(centre, np.float64)) @ rot.T
    r = np.linalg.norm(p, axis=1)
    d = local - origin  # origin + t * d / |d| reaches the point at t = r
    d = d / np.maximum(r, 1e-12)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - origin) / d
        t2 = (half - origin) / d
    lo = np.where(np.isfinite(t1), np.minimum(t1, t2), -np.inf)
    hi = np.where(np.isfinite(t1), np.maximum(t1, t2), np.inf)
    t_in, t_out = lo.max(axis=1), hi.min(axis=1)
    chord = np.maximum(t_out - t_in, 1e-9)
    depth = np.clip((r - t_in) / chord, 0.0, 1.0)
    height = np.clip(local[:, 2] / (2 * half[2]) + 0.5, 0.0, 1.0)
    return depth, height


# ----------------------------------------------------------------------------- per frame


def default_settings():
    """The default preset's FrameSettings (configs/kitti7_occ.py), as training preprocesses."""
    from occjax.config import load_config
    from occjax.settings import frame_settings

    return frame_settings(load_config("kitti7_occ"))


def object_occlusion(root: str | Path, frame_ids: Sequence[str] | None = None,
                     settings=None) -> list[ObjectOcclusion]:
    """Occlusion descriptors of every labelled object of the seven classes of a KITTI root.

    Goes through :func:`occjax.frame.occlude_frame` with the frame key of training
    (:func:`occjax.frame.frame_key`), so the counts are those the preprocessing cache holds.
    """
    from occjax.data import frame_objects, list_frames, load_frame
    from occjax.frame import frame_key, occlude_frame
    from occjax.occlusion import SOURCE_OBSTACLE, SOURCE_SELF
    from occjax.reference import ground_height

    settings = settings if settings is not None else default_settings()
    ids = list(frame_ids) if frame_ids is not None else list(list_frames(root))
    out: list[ObjectOcclusion] = []
    for fid in ids:
        frame = load_frame(root, fid)
        records = frame_objects(frame, 7, "misc")  # every non-DontCare box, as process_frame
        if not records:
            continue
        boxes = np.array([r.box for r in records], np.float32).reshape(-1, 7)
        occ = occlude_frame(frame.points, boxes, settings, frame_key(settings.seed, fid))
        objects = occ.objects
        ground = jax.device_get(occ.ground)
        for i, rec in enumerate(records):
            if rec.type not in CLASSES_7:
                continue
            mask = np.asarray(objects.mask[i])
            source = np.asarray(objects.source[i])
            pts = np.asarray(objects.points[i])[:, :3]
            box = boxes[i].astype(np.float64)
            medians = []
            for src in (SOURCE_SELF, SOURCE_OBSTACLE):
                sel = mask & (source == src)
                if sel.any():
                    depth, height = ray_box_position(pts[sel], box)
                    medians += [float(np.median(depth)), float(np.median(height))]
                else:
                    medians += [float("nan")] * 2
            sel = mask & (source == 0)
            measured_h = (float(np.median(ray_box_position(pts[sel], box)[1]))
                          if sel.any() else float("nan"))
            sel = mask & (source == SOURCE_OBSTACLE)
            above = pts[sel].astype(np.float64)
            above_ground = (float(np.median(above[:, 2] - ground_height(ground, above[:, :2])))
                            if sel.any() else float("nan"))
            out.append(ObjectOcclusion(
                rec.type, fid, float(np.hypot(box[0], box[1])),
                int(objects.n_measured[i]), int(objects.n_obstacle[i]), int(objects.n_self[i]),
                *medians, measured_h, above_ground))
    return out


# ---------------------------------------------------------------------------- distances


def ks_statistic(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sample Kolmogorov-Smirnov statistic: max |F_a - F_b| over all values (NaN if empty)."""
    a, b = np.sort(np.asarray(a, np.float64)), np.sort(np.asarray(b, np.float64))
    if not len(a) or not len(b):
        return float("nan")
    grid = np.concatenate([a, b])
    fa = np.searchsorted(a, grid, "right") / len(a)
    fb = np.searchsorted(b, grid, "right") / len(b)
    return float(np.max(np.abs(fa - fb)))


def wasserstein_1(a: np.ndarray, b: np.ndarray) -> float:
    """Wasserstein-1 distance of two samples: the area between their empirical CDFs."""
    a, b = np.sort(np.asarray(a, np.float64)), np.sort(np.asarray(b, np.float64))
    if not len(a) or not len(b):
        return float("nan")
    grid = np.sort(np.concatenate([a, b]))
    fa = np.searchsorted(a, grid[:-1], "right") / len(a)
    fb = np.searchsorted(b, grid[:-1], "right") / len(b)
    return float(np.sum(np.abs(fa - fb) * np.diff(grid)))


def band_name(band: tuple[float, float] | None) -> str:
    return "all" if band is None else f"{band[0]:.0f}-{band[1]:.0f}"


def _in_band(rows: Iterable[ObjectOcclusion], cls: str, band) -> list[ObjectOcclusion]:
    return [r for r in rows if r.cls == cls
            and (band is None or band[0] <= r.distance < band[1])]


def _values(rows: Sequence[ObjectOcclusion], name: str) -> np.ndarray:
    v = np.array([r.value(name) for r in rows], np.float64)
    return v[np.isfinite(v)]


def compare_cell(syn: Sequence[ObjectOcclusion], real: Sequence[ObjectOcclusion]) -> dict:
    """Every quantity of one class and band: medians, ks, w1, counts, judged and matched."""
    out = {"real_objects": len(real), "real_frames": len({r.frame_id for r in real}),
           "synthetic_objects": len(syn), "quantities": {}}
    for name, (_, tol) in QUANTITIES.items():
        s, q = _values(syn, name), _values(real, name)
        entry = {
            "real_n": int(len(q)), "synthetic_n": int(len(s)),
            "real_median": float(np.median(q)) if len(q) else None,
            "synthetic_median": float(np.median(s)) if len(s) else None,
            "ks": ks_statistic(q, s) if len(q) and len(s) else None,
            "w1": wasserstein_1(q, s) if len(q) and len(s) else None,
            "tolerance": tol,
        }
        judged = len(q) >= MIN_JUDGED and len(s) >= MIN_JUDGED
        entry["judged"] = judged
        entry["matches"] = (bool(abs(entry["real_median"] - entry["synthetic_median"]) <= tol
                                 and entry["ks"] <= KS_TOLERANCE) if judged else None)
        out["quantities"][name] = entry
    return out


def compare_occlusion(syn: Sequence[ObjectOcclusion], real: Sequence[ObjectOcclusion]) -> dict:
    """The occlusion report: {"classes": {cls: {band: cell}}, "judged", "matched", tolerances}."""
    classes: dict = {}
    judged = matched = 0
    failing = []
    for c in CLASSES_7:
        if not any(r.cls == c for r in real) and not any(r.cls == c for r in syn):
            continue
        classes[c] = {}
        for band in (*BANDS, None):
            cell = compare_cell(_in_band(syn, c, band), _in_band(real, c, band))
            classes[c][band_name(band)] = cell
            for name, e in cell["quantities"].items():
                if e["judged"]:
                    judged += 1
                    matched += int(e["matches"])
                    if not e["matches"]:
                        failing.append(f"{c} {band_name(band)} {name}")
    return {
        "bands": [band_name(b) for b in BANDS],
        "tolerances": {"median": {k: v[1] for k, v in QUANTITIES.items()},
                       "ks": KS_TOLERANCE, "min_real_objects": MIN_JUDGED},
        "classes": classes,
        "judged": judged,
        "matched": matched,
        "failing": failing,
    }


# ------------------------------------------------------------------------------- output


def _f(v, fmt="{:.2f}") -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)


def format_occlusion(rep: dict) -> str:
    """Text table: per class and band, real / synthetic median and ks of each quantity."""
    names = list(QUANTITIES)
    lines = [
        "occlusion per class and distance band (m), through occjax.frame.occlude_frame: "
        "real median / synthetic median (KS); * outside tolerance, judged with >= "
        f"{MIN_JUDGED} real objects (tolerance |median diff| <= tol and KS <= {KS_TOLERANCE})",
        "quantities: " + "; ".join(f"{k}: {v[0]} (tol {v[1]})" for k, v in QUANTITIES.items()),
        f"{'class':10s} {'band':>5s} {'real':>9s} {'syn':>4s} "
        + " ".join(f"{n[:15]:>16s}" for n in names),
    ]
    for c, bands in rep["classes"].items():
        for band, cell in bands.items():
            cells = []
            for n in names:
                e = cell["quantities"][n]
                mark = "*" if e["matches"] is False else (" " if e["judged"] else "?")
                cells.append(f"{_f(e['real_median'])}/{_f(e['synthetic_median'])}"
                             f"({_f(e['ks'], '{:.2f}')}){mark}".rjust(16))
            lines.append(f"{c:10s} {band:>5s} {cell['real_objects']:4d}({cell['real_frames']:2d}f)"
                         f" {cell['synthetic_objects']:4d} " + " ".join(cells))
    lines.append(f"judged cells x quantities: {rep['judged']}, within tolerance {rep['matched']}"
                 "; ? not judged (too few real objects)")
    if rep["failing"]:
        lines.append("outside tolerance: " + ", ".join(rep["failing"]))
    return "\n".join(lines)


def plot_occlusion(syn: Sequence[ObjectOcclusion], real: Sequence[ObjectOcclusion],
                   out_dir) -> list[Path]:
    """PNGs under ``out_dir``: each quantity's distributions per class (rows) and band (columns),
    real and synthetic side by side in each cell; and where the occluded points lie (median
    depth against median height per object), a real and a synthetic panel per class."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from occjax.plots import _save

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    classes = [c for c in CLASSES_7 if any(r.cls == c for r in real)]
    bands = (*BANDS, None)
    paths = []
    for name, (label, _) in QUANTITIES.items():
        fig, axes = plt.subplots(len(classes), len(bands), figsize=(3.2 * len(bands),
                                 2.2 * len(classes)), squeeze=False)
        fig.suptitle(f"{label}: real (left, black) vs synthetic (right, blue), per class and "
                     "distance band", fontsize=10)
        for i, c in enumerate(classes):
            for j, band in enumerate(bands):
                ax = axes[i, j]
                q = _values(_in_band(real, c, band), name)
                s = _values(_in_band(syn, c, band), name)
                for pos, values, colour in ((0, q, "k"), (1, s, "C0")):
                    if len(values) > 1:  # a violin per side that has a distribution
                        parts = ax.violinplot([values], positions=[pos], showmedians=True)
                        parts["bodies"][0].set_facecolor(colour)
                ax.scatter(np.zeros(len(q)) + np.random.default_rng(0).uniform(-.1, .1, len(q)),
                           q, s=4, c="k")
                ax.set_xticks([0, 1], [f"real {len(q)}", f"syn {len(s)}"], fontsize=7)
                ax.set_title(f"{c} {band_name(band)} m", fontsize=8)
                ax.set_xlim(-0.6, 1.6)
                if not name.startswith("log_"):
                    ax.set_ylim(-0.02, 1.02)  # shares
                ax.tick_params(axis="y", labelsize=7)
        paths.append(_save(fig, out_dir / f"occlusion_{name}.png"))
    for src in ("self", "obstacle"):
        fig, axes = plt.subplots(len(classes), 2, figsize=(7, 3 * len(classes)), squeeze=False)
        fig.suptitle(f"{src}-occluded points: median depth (entry 0 -> exit 1) vs height share "
                     "per object; real left, synthetic right", fontsize=10)
        for i, c in enumerate(classes):
            for j, (rows, title) in enumerate(((real, "real"), (syn, "synthetic"))):
                sel = [r for r in rows if r.cls == c]
                x = np.array([getattr(r, f"{src}_depth") for r in sel])
                y = np.array([getattr(r, f"{src}_height") for r in sel])
                d = np.array([r.distance for r in sel])
                ax = axes[i, j]
                sc = ax.scatter(x, y, c=d, s=6, vmin=0, vmax=80, cmap="viridis")
                ax.set_xlim(0, 1)
                ax.set_ylim(0, 1)
                ax.set_title(f"{c} {title} ({int(np.isfinite(x).sum())})", fontsize=8)
                ax.set_xlabel("depth share", fontsize=7)
                ax.set_ylabel("height share", fontsize=7)
        fig.colorbar(sc, ax=axes, label="distance (m)", shrink=0.6)
        paths.append(_save(fig, out_dir / f"occlusion_where_{src}.png"))
    return paths


def to_json_rows(rows: Sequence[ObjectOcclusion]) -> list[dict]:
    """The per-object descriptors as JSON-able dicts."""
    return [{**r._asdict(), **{k: (None if not np.isfinite(v) else v)
                               for k, v in r._asdict().items() if isinstance(v, float)}}
            for r in rows]
