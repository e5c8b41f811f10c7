"""Flip test-time augmentation: the views are the mirrored scenes, boxes come back exactly, and
the fused result does not depend on which way the scene was mirrored."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.data import augment
from nerfrpn_jax.data.batching import pad_batch
from nerfrpn_jax.data.synth.scene import generate_scene
from nerfrpn_jax.models import tta
from nerfrpn_jax.train.trained_model import load_model
from tests.boxes import oracles


def _padded(grid, shape):
    batch = pad_batch([(grid, np.zeros((0, 7), np.float32))], buckets=[shape])
    return batch.grid, batch.mask


def test_views_are_the_mirrored_scenes_padded_after_them():
    rng = np.random.default_rng(0)
    grid = rng.uniform(size=(20, 13, 9, 4)).astype(np.float32)
    padded, mask = _padded(grid, (32, 32, 16))
    sizes = jnp.asarray([[19.6, 13.0, 9.0]], jnp.float32)  # a resampled extent: not whole voxels
    views, view_masks, view_sizes = jax.device_get(tta.flip_views(padded, mask, sizes))
    assert views.shape == (4, 32, 32, 16, 4)
    for v, (fx, fy) in enumerate(tta.FLIP_VIEWS):
        expected = grid[::-1] if fx else grid
        expected = expected[:, ::-1] if fy else expected
        want, want_mask = _padded(np.ascontiguousarray(expected), (32, 32, 16))
        np.testing.assert_array_equal(views[v], want[0])
        np.testing.assert_array_equal(view_masks[v], want_mask[0])
        np.testing.assert_allclose(view_sizes[v], [20.0 if fx else 19.6, 13.0, 9.0], rtol=1e-6)


def test_unflip_inverts_the_augmentation_mirrors():
    rng = np.random.default_rng(1)
    boxes = oracles.random_boxes(rng, 12, extent=18).astype(np.float32)
    grid = np.zeros((20, 13, 9, 1), np.float32)
    per_view = []
    for fx, fy in tta.FLIP_VIEWS:
        g, b = grid, boxes
        if fx:
            g, b = augment.flip_x(g, b, np.ones(12, bool))
        if fy:
            g, b = augment.flip_y(g, b, np.ones(12, bool))
        per_view.append(np.asarray(b))
    back = np.asarray(tta.unflip_boxes(jnp.asarray(np.stack(per_view)), jnp.asarray([20.0, 13.0, 9.0])))
    for v in range(4):
        assert oracles.same_physical_boxes(back[v], boxes, 1e-4), v
        assert np.all((back[v, :, 6] >= -np.pi / 2) & (back[v, :, 6] < np.pi / 2))


@pytest.fixture(scope="module")
def room():
    scene = generate_scene(9_100_007, 64, name="tta_room", corrupt="nerf")
    return scene.rgbsigma.astype(np.float32)


@pytest.mark.parametrize("stage", ["rpn", "refine"])
def test_fused_boxes_mirror_with_the_scene(room, stage):
    """The four views of a mirrored scene are the original's four views in another order, so
    fusing them gives the original's boxes mirrored (a wrong axis, sign or offset in the views
    or in mapping the boxes back would break this)."""
    model = load_model()
    fn = jax.jit(lambda g, m, s: tta.tta_detections(model.detector, model.variables, g, m, s, stage, 0.3)[0])
    shape = tuple(-(-n // 32) * 32 for n in room.shape[:3])
    n = np.asarray(room.shape[:3], np.float32)
    results = []
    for grid in (room, room[::-1]):
        padded, mask = _padded(np.ascontiguousarray(grid), shape)
        dets = jax.device_get(fn(padded, mask, jnp.asarray(n)[None]))
        keep = dets["valid"][0]
        results.append((dets["boxes"][0][keep], dets["scores"][0][keep], dets["num_fused"][0][keep]))
    (boxes, scores, counts), (m_boxes, m_scores, m_counts) = results
    assert len(boxes) > 5 and counts.max() > 1
    np.testing.assert_allclose(m_scores, scores, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(m_counts, counts)
    # Rows are compared in score order; boxes scored ~0 (1e-16: degenerate RoIs the second stage
    # rejects) tie, and ties may come in either order, so the comparison stops above them.
    ranked = scores > 1e-6
    assert ranked.sum() > 5 and np.array_equal(ranked, m_scores > 1e-6)
    mirrored_back = np.asarray(augment.flip_x(room, m_boxes, np.ones(len(m_boxes), bool))[1])
    assert oracles.same_physical_boxes(mirrored_back[ranked], boxes[ranked], 1e-3)
