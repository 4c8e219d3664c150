"""The 1-D ground profile of the polar model: a Gaussian process of height over range in its exact
state-space (Kalman) form, with the gates that decide which prototypes are ground.

The prior is a height that integrates an Ornstein-Uhlenbeck slope (std ``slope_std``, correlation
length ``slope_length``; initial height ``N(-sensor_height, height_std^2)``): a 2-state (height,
slope) Markov process, so the GP posterior given every observation along a profile is a Kalman
filter (near to far, optionally gated INSAC-style) followed by a Rauch-Tung-Striebel smoother,
O(T) instead of a Cholesky solve. ``occjax.ground`` (module docstring, step 3) says how the
polar model uses it; ``tests/test_ground.py`` checks it against a dense NumPy GP.

Covariances are carried as their entries ((c00, c01, c11) for a symmetric 2 x 2, (a00, a01, a10,
a11) for a transition) so that every operation vectorises over sectors. ``config`` is any object
with the fields of :class:`GPSettings` (``occjax.ground.GroundConfig`` is one), so this module
needs nothing of the ground module above it.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp


class GPSettings(Protocol):
    """The numbers of the ground profile this module reads (``occjax.ground.GroundConfig``
    has them all; see its docstring for their meaning). Lengths in m."""

    height_std: float
    slope_std: float
    slope_length: float
    noise_std: float
    gate_sigmas: float
    gate_min: float
    gate_max: float
    gate_max_below: float
    gate_min_below: float
    sensor_height: float
    seed_tolerance: float
    obstacle_gate_up: float
    second_pass: bool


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


class Kalman(NamedTuple):
    """Forward filter and RTS smoother arrays, time on the leading axis (see ``kalman``).

    Heights are relative to the prior mean ``-sensor_height``. mf, mp, ms: (height, slope) means
    filtered, predicted (before the step's observation) and smoothed; pf, pp, ps: covariances
    (c00, c01, c11); a: transitions into each step (a00, a01, a10, a11); acc: accepted;
    flagged: rejected by the gated filter's ``bound`` (all False without one).
    """

    mf: tuple
    pf: tuple
    mp: tuple
    pp: tuple
    ms: tuple
    ps: tuple
    a: tuple
    acc: jax.Array
    flagged: jax.Array


def kalman(loc, yz, om, config: GPSettings, gate: bool, bound=None) -> Kalman:
    """Kalman filter (near to far, optionally gated) and RTS smoother over the leading axis.

    loc: (T, ...) ranges; yz: (T, ...) heights minus the prior mean; om: (T, ...) observations.
    bound: with ``gate``, optionally ``bound(loc_t, height, var, known) -> (...)``: an upper
    bound on an observation at step t from the predictions of the whole batch at that step
    (``height``, ``var``: (...) predicted height and its variance before step t's observations;
    ``known``: (...) bool the batch element has accepted an observation before; ``+inf`` = no
    bound). An observation above it is rejected, and marked in ``Kalman.flagged``.
    """
    nvar = config.noise_std**2
    batch = loc.shape[1:]
    zeros = jnp.zeros(batch, jnp.float32)
    delta = jnp.concatenate([zeros[None], jnp.maximum(loc[1:] - loc[:-1], 0.0)], axis=0)
    # all transitions at once: they depend on the locations only
    a, q = _transition(delta, config.slope_std, config.slope_length)

    def fwd(carry, xs):
        m, p, known = carry
        a, q, y, o, loc_t = xs
        mp, pp = _predict(m, p, a, q)
        s = pp[0] + nvar
        v = y - mp[0]
        if gate:
            g = config.gate_sigmas * jnp.sqrt(s)
            g_up = jnp.clip(g, config.gate_min, config.gate_max)
            g_down = jnp.clip(g, config.gate_min, config.gate_max_below)
            seed = jnp.abs(y) <= config.seed_tolerance
            acc = o & jnp.where(known, (v <= g_up) & (v >= -g_down), seed)
            flag = jnp.zeros_like(acc)
            if bound is not None:
                flag = acc & (y > bound(loc_t, mp[0], pp[0], known))
                acc = acc & ~flag
        else:
            acc = o
            flag = jnp.zeros_like(o)
        k0, k1 = pp[0] / s, pp[1] / s
        vv = jnp.where(acc, v, 0.0)
        mf = (mp[0] + k0 * vv, mp[1] + k1 * vv)
        w = jnp.where(acc, s, 0.0)
        pf = (pp[0] - k0 * k0 * w, pp[1] - k0 * k1 * w, pp[2] - k1 * k1 * w)
        return (mf, pf, known | acc), (mf, pf, mp, pp, acc, flag)

    p0 = (zeros + config.height_std**2, zeros, zeros + config.slope_std**2)
    init = ((zeros, zeros), p0, jnp.zeros(batch, bool))
    _, (mf, pf, mp, pp, acc, flagged) = jax.lax.scan(fwd, init, (a, q, yz, om, loc))

    # smoother gains G_k = Pf_k A_{k+1}^T Pp_{k+1}^-1, all at once (they need no data)
    gain = _rts_gain(tuple(x[:-1] for x in pf), tuple(x[1:] for x in a),
                     tuple(x[1:] for x in pp))

    def bwd(carry, xs):
        ms, ps = carry
        mf_k, pf_k, mp_n, pp_n, g = xs
        return (_rts_step(mf_k, pf_k, mp_n, pp_n, g, ms, ps),) * 2

    last = (tuple(x[-1] for x in mf), tuple(x[-1] for x in pf))
    xs = (
        tuple(x[:-1] for x in mf),
        tuple(x[:-1] for x in pf),
        tuple(x[1:] for x in mp),
        tuple(x[1:] for x in pp),
        gain,
    )
    _, (ms, ps) = jax.lax.scan(bwd, last, xs, reverse=True)
    ms = tuple(jnp.concatenate([x, y[None]], axis=0) for x, y in zip(ms, last[0], strict=True))
    ps = tuple(jnp.concatenate([x, y[None]], axis=0) for x, y in zip(ps, last[1], strict=True))
    return Kalman(mf, pf, mp, pp, ms, ps, a, acc, flagged)


def _rts_gain(pf, a, pp):
    """G = Pf A^T Pp^-1 (2 x 2, entries g00, g01, g10, g11) from Pf, A (into the next step) and
    that step's Pp."""
    f00, f01, f11 = pf
    a00, a01, a10, a11 = a
    c00, c01 = f00 * a00 + f01 * a01, f00 * a10 + f01 * a11
    c10, c11 = f01 * a00 + f11 * a01, f01 * a10 + f11 * a11
    q00, q01, q11 = pp
    det = q00 * q11 - q01 * q01
    i00, i01, i11 = q11 / det, -q01 / det, q00 / det
    return (c00 * i00 + c01 * i01, c00 * i01 + c01 * i11,
            c10 * i00 + c11 * i01, c10 * i01 + c11 * i11)


def _rts_step(mf, pf, mp_n, pp_n, g, ms_n, ps_n):
    """One RTS step: smoothed mean and covariance from the filtered ones, the next step's
    predicted and smoothed ones and the gain G."""
    g00, g01, g10, g11 = g
    e0, e1 = ms_n[0] - mp_n[0], ms_n[1] - mp_n[1]
    m = (mf[0] + g00 * e0 + g01 * e1, mf[1] + g10 * e0 + g11 * e1)
    d00, d01, d11 = ps_n[0] - pp_n[0], ps_n[1] - pp_n[1], ps_n[2] - pp_n[2]
    # P = Pf + G D G^T
    h00, h01 = g00 * d00 + g01 * d01, g00 * d01 + g01 * d11
    h10, h11 = g10 * d00 + g11 * d01, g10 * d01 + g11 * d11
    p = (pf[0] + h00 * g00 + h01 * g01, pf[1] + h00 * g10 + h01 * g11,
         pf[2] + h10 * g10 + h11 * g11)
    return m, p


def gp_filter_smoother(loc, obs_z, obs_mask, config: GPSettings, gate: bool = True):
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
    k = kalman(*_time_first(loc, obs_z, obs_mask, config), config, gate)
    mv = lambda x: jnp.moveaxis(x, 0, -1)
    return mv(k.ms[0] - config.sensor_height), mv(jnp.maximum(k.ps[0], 0.0)), mv(k.acc)


def _time_first(loc, obs_z, obs_mask, config: GPSettings):
    loc = jnp.moveaxis(jnp.asarray(loc, jnp.float32), -1, 0)
    yz = jnp.moveaxis(jnp.asarray(obs_z, jnp.float32), -1, 0) + config.sensor_height
    om = jnp.moveaxis(jnp.asarray(obs_mask, bool), -1, 0)
    return loc, yz, om


def two_sided_gate(yz, om, obstacle, k: Kalman, config: GPSettings):
    """Second-pass gate: every observation against the first pass's posterior without it.

    The leave-one-out posterior of an accepted observation removes its own Gaussian factor from
    the smoothed marginal (``1/v = 1/P - 1/R``, ``m = v (mean/P - z/R)``); a rejected one is not
    in the posterior. Gated at ``gate_sigmas`` std (including the noise) clipped to
    ``[gate_min, gate_max]`` above (``obstacle_gate_up`` at most for obstacle cells) and
    ``[gate_min_below, gate_max_below]`` below. Arrays time-first; -> (T, ...) bool accepted.
    """
    nvar = config.noise_std**2
    p = jnp.maximum(k.ps[0], 1e-12)
    inv = jnp.where(k.acc, jnp.maximum(1.0 / p - 1.0 / nvar, 1e-3), 1.0 / p)
    v_loo = 1.0 / inv
    m_loo = jnp.where(k.acc, v_loo * (k.ms[0] / p - yz / nvar), k.ms[0])
    res = yz - m_loo
    g = config.gate_sigmas * jnp.sqrt(v_loo + nvar)
    g_up = jnp.clip(g, config.gate_min, config.gate_max)
    if obstacle is not None:
        g_up = jnp.where(obstacle, jnp.minimum(g_up, config.obstacle_gate_up), g_up)
    g_down = jnp.clip(g, config.gate_min_below, config.gate_max_below)
    return om & (res <= g_up) & (res >= -g_down)


def refit(loc, yz, om, ob, first: Kalman, config: GPSettings) -> Kalman:
    """The refit after the first (gated) pass ``first``, with ``config.second_pass`` (else
    ``first`` itself). The reference posterior of the gate is the GP of the first pass's accepted
    observations less the obstacle cells (several object cells in a row would otherwise hold
    each other up: leaving one out does not remove its neighbours); every observation is gated
    against it (``two_sided_gate``: its leave-one-out posterior where it is in the fit) and the
    GP is refitted, ungated, on the accepted ones. Arrays time-first."""
    if not config.second_pass:
        return first
    ref = first
    if ob is not None:
        ref = kalman(loc, yz, first.acc & ~ob, config, gate=False)
    return kalman(loc, yz, two_sided_gate(yz, om, ob, ref, config), config, gate=False)


def ground_profile(loc, obs_z, obs_mask, config: GPSettings, obstacle=None):
    """The ground fit of one profile (or a batch): the gated GP (``gp_filter_smoother``), then,
    with ``config.second_pass``, every observation gated again against that posterior without it
    (``two_sided_gate``: ground beyond a gap or an object counts as much as ground before it;
    objects are gated above at ``obstacle_gate_up``) and the GP refitted on the accepted ones.

    Args/returns: as ``gp_filter_smoother``, plus obstacle: (..., T) bool or None.
    """
    loc, yz, om = _time_first(loc, obs_z, obs_mask, config)
    ob = None if obstacle is None else jnp.moveaxis(jnp.asarray(obstacle, bool), -1, 0)
    k = refit(loc, yz, om, ob, kalman(loc, yz, om, config, gate=True), config)
    mv = lambda x: jnp.moveaxis(x, 0, -1)
    return mv(k.ms[0] - config.sensor_height), mv(jnp.maximum(k.ps[0], 0.0)), mv(k.acc)


def posterior_at(k: Kalman, loc, centres, config: GPSettings):
    """Smoothed height mean and variance at the bin centres of a (B + 1, S) chain: location 0 the
    start, location b + 1 bin b's prototype (or its centre). Each centre lies between two
    consecutive locations (or beyond the last one); its smoothed state is the RTS step through
    it, the exact GP posterior there (as if it were in the chain; it carries no observation).
    -> (S, B) mean (relative to the prior mean) and variance."""
    n = loc.shape[0]
    c = centres[:, None]
    before = loc[1:] < c  # bin b's prototype lies before its centre
    j = jnp.arange(n - 1)[:, None] + before.astype(jnp.int32)  # centre in [loc[j], loc[j + 1])
    nxt = jnp.minimum(j + 1, n - 1)

    def at(x, idx):
        return jnp.take_along_axis(x, idx, axis=0)

    d1 = jnp.maximum(c - at(loc, j), 0.0)
    a1, q1 = _transition(d1, config.slope_std, config.slope_length)
    mf = tuple(at(x, j) for x in k.mf)
    pf = tuple(at(x, j) for x in k.pf)
    # filtered (= predicted: no observation) state at the centre
    mc, pc = _predict(mf, pf, a1, q1)
    # the transition from the centre into the next location
    d2 = jnp.maximum(at(loc, nxt) - c, 0.0)
    a2, _ = _transition(d2, config.slope_std, config.slope_length)
    pp_n = tuple(at(x, nxt) for x in k.pp)
    g = _rts_gain(pc, a2, pp_n)
    m, p = _rts_step(mc, pc, tuple(at(x, nxt) for x in k.mp), pp_n, g,
                     tuple(at(x, nxt) for x in k.ms), tuple(at(x, nxt) for x in k.ps))
    # beyond the last location (the last bin's prototype before its centre): predicted only
    ms_j = tuple(at(x, j) for x in k.ms)
    ps_j = tuple(at(x, j) for x in k.ps)
    me, pe = _predict(ms_j, ps_j, a1, q1)
    end = j == n - 1
    return jnp.where(end, me[0], m[0]), jnp.maximum(jnp.where(end, pe[0], p[0]), 0.0)
