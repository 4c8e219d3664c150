"""The labelled objects of a synthetic street: class, size, zone and a place free of overlap.

See :mod:`.scene` for where each class is placed.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from occjax.data.boxes import project_velo_to_image
from occjax.data.kitti import Calib
from occjax.synthetic import shapes as sh
from occjax.synthetic import terrain as tr
from occjax.synthetic.labels import IMAGE_SIZE
from occjax.synthetic.layout import (
    Placed,
    Street,
    footprint,
    overlaps,
    place,
    placed_box,
    sidewalk,
)
from occjax.synthetic.settings import SceneConfig


def sample_size(rng, cfg: SceneConfig, cls: str) -> tuple[float, float, float]:
    """(h, w, l) target size of an object of class ``cls`` (m).

    Each dimension is normal (``size_stats``, clipped at ``size_clip_sigmas``); the three share
    the pairwise correlation of ``size_correlation`` (0 for the classes it does not name).
    """
    stats = {row[0]: row[1:] for row in cfg.size_stats}[cls]
    rho = dict(cfg.size_correlation).get(cls, 0.0)
    common, own = rng.normal(), rng.normal(size=3)
    z = np.sqrt(rho) * common + np.sqrt(1.0 - rho) * own
    z = np.clip(z, -cfg.size_clip_sigmas, cfg.size_clip_sigmas)
    h, w, l = (float(m + sd * zi) for (m, sd), zi in zip(stats, z, strict=True))
    floor = {
        "Car": (1.2, 1.4, 3.0),
        "Van": (1.6, 1.6, 3.8),
        "Truck": (2.4, 2.1, 5.5),
        "Pedestrian": (1.3, 0.45, 0.3),
        "Cyclist": (1.5, 0.4, 1.4),
        "Tram": (3.0, 2.2, 8.0),
        "Misc": (0.5, 0.5, 0.5),
    }[cls]
    return max(h, floor[0]), max(w, floor[1]), max(l, floor[2])


CROSS_EXTENT = 40.0  # m: how far either side of the road vehicles on the cross street are placed


class _Proposal(NamedTuple):
    s: float
    lateral: float
    yaw_rel: float


def _propose(
    rng, cfg: SceneConfig, zone: str, street: Street, shape: sh.Shape, s_range, parked, peds
):
    """A position (road coordinates) and heading for a shape in a zone, or None if impossible.

    Zones: lane (driving, either direction), parking (along a curb, often in a row with others),
    lot (parking lot off an open side), tracks (tram, near the centreline), side_tracks (tram, on
    its own track bed beside a sidewalk), cross (on the cross
    street, across the road; None without one), sidewalk, crossing (on the road, across it), bike
    (near a curb, along the road).
    """
    t = tr.unpack(street.terrain)
    w_half = (shape.hi[1] - shape.lo[1]) / 2
    l_half = (shape.hi[0] - shape.lo[0]) / 2
    side = 1 if rng.random() < 0.5 else -1
    s = rng.uniform(*s_range)
    if zone == "lane":
        lat = rng.uniform(-t.half_width + 1.4, t.half_width - 1.4)
        yaw = (0.0 if lat < 0 else np.pi) + np.radians(rng.normal(0, 3))
        return _Proposal(s, lat, yaw)
    if zone == "parking":
        lat = side * (t.half_width - w_half - rng.uniform(0.1, 0.4))
        yaw = rng.choice([0.0, np.pi]) + np.radians(rng.normal(0, 2))
        same_side = [p for p in parked if p[0] == side]
        if same_side and rng.random() < cfg.parked_row_probability:
            ref_side, ref_s, ref_half = same_side[int(rng.integers(len(same_side)))]
            direction = 1 if rng.random() < 0.5 else -1
            s = ref_s + direction * (ref_half + l_half + rng.uniform(0.3, 2.0))
        return _Proposal(s, lat, yaw)
    if zone == "lot":
        lots = [i for i, ok in enumerate(street.lots) if ok]
        if not lots:
            return None
        side = (1, -1)[lots[int(rng.integers(len(lots)))]]
        _, outer = sidewalk(street, side)
        lat = side * rng.uniform(outer + 1.0 + w_half, outer + 18.0)
        yaw = rng.choice([np.pi / 2, -np.pi / 2, 0.0, np.pi]) + np.radians(rng.normal(0, 4))
        return _Proposal(s, lat, yaw)
    if zone == "cross":
        room = t.crossing_half_width - w_half - 0.3
        if t.crossing_half_width <= 0 or room <= 0:
            return None
        s = t.crossing_s + rng.uniform(-room, room)
        if not s_range[0] <= s <= s_range[1]:
            return None
        lat = rng.uniform(-CROSS_EXTENT, CROSS_EXTENT)
        yaw = rng.choice([np.pi / 2, -np.pi / 2]) + np.radians(rng.normal(0, 3))
        # along the cross street, which is square to the road's heading at the sensor
        return _Proposal(s, lat, yaw - np.arctan(t.curvature * s))
    if zone == "side_tracks":
        _, outer = sidewalk(street, side)
        lat = side * (outer + w_half + rng.uniform(1.0, 4.0))
        return _Proposal(s, lat, (0.0 if side < 0 else np.pi) + np.radians(rng.normal(0, 1)))
    if zone == "tracks":
        lat = rng.choice([-1.0, 1.0]) * rng.uniform(0.0, 2.0)
        return _Proposal(s, lat, (0.0 if lat < 0 else np.pi) + np.radians(rng.normal(0, 1)))
    if zone == "sidewalk":
        inner, outer = sidewalk(street, side)
        if outer - inner < 2 * w_half + 0.2:
            return None
        if peds and rng.random() < cfg.pedestrian_group_probability:
            ref_s, ref_lat = peds[int(rng.integers(len(peds)))]
            s = ref_s + rng.uniform(-1.6, 1.6)
            lat = ref_lat + rng.uniform(-1.0, 1.0)
            if not inner + w_half < abs(lat) < outer - w_half:
                return None
        else:
            lat = side * rng.uniform(inner + 0.1 + w_half, outer - 0.1 - w_half)
        return _Proposal(s, lat, rng.uniform(-np.pi, np.pi))
    if zone == "crossing":
        lat = rng.uniform(-t.half_width + 0.5, t.half_width - 0.5)
        return _Proposal(
            s, lat, rng.choice([np.pi / 2, -np.pi / 2]) + np.radians(rng.normal(0, 15))
        )
    if zone == "bike":
        lat = side * (t.half_width - rng.uniform(0.6, 1.6))
        return _Proposal(s, lat, (0.0 if side < 0 else np.pi) + np.radians(rng.normal(0, 4)))
    raise ValueError(f"unknown zone {zone!r}")


def _in_image(calib: Calib, xyz: np.ndarray, min_depth: float = 2.0) -> bool:
    u, v, depth = project_velo_to_image(xyz[None], calib)[0]
    return bool(depth >= min_depth and 0 <= u < IMAGE_SIZE[0] and 0 <= v < IMAGE_SIZE[1])


EGO_FOOTPRINT = np.array([-0.3, 0.0, 2.6, 1.1, 0.0])  # around the sensor car, (cx, cy, hl, hw, yaw)


def sample_objects(
    rng, cfg: SceneConfig, street: Street, clutter: list[Placed], calib: Calib
) -> list[Placed]:
    """Objects of the seven classes, in view (labelled) and out of view (for the full scan)."""
    names, shares = zip(*cfg.class_shares, strict=True)
    shares = np.array(shares) / np.sum(shares)
    zones = {c: z for c, z in cfg.class_zones}
    footprints = [EGO_FOOTPRINT] + [footprint(placed_box(p)) for p in clutter if p.zone != "tree"]
    footprints += [
        np.array([p.position[0], p.position[1], 0.35, 0.35, 0.0])
        for p in clutter
        if p.zone == "tree"
    ]
    parked: list = []
    peds: list = []
    placed: list[Placed] = []
    n_in = int(rng.integers(cfg.objects_in_view[0], cfg.objects_in_view[1] + 1))
    n_out = int(rng.integers(cfg.objects_out_of_view[0], cfg.objects_out_of_view[1] + 1))
    for k in range(n_in + n_out):
        in_view = k < n_in
        cls = str(rng.choice(names, p=shares))
        h, w, l = sample_size(rng, cfg, cls)
        shape = sh.CLASS_BUILDERS[cls](rng, h, w, l)
        zone_names, zone_w = zip(*zones[cls], strict=True)
        zone_w = np.array(zone_w) / np.sum(zone_w)
        s_range = (
            (cfg.min_object_range, dict(cfg.max_range_by_class).get(cls, cfg.max_object_range))
            if in_view
            else (-cfg.out_of_view_range, cfg.out_of_view_range)
        )
        for _ in range(40):
            zone = str(rng.choice(zone_names, p=zone_w))
            prop = _propose(rng, cfg, zone, street, shape, s_range, parked, peds)
            if prop is None:
                continue
            p = place(street.terrain, shape, prop.s, prop.lateral, prop.yaw_rel, zone)
            box7 = placed_box(p)
            if _in_image(calib, box7[:3]) != in_view:
                continue
            fp = footprint(box7)
            margin = 0.12 if cls in ("Pedestrian", "Cyclist") else 0.25
            if overlaps(fp, footprints, margin):
                continue
            footprints.append(fp)
            placed.append(p)
            if zone == "parking":
                parked.append((1 if prop.lateral > 0 else -1, prop.s, fp[2]))
            if cls == "Pedestrian" and zone == "sidewalk":
                peds.append((prop.s, prop.lateral))
            break
    return placed


# --------------------------------------------------------------------------------- rendering
