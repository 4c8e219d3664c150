"""FROZEN TIMING BASELINE: the per-scan ground + occlusion path of commit f3bb188, copied verbatim.

``python -m occjax.bench occlusion`` times :func:`baseline_frame` beside
``occjax.frame.occlude_frame`` on the same frames in the same run (``baseline_ms_per_frame``,
``speedup_vs_baseline``), so that the speed of the per-frame path is a ratio to something that
does not move. Nothing else imports this module: it is not used by training, preprocessing or
any other path, and it must not be edited or "fixed" -- its timings mean something only as the
code of f3bb188. It holds, concatenated, the code of ``git show f3bb188:`` ``occjax/xla_cpu.py``,
``occjax/ground.py`` (up to the RANSAC plane), ``occjax/occlusion.py`` and the padding functions
of ``occjax/data/dataset.py``; only the imports between those modules were dropped and
:func:`baseline_frame` (what that commit's ``bench occlusion`` timed: ``inspect.fit_frame_ground``
+ ``inspect.occlude_frame``) added. Its ground has no second pass, and its capacities follow the
sqrt-2 growth of ``sized_config`` (so it compiles many more programs than ``occjax.frame``).
"""

# ruff: noqa
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


# ---------------------------------------- f3bb188 occjax/xla_cpu.py


def cumsum(x, axis: int = -1, block: int = 16):
    """Inclusive cumulative sum of int32 ``x`` along ``axis`` (XLA:CPU's cumsum is slow).

    Two levels: a short unrolled running sum inside blocks of ``block`` entries, then an
    associative scan over the block totals. Several rows are summed as one flat row (XLA:CPU
    scans a batch of rows ~2x slower) and each row's start subtracted, exact as long as the
    total of all rows fits in int32. Same result as ``jnp.cumsum``.
    """
    x = jnp.moveaxis(jnp.asarray(x, jnp.int32), axis, -1)
    if x.size:
        x = _stored(x)  # else XLA:CPU recomputes x's producers in each of the block columns
    if x.ndim > 1 and x.size:
        flat = _cumsum_1d(x.reshape(-1), block).reshape(x.shape)
        ends = flat[..., -1].reshape(-1)  # running total at the end of each row
        start = jnp.concatenate([jnp.zeros((1,), jnp.int32), ends[:-1]])
        return jnp.moveaxis(flat - start.reshape(*x.shape[:-1], 1), -1, axis)
    return jnp.moveaxis(_cumsum_1d(x, block), -1, axis)


def _cumsum_1d(x, block: int):
    n = x.shape[-1]
    pad = (-n) % block
    y = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, pad)])
    y = y.reshape(*y.shape[:-1], -1, block)
    cols = [y[..., 0]]
    for i in range(1, block):
        cols.append(cols[-1] + y[..., i])
    inner = jnp.stack(cols, axis=-1)
    tot = inner[..., -1]
    outer = jax.lax.associative_scan(jnp.add, tot, axis=tot.ndim - 1) - tot
    return (inner + outer[..., None]).reshape(*x.shape[:-1], n + pad)[..., :n]


def _stored(x):
    """int array ``x`` computed once and stored (see ``materialize``); the predicate, ``x``'s first
    entry as a float times 0 equals 0, holds for every integer."""
    pred = x.reshape(-1)[0].astype(jnp.float32) * 0.0 == 0.0
    return jax.lax.cond(pred, lambda t: t, jnp.zeros_like, x)


def materialize(tree, count):
    """``tree`` itself, computed once and stored (``count``: any int32 >= 0 from the data).

    XLA:CPU fuses a cheap-looking producer into each of its consumers, recomputing it (here up to
    ~10 times for the slab/step arrays), and drops ``optimization_barrier`` before fusion. A
    conditional is a fusion boundary; the predicate ``count >= 0`` always holds, but XLA can't
    prove it, so the branch stays.
    """
    return jax.lax.cond(count >= 0, lambda t: t,
                        lambda t: jax.tree_util.tree_map(jnp.zeros_like, t), tree)


def first_true(flags, size: int, counts=None):
    """Indices of the first ``size`` True entries of flags (n,), in order.

    ``counts``: ``cumsum(flags)`` where the caller has it already.
    Returns (idx (size,) int32 (0 past the end), valid (size,) bool, count () int32 of all True).
    """
    n = flags.shape[0]
    rank = (cumsum(flags.astype(jnp.int32)) if counts is None else counts) - 1
    target = jnp.where(flags & (rank < size), rank, size)
    idx = jnp.zeros((size,), jnp.int32).at[target].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    count = (rank[-1] + 1).astype(jnp.int32)
    valid = jnp.arange(size) < count
    return jnp.where(valid, idx, 0), valid, count


def min_cols(x):
    """Minimum over the last axis by halving (XLA:CPU reduces short minor axes slowly)."""
    while x.shape[-1] > 1:
        n = x.shape[-1]
        h = n // 2
        m = jnp.minimum(x[..., :h], x[..., h: 2 * h])
        x = jnp.concatenate([m, x[..., 2 * h:]], axis=-1) if n % 2 else m
    return x[..., 0]


def any_rows(flags):
    """(M, C) bool -> (C,) any over rows (a matrix product: XLA:CPU reduces major axes slowly)."""
    return (jnp.ones((1, flags.shape[0]), jnp.float32) @ flags.astype(jnp.float32))[0] > 0


# ---------------------------------------- f3bb188 occjax/ground.py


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
    plane_hypotheses: int = 128
    plane_samples: int = 4096
    plane_threshold: float = 0.15
    plane_max_tilt_deg: float = 15.0
    plane_min_range: float = 3.0
    plane_max_range: float = 40.0
    plane_band: float = 1.0
    plane_refine_iters: int = 2

    def __post_init__(self):
        for name in ("num_sectors", "num_bins", "plane_hypotheses", "plane_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"GroundConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("bin_size", "slope_std", "slope_length", "noise_std", "height_std"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GroundConfig.{name} must be > 0, got {getattr(self, name)}")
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
    S, B = config.num_sectors, config.num_bins
    # computed once: XLA:CPU would otherwise redo the binning inside each of the three scatters
    cell, r, z, ok = materialize(_cells(points, mask, config), S)
    inf = jnp.float32(jnp.inf)
    zmin = jnp.full((S * B + 1,), inf).at[cell].min(jnp.where(ok, z, inf))
    low = ok & (z <= zmin[cell] + config.proto_band)
    upd = jnp.stack([r, z, jnp.ones_like(r)], axis=1)
    sums = jnp.zeros((S * B + 1, 3), jnp.float32).at[jnp.where(low, cell, S * B)].add(upd)
    sums = sums[: S * B]
    cnt = sums[:, 2]
    safe = jnp.maximum(cnt, 1.0)
    pr = jnp.where(cnt > 0, sums[:, 0] / safe, 0.0).reshape(S, B)
    pz = jnp.where(cnt > 0, sums[:, 1] / safe, 0.0).reshape(S, B)
    return pr, pz, cnt.astype(jnp.int32).reshape(S, B)


# ----------------------------------------------------------------------------------- GP


def _transition(delta, slope_std: float, slope_length: float):
    """State (height, slope) transition over ``delta`` (...) m for a slope that is an
    Ornstein-Uhlenbeck process (std ``slope_std``, correlation length ``slope_length``) and a height
    that integrates it: A = (a00, a01, a10, a11) and process noise Q = (q00, q01, q11)."""
    tau = slope_length
    qd = 2.0 * slope_std**2 / tau  # white-noise intensity of the slope
    u = -jnp.expm1(-delta / tau)  # 1 - exp(-delta / tau)
    one = jnp.ones_like(delta)
    a = (one, tau * u, jnp.zeros_like(delta), 1.0 - u)
    q00 = jnp.maximum(qd * tau**2 * (delta - tau * (u + 0.5 * u * u)), 0.0)
    q01 = qd * tau**2 * (u - 0.5 * u * (2.0 - u))
    q11 = slope_std**2 * u * (2.0 - u)
    return a, (q00, q01, q11)


def _predict(m, p, a, q):
    m0, m1 = m
    p00, p01, p11 = p
    a00, a01, a10, a11 = a
    n0, n1 = a00 * m0 + a01 * m1, a10 * m0 + a11 * m1
    # A P A^T
    t00, t01 = a00 * p00 + a01 * p01, a00 * p01 + a01 * p11
    t10, t11 = a10 * p00 + a11 * p01, a10 * p01 + a11 * p11
    r00 = t00 * a00 + t01 * a01 + q[0]
    r01 = t00 * a10 + t01 * a11 + q[1]
    r11 = t10 * a10 + t11 * a11 + q[2]
    return (n0, n1), (r00, r01, r11)


def gp_filter_smoother(loc, obs_z, obs_mask, config: GroundConfig, gate: bool = True):
    """Exact Matern-3/2 GP regression of height over range by Kalman filtering + RTS smoothing,
    with INSAC-style gating of the observations in the filter pass (near to far).

    Args:
      loc: (..., T) f32 nondecreasing ranges along the last axis, m.
      obs_z: (..., T) f32 heights, m; obs_mask: (..., T) bool locations carrying an observation.
      gate: apply the ground gate (False = plain GP regression on every masked observation).
    Returns:
      (mean, var, accepted): (..., T) posterior mean (m) and latent variance (m^2) of the ground
      height at every location given every accepted observation, and the accepted mask.
    """
    nvar = config.noise_std**2
    m_prior = -config.sensor_height
    loc = jnp.moveaxis(jnp.asarray(loc, jnp.float32), -1, 0)
    yz = jnp.moveaxis(jnp.asarray(obs_z, jnp.float32), -1, 0) - m_prior
    om = jnp.moveaxis(jnp.asarray(obs_mask, bool), -1, 0)
    batch = loc.shape[1:]
    zeros = jnp.zeros(batch, jnp.float32)
    delta = jnp.concatenate([zeros[None], jnp.maximum(loc[1:] - loc[:-1], 0.0)], axis=0)

    def fwd(carry, xs):
        m, p, known = carry
        d, y, o = xs
        a, q = _transition(d, config.slope_std, config.slope_length)
        mp, pp = _predict(m, p, a, q)
        s = pp[0] + nvar
        v = y - mp[0]
        if gate:
            g = config.gate_sigmas * jnp.sqrt(s)
            g_up = jnp.clip(g, config.gate_min, config.gate_max)
            g_down = jnp.clip(g, config.gate_min, config.gate_max_below)
            seed = jnp.abs(y) <= config.seed_tolerance
            acc = o & jnp.where(known, (v <= g_up) & (v >= -g_down), seed)
        else:
            acc = o
        k0, k1 = pp[0] / s, pp[1] / s
        vv = jnp.where(acc, v, 0.0)
        mf = (mp[0] + k0 * vv, mp[1] + k1 * vv)
        w = jnp.where(acc, s, 0.0)
        pf = (pp[0] - k0 * k0 * w, pp[1] - k0 * k1 * w, pp[2] - k1 * k1 * w)
        return (mf, pf, known | acc), (mf, pf, mp, pp, a, acc)

    p0 = (zeros + config.height_std**2, zeros, zeros + config.slope_std**2)
    init = ((zeros, zeros), p0, jnp.zeros(batch, bool))
    _, (mf, pf, mp, pp, a, acc) = jax.lax.scan(fwd, init, (delta, yz, om))

    def bwd(carry, xs):
        ms, ps = carry
        mf_k, pf_k, mp_n, pp_n, a_n = xs
        # G = Pf A^T Pp^{-1}
        f00, f01, f11 = pf_k
        a00, a01, a10, a11 = a_n
        c00, c01 = f00 * a00 + f01 * a01, f00 * a10 + f01 * a11
        c10, c11 = f01 * a00 + f11 * a01, f01 * a10 + f11 * a11
        q00, q01, q11 = pp_n
        det = q00 * q11 - q01 * q01
        i00, i01, i11 = q11 / det, -q01 / det, q00 / det
        g00, g01 = c00 * i00 + c01 * i01, c00 * i01 + c01 * i11
        g10, g11 = c10 * i00 + c11 * i01, c10 * i01 + c11 * i11
        e0, e1 = ms[0] - mp_n[0], ms[1] - mp_n[1]
        m_new = (mf_k[0] + g00 * e0 + g01 * e1, mf_k[1] + g10 * e0 + g11 * e1)
        d00, d01, d11 = ps[0] - q00, ps[1] - q01, ps[2] - q11
        # G D G^T
        h00, h01 = g00 * d00 + g01 * d01, g00 * d01 + g01 * d11
        h10, h11 = g10 * d00 + g11 * d01, g10 * d01 + g11 * d11
        p_new = (
            f00 + h00 * g00 + h01 * g01,
            f01 + h00 * g10 + h01 * g11,
            f11 + h10 * g10 + h11 * g11,
        )
        return (m_new, p_new), (m_new, p_new)

    last = (tuple(x[-1] for x in mf), tuple(x[-1] for x in pf))
    xs = (
        tuple(x[:-1] for x in mf),
        tuple(x[:-1] for x in pf),
        tuple(x[1:] for x in mp),
        tuple(x[1:] for x in pp),
        tuple(x[1:] for x in a),
    )
    _, (ms, ps) = jax.lax.scan(bwd, last, xs, reverse=True)
    mean = jnp.concatenate([ms[0], last[0][0][None]], axis=0) + m_prior
    pvar = jnp.maximum(jnp.concatenate([ps[0], last[1][0][None]], axis=0), 0.0)
    mv = lambda x: jnp.moveaxis(x, 0, -1)
    return mv(mean), mv(pvar), mv(acc)


def _fit_sectors(proto_r, proto_z, has, centres, config: GroundConfig):
    """(S, B) prototypes -> heights, valid, variance (S, B) at the bin centres."""
    c = jnp.broadcast_to(centres, proto_r.shape)
    pr = jnp.where(has, proto_r, c)
    first = has & (pr < c)
    loc = jnp.stack([jnp.where(first, pr, c), jnp.where(first, c, pr)], axis=-1)
    z = jnp.stack([jnp.where(first, proto_z, 0.0), jnp.where(first, 0.0, proto_z)], axis=-1)
    o = jnp.stack([first, has & ~first], axis=-1)
    S, B = proto_r.shape
    mean, var, acc = gp_filter_smoother(
        loc.reshape(S, 2 * B), z.reshape(S, 2 * B), o.reshape(S, 2 * B), config
    )
    mean, var, acc = mean.reshape(S, B, 2), var.reshape(S, B, 2), acc.reshape(S, B, 2)
    ci = jnp.where(first, 1, 0)[..., None]
    hc = jnp.take_along_axis(mean, ci, axis=-1)[..., 0]
    vc = jnp.take_along_axis(var, ci, axis=-1)[..., 0]
    return hc, acc.any(axis=-1), vc


def fuse_sectors(heights, variance, centres, config: GroundConfig):
    """Precision-weighted average of each cell with the cells of its neighbouring sectors at the
    same range bin: weights ``exp(-0.5 (lateral / fuse_length)^2) / (variance + noise^2)`` over
    ``|k| <= fuse_sectors`` sectors, ``lateral = centre * k * 2pi / S``. Cells deep in an occluded
    gap (large variance) thus take their height from the ground seen beside them.

    Args/returns: heights, variance (S, B); centres (B,).
    """
    S = heights.shape[0]
    if config.fuse_sectors == 0:
        return heights, variance
    num = jnp.zeros_like(heights)
    den = jnp.zeros_like(heights)
    step = 2 * np.pi / S
    for k in range(-config.fuse_sectors, config.fuse_sectors + 1):
        lat = centres * (k * step)
        w = jnp.exp(-0.5 * (lat / config.fuse_length) ** 2)[None, :]
        h = jnp.roll(heights, -k, axis=0)
        prec = w / (jnp.roll(variance, -k, axis=0) + config.noise_std**2)
        num = num + prec * h
        den = den + prec
    return num / den, 1.0 / den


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
    proto_r, proto_z, count = band_prototypes(points, mask, config)
    has = count > 0
    heights, valid, var = _fit_sectors(proto_r, proto_z, has, centres, config)
    heights, var = fuse_sectors(heights, var, centres, config)
    return PolarGround(
        heights=heights.astype(jnp.float32),
        valid=valid,
        variance=var.astype(jnp.float32),
        bin_edges=edges,
        bin_centres=centres,
    )


# ---------------------------------------- f3bb188 occjax/occlusion.py


SOURCE_MEASURED, SOURCE_OBSTACLE, SOURCE_SELF = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class OcclusionConfig:
    """Parameters and fixed capacities of the occlusion model (hashable: a static jit argument).

    Attributes:
      step: spacing ``s`` of the occluded points along a ray, m (the paper: 0.3 m).
      max_range: occluded points farther than this from the sensor are not generated, m.
      min_point_distance: points nearer the sensor than this cast no ray (m).
      max_pool_rays: capacity of the scan-level pool of candidate rays (rays that can reach any
        box of the scan); shared by all boxes of an ``occlude_scan`` call.
      max_rays_per_object: capacity of rays per object (its measured points and the rays that
        reach it).
      max_steps_per_ray: most in-box occluded points one ray contributes to one object.
      max_occluded_per_object: capacity of occluded points per object.
      ground_window: ground pieces (range bins) solved per pooled ray from its first step.
      max_long_rays: capacity of the second pool of rays whose in-box steps lie beyond the window
        (with no below-ground step in it); they get all pieces.
      self_margin: a ray whose point lies within this distance (m) of the box, on every side,
        self-occludes (source 2) rather than counting as an obstacle (source 1).

    The default capacities were sized on the 20 real KITTI training frames of the test data, with
    headroom: largest scan pool 13.6k rays (frame 19), largest object a truck at 6.6 m with 7.7k
    measured points, 8.1k candidate rays and 56k occluded points; longest in-box run of one ray
    41 steps (a truck at 70 m); at most ~280 rays per frame needed more than 8 ground pieces.
    Memory per object: ``(R + max_occluded_per_object) * 18`` bytes of output (~1.4 MB).
    ``python -m occjax.bench occlusion`` reports the overflow counts.
    """

    step: float = 0.3
    max_range: float = 120.0
    min_point_distance: float = 1e-3
    max_pool_rays: int = 20480
    max_rays_per_object: int = 10240
    max_steps_per_ray: int = 64
    max_occluded_per_object: int = 65536
    ground_window: int = 8
    max_long_rays: int = 2048
    self_margin: float = 0.2

    def __post_init__(self):
        if not self.step > 0:
            raise ValueError(f"OcclusionConfig.step must be > 0 m, got {self.step}")
        if not self.max_range > 0:
            raise ValueError(f"OcclusionConfig.max_range must be > 0 m, got {self.max_range}")
        if not self.self_margin >= 0:
            raise ValueError(f"OcclusionConfig.self_margin must be >= 0 m, got {self.self_margin}")
        for name in ("max_pool_rays", "max_rays_per_object", "max_steps_per_ray",
                     "max_occluded_per_object", "ground_window", "max_long_rays"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"OcclusionConfig.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def num_slots(self) -> int:
        """K: point slots per object (rays + occluded points)."""
        return self.max_rays_per_object + self.max_occluded_per_object


class OccludedObject(NamedTuple):
    """Measured and occluded points of one object (leading axis M from ``occlude_scan``).

    points: (K, 4) f32 x, y, z (velodyne frame, m) and o (0 measured, 1 occluded).
    source: (K,) int8 0 measured, 1 occluded behind an obstacle, 2 self-occluded; 0 where masked.
    mask: (K,) bool valid slots.
    n_measured, n_obstacle, n_self: () int32 valid slots of each source.
    n_overflow: () int32 everything that did not fit: the three parts below summed.
    n_dropped_rays: () int32 candidate rays that fit neither the pool nor the ray capacity
      (their measured point, if any, and occluded points are missing).
    n_dropped_steps: () int32 in-box steps beyond ``max_steps_per_ray``.
    n_dropped_points: () int32 occluded points beyond ``max_occluded_per_object``.
    n_rays: () int32 candidate rays of the object (kept ones: ``min(n_rays, R)``).
    """

    points: jax.Array
    source: jax.Array
    mask: jax.Array
    n_measured: jax.Array
    n_obstacle: jax.Array
    n_self: jax.Array
    n_overflow: jax.Array
    n_dropped_rays: jax.Array
    n_dropped_steps: jax.Array
    n_dropped_points: jax.Array
    n_rays: jax.Array


class _Boxes(NamedTuple):
    """Per-box constants (leading axis M), f32; see ``_box_constants``."""

    cx: jax.Array  # centre
    cy: jax.Array
    cz: jax.Array
    hl: jax.Array  # half sizes
    hw: jax.Array
    hh: jax.Array
    c: jax.Array  # cos / sin yaw
    s: jax.Array
    ox: jax.Array  # the sensor origin in the box frame
    oy: jax.Array
    oz: jax.Array
    u1x: jax.Array  # azimuth wedge of the footprint seen from the sensor: from u1 to u2
    u1y: jax.Array
    u2x: jax.Array
    u2y: jax.Array
    all_az: jax.Array  # bool: the footprint surrounds the sensor's vertical axis
    r_min: jax.Array  # horizontal distance range of the footprint from the sensor
    r_max: jax.Array
    z_bot: jax.Array
    z_top: jax.Array


def _box_constants(boxes) -> _Boxes:
    """_Boxes of (M, 7) boxes (x, y, z, l, w, h, yaw)."""
    b = jnp.asarray(boxes, jnp.float32)
    cx, cy, cz = b[:, 0], b[:, 1], b[:, 2]
    hl, hw, hh = b[:, 3] / 2, b[:, 4] / 2, b[:, 5] / 2
    c, s = jnp.cos(b[:, 6]), jnp.sin(b[:, 6])
    ox, oy = -(c * cx + s * cy), -(-s * cx + c * cy)
    oz = -cz
    # footprint corners, their azimuths about the centre's direction
    sx = jnp.array([1.0, 1.0, -1.0, -1.0], jnp.float32)
    sy = jnp.array([1.0, -1.0, -1.0, 1.0], jnp.float32)
    lx, ly = sx[None] * hl[:, None], sy[None] * hw[:, None]
    kx = cx[:, None] + c[:, None] * lx - s[:, None] * ly
    ky = cy[:, None] + s[:, None] * lx + c[:, None] * ly
    rc = jnp.hypot(cx, cy)
    ucx = jnp.where(rc > 0, cx / jnp.where(rc > 0, rc, 1.0), 1.0)
    ucy = jnp.where(rc > 0, cy / jnp.where(rc > 0, rc, 1.0), 0.0)
    ux, uy = ucx[:, None], ucy[:, None]
    delta = jnp.arctan2(ux * ky - uy * kx, ux * kx + uy * ky)
    widen = 1e-4  # rad; the wedge only has to be conservative
    d1, d2 = jnp.min(delta, axis=1) - widen, jnp.max(delta, axis=1) + widen
    dx = jnp.maximum(jnp.abs(ox) - hl, 0.0)
    dy = jnp.maximum(jnp.abs(oy) - hw, 0.0)
    around = (dx == 0) & (dy == 0)  # the footprint contains the sensor's xy
    all_az = around | (d2 - d1 >= jnp.pi - 1e-3)
    tol = 1e-3  # m
    return _Boxes(
        cx=cx, cy=cy, cz=cz, hl=hl, hw=hw, hh=hh, c=c, s=s, ox=ox, oy=oy, oz=oz,
        u1x=ucx * jnp.cos(d1) - ucy * jnp.sin(d1), u1y=ucx * jnp.sin(d1) + ucy * jnp.cos(d1),
        u2x=ucx * jnp.cos(d2) - ucy * jnp.sin(d2), u2y=ucx * jnp.sin(d2) + ucy * jnp.cos(d2),
        all_az=all_az,
        r_min=jnp.maximum(jnp.hypot(dx, dy) - tol, 0.0),
        r_max=jnp.max(jnp.hypot(kx, ky), axis=1) + tol,
        z_bot=cz - hh - tol, z_top=cz + hh + tol,
    )


def _inside(bx: _Boxes, x, y, z, margin: float = 0.0):
    """Point in box (faces included), each side grown by ``margin`` m: the predicate of
    points_in_boxes, in f32. Broadcasts."""
    rx, ry, rz = x - bx.cx, y - bx.cy, z - bx.cz
    u = bx.c * rx + bx.s * ry
    v = -bx.s * rx + bx.c * ry
    return ((jnp.abs(u) <= bx.hl + margin) & (jnp.abs(v) <= bx.hw + margin)
            & (jnp.abs(rz) <= bx.hh + margin))


def _coarse(bx: _Boxes, x, y, z, r):
    """Conservative test that the ray through P (from P on) can meet the box. Broadcasts.

    True whenever some ``lam * P`` with ``lam >= 1`` lies in the box: P's azimuth is in the
    footprint's wedge, P is no farther than the footprint, and the ray's height over the
    footprint's horizontal distances ``[r_min, r_max]`` meets ``[z_bot, z_top]``.
    """
    wedge = bx.all_az | (((bx.u1x * y - bx.u1y * x) >= 0) & ((x * bx.u2y - y * bx.u2x) >= 0))
    z1, z2 = z * bx.r_min, z * bx.r_max
    height = (jnp.maximum(z1, z2) >= bx.z_bot * r) & (jnp.minimum(z1, z2) <= bx.z_top * r)
    return wedge & (r <= bx.r_max) & height


def _slab(bx: _Boxes, x, y, z):
    """Interval ``[lo, hi]`` of ``lam`` with ``lam * P`` in the box (empty: lo > hi). Broadcasts."""
    du = bx.c * x + bx.s * y
    dv = -bx.s * x + bx.c * y

    def axis(o, d, h):
        par = d == 0
        inv = 1.0 / jnp.where(par, 1.0, d)
        t1, t2 = (-h - o) * inv, (h - o) * inv
        inside = jnp.abs(o) <= h
        lo = jnp.where(par, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
        hi = jnp.where(par, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
        return lo, hi

    lo_u, hi_u = axis(bx.ox, du, bx.hl)
    lo_v, hi_v = axis(bx.oy, dv, bx.hw)
    lo_z, hi_z = axis(bx.oz, z, bx.hh)
    return jnp.maximum(jnp.maximum(lo_u, lo_v), lo_z), jnp.minimum(jnp.minimum(hi_u, hi_v), hi_z)


def _lam(k, step_over_d):
    """Ray parameter of step k: ``(L + k s) / L``."""
    return 1.0 + k * step_over_d


def _step_range(bx: _Boxes, x, y, z, step_over_d):
    """First and last in-box step (f32) of rays P for boxes (broadcasting), first >= 1.

    Steps come from the slab interval; each end is then settled by the point predicate on the
    generated point (rounding at a face moves it by at most one step).
    """
    lo, hi = _slab(bx, x, y, z)
    inv = 1.0 / step_over_d
    k_lo = jnp.ceil(jnp.clip((lo - 1.0) * inv, -1.0, 2.0**30))
    k_hi = jnp.floor(jnp.clip((hi - 1.0) * inv, -2.0, 2.0**30))

    def ok(k):
        lam = _lam(k, step_over_d)
        return _inside(bx, x * lam, y * lam, z * lam) & (k >= 1)

    first = jnp.where(ok(k_lo - 1), k_lo - 1, jnp.where(ok(k_lo), k_lo, k_lo + 1))
    last = jnp.where(ok(k_hi + 1), k_hi + 1, jnp.where(ok(k_hi), k_hi, k_hi - 1))
    first = jnp.maximum(first, 1.0)
    last = jnp.where(lo <= hi, last, -1.0)
    return first, last


# ------------------------------------------------------------------------------------ ground


def _first_below_linear(a, b, t_lo, t_hi, dist, step):
    """First step k >= 1 (f32) with ``a t_k + b < 0`` and ``t_lo <= t_k < t_hi``, t_k = L + k s.

    One linear piece ``f(t) = a t + b`` of the height above ground along the ray; broadcasts;
    ``inf`` where there is none.
    """
    ka = jnp.maximum(jnp.ceil((t_lo - dist) / step), 1.0)
    kb = jnp.ceil((t_hi - dist) / step) - 1.0  # the last step strictly before t_hi
    below_a = a * (dist + ka * step) + b < 0
    neg = a < 0
    root = -b / jnp.where(neg, a, -1.0)  # f decreasing: below for t > root
    kr = jnp.maximum(jnp.floor((root - dist) / step) + 1.0, ka)
    kr = jnp.where(a * (dist + kr * step) + b < 0, kr, kr + 1.0)  # rounding at the root
    k = jnp.where(below_a, ka, jnp.where(neg, kr, jnp.inf))
    return jnp.where((k <= kb) & (ka <= kb), k, jnp.inf)


class _PolarPieces(NamedTuple):
    """The polar ground model as linear pieces along a ray (see ``_polar_pieces``).

    table: (S, P + W, 4) f32 per sector s and piece j: slope dg/dr and intercept of sector s, then
      of sector s + 1; P = B + 1 pieces, padded with W copies of the last.
    knots: (P + 1 + W,) f32 piece j spans ranges [knots[j], knots[j + 1]); inf-padded.
    """

    table: jax.Array
    knots: jax.Array


def _polar_pieces(ground: PolarGround, pad: int) -> _PolarPieces:
    heights = jnp.asarray(ground.heights, jnp.float32)  # (S, B)
    centres = jnp.asarray(ground.bin_centres, jnp.float32)  # (B,)
    # pieces j = 0..B between knots [0, c_0, ..., c_B-1, inf], heights [g_0, g_0, ..., g_B-1, g_B-1]
    g_ext = jnp.concatenate([heights[:, :1], heights, heights[:, -1:]], axis=1)  # (S, B + 2)
    c_ext = jnp.concatenate([jnp.zeros(1), centres, jnp.full(1, jnp.inf)])  # (B + 2,)
    width = c_ext[1:] - c_ext[:-1]
    slope = jnp.where(jnp.isfinite(width), (g_ext[:, 1:] - g_ext[:, :-1]) / width, 0.0)
    # height above ground on piece j: (zeta - slope rho) t + icpt
    icpt = slope * c_ext[None, :-1] - g_ext[:, :-1]
    per = jnp.stack([slope, icpt, jnp.roll(slope, -1, 0), jnp.roll(icpt, -1, 0)], axis=-1)
    per = jnp.concatenate([per, jnp.repeat(per[:, -1:], pad, axis=1)], axis=1)
    knots = jnp.concatenate([c_ext, jnp.full(pad, jnp.inf)])
    return _PolarPieces(per, knots)


def _polar_first_below(pieces: _PolarPieces, x, y, z, dist, step, start, width: int):
    """First below-ground step (C,) f32 (inf: none) over pieces ``start .. start + width - 1``."""
    num_sectors = pieces.table.shape[0]
    s0, _, w = sector_weights(jnp.arctan2(y, x), num_sectors)
    tab = jax.vmap(lambda s, j: jax.lax.dynamic_slice(pieces.table, (s, j, 0), (1, width, 4)))(
        s0, start
    )[:, 0]  # (C, width, 4): one contiguous row slice per ray
    kn = jax.vmap(lambda j: jax.lax.dynamic_slice(pieces.knots, (j,), (width + 1,)))(start)
    wc = w[:, None]
    sl = (1 - wc) * tab[..., 0] + wc * tab[..., 2]
    ic = (1 - wc) * tab[..., 1] + wc * tab[..., 3]
    rho = jnp.sqrt(x * x + y * y) / dist  # dr / dt
    inv_rho = jnp.where(rho > 0, 1.0 / jnp.where(rho > 0, rho, 1.0), jnp.inf)[:, None]
    t_knots = jnp.where(kn == 0, 0.0, kn * inv_rho)
    k = _first_below_linear((z / dist)[:, None] - sl * rho[:, None], ic, t_knots[:, :-1],
                            t_knots[:, 1:], dist[:, None], step)
    return min_cols(k)


def _first_below_full(ground, x, y, z, dist, step):
    """First below-ground step (C,) f32 of the rays through P over the whole ray (inf: never).

    Along a ray ``Q = t * P / L`` the ground height is linear in t on each piece (one piece for a
    plane; for the polar model, between consecutive range-bin centres, constant before the first
    and after the last), so the first step below each piece is solved in closed form.
    """
    if ground is None:
        return jnp.full(dist.shape, jnp.inf, jnp.float32)
    if isinstance(ground, PlaneGround):
        coef = jnp.asarray(ground.coef, jnp.float32)
        a = (z - coef[0] * x - coef[1] * y) / dist
        return _first_below_linear(a, -coef[2], 0.0, jnp.inf, dist, step)
    if isinstance(ground, PolarGround):
        pieces = _polar_pieces(ground, 0)
        n_pieces = pieces.table.shape[1]
        start = jnp.zeros(dist.shape, jnp.int32)
        return _polar_first_below(pieces, x, y, z, dist, step, start, n_pieces)
    raise TypeError(
        f"occlusion: ground must be PolarGround, PlaneGround or None, got {type(ground).__name__}"
    )


def ray_stops(ground, xyz, config: OcclusionConfig = OcclusionConfig()):
    """Last valid step index of the rays through points xyz (C, 3) -> (C,) int32.

    ``min(first below-ground step - 1, last step within max_range)``; 0 where not even step 1 is
    valid. Exact closed form over the whole ray (see ``_first_below_full``).
    """
    xyz = jnp.asarray(xyz, jnp.float32)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    dist = jnp.maximum(jnp.sqrt(x * x + y * y + z * z), config.min_point_distance)
    k = _first_below_full(ground, x, y, z, dist, config.step)
    return _cut(k, dist, config).astype(jnp.int32)


def _cut(k_ground, dist, config: OcclusionConfig):
    """Last valid step (f32) from the first below-ground step and max_range."""
    k_range = jnp.floor((config.max_range - dist) / config.step)
    return jnp.clip(jnp.minimum(k_ground - 1.0, k_range), 0.0, 2.0**30)


def _pool_stops(ground, px, py, pz, pd, first, last, ok, config: OcclusionConfig):
    """Last valid step (C,) f32 of the pooled rays, and (M, C) bool: unresolved (overflow).

    Only the steps up to each ray's last in-box step (any box) matter. For the polar model the
    pieces are solved over a window of ``ground_window`` pieces from the first step; rays whose
    in-box steps reach beyond it without a below-ground step in it get all pieces, in a second
    pool of ``max_long_rays``; rays that fit neither are unresolved for the boxes concerned.
    """
    step = config.step
    no = jnp.zeros(first.shape, bool)
    if not isinstance(ground, PolarGround):
        return _cut(_first_below_full(ground, px, py, pz, pd, step), pd, config), no
    W, CL = config.ground_window, config.max_long_rays
    pieces = _polar_pieces(ground, W)
    n_pieces = pieces.table.shape[1] - W
    rho = jnp.sqrt(px * px + py * py) / pd
    r_first = rho * (pd + step)
    start = jnp.searchsorted(pieces.knots[: n_pieces + 1], r_first, side="right") - 1
    start = jnp.clip(start, 0, n_pieces - 1).astype(jnp.int32)
    k_win = materialize(_polar_first_below(pieces, px, py, pz, pd, step, start, W), start[0])
    r_end = pieces.knots[start + W]  # ranges the window covers: [.., r_end)
    beyond = ok & (first <= last) & (rho * (pd + last * step) >= r_end) & jnp.isinf(k_win)
    long_any = any_rows(beyond)

    def solve_long(size):  # the first `size` long rays get all pieces
        def solve(k_win):
            idx, long_ok, _ = first_true(long_any, size)
            k_long = _first_below_full(ground, px[idx], py[idx], pz[idx], pd[idx], step)
            return k_win.at[jnp.where(long_ok, idx, first.shape[1])].set(k_long, mode="drop")
        return solve

    # few rays are long (far occluders): solve them at the smallest size that holds them all
    sizes = sorted({min(s, CL) for s in (64, 512)} | {CL})
    n_long = jnp.sum(long_any.astype(jnp.int32))
    branch = jnp.searchsorted(jnp.asarray(sizes[:-1], jnp.int32), n_long, side="left")
    k = jax.lax.switch(branch, [solve_long(s) for s in sizes], k_win)
    unresolved = long_any & (cumsum(long_any.astype(jnp.int32)) > CL)
    return _cut(k, pd, config), beyond & unresolved[None, :]


# ------------------------------------------------------------------------------------ rays


class Candidates(NamedTuple):
    """Which scan points cast a ray that can reach some box (stage 1 of ``occlude_scan``).

    rank: (N,) int32 inclusive running count of candidate points (a point is a candidate where
      its count rises); ``rank[-1]`` = all candidates.
    n_candidates: () int32 candidate points (the scan-level pool needs this many slots).
    """

    rank: jax.Array
    n_candidates: jax.Array


class RayPool(NamedTuple):
    """The candidate rays of a scan and, for every box, their in-box step ranges (stage 2).

    rays: (C, 4) f32 pooled rays: the point P (x, y, z, m) and ``s / |OP|``; padding 0, 0, 0, 1.
    inside: (M, C) bool P lies in the box (a measured point).
    near: (M, C) bool P lies in the box grown by ``self_margin`` (a self-occluding ray).
    first, last: (M, C) f32 first and last occluded step k inside the box, ground and range cut
      applied (``first > last``: none).
    n_lost: (M,) int32 rays of the box lost to the pool or long-ray capacity (overflow).
    n_rays: (M,) int32 pooled rays of the box (P inside, or some step inside): its ray need.
    n_steps: (M,) int32 in-box steps of the box after the per-ray cap ``max_steps_per_ray``:
      its occluded-point need.
    """

    rays: jax.Array
    inside: jax.Array
    near: jax.Array
    first: jax.Array
    last: jax.Array
    n_lost: jax.Array
    n_rays: jax.Array
    n_steps: jax.Array


def _scan_arrays(scan_xyz, scan_mask, boxes, box_mask, config: OcclusionConfig):
    """x, y, z, horizontal range r, distance (N,) f32, valid points (N,) and valid boxes (M,)
    of the inputs of ``occlude_scan``."""
    xyz = jnp.asarray(scan_xyz, jnp.float32)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    n = x.shape[0]
    boxes = jnp.asarray(boxes, jnp.float32).reshape(-1, 7)
    m = boxes.shape[0]
    valid = jnp.ones((n,), bool) if scan_mask is None else jnp.asarray(scan_mask, bool)
    box_ok = jnp.ones((m,), bool) if box_mask is None else jnp.asarray(box_mask, bool)
    box_ok = box_ok & jnp.all(boxes[:, 3:6] > 0, axis=1) & jnp.all(jnp.isfinite(boxes), axis=1)
    r = jnp.sqrt(x * x + y * y)
    dist = jnp.sqrt(r * r + z * z)
    valid = valid & (dist >= config.min_point_distance) & jnp.isfinite(dist)
    return x, y, z, r, dist, valid, box_ok


def _coarse_rows(x, y, z, r, valid, boxes, box_ok):
    """(M, N) bool: the conservative per-box candidate test ``_coarse`` of every valid point."""
    col = jax.tree_util.tree_map(lambda v: v[:, None], _box_constants(boxes))
    return _coarse(col, x, y, z, r) & valid & box_ok[:, None]


def _candidates(scan_xyz, scan_mask, boxes, box_mask, config: OcclusionConfig) -> Candidates:
    x, y, z, r, _, valid, box_ok = _scan_arrays(scan_xyz, scan_mask, boxes, box_mask, config)
    coarse = _coarse_rows(x, y, z, r, valid, boxes, box_ok)
    rank = cumsum(any_rows(coarse).astype(jnp.int32))
    return Candidates(rank=rank, n_candidates=rank[-1])


def _ray_pool(scan_xyz, scan_mask, boxes, box_mask, ground, cand: Candidates,
              config: OcclusionConfig) -> RayPool:
    x, y, z, r, dist, valid, box_ok = _scan_arrays(scan_xyz, scan_mask, boxes, box_mask, config)
    C = config.max_pool_rays
    boxes = jnp.asarray(boxes, jnp.float32).reshape(-1, 7)
    # compact the candidates into the pool, in scan order
    rank = cand.rank
    is_cand = jnp.diff(rank, prepend=0) > 0
    pool_idx, pool_ok, _ = first_true(is_cand, C, counts=rank)
    n_pool = jnp.minimum(cand.n_candidates, C)

    def lost_rays(_):  # only when the pool overflows: the candidates of each box beyond it
        late = rank > C
        coarse = _coarse_rows(x, y, z, r, valid, boxes, box_ok)
        return jnp.sum(coarse & late, axis=1).astype(jnp.int32)

    n_lost = jax.lax.cond(cand.n_candidates > C, lost_rays,
                          lambda _: jnp.zeros(boxes.shape[:1], jnp.int32), None)
    table = jnp.stack([x, y, z, config.step / jnp.where(valid, dist, 1.0)], axis=1)
    pool = jnp.where(pool_ok[:, None], table[pool_idx], jnp.array([0.0, 0.0, 0.0, 1.0]))
    px, py, pz, sod = pool[:, 0], pool[:, 1], pool[:, 2], pool[:, 3]
    pd = config.step / sod
    ok = pool_ok & box_ok[:, None]
    col = jax.tree_util.tree_map(lambda v: v[:, None], _box_constants(boxes))
    inside_p = _inside(col, px, py, pz) & ok  # (M, C)
    near_p = (_inside(col, px, py, pz, config.self_margin) & ok) | inside_p
    first, last = _step_range(col, px, py, pz, sod)
    last = jnp.where(ok, last, -1.0)
    inside_p, near_p, first, last = materialize((inside_p, near_p, first, last), n_pool)
    stop, unresolved = _pool_stops(ground, px, py, pz, pd, first, last, ok, config)
    last = materialize(jnp.where(unresolved, -1.0, jnp.minimum(last, stop)), n_pool)
    n_lost = n_lost + jnp.sum(unresolved, axis=1).astype(jnp.int32)
    has_steps = first <= last
    steps = jnp.where(has_steps, jnp.minimum(last - first + 1.0, config.max_steps_per_ray), 0.0)
    return RayPool(
        rays=pool, inside=inside_p, near=near_p, first=first, last=last, n_lost=n_lost,
        n_rays=jnp.sum(inside_p | has_steps, axis=1).astype(jnp.int32),
        n_steps=jnp.sum(steps.astype(jnp.int32), axis=1),
    )


# ------------------------------------------------------------------------------------ objects


def _rows(table, idx):
    """``table[m, idx[m, ...]]`` for table (M, n, ...) and int32 idx (M, ...): one flat row gather
    (XLA:CPU gathers rows of a flat table fast, batched gathers element by element)."""
    m, n = table.shape[:2]
    flat = table.reshape(m * n, *table.shape[2:])
    base = (jnp.arange(m, dtype=jnp.int32) * n).reshape(m, *([1] * (idx.ndim - 1)))
    return flat[idx + base]


def _objects(pool: RayPool, config: OcclusionConfig) -> OccludedObject:
    """Every box's OccludedObject from its rows of the pool (leading axis M; see the layout in
    the module docstring). Written for the whole batch of boxes at once rather than vmapped:
    XLA:CPU runs the flat forms of the scans and gathers here several times faster."""
    R, S, KO = config.max_rays_per_object, config.max_steps_per_ray, config.max_occluded_per_object
    M, C = pool.inside.shape
    f32, i32 = jnp.float32, jnp.int32
    rows = jnp.arange(M, dtype=i32)[:, None]

    # the box's rays (P in the box, or some step in it), first R of them in pool order
    has_steps = pool.first <= pool.last
    flags = pool.inside | has_steps
    rank = cumsum(flags.astype(i32), axis=1) - 1  # (M, C)
    n_cand = rank[:, -1] + 1
    target = jnp.where(flags & (rank < R), rows * R + rank, M * R)
    idx = jnp.zeros((M * R,), i32).at[target.reshape(-1)].set(
        jnp.tile(jnp.arange(C, dtype=i32), M), mode="drop").reshape(M, R)
    ray_ok = jnp.arange(R, dtype=i32)[None] < n_cand[:, None]
    idx = jnp.where(ray_ok, idx, 0)
    count = jnp.where(has_steps, pool.last - pool.first + 1.0, 0.0)
    per_box = jnp.stack([pool.first, count, pool.inside.astype(f32), pool.near.astype(f32)],
                        axis=-1)  # (M, C, 4)
    rays = jnp.concatenate([pool.rays[idx], _rows(per_box, idx)], axis=-1)  # (M, R, 8)
    rays = materialize(jnp.where(ray_ok[..., None], rays, 0.0), n_cand[0])
    meas = (rays[..., 6] > 0) & ray_ok  # P in the box: a measured point
    self_ray = (rays[..., 7] > 0) & ray_ok  # P in the grown box: its occluded points are self
    count = rays[..., 5].astype(i32)
    kept = jnp.minimum(count, S)

    # pack the occluded points: slot j -> ray r with offset[r] <= j < offset[r] + kept[r]
    end = cumsum(kept, axis=1)
    offset = end - kept
    total = end[:, -1]
    marks = jnp.zeros((M * KO,), i32).at[
        jnp.where(offset < KO, rows * KO + offset, M * KO).reshape(-1)
    ].add(1, mode="drop").reshape(M, KO)
    ray = jnp.clip(cumsum(marks, axis=1) - 1, 0, R - 1)  # (M, KO)
    info = jnp.concatenate([rays[..., :5], offset.astype(f32)[..., None],
                            self_ray.astype(f32)[..., None]], axis=-1)  # (M, R, 7)
    per_slot = materialize(_rows(info, ray), total[0])  # (M, KO, 7)
    j = jnp.arange(KO, dtype=i32)[None]
    k = per_slot[..., 4] + (j.astype(f32) - per_slot[..., 5])
    lam = _lam(k, per_slot[..., 3])
    occ_ok = j < total[:, None]
    occ_pts = jnp.where(occ_ok[..., None], per_slot[..., :3] * lam[..., None], 0.0)
    occ_src = jnp.where(occ_ok, jnp.where(per_slot[..., 6] > 0, SOURCE_SELF, SOURCE_OBSTACLE), 0)

    meas_pts = jnp.where(meas[..., None], rays[..., :3], 0.0)
    in_cap = jnp.clip(KO - offset, 0, kept)  # of each ray's points, those within the capacity
    n_self = jnp.sum(jnp.where(self_ray, in_cap, 0), axis=1)
    n_obstacle = jnp.sum(jnp.where(self_ray, 0, in_cap), axis=1)
    dropped_rays = jnp.maximum(n_cand - R, 0) + pool.n_lost
    dropped_steps = jnp.sum(count - kept, axis=1)
    dropped_points = jnp.maximum(total - KO, 0)
    o = jnp.concatenate([jnp.zeros((M, R, 1), f32), occ_ok.astype(f32)[..., None]], axis=1)
    return OccludedObject(
        points=jnp.concatenate([jnp.concatenate([meas_pts, occ_pts], axis=1), o], axis=-1),
        source=jnp.concatenate([jnp.zeros((M, R), jnp.int8), occ_src.astype(jnp.int8)], axis=1),
        mask=jnp.concatenate([meas, occ_ok], axis=1),
        n_measured=jnp.sum(meas, axis=1).astype(i32),
        n_obstacle=n_obstacle.astype(i32),
        n_self=n_self.astype(i32),
        n_overflow=(dropped_rays + dropped_steps + dropped_points).astype(i32),
        n_dropped_rays=dropped_rays.astype(i32),
        n_dropped_steps=dropped_steps.astype(i32),
        n_dropped_points=dropped_points.astype(i32),
        n_rays=(n_cand + pool.n_lost).astype(i32),
    )


# ------------------------------------------------------------------------------------ public


@functools.partial(jax.jit, static_argnames=("config",))
def candidate_rays(scan_xyz, scan_mask, boxes, box_mask,
                   config: OcclusionConfig = OcclusionConfig()) -> Candidates:
    """Stage 1 of ``occlude_scan``: which points cast a ray that can reach some box.

    A cheap conservative test per (box, point): P's azimuth lies in the wedge of the box footprint
    seen from the sensor, P is no farther than the footprint, and the ray's height over the
    footprint's distances meets the box's height range. Arguments as ``occlude_scan``; the
    ground plays no part. ``n_candidates`` is the pool size ``ray_pool`` needs.
    """
    return _candidates(scan_xyz, scan_mask, boxes, box_mask, config)


@functools.partial(jax.jit, static_argnames=("config",))
def ray_pool(scan_xyz, scan_mask, boxes, box_mask, ground, candidates: Candidates,
             config: OcclusionConfig = OcclusionConfig()) -> RayPool:
    """Stage 2 of ``occlude_scan``: the first ``max_pool_rays`` candidates and, per box, their
    exact in-box step ranges cut at the ground (``candidates`` from ``candidate_rays`` on the
    same inputs). The pool's ``n_rays`` and ``n_steps`` are the per-object capacities
    ``occluded_points`` needs."""
    return _ray_pool(scan_xyz, scan_mask, boxes, box_mask, ground, candidates, config)


@functools.partial(jax.jit, static_argnames=("config",))
def occluded_points(pool: RayPool, config: OcclusionConfig = OcclusionConfig()) -> OccludedObject:
    """Stage 3 of ``occlude_scan``: every box's measured and occluded points from its rows of
    the pool, in ``max_rays_per_object`` + ``max_occluded_per_object`` slots (leading axis M)."""
    return _objects(pool, config)


@functools.partial(jax.jit, static_argnames=("config",))
def occlude_scan(scan_xyz, scan_mask, boxes, box_mask, ground,
                 config: OcclusionConfig = OcclusionConfig()) -> OccludedObject:
    """Measured and occluded points of every box of one scan.

    The three stages ``candidate_rays`` -> ``ray_pool`` -> ``occluded_points`` in one pure,
    fixed-shape function (every capacity from ``config``). ``occlude_scan_sized`` runs the same
    stages with capacities sized to the scan.

    Args:
      scan_xyz: (N, >=3) scan points, velodyne frame, m (columns beyond 3 are ignored).
      scan_mask: (N,) bool valid points, or None for all.
      boxes: (M, 7) boxes (x, y, z, l, w, h, yaw), velodyne frame, centre.
      box_mask: (M,) bool valid boxes, or None for all; a masked box gives an all-masked object.
      ground: PolarGround, PlaneGround (from occjax.ground) or None (no ground).
      config: OcclusionConfig (static).
    Returns:
      OccludedObject whose fields have a leading axis M (see the module docstring for the layout).
    """
    cand = _candidates(scan_xyz, scan_mask, boxes, box_mask, config)
    pool = _ray_pool(scan_xyz, scan_mask, boxes, box_mask, ground, cand, config)
    return _objects(pool, config)


@functools.partial(jax.jit, static_argnames=("config",))
def occlude_object(scan_xyz, scan_mask, box, ground,
                   config: OcclusionConfig = OcclusionConfig()) -> OccludedObject:
    """Measured and occluded points of one box (7,); vmap over boxes for many.

    The same computation as ``occlude_scan`` with one box (and its own pool of candidate rays),
    so ``occlude_object(..., boxes[i], ...)`` equals ``occlude_scan(...)`` at ``i`` when the shared
    pool does not overflow. See :func:`occlude_scan` for the arguments.
    """
    out = occlude_scan(scan_xyz, scan_mask, jnp.asarray(box)[None], None, ground, config)
    return jax.tree_util.tree_map(lambda v: v[0], out)


def _capacity(need: int, floor: int, cap: int, growth: float) -> int:
    """The smallest size ``floor * growth^k`` (rounded up to a multiple of 256) >= need, at most
    ``cap``."""
    need, size = int(need), int(floor)
    while size < need and size < cap:
        size = -(-int(np.ceil(size * growth)) // 256) * 256
    return min(int(cap), size)


def sized_config(config: OcclusionConfig, *, n_candidates=None, pool: RayPool | None = None,
                 growth: float = 2**0.5, min_pool_rays: int = 1024, min_rays: int = 256,
                 min_occluded: int = 1024) -> OcclusionConfig:
    """``config`` with capacities cut to what one scan needs (host-side).

    ``n_candidates`` (from ``Candidates``) sizes ``max_pool_rays``; ``pool`` (a ``RayPool``) sizes
    ``max_rays_per_object`` and ``max_occluded_per_object`` by its largest box. Sizes grow from
    the ``min_*`` floors by ``growth`` (sqrt 2: 1024, 1536, 2048, 3072, ...; a larger growth
    compiles fewer shapes and wastes more); the capacities of ``config`` stay the upper bounds
    (a need beyond them overflows, counted as ever).
    """
    changes = {}
    if n_candidates is not None:
        changes["max_pool_rays"] = _capacity(int(n_candidates), min_pool_rays,
                                             config.max_pool_rays, growth)
    if pool is not None:
        n_rays, n_steps = (int(np.max(v)) for v in jax.device_get((pool.n_rays, pool.n_steps)))
        changes["max_rays_per_object"] = _capacity(n_rays, min_rays, config.max_rays_per_object,
                                                   growth)
        changes["max_occluded_per_object"] = _capacity(
            n_steps, min_occluded, config.max_occluded_per_object, growth)
    return dataclasses.replace(config, **changes)


def occlude_scan_sized(scan_xyz, scan_mask, boxes, box_mask, ground,
                       config: OcclusionConfig = OcclusionConfig()) -> OccludedObject:
    """``occlude_scan`` with the capacities of each stage sized to this scan (host-side).

    The stages run as three jitted calls; between them the host reads the scan's needs (two
    scalars) and picks capacities with ``sized_config`` (bounded by ``config``),
    so a scan with small objects costs little while the bounds stay generous. The counts and
    points are those of ``occlude_scan`` with ``config``; only the number of (masked) slots
    ``K`` of the result differs. Not jit-able itself (it reads the needs); use ``occlude_scan``
    inside a jitted pipeline.
    """
    cand = candidate_rays(scan_xyz, scan_mask, boxes, box_mask, config)
    pool_config = sized_config(config, n_candidates=jax.device_get(cand.n_candidates))
    pool = ray_pool(scan_xyz, scan_mask, boxes, box_mask, ground, cand, pool_config)
    return occluded_points(pool, sized_config(pool_config, pool=pool))


# ---------------------------------------- f3bb188 occjax/data/dataset.py


def padded_count(m: int) -> int:
    """Boxes are padded (masked) to ``m`` up to 4, else to an even count, so that few shapes
    are compiled while little work is spent on padding (a masked box costs about as much as a
    real one; frames with 5-9 objects carry most of a dataset's occlusion time)."""
    return max(m, 1) if m <= 4 else -(-m // 2) * 2


def pad_boxes(boxes: np.ndarray, size: int) -> tuple[jax.Array, jax.Array]:
    """(M, 7) boxes -> ((size, 7) f32 zero-padded, (size,) bool real rows) on the device; a zero
    box is degenerate and masked anyway."""
    boxes = np.asarray(boxes, np.float32).reshape(-1, 7)
    if len(boxes) > size:
        raise ValueError(f"pad_boxes: {len(boxes)} boxes do not fit {size} rows")
    padded = np.zeros((size, 7), np.float32)
    padded[: len(boxes)] = boxes
    return jax.device_put(padded), jax.device_put(np.arange(size) < len(boxes))


class PaddedScan(NamedTuple):
    """A scan on the device, zero-padded to a bucketed length (``pad_scan``).

    points: (N', C) f32 the scan's columns (x, y, z, reflectance), velodyne frame, m.
    mask: (N',) bool the real rows.
    """

    points: jax.Array
    mask: jax.Array


def pad_scan(points: np.ndarray, bucket: int = 32768) -> PaddedScan:
    """(N, C) points -> PaddedScan zero-padded to a multiple of ``bucket`` rows, so scans of
    different sizes share compiled shapes. One contiguous copy and one transfer: the jitted
    functions read columns 0-2 themselves."""
    points = np.asarray(points, np.float32)
    n = len(points)
    size = max(bucket, -(-n // bucket) * bucket)
    padded = _aligned_empty((size, points.shape[1]), np.float32)
    padded[:n] = points
    padded[n:] = 0.0
    mask = _aligned_empty((size,), np.bool_)
    mask[:n] = True
    mask[n:] = False
    return PaddedScan(jax.device_put(padded), jax.device_put(mask))


def _aligned_empty(shape, dtype, align: int = 64) -> np.ndarray:
    """An uninitialised array whose data is ``align``-byte aligned: the CPU backend then uses the
    host buffer as it is instead of copying it (a scan: 0.05 instead of ~0.4 ms)."""
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    buf = np.empty(nbytes + align, np.uint8)
    offset = (-buf.ctypes.data) % align
    return buf[offset: offset + nbytes].view(dtype).reshape(shape)



# ---------------------------------------------------------------- f3bb188's per-frame path


def baseline_frame(points, boxes):
    """Ground + occlusion of one scan (N, >=3) and its boxes (M, 7) as f3bb188 ran them:
    ``fit_ground`` of the padded scan, then ``occlude_scan_sized`` of the boxes padded to
    ``padded_count(M)``. Returns (PolarGround, OccludedObject), device arrays."""
    scan = pad_scan(points)
    ground = fit_ground(scan.points, scan.mask, GroundConfig())
    padded, box_mask = pad_boxes(boxes, padded_count(len(boxes)))
    objects = occlude_scan_sized(scan.points, scan.mask, padded, box_mask, ground,
                                 OcclusionConfig())
    return ground, objects
