"""Padding scenes into batches: shapes, masks, buckets and box capacity."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nerfrpn_jax.boxes import GridFrame
from nerfrpn_jax.data.batching import pad_batch, padded_shape
from nerfrpn_jax.data.layout import LabelledGrid


def item(rng, shape, n_boxes, name=""):
    grid = rng.uniform(0.1, 1.0, (*shape, 4)).astype(np.float32)  # never zero, so padding is visible
    boxes = np.concatenate([rng.uniform(1, 4, (n_boxes, 6)), rng.uniform(-1, 1, (n_boxes, 1))], 1).astype(np.float32)
    return (grid, boxes, name) if name else (grid, boxes)


def test_shapes_masks_and_contents():
    rng = np.random.default_rng(0)
    items = [item(rng, (10, 40, 7), 3, "a"), item(rng, (33, 2, 5), 0, "b"), item(rng, (1, 1, 1), 1, "c")]
    batch = pad_batch(items)
    assert batch.grid.shape == (3, 64, 64, 32, 4) and batch.grid.dtype == np.float32
    assert batch.mask.shape == (3, 64, 64, 32) and batch.mask.dtype == bool
    assert batch.boxes.shape == (3, 3, 7) and batch.box_mask.shape == (3, 3)
    assert batch.names == ("a", "b", "c") and len(batch) == 3
    np.testing.assert_array_equal(batch.sizes, [[10, 40, 7], [33, 2, 5], [1, 1, 1]])
    for i, (grid, boxes, _) in enumerate(items):
        w, l, h = grid.shape[:3]
        np.testing.assert_array_equal(batch.grid[i, :w, :l, :h], grid)
        assert batch.mask[i].sum() == w * l * h and batch.mask[i, :w, :l, :h].all()
        assert (batch.grid[i][~batch.mask[i]] == 0).all()
        np.testing.assert_array_equal(batch.boxes[i, : len(boxes)], boxes)
        assert batch.box_mask[i].tolist() == [True] * len(boxes) + [False] * (3 - len(boxes))
        assert (batch.boxes[i, len(boxes) :] == 0).all()
    assert set(batch.arrays()) == {"grid", "mask", "boxes", "box_mask", "sizes"}


def test_scene_objects_and_options():
    rng = np.random.default_rng(1)
    grid, boxes = item(rng, (20, 12, 8), 2)
    frame = GridFrame((0, 0, 0), (2.0, 1.2, 0.8), (20, 12, 8))
    scene = LabelledGrid("s", grid[..., :3], grid[..., 3], boxes, frame, "alpha")
    batch = pad_batch([scene], multiple=8, max_boxes=5, square_xy=True)
    assert batch.grid.shape == (1, 24, 24, 8, 4) and batch.boxes.shape == (1, 5, 7)
    np.testing.assert_array_equal(batch.grid[0, :20, :12, :8], grid)
    assert batch.names == ("s",)
    with pytest.raises(ValueError, match=r"item 0 \(s\) has 2 boxes, more than max_boxes=1"):
        pad_batch([scene], max_boxes=1)
    # No boxes anywhere still gives a capacity of 1 (a fixed non-empty shape).
    assert pad_batch([(grid, np.zeros((0, 7)))]).boxes.shape == (1, 1, 7)


def test_buckets():
    buckets = [(160, 160, 96), (64, 64, 64), (128, 96, 64), (96, 128, 64)]
    assert padded_shape([(60, 30, 20)], buckets=buckets) == (64, 64, 64)
    assert padded_shape([(60, 30, 20), (100, 10, 10)], buckets=buckets) == (128, 96, 64)
    assert padded_shape([(60, 100, 20)], buckets=buckets) == (96, 128, 64)
    assert padded_shape([(60, 100, 20)], buckets=buckets, square_xy=True) == (160, 160, 96)
    with pytest.raises(ValueError, match=r"no bucket fits a grid of shape \(161, 10, 10\)"):
        padded_shape([(161, 10, 10)], buckets=buckets)
    rng = np.random.default_rng(2)
    batch = pad_batch([item(rng, (60, 30, 20), 1), item(rng, (10, 64, 64), 1)], buckets=buckets)
    assert batch.grid.shape == (2, 64, 64, 64, 4)


def test_bad_items():
    rng = np.random.default_rng(3)
    grid, boxes = item(rng, (4, 4, 4), 1)
    with pytest.raises(ValueError, match="empty batch"):
        pad_batch([])
    with pytest.raises(ValueError, match=r"item 1: grid must be \(W, L, H, 4\)"):
        pad_batch([(grid, boxes), (grid[..., :3], boxes)])
    with pytest.raises(ValueError, match=r"item 0 \(x\): boxes: expected shape \(\.\.\., 7\)"):
        pad_batch([(grid, boxes[:, :6], "x")])
    with pytest.raises(ValueError, match="negative size"):
        pad_batch([(grid, -boxes)])
    with pytest.raises(ValueError, match="LabelledGrid or a"):
        pad_batch([grid])
    with pytest.raises(ValueError, match="multiple"):
        pad_batch([(grid, boxes)], multiple=0)


@settings(max_examples=40, deadline=None)
@given(
    shapes=st.lists(st.tuples(*[st.integers(1, 70)] * 3), min_size=1, max_size=4),
    multiple=st.sampled_from([1, 8, 16, 32]),
    square=st.booleans(),
)
def test_padded_shape_is_smallest_fitting_multiple(shapes, multiple, square):
    out = np.array(padded_shape(shapes, multiple=multiple, square_xy=square))
    need = np.max(shapes, axis=0)
    assert (out >= need).all() and (out % multiple == 0).all()
    assert (out[2] - need[2]) < multiple
    if square:
        assert out[0] == out[1] and out[0] - need[:2].max() < multiple
    else:
        assert (out[:2] - need[:2] < multiple).all()
