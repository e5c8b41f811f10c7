"""Conv3D / conv3d: every lowering against lax (forward and gradients), lax against float64 numpy."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.models.conv3d import (LOWERINGS, Conv3D, choose_lowering, conv3d, remat_call,
                                       resolve_padding)

# (input shape (B, D, H, W, C_in), kernel (kd, kh, kw), C_out, strides, padding): non-cubic
# grids, even and odd sizes, 1/3/4/7 kernels, mixed strides, explicit asymmetric padding.
CASES = [
    ((2, 9, 7, 6, 5), (3, 3, 3), 6, (1, 1, 1), "SAME"),
    ((1, 10, 9, 8, 3), (3, 3, 3), 4, (2, 1, 2), "SAME"),
    ((1, 9, 8, 7, 4), (5, 5, 5), 5, (2, 2, 2), 2),
    ((1, 8, 12, 4, 4), (4, 4, 4), 3, (4, 4, 4), "VALID"),
    ((1, 6, 5, 7, 4), (1, 1, 1), 6, (1, 1, 1), "SAME"),
    ((1, 7, 6, 5, 3), (3, 2, 1), 4, (1, 2, 3), ((1, 2), (0, 1), (2, 0))),
]
F32_LOWERINGS = ("conv2d", "im2col", "tapsum")


def _rel(a, b):
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))


def _numpy_conv(x, k, strides, pads):
    """Float64 direct cross-correlation, the oracle for lax's padding and stride semantics."""
    x = np.pad(np.asarray(x, np.float64), [(0, 0), *pads, (0, 0)])
    k = np.asarray(k, np.float64)
    kd, kh, kw = k.shape[:3]
    out = [(n - kk) // s + 1 for n, kk, s in zip(x.shape[1:4], k.shape[:3], strides)]
    y = np.zeros((x.shape[0], *out, k.shape[-1]))
    for i in range(kd):
        for j in range(kh):
            for l in range(kw):
                patch = x[:, i:i + strides[0] * (out[0] - 1) + 1:strides[0],
                          j:j + strides[1] * (out[1] - 1) + 1:strides[1],
                          l:l + strides[2] * (out[2] - 1) + 1:strides[2]]
                y += patch @ k[i, j, l]
    return y


def _case_arrays(case, seed=0):
    shape, ksize, c_out, _, _ = case
    rng = np.random.default_rng(seed)
    x = rng.normal(size=shape).astype(np.float32)
    k = rng.normal(size=ksize + (shape[-1], c_out)) / np.sqrt(np.prod(ksize) * shape[-1])
    return jnp.asarray(x), jnp.asarray(k, jnp.float32)


def _cases_for(lowering):
    """Case indices a lowering is checked on: "tapsum" is meant for 3^3-sized kernels (its
    graph has one slice per tap), the others get every case."""
    return [i for i, case in enumerate(CASES) if lowering != "tapsum" or np.prod(case[1]) <= 27]


def _all_cases(lowering, indices):
    """Per case: (x, k, y, r, (dx, dk)) for the loss sum(r * y), all cases in one jit."""
    cases = [CASES[i] for i in indices]
    inputs = [_case_arrays(case) for case in cases]

    @jax.jit
    def run(inputs):
        out = []
        for case, (x, k) in zip(cases, inputs):
            _, _, _, strides, padding = case
            y, vjp = jax.vjp(lambda x, k: conv3d(x, k, strides, padding, lowering), x, k)
            r = jax.random.normal(jax.random.key(7), y.shape)
            out.append((x, k, y, r, vjp(r)))
        return out

    return run(inputs)


@pytest.fixture(scope="module")
def lax_results():
    return _all_cases("lax", range(len(CASES)))


@pytest.mark.parametrize("index", range(len(CASES)))
def test_lax_matches_float64_numpy(index, lax_results):
    shape, ksize, _, strides, padding = CASES[index]
    x, k, y, _, _ = lax_results[index]
    pads = resolve_padding(padding, shape[1:4], ksize, strides)
    np.testing.assert_allclose(y, _numpy_conv(x, k, strides, pads), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("lowering", F32_LOWERINGS + ("im2col_bf16",))
def test_lowering_matches_lax_forward_and_gradient(lowering, lax_results):
    # f32 lowerings to 1e-4 relative; bf16 operands (8-bit mantissa) to 1e-2.
    tol = 1e-2 if lowering == "im2col_bf16" else 1e-4
    indices = _cases_for(lowering)
    for i, got in zip(indices, _all_cases(lowering, indices)):
        case, ref = CASES[i], lax_results[i]
        y_ref, (dx_ref, dk_ref) = ref[2], ref[4]
        y, (dx, dk) = got[2], got[4]
        assert y.shape == y_ref.shape and y.dtype == jnp.float32
        assert dx.dtype == jnp.float32 and dk.dtype == jnp.float32
        for value, want in ((y, y_ref), (dx, dx_ref), (dk, dk_ref)):
            assert _rel(value, want) < tol, (case, lowering, _rel(value, want))


def test_lowerings_jit_and_second_use_agree():
    x, k = _case_arrays(CASES[0], seed=3)
    ref = conv3d(x, k, 1, "SAME", "lax")
    for lowering in F32_LOWERINGS:
        got = jax.jit(lambda x, k: conv3d(x, k, 1, "SAME", lowering))(x, k)
        assert _rel(got, ref) < 1e-4


def test_module_matches_flax_conv_and_has_its_params():
    x = jnp.asarray(np.random.default_rng(1).normal(size=(1, 6, 5, 4, 3)), jnp.float32)
    ours = Conv3D(7, (3, 3, 3), (1, 2, 1), "SAME", lowering="im2col")
    theirs = nn.Conv(7, (3, 3, 3), (1, 2, 1), "SAME")
    shapes = jax.tree.map(lambda p: p.shape, jax.eval_shape(ours.init, jax.random.key(0), x))
    assert shapes == jax.tree.map(lambda p: p.shape, jax.eval_shape(theirs.init, jax.random.key(0), x))
    assert shapes == {"params": {"kernel": (3, 3, 3, 3, 7), "bias": (7,)}}
    rng = np.random.default_rng(2)
    params = jax.tree.map(lambda s: jnp.asarray(rng.normal(size=s), jnp.float32), shapes,
                          is_leaf=lambda s: isinstance(s, tuple))
    got, want = jax.jit(lambda p, x: (ours.apply(p, x), theirs.apply(p, x)))(params, x)
    assert _rel(got, want) < 1e-5
    no_bias = jax.eval_shape(Conv3D(7, 1, use_bias=False).init, jax.random.key(0), x)
    assert jax.tree.map(lambda p: p.shape, no_bias) == {"params": {"kernel": (1, 1, 1, 3, 7)}}


def test_auto_rule():
    k3, one = (3, 3, 3), (1, 1, 1)
    for mixed in (False, True):
        assert choose_lowering(256, 256, k3, one, mixed_precision=mixed, backend="gpu") == "lax"
        assert choose_lowering(256, 8, k3, one, mixed_precision=mixed, backend="cpu") == "tapsum"
    for c in (4, 16, 64, 256, 512):
        for strides in (one, (2, 2, 2)):
            for kernel in (k3, one):
                # mixed precision is never chosen unless asked for
                assert "bf16" not in choose_lowering(c, c, kernel, strides, backend="cpu")
    assert choose_lowering(256, 256, k3, one, mixed_precision=True, backend="cpu") == "im2col_bf16"
    assert choose_lowering(4, 64, (7, 7, 7), (2, 2, 2), backend="cpu") == "conv2d"
    # tapsum's taps * C_out intermediate: never for a 7^3 stem or few input channels
    assert choose_lowering(4, 8, (7, 7, 7), (2, 2, 2), backend="cpu") == "conv2d"
    assert choose_lowering(8, 8, k3, one, backend="cpu") == "conv2d"
    assert choose_lowering(32, 8, k3, (2, 2, 2), backend="cpu") == "conv2d"
    assert choose_lowering(64, 256, one, one, backend="cpu") == "im2col"


def test_bad_input_raises():
    x = jnp.zeros((1, 4, 4, 4, 3))
    with pytest.raises(ValueError, match="channels"):
        conv3d(x, jnp.zeros((3, 3, 3, 2, 4)))
    with pytest.raises(ValueError, match="lowering"):
        conv3d(x, jnp.zeros((3, 3, 3, 3, 4)), lowering="winograd")
    with pytest.raises(ValueError, match="smaller than the kernel"):
        conv3d(x, jnp.zeros((7, 7, 7, 3, 4)), padding="VALID")
    with pytest.raises(ValueError, match="expected x"):
        conv3d(jnp.zeros((4, 4, 4, 3)), jnp.zeros((3, 3, 3, 3, 4)))
    with pytest.raises(ValueError, match="padding"):
        conv3d(x, jnp.zeros((3, 3, 3, 3, 4)), padding="FULL")
    assert set(LOWERINGS) == {"auto", "lax", "conv2d", "im2col", "im2col_bf16", "tapsum"}


class _Block(nn.Module):
    """Three conv + BatchNorm + ReLU layers: activation-heavy, few parameters."""

    @nn.compact
    def __call__(self, x, train):
        for _ in range(3):
            x = Conv3D(x.shape[-1], lowering="lax")(x)
            x = nn.relu(nn.BatchNorm(use_running_average=not train)(x))
        return x


class _Net(nn.Module):
    remat: bool

    @nn.compact
    def __call__(self, x, train):
        for i in range(4):
            block = _Block(name=f"block{i}")
            x = remat_call(block, train, x) if self.remat else block(x, train)
        return x


def test_remat_call_same_gradients_and_state_fewer_temporaries():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(1, 16, 16, 16, 16)), jnp.float32)
    variables = jax.eval_shape(lambda k, x: _Net(False).init(k, x, False), jax.random.key(0), x)
    rng = np.random.default_rng(1)
    variables = jax.tree.map(lambda s: jnp.asarray(rng.normal(size=s.shape) * 0.1 + 1, jnp.float32), variables)
    results, temps = [], []
    for remat in (False, True):
        def loss(params, remat=remat):
            y, state = _Net(remat).apply({**variables, "params": params}, x, True, mutable=["batch_stats"])
            return jnp.mean(y ** 2), state

        step = jax.jit(jax.grad(loss, has_aux=True)).lower(variables["params"]).compile()
        temps.append(step.memory_analysis().temp_size_in_bytes)
        results.append(step(variables["params"]))
    for a, b in zip(jax.tree.leaves(results[0]), jax.tree.leaves(results[1])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # 12 stored conv activations become 4 block inputs + one block's recomputation
    assert temps[1] < 0.6 * temps[0], temps
