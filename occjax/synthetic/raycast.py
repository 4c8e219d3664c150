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

import functools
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


@functools.lru_cache(maxsize=MAX_PLANES + 1)
def _plane_triples(num_planes: int) -> np.ndarray:
    """(T, 3) read-only indices of every set of three planes out of ``num_planes``, ascending."""
    k = num_planes
    idx = np.array([(i, j, m) for i in range(k) for j in range(i + 1, k) for m in range(j + 1, k)])
    idx.setflags(write=False)
    return idx


def poly_vertices(row: np.ndarray) -> np.ndarray:
    """(V, 3) vertices of a bounded POLY (every feasible intersection of three planes)."""
    return _poly_vertices_each([row])[0]


def _poly_vertices_each(rows: Sequence[np.ndarray]) -> list[np.ndarray]:
    """:func:`poly_vertices` of several POLY rows: the 3x3 determinants and solves of all of them
    in one stacked call each (NumPy factors every matrix of a stack on its own)."""
    plane_sets = [_planes(row) for row in rows]
    triples = [_plane_triples(len(planes)) for planes in plane_sets]
    a = np.concatenate([planes[idx, :3] for planes, idx in zip(plane_sets, triples, strict=True)])
    b = np.concatenate([planes[idx, 3] for planes, idx in zip(plane_sets, triples, strict=True)])
    ok = np.abs(np.linalg.det(a)) > 1e-10  # (T,) over every polytope's triples
    pts_all = np.linalg.solve(a[ok], b[ok][..., None])[..., 0]
    owner = np.repeat(np.arange(len(rows)), [len(idx) for idx in triples])[ok]  # of each point
    starts = np.searchsorted(owner, np.arange(len(rows)))
    ends = np.searchsorted(owner, np.arange(len(rows)), side="right")
    out = []
    for planes, start, end in zip(plane_sets, starts, ends, strict=True):
        pts = pts_all[start:end]
        feasible = np.all(pts @ planes[:, :3].T <= planes[:, 3] + 1e-7, axis=1)
        verts = pts[feasible]
        if len(verts) < 4:
            raise ValueError("polytope is empty or unbounded")
        out.append(verts)
    return out


def bounds(kind: int, row: np.ndarray) -> np.ndarray:
    """(2, 3) axis-aligned bounding box [min, max] of a primitive (exact for all three kinds)."""
    return bounds_each([kind], np.asarray(row)[None])[0]


def bounds_each(kinds: Sequence[int], rows: np.ndarray) -> np.ndarray:
    """(P, 2, 3) :func:`bounds` of each primitive, kind by kind on stacked rows (the polytopes'
    vertices solved together)."""
    kinds = np.asarray(kinds, np.int64).reshape(-1)
    rows = np.asarray(rows, float).reshape(-1, PARAM_SIZE)
    if np.any((kinds != POLY) & (kinds != CYLINDER) & (kinds != ELLIPSOID)):
        raise ValueError(f"unknown primitive kind in {np.unique(kinds)}")
    out = np.empty((len(kinds), 2, 3))
    polys = np.flatnonzero(kinds == POLY)
    if len(polys):
        for i, v in zip(polys, _poly_vertices_each(rows[polys]), strict=True):
            out[i] = v.min(0), v.max(0)
    cyl = rows[kinds == CYLINDER]  # centre, unit axis, radius, half length
    c, a, r, hl = cyl[:, :3], cyl[:, 3:6], cyl[:, 6:7], cyl[:, 7:8]
    ext = hl * np.abs(a) + r * np.sqrt(np.clip(1 - a**2, 0, 1))
    out[kinds == CYLINDER] = np.stack([c - ext, c + ext], 1)
    ell = rows[kinds == ELLIPSOID]  # centre, rotation, semi-axes
    c, rot, radii = ell[:, :3], ell[:, 3:12].reshape(-1, 3, 3), ell[:, 12:15]
    ext = np.sqrt(((rot * radii[:, None, :]) ** 2).sum(2))
    out[kinds == ELLIPSOID] = np.stack([c - ext, c + ext], 1)
    return out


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
    return intersect_each([kind], [row], [dirs], origin)[0]


def intersect_each(
    kinds: Sequence[int],
    rows: Sequence[np.ndarray],
    dirs_list: Sequence[np.ndarray],
    origin=(0.0, 0.0, 0.0),
) -> list[np.ndarray]:
    """:func:`intersect` of each primitive ``(kinds[i], rows[i])`` on its own rays
    ``dirs_list[i]`` (n_i, 3): the (n_i,) ranges, bit for bit the same, in far fewer NumPy calls.

    The primitives are cast kind by kind: each primitive's matrix products are still computed
    on its own rays (BLAS rounds a product the same whichever rows come with it, from two rows
    on), and all the elementwise work once on the rays of every primitive of the kind together,
    with each primitive's scalars repeated per ray. A primitive with a single ray is cast on
    its own (NumPy takes another routine for a one-row product).
    """
    o = np.asarray(origin, float)
    dirs_list = [np.asarray(d, float) for d in dirs_list]
    kinds = np.asarray(kinds, np.int64).reshape(-1)
    single = np.array([len(d) == 1 for d in dirs_list], bool)
    # polytopes are batched by plane count (the batch pads its rows to the most planes)
    plane_count = np.array(
        [int(row[0]) if k == POLY else 0 for k, row in zip(kinds, rows, strict=True)], np.int64
    )
    out: list = [None] * len(dirs_list)
    for kind, count in sorted(set(zip(kinds.tolist(), plane_count.tolist(), strict=True))):
        of_kind = (kinds == kind) & (plane_count == count)
        batches = [np.flatnonzero(of_kind & ~single)]
        batches += [[i] for i in np.flatnonzero(of_kind & single)]
        for batch in batches:
            if len(batch) == 0:
                continue
            ranges = _intersect_kind(
                kind, [rows[i] for i in batch], [dirs_list[i] for i in batch], o
            )
            for i, t in zip(batch, ranges, strict=True):
                out[i] = t
    return out


def _intersect_kind(kind: int, rows, dirs_list, o) -> list[np.ndarray]:
    """:func:`intersect_each` of primitives of one kind."""
    rows = [np.asarray(row, float) for row in rows]
    sizes = np.array([len(d) for d in dirs_list], np.int64)
    ends = np.cumsum(sizes)
    blocks = [slice(e - n, e) for n, e in zip(sizes.tolist(), ends.tolist(), strict=True)]
    per_ray = np.repeat(np.arange(len(rows)), sizes)  # the primitive of each ray
    if kind == POLY:
        t = _intersect_polys(rows, dirs_list, blocks, len(per_ray), o)
    elif kind == CYLINDER:
        t = _intersect_cylinders(rows, dirs_list, blocks, per_ray, o)
    elif kind == ELLIPSOID:
        t = _intersect_ellipsoids(rows, dirs_list, blocks, per_ray, o)
    else:
        raise ValueError(f"unknown primitive kind {kind}")
    return [t[b] for b in blocks]


def _intersect_polys(rows, dirs_list, blocks, num_rays, o) -> np.ndarray:
    # Slab test on (K, N) arrays (the reductions over the planes run along contiguous rows).
    # Polytopes with fewer planes are padded with n . d = 0, d = 1: always inside, never a bound.
    plane_sets = [_planes(row) for row in rows]
    k_max = max((len(p) for p in plane_sets), default=0)
    nd = np.zeros((k_max, num_rays))
    num = np.ones((k_max, num_rays))
    for planes, dirs, block in zip(plane_sets, dirs_list, blocks, strict=True):
        k = len(planes)
        nd[:k, block] = (dirs @ planes[:, :3].T).T
        num[:k, block] = (planes[:, 3] - planes[:, :3] @ o)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / nd
    t_in = np.max(np.where(nd < 0, t, -np.inf), axis=0)
    t_out = np.min(np.where(nd > 0, t, np.inf), axis=0)
    outside = np.any((nd == 0) & (num < 0), axis=0)
    hit = (t_in <= t_out) & (t_in > _EPS) & ~outside
    return np.where(hit, t_in, np.inf)


def _ray_quadratic(d, w, qc, blocks, per_ray):
    """(qa, qb, disc) (N,) of the quadratic qa t^2 + qb t + qc_i of each ray: qa = d . d,
    qb = 2 d . w_i (each primitive's product on its own rays, ``blocks``, as when cast alone) and
    the discriminant. d: (N, 3) ray terms, w: (P, 3), qc: (P,) per primitive; per_ray: (N,)."""
    qa = np.einsum("ij,ij->i", d, d)
    two_d = 2 * d
    qb = np.empty(len(per_ray))
    for i, block in enumerate(blocks):
        qb[block] = two_d[block] @ w[i]
    return qa, qb, qb * qb - 4 * qa * qc[per_ray]


def _intersect_cylinders(rows, dirs_list, blocks, per_ray, o) -> np.ndarray:
    # per primitive: centre c, unit axis a, radius r, half length hl; w = o - c
    prims = np.stack(rows)
    a, r, hl = prims[:, 3:6], prims[:, 6], prims[:, 7]
    w = o - prims[:, :3]
    w_par, w_perp, qc = np.empty(len(rows)), np.empty((len(rows), 3)), np.empty(len(rows))
    d_par = np.empty(len(per_ray))
    for i, (dirs, block) in enumerate(zip(dirs_list, blocks, strict=True)):
        d_par[block] = dirs @ a[i]
        w_par[i] = w[i] @ a[i]
        w_perp[i] = w[i] - w_par[i] * a[i]
        qc[i] = w_perp[i] @ w_perp[i] - r[i] * r[i]
    dirs = np.concatenate(dirs_list)
    d_perp = dirs - d_par[:, None] * a[per_ray]
    qa, qb, disc = _ray_quadratic(d_perp, w_perp, qc, blocks, per_ray)
    w_par, hl, radius_sq = w_par[per_ray], hl[per_ray], (r * r)[per_ray]
    best = np.full(len(per_ray), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        sq = np.sqrt(np.maximum(disc, 0))
        neg_qb, two_qa = -qb, 2 * qa
        side_roots = (disc >= 0) & (qa > 1e-14)
        for ts in ((neg_qb - sq) / two_qa, (neg_qb + sq) / two_qa):
            ok = side_roots & (ts > _EPS) & (np.abs(w_par + ts * d_par) <= hl)
            best = np.where(ok & (ts < best), ts, best)
        meets_caps = np.abs(d_par) > 1e-14
        w_perp = w_perp[per_ray]
        for cap in (-hl, hl):
            tc = (cap - w_par) / d_par
            p = w_perp + tc[:, None] * d_perp
            ok = meets_caps & (tc > _EPS) & (np.einsum("ij,ij->i", p, p) <= radius_sq)
            best = np.where(ok & (tc < best), tc, best)
    return best


def _intersect_ellipsoids(rows, dirs_list, blocks, per_ray, o) -> np.ndarray:
    # in the unit-sphere frame of each: ray origin wl, directions dl
    prims = np.stack(rows)
    wl, qc = np.empty((len(rows), 3)), np.empty(len(rows))
    dl = np.empty((len(per_ray), 3))
    for i, (dirs, block) in enumerate(zip(dirs_list, blocks, strict=True)):
        c, rot, radii = prims[i, :3], prims[i, 3:12].reshape(3, 3), prims[i, 12:15]
        wl[i] = (rot.T @ (o - c)) / radii
        dl[block] = dirs @ rot
        qc[i] = wl[i] @ wl[i] - 1
    dl /= prims[per_ray, 12:15]
    qa, qb, disc = _ray_quadratic(dl, wl, qc, blocks, per_ray)
    with np.errstate(invalid="ignore"):
        t = (-qb - np.sqrt(disc)) / (2 * qa)
    return np.where((disc >= 0) & (t > _EPS), t, np.inf)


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
      boxes: (P, 2, 3) the primitives' :func:`bounds` when already known.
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
