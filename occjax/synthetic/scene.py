"""One synthetic street scene: layout, objects, clutter, lidar scan, KITTI labels and ground truth.

Everything about a frame follows from ``(seed, frame index, SceneConfig)`` through
:func:`render_frame`; nothing depends on how many frames are generated together.

Scene: a street (see :mod:`terrain`) whose centreline runs near the sensor's +x axis, in half of
the frames with a cross street ahead. Buildings, hedges, fences or open ground line both sides
(leaving the cross street free); lamp posts, sign posts, trees, bins, bollards and benches stand on
the sidewalks (all of it unlabelled "clutter"). Labelled objects of the seven classes are placed
where they occur: vehicles in lanes, parked in rows along the curbs (and in parking lots off open
sides) and crossing at the intersection, trams on the centre tracks, beside the street or
crossing, pedestrians on sidewalks (in groups) or crossing, cyclists at the road edge, misc things
on sidewalks and in parking lanes. Objects are drawn with the configured class shares in the
camera's field of view (and a few more elsewhere, so that the 360 deg scan is full), sizes drawn
around KITTI's per-class statistics (shape variants follow the size: MPVs are low vans,
semi-trailers long trucks), without overlap.

Sensor: a Velodyne HDL-64E at the origin, 1.73 m above the ground; each ray returns its nearest
hit (analytic ray casting), subject to range limits, a detection probability that falls with
range, darkness and grazing incidence, material dropout (glass, spokes, foliage), random dropout
and Gaussian range noise. Reflectance is the surface albedo shaded by incidence, plus noise.

Labels (KITTI's ``label_2`` format, no DontCare): like KITTI's annotators, who label what they
can see in the image (and mark far, barely visible objects DontCare), an object is labelled when
its box is at most ``max_truncation`` outside the image, it lies within ``label_range``, at least
``min_visible_share`` of it is visible and its visible part covers at least ``min_visible_area``
px of the image (visible share x area of its 2D box); in the rectified camera frame of a fixed
KITTI calibration. ``truncated`` is the share of the box's
volume (a 5^3 grid of points) outside the image. ``occluded`` is measured from the sensor (0.3 m
behind the camera): a grid of ``visibility_rays`` directions (32 x 24, much finer than the lidar,
so that it does not depend on range) spans the object's angular extent; the object is cast alone
(ground kept, nothing else) and in the scene, and the hidden share is ``1 - seen / alone`` over
the rays that hit it alone. Level 0 for a share below ``occlusion_thresholds[0]``, 1 below
``[1]``, 2 below ``[2]``, else 3 (also 3 when no ray reaches it). Defaults (0.1, 0.5, 0.9): under
10 % hidden "fully visible", up to half "partly", up to 90 % "largely", beyond "unknown".

Ground truth per frame (see :data:`generate.GROUNDTRUTH_KEYS`): the ground's parameters, every
primitive, which object / primitive each scan point hit, each object's tight box, visibility
counts (fine rays and lidar rays), and the *hidden points*: where the lidar's rays would meet each
labelled object cast alone but something else is nearer in the scene (noise-free).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from occjax.data.boxes import boxes_to_camera, project_velo_to_image
from occjax.data.classes import CLASSES_7, KITTI_SIZE_STATS, PAPER_TEST_SHARES
from occjax.data.kitti import Calib, ObjectLabel
from occjax.synthetic import raycast as rc
from occjax.synthetic import shapes as sh
from occjax.synthetic import terrain as tr

GENERATOR_VERSION = "4"

# KITTI's calibration of drive 2011_09_26 (the common object-benchmark calibration).
KITTI_P2 = np.array(
    [
        [7.070493e02, 0.0, 6.040814e02, 4.575831e01],
        [0.0, 7.070493e02, 1.805066e02, -3.454157e-01],
        [0.0, 0.0, 1.0, 4.981016e-03],
    ]
)
KITTI_R0_RECT = np.array(
    [
        [9.999128e-01, 1.009263e-02, -8.511932e-03],
        [-1.012729e-02, 9.999406e-01, -4.037671e-03],
        [8.470675e-03, 4.123522e-03, 9.999556e-01],
    ]
)
KITTI_TR_VELO_TO_CAM = np.array(
    [
        [6.927964e-03, -9.999722e-01, -2.757829e-03, -2.457729e-02],
        [-1.162982e-03, 2.749836e-03, -9.999955e-01, -6.127237e-02],
        [9.999753e-01, 6.931141e-03, -1.143899e-03, -3.321029e-01],
    ]
)
IMAGE_SIZE = (1242, 375)  # width, height, px

GROUND_ID, CLUTTER_ID = -1, -2  # point_object codes besides object ids >= 0


def kitti_calib() -> Calib:
    """The fixed KITTI-typical calibration every synthetic frame uses."""
    return Calib(
        P2=KITTI_P2.copy(), R0_rect=KITTI_R0_RECT.copy(), Tr_velo_to_cam=KITTI_TR_VELO_TO_CAM.copy()
    )


# -------------------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class SensorConfig:
    """The simulated Velodyne HDL-64E (angles in degrees, lengths in m).

    Beams: two blocks of ``beams_per_block`` lasers evenly spaced over ``upper_block`` and
    ``lower_block`` (first, last elevation). Detection probability of a return from a surface of
    albedo ``a`` at range ``r`` and incidence angle ``i`` (from the normal) is
    ``(1 - dropout) * (1 - material dropout) * sigmoid(ln(a cos(i) (r_ref / r)^2 / a_ref) /
    detect_softness)`` with ``a_ref = detect_albedo_ref``, ``r_ref = detect_range_ref``.
    """

    upper_block: tuple[float, float] = (2.0, -8.33)
    lower_block: tuple[float, float] = (-8.83, -24.9)
    beams_per_block: int = 32
    azimuth_resolution: float = 0.18  # KITTI's scans: median step 0.179 deg within a ring
    height: float = 1.73
    min_range: float = 2.5
    max_range: float = 80.0
    range_noise_std: float = 0.02
    dropout: float = 0.03
    detect_albedo_ref: float = 0.005
    detect_range_ref: float = 50.0
    detect_softness: float = 0.5
    reflectance_noise_std: float = 0.03

    def elevations(self) -> np.ndarray:
        """(2 * beams_per_block,) beam elevations, deg, ascending."""
        up = np.linspace(*self.upper_block, self.beams_per_block)
        low = np.linspace(*self.lower_block, self.beams_per_block)
        return np.sort(np.concatenate([up, low]))


# Class shares of the paper's test set, as (class, share) pairs.
PAPER_CLASS_SHARES = tuple(PAPER_TEST_SHARES.items())

# Where each class is placed: (zone, weight). Zones are described in _propose().
CLASS_ZONES = (
    ("Car", (("lane", 0.3), ("parking", 0.45), ("lot", 0.13), ("cross", 0.12))),
    ("Van", (("lane", 0.35), ("parking", 0.45), ("lot", 0.08), ("cross", 0.12))),
    ("Truck", (("lane", 0.5), ("parking", 0.3), ("cross", 0.2))),
    ("Pedestrian", (("sidewalk", 0.8), ("crossing", 0.2))),
    ("Cyclist", (("bike", 0.75), ("sidewalk", 0.25))),
    ("Tram", (("tracks", 0.6), ("side_tracks", 0.2), ("cross", 0.2))),
    ("Misc", (("parking", 0.35), ("sidewalk", 0.65))),
)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Every setting of the synthetic scenes (lengths m, angles deg unless named otherwise).

    Objects: ``objects_in_view`` (min, max) objects drawn with their centre in the camera image
    between ``min_object_range`` and ``max_object_range`` ahead along the road (less for the
    classes in ``max_range_by_class``: people beyond ~40 m are a few pixels tall in KITTI's
    images), ``objects_out_of_view`` more within ``out_of_view_range`` elsewhere; classes by
    ``class_shares``; sizes from ``size_stats`` (normal, clipped at ``size_clip_sigmas``, the
    dimensions correlated by ``size_correlation``: long vans are also tall); zones by
    ``class_zones``; parked vehicles join a row with ``parked_row_probability``, pedestrians a
    group with ``pedestrian_group_probability``. Labels: ``max_truncation``, ``label_range``,
    ``min_visible_share``, ``min_visible_area``, ``occlusion_thresholds``, ``visibility_rays``
    (see the module docstring). Street: ranges (min, max) drawn uniformly per frame; with
    ``crossing_probability`` a cross street (half width ``crossing_half_width``) meets it at
    ``crossing_s`` ahead, with vehicles and trams crossing (zone "cross"). ``val_fraction``:
    chance of each frame to go to ImageSets/val.txt.

    Difficulty (not tuned to any model): range up to 70 m (85 m for trams, as far as KITTI labels
    them), the real sensor's sparsity, parked rows and clutter for occlusion, and
    shape variants whose sizes overlap between classes (SUVs and wagons against minivans, small
    trucks against vans, box trucks against short trams, carts and booths against people).
    """

    sensor: SensorConfig = SensorConfig()
    class_shares: tuple[tuple[str, float], ...] = PAPER_CLASS_SHARES
    size_stats: tuple = KITTI_SIZE_STATS
    size_clip_sigmas: float = 2.0
    size_correlation: tuple[tuple[str, float], ...] = (("Van", 0.5), ("Truck", 0.5))
    class_zones: tuple = CLASS_ZONES
    objects_in_view: tuple[int, int] = (9, 20)
    objects_out_of_view: tuple[int, int] = (4, 10)
    min_object_range: float = 4.0
    max_object_range: float = 70.0
    max_range_by_class: tuple[tuple[str, float], ...] = (
        ("Pedestrian", 40.0),
        ("Cyclist", 45.0),
        ("Tram", 85.0),
    )
    out_of_view_range: float = 35.0
    parked_row_probability: float = 0.7
    pedestrian_group_probability: float = 0.4
    max_truncation: float = 0.9
    min_visible_share: float = 0.02
    min_visible_area: float = 250.0
    visibility_rays: tuple[int, int] = (32, 24)
    label_range: float = 85.0
    occlusion_thresholds: tuple[float, float, float] = (0.1, 0.5, 0.9)
    # street
    road_half_width: tuple[float, float] = (4.0, 9.0)
    sidewalk_width: tuple[float, float] = (1.5, 5.0)
    curb_height: tuple[float, float] = (0.08, 0.2)
    max_slope: float = 0.05
    undulation_amplitude: tuple[float, float] = (0.02, 0.12)
    undulation_wavelength: tuple[float, float] = (10.0, 60.0)
    max_curvature: float = 0.006
    max_heading: float = 6.0
    side_kinds: tuple[tuple[str, float], ...] = (
        ("buildings", 0.45),
        ("vegetation", 0.25),
        ("open", 0.3),
    )
    tree_spacing: tuple[float, float] = (8.0, 25.0)
    lamp_spacing: tuple[float, float] = (20.0, 40.0)
    small_clutter_per_side: tuple[int, int] = (1, 8)
    crossing_probability: float = 0.5
    crossing_s: tuple[float, float] = (12.0, 65.0)
    crossing_half_width: tuple[float, float] = (4.0, 8.0)
    val_fraction: float = 0.25

    def __post_init__(self):
        names = [n for n, _ in self.class_shares]
        if sorted(names) != sorted(CLASSES_7):
            raise ValueError(f"class_shares must name each of {CLASSES_7} once, got {names}")
        if any(s < 0 for _, s in self.class_shares) or sum(s for _, s in self.class_shares) <= 0:
            raise ValueError(
                f"class_shares must be non-negative with a positive sum: {self.class_shares}"
            )
        lo, hi = self.objects_in_view
        if not 0 <= lo <= hi:
            raise ValueError(f"objects_in_view must be 0 <= min <= max, got {self.objects_in_view}")
        t = self.occlusion_thresholds
        if not 0 < t[0] < t[1] < t[2] <= 1:
            raise ValueError(f"occlusion_thresholds must increase within (0, 1], got {t}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if not 0 <= self.crossing_probability <= 1:
            raise ValueError(
                f"crossing_probability must be in [0, 1], got {self.crossing_probability}"
            )
        if any(not 0 <= r < 1 for _, r in self.size_correlation):
            raise ValueError(f"size_correlation must be in [0, 1), got {self.size_correlation}")
        if self.min_visible_area < 0:
            raise ValueError(f"min_visible_area must be >= 0, got {self.min_visible_area}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SceneConfig:
        d = dict(d)
        sensor = SensorConfig(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in d.pop("sensor").items()}
        )

        def tup(v):
            return tuple(tup(x) for x in v) if isinstance(v, list | tuple) else v

        return cls(sensor=sensor, **{k: tup(v) for k, v in d.items()})


def frame_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
    """The generator of frame ``index`` (stream 0: the scene; 1: its train/val assignment)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), int(stream)]))


def occlusion_level(hidden_fraction: float, rays_alone: int, thresholds) -> int:
    """KITTI occlusion level 0..3 from the share of the object hidden from the sensor."""
    if rays_alone == 0:
        return 3
    for level, limit in enumerate(thresholds):
        if hidden_fraction < limit:
            return level
    return 3


# ------------------------------------------------------------------------------- scene layout


class Placed(NamedTuple):
    """A shape placed in the world: object-frame shape, yaw (rad) and position of its origin."""

    shape: sh.Shape
    yaw: float
    position: np.ndarray  # (3,)
    zone: str


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def placed_box(p: Placed) -> np.ndarray:
    """(7,) velodyne box (centre, l, w, h, yaw) of a placed shape's exact bounding box."""
    centre = _rot_z(p.yaw) @ ((p.shape.lo + p.shape.hi) / 2) + p.position
    return np.array([*centre, *(p.shape.hi - p.shape.lo), p.yaw])


def _footprint(box7: np.ndarray) -> np.ndarray:
    return np.array([box7[0], box7[1], box7[3] / 2, box7[4] / 2, box7[6]])


def _overlaps(fp: np.ndarray, others: list[np.ndarray], margin: float) -> bool:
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


def _place(
    terrain: np.ndarray, shape: sh.Shape, s: float, lateral: float, yaw_rel: float, zone: str
) -> Placed:
    xy = tr.from_road(terrain, s, lateral)
    _, heading = tr.road_frame(terrain, s)
    z = float(tr.terrain_height(terrain, xy[0], xy[1]))
    return Placed(shape, float(heading + yaw_rel), np.array([xy[0], xy[1], z]), zone)


def _sidewalk(street: Street, side: int) -> tuple[float, float]:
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
    xy = b[:2] + corners @ _rot_z(b[6])[:2, :2].T
    s, _ = tr.road_coordinates(terrain, xy[:, 0], xy[:, 1])
    return float(s.min()), float(s.max())


def _wall_clear_of(terrain, gap, s, length, lat, flip, zone, build) -> list[Placed]:
    """``[wall]``: ``build(length)`` placed along s..s + length at ``lat``, trimmed at its end
    towards the cross street until no corner lies in ``gap`` (the road bends, walls follow it);
    ``[]`` if less than 3 m remain."""
    for _ in range(4):
        p = _place(terrain, build(length), s + length / 2, lat, flip, zone)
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
        inner, outer = _sidewalk(street, side)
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
                        _place(terrain, sh.tree(rng), ts, lat, rng.uniform(0, 2 * np.pi), "tree")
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
                    _place(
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
                    _place(terrain, sh.lamp_post(rng), ts, side * (inner + 0.4), -yaw, "lamp")
                )
        for _ in range(int(rng.integers(0, 4))):
            out.append(
                _place(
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
                _place(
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
        _, outer = _sidewalk(street, side)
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
        _, outer = _sidewalk(street, side)
        lat = side * (outer + w_half + rng.uniform(1.0, 4.0))
        return _Proposal(s, lat, (0.0 if side < 0 else np.pi) + np.radians(rng.normal(0, 1)))
    if zone == "tracks":
        lat = rng.choice([-1.0, 1.0]) * rng.uniform(0.0, 2.0)
        return _Proposal(s, lat, (0.0 if lat < 0 else np.pi) + np.radians(rng.normal(0, 1)))
    if zone == "sidewalk":
        inner, outer = _sidewalk(street, side)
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
    footprints = [EGO_FOOTPRINT] + [_footprint(placed_box(p)) for p in clutter if p.zone != "tree"]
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
            p = _place(street.terrain, shape, prop.s, prop.lateral, prop.yaw_rel, zone)
            box7 = placed_box(p)
            if _in_image(calib, box7[:3]) != in_view:
                continue
            fp = _footprint(box7)
            margin = 0.12 if cls in ("Pedestrian", "Cyclist") else 0.25
            if _overlaps(fp, footprints, margin):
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


def image_extent(
    box7: np.ndarray, calib: Calib
) -> tuple[float, tuple[float, float, float, float] | None]:
    """(truncation, 2D box or None) of a velodyne box in the image.

    Truncation is the share of a 5x5x5 grid of points through the box (corners included) that does
    not project into the image (behind the camera counts as outside). The 2D box bounds the
    projections of the grid points in front of the camera, clipped to the image.
    """
    g = np.linspace(-0.5, 0.5, 5)
    local = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) * box7[3:6]
    c, s = np.cos(box7[6]), np.sin(box7[6])
    pts = np.column_stack(
        [c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]]
    )
    pts = pts + box7[:3]
    uvd = project_velo_to_image(pts, calib)
    front = uvd[:, 2] > 0.1
    inside = (
        front
        & (uvd[:, 0] >= 0)
        & (uvd[:, 0] < IMAGE_SIZE[0])
        & (uvd[:, 1] >= 0)
        & (uvd[:, 1] < IMAGE_SIZE[1])
    )
    trunc = 1.0 - inside.mean()
    if not inside.any():
        return trunc, None
    u, v = uvd[front, 0], uvd[front, 1]
    bbox = (
        float(np.clip(u.min(), 0, IMAGE_SIZE[0] - 1)),
        float(np.clip(v.min(), 0, IMAGE_SIZE[1] - 1)),
        float(np.clip(u.max(), 0, IMAGE_SIZE[0] - 1)),
        float(np.clip(v.max(), 0, IMAGE_SIZE[1] - 1)),
    )
    return trunc, bbox


def _flatten(objects: list[Placed], clutter: list[Placed]):
    """World primitives of objects (group = position in ``objects``) then clutter (group -2)."""
    kinds, rows, albedo, dropout, groups = [], [], [], [], []
    for gid, p in [(i, o) for i, o in enumerate(objects)] + [(CLUTTER_ID, c) for c in clutter]:
        rot = _rot_z(p.yaw)
        for k, r in zip(p.shape.kinds, p.shape.rows, strict=True):
            kinds.append(int(k))
            rows.append(rc.transform(int(k), r, rot, p.position))
            groups.append(gid)
        albedo.extend(p.shape.albedo)
        dropout.extend(p.shape.dropout)
    return (
        np.array(kinds, np.int8),
        np.array(rows).reshape(-1, rc.PARAM_SIZE),
        np.array(albedo),
        np.array(dropout),
        np.array(groups, np.int32),
    )


def ground_blocks(
    terrain: np.ndarray, dirs: np.ndarray, t: np.ndarray, samples: int = 32, tol: float = 0.02
) -> np.ndarray:
    """(n,) bool: the ground rises above the ray (from the origin) before range ``t`` (n,).

    The ray is sampled at ``samples`` points up to ``t``; a sample more than ``tol`` m below the
    ground blocks it (the tolerance keeps a hit point resting on the ground visible).
    """
    f = np.linspace(1.0 / samples, 1.0, samples)
    p = dirs[:, None, :] * (t[:, None, None] * f[None, :, None])
    # the ground is evaluated only where the sample is below its ceiling (most are above)
    maybe = p[..., 2] < tr.terrain_ceiling(terrain, p[..., 0], p[..., 1]) - tol
    x, y, z = p[maybe].T
    below = np.zeros(maybe.shape, bool)
    below[maybe] = z < tr.terrain_height(terrain, x, y) - tol
    return np.any(below, axis=1)


def object_visibility(
    obj_id: int, kinds, rows, groups, intervals, terrain, cfg: SceneConfig, boxes=None
) -> tuple[int, int]:
    """Fine-ray visibility of one object from the sensor: (rays hitting it alone, rays seeing it).

    A ``visibility_rays`` grid of directions spans the object's angular extent, much finer than
    the lidar. "Alone" keeps the ground (a ray the ground blocks first does not count) and drops
    every other shape; "seeing" additionally needs no other primitive nearer than the object.
    ``intervals``: the primitives' :func:`raycast.angular_intervals` ((P, 4) array or list);
    ``boxes``: (P, 2, 3) the primitives' bounds when already known.
    """
    members = np.flatnonzero(groups == obj_id)
    if boxes is None:
        boxes = rc.bounds_each(kinds, rows)
    lo = boxes[members, 0].min(axis=0)
    hi = boxes[members, 1].max(axis=0)
    iv = rc.angular_interval(np.stack([lo, hi]))
    n_az, n_el = cfg.visibility_rays
    dirs = rc.interval_rays(iv, n_az, n_el)
    az, el = rc.interval_grid(iv, n_az, n_el)
    intervals = np.asarray(intervals, float).reshape(-1, 4)
    # each primitive is cast only on the fine rays within its own angular interval
    member_rays = rc.rays_within(az, el, intervals[members])
    t_obj, _ = rc.nearest_hit(
        kinds[members], rows[members], dirs, candidates=[np.flatnonzero(m) for m in member_rays]
    )
    hit = np.flatnonzero(np.isfinite(t_obj))
    hit = hit[~ground_blocks(terrain, dirs[hit], t_obj[hit])]
    if len(hit) == 0:
        return 0, 0
    # Only the count of rays with nothing nearer matters, so a primitive whose box lies beyond
    # the object's farthest hit cannot change it (its hits are all farther; the margin is far
    # above the rounding of hit ranges and bounds) and is not cast.
    t_far = t_obj[hit].max()
    candidates = np.flatnonzero(rc.intervals_overlap(iv, intervals) & (groups != obj_id))
    box_range = np.linalg.norm(np.clip(0.0, boxes[candidates, 0], boxes[candidates, 1]), axis=1)
    others = candidates[box_range <= t_far * (1 + 1e-6) + 1e-6]
    other_rays = rc.rays_within(az, el, intervals[others])[:, hit]
    t_other, _ = rc.nearest_hit(
        kinds[others], rows[others], dirs[hit], candidates=[np.flatnonzero(m) for m in other_rays]
    )
    return len(hit), int(np.sum(t_other > t_obj[hit]))


class FrameData(NamedTuple):
    """Everything :func:`render_frame` produces for one frame.

    Attributes:
      points: (N, 4) float32 scan (x, y, z m, reflectance 0..1).
      labels: the label file's objects (object id i = line i + 1).
      calib: the calibration.
      groundtruth: dict of arrays for ``groundtruth/<id>.npz`` (see generate.GROUNDTRUTH_KEYS).
    """

    points: np.ndarray
    labels: tuple[ObjectLabel, ...]
    calib: Calib
    groundtruth: dict


def render_frame(seed: int, index: int, cfg: SceneConfig) -> FrameData:
    """Builds, casts and labels frame ``index`` of the dataset with ``seed``."""
    rng = frame_rng(seed, index)
    calib = kitti_calib()
    street = sample_street(rng, cfg)
    clutter = sample_clutter(rng, cfg, street)
    objects = sample_objects(rng, cfg, street, clutter, calib)
    return render_placed(rng, cfg, street.terrain, objects, clutter)


def render_placed(
    rng: np.random.Generator,
    cfg: SceneConfig,
    terrain: np.ndarray,
    objects: list[Placed],
    clutter: list[Placed],
) -> FrameData:
    """Casts and labels given objects and clutter on a given ground (``rng``: sensor noise).

    Objects are labelled (and numbered first) when they pass the label rules; the others keep
    the ids after them. Hand-built scenes (tests, benchmarks) come through here too.
    """
    calib = kitti_calib()

    boxes = np.array([placed_box(p) for p in objects]).reshape(-1, 7)
    kinds, rows, albedo, dropout, groups = _flatten(objects, clutter)
    prim_boxes = rc.bounds_each(kinds, rows)
    intervals = rc.angular_intervals(prim_boxes)
    fine = np.array(
        [
            object_visibility(i, kinds, rows, groups, intervals, terrain, cfg, prim_boxes)
            for i in range(len(objects))
        ],
        np.int64,
    ).reshape(-1, 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        hidden_fraction = np.where(
            fine[:, 0] > 0, 1.0 - fine[:, 1] / np.maximum(fine[:, 0], 1), 1.0
        )
    extents = [image_extent(b, calib) for b in boxes]
    dist = np.hypot(boxes[:, 0], boxes[:, 1]) if len(boxes) else np.zeros(0)
    labelled = np.array([e[1] is not None and e[0] <= cfg.max_truncation for e in extents], bool)
    labelled &= (dist <= cfg.label_range) & (1.0 - hidden_fraction >= cfg.min_visible_share)
    area = np.array(
        [(e[1][2] - e[1][0]) * (e[1][3] - e[1][1]) if e[1] is not None else 0.0 for e in extents]
    )
    labelled &= (1.0 - hidden_fraction) * area >= cfg.min_visible_area
    order = np.concatenate([np.flatnonzero(labelled), np.flatnonzero(~labelled)]).astype(int)
    objects = [objects[i] for i in order]
    boxes, labelled, fine, hidden_fraction = (
        boxes[order],
        labelled[order],
        fine[order],
        hidden_fraction[order],
    )
    extents = [extents[i] for i in order]
    new_id = np.empty(len(order), np.int32)
    new_id[order] = np.arange(len(order))
    groups = np.where(groups >= 0, new_id[np.maximum(groups, 0)] if len(order) else groups, groups)
    occlusion = np.array(
        [
            occlusion_level(h, n, cfg.occlusion_thresholds)
            for h, n in zip(hidden_fraction, fine[:, 0], strict=True)
        ],
        np.int8,
    )

    sensor = cfg.sensor
    grid = rc.make_ray_grid(sensor.elevations(), sensor.azimuth_resolution)
    ground_t = tr.cast_terrain(terrain, grid, sensor.max_range)
    hits, alone = rc.cast_scene(grid, kinds, rows, groups, ground_t, prim_boxes)

    # ---- returns
    t = hits.t
    has = np.isfinite(t) & (t >= sensor.min_range) & (t <= sensor.max_range)
    ri, ci = np.nonzero(has)
    rng_t = t[ri, ci]
    dirs = grid.dirs[ri, ci]
    pts = dirs * rng_t[:, None]
    prim = hits.primitive[ri, ci]
    normal = np.zeros_like(pts)
    alb = np.zeros(len(pts))
    drop = np.zeros(len(pts))
    on_ground = prim < 0
    normal[on_ground] = tr.terrain_normal(terrain, pts[on_ground, 0], pts[on_ground, 1])
    alb[on_ground] = tr.terrain_albedo(terrain, pts[on_ground, 0], pts[on_ground, 1])
    order_p = np.argsort(prim, kind="stable")
    uniq, starts = np.unique(prim[order_p], return_index=True)
    ends = np.append(starts[1:], len(order_p))
    for p_id, a0, a1 in zip(uniq, starts, ends, strict=True):
        if p_id < 0:
            continue
        m = order_p[a0:a1]
        normal[m] = rc.normals(int(kinds[p_id]), rows[p_id], pts[m])
    alb[~on_ground] = albedo[prim[~on_ground]]
    drop[~on_ground] = dropout[prim[~on_ground]]
    cos_i = np.clip(np.abs(np.einsum("ij,ij->i", normal, dirs)), 1e-3, 1.0)
    power = (
        np.maximum(alb, 1e-4)
        * cos_i
        * (sensor.detect_range_ref / rng_t) ** 2
        / sensor.detect_albedo_ref
    )
    p_detect = (
        (1 - sensor.dropout) * (1 - drop) / (1 + np.exp(-np.log(power) / sensor.detect_softness))
    )
    keep = rng.random(len(pts)) < p_detect
    noisy = rng_t + rng.normal(0, sensor.range_noise_std, len(rng_t))
    refl = np.clip(
        alb * (0.75 + 0.25 * cos_i) + rng.normal(0, sensor.reflectance_noise_std, len(pts)), 0, 1
    )
    points = np.column_stack([dirs * noisy[:, None], refl]).astype(np.float32)[keep]
    point_prim = np.where(on_ground, -1, prim)[keep].astype(np.int32)
    point_obj = np.where(on_ground, GROUND_ID, groups[np.maximum(prim, 0)])[keep].astype(np.int32)

    # ---- per-object visibility (geometric: before detection and dropout)
    m_obj = len(objects)
    rays_alone = np.zeros(m_obj, np.int64)
    rays_visible = np.zeros(m_obj, np.int64)
    hidden_pts, hidden_obj = [], []
    for gid in range(m_obj):
        cast = alone[gid]
        ix = np.ix_(cast.rows, cast.cols)
        in_range = (cast.t >= sensor.min_range) & (cast.t <= sensor.max_range)
        hit_alone = np.isfinite(cast.t) & (cast.t < ground_t[ix]) & in_range
        scene_prim = hits.primitive[ix]
        visible = hit_alone & (scene_prim >= 0) & (groups[np.maximum(scene_prim, 0)] == gid)
        rays_alone[gid] = hit_alone.sum()
        rays_visible[gid] = visible.sum()
        if labelled[gid]:
            hid = hit_alone & ~visible
            d = grid.dirs[ix][hid]
            hidden_pts.append(d * cast.t[hid][:, None])
            hidden_obj.append(np.full(len(d), gid, np.int32))

    # ---- labels
    labels = []
    n_lab = int(labelled.sum())
    cam = boxes_to_camera(boxes[:n_lab], calib)
    for i in range(n_lab):
        loc = cam["location"][i]
        ry = float(cam["rotation_y"][i])
        alpha = ry - np.arctan2(loc[0], loc[2])
        alpha = float((alpha + np.pi) % (2 * np.pi) - np.pi)
        trunc, bbox = extents[i]
        labels.append(
            ObjectLabel(
                type=objects[i].shape.name,
                truncated=float(trunc),
                occluded=int(occlusion[i]),
                alpha=alpha,
                bbox=bbox,
                dimensions=tuple(float(v) for v in cam["dimensions"][i]),
                location=tuple(float(v) for v in loc),
                rotation_y=ry,
            )
        )

    gt = {
        "version": np.array(GENERATOR_VERSION),
        "terrain": terrain,
        "point_object": point_obj,
        "point_primitive": point_prim,
        "point_beam": ri[keep].astype(np.uint8),
        "point_column": ci[keep].astype(np.uint16),
        "prim_kind": kinds,
        "prim_params": rows,
        "prim_group": groups,
        "prim_albedo": albedo,
        "prim_dropout": dropout,
        "object_class": np.array([CLASSES_7.index(o.shape.name) for o in objects], np.int8),
        "object_subtype": np.array([o.shape.subtype for o in objects], dtype="U16"),
        "object_zone": np.array([o.zone for o in objects], dtype="U16"),
        "object_box": boxes,
        "object_labelled": labelled,
        "object_truncation": np.array([e[0] for e in extents]),
        "object_rays_alone": rays_alone,
        "object_rays_visible": rays_visible,
        "object_fine_alone": fine[:, 0],
        "object_fine_visible": fine[:, 1],
        "object_hidden_fraction": hidden_fraction,
        "object_occlusion": occlusion,
        "hidden_points": (np.concatenate(hidden_pts) if hidden_pts else np.zeros((0, 3))).astype(
            np.float32
        ),
        "hidden_object": np.concatenate(hidden_obj) if hidden_obj else np.zeros(0, np.int32),
        "beam_elevations": grid.elevations,
        "azimuth_resolution": np.array(grid.resolution),
    }
    return FrameData(points, tuple(labels), calib, gt)
