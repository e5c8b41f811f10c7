import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nerfrpn_jax.boxes import (
    aligned_iou_3d,
    axis_aligned_hull,
    rotated_diou_3d,
    rotated_giou_3d,
    rotated_iou_3d,
    rotated_iou_3d_elementwise,
    rotated_overlap_3d,
)
from nerfrpn_jax.boxes import iou as iou_module
from tests.boxes import oracles

_elementwise = jax.jit(rotated_iou_3d_elementwise)


@jax.jit
def _all_grads(a, b):
    """Gradients of IoU, GIoU, DIoU and the intersection volume w.r.t. both boxes."""
    fns = (rotated_iou_3d_elementwise, rotated_giou_3d, rotated_diou_3d, lambda x, y: rotated_overlap_3d(x, y)[0])
    return [jax.grad(fn, argnums=(0, 1))(a, b) for fn in fns]


def test_matches_shapely_on_10k_random_pairs():
    rng = np.random.default_rng(0)
    a, b = oracles.near_pairs(rng, 10_000)
    expected = np.array([oracles.iou3d_shapely(x, y) for x, y in zip(a, b)])
    got = np.asarray(_elementwise(a.astype(np.float32), b.astype(np.float32)))
    assert (expected > 0).mean() > 0.5  # the set exercises real overlaps
    assert np.abs(got - expected).max() <= 1e-4


def test_derivative_form_matches_shapely():
    """Gradients come from a second (array) form of the area formula: check its values too."""
    rng = np.random.default_rng(7)
    a, b = oracles.near_pairs(rng, 3000)
    areas = np.asarray(jax.jit(lambda x, y: iou_module._area_arrays(x, y, None, None))(
        a.astype(np.float32), b.astype(np.float32)))
    expected = np.array([oracles.Polygon(oracles.bev_corners64(x)).intersection(
        oracles.Polygon(oracles.bev_corners64(y))).area for x, y in zip(a, b)])
    assert np.abs(areas - expected).max() <= 1e-4 * max(1.0, expected.max())


def test_pairwise_matrix_matches_elementwise_and_shapely():
    rng = np.random.default_rng(1)
    a = oracles.random_boxes(rng, 300, extent=15).astype(np.float32)  # > one row chunk
    b = oracles.random_boxes(rng, 40, extent=15).astype(np.float32)
    got = np.asarray(rotated_iou_3d(a, b))
    assert got.shape == (300, 40)
    for i, j in zip(rng.integers(0, 300, 200), rng.integers(0, 40, 200)):
        assert abs(got[i, j] - oracles.iou3d_shapely(a[i], b[j])) <= 1e-4
    assert rotated_iou_3d(np.zeros((0, 7)), b).shape == (0, 40)


def _deg(box, **changes):
    out = np.array(box, np.float64)
    for k, v in changes.items():
        out["xyzwlht".index(k)] = v
    return out


BASE = np.array([10.0, 20.0, 5.0, 4.0, 2.0, 3.0, 0.4])
_c, _s = np.cos(0.4), np.sin(0.4)
DEGENERATE = {
    "identical": (BASE, BASE),
    "contained": (BASE, _deg(BASE, w=2.0, l=1.0, h=1.0)),
    "touching_w_face": (BASE, _deg(BASE, x=10 + 4 * _c, y=20 + 4 * _s)),
    "touching_l_face": (BASE, _deg(BASE, x=10 - 2 * _s, y=20 + 2 * _c)),
    "touching_corner": (BASE, _deg(BASE, x=10 + 4 * _c - 2 * _s, y=20 + 4 * _s + 2 * _c)),
    "half_shifted_parallel": (BASE, _deg(BASE, x=10 + 2 * _c, y=20 + 2 * _s)),
    "shared_edge_partial": (BASE, _deg(BASE, x=10 + 1 * _c - 1 * _s, y=20 + 1 * _s + 1 * _c)),
    "same_centre_rotated_90": (BASE, _deg(BASE, t=0.4 + np.pi / 2)),
    "same_centre_rotated_45": (BASE, _deg(BASE, t=0.4 + np.pi / 4)),
    "touching_z": (BASE, _deg(BASE, z=8.0)),
    "zero_width": (BASE, _deg(BASE, w=0.0)),
    "zero_height": (BASE, _deg(BASE, h=0.0)),
    "both_zero": (np.zeros(7), np.zeros(7)),
    "axis_aligned_cross": (_deg(BASE, t=0.0, w=6.0, l=1.0), _deg(BASE, t=0.0, w=1.0, l=6.0)),
    "far_apart": (BASE, _deg(BASE, x=100.0)),
    "theta_pi": (BASE, _deg(BASE, t=0.4 + np.pi)),
    "swapped_wl": (BASE, _deg(BASE, w=2.0, l=4.0, t=0.4 + np.pi / 2)),
}


@pytest.mark.parametrize("name", sorted(DEGENERATE))
def test_degenerate_cases_value_and_finite_gradient(name):
    a, b = DEGENERATE[name]
    got = float(_elementwise(a.astype(np.float32), b.astype(np.float32)))
    assert abs(got - oracles.iou3d_shapely(a, b)) <= 1e-4
    grads = jax.tree_util.tree_leaves(_all_grads(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
    assert len(grads) == 8 and all(np.isfinite(np.asarray(g)).all() for g in grads)


def test_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    a, b = oracles.near_pairs(rng, 64)
    keep = np.array([0.05 < oracles.iou3d_shapely(x, y) < 0.95 for x, y in zip(a, b)])
    a, b = a[keep][:20], b[keep][:20]
    grad = np.asarray(jax.jit(jax.grad(lambda x, y: rotated_iou_3d_elementwise(x, y).sum()))(
        jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
    eps = 1e-5
    for k in range(7):
        step = np.zeros(7)
        step[k] = eps
        fd = np.array([(oracles.iou3d_shapely(x + step, y) - oracles.iou3d_shapely(x - step, y)) / (2 * eps)
                       for x, y in zip(a, b)])
        np.testing.assert_allclose(grad[:, k], fd, atol=2e-3, rtol=2e-2)


def test_giou_and_diou_match_shapely():
    rng = np.random.default_rng(4)
    a, b = oracles.near_pairs(rng, 300)
    giou = np.asarray(jax.jit(rotated_giou_3d)(a.astype(np.float32), b.astype(np.float32)))
    diou = np.asarray(jax.jit(rotated_diou_3d)(a.astype(np.float32), b.astype(np.float32)))
    exp_g = np.array([oracles.giou3d_shapely(x, y) for x, y in zip(a, b)])
    exp_d = np.array([oracles.diou3d_shapely(x, y) for x, y in zip(a, b)])
    assert np.abs(giou - exp_g).max() <= 1e-4
    assert np.abs(diou - exp_d).max() <= 1e-4
    assert (giou <= np.asarray(_elementwise(a.astype(np.float32), b.astype(np.float32))) + 1e-6).all()


def test_aligned_iou_matches_numpy():
    rng = np.random.default_rng(5)
    boxes = oracles.random_boxes(rng, 60).astype(np.float32)
    hull = np.asarray(axis_aligned_hull(boxes), np.float64)
    lo = np.maximum(hull[:, None, :3], hull[None, :, :3])
    hi = np.minimum(hull[:, None, 3:], hull[None, :, 3:])
    inter = np.prod(np.clip(hi - lo, 0, None), -1)
    vol = np.prod(hull[:, 3:] - hull[:, :3], -1)
    expected = inter / (vol[:, None] + vol[None] - inter)
    np.testing.assert_allclose(np.asarray(aligned_iou_3d(hull, hull)), expected, atol=1e-5)
    # theta = 0 boxes: rotated and aligned IoU agree
    flat = boxes.copy()
    flat[:, 6] = 0
    np.testing.assert_allclose(np.asarray(rotated_iou_3d(flat, flat)),
                               np.asarray(aligned_iou_3d(axis_aligned_hull(flat), axis_aligned_hull(flat))), atol=1e-5)


def test_jit_and_vmap():
    rng = np.random.default_rng(6)
    a, b = (x.astype(np.float32).reshape(4, 5, 7) for x in oracles.near_pairs(rng, 20))
    vm = jax.vmap(jax.jit(rotated_iou_3d))(a, b)
    assert vm.shape == (4, 5, 5)
    np.testing.assert_allclose(np.asarray(vm[2]), np.asarray(rotated_iou_3d(a[2], b[2])), atol=1e-6)


@pytest.mark.parametrize("fn, dim", [(rotated_iou_3d, 7), (aligned_iou_3d, 6)])
def test_bad_input_raises_with_index(fn, dim):
    good = np.tile(np.array([0, 0, 0, 1, 1, 1, 0][:dim], np.float32), (3, 1)) + np.r_[[0.0] * 3, [1.0] * (dim - 3)]
    with pytest.raises(ValueError, match=r"expected shape"):
        fn(good[:, :5], good)
    bad = good.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="box 2"):
        fn(good, bad)
    bad = good.copy()
    bad[1, 4] = -5.0
    with pytest.raises(ValueError, match="box 1"):
        fn(bad, good)
    with pytest.raises(ValueError, match=r"expected shape \(N"):
        fn(good[None], good)


# ---- hypothesis properties ---------------------------------------------------------------

_size = st.floats(0.2, 8.0)
_box = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-2, 2), _size, _size, _size, st.floats(-4, 4))


def _iou(a, b):
    return float(_elementwise(np.asarray(a, np.float32), np.asarray(b, np.float32)))


@settings(max_examples=150, deadline=None)
@given(_box, _box)
def test_property_symmetry_and_range(a, b):
    ab, ba = _iou(a, b), _iou(b, a)
    assert 0.0 <= ab <= 1.0
    assert abs(ab - ba) <= 1e-5


@settings(max_examples=100, deadline=None)
@given(_box)
def test_property_self_iou_is_one(a):
    assert abs(_iou(a, a) - 1.0) <= 1e-5


@settings(max_examples=100, deadline=None)
@given(_box, _box, st.floats(-50, 50), st.floats(-50, 50), st.floats(-10, 10), st.floats(-np.pi, np.pi))
def test_property_rigid_motion_invariance(a, b, tx, ty, tz, rot):
    def move(box):
        box = np.array(box, np.float64)
        c, s = np.cos(rot), np.sin(rot)
        x, y = box[0], box[1]
        box[0], box[1] = c * x - s * y + tx, s * x + c * y + ty
        box[2] += tz
        box[6] += rot
        return box

    assert abs(_iou(a, b) - _iou(move(a), move(b))) <= 1e-4


@settings(max_examples=100, deadline=None)
@given(_box, _box)
def test_property_parameterisation_invariance(a, b):
    base = _iou(a, b)
    a_pi = np.array(a)
    a_pi[6] += np.pi
    a_swap = np.array(a)
    a_swap[3], a_swap[4], a_swap[6] = a[4], a[3], a[6] + np.pi / 2
    assert abs(_iou(a_pi, b) - base) <= 1e-4
    assert abs(_iou(a_swap, b) - base) <= 1e-4
