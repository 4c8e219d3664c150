"""A frame in 3D, as one self-contained HTML page (plotly, its JavaScript embedded).

:func:`frame_figure` draws one frame as ``python -m occjax.inspect ROOT --frames ID --html
OUT.html`` computes it (``occjax.frame.occlude_frame``, the pipeline's per-frame path): the scan
(a fixed random subsample, grey by height), the estimated ground as a surface over a polar grid,
each labelled box as a wireframe, and per box its measured, obstacle-occluded and self-occluded
points in three colours; on a synthetic frame also the exact terrain and the hidden surface points
of the ground truth. Every trace has a legend entry (per object, grouped under the object's title;
a click toggles it) and ``meta`` saying what it holds: ``{"kind": ..., "object": label index or
None, "count": points}``. :func:`write_html` writes the page atomically.

Only entry points import this module (it needs plotly, a figure library).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from occjax.data.boxes import box_corners
from occjax.files import atomic_write_bytes
from occjax.occlusion import SOURCE_MEASURED, SOURCE_OBSTACLE, SOURCE_SELF, OccludedObject

MAX_SCAN_POINTS = 40000  # scan points drawn (a fixed random subsample beyond this)
SOURCE_KINDS = {
    SOURCE_MEASURED: "measured",
    SOURCE_OBSTACLE: "obstacle-occluded",
    SOURCE_SELF: "self-occluded",
}
COLOURS = {
    "measured": "#1f77b4",
    "obstacle-occluded": "#d62728",
    "self-occluded": "#ff9f1c",
    "box": "#2ca02c",
    "ground": "#8c6d31",
    "terrain": "#17becf",
    "hidden": "#9467bd",
}
MARKER_SIZE = {"measured": 2.5, "obstacle-occluded": 2.0, "self-occluded": 2.0, "hidden": 1.5}
# the page marks on <body> what plotly drew once it has drawn it, for the headless-browser check:
# data-occjax-traces (traces plotly laid out), data-occjax-webgl ("yes" when the 3D scene has a
# WebGL context)
RENDER_MARK = """
var gd = document.getElementById('{plot_id}');
function occjaxMark() {
  var scene = gd._fullLayout && gd._fullLayout.scene && gd._fullLayout.scene._scene;
  document.body.setAttribute('data-occjax-traces', String((gd._fullData || []).length));
  document.body.setAttribute('data-occjax-webgl', scene && scene.glplot ? 'yes' : 'no');
}
occjaxMark();
gd.on('plotly_afterplot', occjaxMark);
"""


def scan_subsample(n: int, limit: int = MAX_SCAN_POINTS, seed: int = 0) -> np.ndarray:
    """Sorted indices of at most ``limit`` of ``n`` scan points (all of them when n <= limit;
    else a uniform random subset fixed by ``seed``)."""
    if n <= limit:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=limit, replace=False))


def polar_grid(max_range: float, min_range: float = 2.0, num_azimuth: int = 121,
               num_range: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """(x, y), each (num_range, num_azimuth) f64: a polar grid around the sensor, m (ranges
    spaced as a square root, denser near the sensor where the points are)."""
    r = min_range + (max_range - min_range) * np.linspace(0.0, 1.0, num_range) ** 2
    phi = np.linspace(-np.pi, np.pi, num_azimuth)
    return r[:, None] * np.cos(phi)[None], r[:, None] * np.sin(phi)[None]


def box_wireframe(box: np.ndarray) -> list[list[float] | None]:
    """The 12 edges of a (7,) box and a heading line (centre to the front face's centre), as
    line segments of (x, y, z) corners separated by None (a gap in a plotly line)."""
    c = box_corners(np.asarray(box, np.float64)[None])[0]
    front = np.mean(c[[0, 1, 4, 5]], axis=0)  # corners with local x = +l/2
    edges = [(c[a], c[b]) for a, b in ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7),
                                       (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))]
    edges.append((np.asarray(box[:3], np.float64), front))
    rows: list[list[float] | None] = []
    for a, b in edges:
        rows += [a.tolist(), b.tolist(), None]
    return rows


def _xyz(points: np.ndarray) -> dict[str, np.ndarray]:
    """plotly's x, y, z of (K, >=3) points, f32 (written compactly as typed arrays)."""
    p = np.asarray(points, np.float32)
    return {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2]}


def object_points(objects: OccludedObject, row: int) -> dict[str, np.ndarray]:
    """The valid points of box ``row`` by kind: {"measured" | "obstacle-occluded" |
    "self-occluded": (K, 3) f32}."""
    mask = np.asarray(objects.mask[row], bool)
    pts = np.asarray(objects.points[row], np.float32)[mask, :3]
    src = np.asarray(objects.source[row])[mask]
    return {kind: pts[src == code] for code, kind in SOURCE_KINDS.items()}


def frame_figure(
    points: np.ndarray,
    boxes: np.ndarray,
    objects: OccludedObject | None,
    ground_height: Callable[[np.ndarray], np.ndarray],
    records: Sequence[Mapping[str, Any]],
    *,
    title: str,
    true_height: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    hidden: Sequence[np.ndarray] | None = None,
    max_scan_points: int = MAX_SCAN_POINTS,
    seed: int = 0,
):
    """The plotly Figure of one frame (see the module docstring).

    Args:
      points: (N, >=3) scan, velodyne frame, m. boxes: (M, 7) boxes (x, y, z, l, w, h, yaw).
      objects: OccludedObject (host arrays, leading axis >= M, row i = box i), or None for M = 0.
      ground_height: (K, 2) xy -> (K,) estimated ground height, m.
      records: M mappings with ``type``, ``index``, ``distance`` (m) and, for the hover text,
        ``kitti_occluded``, ``ground_z`` and ``box_bottom_z`` where present.
      true_height: (x, y) -> z, the exact terrain (synthetic frames), drawn as its own surface.
      hidden: M arrays (K_i, 3) of ground-truth hidden surface points (synthetic frames).
    """
    import plotly.graph_objects as go

    points = np.asarray(points)
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    traces = []
    keep = scan_subsample(len(points), max_scan_points, seed)
    scan = points[keep]
    z = scan[:, 2]
    lo, hi = (np.percentile(z, [2, 98]) if len(z) else (0.0, 1.0))
    traces.append(go.Scatter3d(
        mode="markers", **_xyz(scan),
        marker={"size": 1.2, "color": z.astype(np.float32), "cmin": float(lo),
                "cmax": float(max(hi, lo + 0.1)), "colorscale": [[0, "#d0d0d0"], [1, "#404040"]]},
        name=f"scan ({len(scan)} of {len(points)} points)", hoverinfo="skip",
        meta={"kind": "scan", "object": None, "count": int(len(scan))},
    ))

    planar = np.hypot(points[:, 0], points[:, 1]) if len(points) else np.zeros(1)
    gx, gy = polar_grid(float(max(np.percentile(planar, 98), 10.0)))
    gz = np.asarray(ground_height(np.stack([gx.ravel(), gy.ravel()], -1)), np.float64)
    surfaces = [("ground", "estimated ground", gz.reshape(gx.shape))]
    if true_height is not None:
        surfaces.append(("terrain", "exact terrain (ground truth)",
                         np.asarray(true_height(gx, gy), np.float64).reshape(gx.shape)))
    for kind, name, height in surfaces:
        traces.append(go.Surface(
            x=gx.astype(np.float32), y=gy.astype(np.float32), z=height.astype(np.float32),
            colorscale=[[0, COLOURS[kind]], [1, COLOURS[kind]]], showscale=False,
            opacity=0.2, name=name, showlegend=True, hoverinfo="z",
            meta={"kind": kind, "object": None, "count": int(height.size)},
        ))

    for i, (box, rec) in enumerate(zip(boxes, records, strict=True)):
        group = f"object {rec['index']}"
        heading = f"#{rec['index']} {rec['type']}, {float(rec['distance']):.1f} m"
        parts = object_points(objects, i) if objects is not None else {}
        hover = "<br>".join([heading] + [f"{k}: {v}" for k, v in rec.items()
                                         if k not in ("frame", "index", "type", "distance")])
        lines = box_wireframe(box)
        traces.append(go.Scatter3d(
            mode="lines", x=[p and p[0] for p in lines], y=[p and p[1] for p in lines],
            z=[p and p[2] for p in lines], line={"color": COLOURS["box"], "width": 3},
            name=f"box ({rec['type']})", legendgroup=group,
            legendgrouptitle={"text": heading}, hovertext=hover, hoverinfo="text",
            meta={"kind": "box", "object": int(rec["index"]), "count": 0},
        ))
        for kind in SOURCE_KINDS.values():
            pts = parts.get(kind, np.zeros((0, 3), np.float32))
            traces.append(go.Scatter3d(
                mode="markers", **_xyz(pts),
                marker={"size": MARKER_SIZE[kind], "color": COLOURS[kind]},
                name=f"{kind} ({len(pts)})", legendgroup=group, hoverinfo="skip",
                meta={"kind": kind, "object": int(rec["index"]), "count": int(len(pts))},
            ))
        if hidden is not None:
            pts = np.asarray(hidden[i], np.float32).reshape(-1, 3)
            traces.append(go.Scatter3d(
                mode="markers", **_xyz(pts),
                marker={"size": MARKER_SIZE["hidden"], "color": COLOURS["hidden"]},
                name=f"hidden surface, ground truth ({len(pts)})", legendgroup=group,
                hoverinfo="skip", visible="legendonly",
                meta={"kind": "hidden", "object": int(rec["index"]), "count": int(len(pts))},
            ))

    fig = go.Figure(traces)
    fig.update_layout(
        title={"text": title, "x": 0.01},
        scene=scene_layout(scan[:, :3], boxes),
        legend={"groupclick": "toggleitem", "itemsizing": "constant", "font": {"size": 11}},
        margin={"l": 0, "r": 0, "t": 40, "b": 0},
        updatemenus=[_kind_buttons(fig_traces=traces)],
    )
    return fig


# the camera's offset from the point it looks at, in the scene's normalised units (the longest
# axis spans 1): behind the sensor (-x), a little to its right (-y) and above
EYE_OFFSET = np.array([-0.4, -0.22, 0.24])


def scene_layout(scan_xyz: np.ndarray, boxes: np.ndarray) -> dict:
    """plotly's 3D scene for a frame: the axes spanning the drawn scan and the boxes, true to
    scale (manual aspect ratio, the longest axis 1), the camera looking at the boxes' mean
    centre (at 10 m ahead of the sensor without boxes) from behind and above the sensor."""
    corners = box_corners(boxes).reshape(-1, 3) if len(boxes) else np.zeros((0, 3))
    every = np.concatenate([np.asarray(scan_xyz, np.float64).reshape(-1, 3), corners,
                            np.zeros((1, 3))])
    lo, hi = every.min(axis=0), every.max(axis=0)
    span = np.maximum(hi - lo, 1.0)
    aspect = span / span.max()
    focus = boxes[:, :3].mean(axis=0) if len(boxes) else np.array([10.0, 0.0, lo[2]])
    # plotly maps the axis ranges onto [-aspect / 2, aspect / 2] in its normalised units
    centre = (focus - (lo + hi) / 2) / span * aspect
    eye = centre + EYE_OFFSET

    def xyz(v):
        return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}

    axes = {f"{a}axis": {"range": [float(lo[i]), float(lo[i] + span[i])], "title": t}
            for i, (a, t) in enumerate(zip("xyz", ("x (m, forward)", "y (m, left)", "z (m)"),
                                           strict=True))}
    return {**axes, "aspectmode": "manual", "aspectratio": xyz(aspect),
            "camera": {"center": xyz(centre), "eye": xyz(eye), "up": xyz((0, 0, 1))}}


def _kind_buttons(fig_traces) -> dict:
    """A menu that shows every trace, or only the scan and ground with one kind of points."""
    kinds = [t.meta["kind"] for t in fig_traces]
    background = {"scan", "ground", "terrain", "box"}
    initial = [t.visible if t.visible is not None else True for t in fig_traces]

    def only(kind):
        return [k in background or k == kind for k in kinds]

    buttons = [{"label": "all", "method": "restyle", "args": [{"visible": initial}]}]
    for kind in (*SOURCE_KINDS.values(), "hidden"):
        if kind in kinds:
            buttons.append({"label": f"{kind} only", "method": "restyle",
                            "args": [{"visible": only(kind)}]})
    return {"type": "buttons", "direction": "right", "x": 0.01, "y": 0.98, "xanchor": "left",
            "buttons": buttons, "showactive": True}


def write_html(fig, path: str | Path) -> Path:
    """Writes ``fig`` as one self-contained page (plotly.js embedded, no network), atomically."""
    html = fig.to_html(include_plotlyjs=True, full_html=True, div_id="occjax-view",
                       post_script=RENDER_MARK, config={"responsive": True})
    path = Path(path)
    atomic_write_bytes(path, html.encode("utf-8"))
    return path
