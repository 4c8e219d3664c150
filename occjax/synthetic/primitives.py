"""Convex primitives of the synthetic scenes: rows, bounds, ray intersections, normals, insides.

Frame and units: the velodyne frame, metres, radians.

Primitives (one row of ``PARAM_SIZE`` float64 numbers each, see :func:`poly`, :func:`cylinder`,
:func:`ellipsoid`):

* ``POLY`` convex polytope ``{x : n_k . x <= d_k, k < K}``, K <= ``MAX_PLANES``. Layout
  ``[K, n_0x, n_0y, n_0z, d_0, n_1x, ...]``; unused planes are ``(0, 0, 0, 1)`` (always true).
* ``CYLINDER`` finite capped cylinder. Layout ``[cx, cy, cz, ax, ay, az, radius, half_length]``
  (centre, unit axis).
* ``ELLIPSOID`` ``{x : |R^T (x - c) / r| <= 1}``. Layout ``[cx, cy, cz, R (9, row-major), rx, ry,
  rz]`` (centre, rotation whose columns are the semi-axes' directions, semi-axes).

:mod:`.raycast` casts a lidar's rays against many of them. All functions are vectorised NumPy.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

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
