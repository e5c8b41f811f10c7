"""Augmentation: boxes keep enclosing their objects, inverses, padding rows, jit traces.

The oracle scene holds solid yawed box-shaped objects, one per channel, whose occupancy (the
fraction of each voxel inside the box, from 4^3 sub-samples) is computed here in float64 from
the known boxes; after each transform the voxels above 0.5 are the object, and the
transformed boxes must enclose >= 95% of each object's voxels and be >= 95% filled by it.
"""

import functools
import math

import chex
import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nerfrpn_jax.boxes import box_corners
from nerfrpn_jax.data.batching import pad_batch
from nerfrpn_jax.data.augment import (
    augment_batch,
    augment_scene,
    flip_x,
    flip_y,
    rot90_z,
    rotate_scale,
    trilinear_resample,
)

SHAPE = (32, 32, 16)  # W, L, H
OBJECTS = np.array(
    [
        # x, y, z, w, l, h, theta (voxels, radians)
        [11.0, 12.0, 6.0, 11.0, 5.0, 7.0, 0.5],
        [21.5, 20.0, 8.5, 8.0, 6.0, 9.0, -1.1],
        [20.0, 9.5, 5.0, 8.0, 5.5, 6.0, 0.0],
    ]
)
# Two padding rows after the real boxes; their values must come back unchanged.
PADDING = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [5.0, 5.0, 5.0, 1.0, 1.0, 1.0, 9.0]])


def voxel_centres(shape):
    axes = [np.arange(n) + 0.5 for n in shape]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)  # (W, L, H, 3)


def inside_box(points, box, margin=0.0):
    """float64 point-in-box: (..., 3) voxel points, one (7,) box shrunk by ``margin``."""
    x, y, z, w, l, h, t = (float(v) for v in box)
    d = points - np.array([x, y, z])
    u = d[..., 0] * math.cos(t) + d[..., 1] * math.sin(t)
    v = -d[..., 0] * math.sin(t) + d[..., 1] * math.cos(t)
    return (
        (np.abs(u) <= w / 2 - margin) & (np.abs(v) <= l / 2 - margin) & (np.abs(d[..., 2]) <= h / 2 - margin)
    )


def object_grid(shape=SHAPE, objects=OBJECTS, samples=4):
    """(W, L, H, K) float32: channel k = fraction of each voxel inside box k."""
    centres = voxel_centres(shape)
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    grid = np.zeros((*shape, len(objects)))
    for dx in offsets:
        for dy in offsets:
            for dz in offsets:
                points = centres + np.array([dx, dy, dz])
                for k, box in enumerate(objects):
                    grid[..., k] += inside_box(points, box)
    return (grid / samples**3).astype(np.float32)


@pytest.fixture(scope="module")
def scene():
    grid = object_grid()
    boxes = np.concatenate([OBJECTS, PADDING]).astype(np.float32)
    box_mask = np.array([True] * len(OBJECTS) + [False] * len(PADDING))
    return grid, boxes, box_mask


def check_encloses(grid, boxes, min_fraction=0.95):
    """Every object channel lies >= min_fraction inside its box, and the box's interior
    (half a voxel in from each face, inside the grid) is >= min_fraction occupied."""
    grid, boxes = np.asarray(grid), np.asarray(boxes, np.float64)
    centres = voxel_centres(grid.shape[:3])
    for k in range(grid.shape[-1]):
        occupied = grid[..., k] > 0.5
        assert occupied.sum() > 50, f"object {k} vanished"
        enclosed = inside_box(centres[occupied], boxes[k]).mean()
        assert enclosed >= min_fraction, f"object {k}: {enclosed:.3f} of its voxels in box {boxes[k]}"
        interior = inside_box(centres, boxes[k], margin=0.5)
        filled = occupied[interior].mean()
        assert filled >= min_fraction, f"object {k}: box {boxes[k]} only {filled:.3f} filled"


def test_oracle_scene_is_consistent(scene):
    grid, boxes, _ = scene
    check_encloses(grid, boxes, min_fraction=1.0)
    # and the check can fail: a box yawed the wrong way does not enclose its object.
    wrong = boxes.copy()
    wrong[0, 6] = -wrong[0, 6]
    with pytest.raises(AssertionError):
        check_encloses(grid, wrong)


# One compilation per input shape; angle and scale are traced.
ROTATE = jax.jit(rotate_scale)
TRANSFORMS = {
    "flip_x": jax.jit(flip_x),
    "flip_y": jax.jit(flip_y),
    "rot90_z": jax.jit(rot90_z),
    "rotate+10deg_s1.1": lambda g, b, m: ROTATE(g, b, m, math.radians(10), 1.1),
    "rotate-10deg_s0.9": lambda g, b, m: ROTATE(g, b, m, math.radians(-10), 0.9),
    "rotate+35deg_s1.0": lambda g, b, m: ROTATE(g, b, m, math.radians(35), 1.0),
    # Full-circle yaw augmentation draws any angle.
    "rotate+135deg_s1.0": lambda g, b, m: ROTATE(g, b, m, math.radians(135), 1.0),
    "rotate-170deg_s1.0": lambda g, b, m: ROTATE(g, b, m, math.radians(-170), 1.0),
}


@pytest.mark.parametrize("name", list(TRANSFORMS))
def test_each_transform_keeps_boxes_on_objects(scene, name):
    grid, boxes, box_mask = scene
    out_grid, out_boxes = TRANSFORMS[name](grid, boxes, box_mask)
    assert out_grid.shape == grid.shape and out_boxes.shape == boxes.shape
    check_encloses(out_grid, out_boxes[: len(OBJECTS)])
    np.testing.assert_array_equal(np.asarray(out_boxes[len(OBJECTS) :]), PADDING.astype(np.float32))


def test_wrong_box_maps_are_caught(scene):
    """The oracle can fail: the opposite yaw sign or sizes divided by the scale."""
    grid, boxes, box_mask = scene
    angle, scale = math.radians(10), 1.1
    out_grid, out_boxes = ROTATE(grid, boxes, box_mask, angle, scale)
    real = np.asarray(out_boxes[: len(OBJECTS)], np.float64)
    wrong_yaw = real.copy()
    wrong_yaw[:, 6] -= 2 * angle
    wrong_scale = real.copy()
    wrong_scale[:, 3:6] /= scale**2
    for wrong in (wrong_yaw, wrong_scale):
        with pytest.raises(AssertionError):
            check_encloses(out_grid, wrong)
    _, shrunk = ROTATE(grid, boxes, box_mask, 0.0, 0.9)
    wrong_scale = np.asarray(shrunk[: len(OBJECTS)], np.float64)
    wrong_scale[:, 3:6] /= 0.9**2
    with pytest.raises(AssertionError):
        check_encloses(ROTATE(grid, boxes, box_mask, 0.0, 0.9)[0], wrong_scale)


def test_rot90_on_non_square_grid():
    shape = (40, 28, 12)
    objects = np.array([[30.0, 9.0, 6.0, 9.0, 4.0, 6.0, 0.3], [12.0, 18.0, 5.0, 6.0, 5.0, 6.0, 1.2]])
    grid = object_grid(shape, objects)
    out_grid, out_boxes = rot90_z(grid, objects.astype(np.float32), np.ones(2, bool))
    assert out_grid.shape == (28, 40, 12, 2)
    check_encloses(out_grid, out_boxes)
    for transform in (flip_x, flip_y):
        check_encloses(*transform(grid, objects.astype(np.float32), np.ones(2, bool)))


def test_flip_twice_and_rot90_four_times_are_identity(scene):
    grid, boxes, box_mask = scene
    for transform, times in ((flip_x, 2), (flip_y, 2), (rot90_z, 4)):
        g, b = jnp.asarray(grid), jnp.asarray(boxes)
        for _ in range(times):
            g, b = transform(g, b, box_mask)
        np.testing.assert_array_equal(np.asarray(g), grid)
        # These boxes' coordinates are multiples of 1/2, so every step is exact in float32.
        np.testing.assert_array_equal(np.asarray(b[:, :6]), boxes[:, :6])
        np.testing.assert_array_equal(np.asarray(b[:, 6]), boxes[:, 6])


def test_rotate_scale_identity_and_inverse(scene):
    grid, boxes, box_mask = scene
    g, b = ROTATE(grid, boxes, box_mask, 0.0, 1.0)
    np.testing.assert_allclose(np.asarray(g), grid, atol=1e-6)
    np.testing.assert_allclose(np.asarray(b), boxes, atol=1e-5)
    b2 = ROTATE(grid, b, box_mask, 0.3, 1.05)[1]
    b3 = ROTATE(grid, b2, box_mask, -0.3, 1 / 1.05)[1]
    np.testing.assert_allclose(np.asarray(b3)[: len(OBJECTS)], boxes[: len(OBJECTS)], atol=1e-4)


def test_trilinear_reproduces_linear_functions_and_zero_pads():
    resample = jax.jit(trilinear_resample)
    shape = (6, 5, 4)
    coeff, offset = np.array([0.7, -1.3, 2.1]), 0.4
    grid = (voxel_centres(shape) @ coeff + offset)[..., None].astype(np.float32)
    rng = np.random.default_rng(0)
    # Interior points: all 8 neighbouring centres exist when 0.5 <= p <= n - 0.5.
    points = rng.uniform(0.5, np.array(shape) - 0.5, (200, 3))
    got = np.asarray(resample(grid, points.astype(np.float32)))[:, 0]
    np.testing.assert_allclose(got, points @ coeff + offset, atol=1e-4)
    # On voxel centres it returns the voxel values.
    np.testing.assert_allclose(np.asarray(resample(grid, voxel_centres(shape))), grid, atol=1e-5)
    # Half-way past the last centre on x, a constant grid fades to half; beyond, zero.
    ones = np.ones((*shape, 1), np.float32)
    edge = np.asarray(resample(ones, np.array([[6.0, 2.5, 2.5], [-0.5, 2.5, 2.5], [7.0, 2.5, 2.5]])))
    np.testing.assert_allclose(edge[:, 0], [0.5, 0.0, 0.0], atol=1e-6)


@pytest.fixture(scope="module")
def jitted_augment():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def run(key, grid, boxes, box_mask):
        return augment_scene(key, grid, boxes, box_mask)

    return run


def test_composed_augmentation_several_seeds(scene, jitted_augment):
    grid, boxes, box_mask = scene
    applied_rot = 0
    for seed in range(6, 14):  # seeds that mix applied and skipped transforms
        out = jitted_augment(jax.random.key(seed), grid, boxes, box_mask)
        assert out.grid.shape == grid.shape and out.boxes.shape == boxes.shape and out.mask is None
        np.testing.assert_array_equal(np.asarray(out.box_mask), box_mask)
        real = np.asarray(out.boxes[: len(OBJECTS)])
        assert ((real[:, 6] >= -math.pi / 2) & (real[:, 6] < math.pi / 2)).all()
        np.testing.assert_array_equal(np.asarray(out.boxes[len(OBJECTS) :]), PADDING.astype(np.float32))
        check_encloses(out.grid, real)
        # Flips and rot90 permute voxels (same sum); rotate_scale scales the content by s^3.
        applied_rot += not np.isclose(np.asarray(out.grid).sum(), grid.sum(), rtol=1e-5)
    assert 0 < applied_rot < 8  # rotate_scale ran for some seeds only (one trace: chex checks it)


def test_probabilities_zero_and_one(scene):
    grid, boxes, box_mask = scene
    key = jax.random.key(3)
    same = augment_scene(key, grid, boxes, box_mask, p_flip=0.0, p_rot90=0.0, p_rotate=0.0)
    np.testing.assert_array_equal(np.asarray(same.grid), grid)
    np.testing.assert_array_equal(np.asarray(same.boxes), boxes)
    both = augment_scene(key, grid, boxes, box_mask, p_flip=1.0, p_rot90=0.0, p_rotate=0.0)
    g, b = flip_y(*flip_x(grid, boxes, box_mask), box_mask)
    np.testing.assert_array_equal(np.asarray(both.grid), np.asarray(g))
    np.testing.assert_allclose(np.asarray(both.boxes), np.asarray(b), atol=1e-6)


def test_mask_follows_the_grid():
    rng = np.random.default_rng(0)
    grid = rng.uniform(0.2, 1.0, (16, 16, 8, 2)).astype(np.float32)
    mask = np.zeros((16, 16, 8), bool)
    mask[:10, :7, :5] = True
    grid[~mask] = 0.0
    boxes, box_mask = np.zeros((1, 7), np.float32), np.zeros(1, bool)
    permute = jax.jit(functools.partial(augment_scene, p_rotate=0.0))
    for seed in range(4):
        out = permute(jax.random.key(seed), grid, boxes, box_mask, mask=mask)
        assert out.mask.dtype == bool and out.mask.sum() == mask.sum()
        np.testing.assert_array_equal(np.asarray(out.grid)[~np.asarray(out.mask)], 0.0)
        assert (np.asarray(out.grid)[np.asarray(out.mask)] > 0).all()
    out = augment_scene(
        jax.random.key(0), grid, boxes, box_mask, mask=mask,
        p_flip=0.0, p_rot90=0.0, p_rotate=1.0, max_angle=0.0, scale_range=(1.0, 1.0),
    )
    np.testing.assert_array_equal(np.asarray(out.mask), mask)


def test_augment_batch_matches_per_scene_calls():
    """pad_batch(square_xy) -> augment_batch equals augment_scene with the split keys."""
    objects_a = np.array([[6.0, 5.0, 4.0, 6.0, 4.0, 5.0, 0.4]])
    objects_b = np.array([[9.0, 4.5, 3.0, 5.0, 4.0, 4.0, -0.2], [4.0, 10.0, 4.0, 4.0, 4.0, 4.0, 0.0]])
    items = []
    for shape, objects in (((12, 10, 8), objects_a), ((14, 16, 8), objects_b)):
        alpha = object_grid(shape, objects).max(-1, keepdims=True)
        grid = np.concatenate([np.zeros((*shape, 3), np.float32), alpha], -1)
        items.append((grid, objects.astype(np.float32)))
    batch = pad_batch(items, multiple=8, square_xy=True)
    assert batch.grid.shape == (2, 16, 16, 8, 4)
    key = jax.random.key(11)
    out = jax.jit(augment_batch)(key, batch.grid, batch.boxes, batch.box_mask, mask=batch.mask)
    assert out.grid.shape == batch.grid.shape and out.mask.shape == batch.mask.shape
    single = jax.jit(augment_scene)
    for i, k in enumerate(jax.random.split(key, 2)):
        one = single(k, batch.grid[i], batch.boxes[i], batch.box_mask[i], mask=batch.mask[i])
        np.testing.assert_allclose(np.asarray(out.grid[i]), np.asarray(one.grid), atol=1e-6)
        np.testing.assert_allclose(np.asarray(out.boxes[i]), np.asarray(one.boxes), atol=1e-5)
        np.testing.assert_array_equal(np.asarray(out.mask[i]), np.asarray(one.mask))
    np.testing.assert_array_equal(np.asarray(out.boxes[0, 1]), 0.0)  # padded row untouched
    with pytest.raises(ValueError, match=r"\(B, W, L, H, C\)"):
        augment_batch(key, batch.grid[0], batch.boxes[0], batch.box_mask[0])


def test_bad_arguments(scene):
    grid, boxes, box_mask = scene
    key = jax.random.key(0)
    with pytest.raises(ValueError, match=r"W == L.*square_xy=True.*p_rot90=0"):
        augment_scene(key, grid[:, :20], boxes, box_mask)
    out = augment_scene(key, grid[:, :20], boxes, box_mask, p_rot90=0.0)
    assert out.grid.shape == (32, 20, 16, 3)
    with pytest.raises(ValueError, match="p_flip must lie in"):
        augment_scene(key, grid, boxes, box_mask, p_flip=1.5)
    with pytest.raises(ValueError, match="scale_range"):
        augment_scene(key, grid, boxes, box_mask, scale_range=(1.1, 0.9))
    with pytest.raises(ValueError, match=r"\(W, L, H, C\)"):
        augment_scene(key, grid[..., 0], boxes, box_mask)


# ---------------------------------------------------------------- box maps, property tests


def transform_points(name, points, shape, angle=0.0, scale=1.0):
    """The content map T of each transform, float64, on (..., 3) voxel points."""
    w, l, h = shape
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    if name == "flip_x":
        return np.stack([w - x, y, z], -1)
    if name == "flip_y":
        return np.stack([x, l - y, z], -1)
    if name == "rot90_z":
        return np.stack([l - y, x, z], -1)
    m = np.array(shape) / 2
    d = points - m
    c, s = math.cos(angle), math.sin(angle)
    return scale * np.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1], d[..., 2]], -1) + m


def same_corner_sets(a, b, atol):
    dist = np.linalg.norm(a[:, None] - b[None], axis=-1)
    return dist.min(axis=1).max() < atol and dist.min(axis=0).max() < atol


BOX = st.tuples(
    st.floats(0, 24), st.floats(0, 20), st.floats(0, 8),
    st.floats(0.5, 10), st.floats(0.5, 10), st.floats(0.5, 6), st.floats(-math.pi, math.pi),
)
TINY = np.zeros((24, 20, 8, 1), np.float32)  # only the shape matters for the box maps
BOX_MAPS = {
    "flip_x": jax.jit(lambda b, m, a, s: flip_x(TINY, b, m)[1]),
    "flip_y": jax.jit(lambda b, m, a, s: flip_y(TINY, b, m)[1]),
    "rot90_z": jax.jit(lambda b, m, a, s: rot90_z(TINY, b, m)[1]),
    "rotate_scale": jax.jit(lambda b, m, a, s: rotate_scale(TINY, b, m, a, s)[1]),
}


@settings(max_examples=40, deadline=None)
@given(
    box=BOX,
    name=st.sampled_from(["flip_x", "flip_y", "rot90_z", "rotate_scale"]),
    angle=st.floats(-math.pi, math.pi),
    scale=st.floats(0.8, 1.25),
)
def test_box_corners_follow_the_content_map(box, name, angle, scale):
    boxes = np.array([box], np.float32)
    mask = np.ones(1, bool)
    out = BOX_MAPS[name](boxes, mask, angle, scale)
    corners = np.asarray(box_corners(boxes[0]), np.float64)
    expected = transform_points(name, corners, TINY.shape[:3], angle, scale)
    assert same_corner_sets(np.asarray(box_corners(out[0]), np.float64), expected, atol=1e-3)


@settings(max_examples=30, deadline=None)
@given(boxes=hnp.arrays(np.float32, (5, 7), elements=st.floats(-50, 50, width=32)))
def test_flips_are_involutions_on_any_boxes(boxes):
    mask = np.array([True, False, True, True, False])
    for name in ("flip_x", "flip_y"):
        once = BOX_MAPS[name](boxes, mask, 0.0, 1.0)
        twice = BOX_MAPS[name](once, mask, 0.0, 1.0)
        np.testing.assert_allclose(np.asarray(twice), boxes, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(once)[~mask], boxes[~mask])


def test_full_circle_yaw_augmentation_covers_every_yaw():
    """Flips, rot90 and rotations in U(-45, 45) deg (``max_angle=pi/4``, ``p_rotate=1``) turn an
    axis-aligned box to a yaw uniform modulo 90 deg: each 15-degree bin holds 1/6 of the draws."""
    grid = np.zeros((8, 8, 4, 1), np.float32)
    boxes = np.array([[4.0, 4.0, 2.0, 3.0, 1.0, 1.0, 0.0]], np.float32)
    run = jax.jit(jax.vmap(lambda k: augment_scene(k, grid, boxes, np.ones(1, bool), max_angle=math.pi / 4,
                                                   p_rotate=1.0, scale_range=(1.0, 1.0)).boxes[0, 6]))
    yaws = np.asarray(run(jax.random.split(jax.random.key(0), 2000)), np.float64)
    mod90 = np.degrees((yaws + math.pi / 4) % (math.pi / 2) - math.pi / 4)
    counts, _ = np.histogram(mod90, bins=6, range=(-45, 45))
    np.testing.assert_allclose(counts / len(yaws), 1 / 6, atol=0.035)  # 4 sigma of a bin's fraction
