"""Per-scan ground models: a polar recursive Gaussian-process model and a RANSAC plane.

Frame and units: the velodyne frame, metres, the sensor at the origin, +z up; on KITTI the ground
lies near ``z = -1.73``.

Polar GP model (``fit_ground`` -> ``PolarGround``), in the spirit of Chen et al. 2014
("Gaussian-process-based real-time ground segmentation for autonomous land vehicles"):

1. The plane is cut into ``S`` azimuth sectors and ``B`` range bins. Sector ``s`` covers the
   azimuth ``[-pi + s * 2pi/S, -pi + (s + 1) * 2pi/S)``; its centre direction is at
   ``-pi + (s + 0.5) * 2pi/S``. Range bin ``b`` covers ``[bin_edges[b], bin_edges[b + 1])``.
2. Each (sector, bin) cell's prototype is its lowest point, refined to the mean (range, height) of
   the cell's points within ``proto_band`` of that lowest point (scatter-min + scatter-add, no
   sort); ``bin_prototypes`` gives the plain lowest points.
3. Per sector, a 1-D GP of ground height over range is fitted near to far, one range bin (block)
   at a time, each conditioned on all the ground accepted before it. The GP prior is a height
   that integrates an Ornstein-Uhlenbeck slope (std ``slope_std``, correlation length
   ``slope_length``; initial height ``N(-sensor_height, height_std^2)``), which has an exact
   2-state (height, slope) Markov form: the conditioning on the ground accepted so far is carried
   exactly by a Kalman filter, and a bin costs O(1) instead of a growing Cholesky solve.
   INSAC-style inlier growth: a prototype is accepted as ground when its height lies within the
   gate ``gate_sigmas * predictive std`` of the GP prediction (clipped to ``[gate_min, gate_max]``
   above and ``[gate_min, gate_max_below]`` below: obstacles lie above the ground, so lower points
   are more plausibly ground); until a sector has accepted any ground the seed test
   ``|z + sensor_height| <= seed_tolerance`` is used instead. The sectors are filtered side by
   side, so each prototype (seed or not) is also checked against the ground of the sectors beside
   it (``lateral_bound``, ``lateral_sectors > 0``): it is rejected when it rises above the
   ground predicted there, from the ground they accepted at nearer ranges, by more than
   ``lateral_margin + lateral_slope * d`` (``d`` the lateral distance). A car's side or
   underside seen beyond a gap rises abruptly from the road beside it; a hill or a verge rises
   steadily, a curb or a sidewalk by less than the margin. Such rejected prototypes count as
   object cells in the second pass. A Rauch-Tung-Striebel smoothing pass
   turns this into the exact GP posterior given every accepted prototype (ground beyond an
   occluded gap informs the gap too).
   Second pass (``second_pass``, ``occjax.gp.refit``; ``occjax.gp.ground_profile`` for one
   profile): the near-to-far gate only knows the ground before a cell. Beyond an occluded gap it
   has widened, and the lowest points of a cell that an object fills (a car's sill, a truck's side
   skirt or flat underside) lie a little above the ground, within it; and ground seen under an
   object beyond a raised strip is rejected as a step down. So every prototype is gated again,
   against the GP of the first pass's accepted prototypes less the cells recognised as objects
   (``obstacle_cells``: cells holding a vertical structure, ``obstacle_min_points`` points more
   than ``obstacle_height`` above the cell's lowest point, and cells whose prototype is a step up
   of more than ``step_height`` from the second lowest prototype of the 8 cells around them), taken
   without the prototype itself where it is in that fit (leave-one-out: the ground before and
   beyond it, ``occjax.gp.two_sided_gate``); the gate is ``[gate_min_below, gate_max_below]`` below
   and as before above, except for object cells, accepted only up to ``obstacle_gate_up`` above: as
   ground at an object's foot or seen under it, never as its lower edge (several object cells in a
   row would hold each other up in a leave-one-out fit that kept them). The GP is then refitted
   (filter and smoother, no gate) on the prototypes accepted by that gate.
4. ``heights`` is the posterior mean at the bin centres, fused across neighbouring sectors by
   precision weighting (``fuse_sectors``, ``fuse_length``), so cells deep in an occluded gap take
   their height from the ground seen beside them (with ``fuse_above_scale > 0``, the default,
   a neighbour lying well above the others is down-weighted at occluded cells, since objects and
   raised strips lie above the ground); heights are finite everywhere. Last, the lower
   envelope (``lower_envelope``): every lidar return lies on or above the ground, so a cell's
   height is lowered to at most ``envelope_margin`` (default 0) above its prototype (by at most
   ``envelope_max_depth``, so a stray point far below is not followed): ground seen under a truck
   that the 1-D profile rejected as a step down still holds the ground down there. ``valid`` marks
   cells whose prototype was accepted as ground.

``ground_height(model, xy)`` for a ``PolarGround`` is exactly this interpolation:

* along range, piecewise linear between bin centres, held constant before the first centre
  (near the sensor) and beyond the last one;
* across azimuth, linear between the two nearest sector centres with a weight that depends only
  on the azimuth (wrapping across +/- pi).

Hence along a ray from the origin (fixed azimuth) the ground height is piecewise linear in range
with breakpoints at ``bin_centres``, so a ray's crossing with the ground can be solved exactly:
with ``s0, s1, w = sector_weights(azimuth, S)`` the height at range ``r`` is
``(1 - w) * interp(r, bin_centres, heights[s0]) + w * interp(r, bin_centres, heights[s1])``
(``interp`` = ``np.interp``, which also clamps at both ends).

Plane model (``fit_ground_plane`` -> ``PlaneGround``): RANSAC over plane hypotheses with an explicit
PRNG key, then least-squares refinement on the inliers; height ``z = a x + b y + c``.

Everything has fixed array shapes, so the fits jit (``config`` is a static argument) and vmap over
scans of equal padded size.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occjax import gp
from occjax.xla_cpu import materialize

# ``ground_mask`` threshold used by the benchmark and the tests, m: the sensor noise plus the
# roughness of grass and curbs the polar model smooths over.
DEFAULT_MASK_THRESHOLD = 0.15


@dataclasses.dataclass(frozen=True)
class GroundConfig:
    """Every number of the ground models (hashable: a static jit argument). Lengths in m.

    Polar grid:
      num_sectors: azimuth sectors S (360 / S degrees each).
      min_range: start of the first range bin; nearer points (the ego vehicle) are ignored.
      bin_size: width of each range bin.
      num_bins: range bins B; the grid ends at ``min_range + num_bins * bin_size``.
      max_height: points above ``max_height`` (z) are never prototypes.
      proto_band: a cell's prototype averages its points within ``proto_band`` above its lowest
        point (a few sigma of the HDL-64E range noise), which removes the low bias of the minimum.
    GP (height integrating an Ornstein-Uhlenbeck slope; see the module docstring):
      height_std: prior std of the ground height at the first bin about ``-sensor_height``.
      slope_std: stationary std of the ground slope (m/m): road grades of a few percent.
      slope_length: correlation length of the slope along range (vertical curves).
      noise_std: std of a prototype about the true ground (sensor noise + surface roughness).
      gate_sigmas: a prototype is accepted when its innovation is within ``gate_sigmas`` predictive
        standard deviations (including the noise), the gate being clipped to
        ``[gate_min, gate_max]`` above the prediction and ``[gate_min, gate_max_below]`` below.
      sensor_height: sensor height above the ground (the prior mean and the seed test).
      seed_tolerance: seed test ``|z + sensor_height| <= seed_tolerance`` before any ground.
      fuse_sectors, fuse_length: cross-sector precision-weighted fusion over ``|k| <= fuse_sectors``
        neighbouring sectors, weight ``exp(-0.5 (lateral distance / fuse_length)^2)``; 0 = off.
      fuse_above_scale, fuse_iterations, fuse_above_min_std, fuse_above_slope: at cells whose own
        posterior std exceeds ``fuse_above_min_std`` (not seen: occluded), the fusion is reweighted
        ``fuse_iterations`` times, a neighbour lying above the fused height by more than
        ``fuse_above_slope`` times its lateral distance being down-weighted (Cauchy weight, scale
        ``fuse_above_scale`` standard deviations); 0 = off. See ``fuse_sectors``.
    Second pass and objects (see the module docstring, step 3):
      second_pass: gate every prototype again against the first posterior without it and refit.
      gate_min_below: the second pass's gate below is clipped to ``[gate_min_below,
        gate_max_below]`` (objects stand on the ground: a step down as large as the largest step
        up accepted is ground, so ``gate_min_below = gate_max``).
      obstacle_height, obstacle_min_points: a cell holding at least ``obstacle_min_points`` points
        more than ``obstacle_height`` above its lowest point holds a vertical structure.
      step_height: a cell whose prototype lies more than ``step_height`` above the second lowest
        prototype of its 8 neighbouring cells is a step up from the ground around it.
      obstacle_gate_up: the second pass accepts either kind of cell only up to this far above
        its leave-one-out posterior; ``>= gate_max`` turns the rule off.
      lateral_sectors, lateral_slope, lateral_margin, lateral_max_std: the first pass rejects a
        prototype lying more than ``lateral_margin + lateral_slope * d`` above the height
        predicted at its range in any sector ``1 <= |k| <= lateral_sectors`` away (``d = r * |k|
        * 2pi / S``, the lateral distance) that has accepted ground and whose predictive std
        there is at most ``lateral_max_std`` (``lateral_bound``); 0 sectors = off. The margin
        is the highest curb of the synthetic streets (0.2 m); with the slope, a steeper cross
        slope (a verge) passes as long as its rise over ``d`` stays within the margin.
      envelope_margin, envelope_max_depth: the final heights are lowered to at most
        ``envelope_margin`` above each non-empty cell's prototype, where that lowers them by at most
        ``envelope_max_depth`` (0 = off).
    RANSAC plane:
      plane_hypotheses: plane hypotheses drawn.
      plane_samples: points each hypothesis is scored on.
      plane_threshold: inlier distance to the plane.
      plane_max_tilt_deg: hypotheses tilted more than this from horizontal are rejected.
      plane_min_range, plane_max_range: range of the candidate points.
      plane_band: candidates have ``|z + sensor_height| <= plane_band``.
      plane_refine_iters: least-squares refinements on the inliers.
    """

    num_sectors: int = 180
    min_range: float = 2.0
    bin_size: float = 1.0
    num_bins: int = 80
    max_height: float = 1.0
    proto_band: float = 0.08
    height_std: float = 0.3
    slope_std: float = 0.05
    slope_length: float = 20.0
    noise_std: float = 0.05
    gate_sigmas: float = 3.0
    gate_min: float = 0.1
    gate_max: float = 0.3
    gate_max_below: float = 0.6
    sensor_height: float = 1.73
    seed_tolerance: float = 0.3
    fuse_sectors: int = 3
    fuse_length: float = 1.5
    fuse_above_scale: float = 1.0
    fuse_iterations: int = 2
    fuse_above_min_std: float = 0.3
    fuse_above_slope: float = 0.1
    plane_hypotheses: int = 128
    plane_samples: int = 4096
    plane_threshold: float = 0.15
    plane_max_tilt_deg: float = 15.0
    plane_min_range: float = 3.0
    plane_max_range: float = 40.0
    plane_band: float = 1.0
    plane_refine_iters: int = 2
    obstacle_height: float = 0.3
    obstacle_min_points: int = 2
    step_height: float = 0.2
    obstacle_gate_up: float = 0.05
    second_pass: bool = True
    gate_min_below: float = 0.3
    envelope_margin: float = 0.0
    envelope_max_depth: float = 0.5
    lateral_sectors: int = 3
    lateral_slope: float = 0.1
    lateral_margin: float = 0.2
    lateral_max_std: float = 0.1

    def __post_init__(self):
        for name in ("num_sectors", "num_bins", "plane_hypotheses", "plane_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"GroundConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("bin_size", "slope_std", "slope_length", "noise_std", "height_std"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GroundConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("obstacle_height", "step_height", "obstacle_gate_up", "gate_min_below",
                     "envelope_margin", "envelope_max_depth", "fuse_above_scale",
                     "fuse_iterations", "fuse_above_min_std", "fuse_above_slope"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"GroundConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name, value in (("lateral_slope", self.lateral_slope),
                            ("lateral_margin", self.lateral_margin),
                            ("lateral_max_std", self.lateral_max_std)):
            if not value >= 0:
                raise ValueError(f"GroundConfig.{name} must be >= 0, got {value}")
        if self.lateral_sectors < 0 or 2 * self.lateral_sectors >= self.num_sectors:
            raise ValueError(
                f"GroundConfig.lateral_sectors={self.lateral_sectors} must be in "
                "[0, num_sectors / 2)"
            )
        if self.fuse_sectors < 0 or 2 * self.fuse_sectors >= self.num_sectors:
            raise ValueError(
                f"GroundConfig.fuse_sectors={self.fuse_sectors} must be in [0, num_sectors / 2)"
            )

    def bin_edges(self) -> np.ndarray:
        """(B + 1,) float32 range-bin edges, m."""
        return (self.min_range + self.bin_size * np.arange(self.num_bins + 1)).astype(np.float32)


class PolarGround(NamedTuple):
    """Polar ground model (see the module docstring for the geometry).

    heights: (S, B) f32 ground height z at the centre of range bin b in sector s, m; finite.
    valid: (S, B) bool, the cell's prototype (lowest point) was accepted as ground.
    variance: (S, B) f32 GP posterior variance of ``heights``, m^2.
    bin_edges: (B + 1,) f32 range-bin edges, m.
    bin_centres: (B,) f32 range-bin centres, m (the breakpoints of the interpolation).
    """

    heights: jax.Array
    valid: jax.Array
    variance: jax.Array
    bin_edges: jax.Array
    bin_centres: jax.Array

    @property
    def num_sectors(self) -> int:
        return self.heights.shape[-2]


class PlaneGround(NamedTuple):
    """Plane ground model ``z = coef[0] * x + coef[1] * y + coef[2]`` (m).

    coef: (3,) f32.
    num_inliers: () int32 inliers of the final fit.
    """

    coef: jax.Array
    num_inliers: jax.Array


# ----------------------------------------------------------------------------------- geometry


def sector_weights(azimuth, num_sectors: int):
    """Interpolation between sector centres.

    Args:
      azimuth: (...) rad, any range (wrapped).
      num_sectors: S.
    Returns:
      (s0, s1, w): (...) int32 sectors and (...) f32 weight; the value at ``azimuth`` is
      ``(1 - w) * value[s0] + w * value[s1]``. Depends only on the azimuth.
    """
    u = (azimuth + jnp.pi) * (num_sectors / (2 * jnp.pi)) - 0.5
    f = jnp.floor(u)
    w = (u - f).astype(jnp.float32)
    s0 = jnp.mod(f.astype(jnp.int32), num_sectors)
    s1 = jnp.mod(s0 + 1, num_sectors)
    return s0, s1, w


def range_weights(r, bin_centres):
    """Linear interpolation between bin centres, clamped at both ends.

    Args:
      r: (...) range, m.
      bin_centres: (B,) increasing, m.
    Returns:
      (b0, t): (...) int32 lower bin in [0, B-2] and (...) f32 weight in [0, 1]; the value at
      ``r`` is ``(1 - t) * value[b0] + t * value[b0 + 1]``.
    """
    nb = bin_centres.shape[0]
    if nb == 1:
        return jnp.zeros(jnp.shape(r), jnp.int32), jnp.zeros(jnp.shape(r), jnp.float32)
    b0 = jnp.clip(jnp.searchsorted(bin_centres, r, side="right") - 1, 0, nb - 2).astype(jnp.int32)
    c0, c1 = bin_centres[b0], bin_centres[b0 + 1]
    t = jnp.clip((r - c0) / (c1 - c0), 0.0, 1.0).astype(jnp.float32)
    return b0, t


def _polar_height(model: PolarGround, xy):
    xy = jnp.asarray(xy, jnp.float32)
    x, y = xy[..., 0], xy[..., 1]
    r = jnp.hypot(x, y)
    s0, s1, w = sector_weights(jnp.arctan2(y, x), model.heights.shape[0])
    b0, t = range_weights(r, model.bin_centres)
    h = model.heights

    def along(s):
        return (1 - t) * h[s, b0] + t * h[s, b0 + 1]

    return (1 - w) * along(s0) + w * along(s1)


def _plane_height(model: PlaneGround, xy):
    xy = jnp.asarray(xy, jnp.float32)
    c = model.coef
    return c[0] * xy[..., 0] + c[1] * xy[..., 1] + c[2]


def ground_height(model: PolarGround | PlaneGround, xy) -> jax.Array:
    """Ground height z (m) under ``xy`` (..., 2) velodyne-frame positions -> (...) f32.

    Dispatches on the model type at trace time; jit- and vmap-safe.
    """
    if isinstance(model, PolarGround):
        return _polar_height(model, xy)
    if isinstance(model, PlaneGround):
        return _plane_height(model, xy)
    raise TypeError(
        f"ground_height: expected PolarGround or PlaneGround, got {type(model).__name__}"
    )


def lifted(model, dz: float):
    """The ground model ``model`` raised by ``dz`` m everywhere (None stays None).

    ``occjax.occlusion`` stops its rays ``OcclusionConfig.ground_clearance`` above the fitted
    ground by casting them against ``lifted(ground, clearance)``: the closed-form solution of
    ``occjax.ray_ground`` holds unchanged for a shifted model.
    """
    if model is None or dz == 0:
        return model
    if isinstance(model, PolarGround):
        return model._replace(heights=jnp.asarray(model.heights, jnp.float32) + jnp.float32(dz))
    if isinstance(model, PlaneGround):
        coef = jnp.asarray(model.coef, jnp.float32)
        return model._replace(coef=coef.at[2].add(jnp.float32(dz)))
    raise TypeError(f"lifted: expected PolarGround or PlaneGround, got {type(model).__name__}")


def ground_mask(
    model: PolarGround | PlaneGround, points, threshold: float = DEFAULT_MASK_THRESHOLD
) -> jax.Array:
    """(N,) bool: points (N, >=3) within ``threshold`` m of the ground height under them
    (``|z - ground_height| <= threshold``)."""
    points = jnp.asarray(points)
    dz = points[..., 2] - ground_height(model, points[..., :2])
    return jnp.abs(dz) <= threshold


# ----------------------------------------------------------------------------------- prototypes


# atan(a) ~ a * P(a^2) on [0, 1] (least-squares fit at Chebyshev nodes), max error 1.2e-7 rad
_ATAN_COEFS = (0.9999993443489075, -0.33329862356185913, 0.19946566224098206,
               -0.1390863060951233, 0.096421979367733, -0.05591230094432831,
               0.021862925961613655, -0.004054555203765631)


def fast_atan2(y, x):
    """``arctan2(y, x)`` in rad, [-pi, pi], to within 4e-7 rad (f32), by octant reduction and a
    polynomial: about a fifth of the cost of XLA:CPU's ``atan2``, which dominates the binning
    of a whole scan. Broadcasts. At the origin (no direction) it gives 0 for either signed zero.
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    a = lo / jnp.where(hi > 0, hi, 1.0)
    a2 = a * a
    p = jnp.float32(_ATAN_COEFS[-1])
    for c in _ATAN_COEFS[-2::-1]:
        p = p * a2 + jnp.float32(c)
    t = a * p
    t = jnp.where(ay > ax, jnp.float32(np.pi / 2) - t, t)
    t = jnp.where(x < 0, jnp.float32(np.pi) - t, t)
    return jnp.where(y < 0, -t, t)


def _cells(points, mask, config: GroundConfig):
    """Per point: flat cell index in [0, S*B] (S*B = outside the grid), range, height, in-grid."""
    points = jnp.asarray(points, jnp.float32)
    S, B = config.num_sectors, config.num_bins
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r = jnp.hypot(x, y)
    sec = jnp.floor((fast_atan2(y, x) + jnp.pi) * (S / (2 * jnp.pi))).astype(jnp.int32)
    sec = jnp.clip(sec, 0, S - 1)
    b = jnp.floor((r - config.min_range) / config.bin_size).astype(jnp.int32)
    ok = (r >= config.min_range) & (b < B) & (z <= config.max_height) & jnp.isfinite(z)
    if mask is not None:
        ok = ok & jnp.asarray(mask, bool)
    cell = jnp.where(ok, sec * B + jnp.clip(b, 0, B - 1), S * B)
    return cell, r, z, ok


def bin_prototypes(points, mask, config: GroundConfig):
    """Lowest point of each (sector, range bin) cell.

    Args:
      points: (N, >=3) velodyne frame, m.
      mask: (N,) bool valid points, or None.
      config: grid parameters.
    Returns:
      (proto_r, proto_z, has): (S, B) f32 range and height of the lowest point of each cell (m;
      ``inf`` where empty; the smallest range among tied lowest points) and (S, B) bool non-empty.
    """
    S, B = config.num_sectors, config.num_bins
    cell, r, z, ok = materialize(_cells(points, mask, config), S)
    inf = jnp.float32(jnp.inf)
    zmin = jnp.full((S * B + 1,), inf).at[cell].min(jnp.where(ok, z, inf))
    is_low = ok & (z == zmin[cell])
    rmin = jnp.full((S * B + 1,), inf).at[cell].min(jnp.where(is_low, r, inf))
    zmin, rmin = zmin[: S * B].reshape(S, B), rmin[: S * B].reshape(S, B)
    return rmin, zmin, jnp.isfinite(zmin)


def band_prototypes(points, mask, config: GroundConfig):
    """Robust low prototype of each cell: the mean (range, height) of the cell's points within
    ``proto_band`` m above its lowest point (the lowest point alone is biased low by sensor noise).

    Returns:
      (proto_r, proto_z, count): (S, B) f32 mean range and height (m; 0 where empty) and (S, B)
      int32 number of points averaged (0 = empty cell).
    """
    return cell_statistics(points, mask, config)[:3]


def cell_statistics(points, mask, config: GroundConfig):
    """``band_prototypes`` and, from the same scatter, the number of each cell's points more than
    ``config.obstacle_height`` above its lowest point.

    Returns:
      (proto_r, proto_z, count, n_high): as ``band_prototypes``, and (S, B) int32.
    """
    S, B = config.num_sectors, config.num_bins
    # computed once: XLA:CPU would otherwise redo the binning inside each of the three scatters
    cell, r, z, ok = materialize(_cells(points, mask, config), S)
    inf = jnp.float32(jnp.inf)
    zmin = jnp.full((S * B + 1,), inf).at[cell].min(jnp.where(ok, z, inf))
    zc = zmin[cell]
    low = (ok & (z <= zc + config.proto_band)).astype(jnp.float32)
    high = (ok & (z > zc + config.obstacle_height)).astype(jnp.float32)
    upd = jnp.stack([r * low, z * low, low, high], axis=1)
    sums = jnp.zeros((S * B + 1, 4), jnp.float32).at[cell].add(upd)
    sums = sums[: S * B]
    cnt = sums[:, 2]
    safe = jnp.maximum(cnt, 1.0)
    pr = jnp.where(cnt > 0, sums[:, 0] / safe, 0.0).reshape(S, B)
    pz = jnp.where(cnt > 0, sums[:, 1] / safe, 0.0).reshape(S, B)
    n_high = sums[:, 3].astype(jnp.int32).reshape(S, B)
    return pr, pz, cnt.astype(jnp.int32).reshape(S, B), n_high


def obstacle_cells(proto_z, count, n_high, config: GroundConfig):
    """(S, B) bool: cells whose prototype is probably an object's lowest part, not the ground.

    A cell is flagged when it holds a vertical structure (at least ``obstacle_min_points`` points
    more than ``obstacle_height`` above its lowest point: an object's side rising from it) or when
    its prototype is a step up from the cells around it (more than ``step_height`` above the
    second lowest prototype of its 8 neighbours, sectors wrapping; the second lowest, so that one
    stray point below the ground does not flag the cells around it).
    """
    has = count > 0
    tall = n_high >= config.obstacle_min_points
    inf = jnp.float32(jnp.inf)
    zz = jnp.where(has, proto_z, inf)
    padded = jnp.pad(zz, ((0, 0), (1, 1)), constant_values=inf)
    B = zz.shape[1]
    m1 = m2 = jnp.full_like(zz, inf)  # lowest and second lowest neighbour
    for ds in (-1, 0, 1):
        rolled = jnp.roll(padded, ds, axis=0)
        for db in (-1, 0, 1):
            if ds == 0 and db == 0:
                continue
            nb = rolled[:, 1 + db : 1 + db + B]
            m2 = jnp.minimum(m2, jnp.maximum(m1, nb))
            m1 = jnp.minimum(m1, nb)
    step = proto_z - m2 > config.step_height
    return has & (tall | step)


def lateral_bound(num_sectors: int, config: GroundConfig):
    """The first pass's bound from the sectors beside each one (``gp.kalman``'s ``bound``).

    At each range step, a sector's prototype may lie at most ``lateral_margin +
    lateral_slope * d`` above the ground predicted (from the ground accepted at nearer ranges)
    in any sector ``1 <= |k| <= lateral_sectors`` away (wrapping) that has accepted ground and
    whose predictive std there is at most ``lateral_max_std``; ``d = r * |k| * 2pi / S`` is the
    lateral distance at the prototype's range ``r``. A car's side or underside seen beyond a gap
    rises abruptly from the road beside it; ground (a hill, a verge) rises steadily, and a curb or
    a sidewalk rises by less than the margin. ``+inf`` where no neighbour qualifies.
    """
    K = config.lateral_sectors
    step = 2 * np.pi / num_sectors

    def bound(r, height, var, known):
        ok = known & (var <= config.lateral_max_std**2)
        ref = jnp.where(ok, height, jnp.inf)
        ub = jnp.full(height.shape, jnp.inf, jnp.float32)
        for k in range(1, K + 1):
            slack = config.lateral_margin + config.lateral_slope * r * (k * step)
            for sign in (-1, 1):
                ub = jnp.minimum(ub, jnp.roll(ref, -sign * k, axis=0) + slack)
        return ub

    return bound


def _fit_sectors(proto_r, proto_z, has, centres, config: GroundConfig, obstacle=None):
    """(S, B) prototypes (and obstacle flags) -> heights, valid, variance (S, B) at the bin
    centres. The chain of each sector starts with the prior at the first bin's centre or
    prototype, whichever is nearer, then holds bin b's prototype (its centre when empty)."""
    S, B = proto_r.shape
    c = jnp.broadcast_to(centres, (S, B))
    pr = jnp.where(has, proto_r, c)
    start = jnp.minimum(pr[:, :1], c[:, :1])
    loc = jnp.concatenate([start, pr], axis=1).T
    yz = jnp.concatenate([jnp.zeros((S, 1)), proto_z + config.sensor_height], axis=1).T
    no = jnp.zeros((S, 1), bool)
    om = jnp.concatenate([no, has], axis=1).T
    ob = None if obstacle is None else jnp.concatenate([no, obstacle], axis=1).T
    bound = lateral_bound(S, config) if config.lateral_sectors > 0 else None
    first = gp.kalman(loc, yz, om, config, gate=True, bound=bound)
    if ob is not None and bound is not None:
        # prototypes rejected for rising abruptly above the ground beside them are object cells
        # in the second pass too (gated at ``obstacle_gate_up``)
        ob = ob | first.flagged
    k = gp.refit(loc, yz, om, ob, first, config)
    h, v = gp.posterior_at(k, loc, centres, config)
    return h.T - config.sensor_height, k.acc[1:].T, v.T


def fuse_sectors(heights, variance, centres, config: GroundConfig):
    """Precision-weighted average of each cell with the cells of its neighbouring sectors at the
    same range bin: weights ``exp(-0.5 (lateral / fuse_length)^2) / (variance + noise^2)`` over
    ``|k| <= fuse_sectors`` sectors, ``lateral = centre * k * 2pi / S``. Cells deep in an occluded
    gap (large variance) thus take their height from the ground seen beside them.

    With ``fuse_above_scale > 0``, at the cells whose own variance exceeds
    ``fuse_above_min_std^2`` (no ground seen there: occluded, e.g. under an object), the average
    is then reweighted ``fuse_iterations`` times: a neighbour whose height lies above the current
    average by more than ``fuse_above_slope * lateral`` (a plausible cross slope), ``t`` standard
    deviations beyond that (``t = excess / sqrt(variance + noise^2)``), keeps the weight
    ``1 / (1 + (t / fuse_above_scale)^2)``; one below keeps its full weight. Objects and raised
    strips lie above the ground, so beside an occluded cell a neighbour well above the others is
    the less plausible ground under it. The variance returned is that of the plain average.

    Args/returns: heights, variance (S, B); centres (B,).
    """
    S = heights.shape[0]
    if config.fuse_sectors == 0:
        return heights, variance
    step = 2 * np.pi / S
    ks = range(-config.fuse_sectors, config.fuse_sectors + 1)
    hs = [jnp.roll(heights, -k, axis=0) for k in ks]
    vs = [jnp.roll(variance, -k, axis=0) + config.noise_std**2 for k in ks]
    ws = [jnp.exp(-0.5 * (centres * (k * step) / config.fuse_length) ** 2)[None, :] for k in ks]

    def average(robust):
        num = jnp.zeros_like(heights)
        den = jnp.zeros_like(heights)
        for h, v, w, r in zip(hs, vs, ws, robust, strict=True):
            prec = w * r / v
            num = num + prec * h
            den = den + prec
        return num / den

    ones = [1.0] * len(hs)
    mean = average(ones)
    unseen = variance > config.fuse_above_min_std**2
    den_plain = sum(w / v for w, v in zip(ws, vs, strict=True))
    if config.fuse_above_scale > 0:
        for _ in range(config.fuse_iterations):
            robust = []
            for h, v, k in zip(hs, vs, ks, strict=True):
                allow = config.fuse_above_slope * centres[None, :] * (abs(k) * step)
                t = jnp.maximum(h - mean - allow, 0.0) / jnp.sqrt(v)
                r = 1.0 / (1.0 + (t / config.fuse_above_scale) ** 2)
                robust.append(jnp.where(unseen, r, 1.0))
            mean = average(robust)
    return mean, 1.0 / den_plain


def lower_envelope(heights, proto_z, count, config: GroundConfig):
    """Heights (S, B) lowered to at most ``envelope_margin`` above each non-empty cell's prototype
    (every lidar return lies on or above the ground), where that lowers them by at most
    ``envelope_max_depth`` (a stray point far below the ground is not followed)."""
    cap = proto_z + config.envelope_margin
    lower = (count > 0) & (cap < heights) & (cap >= heights - config.envelope_max_depth)
    return jnp.where(lower, cap, heights)


@functools.partial(jax.jit, static_argnames=("config",))
def fit_ground(points, mask=None, config: GroundConfig = GroundConfig()) -> PolarGround:
    """Polar block-recursive GP ground model of one scan.

    Args:
      points: (N, >=3) f32 velodyne frame, m (padding rows allowed with ``mask``).
      mask: (N,) bool valid points, or None for all.
      config: GroundConfig (static).
    Returns:
      PolarGround with S = config.num_sectors, B = config.num_bins.
    """
    edges = jnp.asarray(config.bin_edges())
    centres = 0.5 * (edges[1:] + edges[:-1])
    proto_r, proto_z, count, n_high = cell_statistics(points, mask, config)
    has = count > 0
    obstacle = obstacle_cells(proto_z, count, n_high, config)
    heights, valid, var = _fit_sectors(proto_r, proto_z, has, centres, config, obstacle)
    # stored once (a fusion boundary; the count comes from the data so that the cond stays):
    # without it the robust fusion's neighbour terms cost ~6 ms more a scan on XLA:CPU
    heights, var = materialize((heights, var), count[0, 0])
    heights, var = fuse_sectors(heights, var, centres, config)
    heights = lower_envelope(heights, proto_z, count, config)
    return PolarGround(
        heights=heights.astype(jnp.float32),
        valid=valid,
        variance=var.astype(jnp.float32),
        bin_edges=edges,
        bin_centres=centres,
    )


# ----------------------------------------------------------------------------------- RANSAC plane


def _lstsq_plane(points, weights):
    """Weighted least squares z = a x + b y + c -> (3,) coef."""
    a = jnp.stack([points[:, 0], points[:, 1], jnp.ones_like(points[:, 0])], axis=1)
    aw = a * weights[:, None]
    ata = aw.T @ a + 1e-6 * jnp.eye(3)
    atb = aw.T @ points[:, 2]
    return jnp.linalg.solve(ata, atb)


@functools.partial(jax.jit, static_argnames=("config",))
def fit_ground_plane(
    points, mask=None, key=None, config: GroundConfig = GroundConfig()
) -> PlaneGround:
    """RANSAC ground plane of one scan.

    Args:
      points: (N, >=3) f32 velodyne frame, m.
      mask: (N,) bool valid points, or None for all.
      key: PRNG key (required).
      config: GroundConfig (static).
    Returns:
      PlaneGround.
    """
    if key is None:
        raise ValueError("fit_ground_plane: an explicit PRNG key is required")
    pts = jnp.asarray(points, jnp.float32)[:, :3]
    r = jnp.hypot(pts[:, 0], pts[:, 1])
    cand = (
        (r >= config.plane_min_range)
        & (r <= config.plane_max_range)
        & (jnp.abs(pts[:, 2] + config.sensor_height) <= config.plane_band)
    )
    if mask is not None:
        cand = cand & jnp.asarray(mask, bool)
    p = cand.astype(jnp.float32)
    p = jnp.where(p.sum() > 0, p, 1.0)
    k_hyp, k_eval = jax.random.split(key)
    n = pts.shape[0]
    tri = jax.random.choice(k_hyp, n, shape=(config.plane_hypotheses, 3), p=p / p.sum())
    ev = jax.random.choice(k_eval, n, shape=(config.plane_samples,), p=p / p.sum())
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    normal = jnp.cross(b - a, c - a)
    norm = jnp.linalg.norm(normal, axis=1, keepdims=True)
    normal = normal / jnp.maximum(norm, 1e-9)
    normal = normal * jnp.where(normal[:, 2:3] < 0, -1.0, 1.0)
    d = -(normal * a).sum(axis=1)
    ok = (norm[:, 0] > 1e-6) & (normal[:, 2] >= np.cos(np.deg2rad(config.plane_max_tilt_deg)))
    dist = jnp.abs(pts[ev] @ normal.T + d[None, :])
    score = jnp.where(ok, (dist <= config.plane_threshold).sum(axis=0), -1)
    best = jnp.argmax(score)
    nb, db = normal[best], d[best]
    # the plane as z = a x + b y + c
    nz = jnp.where(ok[best], nb[2], 1.0)
    coef = jnp.where(
        ok[best],
        jnp.stack([-nb[0] / nz, -nb[1] / nz, -db / nz]),
        jnp.array([0.0, 0.0, -config.sensor_height], jnp.float32),
    )

    def refine(_, coef):
        resid = pts[:, 2] - (coef[0] * pts[:, 0] + coef[1] * pts[:, 1] + coef[2])
        w = (cand & (jnp.abs(resid) <= config.plane_threshold)).astype(jnp.float32)
        new = _lstsq_plane(pts, w)
        return jnp.where(w.sum() >= 3, new, coef)

    coef = jax.lax.fori_loop(0, config.plane_refine_iters, refine, coef)
    resid = pts[:, 2] - (coef[0] * pts[:, 0] + coef[1] * pts[:, 1] + coef[2])
    n_in = (cand & (jnp.abs(resid) <= config.plane_threshold)).sum().astype(jnp.int32)
    return PlaneGround(coef=coef.astype(jnp.float32), num_inliers=n_in)


def fit(points, mask=None, config: GroundConfig = GroundConfig(), key=None, method: str = "gp"):
    """Fits a ground model: ``method='gp'`` -> PolarGround, ``'plane'`` -> PlaneGround (key)."""
    if method == "gp":
        return fit_ground(points, mask, config)
    if method == "plane":
        if key is None:
            raise ValueError("fit(method='plane') needs an explicit PRNG key")
        return fit_ground_plane(points, mask, key, config)
    raise ValueError(f"fit: method must be 'gp' or 'plane', got {method!r}")
