"""The threshold baseline on synthetic solids: recovery, yaw, room structure, known weaknesses.

Grids are rasterised by `detect_helpers.rasterise`, an independent point-in-box test (4^3
samples per voxel, in the box's own frame), not by the detector's code.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detect_helpers import iou_matrix, rasterise, room
from nerfrpn_jax.detect.baseline import (
    ThresholdConfig,
    min_area_rectangle,
    structure_mask,
    threshold_detect,
)

# Well separated yawed solids in a 64 x 64 x 32 grid (voxels), w != l so yaw is defined mod pi.
SOLIDS = np.array([
    [16.0, 16.0, 8.0, 14.0, 7.0, 10.0, 0.3],
    [46.0, 18.0, 6.0, 10.0, 5.0, 8.0, -0.9],
    [20.0, 46.0, 12.0, 12.0, 8.0, 16.0, 1.2],
    [46.0, 46.0, 5.0, 9.0, 6.0, 6.0, 0.0],
], np.float32)


def best_iou(pred, gt):
    return iou_matrix(pred, gt).max(axis=0)


def yaw_error_mod_pi(a, b):
    d = (a - b) % np.pi
    return np.minimum(d, np.pi - d)


def test_recovers_yawed_solids():
    alpha = rasterise(SOLIDS, (64, 64, 32))
    result = threshold_detect(alpha, ThresholdConfig(remove_structure=False))
    assert len(result.boxes) == len(SOLIDS)
    ious = best_iou(result.boxes, SOLIDS)
    assert ious.min() > 0.7, ious
    match = iou_matrix(result.boxes, SOLIDS).argmax(axis=0)
    # canonical output: w >= l and theta in [-pi/2, pi/2); the GT has w > l, so yaw is the
    # same modulo pi (a box and its 180-degree turn are one box).
    assert np.all(result.boxes[:, 3] >= result.boxes[:, 4])
    assert np.all((result.boxes[:, 6] >= -np.pi / 2) & (result.boxes[:, 6] < np.pi / 2))
    errors = yaw_error_mod_pi(result.boxes[match, 6], SOLIDS[:, 6])
    assert np.degrees(errors).max() < 4.0, np.degrees(errors)
    # scores are masses: descending, and here in the order of the solids' volumes
    assert np.all(np.diff(result.scores) <= 0)
    volumes = np.prod(SOLIDS[:, 3:6], axis=1)
    assert np.all(np.diff(volumes[np.argsort(match)]) < 0)
    np.testing.assert_allclose(result.scores.sum(), alpha[alpha > 0.3].sum(), rtol=1e-5)


@pytest.mark.parametrize("ceiling", [True, False])
def test_room_structure_is_removed(ceiling):
    solids = SOLIDS.copy()
    solids[:, 2] = 2.0 + solids[:, 5] / 2  # standing on the floor
    solids[3, :2] = (59.0, 56.0)  # touching the +x wall and the baseboard
    shell = room(ceiling=ceiling)
    alpha = np.maximum(shell, rasterise(solids, shell.shape))
    mask, floor_top = structure_mask(alpha > 0.3, ThresholdConfig())
    assert floor_top == 2
    assert mask[:, :, :2].all()
    assert mask[:2, 35, 5].all() and not mask[:2, 25, 15].any()  # wall yes, window hole no voxels
    result = threshold_detect(alpha)
    ious = best_iou(result.boxes, solids)
    assert ious.min() > 0.7, ious


def test_without_structure_removal_the_room_swallows_everything():
    solids = SOLIDS.copy()
    solids[:, 2] = 2.0 + solids[:, 5] / 2
    alpha = np.maximum(room(), rasterise(solids, (64, 64, 32)))
    result = threshold_detect(alpha, ThresholdConfig(remove_structure=False, split_radius=0))
    assert len(result.boxes) == 0  # one component covering the room, dropped as too large


def test_touching_objects_merge_and_opening_splits_a_thin_bridge():
    a = [20.0, 32.0, 8.0, 12.0, 10.0, 10.0, 0.0]
    b = [44.0, 32.0, 8.0, 12.0, 10.0, 10.0, 0.0]
    bridge = [32.0, 32.5, 8.5, 14.0, 1.0, 1.0, 0.0]  # a bar of single voxels between them
    gts = np.array([a, b], np.float32)
    alpha = rasterise(np.array([a, b, bridge], np.float32), (64, 64, 24))
    merged = threshold_detect(alpha, ThresholdConfig(remove_structure=False))
    assert len(merged.boxes) == 1  # the known weakness
    assert best_iou(merged.boxes, gts).max() < 0.6
    split = threshold_detect(alpha, ThresholdConfig(remove_structure=False, opening_radius=1))
    assert len(split.boxes) == 2
    assert best_iou(split.boxes, gts).min() > 0.7


def test_tiny_components_are_dropped():
    alpha = rasterise(SOLIDS[:1], (64, 64, 32))
    alpha[60, 60, 30] = alpha[2, 60, 3] = 1.0  # floaters
    result = threshold_detect(alpha, ThresholdConfig(remove_structure=False))
    assert len(result.boxes) == 1
    assert result.labels.max() == 1 and result.labels[60, 60, 30] == 0
    assert result.score_map().shape == (64, 64)


def test_empty_grid_gives_no_boxes():
    result = threshold_detect(np.zeros((8, 8, 8), np.float32))
    assert result.boxes.shape == (0, 7) and result.scores.shape == (0,)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 25))
def test_min_area_rectangle_encloses_and_beats_every_angle(seed, n):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 2)) * rng.uniform(0.5, 5.0, size=2)
    centre, size, theta = min_area_rectangle(pts)
    c, s = np.cos(theta), np.sin(theta)
    local = (pts - centre) @ np.array([[c, -s], [s, c]])
    assert np.all(np.abs(local) <= size / 2 + 1e-6)
    assert 0.0 <= theta < np.pi / 2
    # no rectangle at a sampled angle is smaller (brute force, 0.25-degree steps)
    angles = np.radians(np.arange(0.0, 90.0, 0.25))
    ca, sa = np.cos(angles)[:, None], np.sin(angles)[:, None]
    u, v = pts[None, :, 0] * ca + pts[None, :, 1] * sa, -pts[None, :, 0] * sa + pts[None, :, 1] * ca
    brute = (np.ptp(u, axis=1) * np.ptp(v, axis=1)).min()
    assert size[0] * size[1] <= brute * (1 + 1e-9) + 1e-9


def test_min_area_rectangle_degenerate_inputs():
    centre, size, theta = min_area_rectangle(np.array([[1.0, 2.0]]))
    np.testing.assert_allclose(centre, [1.0, 2.0])
    np.testing.assert_allclose(size, [0.0, 0.0])
    line = np.stack([np.arange(5.0), 2 * np.arange(5.0)], axis=1)
    centre, size, theta = min_area_rectangle(line)
    np.testing.assert_allclose(centre, [2.0, 4.0], atol=1e-9)
    assert min(size) < 1e-6 and max(size) == pytest.approx(np.hypot(4, 8))


@pytest.mark.parametrize("kwargs", [{"alpha_threshold": 1.0}, {"min_voxels": 0}, {"opening_radius": -1},
                                    {"wall_fraction": 0.0}, {"pad_voxels": -1.0}])
def test_bad_config(kwargs):
    with pytest.raises(ValueError, match="ThresholdConfig"):
        ThresholdConfig(**kwargs)


@pytest.mark.parametrize("alpha", [np.zeros((4, 4)), np.full((4, 4, 4), np.nan)])
def test_bad_grid(alpha):
    with pytest.raises(ValueError, match="threshold_detect"):
        threshold_detect(alpha)
