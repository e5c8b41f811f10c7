"""FPN3D: nearest upsampling against a numpy oracle, structure, odd level sizes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.models.fpn import FPN3D, upsample_nearest


def _numpy_nearest(x, size):
    """PyTorch 'nearest': output index o on an axis n -> m reads floor(o * n / m)."""
    for axis, m in zip((1, 2, 3), size):
        n = x.shape[axis]
        x = np.take(x, [int(np.floor(o * n / m)) for o in range(m)], axis=axis)
    return x


@pytest.mark.parametrize("size_in,size_out", [((3, 2, 5), (6, 4, 10)), ((5, 3, 2), (10, 7, 3)),
                                              ((2, 2, 2), (2, 5, 4))])
def test_upsample_nearest_matches_numpy(size_in, size_out):
    x = np.random.default_rng(0).normal(size=(2, *size_in, 3)).astype(np.float32)
    np.testing.assert_array_equal(upsample_nearest(jnp.asarray(x), size_out), _numpy_nearest(x, size_out))


def _features(sizes, channels, seed=0):
    rng = np.random.default_rng(seed)
    return [jnp.asarray(rng.normal(size=(1, *s, c)), jnp.float32) for s, c in zip(sizes, channels)]


def test_structure_odd_sizes_and_top_down_flow():
    # odd sizes: 11 -> 6 -> 3 -> 2 (ceil halving), non-cubic
    sizes = [(11, 8, 5), (6, 4, 3), (3, 2, 2), (2, 1, 1)]
    feats = _features(sizes, (4, 6, 8, 10))
    for top_conv in (True, False):
        fpn = FPN3D(16, top_output_conv=top_conv, lowering="lax")
        params, outs = jax.eval_shape(fpn.init_with_output, jax.random.key(0), feats)[::-1]
        assert [o.shape for o in outs] == [(1, *s, 16) for s in sizes]
        p = params["params"]
        expected = {f"lateral{i}" for i in range(4)} | {f"output{i}" for i in range(4 if top_conv else 3)}
        assert set(p) == expected
        assert p["lateral1"]["kernel"].shape == (1, 1, 1, 6, 16)
        assert p["output0"]["kernel"].shape == (3, 3, 3, 16, 16) and p["output0"]["bias"].shape == (16,)
    # real run without the top output conv: the top level is its lateral conv, unchanged
    params = jax.jit(fpn.init)(jax.random.key(0), feats)
    apply = jax.jit(fpn.apply)
    p = params["params"]
    base = apply(params, feats)
    lat = jnp.einsum("bwlhc,cd->bwlhd", feats[3], p["lateral3"]["kernel"][0, 0, 0]) + p["lateral3"]["bias"]
    np.testing.assert_allclose(base[3], lat, rtol=1e-5, atol=1e-6)
    # top-down: changing the coarsest input changes every level; the finest input only level 0
    changed = [f if i != 3 else f + 1.0 for i, f in enumerate(feats)]
    fine = [f if i != 0 else f + 1.0 for i, f in enumerate(feats)]
    top, low = apply(params, changed), apply(params, fine)
    assert all(not np.allclose(a, b) for a, b in zip(base, top))
    assert not np.allclose(base[0], low[0])
    assert all(np.array_equal(a, b) for a, b in zip(base[1:], low[1:]))


def test_bad_levels_raise():
    with pytest.raises(ValueError, match="at least one"):
        FPN3D(8).init(jax.random.key(0), [])
    with pytest.raises(ValueError, match="level 1"):
        FPN3D(8).init(jax.random.key(0), [jnp.zeros((1, 4, 4, 4, 2)), jnp.zeros((4, 2, 2, 2))])
