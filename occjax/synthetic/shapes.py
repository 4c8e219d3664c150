"""Class-typical shapes built from convex primitives, in an object's own frame.

Object frame: x forward (along the length), y left (across the width), z up, with the origin on
the ground under the shape's centre. Every builder takes a NumPy ``Generator`` and the target
``(h, w, l)`` (m) drawn by the scene around KITTI's per-class statistics, and returns a
:class:`Shape`. A shape's label box is its exact axis-aligned bounding box in this frame
(:attr:`Shape.lo`, :attr:`Shape.hi`), so the box always bounds the solid tightly; builders are made
so that the box comes out at (close to) the target size.

Materials: each part has a diffuse ``albedo`` (0..1, the reflectance the sensor reports at normal
incidence) and a ``dropout`` probability of giving no return at all (glass, spoked wheels, mesh
fences, foliage).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from occjax.synthetic import primitives as pr
from occjax.synthetic.primitives import CYLINDER, ELLIPSOID, POLY


class Part(NamedTuple):
    kind: int
    row: np.ndarray
    albedo: float
    dropout: float


class Shape(NamedTuple):
    """A solid made of primitives (object frame).

    Attributes:
      name: class or clutter type (e.g. "Car", "tree"); subtype: the variant built.
      kinds: (P,) int8 primitive kinds; rows: (P, PARAM_SIZE) primitive rows.
      albedo, dropout: (P,) float64 materials.
      lo, hi: (3,) exact bounding box of the union of the parts.
    """

    name: str
    subtype: str
    kinds: np.ndarray
    rows: np.ndarray
    albedo: np.ndarray
    dropout: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


def make_shape(name: str, subtype: str, parts: list[Part], *, drop_to_ground: bool = True) -> Shape:
    """Collects parts; ``drop_to_ground`` shifts the solid so that its lowest point is at z = 0."""
    kinds = np.array([p.kind for p in parts], np.int8)
    rows = np.stack([p.row for p in parts])
    bb = pr.bounds_each(kinds, rows)
    lo, hi = bb[:, 0].min(0), bb[:, 1].max(0)
    if drop_to_ground and abs(lo[2]) > 1e-12:
        shift = np.array([0.0, 0.0, -lo[2]])
        rows = np.stack(
            [pr.transform(int(k), r, np.eye(3), shift) for k, r in zip(kinds, rows, strict=True)]
        )
        lo, hi = lo + shift, hi + shift
    return Shape(
        name,
        subtype,
        kinds,
        rows,
        np.array([p.albedo for p in parts]),
        np.array([p.dropout for p in parts]),
        lo,
        hi,
    )


# ------------------------------------------------------------------------------ part helpers


def box(centre, size, albedo, dropout=0.0) -> Part:
    return Part(POLY, pr.poly(pr.box_planes(centre, size)), albedo, dropout)


def prism(profile_xz, half_width_bottom, half_width_top, albedo, dropout=0.0, y_centre=0.0) -> Part:
    """A side-profile prism: convex polygon ``profile_xz`` (V, 2) in x-z, counter-clockwise (x
    right, z up), extruded across y with half width ``half_width_bottom`` at the polygon's lowest
    z and ``half_width_top`` at its highest (tumblehome: sides lean inward)."""
    pts = np.asarray(profile_xz, float)
    planes = []
    for i in range(len(pts)):
        (x0, z0), (x1, z1) = pts[i], pts[(i + 1) % len(pts)]
        n = np.array([z1 - z0, 0.0, -(x1 - x0)])  # outward for counter-clockwise order
        n /= np.linalg.norm(n)
        planes.append([*n, n[0] * x0 + n[2] * z0])
    zb, zt = pts[:, 1].min(), pts[:, 1].max()
    k = (half_width_bottom - half_width_top) / (zt - zb)
    for sign in (1.0, -1.0):
        n = np.array([0.0, sign, k])
        d = half_width_bottom + k * zb + sign * y_centre
        nn = np.linalg.norm(n)
        planes.append([*(n / nn), d / nn])
    return Part(POLY, pr.poly(np.array(planes)), albedo, dropout)


def _cut_plane_xy(a, b, inside_point) -> list[float]:
    """Vertical half-space bounded by the line through a and b (plan, (2,)) holding inside_point."""
    t = b - a
    n = np.array([t[1], -t[0]]) / np.linalg.norm(t)
    if n @ (inside_point - a) > 0:
        n = -n
    return [n[0], n[1], 0.0, float(n @ a)]


def rod(p0, p1, radius, albedo, dropout=0.0) -> Part:
    """A cylinder between two points."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    length = np.linalg.norm(axis)
    return Part(
        CYLINDER, pr.cylinder((p0 + p1) / 2, axis / length, radius, length / 2), albedo, dropout
    )


def wheel(centre, radius, width, albedo=0.05, dropout=0.15) -> Part:
    """A wheel: cylinder with its axis across the object (y)."""
    return Part(CYLINDER, pr.cylinder(centre, (0, 1, 0), radius, width / 2), albedo, dropout)


def blob(centre, radii, albedo, dropout=0.0, pitch=0.0, yaw=0.0) -> Part:
    """An ellipsoid; ``pitch`` tilts its x semi-axis up about y, ``yaw`` turns it about z."""
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    r_pitch = np.array([[cp, 0, -sp], [0, 1, 0], [sp, 0, cp]])
    r_yaw = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Part(ELLIPSOID, pr.ellipsoid(centre, radii, r_yaw @ r_pitch), albedo, dropout)


def _paint(rng) -> float:
    """Car paint albedo: many dark and grey cars, some white/bright."""
    return float(
        np.clip(
            rng.choice(
                [rng.uniform(0.02, 0.12), rng.uniform(0.12, 0.35), rng.uniform(0.35, 0.7)],
                p=[0.35, 0.4, 0.25],
            ),
            0,
            1,
        )
    )


# Glass: the HDL-64E gets few returns from vehicle windows (KITTI's cars, vans and trams show
# hardly any points in the top 30 % of their boxes at range; `python -m occjax.bench realism`).
GLASS_ALBEDO, GLASS_DROPOUT = 0.06, 0.85
VAN_GLASS_DROPOUT, TRUCK_GLASS_DROPOUT, TRAM_GLASS_DROPOUT = 0.8, 0.7, 0.75


# ---------------------------------------------------------------------------------- vehicles


def car(rng, h, w, l) -> Shape:
    sub = str(rng.choice(["sedan", "hatchback", "suv", "wagon"], p=[0.45, 0.25, 0.2, 0.1]))
    paint = _paint(rng)
    tall = sub == "suv"
    clear = rng.uniform(0.17, 0.25) if tall else rng.uniform(0.11, 0.19)
    rw = min(rng.uniform(0.33, 0.38) if tall else rng.uniform(0.29, 0.34), 0.24 * h)
    belt = h * (rng.uniform(0.55, 0.62) if tall else rng.uniform(0.5, 0.58))
    belt = max(belt, 2 * rw + 0.05)
    fh, rh = rng.uniform(0.1, 0.35), rng.uniform(0.05, 0.25)
    body = [
        (-l / 2 + 0.12, clear),
        (l / 2 - 0.2, clear),
        (l / 2, clear + 0.3 * (belt - clear)),
        (l / 2 - fh, belt),
        (-l / 2 + rh, belt),
        (-l / 2, clear + 0.35 * (belt - clear)),
    ]
    cabin = {
        "sedan": ((-0.34, 0.2), (-0.2, -0.02)),
        "hatchback": ((-0.46, 0.18), (-0.42, -0.06)),
        "suv": ((-0.48, 0.22), (-0.46, 0.02)),
        "wagon": ((-0.47, 0.2), (-0.45, -0.03)),
    }[sub]
    (b0, b1), (t0, t1) = cabin
    jitter = rng.uniform(-0.03, 0.03, 4)
    xb0, xb1, xt0, xt1 = ((np.array([b0, b1, t0, t1]) + jitter) * l).tolist()
    xb0, xt0 = max(xb0, -l / 2 + 0.02), max(xt0, -l / 2 + 0.04)
    hw_b, hw_t = w / 2 - rng.uniform(0.02, 0.07), w / 2 - rng.uniform(0.14, 0.24)
    roof = 0.05
    glass_profile = [
        (xb0, belt),
        (xb1, belt),
        (xt1 + (xb1 - xt1) * roof / (h - belt), h - roof),
        (xt0 + (xb0 - xt0) * roof / (h - belt), h - roof),
    ]
    roof_profile = [glass_profile[3], glass_profile[2], (xt1, h), (xt0, h)]
    hw_roof = hw_t + (hw_b - hw_t) * roof / (h - belt)
    tw = rng.uniform(0.18, 0.24)
    ov_f, ov_r = rng.uniform(0.75, 0.95), rng.uniform(0.65, 0.9)
    ov_f, ov_r = max(ov_f, rw + 0.12), max(ov_r, rw + 0.12)
    parts = [
        prism(body, w / 2, w / 2, paint, 0.03),
        prism(glass_profile, hw_b, hw_roof, GLASS_ALBEDO, GLASS_DROPOUT),
        prism(roof_profile, hw_roof, hw_t, paint, 0.03),
    ]
    for x in (l / 2 - ov_f, -l / 2 + ov_r):
        for side in (1, -1):
            parts.append(wheel((x, side * (w / 2 - tw / 2 - 0.02), rw), rw, tw))
    return make_shape("Car", sub, parts)


def _split_prism(profile_xz, z_cuts, hw_at, materials) -> list[Part]:
    """A side-profile prism cut at heights ``z_cuts`` into bands, one material each.

    ``profile_xz``: convex polygon (V, 2) as for :func:`prism`; ``hw_at(z)``: half width (m) at
    height z (linear in z: tumblehome); ``materials``: (albedo, dropout) per band, bottom first.
    """
    pts = np.asarray(profile_xz, float)
    zs = [pts[:, 1].min(), *z_cuts, pts[:, 1].max()]
    parts = []
    for (z0, z1), (alb, drop) in zip(zip(zs[:-1], zs[1:], strict=True), materials, strict=True):
        band = _clip_polygon(pts, 1, z0, z1)
        parts.append(prism(band, hw_at(z0), hw_at(z1), alb, drop))
    return parts


def _clip_polygon(pts: np.ndarray, axis: int, lo: float, hi: float) -> np.ndarray:
    """The part of a convex polygon (V, 2) with coordinate ``axis`` in [lo, hi] (order kept)."""
    out = np.asarray(pts, float)
    for lim, keep_below in ((hi, True), (lo, False)):
        res = []
        for i in range(len(out)):
            p, q = out[i], out[(i + 1) % len(out)]
            p_in = p[axis] <= lim + 1e-12 if keep_below else p[axis] >= lim - 1e-12
            q_in = q[axis] <= lim + 1e-12 if keep_below else q[axis] >= lim - 1e-12
            if p_in:
                res.append(p)
            if p_in != q_in:
                res.append(p + (lim - p[axis]) / (q[axis] - p[axis]) * (q - p))
        out = np.array(res)
    # drop repeated vertices (a cut through a vertex)
    keep = [0] + [i for i in range(1, len(out)) if np.linalg.norm(out[i] - out[i - 1]) > 1e-9]
    out = out[keep]
    if np.linalg.norm(out[0] - out[-1]) <= 1e-9:
        out = out[:-1]
    return out


# Van variants by height (m): (upper height bound, {subtype: probability}). KITTI's Van class spans
# MPVs / people carriers (about 1.7-1.95 m), Transporter-size vans (about 1.95-2.3 m) and
# Sprinter-size high-roof vans (2.3 m and more).
VAN_SUBTYPES = (
    (1.95, {"mpv": 0.6, "minibus": 0.2, "panel": 0.2}),
    (2.3, {"mpv": 0.1, "minibus": 0.4, "panel": 0.5}),
    (np.inf, {"minibus": 0.35, "panel": 0.65}),
)


def _pick(rng, table, value) -> str:
    for bound, probs in table:
        if value < bound:
            names = list(probs)
            return str(rng.choice(names, p=np.array([probs[n] for n in names])))
    raise ValueError(value)


def van(rng, h, w, l) -> Shape:
    """Vans: mpv (long bonnet, glazed sides), minibus (short bonnet, a window band all along),
    panel (cargo van: glazed cab, solid sides); the variant follows the height."""
    sub = _pick(rng, VAN_SUBTYPES, h)
    paint = _paint(rng) if sub != "panel" else rng.uniform(0.3, 0.7)
    clear = rng.uniform(0.15, 0.24)
    rw = min(rng.uniform(0.32, 0.38), 0.2 * h)
    belt = h * (rng.uniform(0.45, 0.52) if sub == "mpv" else rng.uniform(0.4, 0.48))
    belt = max(belt, 2 * rw + 0.05)
    hood = {
        "minibus": rng.uniform(0.2, 0.6),
        "panel": rng.uniform(0.5, 1.0),
        "mpv": rng.uniform(0.7, 1.0),
    }[sub]
    shield = rng.uniform(0.5, 0.9) if sub != "minibus" else rng.uniform(0.25, 0.5)
    body = [
        (-l / 2 + 0.05, clear),
        (l / 2 - 0.15, clear),
        (l / 2, clear + 0.3 * (belt - clear)),
        (l / 2 - 0.12, belt),
        (-l / 2 + 0.03, belt),
        (-l / 2, clear + 0.3 * (belt - clear)),
    ]
    rear_slope = 0.05 if sub != "mpv" else rng.uniform(0.1, 0.3)
    front_b = l / 2 - hood
    x_cab = front_b - shield - rng.uniform(0.9, 1.4)  # behind the front doors
    x_cab = max(x_cab, -l / 2 + rear_slope + 0.6)
    hw_b, hw_t = w / 2 - rng.uniform(0.0, 0.04), w / 2 - rng.uniform(0.05, 0.15)

    def hw_at(z):
        return hw_b + (hw_t - hw_b) * (z - belt) / (h - belt)

    roof = h - rng.uniform(0.08, 0.18)  # window tops
    glass = (GLASS_ALBEDO, VAN_GLASS_DROPOUT)
    top = (paint, 0.03)
    cab = [(x_cab, belt), (front_b, belt), (front_b - shield, h), (x_cab, h)]
    rear = [(-l / 2 + 0.02, belt), (x_cab, belt), (x_cab, h), (-l / 2 + 0.02 + rear_slope, h)]
    parts = [prism(body, w / 2, w / 2, paint, 0.03)]
    parts += _split_prism(cab, [roof], hw_at, [glass, top])
    if sub == "panel":
        if rng.random() < 0.7:  # windows in the rear doors: a glazed band across the back
            x_win = -l / 2 + 0.02 + rear_slope + 0.06
            back = _clip_polygon(rear, 0, -np.inf, x_win)
            parts += _split_prism(back, [belt + 0.15 * (h - belt), roof], hw_at, [top, glass, top])
            rear = _clip_polygon(rear, 0, x_win, np.inf)
        parts.append(prism(rear, hw_b, hw_t, paint, 0.03))
    else:
        parts += _split_prism(rear, [roof], hw_at, [glass, top])
    tw = rng.uniform(0.2, 0.26)
    for x in (
        l / 2 - max(rng.uniform(0.8, 1.0), rw + 0.15),
        -l / 2 + max(rng.uniform(0.8, 1.1), rw + 0.15),
    ):
        for side in (1, -1):
            parts.append(wheel((x, side * (w / 2 - tw / 2 - 0.03), rw), rw, tw))
    return make_shape("Van", sub, parts)


# Truck variants by length (m): rigid trucks up to about 12 m, articulated (semi-trailer) beyond.
TRUCK_SUBTYPES = (
    (8.5, {"box": 0.6, "flatbed": 0.4}),
    (13.0, {"box": 0.55, "flatbed": 0.25, "tanker": 0.2}),
    (np.inf, {"semi": 0.8, "tanker": 0.2}),
)


def truck(rng, h, w, l) -> Shape:
    """Trucks: box, flatbed (with load), tanker (rigid or articulated), semi (tractor and box
    trailer); the variant follows the length. The cab has a window band."""
    sub = _pick(rng, TRUCK_SUBTYPES, l)
    paint = rng.uniform(0.15, 0.7)
    cab_l = rng.uniform(1.6, 2.0) if l < 8.5 else rng.uniform(1.8, 2.6)
    cab_h = h if sub in ("flatbed", "tanker") else min(h, h * rng.uniform(0.8, 0.95))
    cab_h = max(cab_h, 2.2)
    rw = rng.uniform(0.4, 0.47) if l < 8.5 else rng.uniform(0.45, 0.53)
    cab_floor = rng.uniform(0.55, 0.75)
    chassis_top = rng.uniform(1.0, 1.3)
    xf = l / 2
    cab = [
        (xf - cab_l, cab_floor),
        (xf, cab_floor),
        (xf, cab_h - 0.35),
        (xf - rng.uniform(0.15, 0.4), cab_h),
        (xf - cab_l, cab_h),
    ]
    hw_c = (w / 2, w / 2 - rng.uniform(0.0, 0.12))

    def hw_at(z):
        return hw_c[0] + (hw_c[1] - hw_c[0]) * (z - cab_floor) / (cab_h - cab_floor)

    win0 = cab_floor + rng.uniform(0.4, 0.5) * (cab_h - 0.35 - cab_floor)
    parts = _split_prism(
        cab,
        [win0, cab_h - 0.35],
        hw_at,
        [(paint, 0.05), (GLASS_ALBEDO, TRUCK_GLASS_DROPOUT), (paint, 0.05)],
    )
    gap = rng.uniform(0.2, 0.6)
    cargo_x0, cargo_x1 = -l / 2, xf - cab_l - gap
    cargo_l = cargo_x1 - cargo_x0
    cargo_c = (cargo_x0 + cargo_x1) / 2
    chassis_x0 = cargo_x0 + 0.2
    parts.append(
        box(
            ((chassis_x0 + xf - 0.2) / 2, 0, (rw + chassis_top) / 2),
            (xf - 0.2 - chassis_x0, w * 0.6, chassis_top - rw),
            0.1,
            0.05,
        )
    )
    if sub in ("box", "semi"):
        parts.append(
            box(
                (cargo_c, 0, (chassis_top + h) / 2),
                (cargo_l, w, h - chassis_top),
                rng.uniform(0.2, 0.8),
                0.02,
            )
        )
    elif sub == "flatbed":
        parts.append(box((cargo_c, 0, chassis_top + 0.1), (cargo_l, w, 0.2), 0.2, 0.02))
        n_load = int(rng.integers(0, 4))
        x = cargo_x0 + 0.2
        for _ in range(n_load):
            ll = rng.uniform(0.8, 2.5)
            if x + ll > cargo_x1 - 0.1:
                break
            lh = rng.uniform(0.4, max(cab_h - chassis_top - 0.3, 0.5))
            lw = rng.uniform(0.8, w - 0.1)
            parts.append(
                box(
                    (x + ll / 2, 0, chassis_top + 0.2 + lh / 2), (ll, lw, lh), rng.uniform(0.1, 0.6)
                )
            )
            x += ll + rng.uniform(0.1, 0.6)
    else:  # tanker
        r = min(w / 2 - 0.02, (h - chassis_top) / 2)
        parts.append(
            Part(
                CYLINDER,
                pr.cylinder((cargo_c, 0, h - r), (1, 0, 0), r, cargo_l / 2),
                rng.uniform(0.3, 0.8),
                0.02,
            )
        )
    tw_f, tw_r = 0.3, rng.uniform(0.45, 0.6)
    axles = [(xf - cab_l / 2, tw_f)]
    n_rear = int(rng.integers(1, 4)) if sub != "semi" else int(rng.integers(2, 4))
    n_rear = min(n_rear, max(1, int((cargo_l - 1.0) / (2 * rw + 0.25))))
    for i in range(n_rear):
        axles.append((cargo_x0 + 1.0 + rw + i * (2 * rw + 0.25), tw_r))
    if sub == "semi":
        axles.append((cargo_x1 - 0.5 - rw, tw_r))
    for x, tw in axles:
        for side in (1, -1):
            parts.append(wheel((x, side * (w / 2 - tw / 2 - 0.05), rw), rw, tw))
    return make_shape("Truck", sub, parts)


def tram(rng, h, w, l) -> Shape:
    n_seg = int(np.clip(round(l / rng.uniform(7.0, 11.0)), 1, 5))
    gap = 0.2
    seg_l = (l - gap * (n_seg - 1)) / n_seg
    floor = rng.uniform(0.3, 0.55)
    equip = rng.uniform(0.25, 0.5)
    roof_z = h - equip
    win0, win1 = roof_z * rng.uniform(0.33, 0.4), roof_z * rng.uniform(0.78, 0.86)
    paint = rng.uniform(0.3, 0.8)
    nose_cut, nose_len = rng.uniform(0.25, 0.5), rng.uniform(0.8, 1.6)
    parts = []
    for i in range(n_seg):
        x0 = -l / 2 + i * (seg_l + gap)
        x1 = x0 + seg_l
        xc = (x0 + x1) / 2
        for z0, z1, alb, drop in (
            (floor, win0, paint, 0.02),
            (win0, win1, GLASS_ALBEDO, TRAM_GLASS_DROPOUT),
            (win1, roof_z, paint, 0.02),
        ):
            planes = list(pr.box_planes((xc, 0, (z0 + z1) / 2), (seg_l, w, z1 - z0)))
            ends = [(n_seg - 1, x1)] + ([(0, x0)] if n_seg > 1 else [])
            for end, xe in ends:
                if i == end:  # nose: the corners are cut in plan
                    inward = -1.0 if xe == x1 else 1.0
                    for side in (1.0, -1.0):
                        a = np.array([xe, side * (w / 2 - nose_cut)])
                        b = np.array([xe + inward * nose_len, side * w / 2])
                        planes.append(_cut_plane_xy(a, b, np.array([xc, 0.0])))
            parts.append(Part(POLY, pr.poly(np.array(planes)), alb, drop))
        bogie_w = w * 0.8
        for xb in (x0 + 1.5, x1 - 1.5) if seg_l > 5 else (xc,):
            parts.append(box((xb, 0, floor / 2), (2.2, bogie_w, floor), 0.1, 0.1))
    parts.append(
        box(
            (-l / 2 + seg_l / 2, 0, roof_z + equip / 2),
            (rng.uniform(2.0, 4.0), w * 0.6, equip),
            0.3,
        )
    )
    for i in range(1, n_seg):
        if rng.random() < 0.6:
            xc = -l / 2 + i * (seg_l + gap) + seg_l / 2
            parts.append(
                box(
                    (xc, 0, roof_z + equip * 0.4),
                    (rng.uniform(1.5, 3.0), w * 0.5, equip * 0.8),
                    0.3,
                )
            )
        xg = -l / 2 + i * (seg_l + gap) - gap / 2
        parts.append(
            box((xg, 0, (floor + roof_z) / 2), (gap + 0.02, w * 0.85, roof_z - floor - 0.1), 0.1)
        )
    return make_shape("Tram", f"{n_seg}seg", parts)


# -------------------------------------------------------------------------------------- people


def pedestrian(rng, h, w, l) -> Shape:
    # short boxes are people standing (feet apart), the others walk: the box follows the target
    sub = "standing" if l < 0.6 else str(rng.choice(["walking", "backpack"], p=[0.75, 0.25]))
    cloth = rng.uniform(0.05, 0.5)
    legs_alb = rng.uniform(0.04, 0.4)
    r_leg = rng.uniform(0.065, 0.09)
    hip = h * rng.uniform(0.5, 0.54)
    r_head = rng.uniform(0.095, 0.115)
    shoulder_z = h - 2 * r_head - rng.uniform(0.03, 0.07)
    sh = min(rng.uniform(0.18, 0.23), w / 2 - 0.05)
    r_arm = rng.uniform(0.04, 0.05)
    stride = float(np.clip(l - 2 * r_leg, 0.12, 1.1))
    lean = rng.uniform(-0.03, 0.05)
    parts = []
    foot_y = rng.uniform(0.06, 0.12)
    for sign in (1.0, -1.0):
        parts.append(
            rod(
                (0.0, sign * 0.09, hip),
                (sign * stride / 2, sign * foot_y, r_leg),
                r_leg,
                legs_alb,
                0.05,
            )
        )
    parts.append(blob((lean / 2, 0, hip), (0.13, 0.18, 0.14), legs_alb, 0.05))
    torso_h = shoulder_z - hip
    parts.append(
        blob(
            (lean, 0, hip + torso_h * 0.55),
            (rng.uniform(0.12, 0.16), sh, torso_h * 0.6),
            cloth,
            0.05,
        )
    )
    parts.append(
        blob(
            (lean * 1.5, 0, h - r_head),
            (r_head, r_head * 0.9, r_head * 1.1),
            rng.uniform(0.1, 0.4),
            0.05,
        )
    )
    swing = (l / 2 - r_arm) * rng.uniform(0.3, 0.9) if sub == "walking" else rng.uniform(0.0, 0.08)
    hand_y = max(w / 2 - r_arm, sh)
    for sign in (1.0, -1.0):
        parts.append(
            rod(
                (lean, sign * (sh - 0.03), shoulder_z),
                (-sign * swing, sign * hand_y, hip - 0.05),
                r_arm,
                cloth,
                0.05,
            )
        )
    if sub == "backpack":
        parts.append(
            box((lean - 0.19, 0, hip + torso_h * 0.6), (0.16, 0.3, 0.4), rng.uniform(0.05, 0.5))
        )
    return make_shape("Pedestrian", sub, parts)


def cyclist(rng, h, w, l) -> Shape:
    r_w = rng.uniform(0.31, 0.36)
    wb = float(np.clip(l - 2 * r_w, 0.9, 1.25))
    frame_alb = rng.uniform(0.1, 0.6)
    cloth = rng.uniform(0.05, 0.5)
    tube = 0.022
    bb = np.array([-0.02 * wb, 0.0, r_w - 0.05])
    rear = np.array([-wb / 2, 0.0, r_w])
    front = np.array([wb / 2, 0.0, r_w])
    seat = np.array([-wb / 2 + 0.3, 0.0, rng.uniform(0.85, 0.98)])
    head_tube = np.array([wb / 2 - 0.12, 0.0, seat[2] - 0.02])
    bar_hw = max(w / 2, 0.2)  # the handlebar spans the box width
    parts = [wheel(rear, r_w, 0.04, 0.08, 0.65), wheel(front, r_w, 0.04, 0.08, 0.65)]
    for p0, p1 in (
        (bb, seat),
        (bb, head_tube),
        (seat, head_tube),
        (bb, rear),
        (seat, rear),
        (head_tube, front),
    ):
        parts.append(rod(p0, p1, tube, frame_alb, 0.1))
    bar = head_tube + [0.0, 0.0, 0.08]
    parts.append(Part(CYLINDER, pr.cylinder(bar, (0, 1, 0), 0.02, bar_hw), 0.1, 0.1))
    # rider
    hip = seat + [0.0, 0.0, 0.08]
    crank = rng.uniform(0, 2 * np.pi)
    for sign, phase in ((1.0, 0.0), (-1.0, np.pi)):
        pedal = bb + [0.17 * np.cos(crank + phase), sign * 0.12, 0.17 * np.sin(crank + phase)]
        hip_s = hip + [0.0, sign * 0.1, 0.0]
        knee = (hip_s + pedal) / 2 + [0.22, 0.0, 0.08]
        parts.append(rod(hip_s, knee, 0.07, cloth, 0.05))
        parts.append(rod(knee, pedal, 0.055, cloth, 0.05))
    torso_len = max(h - hip[2] - 0.3, 0.35)
    lean = rng.uniform(0.3, 0.8)  # from vertical, rad
    shoulder = hip + torso_len * np.array([np.sin(lean), 0.0, np.cos(lean)])
    parts.append(
        blob(
            (hip + shoulder) / 2,
            (torso_len / 2 + 0.04, 0.18, 0.12),
            cloth,
            0.05,
            pitch=np.pi / 2 - lean,
        )
    )
    r_head = rng.uniform(0.1, 0.12)
    head = shoulder + [0.1 * np.sin(lean), 0.0, 0.0]
    head[2] = max(h - r_head, shoulder[2] + r_head * 0.8)
    parts.append(blob(head, (r_head * 1.1, r_head * 0.95, r_head), rng.uniform(0.1, 0.5), 0.05))
    for sign in (1.0, -1.0):
        parts.append(
            rod(
                shoulder + [0, sign * 0.17, 0],
                bar + [0, sign * (bar_hw - 0.04), 0],
                0.04,
                cloth,
                0.05,
            )
        )
    return make_shape("Cyclist", "bike", parts)


# ---------------------------------------------------------------------------------------- misc


# Misc variants: (probability, l range, w range, h range) in m, drawn uniformly. KITTI's Misc is a
# grab bag (trailers, caravans, containers, booths, columns, boards, carts); the shares and ranges
# are set so that the mean box of the *labelled* ones matches KITTI's Misc mean (l 3.58, w 1.51,
# h 1.91 m; occjax.data.classes.KITTI_SIZE_MEANS): in the scenes small things (carts,
# boards, booths) are labelled less often (hidden behind parked cars, small in the image).
MISC_VARIANTS = {
    "trailer": (0.26, (2.0, 6.5), (1.2, 2.2), (0.6, 2.2)),
    "caravan": (0.10, (4.0, 8.0), (1.9, 2.5), (2.0, 2.7)),
    "container": (0.10, (2.5, 7.0), (1.5, 2.5), (0.8, 2.6)),
    "booth": (0.12, (0.9, 1.8), (0.9, 1.8), (1.9, 2.6)),
    "pillar": (0.07, (0.8, 1.6), (0.8, 1.6), (2.2, 3.2)),
    "board": (0.15, (0.8, 3.0), (0.05, 0.8), (1.0, 2.8)),
    "cart": (0.20, (0.5, 1.8), (0.4, 1.0), (0.7, 1.5)),
}


def misc(rng, h, w, l) -> Shape:
    """Assorted objects KITTI calls Misc, built to the exact box of their variant's own size draw
    (:data:`MISC_VARIANTS`); the target size is not used."""
    names = list(MISC_VARIANTS)
    probs = np.array([MISC_VARIANTS[n][0] for n in names])
    sub = str(rng.choice(names, p=probs / probs.sum()))
    _, lr, wr, hr = MISC_VARIANTS[sub]
    l, w, h = rng.uniform(*lr), rng.uniform(*wr), rng.uniform(*hr)
    alb = rng.uniform(0.1, 0.7)
    parts: list[Part] = []
    if sub in ("trailer", "caravan"):
        rw = rng.uniform(0.25, 0.35)
        base = min(2 * rw + 0.1, 0.45 * h)
        bar_l = min(rng.uniform(0.8, 1.4), 0.3 * l)
        bl = l - bar_l  # body length; the drawbar makes up the rest
        top = h - base
        if sub == "caravan":
            parts.append(box((-bar_l / 2, 0, base + top / 2), (bl, w, top), alb, 0.03))
            win = (rng.uniform(0.3, 0.45) * top, rng.uniform(0.65, 0.8) * top)
            parts.append(  # a window band across the front face
                box(
                    (bl / 2 - bar_l / 2 - 0.01, 0, base + sum(win) / 2),
                    (0.02, w * 0.7, win[1] - win[0]),
                    GLASS_ALBEDO,
                    VAN_GLASS_DROPOUT,
                )
            )
        elif top > 0.8 and rng.random() < 0.6:  # covered (tarpaulin) trailer
            parts.append(box((-bar_l / 2, 0, base + top / 2), (bl, w, top), alb, 0.05))
        else:  # open box with a load
            side_h = min(rng.uniform(0.3, 0.6), top)
            parts.append(box((-bar_l / 2, 0, base + side_h / 2), (bl, w, side_h), alb, 0.03))
            if top - side_h > 0.1:
                ll, lw = bl * rng.uniform(0.4, 0.9), w * rng.uniform(0.5, 0.95)
                parts.append(
                    box(
                        (-bar_l / 2, 0, base + side_h + (top - side_h) / 2),
                        (ll, lw, top - side_h),
                        rng.uniform(0.1, 0.6),
                        0.05,
                    )
                )
        parts.append(box((l / 2 - bar_l / 2, 0, base - 0.05), (bar_l, 0.12, 0.1), 0.1, 0.1))
        n_ax = 1 if bl < 3.2 else 2
        for i in range(n_ax):
            x = -bar_l / 2 + (i - (n_ax - 1) / 2) * (2 * rw + 0.15)
            for side in (1, -1):
                parts.append(wheel((x, side * (w / 2 - 0.12), rw), rw, 0.18))
    elif sub == "container":
        flare = min(rng.uniform(0.0, 0.4), 0.2 * l)
        profile = [(-l / 2 + flare, 0.0), (l / 2 - flare, 0.0), (l / 2, h), (-l / 2, h)]
        parts.append(prism(profile, w / 2, w / 2, alb, 0.03))
    elif sub == "booth":
        parts.append(box((0, 0, h / 2), (l, w, h), alb, 0.03))
    elif sub == "pillar":
        r = min(l, w) / 2
        parts.append(
            Part(
                CYLINDER,
                pr.cylinder((0, 0, (h - 0.2) / 2), (0, 0, 1), r - 0.1, (h - 0.2) / 2),
                alb,
                0.03,
            )
        )
        parts.append(Part(CYLINDER, pr.cylinder((0, 0, h - 0.1), (0, 0, 1), r, 0.1), 0.2, 0.03))
    elif sub == "board":
        bh = h * rng.uniform(0.4, 0.7)
        foot_w = max(w, 0.06)
        parts.append(box((0, 0, h - bh / 2), (l, 0.06, bh), alb, 0.02))
        for side in (1, -1):
            x = side * (l / 2 - 0.05)
            parts.append(rod((x, 0, 0.04), (x, 0, h - bh), 0.04, 0.3))
            parts.append(box((x, 0, 0.02), (0.1, foot_w, 0.04), 0.3))
    else:  # cart: a hand cart / stroller
        rw_ = min(0.15, 0.2 * h)
        parts.append(box((0, 0, rw_ + 0.3 * h), (l * 0.8, w, 0.4 * h), alb, 0.1))
        parts.append(rod((-l * 0.4, 0, 0.7 * h), (-l / 2 + 0.03, 0, h - 0.03), 0.03, 0.2))
        for x in (l * 0.4 - rw_, -l * 0.4 + rw_):
            for side in (1, -1):
                parts.append(wheel((x, side * (w / 2 - 0.03), rw_), rw_, 0.06))
    return make_shape("Misc", sub, parts)


# ------------------------------------------------------------------------------------- clutter


def lamp_post(rng) -> Shape:
    ph = rng.uniform(5.0, 9.0)
    r = rng.uniform(0.08, 0.15)
    arm = rng.uniform(1.0, 2.5)
    parts = [
        Part(
            CYLINDER, pr.cylinder((0, 0, ph / 2), (0, 0, 1), r, ph / 2), rng.uniform(0.2, 0.5), 0.0
        ),
        box((arm / 2, 0, ph - 0.1), (arm, 0.08, 0.08), 0.3),
        box((arm, 0, ph - 0.25), (0.6, 0.3, 0.2), 0.4),
    ]
    return make_shape("clutter", "lamp_post", parts)


def sign_post(rng) -> Shape:
    ph = rng.uniform(2.2, 3.2)
    parts = [Part(CYLINDER, pr.cylinder((0, 0, ph / 2), (0, 0, 1), 0.035, ph / 2), 0.3, 0.0)]
    if rng.random() < 0.5:
        parts.append(
            Part(
                CYLINDER,
                pr.cylinder((0, 0, ph), (1, 0, 0), rng.uniform(0.3, 0.45), 0.015),
                0.8,
                0.0,
            )
        )
    else:
        s = rng.uniform(0.5, 0.9)
        parts.append(box((0, 0, ph), (0.03, s, s), 0.8))
    return make_shape("clutter", "sign_post", parts)


def tree(rng) -> Shape:
    trunk_h = rng.uniform(1.8, 3.5)
    r = rng.uniform(0.1, 0.3)
    cr = rng.uniform(1.2, 3.0)
    cv = rng.uniform(1.2, 3.5)
    parts = [
        Part(
            CYLINDER,
            pr.cylinder((0, 0, trunk_h / 2 + 0.3), (0, 0, 1), r, trunk_h / 2 + 0.3),
            0.3,
            0.0,
        ),
        blob(
            (0, 0, trunk_h + 0.3 + cv * 0.8),
            (cr, cr * rng.uniform(0.8, 1.2), cv),
            rng.uniform(0.3, 0.55),
            0.3,
        ),
    ]
    return make_shape("clutter", "tree", parts)


def bush(rng) -> Shape:
    r = rng.uniform(0.4, 1.5)
    return make_shape(
        "clutter",
        "bush",
        [blob((0, 0, r * 0.7), (r * rng.uniform(1, 2), r, r * 0.8), rng.uniform(0.3, 0.55), 0.25)],
    )


def small_thing(rng) -> Shape:
    sub = str(rng.choice(["bollard", "bin", "bench", "hydrant"]))
    if sub == "bollard":
        bh = rng.uniform(0.6, 1.0)
        parts = [Part(CYLINDER, pr.cylinder((0, 0, bh / 2), (0, 0, 1), 0.08, bh / 2), 0.4, 0.0)]
    elif sub == "bin":
        parts = [box((0, 0, 0.55), (0.6, 0.7, 1.1), rng.uniform(0.05, 0.5))]
    elif sub == "bench":
        parts = [
            box((0, 0, 0.45), (1.8, 0.5, 0.06), 0.3, 0.1),
            box((0, -0.22, 0.7), (1.8, 0.05, 0.4), 0.3, 0.1),
            box((0.8, 0, 0.2), (0.06, 0.45, 0.4), 0.2),
            box((-0.8, 0, 0.2), (0.06, 0.45, 0.4), 0.2),
        ]
    else:
        parts = [Part(CYLINDER, pr.cylinder((0, 0, 0.4), (0, 0, 1), 0.12, 0.4), 0.4, 0.0)]
    return make_shape("clutter", sub, parts)


def wall(length, depth, height, albedo, dropout=0.03, subtype="facade") -> Shape:
    """A long box (building facade, hedge, fence) with its front face along x at y = 0, extending
    to -y (away from the street)."""
    return make_shape(
        "clutter",
        subtype,
        [box((0, -depth / 2, height / 2), (length, depth, height), albedo, dropout)],
        drop_to_ground=False,
    )


CLASS_BUILDERS: dict[str, Callable] = {
    "Car": car,
    "Van": van,
    "Truck": truck,
    "Pedestrian": pedestrian,
    "Cyclist": cyclist,
    "Tram": tram,
    "Misc": misc,
}
