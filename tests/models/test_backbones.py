"""Backbones + FPN: exact parameter counts and shapes at paper size, real forwards of
CPU-sized variants, stride checks, Swin window masking, padding masks."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.models.backbones import BACKBONES, FeatureExtractor, build_backbone
from nerfrpn_jax.models.padding import downsample_mask
from nerfrpn_jax.models.parameters import count_parameters
from nerfrpn_jax.models.swin import SwinBlock3D, window_partition, window_reverse

PAPER_INPUT = jax.ShapeDtypeStruct((1, 160, 160, 160, 4), jnp.float32)

# Authors' models (4 input channels, 160^3), parameters only (BatchNorm statistics excluded).
PAPER_COUNTS = {
    "vgg19": (60_266_560, 7_440_384),
    "resnet50": (46_220_928, 6_293_248),
    "swin_s": (50_458_422, 7_448_576),
}
BACKBONE_WIDTHS = {"vgg19": (128, 256, 512, 512), "resnet50": (256, 512, 1024, 2048),
                   "swin_s": (96, 192, 384, 768)}

SMALL = {
    "vgg19": dict(width_mult=0.25, depth_mult=0.25),
    "resnet50": dict(width_mult=0.25, depth_mult=0.34),
    "swin_s": dict(width_mult=0.25, depth_mult=0.12),
}


def _random_variables(init, *args, seed=0):
    """Variables of the right shapes filled on the host (skips compiling the random init).

    Kernels ~ N(0, 1 / fan_in), biases 0, norm scales 1, BatchNorm mean 0 / var 1, Swin's
    relative position tables ~ N(0, 0.02^2).
    """
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = path[-1].key
        if name == "kernel":
            value = rng.normal(size=leaf.shape) / np.sqrt(np.prod(leaf.shape[:-1]))
        elif name in ("scale", "var"):
            value = np.ones(leaf.shape)
        elif name == "relative_position_bias_table":
            value = 0.02 * rng.normal(size=leaf.shape)
        else:
            value = np.zeros(leaf.shape)
        return jnp.asarray(value, leaf.dtype)

    return jax.tree_util.tree_map_with_path(fill, jax.eval_shape(init, jax.random.key(0), *args))


@pytest.mark.parametrize("name", sorted(PAPER_COUNTS))
def test_paper_size_counts_and_shapes_exact(name):
    model = FeatureExtractor(name)
    variables = jax.eval_shape(model.init, jax.random.key(0), PAPER_INPUT)
    backbone_count, fpn_count = PAPER_COUNTS[name]
    assert count_parameters(variables["params"]["backbone"]) == backbone_count
    assert count_parameters(variables["params"]["fpn"]) == fpn_count
    assert set(variables) == ({"params", "batch_stats"} if name != "swin_s" else {"params"})
    outs = jax.eval_shape(model.apply, variables, PAPER_INPUT)
    assert [o.shape for o in outs] == [(1, n, n, n, 256) for n in (40, 20, 10, 5)]
    assert model.strides == (4, 8, 16, 32)
    backbone = build_backbone(name)
    stages = jax.eval_shape(backbone.apply, {"params": variables["params"]["backbone"],
                                             **({"batch_stats": variables["batch_stats"]["backbone"]}
                                                if "batch_stats" in variables else {})}, PAPER_INPUT)
    assert [s.shape for s in stages] == [(1, n, n, n, c) for n, c in
                                         zip((40, 20, 10, 5), BACKBONE_WIDTHS[name])]


@pytest.mark.parametrize("name", sorted(SMALL))
def test_small_variant_real_forward_non_cubic(name):
    grid = jnp.asarray(np.random.default_rng(0).random((1, 64, 48, 32, 4)), jnp.float32)
    grid = jnp.pad(grid, ((0, 0), (0, 0), (0, 16), (0, 0), (0, 0)))  # L 48 -> 64, zeros at the high end
    mask = jnp.zeros(grid.shape[:4], bool).at[:, :, :48].set(True)
    assert grid.shape == (1, 64, 64, 32, 4)
    # the lax lowering keeps the compile small; lowerings are checked in test_conv3d.py
    model = FeatureExtractor(name, SMALL[name], fpn_channels=16, lowering="lax")
    variables = _random_variables(model.init, grid)

    @jax.jit
    def run(variables, x):
        # eval mode, and train mode (batch statistics move; stochastic depth needs 'dropout')
        train = model.apply(variables, x, train=True, mutable=["batch_stats"],
                            rngs={"dropout": jax.random.key(2)})
        return model.apply(variables, x), train

    outs, (train_outs, updates) = run(variables, grid)
    assert model.strides == (4, 8, 16, 32)
    for out, train_out, s in zip(outs, train_outs, model.strides):
        assert out.shape == train_out.shape == (1, 64 // s, 64 // s, 32 // s, 16)
        assert bool(jnp.all(jnp.isfinite(out))) and bool(jnp.all(jnp.isfinite(train_out)))
        assert float(jnp.std(out)) > 0
        # the level masks for the heads: padded L voxels 48..63 make level cells invalid
        level = downsample_mask(mask, s)
        assert level.shape == out.shape[:4]
        assert bool(level[:, :, : -(-48 // s)].all()) and not bool(level[:, :, -(-48 // s):].any())
    if name != "swin_s":
        moved = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), updates["batch_stats"],
                             variables["batch_stats"])
        assert all(jax.tree.leaves(moved))


@pytest.mark.parametrize("name", ["vgg19", "swin_s"])
def test_remat_gives_the_same_gradients_and_state(name):
    grid = jnp.asarray(np.random.default_rng(0).random((1, 32, 32, 32, 4)), jnp.float32)
    kwargs = dict(width_mult=0.125, depth_mult=0.25) if name == "vgg19" else dict(width_mult=0.125, depth_mult=0.12)
    results = []
    for remat in (False, True):
        model = build_backbone(name, remat=remat, lowering="lax", **kwargs)
        variables = _random_variables(model.init, grid)

        def loss(params):
            # train mode: BatchNorm statistics update, Swin's stochastic depth draws masks
            outs, state = model.apply({**variables, "params": params}, grid, train=True,
                                      mutable=["batch_stats"], rngs={"dropout": jax.random.key(5)})
            return sum(jnp.mean(o ** 2) for o in outs), state

        results.append(jax.jit(jax.grad(loss, has_aux=True))(variables["params"]))
    assert jax.tree.structure(results[0]) == jax.tree.structure(results[1])
    for a, b in zip(jax.tree.leaves(results[0]), jax.tree.leaves(results[1])):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_grids_that_do_not_fit_the_strides_raise(name):
    model = FeatureExtractor(name, SMALL[name], fpn_channels=8)
    for shape in ((1, 16, 64, 64, 4), (1, 64, 48, 32, 4)):
        with pytest.raises(ValueError, match="multiple of the coarsest feature stride 32"):
            jax.eval_shape(model.init, jax.random.key(0), jax.ShapeDtypeStruct(shape, jnp.float32))


def test_vgg_without_stem_states_its_strides():
    model = FeatureExtractor("vgg19", dict(stem=False, width_mult=0.125, depth_mult=0.25), fpn_channels=8)
    assert model.strides == (1, 2, 4, 8)
    outs = jax.eval_shape(model.init_with_output, jax.random.key(0),
                          jax.ShapeDtypeStruct((1, 16, 24, 8, 4), jnp.float32))[0]
    assert [o.shape for o in outs] == [(1, 16 // s, 24 // s, 8 // s, 8) for s in (1, 2, 4, 8)]


def test_registry_errors():
    with pytest.raises(ValueError, match="unknown backbone"):
        build_backbone("vgg16")
    with pytest.raises(ValueError, match="no option"):
        build_backbone("resnet50", stem=False)
    with pytest.raises(ValueError, match="not divisible"):
        jax.eval_shape(build_backbone("swin_s", width_mult=0.2).init, jax.random.key(0),
                       jax.ShapeDtypeStruct((1, 32, 32, 32, 4), jnp.float32))


def test_window_partition_round_trip():
    x = jnp.arange(2 * 8 * 4 * 6 * 3, dtype=jnp.float32).reshape(2, 8, 4, 6, 3)
    windows = window_partition(x, (4, 2, 3))
    assert windows.shape == (2 * 2 * 2 * 2, 24, 3)
    np.testing.assert_array_equal(windows[0].reshape(4, 2, 3, 3), x[0, :4, :2, :3])
    np.testing.assert_array_equal(window_reverse(windows, (4, 2, 3), (2, 8, 4, 6)), x)


@pytest.fixture(scope="module")
def swin_blocks():
    """Plain and shifted 8^3 blocks (window 4, shift 2) with one forward function each."""
    x = jnp.asarray(np.random.default_rng(0).normal(size=(1, 8, 8, 8, 8)), jnp.float32)
    blocks = {}
    for shifted in (False, True):
        block = SwinBlock3D(num_heads=2, window=4, shifted=shifted)
        params = _random_variables(lambda k, x: block.init(k, x, False), x, seed=1)
        blocks[shifted] = jax.jit(lambda x, block=block, params=params: block.apply(params, x, False))
    return x, blocks


def _influences(forward, x, src, dst):
    """Does perturbing token ``src`` change the output at token ``dst``?"""
    bump = jnp.linspace(-3.0, 3.0, x.shape[-1])  # not constant over channels (LayerNorm removes that)
    return not np.allclose(forward(x)[(0, *dst)], forward(x.at[(0, *src)].add(bump))[(0, *dst)], atol=1e-6)


def test_swin_attention_stays_inside_its_window(swin_blocks):
    x, blocks = swin_blocks
    plain, shifted = blocks[False], blocks[True]
    # plain windows [0, 4) and [4, 8) per axis
    assert _influences(plain, x, (3, 3, 3), (0, 0, 0))
    assert not _influences(plain, x, (4, 0, 0), (0, 0, 0))
    # shifted by 2: windows [2, 6) and {6, 7, 0, 1}; the wrap-around is masked, so token 0
    # sees only {0, 1}^3 and not 6, 7 (cyclically adjacent in the rolled grid), nor 2.
    assert _influences(shifted, x, (1, 1, 1), (0, 0, 0))
    assert not _influences(shifted, x, (7, 7, 7), (0, 0, 0))
    assert not _influences(shifted, x, (2, 0, 0), (0, 0, 0))
    assert _influences(shifted, x, (2, 2, 2), (5, 5, 5))
    assert not _influences(shifted, x, (1, 1, 1), (5, 5, 5))


def test_swin_padded_tokens_are_not_attended():
    # A 6-token axis with window 4 is padded to 8: windows [0, 4) and [4, 6) + 2 padding.
    # If padding is masked, tokens 4, 5 see exactly what they see in a 2-token grid of just
    # them (window 2, same relative-position table rows), and tokens 0..3 what they see alone.
    x = jnp.asarray(np.random.default_rng(3).normal(size=(1, 6, 4, 4, 8)), jnp.float32)
    block = SwinBlock3D(num_heads=2, window=4)
    params = _random_variables(lambda k, x: block.init(k, x, False), x, seed=4)
    forward = jax.jit(lambda x: block.apply(params, x, False))
    full = forward(x)
    np.testing.assert_allclose(full[:, 4:], forward(x[:, 4:]), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(full[:, :4], forward(x[:, :4]), rtol=1e-5, atol=1e-5)


def test_downsample_mask_matches_a_loop():
    rng = np.random.default_rng(0)
    m = rng.random((1, 9, 7, 5)) < 0.1
    for s in (2, 3, 4):
        got = np.asarray(downsample_mask(jnp.asarray(m), s))
        cells = [-(-n // s) for n in m.shape[1:]]
        want = np.zeros((1, *cells), bool)
        for i, j, k in itertools.product(*map(range, cells)):
            want[0, i, j, k] = m[0, i * s:(i + 1) * s, j * s:(j + 1) * s, k * s:(k + 1) * s].any()
        np.testing.assert_array_equal(got, want)
