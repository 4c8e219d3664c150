"""Ground models: GP math against NumPy, prototypes against loops, interpolation by hand, RANSAC,
jit / vmap, and the goals on the real KITTI frames."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from xla_options import XLA_DEFAULTS

from occjax import gp, ground
from occjax.data.boxes import box_bottom_z, labels_to_boxes
from occjax.data.kitti import load_frame, read_velodyne
from occjax.data.objects import list_frames

SMALL = ground.GroundConfig(num_sectors=16, num_bins=12, bin_size=2.0, fuse_sectors=1)
GROUND_CLASSES = (40, 44, 48, 49, 60, 72)


def _ou_integrated_cov(r, r0, height_std, slope_std, tau, n=4000):
    """Cov of h(r_i), h(r_j); h = h0 + int_{r0}^{r} s, s a stationary OU process (quadrature)."""
    hi = float(np.max(r))
    u = np.linspace(r0, hi, n)
    du = u[1] - u[0]
    cu = slope_std**2 * np.exp(-np.abs(u[:, None] - u[None, :]) / tau)
    # integral weights of [r0, r_i] on the grid (trapezoid)
    w = np.clip((r[:, None] - u[None, :]) / du + 0.5, 0.0, 1.0)
    w[:, 0] = np.where(r > r0, 0.5, 0.0)
    w = w * du
    return height_std**2 + w @ cu @ w.T


def test_gp_filter_smoother_matches_numpy_gp():
    cfg = dataclasses.replace(ground.GroundConfig(), slope_std=0.06, slope_length=15.0)
    rng = np.random.default_rng(0)
    loc = np.sort(rng.uniform(2.0, 30.0, 25))
    z = -1.7 + 0.03 * loc + 0.2 * np.sin(loc / 5) + 0.03 * rng.normal(size=25)
    obs = rng.random(25) < 0.6
    mean, var, acc = gp.gp_filter_smoother(
        loc.astype(np.float32), z.astype(np.float32), obs, cfg, gate=False
    )
    np.testing.assert_array_equal(np.asarray(acc), obs)
    k = _ou_integrated_cov(loc, loc[0], cfg.height_std, cfg.slope_std, cfg.slope_length)
    kxx = k[np.ix_(obs, obs)] + cfg.noise_std**2 * np.eye(obs.sum())
    kqx = k[:, obs]
    ref_mean = -cfg.sensor_height + kqx @ np.linalg.solve(kxx, z[obs] + cfg.sensor_height)
    ref_var = np.diag(k) - np.einsum("ij,ji->i", kqx, np.linalg.solve(kxx, kqx.T))
    np.testing.assert_allclose(np.asarray(mean), ref_mean, atol=2e-3)
    np.testing.assert_allclose(np.asarray(var), ref_var, atol=2e-5, rtol=2e-2)


def test_gate_rejects_step_and_accepts_ground():
    cfg = ground.GroundConfig()
    loc = np.arange(3.0, 30.0, 1.0, dtype=np.float32)
    z = np.full_like(loc, -1.73)
    z[10:14] = -1.1  # an obstacle's side, 0.6 m up
    z[20] = -2.9  # a multipath point far below the ground
    mean, _, acc = gp.gp_filter_smoother(loc, z, np.ones_like(loc, bool), cfg)
    acc = np.asarray(acc)
    assert acc[:10].all() and not acc[10:14].any() and acc[14:20].all() and not acc[20]
    np.testing.assert_allclose(np.asarray(mean), -1.73, atol=1e-3)


def test_second_pass_rejects_an_object_plateau_after_a_gap():
    """Beyond an occluded gap the predictive std has grown and the near-to-far gate with it: a
    plateau 0.2 m up (an object's lower edge) is accepted as ground by the first pass. The second
    pass gates its cells, flagged as objects, against the ground before and beyond them; a flagged
    cell on the ground (an object's foot) is still accepted."""
    cfg = ground.GroundConfig()
    loc = np.concatenate([np.arange(3.0, 15.0), np.arange(25.0, 40.0)]).astype(np.float32)
    z = np.full_like(loc, -1.73)
    plateau = (loc >= 25.0) & (loc < 30.0)
    z[plateau] = -1.53
    obs = np.ones_like(loc, bool)
    _, _, acc = gp.gp_filter_smoother(loc, z, obs, cfg)
    assert np.asarray(acc)[plateau].all()  # the failure: the plateau is taken for ground
    flagged = plateau | (loc == 31.0)
    mean, _, acc = gp.ground_profile(loc, z, obs, cfg, obstacle=flagged)
    acc = np.asarray(acc)
    assert not acc[plateau].any() and acc[~plateau].all()
    np.testing.assert_allclose(np.asarray(mean), -1.73, atol=2e-3)
    # without the second pass the flags change nothing
    off = dataclasses.replace(cfg, second_pass=False)
    _, _, acc_off = gp.ground_profile(loc, z, obs, off, obstacle=flagged)
    np.testing.assert_array_equal(np.asarray(acc_off), np.asarray(gp.gp_filter_smoother(
        loc, z, obs, cfg)[2]))


def test_second_pass_takes_back_ground_below_a_raised_strip():
    """A raised strip (0.25 m up: ground, a verge) then ground at the old level again, as under a
    truck beside a raised verge: the near-to-far gate rejects the first cell of each step (the
    ground before it does not know the step); gated against the ground beyond it too, every
    cell is ground."""
    cfg = ground.GroundConfig()
    loc = np.arange(3.0, 45.0).astype(np.float32)
    z = np.full_like(loc, -1.73)
    strip = (loc >= 15.0) & (loc < 24.0)
    z[strip] = -1.48
    obs = np.ones_like(loc, bool)
    _, _, acc1 = gp.gp_filter_smoother(loc, z, obs, cfg)
    acc1 = np.asarray(acc1)
    step_up, step_down = loc == 15.0, loc == 24.0
    assert not acc1[step_up | step_down].any() and acc1[~(step_up | step_down)].all()
    _, _, acc2 = gp.ground_profile(loc, z, obs, cfg)
    assert np.asarray(acc2).all()


def test_obstacle_cells_vertical_structure_and_steps():
    cfg = ground.GroundConfig()
    S, B = 8, 6
    pz = np.full((S, B), -1.73, np.float32)
    count = np.full((S, B), 5, np.int32)
    n_high = np.zeros((S, B), np.int32)
    n_high[1, 1] = cfg.obstacle_min_points  # a vertical structure rises from the cell
    n_high[1, 3] = cfg.obstacle_min_points - 1  # one stray high point: not enough
    pz[4, 2] = -1.73 + 0.25  # a step up from all 8 neighbours
    pz[4, 4] = -1.73 + 0.15  # less than step_height: a curb
    pz[0, 4] = -1.73 + 0.25  # a step up across the sector wrap (neighbours in sector S - 1)
    pz[6, 1] = -3.0  # one stray point far below: its neighbours are not steps up
    count[2, 5] = 0  # an empty cell is never flagged
    n_high[2, 5] = 9
    got = np.asarray(ground.obstacle_cells(pz, count, n_high, cfg))
    expect = np.zeros((S, B), bool)
    expect[1, 1] = expect[4, 2] = expect[0, 4] = True
    np.testing.assert_array_equal(got, expect)
    # two neighbouring cells both up: each still has 7 ground neighbours
    pz2 = np.full((S, B), -1.73, np.float32)
    pz2[3, 2] = pz2[3, 3] = -1.73 + 0.25
    got = np.asarray(ground.obstacle_cells(pz2, count, np.zeros_like(n_high), cfg))
    assert got[3, 2] and got[3, 3] and got.sum() == 2


def test_cell_statistics_counts_high_points():
    rng = np.random.default_rng(6)
    pts = _random_scan(rng)
    pr, pz, cnt, n_high = map(np.asarray, ground.cell_statistics(pts, None, SMALL))
    pr0, pz0, cnt0 = map(np.asarray, ground.band_prototypes(pts, None, SMALL))
    np.testing.assert_array_equal(cnt, cnt0)
    np.testing.assert_array_equal(pz, pz0)
    expect = np.zeros_like(n_high)
    for (s, b), idx in _brute_cells(pts, SMALL).items():
        zc = pts[idx, 2]
        expect[s, b] = int((zc > zc.min() + SMALL.obstacle_height).sum())
    np.testing.assert_array_equal(n_high, expect)


def test_lower_envelope():
    cfg = ground.GroundConfig()
    h = np.array([[-1.0, -1.0, -1.0, -1.0]], np.float32)
    pz = np.array([[-1.2, -0.9, -1.8, -1.2]], np.float32)
    count = np.array([[3, 3, 3, 0]], np.int32)
    got = np.asarray(ground.lower_envelope(h, pz, count, cfg))
    # lowered to the prototype + margin; not raised; not followed 0.75 m down; empty: untouched
    np.testing.assert_allclose(got, [[-1.2 + cfg.envelope_margin, -1.0, -1.0, -1.0]], atol=1e-6)


def _brute_cells(points, cfg):
    S, B = cfg.num_sectors, cfg.num_bins
    cells: dict[tuple[int, int], list[int]] = {}
    for i, (x, y, z) in enumerate(points[:, :3].astype(np.float64)):
        r = np.hypot(x, y)
        if r < cfg.min_range or z > cfg.max_height:
            continue
        b = int(np.floor((r - cfg.min_range) / cfg.bin_size))
        if b >= B:
            continue
        s = min(int(np.floor((np.arctan2(y, x) + np.pi) * S / (2 * np.pi))), S - 1)
        cells.setdefault((s, b), []).append(i)
    return cells


def _random_scan(rng, n=3000):
    r = rng.uniform(0.5, 30.0, n)
    a = rng.uniform(-np.pi, np.pi, n)
    z = rng.uniform(-2.5, 1.5, n)
    return np.column_stack([r * np.cos(a), r * np.sin(a), z, rng.random(n)]).astype(np.float32)


def test_bin_prototypes_match_brute_force():
    rng = np.random.default_rng(1)
    pts = _random_scan(rng)
    pr, pz, has = map(np.asarray, ground.bin_prototypes(pts, None, SMALL))
    cells = _brute_cells(pts, SMALL)
    expect_has = np.zeros_like(has)
    for (s, b), idx in cells.items():
        expect_has[s, b] = True
        lowest = min(idx, key=lambda i: pts[i, 2])
        assert pz[s, b] == pts[lowest, 2]
        assert pr[s, b] == pytest.approx(np.hypot(pts[lowest, 0], pts[lowest, 1]), abs=1e-5)
    np.testing.assert_array_equal(has, expect_has)


def test_band_prototypes_match_brute_force_with_mask():
    rng = np.random.default_rng(2)
    pts = _random_scan(rng)
    mask = rng.random(len(pts)) < 0.8
    pr, pz, cnt = map(np.asarray, ground.band_prototypes(pts, mask, SMALL))
    cells = _brute_cells(np.where(mask[:, None], pts, np.float32(99.0)), SMALL)
    assert cnt.sum() == sum(
        int((pts[idx, 2] <= pts[idx, 2].min() + SMALL.proto_band).sum()) for idx in cells.values()
    )
    for (s, b), idx in cells.items():
        idx = np.array(idx)
        low = idx[pts[idx, 2] <= pts[idx, 2].min() + SMALL.proto_band]
        assert cnt[s, b] == len(low)
        assert pz[s, b] == pytest.approx(pts[low, 2].mean(), abs=1e-5)
        assert pr[s, b] == pytest.approx(np.hypot(pts[low, 0], pts[low, 1]).mean(), abs=1e-4)


def _hand_model():
    # S = 4 sectors: centres at -3pi/4, -pi/4, pi/4, 3pi/4; bin centres 5, 15, 25 m.
    heights = jnp.array(
        [[-1.0, -2.0, -3.0], [-1.5, -1.5, -1.5], [0.0, 1.0, 2.0], [-4.0, -6.0, -8.0]], jnp.float32
    )
    edges = jnp.array([0.0, 10.0, 20.0, 30.0], jnp.float32)
    return ground.PolarGround(
        heights=heights,
        valid=jnp.ones((4, 3), bool),
        variance=jnp.zeros((4, 3), jnp.float32),
        bin_edges=edges,
        bin_centres=0.5 * (edges[1:] + edges[:-1]),
    )


def _xy(r, azimuth):
    return np.array([r * np.cos(azimuth), r * np.sin(azimuth)], np.float32)


@pytest.mark.parametrize(
    "r, azimuth, expect",
    [
        (15.0, np.pi / 4, 1.0),  # on a bin centre of sector 2's centre line
        (10.0, np.pi / 4, 0.5),  # halfway between bins 0 and 1
        (22.5, -3 * np.pi / 4, -2.75),  # three quarters from bin 1 to bin 2
        (80.0, np.pi / 4, 2.0),  # beyond the last bin centre: held
        (1.0, 3 * np.pi / 4, -4.0),  # nearer than the first centre: held
        (5.0, 0.0, -0.75),  # between sectors 1 and 2, w = 1/2
        (15.0, np.pi, -4.0),  # across the wrap: sectors 3 and 0, w = 1/2: (-6 - 2) / 2
        (15.0, -np.pi + np.pi / 8, -3.0),  # 1/4 of the way from sector 3 to sector 0
    ],
)
def test_ground_height_hand_computed(r, azimuth, expect):
    h = ground.ground_height(_hand_model(), _xy(r, azimuth))
    assert float(h) == pytest.approx(expect, abs=1e-5)


def test_ground_height_batched_shapes_and_plane():
    xy = np.zeros((2, 3, 2), np.float32)
    assert ground.ground_height(_hand_model(), xy).shape == (2, 3)
    plane = ground.PlaneGround(coef=jnp.array([0.1, -0.2, -1.7]), num_inliers=jnp.int32(0))
    assert float(ground.ground_height(plane, np.array([2.0, 1.0]))) == pytest.approx(-1.7)
    with pytest.raises(TypeError, match="PolarGround or PlaneGround"):
        ground.ground_height((1, 2), xy)


def test_ground_mask_threshold():
    plane = ground.PlaneGround(coef=jnp.array([0.0, 0.0, -1.7]), num_inliers=jnp.int32(0))
    pts = np.array([[1, 0, -1.7], [1, 0, -1.55], [1, 0, -1.45], [1, 0, -1.9]], np.float32)
    np.testing.assert_array_equal(
        np.asarray(ground.ground_mask(plane, pts, 0.2)), [True, True, False, True]
    )


def _synthetic_scene(rng, n=20000, slope=(0.02, -0.01)):
    """A sloped ground plus a few box obstacles standing on it -> points (n, 4), ground (n,)."""
    r = 2.5 + 40 * rng.random(n) ** 1.5
    a = rng.uniform(-np.pi, np.pi, n)
    x, y = r * np.cos(a), r * np.sin(a)
    zg = -1.73 + slope[0] * x + slope[1] * y
    z = zg + 0.02 * rng.normal(size=n)
    is_ground = np.ones(n, bool)
    for cx, cy in [(10.0, 3.0), (-15.0, -8.0), (20.0, -12.0)]:
        inside = (np.abs(x - cx) < 2.0) & (np.abs(y - cy) < 1.0)
        z[inside] = zg[inside] + rng.uniform(0.3, 1.5, inside.sum())
        is_ground[inside] = False
    return np.column_stack([x, y, z, rng.random(n)]).astype(np.float32), is_ground, slope


def test_fit_ground_recovers_sloped_ground_with_obstacles():
    rng = np.random.default_rng(3)
    pts, is_ground, (sx, sy) = _synthetic_scene(rng)
    model = ground.fit_ground(pts, None, ground.GroundConfig())
    q = rng.uniform(-30, 30, (500, 2)).astype(np.float32)
    q = q[np.hypot(q[:, 0], q[:, 1]) > 4]
    truth = -1.73 + sx * q[:, 0] + sy * q[:, 1]
    err = np.asarray(ground.ground_height(model, q)) - truth
    assert np.abs(err).mean() < 0.03 and np.abs(err).max() < 0.15
    # under the obstacle centres too
    centres = np.array([[10.0, 3.0], [-15.0, -8.0], [20.0, -12.0]], np.float32)
    under = np.asarray(ground.ground_height(model, centres))
    np.testing.assert_allclose(under, -1.73 + sx * centres[:, 0] + sy * centres[:, 1], atol=0.06)
    pred = np.asarray(ground.ground_mask(model, pts))
    assert (pred == is_ground).mean() > 0.98


def _plateau_scene(side: bool, half_deg: float, r_end: float, dz: float = 0.25):
    """Lidar-like rings (0.25 deg apart) over flat ground z = -1.73, |azimuth| < 30 deg, behind a
    0.5 m hedge at 15 m (|azimuth| < 8 deg) whose shadow hides the ground to 21.5 m; beyond it,
    over |azimuth| < half_deg and 22 m <= r < r_end, the lowest returns lie dz up on a flat
    plateau (a truck's side skirt / flat underside, a car's sill), with (``side``) or without a
    vertical side rising from it. -> (N, 4) points."""
    az = np.deg2rad(np.arange(-30.0, 30.0, 0.25))
    rings = np.concatenate([np.arange(3.0, 20.0, 0.4), np.arange(20.0, 46.0, 0.8)])
    a, r = (x.ravel() for x in np.meshgrid(az, rings))
    z = np.full_like(r, -1.73)
    hedge = np.abs(a) < np.deg2rad(8.0)
    keep = ~(hedge & (r > 15.0) & (r < 21.5))
    extra = []
    for zz in np.arange(-1.68, -1.23, 0.1):  # the hedge's face
        ah = az[np.abs(az) < np.deg2rad(8.0)]
        extra.append(np.column_stack([15.0 * np.cos(ah), 15.0 * np.sin(ah), np.full_like(ah, zz)]))
    plat = (np.abs(a) < np.deg2rad(half_deg)) & (r >= 22.0) & (r < r_end)
    z[plat] += dz
    if side:
        for zz in np.arange(-1.73 + dz + 0.2, -0.23, 0.25):
            extra.append(np.column_stack([r[plat] * np.cos(a[plat]), r[plat] * np.sin(a[plat]),
                                          np.full(plat.sum(), zz)]))
    z = z + 0.01 * np.random.default_rng(7).normal(size=z.shape)
    ground_pts = np.column_stack([r * np.cos(a), r * np.sin(a), z])[keep]
    pts = np.concatenate([ground_pts, *extra]).astype(np.float32)
    return np.column_stack([pts, np.zeros(len(pts), np.float32)])


# the object rules off: no obstacle gate, no step test, no lower envelope
RULES_OFF = dataclasses.replace(
    ground.GroundConfig(), obstacle_gate_up=1.0, step_height=10.0, envelope_max_depth=0.0
)


@pytest.mark.parametrize(
    "side, half_deg, r_end, lifted_off",
    [
        (True, 4.0, 30.0, 0.1),  # truck-like: 8 m of side skirt with its side above
        # car-sill / roof-like: a narrow flat plateau (two sectors), nothing above it; a wider
        # one with nothing above is indistinguishable from raised ground (a platform) and kept
        (False, 1.99, 30.0, 0.04),
    ],
)
def test_object_plateau_beyond_a_gap_does_not_lift_the_ground(side, half_deg, r_end, lifted_off):
    pts = _plateau_scene(side, half_deg, r_end)
    az = np.deg2rad(np.linspace(-0.8 * half_deg, 0.8 * half_deg, 5))
    rr = np.arange(22.5, r_end, 1.0)
    q = np.array([[x * np.cos(t), x * np.sin(t)] for x in rr for t in az], np.float32)
    lift = np.asarray(ground.ground_height(ground.fit_ground(pts, None, ground.GroundConfig()), q))
    lift_off = np.asarray(ground.ground_height(ground.fit_ground(pts, None, RULES_OFF), q))
    lift, lift_off = lift + 1.73, lift_off + 1.73
    assert lift_off.max() > lifted_off  # without the rules the plateau lifts the ground
    assert np.abs(lift).max() < 0.02, lift


def test_ransac_recovers_plane_with_outliers():
    rng = np.random.default_rng(4)
    n = 6000
    xy = rng.uniform(-30, 30, (n, 2))
    coef = np.array([0.03, -0.02, -1.6])
    z = coef[0] * xy[:, 0] + coef[1] * xy[:, 1] + coef[2] + 0.02 * rng.normal(size=n)
    out = rng.random(n) < 0.3
    z[out] += rng.uniform(0.3, 2.5, out.sum())  # obstacles above the ground
    pts = np.column_stack([xy, z, np.zeros(n)]).astype(np.float32)
    model = ground.fit_ground_plane(pts, None, jax.random.key(0), ground.GroundConfig())
    assert np.all(np.abs(np.asarray(model.coef) - coef) <= [2e-3, 2e-3, 1e-2]), model.coef
    assert int(model.num_inliers) > 0.6 * n * 0.5
    with pytest.raises(ValueError, match="PRNG key"):
        ground.fit(pts, method="plane")
    with pytest.raises(ValueError, match="method"):
        ground.fit(pts, method="flat")


def test_jit_equals_no_jit_and_vmap():
    rng = np.random.default_rng(5)
    a, _, _ = _synthetic_scene(rng, n=3000)
    b, _, _ = _synthetic_scene(rng, n=3000, slope=(-0.03, 0.0))
    jitted = ground.fit_ground(a, None, SMALL)
    eager = ground.fit_ground.__wrapped__(a, None, SMALL)  # op by op, no outer jit
    for x, y in zip(jitted, eager, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)
    # vmap over two padded scans with masks
    mask = np.ones((2, 3000), bool)
    mask[1, 2500:] = False
    batch = jax.vmap(lambda p, m: ground.fit_ground(p, m, SMALL))(np.stack([a, b]), mask)
    one_b = ground.fit_ground(b[:2500], None, SMALL)
    for x, y in zip(jax.tree.map(lambda t: t[1], batch), one_b, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)
    keys = jax.random.split(jax.random.key(1), 2)
    planes = jax.vmap(lambda p, m, k: ground.fit_ground_plane(p, m, k, SMALL))(
        np.stack([a, b]), mask, keys
    )
    assert planes.coef.shape == (2, 3)
    h = jax.jit(ground.ground_height)(jitted, np.zeros((5, 2), np.float32))
    assert h.shape == (5,) and np.isfinite(np.asarray(h)).all()


# ---------------------------------------------------------------------------- real KITTI frames


PAD = 131072  # one padded scan size, so each fit compiles once for all frames
MAX_BOXES = 64  # box centres per frame, padded


def _padded(points):
    out = np.zeros((PAD, points.shape[1]), np.float32)
    out[: len(points)] = points
    return out, np.arange(PAD) < len(points)


def _box_errors(root, fit_fn, max_range=50.0):
    """Signed ground-height errors at the centres of the labelled boxes within max_range."""
    errs = []
    for fid in list_frames(root, "training"):
        frame = load_frame(root, fid)
        labels = [lab for lab in frame.labels if lab.type != "DontCare"]
        if not labels:
            continue
        boxes = labels_to_boxes(labels, frame.calib)
        boxes = boxes[np.hypot(boxes[:, 0], boxes[:, 1]) <= max_range]
        model = fit_fn(*_padded(frame.points))
        # queries padded to one length: each new shape would compile ground_height's ops again
        xy = np.zeros((MAX_BOXES, 2), np.float32)
        xy[: len(boxes)] = boxes[:, :2]
        h = np.asarray(ground.ground_height(model, xy))[: len(boxes)]
        errs.append(h - box_bottom_z(boxes))
    return np.concatenate(errs)


def test_real_frames_ground_under_boxes(kitti_root):
    cfg = ground.GroundConfig()
    gp = _box_errors(kitti_root, lambda p, m: ground.fit_ground(p, m, cfg))
    assert len(gp) >= 40
    # 0.0541 m (was 0.0595 before the object rules); no box off by 0.3 m (the frame-16 truck:
    # 0.41 m before, 0.28 m now)
    assert np.abs(gp).mean() <= 0.056, f"GP MAE {np.abs(gp).mean():.4f} m"
    assert np.abs(gp).max() < 0.3, f"GP max error {np.abs(gp).max():.3f} m"
    key = jax.random.key(0)
    plane = _box_errors(kitti_root, lambda p, m: ground.fit_ground_plane(p, m, key, cfg))
    flat_model = ground.PlaneGround(coef=jnp.array([0.0, 0.0, -1.73]), num_inliers=jnp.int32(0))
    flat = _box_errors(kitti_root, lambda p, m: flat_model)
    assert np.abs(plane).mean() <= 0.15, f"RANSAC MAE {np.abs(plane).mean():.4f} m"
    assert np.abs(gp).mean() < np.abs(plane).mean() < np.abs(flat).mean()


def test_xla_default_compilation_gives_the_same_ground(kitti_root):
    """The suite compiles with occjax's CPU options (tests/xla_options.py); a caller's plain
    ``jax.jit`` compiles ``fit_ground`` with XLA's defaults: the same heights under every box of
    the real frames, to float rounding."""
    cfg = ground.GroundConfig()
    compiled = {}

    def with_defaults(points, mask):
        if not compiled:  # one padded shape: compiled once
            lowered = ground.fit_ground.lower(points, mask, cfg)
            compiled["fit"] = lowered.compile(compiler_options=XLA_DEFAULTS)
        return compiled["fit"](points, mask)

    suite = _box_errors(kitti_root, lambda p, m: ground.fit_ground(p, m, cfg))
    defaults = _box_errors(kitti_root, with_defaults)
    assert len(suite) >= 40
    np.testing.assert_allclose(defaults, suite, rtol=0, atol=1e-4)


def test_semantic_kitti_ground_f1(semantic_kitti_scan):
    scan, label = semantic_kitti_scan
    pts = read_velodyne(scan)
    cls = np.fromfile(label, dtype=np.uint32) & 0xFFFF
    model = ground.fit_ground(pts, None, ground.GroundConfig())
    pred = np.asarray(ground.ground_mask(model, pts, ground.DEFAULT_MASK_THRESHOLD))
    keep = cls != 0
    truth = np.isin(cls, GROUND_CLASSES)
    tp = (pred & truth & keep).sum()
    prec = tp / (pred & keep).sum()
    rec = tp / (truth & keep).sum()
    f1 = 2 * prec * rec / (prec + rec)
    assert f1 >= 0.965, f"F1 {f1:.4f} (precision {prec:.4f}, recall {rec:.4f})"


def test_fast_atan2_matches_numpy_everywhere():
    """The binning's atan2 (octant reduction + polynomial) within 4e-7 rad of float64 NumPy (a
    float32 ulp at pi is 2.4e-7) on a dense circle, the axes, the diagonals and a wide range of
    radii; at the origin (no direction; never binned) it gives 0."""
    ang = np.linspace(-np.pi, np.pi, 200_001)
    rad = np.geomspace(1e-3, 1e3, 200_001)
    x = np.concatenate([rad * np.cos(ang), [0.0, -0.0, 1.0, -1.0, 0.0, 1.0, -1.0, -1.0, 1.0]])
    y = np.concatenate([rad * np.sin(ang), [1.0, 1.0, 0.0, 0.0, -1.0, 1.0, 1.0, -1.0, -1.0]])
    x32, y32 = x.astype(np.float32), y.astype(np.float32)
    got = np.asarray(jax.jit(ground.fast_atan2)(y32, x32), np.float64)
    ref = np.arctan2(y32.astype(np.float64), x32.astype(np.float64))
    err = np.abs(got - ref)
    err = np.minimum(err, 2 * np.pi - err)  # +pi and -pi are the same direction
    assert err.max() < 4e-7
    assert np.all(np.abs(got) <= np.float32(np.pi))
    assert float(ground.fast_atan2(jnp.float32(0.0), jnp.float32(-0.0))) == 0.0


def test_fuse_sectors_down_weights_raised_neighbours_of_occluded_cells_only():
    """NumPy reference of the reweighted fusion: at cells with own std > fuse_above_min_std, each
    neighbour above the running average by more than fuse_above_slope * lateral is weighted by
    1 / (1 + (excess / sqrt(var + noise^2) / scale)^2); seen cells keep the plain average. An
    occluded cell between road (low) and a raised strip (high) ends nearer the road."""
    rng = np.random.default_rng(1)
    s_count, b_count = 10, 3
    cfg = ground.GroundConfig(num_sectors=s_count, fuse_sectors=2, fuse_length=3.0,
                              noise_std=0.05, fuse_above_scale=1.0, fuse_iterations=2,
                              fuse_above_min_std=0.3, fuse_above_slope=0.1)
    heights = rng.uniform(-2.0, -1.4, (s_count, b_count)).astype(np.float32)
    variance = (10.0 ** rng.uniform(-3, 0, (s_count, b_count))).astype(np.float32)
    centres = np.array([6.0, 15.0, 30.0], np.float32)
    got_h, _ = (np.asarray(v) for v in ground.fuse_sectors(heights, variance, centres, cfg))
    plain_cfg = dataclasses.replace(cfg, fuse_above_scale=0.0)
    plain_h, _ = (np.asarray(v) for v in ground.fuse_sectors(heights, variance, centres,
                                                              plain_cfg))
    for s in range(s_count):
        for b in range(b_count):
            terms = []
            for k in range(-2, 3):
                t = (s + k) % s_count
                lateral = float(centres[b]) * abs(k) * 2 * math.pi / s_count
                w = math.exp(-0.5 * (lateral / 3.0) ** 2)
                v = float(variance[t, b]) + 0.05**2
                terms.append((float(heights[t, b]), v, w, lateral))
            mean = sum(w / v * h for h, v, w, _ in terms) / sum(w / v for _, v, w, _ in terms)
            if variance[s, b] > 0.3**2:
                for _ in range(2):
                    rw = [1.0 / (1.0 + (max(h - mean - 0.1 * lat, 0.0) / math.sqrt(v)) ** 2)
                          for h, v, _, lat in terms]
                    mean = (sum(r * w / v * h for r, (h, v, w, _) in zip(rw, terms, strict=True))
                            / sum(r * w / v for r, (_, v, w, _) in zip(rw, terms, strict=True)))
            assert got_h[s, b] == pytest.approx(mean, abs=2e-5), (s, b)
    seen = variance <= 0.3**2
    np.testing.assert_allclose(got_h[seen], plain_h[seen], atol=1e-6)
    assert (got_h <= plain_h + 1e-6).all()  # only raised neighbours lose weight
    # hand case: occluded sector 1 between road (sector 0, -2.3, precise) and a strip 0.8 m up
    h2 = np.full((s_count, 1), -2.3, np.float32)
    v2 = np.full((s_count, 1), 1e-3, np.float32)
    h2[1:, 0] = [-1.8, -1.5] + [-1.5] * (s_count - 3)
    v2[1, 0] = 1.0
    c2 = np.array([3.0], np.float32)  # one sector = 1.9 m lateral
    robust = float(np.asarray(ground.fuse_sectors(h2, v2, c2, cfg)[0])[1, 0])
    plain = float(np.asarray(ground.fuse_sectors(h2, v2, c2, plain_cfg)[0])[1, 0])
    assert robust < plain - 0.05  # moved towards the road, away from the strip


def test_kalman_bound_rejects_and_flags_only_above_it():
    """``gp.kalman``'s ``bound`` (the hook of the lateral rule): an observation above the bound
    computed from the batch's predictions is rejected and flagged; one below it is accepted as
    without the bound. Here profile 1's bound is profile 0's predicted height + 0.2 m (the gate
    along range is widened to 0.3 m, so that it passes every step)."""
    cfg = dataclasses.replace(ground.GroundConfig(), gate_min=0.3)
    loc = np.tile(np.arange(3.0, 20.0, 1.0, dtype=np.float32)[:, None], (1, 2))
    yz = np.zeros_like(loc)
    yz[8:, 1] = 0.25  # profile 1 steps up 0.25 m ...
    yz[12:, 1] = 0.15  # ... then 0.15 m
    om = np.ones_like(loc, bool)

    def bound(r, height, var, known):
        return jnp.stack([jnp.full_like(height[0], jnp.inf), height[0] + 0.2])

    free = gp.kalman(jnp.asarray(loc), jnp.asarray(yz), jnp.asarray(om), cfg, gate=True)
    bounded = gp.kalman(jnp.asarray(loc), jnp.asarray(yz), jnp.asarray(om), cfg, gate=True,
                        bound=bound)
    assert np.asarray(free.acc).all()
    flagged = np.asarray(bounded.flagged)
    expect = np.zeros_like(flagged)
    expect[8:12, 1] = True
    np.testing.assert_array_equal(flagged, expect)
    np.testing.assert_array_equal(np.asarray(bounded.acc), ~expect)


def _lateral_scene(kind: str):
    """Lidar-like rings (0.25 deg apart, |azimuth| < 40 deg) over the ground z = -1.73 + hill,
    behind a 0.5 m hedge at 15 m (|azimuth| < 6 deg, six 2-deg sectors) whose shadow hides the
    ground to 21.5 m. ``kind='body'``: flat ground and, beyond the hedge over |azimuth| < 6 deg
    and 22 m <= r < 27 m, the lowest returns 0.5 m up (a car's side or underside, nothing above
    it); ``kind='hill'``: no body, and beyond 15 m a ridge rising smoothly to 0.5 m across the
    range (lateral slope up to 0.079, along-range slope up to 0.075). -> (N, 4) points padded to
    one size, mask, and the exact ground height function."""
    az = np.deg2rad(np.arange(-40.0, 40.0, 0.25))
    rings = np.concatenate([np.arange(3.0, 20.0, 0.4), np.arange(20.0, 46.0, 0.8)])
    a, r = (x.ravel() for x in np.meshgrid(az, rings))

    def terrain(x, y):
        if kind != "hill":
            return np.full(np.shape(x), -1.73)
        rr, lat = np.hypot(x, y), y  # the ridge runs along +x, centred on y = 0
        across = np.where(np.abs(lat) < 10.0, 0.5 * (1 + np.cos(np.pi * lat / 10.0)), 0.0)
        along = np.clip((rr - 15.0) / 10.0, 0.0, 1.0)
        along = along * along * (3 - 2 * along)  # smoothstep
        return -1.73 + 0.5 * across * along

    x, y = r * np.cos(a), r * np.sin(a)
    z = terrain(x, y) + 0.01 * np.random.default_rng(11).normal(size=r.shape)
    hedge = np.abs(a) < np.deg2rad(6.0)
    if kind == "body":
        z[hedge & (r >= 22.0) & (r < 27.0)] += 0.5
    keep = ~(hedge & (r > 15.0) & (r < 21.5))
    ah = az[np.abs(az) < np.deg2rad(6.0)]
    face = [np.column_stack([15.0 * np.cos(ah), 15.0 * np.sin(ah), np.full_like(ah, zz)])
            for zz in np.arange(-1.68, -1.23, 0.1)]
    pts = np.concatenate([np.column_stack([x, y, z])[keep], *face]).astype(np.float32)
    out = np.zeros((40000, 4), np.float32)
    out[: len(pts), :3] = pts
    return out, np.arange(len(out)) < len(pts), terrain


@pytest.mark.parametrize("kind", ["body", "hill"])
def test_lateral_rule_rejects_a_raised_body_and_keeps_a_hill(kind):
    """Beyond an occluded gap, with an along-range gate that passes a body 0.45 m up (0.5 m: as
    after a gap whose near side ended on an object's foot, which tilts the predicted slope), a
    4-sector-wide body with nothing above it lifts the ground (the object rules flag only its
    edge sectors); the lateral rule rejects it from the ground beside it. A ridge rising as high,
    smoothly, beyond the same gap is kept: the ground follows the exact terrain."""
    cfg = dataclasses.replace(ground.GroundConfig(), gate_min=0.6, gate_max=0.6)
    off = dataclasses.replace(cfg, lateral_sectors=0)
    pts, mask, terrain = _lateral_scene(kind)
    rr, tt = np.meshgrid(np.arange(22.5, 27.0, 1.0), np.deg2rad(np.linspace(-4.0, 4.0, 5)))
    q = np.column_stack([(rr * np.cos(tt)).ravel(), (rr * np.sin(tt)).ravel()]).astype(np.float32)
    truth = terrain(q[:, 0].astype(np.float64), q[:, 1].astype(np.float64))
    err_on = np.asarray(ground.ground_height(ground.fit_ground(pts, mask, cfg), q)) - truth
    err_off = np.asarray(ground.ground_height(ground.fit_ground(pts, mask, off), q)) - truth
    if kind == "body":
        assert err_off.max() > 0.2, err_off  # without the rule the body lifts the ground
        assert np.abs(err_on).max() < 0.03, err_on
    else:
        # the hill seen by the whole grid, beyond 15 m, not only under the body's place
        rg, tg = np.meshgrid(np.arange(16.5, 40.0, 1.0), np.deg2rad(np.arange(-35.0, 35.0, 1.0)))
        g = np.column_stack([(rg * np.cos(tg)).ravel(), (rg * np.sin(tg)).ravel()])
        g = g[~((np.abs(np.arctan2(g[:, 1], g[:, 0])) < np.deg2rad(6.5)) &
                (np.hypot(g[:, 0], g[:, 1]) < 22.0))].astype(np.float32)  # not in the shadow
        tg_true = terrain(g[:, 0].astype(np.float64), g[:, 1].astype(np.float64))
        on = np.asarray(ground.ground_height(ground.fit_ground(pts, mask, cfg), g)) - tg_true
        assert np.abs(on).max() < 0.06, np.abs(on).max()
        assert np.abs(err_on).max() < 0.06, err_on
