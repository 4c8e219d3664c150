"""The synthetic ground: a street with slope, undulation, camber, curbs and raised sidewalks.

The ground is a height field ``z = terrain_height(params, x, y)`` in the velodyne frame (m), given
by ``TERRAIN_SIZE`` float64 numbers (stored per frame in the ground truth, so anyone can evaluate
it). Layout (index: meaning):

* 0 ``z0``: height under the sensor (``-sensor_height``); the field is shifted so that
  ``terrain_height(params, 0, 0) == z0`` exactly.
* 1, 2 ``gx, gy``: constant slope (m/m) along velodyne x and y.
* 3 ``heading``: direction of the road's centreline at the sensor (rad from +x).
* 4 ``offset``: the sensor's lateral position from the centreline (m, + is left).
* 5 ``curvature``: the centreline bends as ``lateral -= curvature * s**2 / 2`` (1/m).
* 6 ``half_width``: road half width W (curb to centreline), m.
* 7, 8 ``sidewalk_left``, ``sidewalk_right``: sidewalk widths beyond the curbs, m.
* 9, 10 ``curb_left``, ``curb_right``: curb heights (sidewalk above road), m.
* 11 ``curb_ramp``: horizontal width over which a curb rises (smoothstep), m.
* 12 ``camber``: how much lower the road edge is than the centreline, m.
* 13, 14 ``verge_slope``, ``verge_max``: beyond the sidewalks the ground rises at ``verge_slope``
  (m/m, may be negative: a drop) up to ``|verge_max|`` m.
* 15..26: three undulations ``amp * sin(kx x + ky y + phase)`` as (amp, kx, ky, phase) each.
* 27, 28, 29: albedo of asphalt, sidewalk, verge.
* 30, 31 ``crossing_s``, ``crossing_half_width``: a cross street (an intersection) centred at
  road coordinate ``s = crossing_s`` with that half width (m; 0 = none): there the curbs, the
  sidewalks and the verge give way to asphalt at the road edge's height (the curbs end in ramps
  of ``curb_ramp``, the verge regains its height over ``CROSSING_VERGE_RAMP`` beyond the edge).

Road coordinates: ``s`` along the centreline and ``lateral`` across it (+ left), see
:func:`road_coordinates`. The road is ``|lateral| <= W``; sidewalks run to ``W + sidewalk_*``.
Parameter vectors of 30 numbers (made before the crossing existed) read as having none.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np

from occjax.synthetic.raycast import RayGrid

TERRAIN_SIZE = 32
NUM_UNDULATIONS = 3


class Terrain(NamedTuple):
    """Named view of a terrain parameter vector (see the module docstring)."""

    z0: float
    gx: float
    gy: float
    heading: float
    offset: float
    curvature: float
    half_width: float
    sidewalk_left: float
    sidewalk_right: float
    curb_left: float
    curb_right: float
    curb_ramp: float
    camber: float
    verge_slope: float
    verge_max: float
    undulations: np.ndarray  # (3, 4) amp, kx, ky, phase
    albedo_road: float
    albedo_sidewalk: float
    albedo_verge: float
    crossing_s: float = 0.0
    crossing_half_width: float = 0.0


def unpack(params: np.ndarray) -> Terrain:
    p = np.asarray(params, dtype=np.float64)
    if p.shape == (30,):
        p = np.concatenate([p, np.zeros(2)])
    if p.shape != (TERRAIN_SIZE,):
        raise ValueError(f"terrain params must have shape ({TERRAIN_SIZE},), got {p.shape}")
    return Terrain(
        *[float(v) for v in p[:15]],
        p[15:27].reshape(NUM_UNDULATIONS, 4),
        *[float(v) for v in p[27:32]],
    )


def pack(t: Terrain) -> np.ndarray:
    head = [
        t.z0,
        t.gx,
        t.gy,
        t.heading,
        t.offset,
        t.curvature,
        t.half_width,
        t.sidewalk_left,
        t.sidewalk_right,
        t.curb_left,
        t.curb_right,
        t.curb_ramp,
        t.camber,
        t.verge_slope,
        t.verge_max,
    ]
    tail = [
        t.albedo_road,
        t.albedo_sidewalk,
        t.albedo_verge,
        t.crossing_s,
        t.crossing_half_width,
    ]
    return np.concatenate([head, np.asarray(t.undulations, float).ravel(), tail])


def road_coordinates(params: np.ndarray, x, y) -> tuple[np.ndarray, np.ndarray]:
    """(s, lateral) road coordinates of velodyne points (x, y), m; lateral > 0 is left."""
    t = _cached_terrain(params)
    c, s_ = np.cos(t.heading), np.sin(t.heading)
    x, y = np.asarray(x, float), np.asarray(y, float)
    s = c * x + s_ * y
    lateral = -s_ * x + c * y + t.offset - 0.5 * t.curvature * s**2
    return s, lateral


def road_frame(params: np.ndarray, s) -> tuple[np.ndarray, np.ndarray]:
    """Point on the centreline at road coordinate ``s`` (x, y) and the road's heading there."""
    t = _cached_terrain(params)
    s = np.asarray(s, float)
    lateral0 = -t.offset + 0.5 * t.curvature * s**2  # lateral of (s, 0) in the unbent frame
    c, sn = np.cos(t.heading), np.sin(t.heading)
    x = c * s - sn * lateral0
    y = sn * s + c * lateral0
    return np.stack([x, y], -1), t.heading + np.arctan(t.curvature * s)


def from_road(params: np.ndarray, s, lateral) -> np.ndarray:
    """Velodyne (x, y) of road coordinates (s, lateral) (exact inverse of road_coordinates)."""
    t = _cached_terrain(params)
    s, lateral = np.asarray(s, float), np.asarray(lateral, float)
    lat_unbent = lateral - t.offset + 0.5 * t.curvature * s**2
    c, sn = np.cos(t.heading), np.sin(t.heading)
    return np.stack([c * s - sn * lat_unbent, sn * s + c * lat_unbent], -1)


def _sin(arg):
    """sin of float64 arguments, reduced to [-pi, pi] in float64 and evaluated in float32 (about
    20x faster than NumPy's float64 sin here; error < 1e-6)."""
    turns = np.rint(arg * (0.5 / np.pi))
    turns *= 2 * np.pi
    reduced = np.subtract(arg, turns, out=turns)
    wave = reduced.astype(np.float32)
    return np.sin(wave, out=wave).astype(np.float64)


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


CROSSING_VERGE_RAMP = 2.0  # m: beyond the cross street's edge the verge regains its height


def crossing_weight(t: Terrain, s, ramp: float | None = None):
    """1 inside the cross street (road coordinate ``s``), 0 outside; smooth over ``ramp`` m
    inside its edge (default ``curb_ramp``; a negative ramp: outside the edge)."""
    if t.crossing_half_width <= 0:
        return np.zeros_like(np.asarray(s, float))
    return _crossing_weight_at(t, np.abs(s - t.crossing_s), ramp)


def _crossing_weight_at(t: Terrain, distance, ramp: float | None = None):
    """:func:`crossing_weight` from the ``distance`` |s - crossing_s| (m) to the cross street's
    centre line (shared by the two weights of :func:`_raw_height`)."""
    ramp = t.curb_ramp if ramp is None else ramp
    edge = t.crossing_half_width + max(-ramp, 0.0)
    return _smoothstep((edge - distance) / abs(ramp))


def _raw_height(t: Terrain, x, y):
    # In-place ufuncs evaluate the same IEEE operations, in the same order, as
    # ``z = gx x + gy y + sum(waves) - camber u^2 + curb + verge`` written out (see
    # _raw_height_scalar), with fewer temporaries.
    x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    shape = x.shape
    x, y = x.ravel(), y.ravel()
    c, sn = np.cos(t.heading), np.sin(t.heading)
    s = c * x
    s += sn * y
    lat = -sn * x
    lat += c * y
    lat += t.offset
    bend = 0.5 * t.curvature * s
    bend *= s
    lat -= bend
    z = t.gx * x
    z += t.gy * y
    arg, arg_y = bend, np.empty_like(x)  # scratch
    for amp, kx, ky, phase in t.undulations:
        np.multiply(kx, x, out=arg)
        arg += np.multiply(ky, y, out=arg_y)
        arg += phase
        wave = _sin(arg)
        wave *= amp
        z += wave
    left = lat > 0
    abs_lat = np.abs(lat, out=lat)
    u = abs_lat / t.half_width
    np.minimum(u, 1.0, out=u)
    u *= u
    u *= t.camber
    z -= u
    excess = abs_lat - t.half_width  # beyond the curb line
    curb = _smoothstep(excess / t.curb_ramp)
    curb *= np.where(left, t.curb_left, t.curb_right)
    beyond = np.subtract(excess, np.where(left, t.sidewalk_left, t.sidewalk_right), out=excess)
    lim = abs(t.verge_max)
    verge = np.maximum(beyond, 0.0, out=beyond)
    np.multiply(t.verge_slope, verge, out=verge)
    np.clip(verge, -lim, lim, out=verge)
    if t.crossing_half_width > 0:
        distance = np.abs(s - t.crossing_s)
        curb *= 1.0 - _crossing_weight_at(t, distance)
        verge *= 1.0 - _crossing_weight_at(t, distance, -CROSSING_VERGE_RAMP)
    z += curb
    z += verge
    return z.reshape(shape)


def _raw_height_scalar(t: Terrain, x: float, y: float) -> float:
    """:func:`_raw_height` at one point, in plain Python (the same operations)."""
    c, sn = math.cos(t.heading), math.sin(t.heading)
    s = c * x + sn * y
    lat = -sn * x + c * y + t.offset - 0.5 * t.curvature * s * s
    z = t.gx * x + t.gy * y
    for amp, kx, ky, phase in t.undulations.tolist():
        arg = kx * x + ky * y + phase
        arg = arg - 2 * math.pi * round(arg * (0.5 / math.pi))
        z += amp * float(np.sin(np.float32(arg)))
    abs_lat = abs(lat)
    u = min(abs_lat / t.half_width, 1.0)
    z -= t.camber * (u * u)
    left = lat > 0
    v = min(max((abs_lat - t.half_width) / t.curb_ramp, 0.0), 1.0)
    curb = v * v * (3 - 2 * v) * (t.curb_left if left else t.curb_right)
    beyond = abs_lat - t.half_width - (t.sidewalk_left if left else t.sidewalk_right)
    lim = abs(t.verge_max)
    verge = min(max(t.verge_slope * max(beyond, 0.0), -lim), lim)
    if t.crossing_half_width > 0:
        curb *= 1.0 - float(crossing_weight(t, s))
        verge *= 1.0 - float(crossing_weight(t, s, -CROSSING_VERGE_RAMP))
    return z + curb + verge


# Points per block of :func:`terrain_height`: the ~90 elementwise passes of _raw_height then run
# on L2-resident temporaries (about 2x faster on large inputs; elementwise, so the same bits).
_HEIGHT_BLOCK = 8192


@functools.lru_cache(maxsize=16)
def _unpacked_with_base(params_bytes: bytes) -> tuple[Terrain, float]:
    """(:func:`unpack`, shift ``z0 - _raw_height(0, 0)``) of float64 parameters given as bytes
    (cached: placing a frame's objects evaluates the same ground hundreds of times)."""
    t = unpack(np.frombuffer(params_bytes, np.float64))
    t.undulations.setflags(write=False)
    return t, t.z0 - _raw_height_scalar(t, 0.0, 0.0)


def _cached_terrain(params: np.ndarray) -> Terrain:
    """:func:`unpack`, cached (its undulations are read-only)."""
    return _unpacked_with_base(np.asarray(params, np.float64).tobytes())[0]


def terrain_height(params: np.ndarray, x, y) -> np.ndarray:
    """Ground height z (m, velodyne frame) at (x, y) (any matching shapes)."""
    t, base = _unpacked_with_base(np.asarray(params, np.float64).tobytes())
    if np.ndim(x) == 0 and np.ndim(y) == 0:
        return np.float64(base + _raw_height_scalar(t, float(x), float(y)))
    x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    flat_x, flat_y = x.ravel(), y.ravel()
    z = np.empty(flat_x.shape)
    for start in range(0, len(z), _HEIGHT_BLOCK):
        block = slice(start, start + _HEIGHT_BLOCK)
        z[block] = base + _raw_height(t, flat_x[block], flat_y[block])
    return z.reshape(x.shape)


def terrain_ceiling(params: np.ndarray, x, y) -> np.ndarray:
    """An upper bound of :func:`terrain_height` at (x, y) (m): the height's slope term plus the
    most the other terms can add (waves, negative camber, curbs, verge) and a margin far above
    rounding. Cheap: points above it are certainly above the ground."""
    t, base = _unpacked_with_base(np.asarray(params, np.float64).tobytes())
    rise = (
        float(np.abs(t.undulations[:, 0]).sum())
        + max(-t.camber, 0.0)
        + max(t.curb_left, t.curb_right, 0.0)
        + abs(t.verge_max)
    )
    return base + t.gx * np.asarray(x, float) + t.gy * np.asarray(y, float) + (rise + 1e-6)


def terrain_normal(params: np.ndarray, x, y, eps: float = 0.01) -> np.ndarray:
    """(..., 3) upward unit normal of the ground (central differences over ``eps`` m)."""
    dzdx = (terrain_height(params, x + eps, y) - terrain_height(params, x - eps, y)) / (2 * eps)
    dzdy = (terrain_height(params, x, y + eps) - terrain_height(params, x, y - eps)) / (2 * eps)
    n = np.stack([-dzdx, -dzdy, np.ones_like(dzdx)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def terrain_albedo(params: np.ndarray, x, y) -> np.ndarray:
    """Diffuse reflectance of the ground at (x, y): asphalt with lane markings, sidewalk, verge."""
    t = _cached_terrain(params)
    s, lat = road_coordinates(params, x, y)
    a = np.where(np.abs(lat) <= t.half_width, t.albedo_road, t.albedo_sidewalk)
    a = np.where(
        (lat > t.half_width + t.sidewalk_left) | (-lat > t.half_width + t.sidewalk_right),
        t.albedo_verge,
        a,
    )
    a = np.where(crossing_weight(t, s) > 0.5, t.albedo_road, a)
    edge = np.abs(np.abs(lat) - (t.half_width - 0.3)) < 0.08
    centre = (np.abs(lat) < 0.08) & ((s % 9.0) < 3.0)
    a = np.where(edge | centre, 0.62, a)
    x, y = np.asarray(x, float), np.asarray(y, float)
    texture = 0.03 * _sin(1.7 * x + 0.3) * _sin(2.3 * y + 1.1) + 0.02 * _sin(0.37 * x - 0.61 * y)
    return np.clip(a + texture, 0.0, 1.0)


def _first_reaching(phi: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """(L, A) int64: for each ascending level l and row a of the non-decreasing ``phi`` (A, J),
    the first j with ``phi[a, j] >= levels[l]`` (J if none): one sorted search per row."""
    first = np.empty((len(phi), len(levels)), np.int64)
    for row, out in zip(phi, first, strict=True):
        out[:] = row.searchsorted(levels)
    return np.ascontiguousarray(first.T)


@functools.lru_cache(maxsize=4)
def _profile_points(azimuths_bytes: bytes, max_range: float, num_samples: int) -> tuple:
    """:func:`cast_terrain`'s profile samples for float64 column azimuths given as bytes
    (cached: the same for every frame): ranges rho (J,), cos and sin of the azimuths (A,) and the
    sample points x, y (A, J), read-only."""
    azimuths = np.frombuffer(azimuths_bytes, np.float64)
    rho = np.geomspace(1.5, max_range * 1.05, num_samples)
    ca, sa = np.cos(azimuths), np.sin(azimuths)
    points = (rho, ca, sa, rho[None, :] * ca[:, None], rho[None, :] * sa[:, None])
    for a in points:
        a.setflags(write=False)
    return points


def cast_terrain(
    params: np.ndarray, grid: RayGrid, max_range: float, num_samples: int = 160, refine: int = 5
) -> np.ndarray:
    """Range of each ray's first ground crossing, (R, A) float64, ``inf`` beyond ``max_range``.

    Every column shares one azimuth, so the ground along it is a profile ``h(rho)`` of horizontal
    distance. A beam of elevation ``e`` is above the ground at ``rho`` while ``e > atan2(h, rho)``;
    it first meets the ground at the first sample where the running maximum of ``atan2(h, rho)``
    reaches ``e`` (a sorted search on that monotone curve). The crossing is then refined inside
    the bracketing sample interval by false position (Illinois) on the true height function.
    """
    rho, ca, sa, profile_x, profile_y = _profile_points(
        np.asarray(grid.azimuths, np.float64).tobytes(), float(max_range), int(num_samples)
    )
    h = terrain_height(params, profile_x, profile_y)  # (A, J)
    phi = np.maximum.accumulate(np.arctan2(h, rho[None, :]), axis=1)  # (A, J) non-decreasing
    el = grid.elevations  # (R,)
    num_rows, num_cols = len(el), len(ca)
    lo = _first_reaching(phi, el)  # (R, A)
    found = (lo < num_samples) & (lo > 0)
    rr, cc = np.nonzero(found)
    j = lo[rr, cc]
    a, b = rho[j - 1], rho[j]
    tan_e = np.tan(el)[rr]
    cx, sx = ca[cc], sa[cc]
    # f = rho tan(e) - h(rho): f(a) > 0 >= f(b) from the profile samples; Illinois false position
    fa = a * tan_e - h[cc, j - 1]
    fb = b * tan_e - h[cc, j]
    kept = np.zeros(len(a), np.int8)  # +1: b was kept last step, -1: a was kept
    for _ in range(refine):
        m = a + fa / (fa - fb) * (b - a)
        fm = m * tan_e - terrain_height(params, m * cx, m * sx)
        above = fm > 0
        fb_next = np.where(above & (kept == 1), 0.5 * fb, fb)
        fa_next = np.where(~above & (kept == -1), 0.5 * fa, fa)
        a, fa = np.where(above, m, a), np.where(above, fm, fa_next)
        b, fb = np.where(above, b, m), np.where(above, fb_next, fm)
        kept = np.where(above, 1, -1).astype(np.int8)
    rho_hit = a + fa / (fa - fb) * (b - a)
    t = np.full((num_rows, num_cols), np.inf)
    t[rr, cc] = rho_hit / np.cos(el)[rr]
    t[t > max_range] = np.inf
    return t
