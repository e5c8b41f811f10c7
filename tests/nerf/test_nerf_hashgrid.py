"""Hash encoding against an independent float64 numpy reference (dense and hashed levels)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.nerf import hashgrid

# (n_levels, F, log2 T, N_min, b): level kinds noted per config.
CONFIGS = {
    # scales 3, 7, 15, 31 -> res 4, 8, 16, 32: dense, dense, hashed, hashed (T = 1024)
    "pow2": hashgrid.HashGridConfig(4, 2, 10, 4, 2.0),
    # res 3 (27 vertices in a 32-entry table), 6 (216, dense), then hashed (T = 256)
    "odd": hashgrid.HashGridConfig(5, 3, 8, 3, 1.7),
}

PRIMES = (1, 2654435761, 805459861)

encode = jax.jit(hashgrid.encode, static_argnums=1)


def reference_encode(table: np.ndarray, n_levels, n_features, log2_t, n_min, b, x: np.ndarray):
    """Straightforward per-level, per-corner float64 implementation of the spec."""
    table = np.asarray(table, np.float64)
    out = np.zeros((x.shape[0], n_levels, n_features))
    row0 = 0
    for level in range(n_levels):
        scale = 2.0 ** (level * math.log2(b)) * n_min - 1.0
        res = math.ceil(scale) + 1
        size = min(-(-(res**3) // 8) * 8, 2**log2_t)
        dense = res**3 <= size
        pos = x.astype(np.float64) * scale + 0.5
        cell = np.floor(pos).astype(np.int64)
        frac = pos - cell
        for dz in (0, 1):
            for dy in (0, 1):
                for dx in (0, 1):
                    v = cell + np.array([dx, dy, dz])
                    if dense:
                        idx = (v[:, 0] + v[:, 1] * res + v[:, 2] * res * res) % size
                    else:
                        h = np.zeros(len(v), np.int64)
                        for axis in range(3):
                            h ^= (v[:, axis] * PRIMES[axis]) % (1 << 32)
                        idx = h % size
                    w = np.ones(len(v))
                    for axis, d in enumerate((dx, dy, dz)):
                        w *= frac[:, axis] if d else 1.0 - frac[:, axis]
                    out[:, level] += w[:, None] * table[row0 + idx]
        row0 += size
    assert row0 == table.shape[0]
    return out.reshape(x.shape[0], -1)


def _args(config):
    return (
        config.n_levels,
        config.n_features,
        config.log2_table_size,
        config.base_resolution,
        config.per_level_scale,
    )


def test_level_layout_pow2():
    config = CONFIGS["pow2"]
    np.testing.assert_array_equal(config.level_resolutions(), [4, 8, 16, 32])
    np.testing.assert_array_equal(config.level_table_sizes(), [64, 512, 1024, 1024])
    np.testing.assert_array_equal(config.level_is_dense(), [True, True, False, False])
    assert config.n_entries == 64 + 512 + 2048


def test_level_layout_pads_dense_tables_to_multiple_of_8():
    config = CONFIGS["odd"]
    assert config.level_resolutions()[0] == 3
    assert config.level_table_sizes()[0] == 32  # 27 vertices rounded up to 32 entries
    assert config.level_is_dense()[:2].tolist() == [True, True]
    assert not config.level_is_dense()[2:].any()


def test_from_finest_reaches_finest_resolution():
    config = hashgrid.HashGridConfig.from_finest(
        n_levels=16, n_features=2, log2_table_size=15, base_resolution=16, finest_resolution=2048
    )
    assert config.level_scales()[-1] == pytest.approx(2047.0, rel=1e-5)
    assert config.per_level_scale == pytest.approx(math.exp(math.log(2048 / 16) / 15))


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_encode_matches_float64_reference(name):
    config = CONFIGS[name]
    rng = np.random.default_rng(0)
    table = rng.normal(size=(config.n_entries, config.n_features)).astype(np.float32)
    random_points = rng.uniform(size=(200, 3))
    # Cell boundaries and faces: x * scale + 0.5 integral on some level, and 0 / 1 faces.
    scale1 = config.level_scales()[1]
    special = np.array(
        [
            [0.0, 0.0, 0.0],
            [1.0, 1.0, 1.0],
            [0.5, 0.25, 0.75],
            [1.0, 0.0, 0.5],
            [(2 - 0.5) / scale1, (1 - 0.5) / scale1, 1.0],
            [1 / 3, 2 / 3, 0.999999],
        ]
    )
    x = np.concatenate([random_points, special]).astype(np.float32)
    got = np.asarray(encode(jnp.asarray(table), config, x))
    want = reference_encode(table, *_args(config), x)
    np.testing.assert_allclose(got, want, atol=2e-5, rtol=1e-5)


def test_encode_is_continuous_across_cell_boundaries():
    config = CONFIGS["odd"]
    table = np.random.default_rng(1).normal(size=(config.n_entries, config.n_features))
    table = jnp.asarray(table, jnp.float32)
    scale = config.level_scales()[2]
    boundary = np.float32((3 - 0.5) / scale)  # a vertex plane of level 2
    eps = 1e-4
    x = np.array(
        [[boundary - eps, 0.3, 0.6], [boundary, 0.3, 0.6], [boundary + eps, 0.3, 0.6]],
        np.float32,
    )
    f = np.asarray(encode(table, config, x))
    # Lipschitz bound: |df/dx| <= scale * 2 max|table| per axis; eps steps stay close.
    bound = 2 * eps * config.level_scales()[-1] * 2 * float(jnp.abs(table).max())
    assert np.abs(f[0] - f[1]).max() < bound
    assert np.abs(f[2] - f[1]).max() < bound


def test_encode_gradient_equals_one_hot_response():
    config = CONFIGS["pow2"]
    rng = np.random.default_rng(2)
    table = jnp.asarray(rng.normal(size=(config.n_entries, config.n_features)), jnp.float32)
    x = jnp.asarray(rng.uniform(size=(16, 3)), jnp.float32)
    weights = jnp.asarray(rng.normal(size=(16, config.output_dim)), jnp.float32)

    @jax.jit
    def loss(t):
        return jnp.sum(hashgrid.encode(t, config, x) * weights)

    grad = np.asarray(jax.grad(loss)(table))
    # The encoding is linear in the table: the gradient row of an entry equals the loss of a
    # one-hot table.
    touched = np.flatnonzero(np.abs(grad).sum(1) > 0)[:5]
    for row in touched:
        onehot = np.zeros(table.shape, np.float32)
        onehot[row, 1] = 1.0
        assert float(loss(jnp.asarray(onehot))) == pytest.approx(grad[row, 1], rel=1e-4, abs=1e-6)


def test_encode_rejects_wrong_table_shape():
    config = CONFIGS["pow2"]
    with pytest.raises(ValueError, match="expected shape"):
        hashgrid.encode(jnp.zeros((10, 2)), config, jnp.zeros((1, 3)))
