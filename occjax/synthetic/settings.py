"""The settings of the synthetic scenes: the sensor, the scene, and the generator's version.

Every frame follows from ``(seed, frame index, SceneConfig)``; see :mod:`.scene` for what the
settings describe.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from occjax.data.classes import CLASSES_7, KITTI_SIZE_STATS, PAPER_TEST_SHARES

GENERATOR_VERSION = "4"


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

# Where each class is placed: (zone, weight). Zones are described in objects._propose().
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
