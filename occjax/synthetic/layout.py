"""The layout of a synthetic street: placed shapes, the street and its ground, the clutter.

See :mod:`.scene` for the scene this draws; :mod:`.objects` places the labelled objects in it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from occjax.synthetic import shapes as sh
from occjax.synthetic import terrain as tr
from occjax.synthetic.settings import SceneConfig


class Placed(NamedTuple):
    """A shape placed in the world: object-frame shape, yaw (rad) and position of its origin."""

    shape: sh.Shape
    yaw: float
    position: np.ndarray  # (3,)
    zone: str


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def placed_box(p: Placed) -> np.ndarray:
    """(7,) velodyne box (centre, l, w, h, yaw) of a placed shape's exact bounding box."""
    centre = rot_z(p.yaw) @ ((p.shape.lo + p.shape.hi) / 2) + p.position
    return np.array([*centre, *(p.shape.hi - p.shape.lo), p.yaw])


def footprint(box7: np.ndarray) -> np.ndarray:
    return np.array([box7[0], box7[1], box7[3] / 2, box7[4] / 2, box7[6]])


def overlaps(fp: np.ndarray, others: list[np.ndarray], margin: float) -> bool:
    """Separating-axis test of rectangle ``fp`` (cx, cy, half l, half w, yaw) against others."""
    if not others:
        return False
    o = np.array(others)
    axes_a = np.array([[np.cos(fp[4]), np.sin(fp[4])], [-np.sin(fp[4]), np.cos(fp[4])]])  # (2, 2)
    ca, sa = np.cos(o[:, 4]), np.sin(o[:, 4])
    axes_b = np.stack([np.stack([ca, sa], -1), np.stack([-sa, ca], -1)], 1)  # (M, 2, 2)
    d = o[:, :2] - fp[:2]
    separated = np.zeros(len(o), bool)
    ha = fp[2:4] + margin
    for k in range(2):  # axes of fp
        ax = axes_a[k]
        ra = ha[k]
        rb = np.abs(axes_b[:, 0] @ ax) * o[:, 2] + np.abs(axes_b[:, 1] @ ax) * o[:, 3]
        separated |= np.abs(d @ ax) > ra + rb
    for k in range(2):  # axes of the others
        ax = axes_b[:, k]  # (M, 2)
        ra = np.abs(ax @ axes_a[0]) * ha[0] + np.abs(ax @ axes_a[1]) * ha[1]
        rb = o[:, 2 + k]
        separated |= np.abs(np.einsum("ij,ij->i", d, ax)) > ra + rb
    return not bool(np.all(separated))


class Street(NamedTuple):
    terrain: np.ndarray  # (TERRAIN_SIZE,)
    side_kinds: tuple[str, str]  # left, right
    lots: tuple[bool, bool]


def sample_street(rng: np.random.Generator, cfg: SceneConfig) -> Street:
    w = rng.uniform(*cfg.road_half_width)
    if rng.random() < 0.7:
        offset = -rng.uniform(0.5, max(w - 1.6, 0.6))  # right-hand traffic: ego right of centre
    else:
        offset = rng.uniform(-1.0, 1.0)
    und = []
    for _ in range(tr.NUM_UNDULATIONS):
        lam = rng.uniform(*cfg.undulation_wavelength)
        ang = rng.uniform(0, 2 * np.pi)
        k = 2 * np.pi / lam
        und.append(
            [
                rng.uniform(*cfg.undulation_amplitude) / tr.NUM_UNDULATIONS * 1.5,
                k * np.cos(ang),
                k * np.sin(ang),
                rng.uniform(0, 2 * np.pi),
            ]
        )
    t = tr.Terrain(
        z0=-cfg.sensor.height,
        gx=float(np.clip(rng.normal(0, cfg.max_slope / 2), -cfg.max_slope, cfg.max_slope)),
        gy=float(np.clip(rng.normal(0, cfg.max_slope / 4), -cfg.max_slope / 2, cfg.max_slope / 2)),
        heading=np.radians(rng.uniform(-cfg.max_heading, cfg.max_heading)),
        offset=offset,
        curvature=rng.uniform(-cfg.max_curvature, cfg.max_curvature),
        half_width=w,
        sidewalk_left=rng.uniform(*cfg.sidewalk_width),
        sidewalk_right=rng.uniform(*cfg.sidewalk_width),
        curb_left=rng.uniform(*cfg.curb_height),
        curb_right=rng.uniform(*cfg.curb_height),
        curb_ramp=0.05,
        camber=rng.uniform(0.0, 0.12),
        verge_slope=rng.uniform(-0.1, 0.3),
        verge_max=rng.uniform(0.1, 1.0),
        undulations=np.array(und),
        albedo_road=rng.uniform(0.18, 0.35),
        albedo_sidewalk=rng.uniform(0.25, 0.4),
        albedo_verge=rng.uniform(0.3, 0.5),
    )
    if rng.random() < cfg.crossing_probability:
        t = t._replace(
            crossing_s=rng.uniform(*cfg.crossing_s),
            crossing_half_width=rng.uniform(*cfg.crossing_half_width),
        )
    names, probs = zip(*cfg.side_kinds, strict=True)
    probs = np.array(probs) / np.sum(probs)
    kinds = tuple(str(rng.choice(names, p=probs)) for _ in range(2))
    lots = tuple(k == "open" and rng.random() < 0.6 for k in kinds)
    return Street(tr.pack(t), kinds, lots)


def place(
    terrain: np.ndarray, shape: sh.Shape, s: float, lateral: float, yaw_rel: float, zone: str
) -> Placed:
    xy = tr.from_road(terrain, s, lateral)
    _, heading = tr.road_frame(terrain, s)
    z = float(tr.terrain_height(terrain, xy[0], xy[1]))
    return Placed(shape, float(heading + yaw_rel), np.array([xy[0], xy[1], z]), zone)


def sidewalk(street: Street, side: int) -> tuple[float, float]:
    """(inner, outer) |lateral| of the sidewalk on side +1 (left) or -1 (right)."""
    t = tr.unpack(street.terrain)
    width = t.sidewalk_left if side > 0 else t.sidewalk_right
    return t.half_width, t.half_width + width


def crossing_gap(street: Street, margin: float = 0.5) -> tuple[float, float] | None:
    """(start, end) road coordinate s of the cross street grown by ``margin`` m, or None."""
    t = tr.unpack(street.terrain)
    if t.crossing_half_width <= 0:
        return None
    return (
        t.crossing_s - t.crossing_half_width - margin,
        t.crossing_s + t.crossing_half_width + margin,
    )


def _fit_before_gap(s: float, length: float, gap, min_length: float = 3.0):
    """(length, None) of a row segment from s kept clear of the gap, or (None, s to resume at)."""
    if gap is None or s + length <= gap[0] or s >= gap[1]:
        return length, None
    if gap[0] - s >= min_length:
        return gap[0] - s, None
    return None, gap[1]


def _s_extent(terrain: np.ndarray, p: Placed) -> tuple[float, float]:
    """(min, max) road coordinate s of the corners of a placed shape's footprint."""
    b = placed_box(p)
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], float) / 2 * b[3:5]
    xy = b[:2] + corners @ rot_z(b[6])[:2, :2].T
    s, _ = tr.road_coordinates(terrain, xy[:, 0], xy[:, 1])
    return float(s.min()), float(s.max())


def _wall_clear_of(terrain, gap, s, length, lat, flip, zone, build) -> list[Placed]:
    """``[wall]``: ``build(length)`` placed along s..s + length at ``lat``, trimmed at its end
    towards the cross street until no corner lies in ``gap`` (the road bends, walls follow it);
    ``[]`` if less than 3 m remain."""
    for _ in range(4):
        p = place(terrain, build(length), s + length / 2, lat, flip, zone)
        if gap is None:
            return [p]
        lo, hi = _s_extent(terrain, p)
        if hi <= gap[0] or lo >= gap[1]:
            return [p]
        if s + length / 2 < (gap[0] + gap[1]) / 2:
            length -= hi - gap[0] + 0.01
        else:
            cut = gap[1] - lo + 0.01
            s, length = s + cut, length - cut
        if length < 3.0:
            return []
    return []


def sample_clutter(rng: np.random.Generator, cfg: SceneConfig, street: Street) -> list[Placed]:
    """Unlabelled background: facades, hedges, fences, trees, poles and street furniture."""
    out: list[Placed] = []
    terrain = street.terrain
    gap = crossing_gap(street)
    for side_idx, side in enumerate((1, -1)):
        inner, outer = sidewalk(street, side)
        kind = street.side_kinds[side_idx]
        flip = np.pi if side > 0 else 0.0  # wall bodies extend away from the street
        s = -90.0 + rng.uniform(0, 10)
        while s < 90.0:
            if kind == "buildings":
                length, resume = _fit_before_gap(s, rng.uniform(8, 35), gap)
                if length is None:
                    s = resume + rng.uniform(0.0, 1.0)
                    continue
                dims = (rng.uniform(6, 14), rng.uniform(4, 18), rng.uniform(0.1, 0.5))
                setback = rng.uniform(0.0, 2.5) if rng.random() < 0.6 else rng.uniform(2.5, 12.0)
                lat = side * (outer + setback)
                out += _wall_clear_of(
                    terrain, gap, s, length, lat, flip, "facade", lambda n, d=dims: sh.wall(n, *d)
                )
                s += length + (rng.uniform(0.0, 1.0) if rng.random() < 0.6 else rng.uniform(3, 15))
            elif kind == "vegetation":
                length, resume = _fit_before_gap(s, rng.uniform(5, 25), gap)
                if length is None:
                    s = resume + rng.uniform(0.0, 1.0)
                    continue
                dims = (rng.uniform(0.6, 1.5), rng.uniform(0.8, 2.0), rng.uniform(0.3, 0.5))
                out += _wall_clear_of(
                    terrain,
                    gap,
                    s,
                    length,
                    side * (outer + 0.1),
                    flip,
                    "hedge",
                    lambda n, d=dims: sh.wall(n, *d, dropout=0.25, subtype="hedge"),
                )
                for ts in np.arange(s, s + length, rng.uniform(4, 10)):
                    lat = side * (outer + rng.uniform(1.5, 6))
                    out.append(
                        place(terrain, sh.tree(rng), ts, lat, rng.uniform(0, 2 * np.pi), "tree")
                    )
                s += length + rng.uniform(1, 8)
            else:
                length, resume = _fit_before_gap(s, rng.uniform(10, 40), gap)
                if length is None:
                    s = resume + rng.uniform(0.0, 1.0)
                    continue
                if not street.lots[side_idx] and rng.random() < 0.5:
                    dims = (0.05, rng.uniform(1.0, 2.0), rng.uniform(0.2, 0.5))
                    out += _wall_clear_of(
                        terrain,
                        gap,
                        s,
                        length,
                        side * (outer + 0.5),
                        flip,
                        "fence",
                        lambda n, d=dims: sh.wall(n, *d, dropout=0.6, subtype="fence"),
                    )
                s += length + rng.uniform(2, 10)
        if rng.random() < 0.6:  # street trees at the curb
            for ts in np.arange(-70 + rng.uniform(0, 10), 70, rng.uniform(*cfg.tree_spacing)):
                out.append(
                    place(
                        terrain,
                        sh.tree(rng),
                        ts,
                        side * (inner + rng.uniform(0.4, 0.9)),
                        rng.uniform(0, 2 * np.pi),
                        "tree",
                    )
                )
        if rng.random() < 0.7:
            for ts in np.arange(-70 + rng.uniform(0, 20), 70, rng.uniform(*cfg.lamp_spacing)):
                yaw = np.pi / 2 if side > 0 else -np.pi / 2  # arm over the street
                out.append(
                    place(terrain, sh.lamp_post(rng), ts, side * (inner + 0.4), -yaw, "lamp")
                )
        for _ in range(int(rng.integers(0, 4))):
            out.append(
                place(
                    terrain,
                    sh.sign_post(rng),
                    rng.uniform(-60, 60),
                    side * (inner + 0.3),
                    rng.choice([0.0, np.pi]),
                    "sign",
                )
            )
        for _ in range(int(rng.integers(*cfg.small_clutter_per_side))):
            thing = sh.small_thing(rng) if rng.random() < 0.7 else sh.bush(rng)
            lat = side * rng.uniform(inner + 0.3, max(outer - 0.3, inner + 0.4))
            out.append(
                place(
                    terrain,
                    thing,
                    rng.uniform(-60, 60),
                    lat,
                    rng.uniform(0, 2 * np.pi),
                    "furniture",
                )
            )
    if gap is not None:  # poles, trees and furniture keep clear of the cross street
        pos = np.array([p.position[:2] for p in out]).reshape(-1, 2)
        s_pos, _ = tr.road_coordinates(terrain, pos[:, 0], pos[:, 1])
        walls = np.array([p.zone in ("facade", "hedge", "fence") for p in out], bool)
        keep = walls | (s_pos < gap[0]) | (s_pos > gap[1])
        out = [p for p, k in zip(out, keep, strict=True) if k]
    return out
