"""How closely the synthetic scenes match real KITTI, per class.

``python -m occjax.bench realism [--kitti ROOT ...] [--synthetic DIR | --frames N] [--seed S]
[--config NAME] [--set KEY=VALUE ...] [--json] [--plot DIR] [--no-occlusion]``

Real objects come from every ``--kitti`` root (default: the default KITTI root and, where it is
there, ``kitti_seq`` beside it: ``../shared/kitti`` and ``../shared/kitti_seq``). Besides the
descriptors below, the occlusion statistics of :mod:`occjax.bench.occlusion_realism` (measured,
obstacle- and self-occluded points per class and distance band, and where in the box the
occluded points lie, through the training pipeline's ``occjax.frame.occlude_frame``) are
compared, with stated tolerances, under the ground and occlusion settings of ``--config``
(default ``kitti7_occ``) with its ``--set`` overrides (e.g. ``--set
occlusion.ground_clearance=0.15``); ``--no-occlusion`` leaves them out.

Every labelled object (Person_sitting and DontCare left out) of both datasets is described by

* its box size l, w, h (m) and horizontal distance d from the sensor (m);
* the measured points inside its box (the object cloud the training pipeline takes): the count n
  against distance (a least-squares line of log10 n on log10 d over the synthetic objects with
  n >= 1, and the median of log10(n + 1) per 10 m band), and, for objects with at least
  ``MIN_SHAPE_POINTS`` points, the height profile: quantiles 10 / 50 / 90 % of the point height
  above the box bottom as a share of the box height (``z10``, ``z50``, ``z90``), the share of the
  box height the points span (``z_span``: 95 % - 5 % quantile), the share of the points in the
  top 30 % of the box (``top30``: the windows and roof) and the share of the box length and width
  the points span (``x_span``, ``y_span``);
* its KITTI occlusion level (shares per class, also beyond 40 m).

Real KITTI has few objects of the rare classes here (the 20 sample frames: 3 Van, 3 Truck, 2 Tram,
1 Misc), so box sizes are also compared with published per-class means over all of KITTI's
training labels (:data:`REFERENCE_SIZE_MEANS`). For each real object and descriptor the bench
takes its percentile p in the synthetic distribution of the same class: ``shift`` is the mean of
2p - 1 over the real objects (0 when they are drawn like the synthetic ones; +1 / -1: all above /
below everything the simulator makes) and ``tail`` the mean of |2p - 1| less its value 0.5 for
objects drawn alike (0 matched, up to +0.5 when the real objects lie outside). Point counts
are taken relative to the synthetic count-vs-distance line (``dlog_n``: mean log10 of real / line
at the real object's distance). Two indicative classifiers fitted on the synthetic objects are
applied to the real ones: by box size alone (a Gaussian in log l, log w, log h per class) and by
all descriptors (k nearest neighbours, standardised). Without ``--synthetic`` the frames are
generated into a temporary directory first (``--frames``, default 160, ``--seed``).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from occjax.bench.roots import default_kitti_root
from occjax.data.classes import CLASSES_7, FRUSTUM_SIZE_MEANS, KITTI_SIZE_MEANS
from occjax.files import atomic_write_json

MIN_SHAPE_POINTS = 5
DISTANCE_BAND = 10.0  # m
KNN_K = 15

# Published mean box sizes (l, w, h) in m over KITTI's training frames: "kitti", the means the
# simulator draws around; "frustum", Frustum PointNets' independent computation.
REFERENCE_SIZE_MEANS = {"kitti": KITTI_SIZE_MEANS, "frustum": FRUSTUM_SIZE_MEANS}

SHAPE_KEYS = ("z10", "z50", "z90", "top30", "z_span", "x_span", "y_span")
SIZE_KEYS = ("l", "w", "h")


class ObjectStats(NamedTuple):
    """Descriptors of one labelled object (lengths m; shape shares NaN below MIN_SHAPE_POINTS)."""

    cls: str
    frame_id: str
    l: float
    w: float
    h: float
    distance: float
    n: int
    occluded: int
    z10: float
    z50: float
    z90: float
    top30: float
    z_span: float
    x_span: float
    y_span: float


def object_stats(root: str | Path, frame_ids: Sequence[str] | None = None) -> list[ObjectStats]:
    """Descriptors of every labelled object of the seven classes in a KITTI root."""
    from occjax.data import frame_objects, list_frames, load_frame, points_to_box_frame
    from occjax.data.boxes import points_in_boxes

    ids = list(frame_ids) if frame_ids is not None else list(list_frames(root))
    out: list[ObjectStats] = []
    for fid in ids:
        frame = load_frame(root, fid)
        recs = [r for r in frame_objects(frame) if r.type in CLASSES_7]
        if not recs:
            continue
        boxes = np.array([r.box for r in recs], np.float64)
        pts = frame.points[:, :3].astype(np.float64)
        inside = points_in_boxes(pts, boxes)
        for r, b, m in zip(recs, boxes, inside, strict=True):
            n = int(m.sum())
            shape = [np.nan] * len(SHAPE_KEYS)
            if n >= MIN_SHAPE_POINTS:
                local = points_to_box_frame(pts[m], b[None])[0]
                rel = local / b[3:6] + 0.5  # 0..1 along l, w, h
                z5, z10, z50, z90, z95 = np.percentile(rel[:, 2], [5, 10, 50, 90, 95])
                xs = np.percentile(rel[:, 0], [5, 95])
                ys = np.percentile(rel[:, 1], [5, 95])
                top30 = float(np.mean(rel[:, 2] > 0.7))
                shape = [z10, z50, z90, top30, z95 - z5, xs[1] - xs[0], ys[1] - ys[0]]
            out.append(
                ObjectStats(
                    r.type,
                    fid,
                    float(b[3]),
                    float(b[4]),
                    float(b[5]),
                    float(np.hypot(b[0], b[1])),
                    n,
                    int(r.occluded),
                    *(float(v) for v in shape),
                )
            )
    return out


# ------------------------------------------------------------------------------------ measures


def _col(rows: Sequence[ObjectStats], key: str) -> np.ndarray:
    return np.array([getattr(r, key) for r in rows], np.float64)


def percentile_in(values: np.ndarray, sample: np.ndarray) -> np.ndarray:
    """Mid-rank percentile (0..1) of each value in a sample (ties count half); NaN if empty."""
    sample = np.sort(sample[np.isfinite(sample)])
    values = np.asarray(values, np.float64)
    if not len(sample):
        return np.full(values.shape, np.nan)
    lo = np.searchsorted(sample, values, "left")
    hi = np.searchsorted(sample, values, "right")
    return (lo + hi) / (2.0 * len(sample))


def percentile_scores(values: np.ndarray, sample: np.ndarray) -> tuple[float, float]:
    """(shift, tail) of the values' percentiles p in the sample: mean 2p - 1, mean |2p - 1| - 0.5.

    Both are 0 in expectation for values drawn from the sample's distribution; NaN if none.
    """
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if not len(v) or not np.isfinite(sample).any():
        return float("nan"), float("nan")
    q = 2 * percentile_in(v, sample) - 1
    return float(np.mean(q)), float(np.mean(np.abs(q)) - 0.5)


def density_fit(distance: np.ndarray, n: np.ndarray) -> dict:
    """Line log10 n = a + b log10 d over objects with n >= 1, and its residual std."""
    ok = (n >= 1) & (distance > 0)
    if ok.sum() < 3:
        return {"a": float("nan"), "b": float("nan"), "resid_std": float("nan"), "objects": 0}
    x, y = np.log10(distance[ok]), np.log10(n[ok])
    b, a = np.polyfit(x, y, 1)
    return {
        "a": float(a),
        "b": float(b),
        "resid_std": float(np.std(y - (a + b * x))),
        "objects": int(ok.sum()),
    }


def banded_medians(distance: np.ndarray, n: np.ndarray, max_distance: float = 80.0) -> dict:
    """Median log10(n + 1) per DISTANCE_BAND band of distance (m), {"0-10": (median, count)}."""
    out = {}
    for lo in np.arange(0.0, max_distance, DISTANCE_BAND):
        m = (distance >= lo) & (distance < lo + DISTANCE_BAND)
        if m.any():
            out[f"{lo:.0f}-{lo + DISTANCE_BAND:.0f}"] = (
                float(np.median(np.log10(n[m] + 1))),
                int(m.sum()),
            )
    return out


def _summary(v: np.ndarray) -> dict:
    v = v[np.isfinite(v)]
    if not len(v):
        return {"count": 0}
    q = np.percentile(v, [10, 50, 90])
    return {
        "count": int(len(v)),
        "mean": float(v.mean()),
        "std": float(v.std()),
        "p10": float(q[0]),
        "median": float(q[1]),
        "p90": float(q[2]),
    }


def _features(rows: Sequence[ObjectStats], slope: float) -> np.ndarray:
    """(N, F) classifier features: log sizes, distance-corrected log count, height profile."""
    n = _col(rows, "n")
    d = np.maximum(_col(rows, "distance"), 1.0)
    f = [np.log(_col(rows, k)) for k in SIZE_KEYS]
    f.append(np.log10(n + 1) - slope * np.log10(d))
    f += [np.nan_to_num(_col(rows, k), nan=0.0) for k in ("z10", "z50", "z90", "z_span")]
    return np.column_stack(f)


def transfer(syn: Sequence[ObjectStats], real: Sequence[ObjectStats], slope: float) -> dict:
    """Accuracy on the real objects of two classifiers fitted on the synthetic ones.

    ``size``: a Gaussian per class in (log l, log w, log h), priors the synthetic class shares;
    ``knn``: KNN_K nearest synthetic neighbours in all features (standardised by the synthetic
    spread). Returns {name: {"accuracy", "per_class": {cls: accuracy}, "errors": {"A->B": k}}}.
    """
    if not syn or not real:
        return {}
    classes = [c for c in CLASSES_7 if any(r.cls == c for r in syn)]
    s_cls = np.array([r.cls for r in syn])
    r_cls = np.array([r.cls for r in real])
    s_size = np.log(np.column_stack([_col(syn, k) for k in SIZE_KEYS]))
    r_size = np.log(np.column_stack([_col(real, k) for k in SIZE_KEYS]))
    logp = []
    for c in classes:
        x = s_size[s_cls == c]
        mu = x.mean(0)
        cov = np.cov(x.T) + 1e-4 * np.eye(3) if len(x) > 3 else np.eye(3) * 0.01
        inv = np.linalg.inv(cov)
        diff = r_size - mu
        maha = np.einsum("ij,jk,ik->i", diff, inv, diff)
        logp.append(-0.5 * maha - 0.5 * np.log(np.linalg.det(cov)) + np.log(len(x) / len(s_cls)))
    pred_size = np.array(classes)[np.argmax(np.stack(logp, 1), 1)]
    fs, fr = _features(syn, slope), _features(real, slope)
    mu, sd = fs.mean(0), fs.std(0) + 1e-9
    fs, fr = (fs - mu) / sd, (fr - mu) / sd
    d2 = ((fr[:, None, :] - fs[None, :, :]) ** 2).sum(-1)
    nn = np.argsort(d2, 1)[:, :KNN_K]
    pred_knn = []
    for row in nn:
        names, counts = np.unique(s_cls[row], return_counts=True)
        pred_knn.append(names[np.argmax(counts)])
    out = {}
    for name, pred in (("size", pred_size), ("knn", np.array(pred_knn))):
        errors: dict[str, int] = {}
        for t, p in zip(r_cls, pred, strict=True):
            if t != p:
                errors[f"{t}->{p}"] = errors.get(f"{t}->{p}", 0) + 1
        out[name] = {
            "accuracy": float(np.mean(pred == r_cls)),
            "per_class": {
                c: float(np.mean(pred[r_cls == c] == c)) for c in CLASSES_7 if (r_cls == c).any()
            },
            "errors": dict(sorted(errors.items(), key=lambda kv: -kv[1])),
        }
    return out


def _scores(entry: dict, qv: np.ndarray, sv: np.ndarray, pool: list) -> None:
    """Adds shift and tail of real values ``qv`` in synthetic ``sv``; pools the |2p - 1|."""
    entry["shift"], entry["tail"] = percentile_scores(qv, sv)
    qv = qv[np.isfinite(qv)]
    if len(qv) and np.isfinite(sv).any():
        pool.extend(np.abs(2 * percentile_in(qv, sv) - 1).tolist())


def _dlog(fit: dict, distance: np.ndarray, n: np.ndarray) -> float | None:
    """Mean log10 of count / fitted line at the objects' distances (objects with n >= 1)."""
    ok = n >= 1
    if not ok.any() or not np.isfinite(fit["a"]):
        return None
    pred = fit["a"] + fit["b"] * np.log10(np.maximum(distance[ok], 1.0))
    return float(np.mean(np.log10(n[ok]) - pred))


def compare(syn: Sequence[ObjectStats], real: Sequence[ObjectStats]) -> dict:
    """The whole report as a JSON-able dict (see the module docstring)."""
    classes = {}
    pool: list[float] = []
    for c in CLASSES_7:
        s = [r for r in syn if r.cls == c]
        q = [r for r in real if r.cls == c]
        if not s and not q:
            continue
        entry: dict = {"synthetic_objects": len(s), "real_objects": len(q)}
        cls_pool: list[float] = []
        size = {}
        for i, k in enumerate(SIZE_KEYS):
            sv, qv = _col(s, k), _col(q, k)
            ref = REFERENCE_SIZE_MEANS["kitti"][c][i]
            ss = _summary(sv)
            size[k] = {
                "synthetic": ss,
                "real": _summary(qv),
                "reference_mean": ref,
                "frustum_mean": REFERENCE_SIZE_MEANS["frustum"][c][i],
                "mean_minus_reference": ss["mean"] - ref if ss["count"] else None,
            }
            _scores(size[k], qv, sv, cls_pool)
        entry["size"] = size
        sd, qd = _col(s, "distance"), _col(q, "distance")
        entry["distance"] = {
            "synthetic": _summary(sd),
            "real": _summary(qd),
            "share_beyond_50m": {
                "synthetic": float(np.mean(sd > 50)) if len(sd) else None,
                "real": float(np.mean(qd > 50)) if len(qd) else None,
            },
        }
        _scores(entry["distance"], qd, sd, cls_pool)
        so, qo = _col(s, "occluded"), _col(q, "occluded")
        entry["occlusion_share"] = {
            "synthetic": [float(np.mean(so == k)) for k in range(4)] if len(so) else None,
            "real": [float(np.mean(qo == k)) for k in range(4)] if len(qo) else None,
            "synthetic_beyond_40m": [float(np.mean(so[sd > 40] == k)) for k in range(4)]
            if (sd > 40).any()
            else None,
            "real_beyond_40m": [float(np.mean(qo[qd > 40] == k)) for k in range(4)]
            if (qd > 40).any()
            else None,
        }
        sn, qn = _col(s, "n"), _col(q, "n")
        fit = density_fit(sd, sn)
        fit0 = density_fit(sd[so == 0], sn[so == 0])
        dlog = _dlog(fit, qd, qn)
        entry["density"] = {
            "synthetic_fit": fit,
            "real_fit": density_fit(qd, qn),
            "dlog_n": dlog,
            "dlog_n_in_resid_std": dlog / fit["resid_std"]
            if dlog is not None and fit["resid_std"] > 0
            else None,
            "synthetic_fit_occluded_0": fit0,
            "dlog_n_occluded_0": _dlog(fit0, qd[qo == 0], qn[qo == 0]),
            "zero_share": {
                "synthetic": float(np.mean(sn == 0)) if len(sn) else None,
                "real": float(np.mean(qn == 0)) if len(qn) else None,
            },
            "bands": {"synthetic": banded_medians(sd, sn), "real": banded_medians(qd, qn)},
        }
        if len(q) and np.isfinite(fit["a"]):
            # count relative to the class's synthetic line, as a percentile among the synthetic
            # objects' own residuals
            ok_s, ok_q = sn >= 1, qn >= 1
            res_s = np.log10(sn[ok_s]) - (fit["a"] + fit["b"] * np.log10(sd[ok_s]))
            res_q = np.log10(qn[ok_q]) - (fit["a"] + fit["b"] * np.log10(qd[ok_q]))
            _scores(entry["density"], res_q, res_s, cls_pool)
        shape = {}
        for k in SHAPE_KEYS:
            sv, qv = _col(s, k), _col(q, k)
            shape[k] = {"synthetic": _summary(sv), "real": _summary(qv)}
            _scores(shape[k], qv, sv, cls_pool)
        entry["shape"] = shape
        entry["tail"] = float(np.mean(cls_pool) - 0.5) if cls_pool else None
        pool.extend(cls_pool)
        classes[c] = entry
    slope = density_fit(_col(syn, "distance"), _col(syn, "n"))["b"] if syn else 0.0
    rel = {
        c: {
            k: abs(e["size"][k]["mean_minus_reference"] or 0.0)
            / REFERENCE_SIZE_MEANS["kitti"][c][i]
            for i, k in enumerate(SIZE_KEYS)
        }
        for c, e in classes.items()
        if e["synthetic_objects"]
    }
    return {
        "synthetic_objects": len(syn),
        "real_objects": len(real),
        "classes": classes,
        "size_mean_rel_error": {
            "per_class": {c: float(np.mean(list(v.values()))) for c, v in rel.items()},
            "mean": float(np.mean([np.mean(list(v.values())) for v in rel.values()]))
            if rel
            else None,
        },
        "tail": float(np.mean(pool) - 0.5) if pool else None,
        "transfer": transfer(syn, real, slope if np.isfinite(slope) else 0.0),
    }


# --------------------------------------------------------------------------------------- output


def _f(v, fmt="{:.2f}") -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)


def format_report(rep: dict) -> str:
    """Text tables of :func:`compare`'s report."""
    cls = rep["classes"]
    lines = [
        f"objects: synthetic {rep['synthetic_objects']}, real {rep['real_objects']}; shift: mean "
        "2p - 1 of the real objects' percentiles p among the synthetic ones (0 matched, +-1 "
        "outside)",
        "",
        "box size (m): synthetic mean +- std | real mean | KITTI reference mean | shift",
        f"{'class':10s} {'syn':>5s} {'real':>4s} "
        + " ".join(f"{k + ' syn':>11s} {'real':>5s} {'ref':>5s} {'shift':>5s}" for k in SIZE_KEYS),
    ]
    for c, e in cls.items():
        cells = []
        for k in SIZE_KEYS:
            z = e["size"][k]
            ss, rr = z["synthetic"], z["real"]
            cells.append(
                f"{_f(ss.get('mean')):>5s}+-{_f(ss.get('std')):<4s} {_f(rr.get('mean')):>5s} "
                f"{z['reference_mean']:5.2f} {_f(z['shift']):>5s}"
            )
        lines.append(
            f"{c:10s} {e['synthetic_objects']:5d} {e['real_objects']:4d} " + " ".join(cells)
        )
    sr = rep["size_mean_rel_error"]
    lines.append(
        "size means vs KITTI reference, mean relative error: "
        + ", ".join(f"{c} {v:.3f}" for c, v in sr["per_class"].items())
        + f"; all {_f(sr['mean'], '{:.3f}')}"
    )

    def trip(d):
        return f"{d['p10']:.0f}/{d['median']:.0f}/{d['p90']:.0f}" if d.get("count") else "-"

    def occ(v):
        return "/".join(f"{x:.2f}" for x in v) if v else "-"

    lines += [
        "",
        "distance (m) p10/median/p90 and share beyond 50 m; KITTI occlusion level shares 0/1/2/3 "
        "beyond 40 m",
        f"{'class':10s} {'syn':>8s} {'real':>8s} {'shift':>5s} {'>50 syn':>7s} {'real':>5s} "
        f"{'occ >40 m syn':>19s} {'real':>19s}",
    ]
    for c, e in cls.items():
        dd, oc = e["distance"], e["occlusion_share"]
        b50 = dd["share_beyond_50m"]
        lines.append(
            f"{c:10s} {trip(dd['synthetic']):>8s} {trip(dd['real']):>8s} {_f(dd['shift']):>5s} "
            f"{_f(b50['synthetic']):>7s} {_f(b50['real']):>5s} "
            f"{occ(oc['synthetic_beyond_40m']):>19s} {occ(oc['real_beyond_40m']):>19s}"
        )
    lines += [
        "",
        "points in the box: synthetic line log10 n = a + b log10 d (resid: its residual std); "
        "dlog: mean log10 real / line (occ0: over level-0 objects, against the level-0 line); "
        "shift of the real residuals",
        f"{'class':10s} {'a':>5s} {'b':>5s} {'resid':>5s} {'dlog':>5s} {'occ0':>5s} "
        f"{'shift':>5s} {'n=0 syn':>7s} {'real':>5s}",
    ]
    for c, e in cls.items():
        dn = e["density"]
        fit = dn["synthetic_fit"]
        lines.append(
            f"{c:10s} {_f(fit['a']):>5s} {_f(fit['b']):>5s} {_f(fit['resid_std']):>5s} "
            f"{_f(dn['dlog_n']):>5s} {_f(dn['dlog_n_occluded_0']):>5s} "
            f"{_f(dn.get('shift')):>5s} {_f(dn['zero_share']['synthetic']):>7s} "
            f"{_f(dn['zero_share']['real']):>5s}"
        )
    lines += ["", "median log10(n + 1) per 10 m band, synthetic / real (real count)"]
    for c, e in cls.items():
        bs, br = e["density"]["bands"]["synthetic"], e["density"]["bands"]["real"]
        cells = []
        for band in sorted(set(bs) | set(br), key=lambda b: float(b.split("-")[0])):
            z = f"{bs[band][0]:.2f}" if band in bs else "-"
            r = f"{br[band][0]:.2f}({br[band][1]})" if band in br else "-"
            cells.append(f"{band}: {z}/{r}")
        lines.append(f"{c:10s} " + "  ".join(cells))
    lines += [
        "",
        f"point cloud shape (shares of the box, objects with >= {MIN_SHAPE_POINTS} points): "
        "synthetic median / real median (shift)",
        f"{'class':10s} " + " ".join(f"{k:>17s}" for k in SHAPE_KEYS),
    ]
    for c, e in cls.items():
        cells = []
        for k in SHAPE_KEYS:
            z = e["shape"][k]
            cells.append(
                f"{_f(z['synthetic'].get('median'))}/{_f(z['real'].get('median'))}"
                f"({_f(z['shift'])})".rjust(17)
            )
        lines.append(f"{c:10s} " + " ".join(cells))
    lines += [
        "",
        "tail (mean |2p - 1| - 0.5 over real objects and descriptors; 0 matched, 0.5 outside): "
        + ", ".join(f"{c} {_f(e['tail'])}" for c, e in cls.items())
        + f"; all {_f(rep['tail'], '{:.3f}')}",
    ]
    for name, t in rep["transfer"].items():
        per = ", ".join(f"{c} {v:.2f}" for c, v in t["per_class"].items())
        errs = ", ".join(f"{k} {v}" for k, v in t["errors"].items()) or "none"
        lines.append(
            f"{name} classifier fitted on synthetic, on real: accuracy {t['accuracy']:.3f} "
            f"({per}); errors: {errs}"
        )
    return "\n".join(lines)


def plot_report(
    syn: Sequence[ObjectStats], real: Sequence[ObjectStats], rep: dict, out_dir
) -> list:
    """One PNG per measure under ``out_dir``: sizes, distance, density, shape. Returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from occjax.plots import _save

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    classes = list(rep["classes"])
    paths = []

    def grid(title):
        fig, axes = plt.subplots(2, 4, figsize=(16, 7.5))
        fig.suptitle(title)
        axes = axes.ravel()
        axes[-1].axis("off")
        return fig, axes

    fig, axes = grid("box size: length vs height (m); synthetic dots, real crosses, reference star")
    for ax, c in zip(axes, classes, strict=False):
        s = [r for r in syn if r.cls == c]
        q = [r for r in real if r.cls == c]
        ax.scatter(_col(s, "l"), _col(s, "h"), s=4, alpha=0.3, label="synthetic")
        ax.scatter(_col(q, "l"), _col(q, "h"), marker="x", c="k", label="real")
        ref = REFERENCE_SIZE_MEANS["kitti"][c]
        ax.scatter([ref[0]], [ref[2]], marker="*", s=200, c="r", label="KITTI mean")
        ax.set_title(c)
        ax.set_xlabel("l (m)")
        ax.set_ylabel("h (m)")
    axes[0].legend(fontsize=7)
    paths.append(_save(fig, out_dir / "realism_sizes.png"))

    fig, axes = grid("distance (m): synthetic histogram (density), real objects as ticks")
    for ax, c in zip(axes, classes, strict=False):
        sd = _col([r for r in syn if r.cls == c], "distance")
        qd = _col([r for r in real if r.cls == c], "distance")
        if len(sd):
            ax.hist(sd, bins=np.arange(0, 85, 5), density=True, alpha=0.6)
        for v in qd:
            ax.axvline(v, c="k", lw=1.5)
        ax.set_title(c)
        ax.set_xlabel("d (m)")
    paths.append(_save(fig, out_dir / "realism_distance.png"))

    fig, axes = grid("points in the box vs distance: log10(n + 1); synthetic dots + fit, real x")
    for ax, c in zip(axes, classes, strict=False):
        s = [r for r in syn if r.cls == c]
        q = [r for r in real if r.cls == c]
        ax.scatter(_col(s, "distance"), np.log10(_col(s, "n") + 1), s=4, alpha=0.3)
        ax.scatter(_col(q, "distance"), np.log10(_col(q, "n") + 1), marker="x", c="k")
        fit = rep["classes"][c]["density"]["synthetic_fit"]
        if np.isfinite(fit["a"]):
            d = np.linspace(3, 80, 50)
            ax.plot(d, fit["a"] + fit["b"] * np.log10(d), c="r")
        ax.set_title(c)
        ax.set_xlabel("d (m)")
        ax.set_ylabel("log10(n + 1)")
    paths.append(_save(fig, out_dir / "realism_density.png"))

    fig, axes = grid(
        "height profile: z10 / z50 / z90 (share of box height); boxes synthetic, x real"
    )
    for ax, c in zip(axes, classes, strict=False):
        s = [r for r in syn if r.cls == c]
        q = [r for r in real if r.cls == c]
        data = [_col(s, k)[np.isfinite(_col(s, k))] for k in SHAPE_KEYS]
        ax.boxplot(data, showfliers=False)
        ax.set_xticks(range(1, len(SHAPE_KEYS) + 1), list(SHAPE_KEYS))
        for i, k in enumerate(SHAPE_KEYS):
            v = _col(q, k)
            ax.scatter(np.full(len(v), i + 1), v, marker="x", c="k")
        ax.set_title(c)
        ax.set_ylim(0, 1.05)
        ax.tick_params(axis="x", labelsize=7)
    paths.append(_save(fig, out_dir / "realism_shape.png"))
    return paths


def default_real_roots() -> list[Path]:
    """--kitti default: :func:`default_kitti_root` and ``kitti_seq`` beside it where present."""
    root = default_kitti_root()
    if root is None:
        return []
    seq = root.parent / "kitti_seq"
    return [root, seq] if (seq / "training" / "velodyne").is_dir() else [root]


def main(argv: Sequence[str] | None = None) -> int:
    from occjax.config import argument_parser, parse_args
    from occjax.settings import frame_settings

    # --config / --set as every entry point has them: the preset whose ground and occlusion
    # settings the occlusion statistics use (default kitti7_occ, what `make exp` trains on)
    parser = argument_parser("python -m occjax.bench realism", __doc__.split("\n")[0],
                             config_required=False)
    parser.set_defaults(config="kitti7_occ")
    parser.add_argument("--kitti", action="append", default=None, metavar="ROOT",
                        help="real KITTI root, repeatable (default: see docs)")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--synthetic", default=None, help="existing synthetic KITTI root")
    src.add_argument("--frames", type=int, default=160, help="frames to generate (default 160)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed when generating")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("--plot", default=None, metavar="DIR", help="write one PNG per measure")
    parser.add_argument("--no-occlusion", action="store_true",
                        help="leave out the occlusion statistics (the slow part: ~0.2 s a frame)")
    args, config = parse_args(parser, argv)  # ConfigError names the key, before any work
    settings = frame_settings(config)

    roots = [Path(k) for k in args.kitti] if args.kitti else default_real_roots()
    for kitti in roots or [None]:
        if kitti is None or not (kitti / "training" / "velodyne").is_dir():
            print(f"error: real KITTI root not found ({kitti}); pass --kitti ROOT",
                  file=sys.stderr)
            return 2
    start = time.perf_counter()
    tmp = None
    if args.synthetic is None:
        from occjax.synthetic import generate_dataset

        tmp = tempfile.TemporaryDirectory(prefix="occjax-realism-")
        syn_root = generate_dataset(
            Path(tmp.name) / "kitti", args.frames, args.seed, progress=False
        )
    else:
        syn_root = Path(args.synthetic)
    gen_seconds = time.perf_counter() - start
    syn = object_stats(syn_root)
    real = [r._replace(frame_id=f"{root}:{r.frame_id}") for root in roots
            for r in object_stats(root)]
    rep = compare(syn, real)
    rep["synthetic_root"] = None if tmp else str(syn_root)
    rep["kitti_roots"] = [str(r) for r in roots]
    rep["generate_seconds"] = gen_seconds
    if not args.no_occlusion:
        from occjax.bench import occlusion_realism as occ

        start = time.perf_counter()
        syn_occ = occ.object_occlusion(syn_root, settings=settings)
        real_occ = [r._replace(frame_id=f"{root}:{r.frame_id}") for root in roots
                    for r in occ.object_occlusion(root, settings=settings)]
        rep["occlusion"] = occ.compare_occlusion(syn_occ, real_occ)
        rep["occlusion"]["settings"] = {"config": args.config, "overrides": list(args.overrides),
                                        "occlusion": dataclasses.asdict(settings.occlusion)}
        rep["occlusion_seconds"] = time.perf_counter() - start
    if args.plot:
        rep["plots"] = [str(p) for p in plot_report(syn, real, rep, args.plot)]
        if "occlusion" in rep:
            rep["plots"] += [str(p) for p in occ.plot_occlusion(syn_occ, real_occ, args.plot)]
            objects = {"real": occ.to_json_rows(real_occ), "synthetic": occ.to_json_rows(syn_occ)}
            path = Path(args.plot) / "occlusion_objects.json"
            atomic_write_json(path, objects)
            rep["plots"].append(str(path))
    if tmp is not None:
        tmp.cleanup()
    if args.json:
        print(json.dumps(rep, indent=1))
    else:
        print(format_report(rep))
        if "occlusion" in rep:
            print()
            print(occ.format_occlusion(rep["occlusion"]))
        if args.plot:
            print("plots: " + ", ".join(rep["plots"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
