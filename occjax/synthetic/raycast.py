"""Analytic ray casting of a spinning lidar against convex primitives and a height-field ground.

Frame and units: the velodyne frame, metres, radians; the sensor sits at the origin.

Primitives (one row of ``PARAM_SIZE`` float64 numbers each, see :func:`poly`, :func:`cylinder`,
:func:`ellipsoid`):

* ``POLY`` convex polytope ``{x : n_k . x <= d_k, k < K}``, K <= ``MAX_PLANES``. Layout
  ``[K, n_0x, n_0y, n_0z, d_0, n_1x, ...]``; unused planes are ``(0, 0, 0, 1)`` (always true).
* ``CYLINDER`` finite capped cylinder. Layout ``[cx, cy, cz, ax, ay, az, radius, half_length]``
  (centre, unit axis).
* ``ELLIPSOID`` ``{x : |R^T (x - c) / r| <= 1}``. Layout ``[cx, cy, cz, R (9, row-major), rx, ry,
  rz]`` (centre, rotation whose columns are the semi-axes' directions, semi-axes).

Rays come from a :class:`RayGrid` of ``R`` beams (sorted by elevation, lowest first) by ``A``
azimuth columns. :func:`cast_scene` fills a depth buffer (nearest hit per ray, ``inf`` for none)
primitive by primitive, each tested only on the rays of its angular window (from its bounding
box), so the cost grows with the solid angle of the scene's shapes rather than with their number
times the number of rays. All functions are vectorised NumPy.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

POLY, CYLINDER, ELLIPSOID = 0, 1, 2
KIND_NAMES = ("poly", "cylinder", "ellipsoid")
MAX_PLANES = 8
PARAM_SIZE = 1 + 4 * MAX_PLANES  # 33
_EPS = 1e-9


# ------------------------------------------------------------------------------------ primitives


def poly(planes: np.ndarray) -> np.ndarray:
    """Packs (K, 4) half-spaces ``n . x <= d`` (rows ``(nx, ny, nz, d)``) into a POLY row."""
    planes = np.asarray(planes, dtype=np.float64).reshape(-1, 4)
    if len(planes) > MAX_PLANES:
        raise ValueError(f"a polytope has at most {MAX_PLANES} planes, got {len(planes)}")
    norms = np.linalg.norm(planes[:, :3], axis=1, keepdims=True)
    if np.any(norms < 1e-12):
        raise ValueError("a polytope plane has a zero normal")
    planes = planes / norms
    row = np.zeros(PARAM_SIZE)
    row[0] = len(planes)
    pad = np.tile([0.0, 0.0, 0.0, 1.0], (MAX_PLANES, 1))
    pad[: len(planes)] = planes
    row[1:] = pad.ravel()
    return row


def box_planes(centre: Sequence[float], size: Sequence[float]) -> np.ndarray:
    """(6, 4) half-spaces of an axis-aligned box with ``centre`` (3,) and full ``size`` (3,)."""
    c, half = np.asarray(centre, float), np.asarray(size, float) / 2
    rows = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            rows.append([*n, sign * c[axis] + half[axis]])
    return np.array(rows)


def cylinder(centre, axis, radius: float, half_length: float) -> np.ndarray:
    """A CYLINDER row (the axis is normalised)."""
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    row = np.zeros(PARAM_SIZE)
    row[:8] = [*np.asarray(centre, float), *a, radius, half_length]
    return row


def ellipsoid(centre, radii, rotation=None) -> np.ndarray:
    """An ELLIPSOID row; ``rotation`` (3, 3) defaults to the identity."""
    rot = np.eye(3) if rotation is None else np.asarray(rotation, float)
    row = np.zeros(PARAM_SIZE)
    row[:3] = centre
    row[3:12] = rot.ravel()
    row[12:15] = radii
    return row


def _planes(row: np.ndarray) -> np.ndarray:
    return row[1:].reshape(MAX_PLANES, 4)[: int(row[0])]


def transform(
    kind: int, row: np.ndarray, rotation: np.ndarray, translation: np.ndarray
) -> np.ndarray:
    """The primitive moved by ``x -> rotation @ x + translation`` (rotation (3, 3) orthonormal)."""
    rot, t = np.asarray(rotation, float), np.asarray(translation, float)
    out = row.copy()
    if kind == POLY:
        planes = _planes(row)
        n = planes[:, :3] @ rot.T
        d = planes[:, 3] + n @ t
        out[1 : 1 + 4 * len(planes)] = np.column_stack([n, d]).ravel()
    elif kind == CYLINDER:
        out[:3] = rot @ row[:3] + t
        out[3:6] = rot @ row[3:6]
    elif kind == ELLIPSOID:
        out[:3] = rot @ row[:3] + t
        out[3:12] = (rot @ row[3:12].reshape(3, 3)).ravel()
    else:
        raise ValueError(f"unknown primitive kind {kind}")
    return out


def poly_vertices(row: np.ndarray) -> np.ndarray:
    """(V, 3) vertices of a bounded POLY (every feasible intersection of three planes)."""
    planes = _planes(row)
    k = len(planes)
    idx = np.array([(i, j, m) for i in range(k) for j in range(i + 1, k) for m in range(j + 1, k)])
    a = planes[idx, :3]  # (T, 3, 3)
    b = planes[idx, 3]
    ok = np.abs(np.linalg.det(a)) > 1e-10
    pts = np.linalg.solve(a[ok], b[ok][..., None])[..., 0]
    feasible = np.all(pts @ planes[:, :3].T <= planes[:, 3] + 1e-7, axis=1)
    verts = pts[feasible]
    if len(verts) < 4:
        raise ValueError("polytope is empty or unbounded")
    return verts


def bounds(kind: int, row: np.ndarray) -> np.ndarray:
    """(2, 3) axis-aligned bounding box [min, max] of a primitive (exact for all three kinds)."""
    if kind == POLY:
        v = poly_vertices(row)
        return np.stack([v.min(0), v.max(0)])
    if kind == CYLINDER:
        c, a, r, hl = row[:3], row[3:6], row[6], row[7]
        ext = hl * np.abs(a) + r * np.sqrt(np.clip(1 - a**2, 0, 1))
        return np.stack([c - ext, c + ext])
    if kind == ELLIPSOID:
        c, rot, radii = row[:3], row[3:12].reshape(3, 3), row[12:15]
        ext = np.sqrt(((rot * radii[None, :]) ** 2).sum(1))
        return np.stack([c - ext, c + ext])
    raise ValueError(f"unknown primitive kind {kind}")


# ---------------------------------------------------------------------------------- intersection


def intersect(kind: int, row: np.ndarray, dirs: np.ndarray, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Distance along each ray to its first entry into the primitive.

    Args:
      kind, row: the primitive.
      dirs: (n, 3) unit ray directions.
      origin: (3,) common ray origin, outside the primitive.
    Returns:
      (n,) float64 ray parameter t > 0 of the nearest surface point, ``inf`` where the ray misses.
    """
    o = np.asarray(origin, float)
    dirs = np.asarray(dirs, float)
    if kind == POLY:
        planes = _planes(row)
        nd = dirs @ planes[:, :3].T  # (n, K)
        num = planes[:, 3] - planes[:, :3] @ o  # (K,)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / nd
        t_in = np.max(np.where(nd < 0, t, -np.inf), axis=1)
        t_out = np.min(np.where(nd > 0, t, np.inf), axis=1)
        outside = np.any((nd == 0) & (num < 0), axis=1)
        hit = (t_in <= t_out) & (t_in > _EPS) & ~outside
        return np.where(hit, t_in, np.inf)
    if kind == CYLINDER:
        c, a, r, hl = row[:3], row[3:6], row[6], row[7]
        w = o - c
        d_par = dirs @ a
        w_par = w @ a
        d_perp = dirs - d_par[:, None] * a
        w_perp = w - w_par * a
        qa = np.einsum("ij,ij->i", d_perp, d_perp)
        qb = 2 * d_perp @ w_perp
        qc = w_perp @ w_perp - r * r
        disc = qb * qb - 4 * qa * qc
        best = np.full(len(dirs), np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            sq = np.sqrt(np.maximum(disc, 0))
            for sign in (-1.0, 1.0):
                ts = (-qb + sign * sq) / (2 * qa)
                ok = (disc >= 0) & (qa > 1e-14) & (ts > _EPS) & (np.abs(w_par + ts * d_par) <= hl)
                best = np.where(ok & (ts < best), ts, best)
            for cap in (-hl, hl):
                tc = (cap - w_par) / d_par
                p = w_perp + tc[:, None] * d_perp
                ok = (np.abs(d_par) > 1e-14) & (tc > _EPS) & (np.einsum("ij,ij->i", p, p) <= r * r)
                best = np.where(ok & (tc < best), tc, best)
        return best
    if kind == ELLIPSOID:
        c, rot, radii = row[:3], row[3:12].reshape(3, 3), row[12:15]
        wl = (rot.T @ (o - c)) / radii
        dl = (dirs @ rot) / radii
        qa = np.einsum("ij,ij->i", dl, dl)
        qb = 2 * dl @ wl
        qc = wl @ wl - 1
        disc = qb * qb - 4 * qa * qc
        with np.errstate(invalid="ignore"):
            t = (-qb - np.sqrt(disc)) / (2 * qa)
        return np.where((disc >= 0) & (t > _EPS), t, np.inf)
    raise ValueError(f"unknown primitive kind {kind}")


def normals(kind: int, row: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n, 3) outward unit normals of the primitive's surface at ``points`` (n, 3) on it."""
    p = np.asarray(points, float)
    if kind == POLY:
        planes = _planes(row)
        dist = p @ planes[:, :3].T - planes[:, 3]  # ~0 on the supporting face
        return planes[np.argmax(dist, axis=1), :3]
    if kind == CYLINDER:
        c, a, r, hl = row[:3], row[3:6], row[6], row[7]
        w = p - c
        along = w @ a
        radial = w - along[:, None] * a
        rad_len = np.linalg.norm(radial, axis=1)
        on_cap = (hl - np.abs(along)) < (r - rad_len)
        with np.errstate(invalid="ignore", divide="ignore"):
            side = radial / rad_len[:, None]
        cap = np.sign(along)[:, None] * a
        return np.where(on_cap[:, None], cap, np.nan_to_num(side))
    if kind == ELLIPSOID:
        c, rot, radii = row[:3], row[3:12].reshape(3, 3), row[12:15]
        g = (((p - c) @ rot) / radii**2) @ rot.T
        return g / np.linalg.norm(g, axis=1, keepdims=True)
    raise ValueError(f"unknown primitive kind {kind}")


def inside(kind: int, row: np.ndarray, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(n,) bool: the points lie in the closed solid (grown by about ``margin`` m)."""
    p = np.asarray(points, float)[:, :3]
    if kind == POLY:
        planes = _planes(row)
        return np.all(p @ planes[:, :3].T <= planes[:, 3] + margin, axis=1)
    if kind == CYLINDER:
        c, a, r, hl = row[:3], row[3:6], row[6], row[7]
        w = p - c
        along = w @ a
        radial = np.linalg.norm(w - along[:, None] * a, axis=1)
        return (np.abs(along) <= hl + margin) & (radial <= r + margin)
    if kind == ELLIPSOID:
        c, rot, radii = row[:3], row[3:12].reshape(3, 3), row[12:15]
        local = (p - c) @ rot
        return np.sum((local / (radii + margin)) ** 2, axis=1) <= 1.0
    raise ValueError(f"unknown primitive kind {kind}")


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
    """A :class:`RayGrid`; the azimuth resolution is rounded so that 360 deg holds whole columns."""
    el = np.sort(np.radians(np.asarray(elevations_deg, float)))
    num_cols = int(round(360.0 / azimuth_resolution_deg))
    res = 2 * np.pi / num_cols
    az = -np.pi + (np.arange(num_cols) + 0.5) * res
    el_g, az_g = np.meshgrid(el, az, indexing="ij")
    dirs = np.stack([np.cos(el_g) * np.cos(az_g), np.cos(el_g) * np.sin(az_g), np.sin(el_g)], -1)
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
    lo, hi = box
    corners = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])
    rho_max = float(np.max(np.hypot(corners[:, 0], corners[:, 1])))
    if lo[0] <= 0 <= hi[0] and lo[1] <= 0 <= hi[1]:
        centre, half, rho_min = 0.0, np.pi, 0.0
    else:
        ref = np.arctan2((lo[1] + hi[1]) / 2, (lo[0] + hi[0]) / 2)
        delta = np.arctan2(corners[:, 1], corners[:, 0]) - ref
        delta = (delta + np.pi) % (2 * np.pi) - np.pi
        centre = float(ref + (delta.min() + delta.max()) / 2)
        half = float((delta.max() - delta.min()) / 2)
        rho_min = float(np.hypot(np.clip(0.0, lo[0], hi[0]), np.clip(0.0, lo[1], hi[1])))
    el_hi = float(np.arctan2(hi[2], rho_min if hi[2] > 0 else rho_max))
    el_lo = float(np.arctan2(lo[2], rho_max if lo[2] > 0 else rho_min))
    return Interval(centre, half, el_lo, el_hi)


def intervals_overlap(a: Interval, others: list[Interval]) -> np.ndarray:
    """(n,) bool: which of ``others`` share directions with ``a``."""
    if not others:
        return np.zeros(0, bool)
    o = np.array(others)
    d = np.abs((o[:, 0] - a.centre + np.pi) % (2 * np.pi) - np.pi)
    return (d <= o[:, 1] + a.half + 1e-9) & (o[:, 2] <= a.el_hi) & (o[:, 3] >= a.el_lo)


def angular_window(grid: RayGrid, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Beam rows and azimuth columns whose rays can meet the axis-aligned ``box`` (2, 3).

    Conservative (one extra column and the nearest beams either side); the columns wrap at
    +/- pi. Returns (rows (r,), cols (c,)) int arrays.
    """
    iv = angular_interval(box)
    res = grid.resolution
    num_cols = len(grid.azimuths)
    if iv.half >= np.pi:
        cols = np.arange(num_cols)
    else:
        j0 = int(np.floor((iv.centre - iv.half + np.pi) / res)) - 1
        j1 = int(np.floor((iv.centre + iv.half + np.pi) / res)) + 1
        cols = np.arange(j0, j1 + 1) % num_cols
    r0 = max(int(np.searchsorted(grid.elevations, iv.el_lo)) - 1, 0)
    r1 = min(
        int(np.searchsorted(grid.elevations, iv.el_hi, side="right")) + 1, len(grid.elevations)
    )
    return np.arange(r0, r1), cols


def interval_rays(iv: Interval, num_az: int, num_el: int) -> np.ndarray:
    """(num_el * num_az, 3) unit directions on a regular grid over an interval (cell centres)."""
    half = min(iv.half, np.pi)
    az = iv.centre + (np.arange(num_az) + 0.5) / num_az * 2 * half - half
    el = iv.el_lo + (np.arange(num_el) + 0.5) / num_el * (iv.el_hi - iv.el_lo)
    e, a = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)


def nearest_hit(
    kinds, params, dirs: np.ndarray, origin=(0.0, 0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of rays against a list of primitives: (t (n,), index into the list (n,), -1)."""
    t = np.full(len(dirs), np.inf)
    idx = np.full(len(dirs), -1, np.int64)
    for i, (k, p) in enumerate(zip(kinds, params, strict=True)):
        ti = intersect(int(k), p, dirs, origin)
        closer = ti < t
        t[closer] = ti[closer]
        idx[closer] = i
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
      boxes: (P, 2, 3) the primitives' :func:`bounds` when already known.
    Returns:
      (scene hits, {group: ObjectCast}) where the scene hit is the nearest over everything.
    """
    shape = grid.dirs.shape[:2]
    t = np.full(shape, np.inf) if ground_t is None else np.array(ground_t, dtype=np.float64)
    prim = np.full(shape, -1, dtype=np.int32)
    if boxes is None:
        boxes = [bounds(int(k), p) for k, p in zip(kinds, params, strict=True)]
    windows = [angular_window(grid, b) for b in boxes]
    alone: dict[int, ObjectCast] = {}
    for g in sorted({int(g) for g in groups if g >= 0}):
        members = np.flatnonzero(groups == g)
        rows = np.unique(np.concatenate([windows[i][0] for i in members]))
        cols = _union_cols([windows[i][1] for i in members], shape[1])
        alone[g] = ObjectCast(
            rows,
            cols,
            np.full((len(rows), len(cols)), np.inf),
            np.full((len(rows), len(cols)), -1, np.int32),
        )
    for i, (k, p) in enumerate(zip(kinds, params, strict=True)):
        rows, cols = windows[i]
        if len(rows) == 0 or len(cols) == 0:
            continue
        ix = np.ix_(rows, cols)
        d = grid.dirs[ix].reshape(-1, 3)
        ti = intersect(int(k), p, d).reshape(len(rows), len(cols))
        closer = ti < t[ix]
        if closer.any():
            block_t, block_p = t[ix], prim[ix]
            block_t[closer] = ti[closer]
            block_p[closer] = i
            t[ix], prim[ix] = block_t, block_p
        g = int(groups[i])
        if g >= 0:
            cast = alone[g]
            ri = np.searchsorted(cast.rows, rows)
            ci = _col_positions(cast.cols, cols)
            jx = np.ix_(ri, ci)
            block_t, block_p = cast.t[jx], cast.primitive[jx]
            closer = ti < block_t
            block_t[closer] = ti[closer]
            block_p[closer] = i
            cast.t[jx], cast.primitive[jx] = block_t, block_p
    return Hits(t, prim), alone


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


def _col_positions(window_cols: np.ndarray, cols: np.ndarray) -> np.ndarray:
    lookup = np.full(int(max(window_cols.max(), cols.max())) + 1, -1)
    lookup[window_cols] = np.arange(len(window_cols))
    pos = lookup[cols]
    if np.any(pos < 0):
        raise AssertionError("primitive window outside its group's window")
    return pos
