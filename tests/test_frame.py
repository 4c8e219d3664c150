"""occjax.frame: the capacity policy, the assembly of chunks, the host ray compaction and the
per-object PRNG promise ("object i samples with ``fold_in(objects key, i)``, so an object's
sample does not depend on the other boxes").

References: the capacity policy worked out from the module docstring box by box, a per-box
loop for the compaction, and for the samples the public sampler with the documented key. The
occlusion itself (compiled scan programs, tens of seconds) is covered by test_occlusion.py;
here ``process_frame`` runs on hand-made object stages (``occlude_frame`` replaced), so only
the sampler compiles.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np
import pytest

from occjax import frame as fr
from occjax import reference
from occjax.data.kitti import Calib, Frame, ObjectLabel
from occjax.occlusion import (
    SOURCE_OBSTACLE,
    SOURCE_SELF,
    OccludedObject,
    OcclusionConfig,
    RayPool,
)
from occjax.sampling import sample_masked

BOUNDS = OcclusionConfig()


# ----------------------------------------------------------------------------- capacity policy


def test_frame_key_is_fold_in_of_the_frame_number():
    want = jax.random.fold_in(jax.random.key(7), 42)
    np.testing.assert_array_equal(jax.random.key_data(fr.frame_key(7, "000042")),
                                  jax.random.key_data(want))


def test_ladder_size_smallest_rung_within_bound():
    ladder = (4096, 32768)
    for need, bound, want in [(0, 20480, 4096), (4096, 20480, 4096), (4097, 20480, 20480),
                              (100, 2048, 2048), (40000, 65536, 65536), (5000, 65536, 32768)]:
        assert fr.ladder_size(need, ladder, bound) == want, (need, bound)


def test_box_groups_cover_every_box_in_groups_of_box_group():
    g = fr.BOX_GROUP
    assert fr.box_groups(0) == [(0, 0)] and fr.padded_box_count(0) == g
    for m in (1, g - 1, g, g + 1, 3 * g + 5):
        groups = fr.box_groups(m)
        covered = [i for a, b in groups for i in range(a, b)]
        assert covered == list(range(m))
        assert all(0 < b - a <= g for a, b in groups)
        assert fr.padded_box_count(m) == g * math.ceil(m / g)


def expected_capacities(bounds: OcclusionConfig, n_rays: int, n_steps: int):
    """(rays, occluded, chunk rows) of one box, from the docstring's rule: the smallest rung of
    OBJECT_LADDER holding max(occluded points, 4 x rays), rays a quarter of it, each within its
    bound; beyond the last rung exactly the bounds."""
    need = max(n_steps, 4 * n_rays)
    for rung, rows in zip(fr.OBJECT_LADDER, fr.CHUNK_BOXES, strict=True):
        if rung >= need:
            return (min(rung // 4, bounds.max_rays_per_object),
                    min(rung, bounds.max_occluded_per_object), rows)
    return bounds.max_rays_per_object, bounds.max_occluded_per_object, fr.CHUNK_BOXES[-1]


@pytest.mark.parametrize("bounds", [BOUNDS, OcclusionConfig(max_rays_per_object=4096,
                                                            max_occluded_per_object=16384)])
def test_object_chunks_group_boxes_by_their_own_capacities(bounds):
    rng = np.random.default_rng(1)
    m = 37
    # mostly small boxes (so that groups end in partial chunks), some on and beyond each rung
    n_rays = rng.choice([0, 3, 200, 511, 512, 513, 3000, 9000, 20000], m,
                        p=[0.15, 0.15, 0.15, 0.15, 0.1, 0.1, 0.1, 0.05, 0.05])
    n_steps = rng.choice([0, 10, 2048, 2049, 30000, 40000, 300000], m,
                         p=[0.3, 0.3, 0.1, 0.1, 0.1, 0.05, 0.05])
    chunks = fr.object_chunks(bounds, n_rays, n_steps)
    caps = [expected_capacities(bounds, int(r), int(k))
            for r, k in zip(n_rays, n_steps, strict=True)]
    # boxes of equal capacities share chunks of the rows of the smallest rung among them
    # (with low bounds, several rungs give the same capacities)
    rows_of = {}
    for r, o, rows in caps:
        rows_of[(r, o)] = max(rows_of.get((r, o), 0), rows)
    seen = []
    for rows, count, rays, occluded in chunks:
        boxes = list(rows[:count])
        assert boxes == sorted(boxes) and (rows[count:] == rows[0]).all()
        assert {caps[i][:2] for i in boxes} == {(rays, occluded)}  # one set per chunk
        assert len(rows) == rows_of[(rays, occluded)]
        for i in boxes:  # the capacities hold the box's need, or are its bounds
            assert rays >= n_rays[i] or rays == bounds.max_rays_per_object
            assert occluded >= n_steps[i] or occluded == bounds.max_occluded_per_object
            cap = fr.object_capacities(bounds, bounds, int(n_rays[i]), int(n_steps[i]))
            assert (cap.max_rays_per_object, cap.max_occluded_per_object) == (rays, occluded)
        seen += boxes
    assert sorted(seen) == list(range(m))  # every box in exactly one chunk
    # full chunks first: a group of boxes is split into as few chunks as its rows allow
    per_key = {}
    for rows, count, rays, occluded in chunks:
        per_key.setdefault((rays, occluded), []).append((len(rows), count))
    for parts in per_key.values():
        assert all(count == size for size, count in parts[:-1])
    assert any(1 < count < len(rows) for rows, count, _, _ in chunks)  # a partial chunk


def test_pool_capacities_cut_to_the_pool_ladder():
    assert fr.pool_capacities(BOUNDS, 100).max_pool_rays == fr.POOL_LADDER[0]
    assert fr.pool_capacities(BOUNDS, fr.POOL_LADDER[0] + 1).max_pool_rays == min(
        fr.POOL_LADDER[1], BOUNDS.max_pool_rays)
    small = dataclasses.replace(BOUNDS, max_pool_rays=1000)
    assert fr.pool_capacities(small, 10).max_pool_rays == 1000


# ----------------------------------------------------------------------------- host stages


def test_chunk_rays_compacts_the_first_rays_of_each_box_in_pool_order():
    rng = np.random.default_rng(1)
    m, c, slots = 4, 40, 6
    first = rng.integers(1, 20, (m, c)).astype(np.float32)
    last = (first + rng.integers(-4, 6, (m, c))).astype(np.float32)
    inside = rng.random((m, c)) < 0.2
    near = inside | (rng.random((m, c)) < 0.1)
    pool = RayPool(rays=rng.normal(size=(c, 4)).astype(np.float32), inside=inside, near=near,
                   first=first, last=last, n_lost=np.array([0, 3, 1, 7], np.int32),
                   n_rays=np.zeros(m, np.int32), n_steps=np.zeros(m, np.int32))
    rows = np.array([2, 0, 3], np.int32)
    got = reference.chunk_rays(pool, rows, slots)
    assert got.rays.shape == (3, slots, 8)
    for j, b in enumerate(rows):
        want = []
        for k in range(c):  # in pool order: P in the box, or some in-box step
            steps = last[b, k] - first[b, k] + 1 if first[b, k] <= last[b, k] else 0.0
            if inside[b, k] or steps > 0:
                want.append([*pool.rays[k], first[b, k], steps, inside[b, k], near[b, k]])
        assert got.n_cand[j] == len(want) and got.n_lost[j] == pool.n_lost[b]
        want = np.array(want[:slots], np.float32).reshape(-1, 8)
        np.testing.assert_array_equal(got.rays[j, : len(want)], want)
        assert not got.rays[j, len(want):].any()  # zeros past the box's rays


# ----------------------------------------------------------------------------- objects

R, O, P = 8, 24, 16  # ray slots, occluded slots, points per sample: one compiled shape
FRACTION = 0.5


def hand_object(i: int, rng) -> OccludedObject:
    """Box i's object: measured points in the R ray slots, occluded ones (self / obstacle) in
    the O slots after them, some slots masked; x = 100 i + slot names box and slot."""
    k = R + O
    points = np.zeros((k, 4), np.float32)
    points[:, 0] = 100 * i + np.arange(k)
    points[:, 1:3] = rng.normal(size=(k, 2))
    points[R:, 3] = 1.0
    source = np.zeros(k, np.int8)
    source[R:] = np.where(rng.random(O) < 0.5, SOURCE_SELF, SOURCE_OBSTACLE)
    mask = rng.random(k) < 0.75
    mask[0] = mask[R] = True
    source[~mask] = 0
    points[~mask] = 0
    n = lambda v: np.int32(v)  # noqa: E731
    return OccludedObject(points=points, source=source, mask=mask,
                          n_measured=n((mask[:R]).sum()),
                          n_obstacle=n((mask & (source == SOURCE_OBSTACLE)).sum()),
                          n_self=n((mask & (source == SOURCE_SELF)).sum()), n_overflow=n(i),
                          n_dropped_rays=n(0), n_dropped_steps=n(0), n_dropped_points=n(0),
                          n_rays=n((mask[:R]).sum()))


OBJECTS = [hand_object(i, np.random.default_rng(10 + i)) for i in range(6)]
BOXES = np.array([[5 + 3 * i, -2 + i, -1, 4, 1.8, 1.5, 0.3 * i] for i in range(6)], np.float32)


def stack(rows) -> OccludedObject:
    return jax.tree_util.tree_map(lambda *v: np.stack(v), *[OBJECTS[r] for r in rows])


def chunk(rows, count) -> fr.ObjectChunk:
    caps = dataclasses.replace(BOUNDS, max_rays_per_object=R, max_occluded_per_object=O)
    return fr.ObjectChunk(np.array(rows, np.int32), count, caps, stack(rows))


def test_assemble_objects_puts_each_box_in_its_row():
    chunks = (chunk([2, 0, 2, 2], 2), chunk([1, 4, 1, 1], 2))
    got = fr.assemble_objects(chunks, 6)
    for i in (0, 1, 2, 4):
        for name in OccludedObject._fields:
            np.testing.assert_array_equal(getattr(got, name)[i], getattr(OBJECTS[i], name))
    for i in (3, 5):  # rows of no chunk: all masked zeros
        assert not got.mask[i].any() and not got.points[i].any() and got.n_overflow[i] == 0


def samples(rows, index, key):
    out = fr.sample_objects(stack(rows), BOXES[list(rows)], np.ones(len(rows), bool), key,
                            num_points=P, occluded_fraction=FRACTION, index=np.array(index),
                            ray_slots=R)
    return jax.tree_util.tree_map(np.asarray, out)


def inside_box(points, box) -> np.ndarray:
    x, y, z, l, w, h, yaw = box.astype(np.float64)
    d = points.astype(np.float64) - (x, y, z)
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    eps = 1e-5
    return ((np.abs(u) <= l / 2 + eps) & (np.abs(v) <= w / 2 + eps)
            & (np.abs(d[:, 2]) <= h / 2 + eps))


def test_sample_objects_keys_are_the_box_numbers():
    """Object i samples with ``fold_in(split(frame key)[1], index[i])`` whatever else is in the
    call: the same box gives the same samples at another row beside other boxes, each mode is
    the sampler of its documented mask, and box_fill is the occ sample with each occluded point
    moved into the box."""
    key = fr.frame_key(3, "000005")
    a = samples([0, 1, 2, 3], [0, 1, 2, 3], key)
    b = samples([2, 5, 1, 1], [2, 5, 1, 1], key)
    for mode in fr.SAMPLE_MODES:
        for name in (f"points_{mode}", f"mask_{mode}"):
            np.testing.assert_array_equal(b[name][0], a[name][2], err_msg=name)
            np.testing.assert_array_equal(b[name][2], a[name][1], err_msg=name)
    # the documented key and masks: sample_masked of each mode's mask with the object's key
    k_objects = jax.random.split(key)[1]
    modes, args = [], []
    for i in range(4):
        obj = OBJECTS[i]
        measured = obj.mask & (obj.source == 0)
        for mode, mask, frac in (
            ("raw", measured, 0.0),
            ("occ", obj.mask, FRACTION),
            ("occ_self", measured | (obj.mask & (obj.source == SOURCE_SELF)), FRACTION),
            ("occ_obstacle", measured | (obj.mask & (obj.source == SOURCE_OBSTACLE)), FRACTION),
        ):
            modes.append((i, mode))
            args.append((jax.random.fold_in(k_objects, i), obj.points, mask, np.float32(frac)))
    keys, points, masks, fracs = (np.stack(v) if j else jax.numpy.stack(v)
                                  for j, v in enumerate(zip(*args, strict=True)))
    want_p, want_m = jax.jit(jax.vmap(lambda k, p, m, f: sample_masked(k, p, m, P, f)))(
        keys, points, masks, fracs)
    for (row, mode), wp, wm in zip(modes, np.asarray(want_p), np.asarray(want_m), strict=True):
        np.testing.assert_array_equal(a[f"points_{mode}"][row], wp, mode)
        np.testing.assert_array_equal(a[f"mask_{mode}"][row], wm, mode)
    for row, i in enumerate([0, 1, 2, 3]):
        occ, fill = a["points_occ"][row], a["points_box_fill"][row]
        is_occ = (occ[:, 3] == 1) & a["mask_occ"][row]
        np.testing.assert_array_equal(fill[~is_occ], occ[~is_occ])
        np.testing.assert_array_equal(fill[:, 3], occ[:, 3])
        assert inside_box(fill[is_occ, :3], BOXES[i]).all()
        np.testing.assert_array_equal(a["mask_box_fill"][row], a["mask_occ"][row])
    # the same object under another box number: another sample
    c = samples([0, 1, 2, 3], [4, 1, 2, 3], key)
    assert not np.array_equal(c["points_occ"][0], a["points_occ"][0])


# ----------------------------------------------------------------------------- process_frame


def hand_frame(m: int, fid: str = "000005") -> Frame:
    """A frame of m labelled cars (and a DontCare) with an identity calibration."""
    calib = Calib(P2=np.eye(3, 4), R0_rect=np.eye(3),
                  Tr_velo_to_cam=np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0.0]]))
    labels = [ObjectLabel("Car", 0.0, i % 4, 0.0, (0, 0, 10, 10), (1.5, 1.8, 4.0),
                          (1.0 - i, 1.7, 5.0 + 3 * i), 0.1 * i) for i in range(m)]
    labels.insert(1, ObjectLabel("DontCare", -1, -1, -10, (0, 0, 1, 1), (-1, -1, -1),
                                 (-1000, -1000, -1000), -10))
    return Frame(fid, np.zeros((10, 4), np.float32), calib, tuple(labels))


@pytest.mark.parametrize("layout", ["box order", "other rows"])
def test_process_frame_samples_each_box_with_its_own_number(monkeypatch, layout):
    """However the object stage splits the boxes into chunks (here by hand: in box order, or
    each box at another row beside other boxes), every box gets the sample of its own box
    number, and the counts and boxes come back in label order."""
    chunks = {"box order": [chunk([0, 1, 2, 3], 4)],
              "other rows": [chunk([3, 0, 3, 3], 2), chunk([2, 1, 2, 2], 2)]}[layout]
    settings = fr.FrameSettings(num_points=P, occluded_fraction=FRACTION, seed=3)
    seen = {}

    def fake_occlude_frame(points, boxes, settings_, key):
        seen["key"], seen["boxes"] = key, np.asarray(boxes)
        return fr.FrameOcclusion(None, tuple(chunks), None, None, len(boxes), None)

    monkeypatch.setattr(fr, "occlude_frame", fake_occlude_frame)
    out = fr.process_frame(hand_frame(4), settings)
    assert "key" in seen, "process_frame no longer goes through occlude_frame"
    key = fr.frame_key(3, "000005")
    np.testing.assert_array_equal(jax.random.key_data(seen["key"]), jax.random.key_data(key))
    np.testing.assert_array_equal(out["box"], seen["boxes"])
    assert out["index"].tolist() == [0, 1, 2, 3] and out["occluded"].tolist() == [0, 1, 2, 3]
    # the samples of each box's own number (box_fill draws inside each box as the frame has it)
    want = fr.sample_objects(stack([0, 1, 2, 3]), out["box"], np.ones(4, bool), key,
                             num_points=P, occluded_fraction=FRACTION, index=np.arange(4),
                             ray_slots=R)
    for mode in fr.SAMPLE_MODES:
        np.testing.assert_array_equal(out[f"points_{mode}"], np.asarray(want[f"points_{mode}"]))
        np.testing.assert_array_equal(out[f"mask_{mode}"], np.asarray(want[f"mask_{mode}"]))
    for name, field in (("n_points", "n_measured"), ("n_obstacle", "n_obstacle"),
                        ("n_self", "n_self"), ("overflow", "n_overflow")):
        assert out[name].tolist() == [int(getattr(OBJECTS[i], field)) for i in range(4)], name
