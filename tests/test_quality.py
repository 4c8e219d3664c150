"""The occlusion-quality metrics on hand-made points and on tiny hand-built scenes whose answer is
known: an object hidden behind a wall, once solid (every point in its box is in it) and once a
thin slab (a tenth of its box)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from occjax.bench import quality as q
from occjax.ground import PlaneGround
from occjax.synthetic import SceneConfig, SensorConfig, write_frame_data
from occjax.synthetic import layout as ly
from occjax.synthetic import primitives as pr
from occjax.synthetic import render as rd
from occjax.synthetic import shapes as sh
from occjax.synthetic import terrain as tr


def test_recall_counts_points_within_one_step():
    hidden = np.array([[10.0, 0, 0], [10, 1, 0], [10, 2, 0], [10, 3, 0]])
    added = np.array([[10.2, 0, 0], [10, 1.31, 0], [10, 3, 0.3]])
    # 0.2 away: close; 0.31: not; nothing near (10, 2, 0); exactly one step away: close
    assert q.hidden_recall_count(hidden, added, 0.3) == 2
    assert q.hidden_recall_count(hidden, added, 0.32) == 3
    assert q.hidden_recall_count(hidden, np.zeros((0, 3)), 0.3) == 0
    assert q.hidden_recall_count(np.zeros((0, 3)), added, 0.3) == 0


def test_precision_and_chance_of_an_l_shaped_solid():
    # box 2 x 2 x 2 at the origin; solid = the box minus its top-front quarter (x > 0, z > 0)
    lower = pr.poly(pr.box_planes((0, 0, -0.5), (2, 2, 1)))
    back = pr.poly(pr.box_planes((-0.5, 0, 0.5), (1, 2, 1)))

    def inside(p):
        return pr.inside(pr.POLY, lower, p) | pr.inside(pr.POLY, back, p)

    added = np.array([[0.5, 0, 0.5], [-0.5, 0, 0.5], [0.5, 0, -0.5], [0.9, 0.9, 0.9]])
    assert q.solid_precision_count(added, inside) == 2
    box = np.array([0.0, 0, 0, 2, 2, 2, 0.3])  # turned: the test points rotate with it
    rot = ly.rot_z(0.3)
    lower_t = pr.transform(pr.POLY, lower, rot, np.zeros(3))
    back_t = pr.transform(pr.POLY, back, rot, np.zeros(3))

    def inside_t(p):
        return pr.inside(pr.POLY, lower_t, p) | pr.inside(pr.POLY, back_t, p)

    chance = q.chance_precision(box, inside_t, np.random.default_rng(0), samples=20000)
    assert chance == pytest.approx(0.75, abs=0.015)


# the true (flat) ground of the scenes as an occjax.ground model
FLAT = PlaneGround(coef=jnp.array([0.0, 0.0, -1.73], jnp.float32), num_inliers=jnp.array(0))


def _exact_sensor() -> SceneConfig:
    """No noise, no dropout, every return detected."""
    sensor = SensorConfig(
        range_noise_std=0.0, dropout=0.0, detect_albedo_ref=1e-12, reflectance_noise_std=0.0
    )
    return dataclasses.replace(SceneConfig(), sensor=sensor)


def _flat_terrain() -> np.ndarray:
    return tr.pack(
        tr.Terrain(
            z0=-1.73,
            gx=0.0,
            gy=0.0,
            heading=0.0,
            offset=0.0,
            curvature=0.0,
            half_width=12.0,
            sidewalk_left=3.0,
            sidewalk_right=3.0,
            curb_left=0.0,
            curb_right=0.0,
            curb_ramp=0.05,
            camber=0.0,
            verge_slope=0.0,
            verge_max=0.0,
            undulations=np.zeros((3, 4)),
            albedo_road=0.3,
            albedo_sidewalk=0.3,
            albedo_verge=0.3,
        )
    )


def _scene(root, fid, solid: bool):
    """A 2 m deep, 2 m wide, 1.5 m tall object at 11..13 m ahead, most of it hidden behind a 3 m
    wall at 8.1 m (so that the 0.3 m steps from the wall land mid-slab, 10 steps on); the object
    is either solid or a 0.2 m slab at its front plus a thin post at its back (so that its box
    stays 2 m deep)."""
    ground = -1.73
    if solid:
        parts = [sh.box((0, 0, 0.75), (2, 2, 1.5), 0.5)]
    else:
        parts = [
            sh.box((0.9, 0, 0.75), (0.2, 2, 1.5), 0.5),
            sh.box((-0.95, 0.95, 0.75), (0.1, 0.1, 1.5), 0.5),
        ]
    obj = ly.Placed(
        sh.make_shape("Misc", "test", parts), np.pi, np.array([12.0, 0.0, ground]), "test"
    )
    wall = ly.Placed(
        sh.wall(2.0, 0.3, 3.0, 0.4, dropout=0.0), np.pi / 2, np.array([8.1, -0.5, ground]), "wall"
    )
    data = rd.render_placed(
        np.random.default_rng(0), _exact_sensor(), _flat_terrain(), [obj], [wall]
    )
    write_frame_data(root, fid, data)
    return data


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("quality")
    return root, _scene(root, "000000", True), _scene(root, "000001", False)


def test_scene_is_as_built(scenes):
    root, solid, slab = scenes
    for data in (solid, slab):
        gt = data.groundtruth
        assert len(data.labels) == 1 and data.labels[0].type == "Misc"
        np.testing.assert_allclose(
            gt["object_box"][0], [12, 0, -1.73 + 0.75, 2, 2, 1.5, np.pi], atol=1e-9
        )
        assert 0.6 < gt["object_hidden_fraction"][0] < 0.9  # the wall hides y < 0.5 of y in [-1, 1]
        assert len(gt["hidden_points"]) > 100
        assert np.all(gt["hidden_points"][:, 1] < 0.5 * 13 / 8 + 1e-6)  # in the wall's shadow


def test_solid_object_answer(scenes):
    root, _, _ = scenes
    (row,) = q.evaluate_frame(root, "000000", ground=FLAT)
    # every hidden point is on a scan ray through the wall, whose occluded points step through
    # the object: the first step inside is within s of it (unless the label's 1 cm rounding moves
    # the face past a step); every point in the box is in the solid
    assert row.n_hidden > 100
    assert row.n_hidden_close / row.n_hidden > 0.97
    assert row.n_added_inside / row.n_added > 0.98
    assert row.chance == pytest.approx(1.0, abs=0.01)
    assert row.n_obstacle > 0 and row.n_self > 0


def test_slab_object_answer(scenes):
    root, _, _ = scenes
    (row,) = q.evaluate_frame(root, "000001", ground=FLAT)
    # the hidden surface is the slab's front face: still reached by the first in-box step
    assert row.n_hidden > 100 and row.n_hidden_close / row.n_hidden > 0.97
    # a ray through the wall steps through the 2 m deep box at 0.3 m, ~6.7 steps, exactly one of
    # them (the 11th from the wall) in the 0.2 m slab: obstacle precision ~ 1 / 6.7 = 15 %; the
    # steps behind the slab's own face start 0.3 m in, past the slab: self precision 0
    assert 0.12 < row.n_obstacle_inside / row.n_obstacle < 0.18
    assert row.n_self > 0 and row.n_self_inside == 0
    # the solid's volume share of the box: (0.2 * 2 * 1.5 + 0.1 * 0.1 * 1.5) / 6 = 10.25 %
    assert row.chance == pytest.approx(0.615 / 6.0, abs=0.015)
    rep = q.report([row])
    assert rep["overall"]["objects"] == 1
    assert rep["by_class"]["Misc"]["precision"] == pytest.approx(row.n_added_inside / row.n_added)
    assert rep["by_occlusion"][str(row.occluded)]["objects"] == 1
