"""occjax.occlusion and occjax.sampling against a literal marching reference.

The reference below is the paper's procedure written out: every scan point's ray is marched
k = 1, 2, ... (float64) until a step falls below the ground or past max_range, and the steps that
land in a box are kept. The slab/closed-form implementation must give the same points.

Tolerance: the implementation works in float32 and the reference in float64, so a step lying
within ~1e-6 m of a box face or of the ground can fall on either side. On the real frames tested
here the counts agree exactly; the assertions allow 0.2 % + 2 points per object so that such
ties (not a systematic error, which would show as much larger differences) cannot make the test
flaky.
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from xla_options import XLA_DEFAULTS

from occjax import reference
from occjax.data.boxes import labels_to_boxes, points_in_boxes
from occjax.data.kitti import load_frame
from occjax.data.objects import pad_boxes, pad_scan
from occjax.frame import (
    FrameSettings,
    box_groups,
    frame_key,
    object_capacities,
    object_chunks,
    occlude_frame,
    padded_box_count,
    pool_capacities,
    slice_box_rays,
)
from occjax.ground import PlaneGround, ground_height
from occjax.occlusion import (
    SOURCE_MEASURED,
    SOURCE_OBSTACLE,
    SOURCE_SELF,
    BoxRays,
    OcclusionConfig,
    box_rays,
    candidate_rays,
    occlude_object,
    occlude_scan,
    occluded_points,
    ray_pool,
    ray_stops,
)
from occjax.sampling import sample_masked, sample_modes, sample_points

CFG = OcclusionConfig()
SETTINGS = FrameSettings()
np_ground = reference.ground_height


# ----------------------------------------------------------------------------- reference
# The literal procedure (occjax.reference: NumPy marching, float64 ground from the documented
# model, independent of the JAX kernels).


def march(points, boxes, ground, self_margin=0.2):
    return reference.march(points, boxes, ground,
                           dataclasses.replace(CFG, self_margin=self_margin))


def fixed_scan(frame, boxes, ground, config=CFG, compiler_options=None):
    """``occlude_scan`` of a real frame with the fixed capacities of ``config``, the boxes padded
    to 16 masked rows (one compiled shape for every frame and box count; a masked box changes
    nothing), the outputs cut to the real boxes (host arrays). ``compiler_options``: compiled
    with these (e.g. XLA's defaults) instead of the suite's (tests/xla_options.py)."""
    scan = pad_scan(frame.points)
    padded, box_mask = pad_boxes(boxes, 16)
    args = (scan.points, scan.mask, padded, box_mask, ground)
    if compiler_options is None:
        out = occlude_scan(*args, config)
    else:
        out = occlude_scan.lower(*args, config).compile(compiler_options=compiler_options)(*args)
    out = jax.device_get(out)
    return jax.tree_util.tree_map(lambda v: v[: len(boxes)], out)


def occluded_block(out, m=None):
    """(points (n, 3), source (n,)) of the valid occluded slots of object m (or a single one)."""
    pts = np.asarray(out.points if m is None else out.points[m])
    src = np.asarray(out.source if m is None else out.source[m])
    mask = np.asarray(out.mask if m is None else out.mask[m])
    occ = mask & (pts[:, 3] == 1)
    return pts[occ, :3], src[occ]


def measured_block(out, m):
    """(n, 3) the valid measured points of object m."""
    keep = np.asarray(out.mask[m]) & (np.asarray(out.source[m]) == 0)
    return np.asarray(out.points[m])[keep, :3]


def close(a, b):
    return abs(int(a) - int(b)) <= 2 + 0.002 * max(int(a), int(b))


# ----------------------------------------------------------------------------- real frames


@pytest.fixture(scope="module")
def real(kitti_root):
    """Frames 10 (9 objects, several occluded) and 16 (a tram and a truck far behind others)."""
    out = {}
    for fid in ("000010", "000016"):
        frame = load_frame(kitti_root, fid)
        labels = [lab for lab in frame.labels if lab.type != "DontCare"]
        boxes = labels_to_boxes(labels, frame.calib).astype(np.float32)
        # the training path (occjax.frame): scan and boxes padded, capacities on the ladders
        occ = occlude_frame(frame.points, boxes, SETTINGS, frame_key(0, fid))
        ground = occ.ground
        res = jax.device_get(occ.objects)
        meas, found = march(frame.points, boxes, ground)
        out[fid] = (frame, boxes, ground, res, meas, found)
    return out


def test_counts_match_marching_reference(real):
    for fid, (_, boxes, _, res, meas, found) in real.items():
        for m in range(len(boxes)):
            obs = int((found[m][:, 5] == 0).sum())
            own = int((found[m][:, 5] == 1).sum())
            assert int(res.n_measured[m]) == meas[m], (fid, m)
            assert close(res.n_obstacle[m], obs), (fid, m, int(res.n_obstacle[m]), obs)
            assert close(res.n_self[m], own), (fid, m, int(res.n_self[m]), own)
            assert int(res.n_overflow[m]) == 0
        # both sources occur, so both are tested
        assert res.n_obstacle.sum() > 1000 and res.n_self.sum() > 1000


def test_occluded_points_are_the_marched_points(real):
    """Each occluded point: on the ray through a real scan point, beyond it, at a multiple of s,
    inside the box and not below the ground - matched one to one with the reference."""
    for _, (frame, boxes, ground, res, _, found) in real.items():
        p = frame.points[:, :3].astype(np.float64)
        for m in range(len(boxes)):
            q, src = occluded_block(res, m)
            ref = found[m][np.lexsort((found[m][:, 1], found[m][:, 0]))]  # ray order, then step
            if len(q) != len(ref):
                continue  # a face tie (allowed by the count test); nothing to align
            np.testing.assert_allclose(q, ref[:, 2:5], atol=2e-3)
            np.testing.assert_array_equal(src, np.where(ref[:, 5] == 1, SOURCE_SELF,
                                                        SOURCE_OBSTACLE))
            idx, k = ref[:, 0].astype(int), ref[:, 1]
            dist = np.linalg.norm(p[idx], axis=1)
            dirs = p[idx] / dist[:, None]
            qn = np.linalg.norm(q, axis=1)
            np.testing.assert_allclose(q / qn[:, None], dirs, atol=1e-5)  # on the ray O -> P
            np.testing.assert_allclose(qn - dist, k * CFG.step, atol=2e-3)  # beyond P, k * s
            assert (k >= 1).all()
            assert points_in_boxes(q, boxes[m : m + 1].astype(np.float64), margin=1e-4).all()
            assert (q[:, 2] >= np_ground(ground, q[:, :2]) - 1e-4).all()


def test_default_capacities_do_not_overflow_on_real_frames(kitti_root):
    worst = {"rays": 0, "occluded": 0}
    for fid in range(20):
        frame = load_frame(kitti_root, fid)
        labels = [lab for lab in frame.labels if lab.type != "DontCare"]
        if not labels:
            continue
        boxes = labels_to_boxes(labels, frame.calib).astype(np.float32)
        out = jax.device_get(occlude_frame(frame.points, boxes, SETTINGS,
                                           frame_key(0, str(fid))).objects)
        assert int(np.asarray(out.n_overflow).sum()) == 0, fid
        worst["rays"] = max(worst["rays"], int(np.asarray(out.n_rays).max()))
        worst["occluded"] = max(worst["occluded"],
                                int((np.asarray(out.n_obstacle) + np.asarray(out.n_self)).max()))
    # the sample's nearest truck really fills a good part of the capacities
    assert worst["rays"] > CFG.max_rays_per_object // 2
    assert worst["occluded"] > CFG.max_occluded_per_object // 2


def test_ray_stops_match_marching(real):
    """First below-ground step on the real polar ground, ray by ray, against marching."""
    frame, _, ground, *_ = real["000010"]
    rng = np.random.default_rng(0)
    p = frame.points[rng.choice(len(frame.points), 3000, replace=False), :3].astype(np.float64)
    p = p[p[:, 2] < 0]  # rays that come down (the others run to max_range)
    stops = np.asarray(ray_stops(ground, p.astype(np.float32), CFG))
    dist = np.linalg.norm(p, axis=1)
    ref = np.zeros(len(p), int)  # last valid step; 0: not even the first
    alive = np.ones(len(p), bool)
    for k in range(1, 401):
        t = dist + k * CFG.step
        q = p * (t / dist)[:, None]
        ok = (q[:, 2] >= np_ground(ground, q[:, :2])) & (t <= CFG.max_range)
        alive &= ok
        ref[alive] = k
    assert np.mean(stops == ref) > 0.998
    assert np.all(np.abs(stops - ref) <= 1)


def test_ladder_capacities_equal_fixed_capacities(real):
    """occlude_frame cuts the capacities to the frame (on the ladders); the fixed default
    capacities of occlude_scan give the same counts and the same occluded points. The public
    occlude_scan is compiled as a caller's jax.jit compiles it, with XLA's default options
    (occlude_frame's programs with occjax's)."""
    slots = []
    for frame, boxes, ground, res, _, _ in real.values():
        fixed = fixed_scan(frame, boxes, ground, compiler_options=XLA_DEFAULTS)
        m = len(boxes)
        assert res.points.shape[1] <= fixed.points.shape[1]
        slots.append(res.points.shape[1] < fixed.points.shape[1])
        for name in ("n_measured", "n_obstacle", "n_self", "n_overflow", "n_rays"):
            np.testing.assert_array_equal(getattr(res, name)[:m], getattr(fixed, name), name)
        for i in range(m):
            q_sized, s_sized = occluded_block(res, i)
            q_fixed, s_fixed = occluded_block(fixed, i)
            np.testing.assert_allclose(q_sized, q_fixed, atol=1e-5)
            np.testing.assert_array_equal(s_sized, s_fixed)
            np.testing.assert_array_equal(measured_block(res, i), measured_block(fixed, i))
    assert any(slots)  # the point of sizing (frame 16's near truck needs the full capacity)


def test_frames_of_many_boxes_run_in_groups(real):
    """Beyond BOX_GROUP (16) boxes the scan-level stages run on groups of 16 boxes, each group
    exactly ``occlude_scan`` of its own boxes: frame 10's 9 boxes and copies of them turned
    about the sensor, 23 boxes in groups of 16 and 7."""
    frame, boxes, _, _, _, _ = real["000010"]
    copies = []
    for angle in (0.6, -0.6):
        c, s = np.cos(angle), np.sin(angle)
        turned = boxes.copy()
        turned[:, 0] = c * boxes[:, 0] - s * boxes[:, 1]
        turned[:, 1] = s * boxes[:, 0] + c * boxes[:, 1]
        turned[:, 6] += angle
        copies.append(turned)
    many = np.concatenate([boxes, *copies]).astype(np.float32)[:23]
    occ = occlude_frame(frame.points, many, SETTINGS, frame_key(0, "000010"))
    res = jax.device_get(occ.objects)
    assert res.n_measured.shape == (32,) and occ.box_mask.shape == (32,)
    assert box_groups(len(many)) == [(0, 16), (16, 23)]
    for start, stop in box_groups(len(many)):
        fixed = fixed_scan(frame, many[start:stop], occ.ground)
        for name in ("n_measured", "n_obstacle", "n_self", "n_overflow", "n_rays"):
            np.testing.assert_array_equal(getattr(res, name)[start:stop], getattr(fixed, name),
                                          name)
        for i in range(stop - start):
            q_group, s_group = occluded_block(res, start + i)
            q_fixed, s_fixed = occluded_block(fixed, i)
            np.testing.assert_allclose(q_group, q_fixed, atol=1e-5)
            np.testing.assert_array_equal(s_group, s_fixed)
    assert res.n_measured[16:23].sum() > 100 and (res.n_obstacle + res.n_self)[16:23].sum() > 100
    assert not np.asarray(res.mask[23:]).any()


def test_host_ray_compaction_equals_box_rays(real):
    """occlude_frame compacts every box's rays on the device once, with all the pool's slots,
    and slices each chunk's rows to its slots (slice_box_rays); reference.chunk_rays is the NumPy
    twin of the compaction. Both give the arrays of the jitted box_rays of those rows, also where
    a box has more rays than slots; a chunk's padding rows (from ``count`` on) are emptied."""
    frame, boxes, ground, _, _, _ = real["000010"]
    scan = pad_scan(frame.points)
    padded, box_mask = pad_boxes(boxes, 16)
    cand = candidate_rays(scan.points, scan.mask, padded, box_mask, CFG)
    pool = ray_pool(scan.points, scan.mask, padded, box_mask, ground, cand, CFG)
    host = jax.device_get(pool)
    rows = np.array([3, 0, 8, 8, 12], np.int32)  # 12: a padding row
    per_box = ("inside", "near", "first", "last", "n_lost", "n_rays", "n_steps")
    sub = pool._replace(**{name: getattr(pool, name)[rows] for name in per_box})
    assert int(np.asarray(host.n_rays)[rows].max()) > 64
    every = jax.device_get(box_rays(pool, CFG.max_pool_rays))
    for slots in (64, 2048):
        want = jax.device_get(box_rays(sub, slots))
        got = reference.chunk_rays(host, rows, slots)
        sliced = slice_box_rays(every, rows, slots)
        for name in BoxRays._fields:
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), name)
            np.testing.assert_array_equal(getattr(sliced, name), getattr(want, name), name)
    padded_chunk = slice_box_rays(every, rows, 64, count=3)
    np.testing.assert_array_equal(padded_chunk.rays[:3], jax.device_get(box_rays(sub, 64)).rays[:3])
    assert not padded_chunk.rays[3:].any() and not padded_chunk.n_cand[3:].any()


def test_self_margin_only_moves_points_between_sources(real):
    """self_margin = 0 is the paper's literal split (self: the ray's point lies in the box),
    checked against the reference; any margin keeps the measured points and the occluded total,
    and a ray whose point lies within the margin outside the box turns obstacle into self."""
    frame, boxes, ground, res, _, _ = real["000010"]
    literal = dataclasses.replace(CFG, self_margin=0.0)
    out = fixed_scan(frame, boxes, ground, literal)
    meas, found = march(frame.points, boxes, ground, self_margin=0.0)
    m = len(boxes)
    np.testing.assert_array_equal(out.n_measured, meas)
    for i in range(m):
        assert close(out.n_obstacle[i], (found[i][:, 5] == 0).sum()), i
        assert close(out.n_self[i], (found[i][:, 5] == 1).sum()), i
    np.testing.assert_array_equal(out.n_measured, res.n_measured[:m])
    np.testing.assert_array_equal(out.n_obstacle + out.n_self,
                                  res.n_obstacle[:m] + res.n_self[:m])
    assert np.all(res.n_self[:m] >= out.n_self)
    assert int(res.n_self[:m].sum() - out.n_self.sum()) > 100  # the margin matters here


def test_capacity_ladders_within_bounds():
    """Capacities are the smallest ladder rung holding the need, never above the bounds;
    per-object rays are a quarter of the occluded slots (one rung for both), per box, and boxes
    of one rung share chunks of the object stage."""
    bounds = OcclusionConfig(max_pool_rays=20000, max_rays_per_object=3000,
                             max_occluded_per_object=70000)
    pool = lambda n: pool_capacities(bounds, n).max_pool_rays  # noqa: E731
    assert [pool(n) for n in (0, 1, 4096, 4097, 16384, 16385, 10**6)] == [
        4096, 4096, 4096, 20000, 20000, 20000, 20000]
    obj = lambda rays, steps: object_capacities(bounds, bounds, rays, steps)  # noqa: E731
    c = obj(10, 100)
    assert (c.max_rays_per_object, c.max_occluded_per_object) == (512, 2048)
    c = obj(513, 100)  # 4 * rays > 2048: next rung, rays capped at the bound
    assert (c.max_rays_per_object, c.max_occluded_per_object) == (3000, 32768)
    c = obj(10, 32769)  # the last rung, capped at the bounds
    assert (c.max_rays_per_object, c.max_occluded_per_object) == (3000, 70000)
    c = obj(10, 10**6)  # beyond every rung: the bounds (what overflows is counted)
    assert (c.max_rays_per_object, c.max_occluded_per_object) == (3000, 70000)
    assert [padded_box_count(m) for m in (0, 1, 8, 9, 16, 17, 40)] == [
        16, 16, 16, 16, 16, 32, 48]
    assert box_groups(0) == [(0, 0)] and box_groups(40) == [(0, 16), (16, 32), (32, 40)]
    # per box: 9 small boxes -> chunks of 8 (the second padded with its first box), one of the
    # middle rung (a chunk of 2), two at the bounds (last rung capped, and beyond every rung)
    n_rays = [10] * 9 + [3000, 10, 10]
    n_steps = [100] * 9 + [100, 40000, 10**6]
    chunks = object_chunks(bounds, n_rays, n_steps)
    got = [(r.tolist(), n, rays, occ) for r, n, rays, occ in chunks]
    assert got == [
        ([0, 1, 2, 3, 4, 5, 6, 7], 8, 512, 2048),
        ([8, 8, 8, 8, 8, 8, 8, 8], 1, 512, 2048),
        ([9, 9], 1, 3000, 32768),
        ([10], 1, 3000, 70000),
        ([11], 1, 3000, 70000),
    ]


def test_long_rays_pool_sizes_and_overflow(real):
    """Rays whose in-box steps lie beyond the ground window get every ground piece, in a pool
    solved at the smallest of three sizes that holds them. On frame 10 the default window leaves
    144 such rays (middle size), a 2-piece window 1450 (the full pool): the counts must not
    change; a pool too small for them counts the unresolved rays as overflow. (The stages of
    ``occlude_scan`` one by one: only ``ray_pool`` reads these two settings.)"""
    frame, boxes, ground, res, _, _ = real["000010"]
    scan = pad_scan(frame.points)
    padded, box_mask = pad_boxes(boxes, 16)
    m = len(boxes)
    cand = candidate_rays(scan.points, scan.mask, padded, box_mask, CFG)

    def staged(window, long_rays):
        cfg = dataclasses.replace(CFG, ground_window=window, max_long_rays=long_rays)
        pool = ray_pool(scan.points, scan.mask, padded, box_mask, ground, cand, cfg)
        return jax.device_get(occluded_points(pool, CFG)), pool

    for window, long_rays in ((8, 2048), (2, 2048), (1, 4096)):
        out, _ = staged(window, long_rays)
        for name in ("n_measured", "n_obstacle", "n_self", "n_overflow"):
            np.testing.assert_array_equal(getattr(out, name)[:m], getattr(res, name)[:m], name)
    out, pool = staged(2, 1024)
    assert int(np.asarray(pool.n_lost).sum()) > 0  # unresolved rays: counted as lost
    assert int(out.n_dropped_rays.sum()) > 0 and int(out.n_overflow.sum()) > 0
    assert np.all(out.n_obstacle[:m] + out.n_self[:m] <= res.n_obstacle[:m] + res.n_self[:m])


# ----------------------------------------------------------------------------- small scenes


def scene(seed=0, n=3000):
    """Random points around a car-sized box at ~10 m, on a tilted plane."""
    rng = np.random.default_rng(seed)
    box = np.array([10.0, 2.0, -0.9, 4.0, 1.8, 1.6, 0.4], np.float32)
    pts = np.column_stack([rng.uniform(2, 16, n), rng.uniform(-4, 7, n), rng.uniform(-1.8, 0.5, n)])
    coef = jnp.array([0.01, -0.005, -1.7], jnp.float32)
    ground = PlaneGround(coef=coef, num_inliers=jnp.int32(0))
    return pts.astype(np.float32), box, ground


SMALL = OcclusionConfig(max_pool_rays=4096, max_rays_per_object=2048, max_occluded_per_object=8192)


def test_small_scene_matches_reference():
    """A car-sized box on a tilted plane: counts against the marching reference. (The fused
    program against the separately compiled stages: test_ladder_capacities_equal_fixed_capacities
    and test_frames_of_many_boxes_run_in_groups, on real frames.)"""
    pts, box, ground = scene()
    out = occlude_object(pts, None, box, ground, SMALL)
    meas, found = march(pts, box[None], ground)
    assert int(out.n_measured) == meas[0] > 0
    assert close(out.n_self, (found[0][:, 5] == 1).sum()) and int(out.n_self) > 0
    assert close(out.n_obstacle, (found[0][:, 5] == 0).sum()) and int(out.n_obstacle) > 0


def test_scan_equals_vmap_of_object_and_one_compilation():
    pts, box, ground = scene(1)
    boxes = np.stack([box, box + np.array([3, -3, 0, 0, 0, 0, 0.3], np.float32),
                      np.array([6, -1, -1.2, 0.8, 0.8, 1.7, 0], np.float32)])

    @jax.jit
    @chex.assert_max_traces(n=1)
    def one(b):
        return occlude_object(pts, None, b, ground, SMALL)

    singles = [jax.device_get(one(b)) for b in boxes]  # several objects, one trace
    scan = jax.device_get(occlude_scan(pts, None, boxes, np.ones(3, bool), ground, SMALL))
    batched = jax.device_get(
        jax.vmap(lambda b: occlude_object(pts, None, b, ground, SMALL))(jnp.asarray(boxes))
    )
    for i, single in enumerate(singles):  # floats: compiled separately, may differ by an ulp
        for a, b, c in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(scan),
                           jax.tree_util.tree_leaves(batched), strict=True):
            np.testing.assert_allclose(a, b[i], rtol=1e-6, atol=1e-5)
            np.testing.assert_allclose(a, c[i], rtol=1e-6, atol=1e-5)


def test_empty_masked_and_degenerate_boxes():
    pts, box, ground = scene(2)
    far = np.array([-40.0, -40.0, -1.0, 2.0, 2.0, 2.0, 0.0], np.float32)  # nothing there
    zero = box.copy()
    zero[3:6] = 0.0
    boxes = np.stack([far, zero, box])
    out = jax.device_get(occlude_scan(pts, None, boxes, np.array([True, True, False]), ground,
                                      SMALL))
    for m in range(3):  # empty, zero-size (documented: empty) and masked: all-masked outputs
        assert not out.mask[m].any()
        assert out.n_measured[m] == out.n_obstacle[m] == out.n_self[m] == out.n_overflow[m] == 0
    # all scan points masked: nothing either
    none = occlude_object(pts, np.zeros(len(pts), bool), box, ground, SMALL)
    assert not np.asarray(none.mask).any()


def test_box_containing_the_origin():
    """Handled like any box (rays start inside it); matches the reference."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-3, 3, (800, 3)).astype(np.float32)
    box = np.array([0.5, 0.0, 0.0, 3.0, 2.0, 2.0, 0.2], np.float32)
    out = occlude_object(pts, None, box, None, SMALL)
    meas, found = march(pts, box[None], None)
    assert int(out.n_measured) == meas[0]
    assert close(out.n_self, (found[0][:, 5] == 1).sum()) and int(out.n_self) > 0
    assert close(out.n_obstacle, (found[0][:, 5] == 0).sum())
    assert int(out.n_overflow) == 0


def test_overflow_is_counted_not_silent():
    pts, box, ground = scene()
    full = occlude_object(pts, None, box, ground, SMALL)  # (compiled by the test above)
    tiny = OcclusionConfig(max_pool_rays=150, max_rays_per_object=64, max_steps_per_ray=3,
                           max_occluded_per_object=100)
    out = occlude_object(pts, None, box, ground, tiny)
    assert int(full.n_overflow) == 0
    # rays beyond the pool or the ray capacity, steps beyond 3 per ray, points beyond 100; rays
    # lost from the pool are counted conservatively (candidates of the coarse test)
    assert int(out.n_rays) >= int(full.n_rays) > 150
    assert int(out.n_dropped_rays) >= int(full.n_rays) - 64
    assert int(out.n_dropped_steps) > 0 and int(out.n_dropped_points) > 0
    assert int(out.n_overflow) == int(out.n_dropped_rays + out.n_dropped_steps
                                      + out.n_dropped_points)
    assert int(out.n_obstacle + out.n_self) == int(np.asarray(out.mask).sum() - out.n_measured)
    assert int(out.n_obstacle + out.n_self) == 100


def test_ground_cuts_rays():
    """A point just above a plane: its ray ends at the first step below it."""
    ground = PlaneGround(coef=jnp.array([0.0, 0.0, -1.7], jnp.float32), num_inliers=jnp.int32(0))
    p = np.array([[10.0, 0.0, -1.6]], np.float32)  # ray z = -0.16 t: below -1.7 from t > 10.625
    assert int(ray_stops(ground, p, CFG)[0]) == 2  # t = 10.30, 10.60 valid; 10.90 below
    assert int(ray_stops(None, p, CFG)[0]) == int(np.floor((120 - np.linalg.norm(p)) / 0.3))
    assert float(ground_height(ground, jnp.zeros((1, 2)))[0]) == pytest.approx(-1.7)


def test_ground_clearance_stops_rays_above_the_ground():
    """A ray stops at its first step below ground + clearance (hand-computed on a plane)."""
    ground = PlaneGround(coef=jnp.array([0.0, 0.0, -1.7], jnp.float32), num_inliers=jnp.int32(0))
    p = np.array([[10.0, 0.0, -1.6]], np.float32)  # |P| = 10.1272: steps at t = 10.427, 10.727
    # z(t) = -1.6 t / 10.1272: -1.6474 (k=1), -1.6948 (k=2), -1.7422 (k=3, below -1.7)
    for clearance, last in ((0.0, 2), (0.05, 1), (0.1, 0)):
        cfg = dataclasses.replace(CFG, ground_clearance=clearance)
        assert int(ray_stops(ground, p, cfg)[0]) == last, clearance
    with pytest.raises(ValueError, match="ground_clearance"):
        OcclusionConfig(ground_clearance=-0.1)


def test_ground_clearance_against_the_reference(real):
    """On a real frame, through training's per-frame path: the per-box counts with a clearance
    match the literal reference with the same clearance, keep every measured point, and are a
    subset of the points without it."""
    frame, boxes, ground, res, _, found0 = real["000010"]
    cfg = dataclasses.replace(CFG, ground_clearance=0.15)
    settings = dataclasses.replace(SETTINGS, occlusion=cfg)
    occ = occlude_frame(frame.points, boxes, settings, frame_key(0, "000010"), ground=ground)
    out = jax.device_get(occ.objects)
    meas, found = reference.march(frame.points, boxes, ground, cfg)
    np.testing.assert_array_equal(out.n_measured[: len(boxes)], meas)
    np.testing.assert_array_equal(out.n_measured, res.n_measured)
    assert int(np.sum(out.n_overflow)) == 0
    fewer = 0
    for m in range(len(boxes)):
        assert close(out.n_obstacle[m], (found[m][:, 5] == 0).sum()), m
        assert close(out.n_self[m], (found[m][:, 5] == 1).sum()), m
        # a subset of the points of the ray steps without the clearance (same ray, same k)
        with_c = {(int(i), int(k)) for i, k in found[m][:, :2]}
        without = {(int(i), int(k)) for i, k in found0[m][:, :2]}
        assert with_c <= without, m
        fewer += len(without) - len(with_c)
    assert fewer > 100  # the clearance matters on this frame


# ----------------------------------------------------------------------------- sampling


def test_sampler_shares_fill_replacement_and_empty():
    pts, box, ground = scene()
    obj = occlude_object(pts, None, box, ground, SMALL)
    n_meas, n_occ = int(obj.n_measured), int(obj.n_obstacle + obj.n_self)
    key = jax.random.key(0)
    valid = {tuple(r) for r in np.asarray(obj.points)[np.asarray(obj.mask)].round(5)}

    def draw(num, frac, o=obj, k=key):
        p, m = sample_points(k, o, num, frac)
        return np.asarray(p), np.asarray(m)

    p, m = draw(64, 0.25)
    assert m.all() and (p[:, 3] == 1).sum() == 16
    assert len({tuple(r) for r in p.round(5)}) == 64  # without replacement
    assert {tuple(r) for r in p.round(5)} <= valid
    # too few measured points: the occluded ones fill in
    p, m = draw(n_meas + 20, 0.0)
    assert m.all() and (p[:, 3] == 0).sum() == n_meas and (p[:, 3] == 1).sum() == 20
    # more points requested than valid: all of them, then repeats
    p, m = draw(n_meas + n_occ + 50, 0.5)
    assert m.all() and len({tuple(r) for r in p.round(5)}) == n_meas + n_occ
    # empty object: all masked
    empty = obj._replace(mask=jnp.zeros_like(obj.mask))
    p, m = draw(32, 0.5, empty)
    assert not m.any() and not p.any()
    # deterministic per key, different across keys, and vmap-able
    a, _ = draw(64, 0.5)
    b, _ = draw(64, 0.5, k=jax.random.key(1))
    assert np.array_equal(a, draw(64, 0.5)[0]) and not np.array_equal(a, b)
    keys = jax.random.split(key, 3)
    vp, vm = jax.vmap(lambda k: sample_points(k, obj, 64, 0.5))(keys)
    assert vp.shape == (3, 64, 4) and np.asarray(vm).all()


def test_sample_modes_equals_sample_masked_per_mask():
    """The sampler of every mode at once (one draw of scores for all masks; each side ranked
    over its own rows with ``measured_rows``) gives exactly ``sample_masked`` per mask: masks of
    every source, one with fewer valid points than drawn (repeats), one empty."""
    pts, box, ground = scene()
    obj = occlude_object(pts, None, box, ground, SMALL)
    points, mask, source = obj.points, np.asarray(obj.mask), np.asarray(obj.source)
    measured = mask & (source == SOURCE_MEASURED)
    few = measured & (np.cumsum(measured) <= 20) | (mask & (source == SOURCE_SELF)
                                                    & (np.cumsum(source == SOURCE_SELF) <= 5))
    masks = np.stack([measured, mask, measured | (mask & (source == SOURCE_SELF)),
                      measured | (mask & (source == SOURCE_OBSTACLE)), few, np.zeros_like(mask)])
    assert few.sum() == 25 and (mask & (source == SOURCE_OBSTACLE)).any()
    fractions = np.array([0.0, 0.5, 0.25, 0.75, 0.5, 0.5], np.float32)
    ray_slots = SMALL.max_rays_per_object
    assert not (mask[ray_slots:] & (source[ray_slots:] == SOURCE_MEASURED)).any()  # the layout
    for num, key in ((64, jax.random.key(3)), (300, jax.random.key(4))):
        want = [sample_masked(key, points, m, num, f)
                for m, f in zip(masks, fractions, strict=True)]
        want_p = np.stack([np.asarray(p) for p, _ in want])
        want_m = np.stack([np.asarray(m) for _, m in want])
        assert want_m[4].all() and not want_m[5].any()  # repeats, and the empty mask
        for rows in (None, ray_slots):
            got_p, got_m = sample_modes(key, points, masks, num, fractions, measured_rows=rows)
            np.testing.assert_array_equal(np.asarray(got_m), want_m)
            np.testing.assert_array_equal(np.asarray(got_p), want_p)
    # off the layout: a measured row after the ray slots is never drawn with measured_rows
    stray = int(np.flatnonzero(mask[ray_slots:])[0]) + ray_slots
    off = np.asarray(points).copy()
    off[stray, 3] = 0.0
    key = jax.random.key(5)
    got_p, _ = sample_modes(key, off, masks[1:2], 300, fractions[1:2], measured_rows=ray_slots)
    without = masks[1].copy()
    without[stray] = False
    want_p, _ = sample_masked(key, off, without, 300, fractions[1])
    np.testing.assert_array_equal(np.asarray(got_p)[0], np.asarray(want_p))
    assert not (np.asarray(got_p)[0] == off[stray]).all(axis=1).any()
