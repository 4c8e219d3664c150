"""The occlusion statistics of ``bench realism``: geometry and distances against hand-computed
cases and SciPy's implementations."""

import numpy as np
import pytest
from scipy import stats

from occjax.bench import occlusion_realism as occ
from occjax.data import classes


def test_ray_box_position_hand_computed_with_yaw():
    # box centred 10 m ahead, l 4 (box x), w 2, h 2; a point 10.5 m ahead on the sensor's x axis
    point = np.array([[10.5, 0.0, 0.0]])
    # yaw 0: the ray crosses the box's length, entering at x = 8, leaving at x = 12
    depth, height = occ.ray_box_position(point, np.array([10, 0, 0, 4, 2, 2, 0.0]))
    assert depth[0] == pytest.approx((10.5 - 8) / 4)
    assert height[0] == pytest.approx(0.5)
    # yaw 90 deg: it crosses the width, x = 9 .. 11
    depth, _ = occ.ray_box_position(point, np.array([10, 0, 0, 4, 2, 2, np.pi / 2]))
    assert depth[0] == pytest.approx((10.5 - 9) / 2)


def test_ray_box_position_slanted_ray():
    # a point below the centre: the ray from the origin enters the x = 9 face and leaves the
    # x = 11 face (both within the box's height), so the depth share is (10.5 - 9) / 2 in x
    depth, height = occ.ray_box_position(np.array([[10.5, 0.0, -0.5]]),
                                         np.array([10, 0, 0, 2, 2, 2, 0.0]))
    assert depth[0] == pytest.approx(0.75)
    assert height[0] == pytest.approx(0.25)
    # a ray that enters through the top face: the box is low, the point at its far bottom corner
    box = np.array([10, 0, -1.0, 2, 2, 0.2, 0.0])  # z -1.1 .. -0.9, x 9 .. 11
    p = np.array([[10.99, 0.0, -1.099]])
    depth, _ = occ.ray_box_position(p, box)
    t_in = 0.9 / 1.099 * np.linalg.norm(p)  # the top plane z = -0.9 along the ray
    t_out = np.linalg.norm(p) * 11 / 10.99  # the x = 11 face
    assert depth[0] == pytest.approx((np.linalg.norm(p) - t_in) / (t_out - t_in), abs=1e-6)


def test_ks_and_wasserstein_match_scipy():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=37), rng.normal(0.4, 1.3, size=51)
    assert occ.ks_statistic(a, b) == pytest.approx(stats.ks_2samp(a, b).statistic)
    assert occ.wasserstein_1(a, b) == pytest.approx(stats.wasserstein_distance(a, b))
    # hand-computed: {0, 1} against {0.5}: CDFs differ by 1/2 everywhere on [0, 1]
    assert occ.ks_statistic([0, 1], [0.5]) == pytest.approx(0.5)
    assert occ.wasserstein_1([0, 1], [0.5]) == pytest.approx(0.5)
    assert np.isnan(occ.ks_statistic([], [1.0]))


def _obj(cls, d, n_meas, n_obs, n_self, depth=0.5):
    return occ.ObjectOcclusion(cls, "0", d, n_meas, n_obs, n_self, depth, 0.5, depth, 0.5, 0.5)


def test_cells_judge_only_with_enough_real_objects_and_flag_mismatch():
    syn = [_obj("Car", 10 + i % 5, 100, 0, 100) for i in range(30)]
    real = [_obj("Car", 10 + i % 5, 100, 0, 100) for i in range(occ.MIN_JUDGED)]
    real += [_obj("Tram", 30, 50, 0, 300, depth=0.9)]
    syn += [_obj("Tram", 30, 50, 0, 300, depth=0.3) for _ in range(20)]
    rep = occ.compare_occlusion(syn, real)
    car = rep["classes"]["Car"]["0-20"]["quantities"]
    assert car["self_fraction"]["judged"] and car["self_fraction"]["matches"]
    assert car["self_fraction"]["ks"] == 0.0
    tram = rep["classes"]["Tram"]["20-40"]["quantities"]["self_depth"]
    assert not tram["judged"] and tram["matches"] is None  # 1 real tram: not judged
    assert tram["real_median"] == pytest.approx(0.9)
    # a shifted real distribution fails its tolerance
    real_far = [_obj("Car", 10, 100, 0, 300) for _ in range(occ.MIN_JUDGED)]
    cell = occ.compare_cell(syn[:30], real_far)["quantities"]["self_fraction"]
    assert cell["judged"] and cell["matches"] is False and cell["ks"] == 1.0
    assert "Car 0-20 obstacle_depth" not in rep["failing"]


def test_dataset_constants_have_one_home():
    from occjax import sweep_summary
    from occjax.bench import realism
    from occjax.synthetic import settings as scene_settings

    assert sum(classes.PAPER_TEST_SHARES.values()) == pytest.approx(1.0)
    assert dict(scene_settings.PAPER_CLASS_SHARES) is not classes.PAPER_TEST_SHARES
    assert dict(scene_settings.PAPER_CLASS_SHARES) == classes.PAPER_TEST_SHARES
    assert sweep_summary.PAPER_TEST_SHARES is classes.PAPER_TEST_SHARES
    assert realism.REFERENCE_SIZE_MEANS["kitti"] is classes.KITTI_SIZE_MEANS
    for c, h, w, l in classes.KITTI_SIZE_STATS:
        assert classes.KITTI_SIZE_MEANS[c] == (l[0], w[0], h[0])
        assert np.allclose(classes.KITTI_SIZE_MEANS[c], classes.FRUSTUM_SIZE_MEANS[c], atol=0.1)


def test_obstacle_height_above_ground_respects_the_clearance(kitti_root):
    """On a real frame: obstacle-occluded points never lie below the fitted ground raised by the
    clearance (so the per-object medians do not either), the clearance removes the road-level
    ones, and an object with no obstacle-occluded point has NaN."""
    import dataclasses

    base = occ.default_settings()
    rows = {}
    for clearance in (0.0, 0.15):
        settings = dataclasses.replace(
            base, occlusion=dataclasses.replace(base.occlusion, ground_clearance=clearance))
        rows[clearance] = occ.object_occlusion(kitti_root, ["000010"], settings=settings)
    assert len(rows[0.0]) == len(rows[0.15]) >= 5
    for clearance, objs in rows.items():
        heights = np.array([r.obstacle_above_ground for r in objs])
        has = np.array([r.n_obstacle > 0 for r in objs])
        assert has.sum() >= 2, clearance
        assert np.all(np.isnan(heights[~has])) and np.all(np.isfinite(heights[has]))
        assert np.all(heights[has] >= clearance - 1e-3), (clearance, heights)
    for a, b in zip(rows[0.0], rows[0.15], strict=True):
        assert a.n_measured == b.n_measured and b.n_obstacle <= a.n_obstacle
        assert b.n_self <= a.n_self
    removed = [a.n_obstacle - b.n_obstacle for a, b in zip(rows[0.0], rows[0.15], strict=True)]
    assert sum(removed) > 0
