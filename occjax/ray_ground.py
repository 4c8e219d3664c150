"""Where a ray from the sensor goes below the ground: the first below-ground step of each ray, in
closed form.

A ray through the measured point P (distance L) has steps ``Q_k = (L + k s) P / L``, k >= 1. Along
it the ground height is linear in t = L + k s on each piece of the ground model (one piece for a
``PlaneGround``; for a ``PolarGround``, between consecutive range-bin centres, constant before the
first and after the last, blended between the two nearest sectors as ``ground_height`` does), so
the first step below each piece is solved exactly, with no marching: :func:`first_below_full` over
the whole ray, :func:`pool_stops` over a window of pieces for the pooled rays of
``occjax.occlusion.ray_pool`` (the few long rays get every piece). ``config`` is any object with
the fields of :class:`RaySettings` (``occjax.occlusion.OcclusionConfig`` is one, so this module
needs nothing of the occlusion module above it). ``occjax.reference.march`` is the literal
check.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp

from occjax.ground import PlaneGround, PolarGround, sector_weights
from occjax.xla_cpu import any_rows, cumsum, first_true, materialize, min_cols


class RaySettings(Protocol):
    """The numbers of the occlusion model this module reads (``occjax.occlusion.OcclusionConfig``
    has them; see its docstring): step s and max_range (m), ground_window (pieces) and
    max_long_rays (rays)."""

    step: float
    max_range: float
    ground_window: int
    max_long_rays: int


def first_below_linear(a, b, t_lo, t_hi, dist, step):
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
    k = first_below_linear(
        (z / dist)[:, None] - sl * rho[:, None],
        ic,
        t_knots[:, :-1],
        t_knots[:, 1:],
        dist[:, None],
        step,
    )
    return min_cols(k)


def first_below_full(ground, x, y, z, dist, step):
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
        return first_below_linear(a, -coef[2], 0.0, jnp.inf, dist, step)
    if isinstance(ground, PolarGround):
        pieces = _polar_pieces(ground, 0)
        n_pieces = pieces.table.shape[1]
        start = jnp.zeros(dist.shape, jnp.int32)
        return _polar_first_below(pieces, x, y, z, dist, step, start, n_pieces)
    raise TypeError(
        f"occlusion: ground must be PolarGround, PlaneGround or None, got {type(ground).__name__}"
    )


def last_valid_step(k_ground, dist, config: RaySettings):
    """Last valid step (f32) from the first below-ground step and max_range."""
    k_range = jnp.floor((config.max_range - dist) / config.step)
    return jnp.clip(jnp.minimum(k_ground - 1.0, k_range), 0.0, 2.0**30)


def pool_stops(ground, px, py, pz, dist, first, last, ok, config: RaySettings):
    """Last valid step (C,) f32 of the pooled rays, and (M, C) bool: unresolved (overflow).

    Only the steps up to each ray's last in-box step (any box) matter. For the polar model the
    pieces are solved over a window of ``ground_window`` pieces from the first step; rays whose
    in-box steps reach beyond it without a below-ground step in it get all pieces, in a second
    pool of ``max_long_rays``; rays that fit neither are unresolved for the boxes concerned.
    """
    step = config.step
    no = jnp.zeros(first.shape, bool)
    if not isinstance(ground, PolarGround):
        return last_valid_step(first_below_full(ground, px, py, pz, dist, step), dist, config), no
    window, long_cap = config.ground_window, config.max_long_rays
    pieces = _polar_pieces(ground, window)
    n_pieces = pieces.table.shape[1] - window
    rho = jnp.sqrt(px * px + py * py) / dist
    r_first = rho * (dist + step)
    start = jnp.searchsorted(pieces.knots[: n_pieces + 1], r_first, side="right") - 1
    start = jnp.clip(start, 0, n_pieces - 1).astype(jnp.int32)
    k_win = materialize(_polar_first_below(pieces, px, py, pz, dist, step, start, window), start[0])
    r_end = pieces.knots[start + window]  # ranges the window covers: [.., r_end)
    beyond = ok & (first <= last) & (rho * (dist + last * step) >= r_end) & jnp.isinf(k_win)
    long_any = any_rows(beyond)
    long_rank = cumsum(long_any.astype(jnp.int32))  # once, not in each branch below

    def solve_long(size):  # the first `size` long rays get all pieces
        def solve(k_win):
            idx, long_ok, _ = first_true(long_any, size, counts=long_rank)
            k_long = first_below_full(ground, px[idx], py[idx], pz[idx], dist[idx], step)
            return k_win.at[jnp.where(long_ok, idx, first.shape[1])].set(k_long, mode="drop")

        return solve

    # few rays are long (far occluders): solve them at the smallest size that holds them all
    sizes = sorted({min(s, long_cap) for s in (64, 512)} | {long_cap})
    n_long = long_rank[-1]
    branch = jnp.searchsorted(jnp.asarray(sizes[:-1], jnp.int32), n_long, side="left")
    k = jax.lax.switch(branch, [solve_long(s) for s in sizes], k_win)
    unresolved = long_any & (long_rank > long_cap)
    return last_valid_step(k, dist, config), beyond & unresolved[None, :]
