"""instant-ngp snapshot layout: round trips through our exporter (no real snapshot exists here).

The snapshots are written by `export_snapshot` in the documented layout, then read back by
the importer: density at random points must agree within fp16 tolerance.
"""

import gzip
import math

import jax
import jax.numpy as jnp
import msgpack
import numpy as np
import pytest

from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import hashgrid, ngp_snapshot

GRID = hashgrid.HashGridConfig.from_finest(
    n_levels=8, n_features=2, log2_table_size=12, base_resolution=8, finest_resolution=256
)
BOX = ([-1.2, -0.8, 0.0], [1.0, 0.9, 1.1])


@pytest.fixture(scope="module")
def field():
    config = field_lib.FieldConfig(GRID, field_lib.FieldFrame.enclosing(*BOX, margin=0.05), width=32)
    params = field_lib.init_field(jax.random.PRNGKey(0), config)
    params["hash"] = 0.5 * jax.random.normal(jax.random.PRNGKey(1), params["hash"].shape)
    return config, params


_geometry = jax.jit(lambda p, c, x: field_lib.geometry(p, c, x), static_argnums=1)
_evaluate = jax.jit(lambda p, c, x, d: field_lib.evaluate(p, c, x, d), static_argnums=1)


def _points(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.uniform(BOX[0], BOX[1], size=(n, 3)), jnp.float32)


def _assert_same_field(a_config, a_params, b_config, b_params):
    x = _points()
    d = jnp.asarray(np.random.default_rng(1).normal(size=(len(x), 3)), jnp.float32)
    d = d / jnp.linalg.norm(d, axis=1, keepdims=True)
    s0, c0 = _evaluate(a_params, a_config, x, d)
    s1, c1 = _evaluate(b_params, b_config, x, d)
    # fp16 parameters: relative error ~1e-3 of each weight; log density within a few 1e-3.
    np.testing.assert_allclose(np.log(np.asarray(s1)), np.log(np.asarray(s0)), atol=1e-2)
    np.testing.assert_allclose(np.asarray(c1), np.asarray(c0), atol=5e-3)


@pytest.mark.parametrize(
    "suffix,compression,padding",
    [(".msgpack", "none", 16), (".ingp", "gzip", 16), (".ingp", "gzip", 8), (".msgpack", "zlib", 8)],
)
def test_round_trip(tmp_path, field, suffix, compression, padding):
    config, params = field
    path = str(tmp_path / f"snap{suffix}")
    ngp_snapshot.export_snapshot(path, params, config, padding=padding, compression=compression, density_grid=False)
    raw = open(path, "rb").read()
    assert (raw[:2] == b"\x1f\x8b") == (compression == "gzip")
    imported = ngp_snapshot.import_snapshot(path)
    assert imported.padding == padding
    assert imported.info["layout_matched"] == f"padding {padding}"
    assert imported.field_config == config
    _assert_same_field(config, params, imported.field_config, imported.params)


def test_layout_sizes_for_the_nerf_rpn_era_config():
    # 16 levels x 2 features, 2^19, 64 wide, aabb_scale 1: the numbers of the notes.
    grid = hashgrid.HashGridConfig.from_finest(
        n_levels=16, n_features=2, log2_table_size=19, base_resolution=16, finest_resolution=2048
    )
    config = field_lib.FieldConfig(grid, field_lib.FieldFrame(0.33, (0.5, 0.5, 0.5)), width=64)
    mlp16 = 64 * 32 + 16 * 64 + 64 * 32 + 64 * 64 + 16 * 64
    assert ngp_snapshot.n_params_expected(config, 16) == mlp16 + grid.n_params
    assert ngp_snapshot.n_params_expected(config, 8) == mlp16 - 8 * 64 + grid.n_params


def test_per_level_scale_recomputed_when_absent(tmp_path, field):
    _, params = field
    b = math.exp(math.log(2048.0 / 8) / 7)
    grid = hashgrid.HashGridConfig(8, 2, 12, 8, b)
    config = field_lib.FieldConfig(grid, field_lib.FieldFrame.enclosing(*BOX), width=32)
    params = {**params, "hash": jnp.zeros((grid.n_entries, 2))}
    path = str(tmp_path / "s.ingp")
    snap = ngp_snapshot.export_snapshot(path, params, config, density_grid=False, write_per_level_scale=False)
    assert "per_level_scale" not in snap["encoding"]
    imported = ngp_snapshot.import_snapshot(path)
    assert imported.info["per_level_scale_source"].startswith("recomputed")
    assert imported.field_config.grid.per_level_scale == pytest.approx(b, rel=1e-12)


def test_density_grid_is_written_in_morton_order(tmp_path, field):
    config, params = field
    path = str(tmp_path / "s.ingp")
    ngp_snapshot.export_snapshot(path, params, config, density_grid=True)
    imported = ngp_snapshot.import_snapshot(path)
    grid = imported.density_grid
    assert grid.shape == (1, 128, 128, 128)
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 128, size=(20, 3))
    q = (cells + 0.5) / 128  # cell centres in instant-ngp's unit cube (aabb_scale 1)
    world = config.frame.field_to_world(q).astype(np.float32)
    sigma, _ = _geometry(params, config, jnp.asarray(world))
    want = np.asarray(sigma) * ngp_snapshot.min_step(0)
    got = grid[0, cells[:, 0], cells[:, 1], cells[:, 2]]
    np.testing.assert_allclose(got, want, rtol=2e-3, atol=1e-6)


def test_morton_matches_bit_interleaving():
    rng = np.random.default_rng(0)
    xyz = rng.integers(0, 1024, size=(100, 3))
    naive = []
    for x, y, z in xyz:
        code = 0
        for bit in range(10):
            code |= ((int(x) >> bit) & 1) << (3 * bit)
            code |= ((int(y) >> bit) & 1) << (3 * bit + 1)
            code |= ((int(z) >> bit) & 1) << (3 * bit + 2)
        naive.append(code)
    np.testing.assert_array_equal(ngp_snapshot.morton3d(xyz[:, 0], xyz[:, 1], xyz[:, 2]), naive)


def _rewrite(path, mutate):
    snap = msgpack.unpackb(gzip.decompress(open(path, "rb").read()), raw=False)
    mutate(snap)
    with open(path, "wb") as f:
        f.write(gzip.compress(msgpack.packb(snap, use_bin_type=True)))


def test_wrong_n_params_names_both_expected_layouts(tmp_path, field):
    config, params = field
    path = str(tmp_path / "s.ingp")
    ngp_snapshot.export_snapshot(path, params, config, density_grid=False)

    def truncate(snap):
        snap["snapshot"]["params_binary"] = snap["snapshot"]["params_binary"][:-64]
        snap["snapshot"]["n_params"] -= 32

    _rewrite(path, truncate)
    with pytest.raises(ValueError, match=r"expected \d+ \(padding 16\) or \d+ \(padding 8\)"):
        ngp_snapshot.import_snapshot(path)


def test_unknown_encoding_and_corrupt_files(tmp_path, field):
    config, params = field
    path = str(tmp_path / "s.ingp")
    ngp_snapshot.export_snapshot(path, params, config, density_grid=False)
    _rewrite(path, lambda s: s["encoding"].update(otype="Frequency"))
    with pytest.raises(ValueError, match="expected 'HashGrid'"):
        ngp_snapshot.import_snapshot(path)
    bad = tmp_path / "bad.ingp"
    bad.write_bytes(gzip.compress(b"not msgpack at all")[:-6])
    with pytest.raises(ValueError, match="corrupt compressed stream|not a msgpack"):
        ngp_snapshot.import_snapshot(str(bad))
    junk = tmp_path / "junk.msgpack"
    junk.write_bytes(msgpack.packb([1, 2, 3]))
    with pytest.raises(ValueError, match="msgpack map"):
        ngp_snapshot.import_snapshot(str(junk))
