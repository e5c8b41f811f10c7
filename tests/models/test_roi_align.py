"""Rotated 3D RoI align: a float64 loop oracle, exact constant / linear cases, zero padding,
level choice, vmap and gradients."""

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.models import roi_align as ra


def _oracle(features, rois, stride, s=3, r=2, pool="max", enlarge=1.2, scene_size=None):
    """Plain float64 loops: one sample point, one corner cell at a time."""
    features = np.asarray(features, np.float64)
    dims = np.array(features.shape[:3])
    inside_dims = dims if scene_size is None else np.minimum(
        np.ceil(np.asarray(scene_size, np.float64) / stride).astype(int), dims)
    out = np.zeros((len(rois), s, s, s, features.shape[-1]))
    for n, (x, y, z, w, l, h, t) in enumerate(np.asarray(rois, np.float64)):
        rot = np.array([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0],
                        [0.0, 0.0, 1.0]])
        size = np.array([w, l, h]) * enlarge
        for b in itertools.product(range(s), repeat=3):
            vals = []
            for k in itertools.product(range(r), repeat=3):
                frac = (np.array(b) + (np.array(k) + 0.5) / r) / s - 0.5
                p = np.array([x, y, z]) + rot @ (frac * size)
                q = p / stride - 0.5
                v = np.zeros(features.shape[-1])
                for corner in itertools.product((0, 1), repeat=3):
                    idx = np.floor(q).astype(int) + np.array(corner)
                    if np.any(idx < 0) or np.any(idx >= inside_dims):
                        continue
                    wgt = np.prod([1 - abs(q[a] - idx[a]) for a in range(3)])
                    v += wgt * features[tuple(idx)]
                vals.append(v)
            out[(n,) + b] = np.max(vals, 0) if pool == "max" else np.mean(vals, 0)
    return out


def _random_rois(rng, n, extent):
    extent = np.asarray(extent, np.float64)
    centre = rng.uniform(-0.1, 1.1, (n, 3)) * extent
    size = rng.uniform(0.05, 0.6, (n, 3)) * extent
    theta = rng.uniform(-math.pi, math.pi, (n, 1))
    return np.concatenate([centre, size, theta], -1).astype(np.float32)


@pytest.mark.parametrize("pool", ["max", "avg"])
def test_matches_float64_loop_on_non_cubic_volume(pool):
    rng = np.random.default_rng(0)
    stride = 4
    feats = rng.normal(size=(7, 5, 3, 2)).astype(np.float32)  # 28 x 20 x 12 input voxels
    rois = _random_rois(rng, 12, (28, 20, 12))
    got = jax.jit(lambda f, b: ra.roi_align_3d(f, b, stride, pool=pool))(feats, rois)
    assert got.shape == (12, 3, 3, 3, 2)
    np.testing.assert_allclose(got, _oracle(feats, rois, stride, pool=pool), atol=2e-5)


def test_other_sizes_and_scene_size_match_loop():
    rng = np.random.default_rng(1)
    feats = rng.normal(size=(6, 9, 4, 3)).astype(np.float32)
    rois = _random_rois(rng, 6, (12, 18, 8))
    kw = {"output_size": 2, "sampling_ratio": 3, "enlarge": 1.0}
    got = ra.roi_align_3d(feats, rois, 2, pool="avg", scene_size=(9, 18, 5), **kw)
    want = _oracle(feats, rois, 2, s=2, r=3, pool="avg", enlarge=1.0, scene_size=(9, 18, 5))
    np.testing.assert_allclose(got, want, atol=2e-5)


def _interior_rois(rng, n, lo, hi):
    """RoIs whose enlarged box (any yaw) stays inside [lo, hi] per axis: size from the gap."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    centre = rng.uniform(lo + 0.45 * (hi - lo), hi - 0.45 * (hi - lo), (n, 3))
    room = np.minimum(centre - lo, hi - centre)  # per-axis margin
    radius = np.minimum(room[:, 0], room[:, 1]) / 1.2  # BEV half-diagonal bound, enlarged
    w = rng.uniform(0.3, 1.0, n) * radius
    l = rng.uniform(0.3, 1.0, n) * radius
    h = rng.uniform(0.3, 1.6, n) * room[:, 2] / 1.2
    t = rng.uniform(-math.pi, math.pi, n)
    return np.stack([*centre.T, w, l, h, t], -1).astype(np.float32)


def test_constant_volume_gives_the_constant_inside():
    rng = np.random.default_rng(2)
    stride = 2
    feats = np.full((10, 8, 6, 2), 3.25, np.float32)
    feats[..., 1] = -1.5
    # Cell centres span [1, 19] x [1, 15] x [1, 11] input voxels.
    rois = _interior_rois(rng, 20, (1, 1, 1), (19, 15, 11))
    for pool in ("max", "avg"):
        got = np.asarray(ra.roi_align_3d(feats, rois, stride, pool=pool))
        np.testing.assert_allclose(got[..., 0], 3.25, rtol=1e-6)
        np.testing.assert_allclose(got[..., 1], -1.5, rtol=1e-6)


def test_linear_volume_gives_exact_values():
    rng = np.random.default_rng(3)
    stride = 4
    dims = (8, 6, 5)
    coef = np.array([0.7, -1.3, 2.1])
    centres = np.stack(np.meshgrid(*[(np.arange(n) + 0.5) * stride for n in dims], indexing="ij"), -1)
    feats = (centres @ coef + 5.0)[..., None].astype(np.float32)
    rois = _interior_rois(rng, 16, (2, 2, 2), (30, 22, 18))
    s, r = 3, 2
    avg = np.asarray(ra.roi_align_3d(feats, rois, stride, pool="avg", output_size=s,
                                     sampling_ratio=r))[..., 0]
    mx = np.asarray(ra.roi_align_3d(feats, rois, stride, pool="max", output_size=s,
                                    sampling_ratio=r))[..., 0]
    for n, (x, y, z, w, l, h, t) in enumerate(rois.astype(np.float64)):
        u = np.array([math.cos(t), math.sin(t), 0.0])
        v = np.array([-math.sin(t), math.cos(t), 0.0])
        e = np.array([0.0, 0.0, 1.0])
        size = 1.2 * np.array([w, l, h])
        # Slope of the feature along each local axis (per unit fraction of the RoI).
        slope = np.array([coef @ u, coef @ v, coef @ e]) * size
        for b in itertools.product(range(s), repeat=3):
            frac = (np.array(b) + 0.5) / s - 0.5  # bin centre
            centre_val = coef @ (np.array([x, y, z]) + frac[0] * size[0] * u + frac[1] * size[1] * v
                                 + frac[2] * size[2] * e) + 5.0
            # Samples sit at +-1/(2 r S) of the RoI about the bin centre on each axis.
            max_val = centre_val + np.sum(np.abs(slope)) * (0.5 - 0.5 / r) / s
            np.testing.assert_allclose(avg[(n,) + b], centre_val, rtol=1e-5, atol=1e-3)
            np.testing.assert_allclose(mx[(n,) + b], max_val, rtol=1e-5, atol=1e-3)


def test_out_of_volume_zero_padding():
    feats = np.ones((4, 4, 4, 1), np.float32)  # stride 1: centres at 0.5 .. 3.5
    # Axis-aligned, S = 4, r = 1, no enlargement: sample x at 2.5, 3.5, 4.5, 5.5.
    roi = np.array([[4.0, 2.0, 2.0, 4.0, 0.5, 0.5, 0.0]], np.float32)
    got = np.asarray(ra.roi_align_3d(feats, roi, 1, output_size=4, sampling_ratio=1,
                                     enlarge=1.0))[0, :, 0, 0, 0]
    # 2.5, 3.5 inside the centres' hull: 1; 4.5 is one cell beyond the last centre: 0.
    np.testing.assert_allclose(got, [1.0, 1.0, 0.0, 0.0], atol=1e-6)
    # Samples at 3.25 and 3.75 (a quarter cell beyond the last centre), then at the volume's
    # face 4.0 (half a cell beyond): the value falls linearly to 0 one cell beyond.
    roi = np.array([[3.5, 2.0, 2.0, 1.0, 0.5, 0.5, 0.0], [4.0, 2.0, 2.0, 1.0, 0.5, 0.5, 0.0]],
                   np.float32)
    got = np.asarray(ra.roi_align_3d(feats, roi, 1, output_size=2, sampling_ratio=1, enlarge=1.0))
    np.testing.assert_allclose(got[:, :, 0, 0, 0], [[1.0, 0.75], [0.75, 0.25]], atol=1e-6)
    # A RoI wholly outside: zeros; and at negative coordinates too.
    far = np.array([[20.0, 2.0, 2.0, 2.0, 2.0, 2.0, 0.3], [-3.0, -3.0, 2.0, 1.0, 1.0, 1.0, 0.0]],
                   np.float32)
    assert np.all(np.asarray(ra.roi_align_3d(feats, far, 1)) == 0.0)
    # scene_size: cells wholly beyond the scene count as zero.
    roi = np.array([[2.0, 2.0, 2.0, 4.0, 0.5, 0.5, 0.0]], np.float32)
    got = np.asarray(ra.roi_align_3d(feats, roi, 1, output_size=4, sampling_ratio=1, enlarge=1.0,
                                     scene_size=(3, 4, 4)))[0, :, 0, 0, 0]
    np.testing.assert_allclose(got, [1.0, 1.0, 1.0, 0.0], atol=1e-6)


def test_roi_levels_rule():
    strides = (4, 8, 16, 32)
    sizes = np.array([10.0, 79.0, 80.0, 159.0, 160.0, 319.0, 320.0, 2000.0])
    rois = np.zeros((len(sizes), 7), np.float32)
    rois[:, 3:6] = sizes[:, None]
    np.testing.assert_array_equal(ra.roi_levels(rois, strides), [0, 0, 1, 1, 2, 2, 3, 3])
    # The size is the cube root of the volume; strides 1..8 shift the levels.
    rois = np.array([[0, 0, 0, 40.0, 40.0, 5.0, 0.3]], np.float32)  # (8000)^(1/3) = 20
    assert int(ra.roi_levels(rois, (1, 2, 4, 8))[0]) == 1  # k = floor(4 + log2(20/160)) = 1
    assert int(ra.roi_levels(rois, (4, 8, 16, 32))[0]) == 0  # clamped to the finest
    assert int(ra.roi_levels(rois, (1, 2, 4, 8), canonical_scale=20.0, canonical_level=3)[0]) == 3
    with pytest.raises(ValueError, match="powers of two"):
        ra.roi_levels(rois, (4, 8, 12))


def test_multilevel_size_mode_reads_the_selected_level():
    rng = np.random.default_rng(4)
    strides = (2, 4, 8)
    feats = [rng.normal(size=(24 // s, 20 // s, 16 // s, 3)).astype(np.float32) for s in strides]
    rois = _random_rois(rng, 10, (24, 20, 16))
    kw = {"canonical_scale": 8.0, "canonical_level": 2}
    level = np.asarray(ra.roi_levels(rois, strides, **kw))
    assert len(set(level.tolist())) > 1
    got = np.asarray(jax.jit(lambda f, b: ra.multilevel_roi_align(f, b, strides, **kw))(feats, rois))
    for i in range(len(rois)):
        want = _oracle(feats[level[i]], rois[i:i + 1], strides[level[i]])
        np.testing.assert_allclose(got[i:i + 1], want, atol=2e-5)
    both = ra.multilevel_roi_align(feats, rois, strides, level_mode="all")
    assert both.shape == (10, 3, 3, 3, 9)
    np.testing.assert_allclose(both[..., 3:6], ra.roi_align_3d(feats[1], rois, 4), atol=1e-6)


def test_vmap_over_rois_and_scenes():
    rng = np.random.default_rng(5)
    feats = rng.normal(size=(2, 6, 5, 4, 2)).astype(np.float32)
    rois = np.stack([_random_rois(rng, 5, (12, 10, 8)) for _ in range(2)])
    batched = jax.jit(jax.vmap(lambda f, b: ra.roi_align_3d(f, b, 2)))(feats, rois)
    per_roi = jax.vmap(lambda b: ra.roi_align_3d(feats[1], b[None], 2)[0])(rois[1])
    np.testing.assert_allclose(batched[1], per_roi, atol=1e-6)
    np.testing.assert_allclose(batched[0], ra.roi_align_3d(feats[0], rois[0], 2), atol=1e-6)


@pytest.mark.parametrize("pool", ["max", "avg"])
def test_gradients_match_finite_differences(pool):
    rng = np.random.default_rng(6)
    feats = rng.normal(size=(5, 4, 3, 2)).astype(np.float32)
    rois = _random_rois(rng, 4, (10, 8, 6))
    weights = rng.normal(size=(4, 3, 3, 3, 2)).astype(np.float32)
    fn = jax.jit(lambda f: jnp.sum(ra.roi_align_3d(f, rois, 2, pool=pool) * weights))
    grad = np.asarray(jax.grad(fn)(feats), np.float64)
    assert np.any(grad != 0)
    eps = 1e-3
    for _ in range(6):
        direction = rng.normal(size=feats.shape).astype(np.float32)
        fd = (float(fn(feats + eps * direction)) - float(fn(feats - eps * direction))) / (2 * eps)
        np.testing.assert_allclose(np.sum(grad * direction), fd, rtol=2e-2, atol=2e-2)


def test_bad_inputs_raise():
    feats = np.zeros((4, 4, 4, 1), np.float32)
    with pytest.raises(ValueError, match=r"features \(W, L, H, C\)"):
        ra.roi_align_3d(feats[None], np.zeros((1, 7)), 1)
    with pytest.raises(ValueError, match=r"rois \(N, 7\)"):
        ra.roi_align_3d(feats, np.zeros((1, 6)), 1)
    with pytest.raises(ValueError, match="pool"):
        ra.roi_align_3d(feats, np.zeros((1, 7)), 1, pool="sum")
    with pytest.raises(ValueError, match="level_mode"):
        ra.multilevel_roi_align([feats], np.zeros((1, 7)), (1,), level_mode="best")
