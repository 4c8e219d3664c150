"""Analytic ray casting of a spinning lidar against convex primitives and a height-field ground.

Frame and units: the velodyne frame, metres, radians; the sensor sits at the origin. The
primitives (rows of ``PARAM_SIZE`` numbers) are those of :mod:`.primitives`.

Rays come from a :class:`RayGrid` of ``R`` beams (sorted by elevation, lowest first) by ``A``
azimuth columns. :func:`cast_scene` fills a depth buffer (nearest hit per ray, ``inf`` for none)
primitive by primitive, each tested only on the rays of its angular window (from its bounding
box), so the cost grows with the solid angle of the scene's shapes rather than with their number
times the number of rays. All functions are vectorised NumPy.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from occjax.synthetic.primitives import bounds_each, intersect_each

# ------------------------------------------------------------------------------------ ray grid


class RayGrid(NamedTuple):
    """The beams of a spinning lidar.

    Attributes:
      elevations: (R,) beam elevations, rad, ascending.
      azimuths: (A,) column azimuths, rad; column j covers [-pi + j * res, -pi + (j + 1) * res)
        and fires at its centre.
      dirs: (R, A, 3) unit directions.
    """

    elevations: np.ndarray
    azimuths: np.ndarray
    dirs: np.ndarray

    @property
    def resolution(self) -> float:
        return 2 * np.pi / len(self.azimuths)


def make_ray_grid(elevations_deg: Sequence[float], azimuth_resolution_deg: float) -> RayGrid:
    """A :class:`RayGrid`; the azimuth resolution is rounded so that 360 deg holds whole columns.

    Grids are cached (every frame uses the same sensor) and their arrays are read-only.
    """
    key = tuple(float(e) for e in np.ravel(elevations_deg))
    return _cached_ray_grid(key, float(azimuth_resolution_deg))


@functools.lru_cache(maxsize=8)
def _cached_ray_grid(elevations_deg: tuple[float, ...], azimuth_resolution_deg: float) -> RayGrid:
    el = np.sort(np.radians(np.asarray(elevations_deg, float)))
    num_cols = int(round(360.0 / azimuth_resolution_deg))
    res = 2 * np.pi / num_cols
    az = -np.pi + (np.arange(num_cols) + 0.5) * res
    el_g, az_g = np.meshgrid(el, az, indexing="ij")
    dirs = np.stack([np.cos(el_g) * np.cos(az_g), np.cos(el_g) * np.sin(az_g), np.sin(el_g)], -1)
    for a in (el, az, dirs):
        a.setflags(write=False)
    return RayGrid(el, az, dirs)


class Interval(NamedTuple):
    """Directions from the origin that can meet a box: azimuth ``centre +/- half`` (rad; half = pi
    when the box surrounds the z axis) and elevation ``[el_lo, el_hi]`` (rad)."""

    centre: float
    half: float
    el_lo: float
    el_hi: float


def angular_interval(box: np.ndarray) -> Interval:
    """The :class:`Interval` of directions from the origin that meet the axis-aligned ``box``
    (2, 3) [min, max] (exact for the azimuth of a box not around the z axis, conservative for the
    elevation)."""
    return Interval(*(float(v) for v in angular_intervals(np.asarray(box)[None])[0]))


def angular_intervals(boxes: np.ndarray) -> np.ndarray:
    """(P, 4) :class:`Interval` rows (centre, half, el_lo, el_hi) of axis-aligned boxes (P, 2, 3)
    [min, max], all at once (see :func:`angular_interval`)."""
    boxes = np.asarray(boxes, float).reshape(-1, 2, 3)
    lo, hi = boxes[:, 0], boxes[:, 1]
    corner_x = np.stack([lo[:, 0], lo[:, 0], hi[:, 0], hi[:, 0]], 1)  # (P, 4)
    corner_y = np.stack([lo[:, 1], hi[:, 1], lo[:, 1], hi[:, 1]], 1)
    rho_max = np.max(np.hypot(corner_x, corner_y), axis=1)
    around_z = (lo[:, 0] <= 0) & (0 <= hi[:, 0]) & (lo[:, 1] <= 0) & (0 <= hi[:, 1])
    # boxes around the z axis take every azimuth; the others span their corners' azimuths
    ref = np.arctan2((lo[:, 1] + hi[:, 1]) / 2, (lo[:, 0] + hi[:, 0]) / 2)
    delta = np.arctan2(corner_y, corner_x) - ref[:, None]
    delta = (delta + np.pi) % (2 * np.pi) - np.pi
    delta_min, delta_max = delta.min(axis=1), delta.max(axis=1)
    centre = np.where(around_z, 0.0, ref + (delta_min + delta_max) / 2)
    half = np.where(around_z, np.pi, (delta_max - delta_min) / 2)
    rho_nearest = np.hypot(np.clip(0.0, lo[:, 0], hi[:, 0]), np.clip(0.0, lo[:, 1], hi[:, 1]))
    rho_min = np.where(around_z, 0.0, rho_nearest)
    el_hi = np.arctan2(hi[:, 2], np.where(hi[:, 2] > 0, rho_min, rho_max))
    el_lo = np.arctan2(lo[:, 2], np.where(lo[:, 2] > 0, rho_max, rho_min))
    return np.stack([centre, half, el_lo, el_hi], 1)


def intervals_overlap(a: Interval, others) -> np.ndarray:
    """(n,) bool: which of ``others`` (a list of :class:`Interval` or an (n, 4) array of them)
    share directions with ``a``."""
    if len(others) == 0:
        return np.zeros(0, bool)
    o = np.asarray(others, float)
    d = np.abs((o[:, 0] - a.centre + np.pi) % (2 * np.pi) - np.pi)
    return (d <= o[:, 1] + a.half + 1e-9) & (o[:, 2] <= a.el_hi) & (o[:, 3] >= a.el_lo)


def angular_window(grid: RayGrid, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Beam rows and azimuth columns whose rays can meet the axis-aligned ``box`` (2, 3).

    Conservative (one extra column and the nearest beams either side); the columns wrap at
    +/- pi. Returns (rows (r,), cols (c,)) int arrays.
    """
    window = angular_windows(grid, angular_intervals(np.asarray(box)[None]))[0]
    return np.arange(window[0], window[1]), _window_cols(window, len(grid.azimuths))


def angular_windows(grid: RayGrid, intervals: np.ndarray) -> np.ndarray:
    """(P, 4) int64 windows ``(r0, r1, j0, j1)`` of (P, 4) interval rows (see
    :func:`angular_window`): beam rows ``r0 <= r < r1`` and azimuth columns ``j0..j1`` inclusive,
    unwrapped (``j mod A`` is the column)."""
    centre, half, el_lo, el_hi = np.asarray(intervals, float).reshape(-1, 4).T
    res = grid.resolution
    num_rows, num_cols = len(grid.elevations), len(grid.azimuths)
    full_turn = half >= np.pi
    j0 = np.where(full_turn, 0, np.floor((centre - half + np.pi) / res).astype(np.int64) - 1)
    j1 = np.where(
        full_turn, num_cols - 1, np.floor((centre + half + np.pi) / res).astype(np.int64) + 1
    )
    r0 = np.maximum(np.searchsorted(grid.elevations, el_lo) - 1, 0)
    r1 = np.minimum(np.searchsorted(grid.elevations, el_hi, side="right") + 1, num_rows)
    return np.stack([r0, r1, j0, j1], 1).astype(np.int64)


def _window_cols(window: np.ndarray, num_cols: int) -> np.ndarray:
    """(c,) azimuth columns of one :func:`angular_windows` row, in order, wrapped at +/- pi."""
    return np.arange(window[2], window[3] + 1) % num_cols


def interval_grid(iv: Interval, num_az: int, num_el: int) -> tuple[np.ndarray, np.ndarray]:
    """(azimuths (num_az,), elevations (num_el,)) rad of :func:`interval_rays` (cell centres)."""
    half = min(iv.half, np.pi)
    az = iv.centre + (np.arange(num_az) + 0.5) / num_az * 2 * half - half
    el = iv.el_lo + (np.arange(num_el) + 0.5) / num_el * (iv.el_hi - iv.el_lo)
    return az, el


def interval_rays(iv: Interval, num_az: int, num_el: int) -> np.ndarray:
    """(num_el * num_az, 3) unit directions on a regular grid over an interval (cell centres)."""
    az, el = interval_grid(iv, num_az, num_el)
    e, a = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)


# rad: growth of the intervals in rays_within, far above the angular error of a computed hit
# (below 1e-8 rad even for rays grazing a cylinder or an ellipsoid)
_ANGLE_MARGIN = 1e-6


def rays_within(az: np.ndarray, el: np.ndarray, intervals: np.ndarray) -> np.ndarray:
    """(M, num_el * num_az) bool: which rays of an :func:`interval_grid` (ordered as
    :func:`interval_rays`) point into each of the (M, 4) intervals, grown by a margin: the rays
    outside one cannot meet its box."""
    iv = np.asarray(intervals, float).reshape(-1, 4)
    centre, half, el_lo, el_hi = (iv[:, k : k + 1] for k in range(4))
    d_az = np.abs((az[None, :] - centre + np.pi) % (2 * np.pi) - np.pi)  # (M, num_az)
    az_ok = (d_az <= half + _ANGLE_MARGIN) | (half >= np.pi)
    el_ok = (el[None, :] >= el_lo - _ANGLE_MARGIN) & (el[None, :] <= el_hi + _ANGLE_MARGIN)
    return (el_ok[:, :, None] & az_ok[:, None, :]).reshape(len(iv), len(el) * len(az))


def nearest_hit(
    kinds, params, dirs: np.ndarray, origin=(0.0, 0.0, 0.0), candidates=None
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of rays against a list of primitives: (t (n,), index into the list (n,), -1).

    ``candidates``: optionally, per primitive, the ascending indices of the only rays that can
    meet it (e.g. from :func:`rays_within`); it is cast on those alone. The result is the same
    bit for bit: a ray's range depends on that ray only, except that NumPy computes a one-row
    matrix product with another BLAS routine (a dot product, rounded differently), so a
    primitive with a single candidate ray is cast on all rays.
    """
    t = np.full(len(dirs), np.inf)
    idx = np.full(len(dirs), -1, np.int64)
    cast, ray_sets = [], []  # the primitives cast, and their rays (None: all)
    for i in range(len(kinds)):
        rays = None if candidates is None else np.asarray(candidates[i])
        if rays is not None and len(rays) == 0:
            continue
        cast.append(i)
        ray_sets.append(None if rays is None or len(rays) in (1, len(dirs)) else rays)
    ranges = intersect_each(
        [kinds[i] for i in cast],
        [params[i] for i in cast],
        [dirs if rays is None else dirs[rays] for rays in ray_sets],
        origin,
    )
    for i, rays, ti in zip(cast, ray_sets, ranges, strict=True):
        if rays is None:
            closer = ti < t
            t[closer] = ti[closer]
            idx[closer] = i
        else:
            closer = ti < t[rays]
            t[rays[closer]] = ti[closer]
            idx[rays[closer]] = i
    return t, idx


# ------------------------------------------------------------------------------------- casting


class Hits(NamedTuple):
    """Nearest hit of every ray of a grid.

    Attributes:
      t: (R, A) float64 range to the nearest hit (the sensor is at the origin), ``inf`` for none.
      primitive: (R, A) int32 index of the primitive hit, -1 for the ground or no hit.
    """

    t: np.ndarray
    primitive: np.ndarray


class ObjectCast(NamedTuple):
    """One shape (a group of primitives) cast on its own, on its angular window.

    Attributes:
      rows, cols: the window's beam rows (r,) and azimuth columns (c,).
      t: (r, c) range to the shape's nearest hit on its own (nothing else in the scene), ``inf``.
      primitive: (r, c) int32 index of the shape's primitive giving that hit, -1 for none.
    """

    rows: np.ndarray
    cols: np.ndarray
    t: np.ndarray
    primitive: np.ndarray


def cast_scene(
    grid: RayGrid,
    kinds: np.ndarray,
    params: np.ndarray,
    groups: np.ndarray,
    ground_t: np.ndarray | None = None,
    boxes: np.ndarray | None = None,
) -> tuple[Hits, dict[int, ObjectCast]]:
    """Casts every ray against every primitive (and a precomputed ground range).

    Args:
      grid: the rays.
      kinds: (P,) int primitive kinds; params: (P, PARAM_SIZE) rows.
      groups: (P,) int group of each primitive (an object id >= 0, or negative for clutter).
        Each non-negative group is also cast on its own (see :class:`ObjectCast`).
      ground_t: (R, A) range of each ray's ground hit (``inf`` for none); None for no ground.
      boxes: (P, 2, 3) the primitives' :func:`primitives.bounds` when already known.
    Returns:
      (scene hits, {group: ObjectCast}) where the scene hit is the nearest over everything.
    """
    shape = grid.dirs.shape[:2]
    num_cols = shape[1]
    t = np.full(shape, np.inf) if ground_t is None else np.array(ground_t, dtype=np.float64)
    prim = np.full(shape, -1, dtype=np.int32)
    if boxes is None:
        boxes = bounds_each(kinds, params)
    windows = angular_windows(grid, angular_intervals(np.asarray(boxes).reshape(-1, 2, 3)))
    window_cols = [_window_cols(w, num_cols) for w in windows]
    alone: dict[int, ObjectCast] = {}
    col_position: dict[int, np.ndarray] = {}  # per group: (A,) index in its cols, -1 outside
    for g in sorted({int(g) for g in groups if g >= 0}):
        members = np.flatnonzero(groups == g)
        rows = np.unique(np.concatenate([np.arange(*windows[i, :2]) for i in members]))
        cols = _union_cols([window_cols[i] for i in members], num_cols)
        alone[g] = ObjectCast(
            rows,
            cols,
            np.full((len(rows), len(cols)), np.inf),
            np.full((len(rows), len(cols)), -1, np.int32),
        )
        col_position[g] = np.full(num_cols, -1)
        col_position[g][cols] = np.arange(len(cols))
    # every primitive on the rays of its window (row slice, column slice or indices), all cast
    # at once, then depth-tested in index order
    windowed = [i for i in range(len(kinds)) if windows[i, 1] > windows[i, 0]]
    blocks = [(slice(*windows[i, :2]), _as_index(window_cols[i])) for i in windowed]
    ranges = intersect_each(
        [kinds[i] for i in windowed],
        [params[i] for i in windowed],
        [grid.dirs[block].reshape(-1, 3) for block in blocks],
    )
    for i, block, ti in zip(windowed, blocks, ranges, strict=True):
        r0, r1 = windows[i, :2]
        cols = window_cols[i]
        ti = ti.reshape(r1 - r0, len(cols))
        _keep_nearer(t, prim, block, ti, i)
        g = int(groups[i])
        if g >= 0:
            cast = alone[g]
            # the window's rows are a run inside the group's sorted rows
            first_row = int(np.searchsorted(cast.rows, r0))
            rows_in_cast = slice(first_row, first_row + r1 - r0)
            positions = col_position[g][cols]
            if np.any(positions < 0):
                raise AssertionError("primitive window outside its group's window")
            cols_in_cast = _as_index(positions)
            _keep_nearer(cast.t, cast.primitive, (rows_in_cast, cols_in_cast), ti, i)
    return Hits(t, prim), alone


def _as_index(positions: np.ndarray) -> slice | np.ndarray:
    """``positions`` (n,) as a slice when they are a consecutive ascending run (a view instead of
    a gathered copy), else unchanged."""
    start = int(positions[0])
    if np.array_equal(positions, np.arange(start, start + len(positions))):
        return slice(start, start + len(positions))
    return positions


def _keep_nearer(
    t: np.ndarray, prim: np.ndarray, block: tuple, t_new: np.ndarray, index: int
) -> None:
    """Depth test of one primitive's ranges ``t_new`` (r, c) on the block (row slice, column
    slice or indices) of the buffers ``t`` and ``prim`` (R, A): nearer ranges and ``index`` are
    written."""
    block_t, block_p = t[block], prim[block]
    closer = t_new < block_t
    if not closer.any():
        return
    block_t[closer] = t_new[closer]
    block_p[closer] = index
    if not isinstance(block[1], slice):  # column indices gathered a copy: write it back
        t[block], prim[block] = block_t, block_p


def _union_cols(col_sets: list[np.ndarray], num_cols: int) -> np.ndarray:
    """Union of azimuth column windows, ordered along azimuth starting after the widest gap."""
    mask = np.zeros(num_cols, bool)
    for c in col_sets:
        mask[c] = True
    cols = np.flatnonzero(mask)
    if len(cols) in (0, num_cols):
        return cols
    gaps = np.diff(np.concatenate([cols, [cols[0] + num_cols]]))
    start = (int(np.argmax(gaps)) + 1) % len(cols)
    return np.roll(cols, -start)
