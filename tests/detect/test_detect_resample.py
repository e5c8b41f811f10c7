"""Resampling to the trained voxel scale: plans, values, box maps, and one scene at two
resolutions giving the same world boxes."""

import numpy as np
import pytest

from detect_helpers import iou_matrix, rasterise
from nerfrpn_jax.boxes import GridFrame
from nerfrpn_jax.detect.baseline import ThresholdConfig, threshold_detect
from nerfrpn_jax.pipeline.resample import plan_resampling, resample_grid


def test_plan_scales_the_longest_side_isotropically():
    plan = plan_resampling((160, 120, 80), 64)
    assert plan.scale == pytest.approx(0.4)
    assert plan.output_shape == (64, 48, 32)
    np.testing.assert_allclose(plan.valid_size, [64, 48, 32])
    odd = plan_resampling((155, 101, 40), 64)
    assert odd.output_shape == tuple(int(np.ceil(n * 64 / 155 - 1e-6)) for n in (155, 101, 40))
    assert odd.output_shape[0] == 64
    assert plan_resampling((66, 40, 30), 64).identity  # within 5 %
    assert not plan_resampling((66, 40, 30), 64, tolerance=0.01).identity
    assert plan_resampling((160, 120, 80), None).identity  # no trained scale: never resampled
    assert plan_resampling((160, 120, 80), 64, scale=1.0).identity
    assert plan_resampling((10, 10, 10), 64, scale=2.0).output_shape == (20, 20, 20)


@pytest.mark.parametrize("kwargs", [dict(input_shape=(0, 4, 4), trained_max_res=8),
                                    dict(input_shape=(4, 4), trained_max_res=8),
                                    dict(input_shape=(4, 4, 4), trained_max_res=0),
                                    dict(input_shape=(4, 4, 4), trained_max_res=8, scale=-1.0)])
def test_bad_plans(kwargs):
    with pytest.raises(ValueError, match="plan_resampling"):
        plan_resampling(**kwargs)


def test_block_edges_and_mass():
    """A block [10, 30) x [5, 25) x [5, 15) at s = 0.4: its half-value faces land at 4, 12 /
    2, 10 / 2, 6 and the mass scales by s^3."""
    grid = np.zeros((40, 30, 20, 2), np.float32)
    grid[10:30, 5:25, 5:15] = 1.0
    plan = plan_resampling(grid.shape[:3], 16)
    out = np.asarray(resample_grid(grid, plan))
    assert out.shape == (16, 12, 8, 2)
    np.testing.assert_allclose(out[..., 0], out[..., 1])
    assert out[5:11, 3:9, 3:5, 0].min() > 0.999 and out[..., 0].max() <= 1.0 + 1e-6
    profile = out[:, 6, 4, 0]
    assert profile[:3].max() == 0 and profile[13:].max() == 0
    np.testing.assert_allclose(profile[3] + profile[4], 1.0, atol=1e-5)  # symmetric about the face at 4
    np.testing.assert_allclose(out[..., 0].sum(), grid[..., 0].sum() * 0.4**3, rtol=1e-4)


def test_outside_the_grid_is_empty():
    """A full grid loses mass only through its faces, where it blends with empty space."""
    grid = np.ones((10, 10, 10, 1), np.float32)
    out = np.asarray(resample_grid(grid, plan_resampling(grid.shape[:3], None, scale=0.5)))[..., 0]
    assert out[1:-1, 1:-1, 1:-1].min() > 0.999
    assert 0.5 < out[0, 2, 2] < 0.999


def test_upsampling_keeps_values():
    grid = np.random.default_rng(0).random((6, 5, 4, 4)).astype(np.float32)
    plan = plan_resampling(grid.shape[:3], None, scale=3.0)
    out = np.asarray(resample_grid(grid, plan))
    # the centre of every third output voxel is the centre of an input voxel
    np.testing.assert_allclose(out[1::3, 1::3, 1::3][1:-1, 1:-1, 1:-1], grid[1:-1, 1:-1, 1:-1], atol=1e-5)


def test_boxes_map_back_to_input_voxels_and_keep_theta():
    plan = plan_resampling((160, 120, 80), 64)  # s = 0.4
    resampled = np.array([[32.0, 24.0, 8.0, 12.0, 4.0, 6.4, 0.7],
                          [4.0, 2.0, 1.2, 0.8, 0.4, 0.4, -1.2]], np.float32)
    boxes = plan.boxes_to_input(resampled)
    np.testing.assert_allclose(boxes[:, :6], [[80.0, 60.0, 20.0, 30.0, 10.0, 16.0],
                                              [10.0, 5.0, 3.0, 2.0, 1.0, 1.0]], rtol=1e-6)
    np.testing.assert_array_equal(boxes[:, 6], resampled[:, 6])
    # the same world boxes: the resampled grid's voxels are 1 / 0.4 input voxels on the same box
    frame = GridFrame((-2.0, -1.5, 0.0), (2.0, 1.5, 2.0), (160, 120, 80))
    resampled_frame = GridFrame((-2.0, -1.5, 0.0), (2.0, 1.5, 2.0), (64, 48, 32))
    np.testing.assert_allclose(frame.voxel_to_world_boxes(boxes),
                               resampled_frame.voxel_to_world_boxes(resampled), atol=1e-5)


def test_one_scene_at_two_resolutions_gives_the_same_world_boxes():
    """The same world solids rasterised at 128 and at 64 voxels: the threshold baseline on the
    64 grid, on the 128 grid, and on the 128 grid resampled to the 64 scale (boxes mapped
    back) finds the same world boxes within one coarse voxel (0.1 m)."""
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([6.4, 4.8, 2.4])  # metres
    solids_m = np.array([[1.6, 1.4, 0.5, 1.4, 0.7, 1.0, 0.3],
                         [4.5, 3.2, 0.6, 1.2, 0.8, 1.2, -0.8],
                         [4.6, 1.2, 0.4, 0.9, 0.5, 0.8, 0.0]], np.float32)
    fine = GridFrame(tuple(lo), tuple(hi), (128, 96, 48))
    coarse = GridFrame(tuple(lo), tuple(hi), (64, 48, 24))
    alpha_fine = rasterise(np.asarray(fine.world_to_voxel_boxes(solids_m)), fine.resolution)
    alpha_coarse = rasterise(np.asarray(coarse.world_to_voxel_boxes(solids_m)), coarse.resolution)
    config = ThresholdConfig(remove_structure=False, min_voxels=5)

    plan = plan_resampling(fine.resolution, 64)
    assert plan.output_shape == coarse.resolution
    resampled = np.asarray(resample_grid(alpha_fine[..., None], plan))[..., 0]
    via_resampling = plan.boxes_to_input(threshold_detect(resampled, config).boxes)

    worlds = [np.asarray(coarse.voxel_to_world_boxes(threshold_detect(alpha_coarse, config).boxes)),
              np.asarray(fine.voxel_to_world_boxes(threshold_detect(alpha_fine, config).boxes)),
              np.asarray(fine.voxel_to_world_boxes(via_resampling))]
    coarse_voxel = 0.1  # metres
    for world in worlds:  # each run finds every solid
        assert len(world) == len(solids_m)
        assert iou_matrix(world, solids_m).max(axis=0).min() > 0.6
    # the resampled fine grid gives the native coarse run's world boxes within one coarse voxel,
    # and so does the fine run itself
    for other in worlds[1:]:
        pairs = iou_matrix(worlds[0], other).argmax(axis=1)
        np.testing.assert_allclose(worlds[0][:, :6], other[pairs, :6], atol=coarse_voxel)
