"""Synthetic KITTI scenes: ray casting against hand-computed and brute-force references, the ground,
the files through the KITTI loader, determinism and resuming, boxes against the hit points,
occlusion levels against an independent visibility cast, and statistics next to real KITTI."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from occjax.data import build_index, labels_to_boxes, load_frame, points_in_boxes
from occjax.data.classes import CLASSES_7
from occjax.data.kitti import KittiFormatError
from occjax.synthetic import (
    CLUTTER_ID,
    GROUND_ID,
    SceneConfig,
    dataset_statistics,
    generate_dataset,
    load_groundtruth,
    occlusion_level,
    read_manifest,
    render_frame,
)
from occjax.synthetic import labels as lb
from occjax.synthetic import layout as ly
from occjax.synthetic import objects as ob
from occjax.synthetic import primitives as pr
from occjax.synthetic import raycast as rc
from occjax.synthetic import settings as st
from occjax.synthetic import terrain as tr

SEED = 7
NUM_FRAMES = 8


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return generate_dataset(
        tmp_path_factory.mktemp("syn") / "kitti", NUM_FRAMES, SEED, progress=False, workers=1
    )


# ---------------------------------------------------------------------------------- ray casting


def _dirs(*vs):
    v = np.array(vs, float)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_box_hand_computed():
    row = pr.poly(pr.box_planes((5, 0, 0), (2, 2, 2)))
    t = pr.intersect(
        pr.POLY, row, _dirs((1, 0, 0), (5, 1, 0), (0, 1, 0), (-1, 0, 0), (4, 0.999, 0))
    )
    # along +x: enters the face x=4; towards the corner edge (4..6, 1): enters x=4 at y=0.8
    assert t[0] == pytest.approx(4.0)
    assert t[1] == pytest.approx(np.hypot(4, 0.8))
    assert np.isinf(t[2]) and np.isinf(t[3])
    assert t[4] == pytest.approx(np.hypot(4, 0.999))
    # the corner cut off by x + y <= 5.5, seen from (8, 3, 0) along (-1, -1, 0): the ray passes the
    # corner (6, 1) (cut away) and enters the cut face at s = 2.75 steps: (5.25, 0.25, 0)
    planes = np.vstack([pr.box_planes((5, 0, 0), (2, 2, 2)), [[1, 1, 0, 5.5]]])
    cut = pr.poly(planes)
    t = pr.intersect(pr.POLY, cut, _dirs((-1, -1, 0)), origin=(8, 3, 0))
    assert t[0] == pytest.approx(2.75 * np.sqrt(2))
    n = pr.normals(pr.POLY, cut, np.array([[5.25, 0.25, 0.0]]))
    np.testing.assert_allclose(n[0], [1 / np.sqrt(2), 1 / np.sqrt(2), 0], atol=1e-9)
    verts = pr.poly_vertices(cut)
    assert len(verts) == 10 and np.all(verts[:, 0] + verts[:, 1] <= 5.5 + 1e-9)


def test_cylinder_and_ellipsoid_hand_computed():
    vertical = pr.cylinder((10, 0, 0), (0, 0, 1), 1.0, 2.0)
    t = pr.intersect(pr.CYLINDER, vertical, _dirs((1, 0, 0), (10, 0, 3), (10, 0, 1.5), (0, 1, 0)))
    assert t[0] == pytest.approx(9.0)
    assert np.isinf(t[1])  # passes above the top cap (z = 2 at x = 10 would need z <= 2 inside)
    # towards (10, 0, 1.5): side x = 9 reached at z = 1.35 (inside |z| <= 2)
    assert t[2] == pytest.approx(np.linalg.norm([9, 0, 1.35]))
    assert np.isinf(t[3])
    below = pr.cylinder((0, 0, -5), (0, 0, 1), 2.0, 1.0)  # top cap at z = -4
    t = pr.intersect(pr.CYLINDER, below, _dirs((0, 0, -1), (1, 0, -4)))
    assert t[0] == pytest.approx(4.0)
    assert t[1] == pytest.approx(np.hypot(1, 4))  # cap point (1, 0, -4), radius 1 < 2
    n = pr.normals(pr.CYLINDER, below, np.array([[1.0, 0, -4]]))
    np.testing.assert_allclose(n[0], [0, 0, 1], atol=1e-9)
    sphere = pr.ellipsoid((0, 5, 0), (1, 1, 1))
    t = pr.intersect(pr.ELLIPSOID, sphere, _dirs((0, 1, 0), (1, 5, 0), (1.2, 5, 0)))
    assert t[0] == pytest.approx(4.0)
    # towards (1, 5, 0) the ray passes 5 / sqrt(26) < 1 from the centre: t = d.c - sqrt(1 - dist^2)
    assert t[1] == pytest.approx(25 / np.sqrt(26) - np.sqrt(1 - 25 / 26))
    assert np.isinf(t[2])  # passes 6 / sqrt(26.44) > 1 from the centre
    # ellipsoid with semi-axes 2 (along world y after a 90 deg turn), 1, 1 centred at (0, 5, 0)
    rot = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    ell = pr.ellipsoid((0, 5, 0), (2, 1, 1), rot)
    assert pr.intersect(pr.ELLIPSOID, ell, _dirs((0, 1, 0)))[0] == pytest.approx(3.0)
    np.testing.assert_allclose(pr.bounds(pr.ELLIPSOID, ell), [[-1, 3, -1], [1, 7, 1]], atol=1e-12)


def _brute_first_hit(kind, row, dirs, t_max=40.0, step=2e-3):
    """First t on a fine march where the point is inside the solid (independent of intersect)."""
    ts = np.arange(step, t_max, step)
    out = np.full(len(dirs), np.inf)
    for i, d in enumerate(dirs):
        inside = pr.inside(kind, row, ts[:, None] * d[None])
        if inside.any():
            out[i] = ts[np.argmax(inside)]
    return out


def test_intersections_match_brute_force_march():
    rng = np.random.default_rng(0)
    prims = [
        (
            pr.POLY,
            pr.transform(
                pr.POLY,
                pr.poly(pr.box_planes((0, 0, 0), (3, 1.5, 1))),
                ly.rot_z(0.7),
                (12, 3, 0.5),
            ),
        ),
        (pr.CYLINDER, pr.cylinder((10, -2, 0.3), (0.3, 1, 0.2), 0.6, 1.2)),
        (pr.ELLIPSOID, pr.ellipsoid((9, 1, -0.5), (1.5, 0.7, 0.4), ly.rot_z(-0.4))),
    ]
    for kind, row in prims:
        box = pr.bounds(kind, row)
        target = rng.uniform(box[0] - 0.3, box[1] + 0.3, (60, 3))
        dirs = target / np.linalg.norm(target, axis=1, keepdims=True)
        t = pr.intersect(kind, row, dirs)
        ref = _brute_first_hit(kind, row, dirs)
        assert (
            np.array_equal(np.isfinite(t), np.isfinite(ref))
            or np.sum(np.isfinite(t) != np.isfinite(ref)) <= 1
        )
        both = np.isfinite(t) & np.isfinite(ref)
        assert both.sum() > 10
        np.testing.assert_allclose(t[both], ref[both], atol=3e-3)
        # a hit point lies on the surface: just inside beyond it, outside before it
        p = dirs[both] * t[both][:, None]
        assert pr.inside(kind, row, p, margin=1e-6).all()


def test_scene_cast_equals_nearest_over_all_primitives():
    """The windowed z-buffer equals a plain nearest hit over every primitive, ray by ray."""
    grid = rc.make_ray_grid(np.linspace(-20, 2, 12), 2.0)
    kinds = np.array([pr.POLY, pr.CYLINDER, pr.ELLIPSOID, pr.POLY], np.int8)
    rows = np.stack(
        [
            pr.poly(pr.box_planes((6, 1, -1), (2, 2, 1.5))),
            pr.cylinder((9, 0, -1), (0, 0, 1), 0.5, 1.0),
            pr.ellipsoid((-7, -3, 0), (1, 2, 1)),
            pr.poly(pr.box_planes((0, 0, -2.2), (8, 8, 0.4))),  # around the z axis: every column
        ]
    )
    groups = np.array([0, 0, -2, 1])
    hits, alone = rc.cast_scene(grid, kinds, rows, groups)
    flat = grid.dirs.reshape(-1, 3)
    t_ref, idx_ref = rc.nearest_hit(kinds, rows, flat)
    np.testing.assert_allclose(hits.t.ravel(), t_ref)
    assert np.array_equal(hits.primitive.ravel(), np.where(np.isfinite(t_ref), idx_ref, -1))
    t0, _ = rc.nearest_hit(kinds[:2], rows[:2], flat)
    full = np.full(grid.dirs.shape[:2], np.inf)
    full[np.ix_(alone[0].rows, alone[0].cols)] = alone[0].t
    np.testing.assert_allclose(full.ravel(), t0)


def test_terrain_cast_against_march():
    cfg = SceneConfig()
    street = ly.sample_street(np.random.default_rng(3), cfg)
    grid = rc.make_ray_grid(cfg.sensor.elevations(), 3.0)
    t = tr.cast_terrain(street.terrain, grid, 80.0)
    assert tr.terrain_height(street.terrain, 0.0, 0.0) == pytest.approx(-cfg.sensor.height)
    rng = np.random.default_rng(1)
    rows = rng.integers(0, grid.dirs.shape[0], 40)
    cols = rng.integers(0, grid.dirs.shape[1], 40)
    ts = np.arange(0.01, 80.0, 0.01)
    for r, c in zip(rows, cols, strict=True):
        p = ts[:, None] * grid.dirs[r, c]
        below = p[:, 2] <= tr.terrain_height(street.terrain, p[:, 0], p[:, 1])
        ref = ts[np.argmax(below)] if below.any() else np.inf
        if np.isfinite(ref):
            assert t[r, c] == pytest.approx(ref, abs=0.012), (r, c)
        else:
            assert np.isinf(t[r, c])


def test_occlusion_level_thresholds():
    th = (0.1, 0.5, 0.9)
    assert [occlusion_level(h, 10, th) for h in (0.0, 0.099, 0.1, 0.49, 0.5, 0.89, 0.9, 1.0)] == [
        0,
        0,
        1,
        1,
        2,
        2,
        3,
        3,
    ]
    assert occlusion_level(0.0, 0, th) == 3


# -------------------------------------------------------------------------------- dataset files


def test_layout_manifest_and_loader_round_trip(root):
    for sub in ("velodyne", "label_2", "calib", "groundtruth"):
        assert len(list((root / "training" / sub).iterdir())) == NUM_FRAMES
    man = read_manifest(root)
    assert man["seed"] == SEED and man["num_frames"] == NUM_FRAMES
    assert SceneConfig.from_dict(man["config"]) == SceneConfig()
    train = (root / "ImageSets" / "train.txt").read_text().split()
    val = (root / "ImageSets" / "val.txt").read_text().split()
    assert sorted(train + val) == [f"{i:06d}" for i in range(NUM_FRAMES)] and not set(train) & set(
        val
    )
    index = build_index(root, progress=False)
    assert len(index.frame_ids) == NUM_FRAMES
    assert {o.type for o in index.objects} <= {
        "Car",
        "Van",
        "Truck",
        "Pedestrian",
        "Cyclist",
        "Tram",
        "Misc",
    }
    for fid in index.frame_ids:
        gt = load_groundtruth(root, fid)
        frame = load_frame(root, fid)
        recs = [o for o in index.objects if o.frame_id == fid]
        assert len(recs) == int(gt["object_labelled"].sum())
        assert np.array_equal(
            gt["object_labelled"], np.arange(len(gt["object_labelled"])) < len(recs)
        )
        # labels written with 2 decimals reproduce the true boxes to label precision
        boxes = labels_to_boxes(frame.labels, frame.calib)
        true = gt["object_box"][: len(recs)]
        np.testing.assert_allclose(boxes[:, :6], true[:, :6], atol=0.02)
        dyaw = (boxes[:, 6] - true[:, 6] + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(dyaw).max(initial=0) < 0.01
        assert [lab.occluded for lab in frame.labels] == gt["object_occlusion"][
            : len(recs)
        ].tolist()
        assert len(gt["point_object"]) == len(frame.points)
        np.testing.assert_allclose(frame.calib.P2, lb.KITTI_P2)


def test_every_label_field_is_kitti_like(root):
    for fid in ("000000", "000001"):
        frame = load_frame(root, fid)
        for lab in frame.labels:
            u0, v0, u1, v1 = lab.bbox
            assert 0 <= u0 <= u1 <= 1241 and 0 <= v0 <= v1 <= 374
            assert 0 <= lab.truncated <= 0.9 + 1e-9
            assert -np.pi <= lab.alpha <= np.pi and -np.pi <= lab.rotation_y <= np.pi
            x, _, z = lab.location
            expected = (lab.rotation_y - np.arctan2(x, z) + np.pi) % (2 * np.pi) - np.pi
            assert abs((lab.alpha - expected + np.pi) % (2 * np.pi) - np.pi) < 0.011
            assert z > 0  # in front of the camera


def test_deterministic_and_independent_of_frame_count(root, tmp_path):
    one = generate_dataset(tmp_path / "one", 1, SEED, progress=False, workers=1)
    for sub, name in (
        ("velodyne", "000000.bin"),
        ("label_2", "000000.txt"),
        ("calib", "000000.txt"),
    ):
        assert (one / "training" / sub / name).read_bytes() == (
            root / "training" / sub / name
        ).read_bytes()
    again = render_frame(SEED, 3, SceneConfig())
    assert np.array_equal(again.points, load_frame(root, "000003").points)
    other = render_frame(SEED + 1, 3, SceneConfig())
    assert len(other.points) != len(again.points) or not np.array_equal(other.points, again.points)


def test_resume_keeps_frames_and_refuses_other_settings(tmp_path):
    out = generate_dataset(tmp_path / "r", 2, SEED, progress=False, workers=1)
    kept = out / "training" / "velodyne" / "000000.bin"
    mtime = kept.stat().st_mtime_ns
    lost = out / "training" / "label_2" / "000001.txt"
    reference = lost.read_bytes()
    lost.unlink()  # frame 1 is now incomplete
    generate_dataset(out, 3, SEED, progress=False, workers=1)
    assert kept.stat().st_mtime_ns == mtime
    assert lost.read_bytes() == reference
    assert read_manifest(out)["num_frames"] == 3
    assert (out / "ImageSets" / "trainval.txt").read_text().split() == [
        "000000",
        "000001",
        "000002",
    ]
    with pytest.raises(KittiFormatError, match="seed"):
        generate_dataset(out, 3, SEED + 1, progress=False, workers=1)
    with pytest.raises(KittiFormatError, match="objects_in_view"):
        generate_dataset(
            out,
            3,
            SEED,
            config=dataclasses.replace(SceneConfig(), objects_in_view=(1, 2)),
            progress=False,
            workers=1,
        )
    json.loads((out / "synthetic_manifest.json").read_text())


def test_worker_processes_write_the_same_frames(root, tmp_path):
    out = generate_dataset(tmp_path / "mp", 3, SEED, progress=False, workers=2)
    for i in range(3):
        name = f"{i:06d}"
        assert (out / "training/velodyne" / f"{name}.bin").read_bytes() == (
            root / "training/velodyne" / f"{name}.bin"
        ).read_bytes()
        assert (out / "training/label_2" / f"{name}.txt").read_bytes() == (
            root / "training/label_2" / f"{name}.txt"
        ).read_bytes()


# -------------------------------------------------------------------------------- ground truth


def test_boxes_are_tight_and_contain_the_object_hits(root):
    checked = 0
    for i in range(NUM_FRAMES):
        fid = f"{i:06d}"
        gt = load_groundtruth(root, fid)
        frame = load_frame(root, fid)
        boxes = labels_to_boxes(frame.labels, frame.calib)
        if not len(boxes):
            continue
        inside = points_in_boxes(frame.points, boxes, margin=0.1)  # 5 sigma of the range noise
        for k in range(len(boxes)):
            hits = gt["point_object"] == k
            assert inside[k, hits].all(), (fid, k)
            checked += int(hits.sum())
            # the true box bounds every primitive of the object and touches each of its faces
            b = gt["object_box"][k]
            prims = gt.object_primitives(k)
            local = []
            for p in prims:
                moved = pr.transform(
                    int(gt["prim_kind"][p]),
                    gt["prim_params"][p],
                    ly.rot_z(-b[6]),
                    -ly.rot_z(-b[6]) @ b[:3],
                )
                local.append(pr.bounds(int(gt["prim_kind"][p]), moved))
            local = np.array(local)
            np.testing.assert_allclose(local[:, 0].min(0), -b[3:6] / 2, atol=1e-6)
            np.testing.assert_allclose(local[:, 1].max(0), b[3:6] / 2, atol=1e-6)
        # ground points lie on the true ground, object points on their object's surface
        g = gt["point_object"] == GROUND_ID
        gx, gy, gz = frame.points[g, :3].T
        dz = gz - gt.ground_height(gx, gy)
        # away from the curb faces (5 cm ramps: the 2 cm range noise moves points along them)
        _, lat = tr.road_coordinates(gt["terrain"], gx, gy)
        flat = np.abs(np.abs(lat) - tr.unpack(gt["terrain"]).half_width) > 0.15
        assert np.percentile(np.abs(dz[flat]), 99) < 0.03 and np.abs(np.median(dz)) < 0.01
        assert np.abs(dz).max() < 0.3
        obj_pts = gt["point_object"] >= 0
        assert set(np.unique(gt["point_object"])) <= set(range(len(gt["object_box"]))) | {
            GROUND_ID,
            CLUTTER_ID,
        }
        for k in np.unique(gt["point_object"][obj_pts])[:5]:
            sel = gt["point_object"] == k
            assert gt.inside_object(int(k), frame.points[sel], margin=0.1).all()
    assert checked > 1000


def _reference_visibility(gt, k, cfg):
    """Fine-ray visibility of object k against every primitive (no culling), dense ground march."""
    members = gt.object_primitives(k)
    kinds, params = gt["prim_kind"], gt["prim_params"]
    lo = np.min([pr.bounds(int(kinds[i]), params[i])[0] for i in members], 0)
    hi = np.max([pr.bounds(int(kinds[i]), params[i])[1] for i in members], 0)
    dirs = rc.interval_rays(rc.angular_interval(np.stack([lo, hi])), *cfg.visibility_rays)
    t_obj, _ = rc.nearest_hit(kinds[members], params[members], dirs)
    others = np.setdiff1d(np.arange(len(kinds)), members)
    t_oth, _ = rc.nearest_hit(kinds[others], params[others], dirs)
    alone = visible = 0
    for d, t1, t2 in zip(dirs, t_obj, t_oth, strict=True):
        if not np.isfinite(t1):
            continue
        s = np.linspace(0.0, t1, 400)[1:]
        p = s[:, None] * d
        if np.any(p[:, 2] < gt.ground_height(p[:, 0], p[:, 1]) - 0.02):
            continue
        alone += 1
        visible += t2 > t1
    return alone, visible


def test_occlusion_levels_agree_with_independent_visibility(root):
    cfg = SceneConfig()
    levels_seen = set()
    gt = load_groundtruth(root, "000000")
    frame = load_frame(root, "000000")
    n = len(frame.labels)
    assert n >= 3
    for k in range(n):
        alone, visible = _reference_visibility(gt, k, cfg)
        assert abs(alone - gt["object_fine_alone"][k]) <= max(2, 0.02 * alone), k
        assert abs(visible - gt["object_fine_visible"][k]) <= max(2, 0.02 * alone), k
        hidden = 1 - visible / alone
        lev = occlusion_level(hidden, alone, cfg.occlusion_thresholds)
        near_threshold = min(abs(hidden - t) for t in cfg.occlusion_thresholds) < 0.03
        assert near_threshold or lev == frame.labels[k].occluded, (
            k,
            hidden,
            frame.labels[k].occluded,
        )
        levels_seen.add(frame.labels[k].occluded)
    # the lidar agrees: a fully visible object keeps most of its beam hits
    for i in range(NUM_FRAMES):
        gt = load_groundtruth(root, f"{i:06d}")
        lab = gt["object_labelled"]
        zero = lab & (gt["object_occlusion"] == 0) & (gt["object_rays_alone"] >= 20)
        three = lab & (gt["object_occlusion"] == 3) & (gt["object_rays_alone"] >= 20)
        share = gt["object_rays_visible"] / np.maximum(gt["object_rays_alone"], 1)
        assert (share[zero] > 0.75).all()
        assert (share[three] < 0.35).all()


def test_hidden_points_are_hidden_by_something_else(root):
    gt = load_groundtruth(root, "000001")
    kinds, params = gt["prim_kind"], gt["prim_params"]
    total = 0
    for k in np.unique(gt["hidden_object"])[:4]:
        pts = gt.hidden_points(int(k)).astype(np.float64)
        if not len(pts):
            continue
        pts = pts[:: max(1, len(pts) // 50)]
        rng_ = np.linalg.norm(pts, axis=1)
        dirs = pts / rng_[:, None]
        members = gt.object_primitives(int(k))
        t_obj, _ = rc.nearest_hit(kinds[members], params[members], dirs)
        np.testing.assert_allclose(t_obj, rng_, atol=1e-3)  # on the object's own surface
        others = np.setdiff1d(np.arange(len(kinds)), members)
        t_oth, _ = rc.nearest_hit(kinds[others], params[others], dirs)
        assert (t_oth < rng_ + 1e-6).all()  # another shape is nearer
        assert gt.inside_object(int(k), pts, margin=1e-3).all()
        total += len(pts)
    assert total > 0


# ---------------------------------------------------------------------------------- statistics


def test_statistics_are_sensible(root):
    syn = dataset_statistics(root)
    cars = syn["classes"]["Car"]
    assert cars["count"] >= 30
    occ = np.array(cars["occlusion_share"])
    assert 0.25 <= occ[0] <= 0.75 and occ[1] + occ[2] >= 0.15 and occ[3] <= 0.25
    assert 20 <= cars["points_median"] <= 400
    assert cars["zero_points_share"] <= 0.15
    assert 7e4 <= syn["points_per_frame"] <= 1.4e5


def test_statistics_next_to_real_kitti(root, kitti_root):
    syn = dataset_statistics(root)
    real = dataset_statistics(kitti_root)
    print("\nsynthetic", json.dumps(syn["classes"].get("Car")))
    print("real KITTI sample", json.dumps(real["classes"].get("Car")))
    # the scans look like an HDL-64E's: about 1e5 points, range spread like the real ones
    assert 0.6 <= syn["points_per_frame"] / real["points_per_frame"] <= 1.2
    for q in ("10", "50"):
        assert 0.6 <= syn["range_percentiles"][q] / real["range_percentiles"][q] <= 1.5
    # cars at similar distances with similar point counts (within a factor of 2 at the median)
    s_car, r_car = syn["classes"]["Car"], real["classes"]["Car"]
    assert 0.5 <= s_car["points_median"] / r_car["points_median"] <= 2.0
    assert 0.6 <= s_car["distance_median"] / r_car["distance_median"] <= 1.5


def test_class_shares_are_configurable():
    shares = tuple((c, 1.0 if c == "Tram" else 0.0) for c, _ in SceneConfig().class_shares)
    cfg = dataclasses.replace(SceneConfig(), class_shares=shares, objects_in_view=(3, 3))
    data = render_frame(0, 0, cfg)
    assert data.labels and {lab.type for lab in data.labels} == {"Tram"}
    with pytest.raises(ValueError, match="class_shares"):
        SceneConfig(class_shares=(("Car", 1.0),))


def test_config_overrides_from_the_command_line():
    from occjax.synthetic.generate import config_with

    cfg = config_with(SceneConfig(), ["objects_in_view=[4, 10]", "sensor.azimuth_resolution=0.3"])
    assert cfg.objects_in_view == (4, 10) and cfg.sensor.azimuth_resolution == 0.3
    assert cfg == dataclasses.replace(
        SceneConfig(),
        objects_in_view=(4, 10),
        sensor=dataclasses.replace(SceneConfig().sensor, azimuth_resolution=0.3),
    )
    with pytest.raises(ValueError, match="unknown setting"):
        config_with(SceneConfig(), ["no_such=1"])
    with pytest.raises(ValueError, match="not JSON"):
        config_with(SceneConfig(), ["max_object_range=far"])


# ------------------------------------------------------------------ shapes, sizes and realism


def _built(cls, n, seed=0):
    from occjax.synthetic import shapes as sh

    rng = np.random.default_rng(seed)
    cfg = SceneConfig()
    out = []
    for _ in range(n):
        h, w, l = ob.sample_size(rng, cfg, cls)
        out.append(((l, w, h), sh.CLASS_BUILDERS[cls](rng, h, w, l)))
    return out


@pytest.mark.parametrize("cls", ["Car", "Van", "Truck", "Pedestrian", "Cyclist", "Tram"])
def test_sampled_box_sizes_match_kitti_means(cls):
    """Built shapes' tight boxes have KITTI's per-class mean size (l, w, h) within 5 %."""
    from occjax.bench.realism import REFERENCE_SIZE_MEANS

    built = _built(cls, 400)
    boxes = np.array([s.hi - s.lo for _, s in built])
    ref = np.array(REFERENCE_SIZE_MEANS["kitti"][cls])
    np.testing.assert_allclose(boxes.mean(0), ref, rtol=0.05)
    if cls in ("Car", "Van", "Truck", "Tram"):  # vehicles are built to the drawn size exactly
        np.testing.assert_allclose(boxes, np.array([t for t, _ in built]), atol=1e-9)


def test_misc_boxes_follow_their_variants():
    """Misc boxes lie in their variant's size ranges; the mixture mean is the variants' mean.

    (KITTI's Misc mean is matched by the *labelled* ones, which skew large: the realism bench.)
    """
    from occjax.synthetic import shapes as sh

    built = _built("Misc", 600)
    boxes = np.array([s.hi - s.lo for _, s in built])
    for (_, s), b in zip(built, boxes, strict=True):
        _, *ranges = sh.MISC_VARIANTS[s.subtype]
        for v, (lo, hi) in zip(b, ranges, strict=True):  # carts and pillars a little smaller
            assert 0.85 * lo - 1e-9 <= v <= hi + 1e-9, (s.subtype, b)
    p = np.array([v[0] for v in sh.MISC_VARIANTS.values()])
    mid = np.array([[np.mean(r) for r in v[1:]] for v in sh.MISC_VARIANTS.values()])
    np.testing.assert_allclose(boxes.mean(0), p @ mid / p.sum(), rtol=0.1)


def test_variants_follow_the_size_and_have_glass():
    from occjax.synthetic import shapes as sh

    rng = np.random.default_rng(1)
    assert {sh.van(rng, 1.8, 1.85, 4.6).subtype for _ in range(40)} <= {"mpv", "minibus", "panel"}
    assert "mpv" not in {sh.van(rng, 2.6, 2.0, 6.0).subtype for _ in range(40)}
    assert {sh.truck(rng, 3.8, 2.55, 16.0).subtype for _ in range(40)} <= {"semi", "tanker"}
    assert {sh.truck(rng, 3.0, 2.3, 6.5).subtype for _ in range(40)} <= {"box", "flatbed"}
    # windows: vans and truck cabs have glass parts, all of them above the wheels
    for shape, drop in (
        (sh.van(rng, 2.2, 1.9, 5.1), sh.VAN_GLASS_DROPOUT),
        (sh.truck(rng, 3.3, 2.5, 9.0), sh.TRUCK_GLASS_DROPOUT),
        (sh.car(rng, 1.5, 1.6, 3.9), sh.GLASS_DROPOUT),
    ):
        glass = np.flatnonzero(np.isclose(shape.dropout, drop))
        assert len(glass), shape.subtype
        lows = [pr.bounds(int(shape.kinds[i]), shape.rows[i])[0, 2] for i in glass]
        assert min(lows) > 0.3 * shape.hi[2]
    misc = {sh.misc(rng, 1.9, 1.5, 3.6).subtype for _ in range(200)}
    assert misc == set(sh.MISC_VARIANTS)


def test_cross_street_clears_the_clutter_and_the_curbs():
    cfg = dataclasses.replace(SceneConfig(), crossing_probability=1.0)
    street = ly.sample_street(np.random.default_rng(5), cfg)
    t = tr.unpack(street.terrain)
    assert t.crossing_half_width > 0
    gap = ly.crossing_gap(street)
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], float) / 2
    for p in ly.sample_clutter(np.random.default_rng(6), cfg, street):
        b = ly.placed_box(p)
        xy = b[:2] + (corners * b[3:5]) @ ly.rot_z(b[6])[:2, :2].T
        s_c, _ = tr.road_coordinates(street.terrain, xy[:, 0], xy[:, 1])
        if p.zone in ("facade", "hedge", "fence"):  # rows stop at the cross street
            assert s_c.max() <= gap[0] + 0.05 or s_c.min() >= gap[1] - 0.05, p.zone
        else:
            s_p, _ = tr.road_coordinates(street.terrain, *p.position[:2])
            assert not gap[0] < s_p < gap[1], p.zone
    # inside the cross street the ground has no curbs and no verge; far from it nothing changed
    level = tr.pack(
        t._replace(crossing_half_width=0.0, curb_left=0, curb_right=0, verge_slope=0, verge_max=0)
    )
    none = tr.pack(t._replace(crossing_half_width=0.0))
    rng = np.random.default_rng(7)
    lat = rng.uniform(-30, 30, 200)
    inside = tr.from_road(
        street.terrain, t.crossing_s + rng.uniform(-1, 1, 200) * (t.crossing_half_width - 0.06), lat
    )
    np.testing.assert_allclose(
        tr.terrain_height(street.terrain, *inside.T), tr.terrain_height(level, *inside.T), atol=1e-9
    )
    far = tr.from_road(street.terrain, t.crossing_s + t.crossing_half_width + 2.1, lat)
    np.testing.assert_allclose(
        tr.terrain_height(street.terrain, *far.T), tr.terrain_height(none, *far.T), atol=1e-9
    )
    # a 30-number parameter vector (made before crossings existed) reads as having none
    assert tr.unpack(street.terrain[:30]).crossing_half_width == 0.0


def test_crossing_vehicles_are_placed_across_the_road():
    shares = tuple((c, 1.0 if c == "Car" else 0.0) for c, _ in SceneConfig().class_shares)
    zones = tuple((c, (("cross", 1.0),) if c == "Car" else z) for c, z in st.CLASS_ZONES)
    cfg = dataclasses.replace(
        SceneConfig(),
        class_shares=shares,
        class_zones=zones,
        crossing_probability=1.0,
        objects_in_view=(6, 6),
        objects_out_of_view=(0, 0),
    )
    data = render_frame(0, 1, cfg)
    gt = data.groundtruth
    assert len(data.labels) >= 1
    t = tr.unpack(gt["terrain"])
    for b in gt["object_box"]:
        s, _ = tr.road_coordinates(gt["terrain"], b[0], b[1])
        assert abs(s - t.crossing_s) <= t.crossing_half_width
        rel = (b[6] - t.heading) % np.pi  # along the cross street
        assert abs(rel - np.pi / 2) < np.radians(12)


def test_labelled_objects_are_visible_enough_in_the_image(root):
    cfg = SceneConfig()
    seen = 0
    for i in range(NUM_FRAMES):
        fid = f"{i:06d}"
        gt = load_groundtruth(root, fid)
        frame = load_frame(root, fid)
        for k, lab in enumerate(frame.labels):
            u0, v0, u1, v1 = lab.bbox
            visible = (1 - gt["object_hidden_fraction"][k]) * (u1 - u0) * (v1 - v0)
            assert visible >= cfg.min_visible_area - 2.0  # bbox written with 2 decimals
            seen += 1
    assert seen > 30


def test_realism_bench_on_the_synthetic_and_real_frames(root, kitti_root, tmp_path, capsys):
    from occjax.bench import realism

    syn = realism.object_stats(root)
    assert len(syn) > 30 and {r.cls for r in syn} <= set(CLASSES_7)
    # the synthetic objects against themselves: no shift, no tail, sizes within the box
    rep = realism.compare(syn, syn)
    car = rep["classes"]["Car"]
    assert abs(car["size"]["l"]["shift"]) < 1e-9 and abs(car["tail"]) < 0.05
    assert all(0 <= r.z10 <= r.z90 <= 1 for r in syn if np.isfinite(r.z10))
    assert realism.percentile_in(np.array([0.0, 2.0, 5.0]), np.array([1.0, 2.0, 3.0])).tolist() == [
        0.0,
        0.5,
        1.0,
    ]
    fit = realism.density_fit(np.array([10.0, 20.0, 40.0]), np.array([400, 100, 25]))
    assert fit["b"] == pytest.approx(-2.0) and fit["a"] == pytest.approx(np.log10(4e4))
    assert (
        realism.main(
            [
                "--synthetic",
                str(root),
                "--kitti",
                str(kitti_root),
                "--plot",
                str(tmp_path),
                "--no-occlusion",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "box size" in out and "classifier fitted on synthetic" in out
    assert sorted(p.name for p in tmp_path.glob("*.png")) == [
        "realism_density.png",
        "realism_distance.png",
        "realism_shape.png",
        "realism_sizes.png",
    ]
    # (the occlusion statistics, slow, are tested in tests/test_realism.py)
    assert (
        realism.main(
            ["--synthetic", str(root), "--kitti", str(kitti_root), "--json", "--no-occlusion"]
        )
        == 0
    )
    rep = json.loads(capsys.readouterr().out)
    assert rep["real_objects"] == 65 and set(rep["transfer"]) == {"size", "knn"}
