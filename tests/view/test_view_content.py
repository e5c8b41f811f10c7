"""What the viewer shows (`nerfrpn_jax.view.content`) and its geometry helpers, against
independent numpy: voxel centres, box poses by quaternion rotation, camera axes."""

import json

import numpy as np
import pytest
import view_helpers as vh
from hypothesis import given, settings
from hypothesis import strategies as st

from nerfrpn_jax.boxes import box_corners
from nerfrpn_jax.view import content, scene


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    return vh.make_scene(tmp_path_factory.mktemp("view_content"))


def test_points_are_the_voxel_centres_above_the_alpha_floor(paths):
    c = content.load_content(paths["features"], min_alpha=0.05)
    with np.load(paths["features"]) as f:
        grid = f["rgbsigma"]
    ijk = np.argwhere(grid[..., 3] > 0.05)
    assert len(c.points_world) == len(ijk) == len(c.alpha) == len(c.colours)
    # metres: bbox_min + (i + 0.5) * 0.1
    expected = np.asarray(vh.BBOX_MIN) + (ijk + 0.5) * 0.1
    np.testing.assert_allclose(np.sort(c.points_world, axis=0), np.sort(expected, axis=0), atol=1e-5)
    blue = c.colours[np.isclose(c.alpha, 0.3)]
    assert len(blue) == 8 and (blue == np.round(np.array([0.2, 0.3, 0.9]) * 255)).all()
    assert c.gt is None and c.proposals is None and c.cameras is None


def test_subsample_is_seeded_and_bounded(paths):
    a = content.load_content(paths["features"], max_points=100, seed=3)
    b = content.load_content(paths["features"], max_points=100, seed=3)
    assert len(a.points_world) == 100
    np.testing.assert_array_equal(a.points_world, b.points_world)


def test_ground_truth_in_metres_with_categories(paths):
    c = content.load_content(paths["features"], gt=True)
    np.testing.assert_allclose(c.gt.boxes_voxel, vh.GT_VOXEL)
    world = vh.GT_VOXEL.astype(np.float64).copy()
    world[:, :3] = np.asarray(vh.BBOX_MIN) + world[:, :3] * 0.1
    world[:, 3:6] *= 0.1
    np.testing.assert_allclose(c.gt.boxes_world, world, atol=1e-9)
    assert c.gt.categories == vh.CATEGORIES and c.gt.scores is None


def test_gt_outside_a_dataset_is_a_clear_error(paths, tmp_path):
    lonely = tmp_path / "lonely.npz"
    lonely.write_bytes(paths["features"].read_bytes())
    with pytest.raises(ValueError, match=r"--gt: no ground truth.*ROOT/obb/NAME.npy"):
        content.load_content(lonely, gt=True)


def test_proposals_sorted_by_score_and_capped(paths, tmp_path):
    record = json.loads(paths["proposals"].read_text())
    record["proposals"] = record["proposals"][::-1]  # worst first on disk
    record["proposals"][0]["category"] = "cabinet"
    path = tmp_path / "proposals.json"
    path.write_text(json.dumps(record))
    p = content.load_content(paths["features"], proposals=path).proposals
    np.testing.assert_allclose(p.scores, vh.PROPOSAL_SCORES)
    np.testing.assert_allclose(p.boxes_voxel, vh.PROPOSALS_VOXEL, atol=1e-6)
    assert p.categories == ["", "cabinet"]
    one = content.load_content(paths["features"], proposals=path, max_proposals=1).proposals
    assert len(one) == 1 and one.scores[0] == pytest.approx(0.9)


def test_proposals_of_another_grid_are_refused(paths, tmp_path):
    record = json.loads(paths["proposals"].read_text())
    record["frame"]["resolution"] = [48, 40, 20]
    path = tmp_path / "proposals.json"
    path.write_text(json.dumps(record))
    with pytest.raises(ValueError, match="detected on another grid"):
        content.load_content(paths["features"], proposals=path)
    record["frame"]["resolution"] = list(vh.SHAPE)
    record["proposals"][1]["voxel"] = [1, 2, 3]
    path.write_text(json.dumps(record))
    with pytest.raises(ValueError, match=r"proposals\[1\]: voxel must be 7 finite numbers"):
        content.load_content(paths["features"], proposals=path)
    with pytest.raises(ValueError, match="not both"):
        content.load_content(paths["features"], proposals=path, checkpoint="shipped")


def test_run_cameras_in_opencv_axes(paths):
    cams = content.read_run_cameras(paths["run"])
    assert len(cams) == 2 and cams.held_out.tolist() == [False, True] and cams.names == ["a.png", "b.png"]
    # The run's camera looks along +y (OpenGL -z = (0, 1, 0)); OpenCV +z is forward, +y down.
    np.testing.assert_allclose(cams.c2w[0, :3, 2], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(cams.c2w[0, :3, 1], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(cams.c2w[0, :3, 3], [0, -2.5, 0.6])
    assert cams.fov_y[0] == pytest.approx(2 * np.arctan(24 / 40))
    assert cams.aspect == pytest.approx(64 / 48)


def test_run_without_cameras_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a `nerfrpn nerf fit` run folder"):
        content.read_run_cameras(tmp_path)


def _rotate(q, v):
    """Rotates (..., 3) vectors by unit quaternion q = (w, x, y, z): v + 2 w (u x v) + 2 u x (u x v)."""
    w, u = q[0], np.asarray(q[1:])
    t = 2 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


@settings(max_examples=40, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(0, 3), st.floats(0.1, 4), st.floats(0.1, 4),
       st.floats(0.1, 4), st.floats(-np.pi, np.pi))
def test_box_pose_reproduces_the_box_corners(x, y, z, w, l, h, theta):
    """viser draws a box of `dimensions` (w, l, h), turned by `yaw_quaternion`, at the centre:
    its corners must be those of `nerfrpn_jax.boxes.box_corners`."""
    box = np.array([x, y, z, w, l, h, theta])
    q = scene.yaw_quaternion(theta)
    signs = np.array([[sx, sy, sz] for sz in (-1, 1) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    local = 0.5 * signs * np.array([w, l, h])
    drawn = np.array([_rotate(q, p) for p in local]) + box[:3]
    expected = np.asarray(box_corners(box[None]), np.float64)[0]
    np.testing.assert_allclose(np.sort(drawn, axis=0), np.sort(expected, axis=0), atol=1e-9)
    edges = scene.box_edges(box[None])
    assert edges.shape == (12, 2, 3)
    lengths = np.sort(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=-1))
    np.testing.assert_allclose(lengths, np.sort(np.repeat([w, l, h], 4)), rtol=1e-5, atol=1e-5)


def test_score_colours_best_red_worst_yellow():
    rgb = scene.score_colours([0.9, 0.5, 0.1])
    assert rgb[0].tolist() == [255, 0, 0] and rgb[2].tolist() == [255, 255, 0]
    assert 0 < rgb[1, 1] < 255 and rgb[1, 2] == 0
    assert scene.score_colours([0.4, 0.4]).tolist() == [[255, 0, 0]] * 2
    assert scene.score_colours([]).shape == (0, 3)


def test_box_text_has_the_numbers(paths):
    c = content.load_content(paths["features"], gt=True, proposals=paths["proposals"])
    best = scene.best_iou(c.proposals, 0, c.gt)
    assert best[1] == 0 and 0.5 < best[0] < 1.0
    text = scene.box_text("proposal", 0, c.proposals, best, "ground truth")
    assert "score 0.9" in text and "centre (m): -0.550, -0.400, 0.300" in text
    assert "yaw: 5.7 deg" in text and f"best 3D IoU with ground truth: {best[0]:.3f} (#0)" in text
    assert scene.best_iou(c.proposals, 0, None) is None
