import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.boxes import convention as cv
from tests.boxes.oracles import bev_corners64


def _boxes(seed=0, n=50):
    rng = np.random.default_rng(seed)
    return np.concatenate(
        [rng.uniform(-5, 5, (n, 3)), rng.uniform(0.1, 4, (n, 3)), rng.uniform(-7, 7, (n, 1))], 1
    ).astype(np.float32)


def test_bev_corners_ccw_and_match_oracle():
    boxes = _boxes()
    got = np.asarray(cv.box_corners_bev(boxes))
    for box, corners in zip(boxes, got):
        np.testing.assert_allclose(corners, bev_corners64(box), atol=1e-5)
        x, y = corners[:, 0], corners[:, 1]
        signed_area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
        np.testing.assert_allclose(signed_area, box[3] * box[4], rtol=1e-4)  # CCW: positive


def test_w_side_along_yaw_direction():
    box = np.array([1.0, 2.0, 3.0, 4.0, 2.0, 1.0, np.pi / 6], np.float32)
    c = np.asarray(cv.box_corners_bev(box))
    w_edge = c[1] - c[0]
    np.testing.assert_allclose(w_edge / np.linalg.norm(w_edge), [np.cos(np.pi / 6), np.sin(np.pi / 6)], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(w_edge), 4.0, rtol=1e-6)


def test_corners_3d_bottom_then_top():
    box = np.array([0, 0, 5, 2, 2, 4, 0.3], np.float32)
    c = np.asarray(cv.box_corners(box))
    assert c.shape == (8, 3)
    np.testing.assert_allclose(c[:4, 2], 3.0)
    np.testing.assert_allclose(c[4:, 2], 7.0)
    np.testing.assert_allclose(c[:4, :2], c[4:, :2])


def test_axis_aligned_hull_is_corner_extent():
    boxes = _boxes(1)
    hull = np.asarray(cv.axis_aligned_hull(boxes))
    corners = np.asarray(cv.box_corners(boxes))
    np.testing.assert_allclose(hull[:, :3], corners.min(1), atol=1e-5)
    np.testing.assert_allclose(hull[:, 3:], corners.max(1), atol=1e-5)
    back = np.asarray(cv.aabb_to_boxes(hull))
    np.testing.assert_allclose(np.asarray(cv.axis_aligned_hull(back)), hull, atol=1e-5)


def test_canonical_form_same_box():
    boxes = _boxes(2)
    canon = np.asarray(cv.canonicalize_boxes(boxes))
    assert (canon[:, 3] >= canon[:, 4]).all()
    assert (canon[:, 6] >= -np.pi / 2).all() and (canon[:, 6] < np.pi / 2).all()
    for a, b in zip(boxes, canon):  # same corner set
        ca, cb = bev_corners64(a), bev_corners64(b)
        d = np.linalg.norm(ca[:, None] - cb[None], axis=-1)
        assert d.min(1).max() < 1e-4


def test_wrap_angle_range():
    t = np.linspace(-20, 20, 1001)
    w = np.asarray(cv.wrap_angle(t))
    assert (w >= -np.pi / 2).all() and (w < np.pi / 2).all()
    np.testing.assert_allclose(np.sin(2 * w), np.sin(2 * t), atol=1e-5)
    w2 = np.asarray(cv.wrap_angle(t, 2 * np.pi, -np.pi))
    np.testing.assert_allclose(np.cos(w2), np.cos(t), atol=1e-5)


def test_grid_frame_round_trip():
    frame = cv.GridFrame((-1.0, -2.0, 0.0), (3.0, 2.0, 2.5), (160, 160, 100))
    np.testing.assert_allclose(frame.voxel_size, [0.025, 0.025, 0.025])
    boxes_m = np.array([[1.0, 0.0, 1.0, 0.5, 0.3, 0.8, 0.4]], np.float32)
    vox = np.asarray(frame.world_to_voxel_boxes(boxes_m))
    np.testing.assert_allclose(vox[0, :3], [80, 80, 40], rtol=1e-5)
    np.testing.assert_allclose(vox[0, 3:6], [20, 12, 32], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(frame.voxel_to_world_boxes(vox)), boxes_m, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(frame.world_to_voxel_points(np.array([-1.0, -2.0, 0.0])), 0.0, atol=1e-6)


def test_grid_frame_rejects_bad_specs():
    with pytest.raises(ValueError, match="bbox_min < bbox_max"):
        cv.GridFrame((0, 0, 0), (1, 0, 1), (4, 4, 4))
    with pytest.raises(ValueError, match="resolution"):
        cv.GridFrame((0, 0, 0), (1, 1, 1), (4, 0, 4))
    with pytest.raises(ValueError, match="3 entries"):
        cv.GridFrame((0, 0), (1, 1), (4, 4))
    anisotropic = cv.GridFrame((0, 0, 0), (1, 2, 1), (10, 10, 10))
    with pytest.raises(ValueError, match="voxel sizes differ"):
        anisotropic.world_to_voxel_boxes(np.zeros((1, 7)))


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((3, 6)), r"expected shape \(\.\.\., 7\)"),
        (np.array([[0, 0, 0, 1, 1, 1, 0], [0, np.nan, 0, 1, 1, 1, 0]]), "non-finite value in box 1"),
        (np.array([[0, 0, 0, 1, 1, 1, 0], [0, 0, 0, 1, 1, 1, 0], [0, 0, 0, 1, -1, 1, 0]]), "negative size.*box 2"),
        (np.array([[0, 0, 0, 1, 1, 1, np.inf]]), "non-finite value in box 0"),
    ],
)
def test_validate_boxes_errors(bad, match):
    with pytest.raises(ValueError, match=match):
        cv.validate_boxes(bad)


def test_numpy_in_numpy_out_jax_in_jax_out():
    import jax
    import jax.numpy as jnp

    boxes64 = _boxes(3).astype(np.float64)
    fns = [cv.box_corners, cv.box_corners_bev, cv.axis_aligned_hull, cv.canonicalize_boxes, cv.box_volume,
           cv.bev_hull_extent]
    for fn in fns:
        host = fn(boxes64)
        dev = fn(jnp.asarray(boxes64, jnp.float32))
        assert isinstance(host, np.ndarray) and host.dtype == np.float64
        assert isinstance(dev, jax.Array)
        np.testing.assert_allclose(host, np.asarray(dev), rtol=1e-5, atol=1e-4)
    jitted = jax.jit(cv.axis_aligned_hull)(jnp.asarray(boxes64, jnp.float32))
    np.testing.assert_allclose(np.asarray(jitted), cv.axis_aligned_hull(boxes64), atol=1e-4)


def test_yaw_from_axis_hand_worked():
    from nerfrpn_jax.boxes import yaw_from_axis

    theta = np.radians([0.0, 10.0, -10.0, 44.0, 46.0, 90.0, 100.0, -135.0])
    expected = np.radians([0.0, 10.0, 10.0, 44.0, 44.0, 0.0, 10.0, 45.0])
    np.testing.assert_allclose(yaw_from_axis(theta), expected, atol=1e-12)
    np.testing.assert_allclose(np.asarray(yaw_from_axis(jnp.asarray(theta, jnp.float32))), expected, atol=1e-6)
