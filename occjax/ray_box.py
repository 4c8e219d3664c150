"""Ray-box geometry of the occlusion kernel: which steps of a ray lie in a 3D box.

Boxes are KITTI boxes in the velodyne frame, ``(x, y, z, l, w, h, yaw)`` with ``z`` the centre
(``occjax.data.boxes``), metres and radians; :func:`box_constants` turns them into the per-box
constants every test here broadcasts over. A ray through the measured point P (distance L) has
steps ``Q_k = (L + k s) P / L = ray_scale(k, s / L) P``, k >= 1. :func:`step_range` gives each ray's
first and last in-box step from the slab interval, settled by the point test :func:`inside` on the
generated points (so rounding at a face never disagrees with the point predicate the reference
uses); :func:`coarse` is the conservative bounding-sphere test that preselects candidate points.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Boxes(NamedTuple):
    """Per-box constants (leading axis M), f32; see ``box_constants``."""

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


def box_constants(boxes) -> Boxes:
    """Boxes of (M, 7) boxes (x, y, z, l, w, h, yaw)."""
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
    return Boxes(
        cx=cx,
        cy=cy,
        cz=cz,
        hl=hl,
        hw=hw,
        hh=hh,
        c=c,
        s=s,
        ox=ox,
        oy=oy,
        oz=oz,
        u1x=ucx * jnp.cos(d1) - ucy * jnp.sin(d1),
        u1y=ucx * jnp.sin(d1) + ucy * jnp.cos(d1),
        u2x=ucx * jnp.cos(d2) - ucy * jnp.sin(d2),
        u2y=ucx * jnp.sin(d2) + ucy * jnp.cos(d2),
        all_az=all_az,
        r_min=jnp.maximum(jnp.hypot(dx, dy) - tol, 0.0),
        r_max=jnp.max(jnp.hypot(kx, ky), axis=1) + tol,
        z_bot=cz - hh - tol,
        z_top=cz + hh + tol,
    )


def inside(bx: Boxes, x, y, z, margin: float = 0.0):
    """Point in box (faces included), each side grown by ``margin`` m: the predicate of
    points_in_boxes, in f32. Broadcasts."""
    rx, ry, rz = x - bx.cx, y - bx.cy, z - bx.cz
    u = bx.c * rx + bx.s * ry
    v = -bx.s * rx + bx.c * ry
    return (
        (jnp.abs(u) <= bx.hl + margin)
        & (jnp.abs(v) <= bx.hw + margin)
        & (jnp.abs(rz) <= bx.hh + margin)
    )


def coarse(bx: Boxes, x, y, z, r):
    """Conservative test that the ray through P (from P on) can meet the box. Broadcasts.

    True whenever some ``lam * P`` with ``lam >= 1`` lies in the box: P's azimuth is in the
    footprint's wedge, P is no farther than the footprint, and the ray's height over the
    footprint's horizontal distances ``[r_min, r_max]`` meets ``[z_bot, z_top]``.
    """
    wedge = bx.all_az | (((bx.u1x * y - bx.u1y * x) >= 0) & ((x * bx.u2y - y * bx.u2x) >= 0))
    z1, z2 = z * bx.r_min, z * bx.r_max
    height = (jnp.maximum(z1, z2) >= bx.z_bot * r) & (jnp.minimum(z1, z2) <= bx.z_top * r)
    return wedge & (r <= bx.r_max) & height


def slab(bx: Boxes, x, y, z):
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


def ray_scale(k, step_over_d):
    """Ray parameter of step k: ``(L + k s) / L``."""
    return 1.0 + k * step_over_d


def step_range(bx: Boxes, x, y, z, step_over_d):
    """First and last in-box step (f32) of rays P for boxes (broadcasting), first >= 1.

    Steps come from the slab interval; each end is then settled by the point predicate on the
    generated point (rounding at a face moves it by at most one step).
    """
    lo, hi = slab(bx, x, y, z)
    inv = 1.0 / step_over_d
    k_lo = jnp.ceil(jnp.clip((lo - 1.0) * inv, -1.0, 2.0**30))
    k_hi = jnp.floor(jnp.clip((hi - 1.0) * inv, -2.0, 2.0**30))

    def ok(k):
        lam = ray_scale(k, step_over_d)
        return inside(bx, x * lam, y * lam, z * lam) & (k >= 1)

    first = jnp.where(ok(k_lo - 1), k_lo - 1, jnp.where(ok(k_lo), k_lo, k_lo + 1))
    last = jnp.where(ok(k_hi + 1), k_hi + 1, jnp.where(ok(k_hi), k_hi, k_hi - 1))
    first = jnp.maximum(first, 1.0)
    last = jnp.where(lo <= hi, last, -1.0)
    return first, last
