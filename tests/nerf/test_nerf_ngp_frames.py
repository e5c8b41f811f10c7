"""instant-ngp frames and snapshot layouts, checked against instant-ngp's own rules.

Every snapshot here is assembled by hand in this file from the layout rules (tiny-cuda-nn's
parameter order and padding, instant-ngp's snapshot keys), never by our exporter, and every
expected value is written from instant-ngp's formulas:

  rv = p * scale + offset (offset in world order), q = (rv.y, rv.z, rv.x)   nerf_loader.h
  u = (q - (0.5 - a / 2)) / a, a = aabb_scale                                testbed_nerf.cu

The analytic field: level 0 of the hash grid is dense, and its first feature at vertex
(i, j, k) is sum_axis c_axis * (index_axis - 0.5) / scale_0, so trilinear interpolation gives
exactly c . u; the density MLP passes that feature through (ReLU, u >= 0) to log density:
sigma(p) = exp(c . u(p)). All other levels and the colour MLP are zero, so the colour is the
activation at 0: sigmoid(0) = 0.5 for LDR datasets, exp(0) = 1 when ``is_hdr``.
"""

import gzip
import math
import zlib

import jax
import jax.numpy as jnp
import msgpack
import numpy as np
import pytest

from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import hashgrid, ngp_snapshot

C = np.array([1.0, 2.0, 3.0])  # log density = C . u
WIDTH = 16  # MLP width of the hand-made snapshots (a multiple of 16 like FullyFusedMLP)


def _next_multiple(v, m):
    return -(-v // m) * m


def _levels(n_levels, base, log2_t, b):
    """[(scale_l, res_l, T_l)] from tiny-cuda-nn's rules (float32 scale like its kernels)."""
    out = []
    for level in range(n_levels):
        scale = float(np.float32(np.exp2(np.float32(level) * np.float32(np.log2(np.float32(b))))
                                 * np.float32(base)) - np.float32(1.0))
        res = math.ceil(scale) + 1
        out.append((scale, res, min(_next_multiple(res**3, 8), 2**log2_t)))
    return out


def _analytic_tables(levels, n_features):
    """Concatenated (sum T_l, F) table: level 0 dense with feature 0 = C . u, the rest 0."""
    scale0, res0, t0 = levels[0]
    assert res0**3 <= t0, "level 0 must be dense for the analytic field"
    tables = [np.zeros((t, n_features)) for _, _, t in levels]
    idx = np.arange(res0**3)
    i, j, k = idx % res0, (idx // res0) % res0, idx // (res0 * res0)  # dense index i + j res + k res^2
    tables[0][idx, 0] = (C[0] * (i - 0.5) + C[1] * (j - 0.5) + C[2] * (k - 0.5)) / scale0
    return np.concatenate(tables)


def _morton(x, y, z):
    code = 0
    for bit in range(7):
        code |= ((x >> bit) & 1) << (3 * bit)
        code |= ((y >> bit) & 1) << (3 * bit + 1)
        code |= ((z >> bit) & 1) << (3 * bit + 2)
    return code


def _snapshot(*, n_levels=4, n_features=2, log2_t=10, base=8, padding=16, params_type="__half",
              scale=0.33, offset=(0.5, 0.5, 0.5), aabb_scale=1, density_grid=None, is_hdr=False,
              n_features_key=False):
    """A snapshot dict in instant-ngp's layout, built from the rules (see the module docstring)."""
    b = math.exp(math.log(2048.0 * aabb_scale / base) / (n_levels - 1))
    levels = _levels(n_levels, base, log2_t, b)
    enc_width = n_levels * n_features
    d_in = _next_multiple(enc_width, padding)
    d_out = _next_multiple(16, padding)
    # Density MLP, row-major (out, in): hidden unit 0 <- feature 0 of level 0; output 0 <- unit 0.
    w0 = np.zeros((WIDTH, d_in))
    w0[0, 0] = 1.0
    w1 = np.zeros((d_out, WIDTH))
    w1[0, 0] = 1.0
    c_in = _next_multiple(d_out + 16, padding)
    colour = [np.zeros((WIDTH, c_in)), np.zeros((WIDTH, WIDTH)),
              np.zeros((_next_multiple(3, padding), WIDTH))]
    table = _analytic_tables(levels, n_features)
    flat = np.concatenate([w0.ravel(), w1.ravel()] + [c.ravel() for c in colour] + [table.ravel()])
    dtype = {"__half": "<f2", "float": "<f4"}[params_type]
    encoding = {"otype": "HashGrid", "n_features_per_level": n_features, "log2_hashmap_size": log2_t,
                "base_resolution": base}
    if n_features_key:
        encoding["n_features"] = enc_width
    else:
        encoding["n_levels"] = n_levels
    snap = {
        "version": 1, "mode": "nerf", "n_params": int(flat.size), "params_type": params_type,
        "params_binary": flat.astype(dtype).tobytes(), "density_grid_size": 128,
        "density_grid_binary": b"" if density_grid is None else density_grid,
        "training_step": 100, "loss": 0.01,
        "nerf": {"aabb_scale": aabb_scale,
                 "dataset": {"scale": scale, "offset": list(offset), "aabb_scale": aabb_scale,
                             "is_hdr": is_hdr, "from_mitsuba": False}},
    }
    mlp = {"otype": "FullyFusedMLP", "activation": "ReLU", "output_activation": "None", "n_neurons": WIDTH}
    return {
        "encoding": encoding,
        "network": {**mlp, "n_hidden_layers": 1},
        "rgb_network": {**mlp, "n_hidden_layers": 2},
        "dir_encoding": {"otype": "Composite", "nested": [
            {"n_dims_to_encode": 3, "otype": "SphericalHarmonics", "degree": 4}, {"otype": "Identity"}]},
        "snapshot": snap,
    }


def _write(path, snap, framing):
    data = msgpack.packb(snap, use_bin_type=True)
    data = {"gzip": gzip.compress, "zlib": zlib.compress, "raw": lambda d: d}[framing](data)
    path.write_bytes(data)
    return str(path)


def _unit(p, scale, offset, a):
    """instant-ngp's network input of world points p (the formula, float64)."""
    rv = np.asarray(p, np.float64) * scale + np.asarray(offset, np.float64)
    q = rv[..., (1, 2, 0)]
    return (q - (0.5 - a / 2.0)) / a


def _world(u, scale, offset, a):
    """The inverse of `_unit`, from the same formula."""
    q = np.asarray(u, np.float64) * a + (0.5 - a / 2.0)
    rv = q[..., (2, 0, 1)]
    return (rv - np.asarray(offset, np.float64)) / scale


def _sigma_rgb(imported, points):
    config = imported.field_config
    x = jnp.asarray(points, jnp.float32)
    d = jnp.tile(jnp.asarray([[0.0, 0.0, 1.0]]), (len(points), 1))
    sigma, rgb = field_lib.evaluate(imported.params, config, x, d)
    return np.asarray(sigma, np.float64), np.asarray(rgb, np.float64)


def test_hand_computed_network_input(tmp_path):
    # scale 0.25, offset (0.4, 0.55, 0.5) (world order), aabb_scale 2, p = (1, -2, 0.4):
    # rv = (0.25 + 0.4, -0.5 + 0.55, 0.1 + 0.5) = (0.65, 0.05, 0.6); q = (0.05, 0.6, 0.65);
    # the cube is [-0.5, 1.5]^3, so u = (q + 0.5) / 2 = (0.275, 0.55, 0.575).
    path = _write(tmp_path / "s.msgpack", _snapshot(scale=0.25, offset=(0.4, 0.55, 0.5), aabb_scale=2,
                                                    params_type="float"), "raw")
    imported = ngp_snapshot.import_snapshot(path)
    p = np.array([[1.0, -2.0, 0.4]])
    u = np.asarray(imported.field_config.frame.world_to_unit(jnp.asarray(p, jnp.float32)))
    np.testing.assert_allclose(u, [[0.275, 0.55, 0.575]], atol=1e-6)
    sigma, rgb = _sigma_rgb(imported, p)
    np.testing.assert_allclose(sigma, [math.exp(0.275 + 2 * 0.55 + 3 * 0.575)], rtol=1e-5)
    np.testing.assert_allclose(rgb, 0.5, atol=1e-6)  # LDR dataset: logistic colour
    assert imported.info["offset_world_order"] == pytest.approx([0.4, 0.55, 0.5])
    # The per-level scale instant-ngp recomputes without per_level_scale (testbed.cu).
    assert imported.info["per_level_scale"] == pytest.approx(math.exp(math.log(2048.0 * 2 / 8) / 3))


@pytest.mark.parametrize("scale,offset,aabb_scale", [
    (0.33, (0.5, 0.5, 0.5), 1),
    (0.5, (0.4, 0.55, 0.5), 1),
    (0.12, (-0.3, 0.9, 0.2), 2),
    (0.02, (1.5, -2.0, 0.7), 8),
    (0.7, (0.1, 0.35, -4.0), 32),
    (0.004, (3.0, 0.45, 12.5), 128),
])
def test_analytic_density_under_scales_offsets_aabb_scales(tmp_path, scale, offset, aabb_scale):
    path = _write(tmp_path / "s.ingp", _snapshot(scale=scale, offset=offset, aabb_scale=aabb_scale), "gzip")
    imported = ngp_snapshot.import_snapshot(path)
    rng = np.random.default_rng(aabb_scale)
    # Inside the cube, away from the upper face (whose last cell reaches past the dense table).
    u = rng.uniform(0.02, 0.9, size=(400, 3))
    p = _world(u, scale, offset, aabb_scale)
    # The formula's own inverse.
    np.testing.assert_allclose(_unit(p, scale, offset, aabb_scale), u, atol=1e-12)
    sigma, _ = _sigma_rgb(imported, p)
    # fp16 table values (|value| <= 6): log density within ~5e-3; float32 world points at
    # aabb_scale 128 add ~1e-5.
    np.testing.assert_allclose(np.log(sigma), u @ C, atol=1e-2)
    # Outside the cube (u_0 > 1 on instant-ngp's first axis = world y) the density is zero.
    u_out = u.copy()
    u_out[:, 0] = rng.uniform(1.02, 1.5, size=len(u))
    sigma_out, _ = _sigma_rgb(imported, _world(u_out, scale, offset, aabb_scale))
    assert (sigma_out == 0).all()


def test_offset_is_world_order_not_cycled(tmp_path):
    # The issue's case: scale 0.5, offset (0.4, 0.55, 0.5). Reading the offset in the cycled
    # order would shift instant-ngp's first axis by 0.4 - 0.55 and the others likewise.
    scale, offset = 0.5, (0.4, 0.55, 0.5)
    imported = ngp_snapshot.import_snapshot(
        _write(tmp_path / "s.ingp", _snapshot(scale=scale, offset=offset, params_type="float"), "gzip"))
    u = np.random.default_rng(0).uniform(0.05, 0.9, size=(200, 3))
    sigma, _ = _sigma_rgb(imported, _world(u, scale, offset, 1))
    np.testing.assert_allclose(np.log(sigma), u @ C, atol=1e-4)
    assert imported.field_config.frame.offset == pytest.approx((0.55, 0.5, 0.4))  # cycled for FieldFrame


@pytest.mark.parametrize("case", [
    dict(framing="gzip", params_type="__half", padding=16, n_features=2, n_levels=16, log2_t=12, grid=True),
    dict(framing="zlib", params_type="float", padding=8, n_features=1, n_levels=4, log2_t=10, grid=False,
         n_features_key=True),
    dict(framing="raw", params_type="__half", padding=8, n_features=4, n_levels=8, log2_t=19, base=16,
         grid=False),  # instant-ngp's current configs/nerf/base.json: 8 levels x 4 features x 2^19
    dict(framing="gzip", params_type="float", padding=16, n_features=8, n_levels=3, log2_t=13, grid=True,
         aabb_scale=4, is_hdr=True),
], ids=["gzip-half-p16-F2", "zlib-float-p8-F1", "raw-half-p8-F4-base.json", "gzip-float-p16-F8-hdr"])
def test_snapshot_formats(tmp_path, case):
    case = dict(case)
    framing, grid = case.pop("framing"), case.pop("grid")
    aabb_scale = case.get("aabb_scale", 1)
    n_cascades = int(math.log2(aabb_scale)) + 1
    rng = np.random.default_rng(1)
    grid_values = rng.uniform(0, 2, size=(n_cascades, 128, 128, 128)).astype(np.float16)
    binary = None
    cells = rng.integers(0, 128, size=(300, 3))
    if grid:
        # Cell (x, y, z) of cascade c is stored at c * 128^3 + morton(x, y, z) (x in bit 0).
        idx = range(128)
        code_x = np.array([_morton(x, 0, 0) for x in idx])
        code_y = np.array([_morton(0, y, 0) for y in idx])
        code_z = np.array([_morton(0, 0, z) for z in idx])
        code = code_x[:, None, None] | code_y[None, :, None] | code_z[None, None, :]  # [x, y, z]
        flat = np.zeros((n_cascades, 128**3), np.float16)
        flat[:, code.reshape(-1)] = grid_values.reshape(n_cascades, -1)
        binary = flat.tobytes()
    snap = _snapshot(density_grid=binary, **case)
    imported = ngp_snapshot.import_snapshot(_write(tmp_path / "s.snap", snap, framing))
    assert imported.padding == case["padding"]
    g = imported.field_config.grid
    assert (g.n_levels, g.n_features, g.log2_table_size) == (
        case["n_levels"], case["n_features"], case["log2_t"])
    u = rng.uniform(0.02, 0.9, size=(300, 3))
    sigma, rgb = _sigma_rgb(imported, _world(u, 0.33, (0.5, 0.5, 0.5), aabb_scale))
    atol = 1e-2 if case["params_type"] == "__half" else 1e-4
    np.testing.assert_allclose(np.log(sigma), u @ C, atol=atol)
    np.testing.assert_allclose(rgb, 1.0 if case.get("is_hdr") else 0.5, atol=1e-6)
    if grid:
        assert imported.density_grid.shape == (n_cascades, 128, 128, 128)
        got = imported.density_grid[:, cells[:, 0], cells[:, 1], cells[:, 2]]
        want = grid_values[:, cells[:, 0], cells[:, 1], cells[:, 2]].astype(np.float32)
        np.testing.assert_array_equal(got, want)
    else:
        assert imported.density_grid is None


def test_aabb_scale_must_be_a_power_of_two(tmp_path):
    path = _write(tmp_path / "s.ingp", _snapshot(aabb_scale=3), "gzip")
    with pytest.raises(ValueError, match="aabb_scale 3.0 is not a power of two"):
        ngp_snapshot.import_snapshot(path)


# ----------------------------------------------------------------------------- transforms.json frame


def test_transforms_frame_defaults_and_keys():
    frame, keys = ngp_snapshot.ngp_frame_from_transforms({"frames": []})
    assert keys == () and frame.scale == pytest.approx(0.33) and frame.aabb_scale == 1.0
    # A scalar offset is one value for all axes (nerf_loader.cu).
    frame, keys = ngp_snapshot.ngp_frame_from_transforms({"scale": 0.2, "offset": 0.3, "aabb_scale": 16})
    assert keys == ("scale", "aabb_scale", "offset")
    assert (frame.scale, frame.offset, frame.aabb_scale) == (0.2, (0.3, 0.3, 0.3), 16.0)
    # World offset (0.1, 0.2, 0.3) is stored cycled: FieldFrame.offset = (0.2, 0.3, 0.1).
    frame, _ = ngp_snapshot.ngp_frame_from_transforms({"scale": 1.0, "offset": [0.1, 0.2, 0.3]})
    assert frame.offset == pytest.approx((0.2, 0.3, 0.1))


def test_transforms_aabb_overrides_scale_and_offset():
    # aabb [[-2, -1, 0], [2, 3, 1]]: longest side 4, scale 1/4; centre (0, 1, 0.5), so the world
    # offset is 0.5 - centre / 4 = (0.5, 0.25, 0.375); the centre lands at u = 0.5.
    meta = {"scale": 5.0, "offset": [9, 9, 9], "aabb": [[-2, -1, 0], [2, 3, 1]]}
    frame, keys = ngp_snapshot.ngp_frame_from_transforms(meta)
    assert frame.scale == pytest.approx(0.25)
    assert ngp_snapshot.ngp_offset(frame) == pytest.approx([0.5, 0.25, 0.375])
    np.testing.assert_allclose(np.asarray(frame.world_to_unit(jnp.asarray([0.0, 1.0, 0.5]))), 0.5, atol=1e-7)


@pytest.mark.parametrize("meta,message", [
    ({"aabb_scale": 6}, "not a power of two"),
    ({"aabb_scale": 256}, "not a power of two"),
    ({"scale": -1.0}, "scale must be finite and > 0"),
    ({"offset": [1, 2]}, "offset must be 3 finite numbers"),
    ({"from_mitsuba": True}, "from_mitsuba"),
])
def test_transforms_frame_errors(meta, message):
    with pytest.raises(ValueError, match=message):
        ngp_snapshot.ngp_frame_from_transforms(meta, "t.json")


# ----------------------------------------------------------------------------- export


def test_exporter_writes_instant_ngp_frame_and_load_snapshot_keys(tmp_path):
    from nerfrpn_jax.nerf import rays

    frame = ngp_snapshot.frame_from_ngp(0.25, (0.4, 0.55, 0.5), 2)
    grid = hashgrid.HashGridConfig(4, 2, 10, 8, math.exp(math.log(2048.0 * 2 / 8) / 3))
    config = field_lib.FieldConfig(grid, frame, width=16)
    params = field_lib.init_field(jax.random.PRNGKey(0), config)
    c2w = np.eye(4)
    c2w[:3, :3] = [[0, 0, 1], [1, 0, 0], [0, 1, 0]]
    c2w[:3, 3] = [1.0, -2.0, 0.4]
    cams = rays.Cameras(c2w[None], np.array([30.0]), np.array([31.0]), np.array([16.0]), np.array([12.0]),
                        32, 24, ["images/a"], ["OPENCV"], np.array([[0.1, -0.01, 0, 0, 0.001, 0.002]]))
    path = str(tmp_path / "out.ingp")
    ngp_snapshot.export_snapshot(path, params, config, cameras=cams, density_grid=False)
    snap = msgpack.unpackb(gzip.decompress(open(path, "rb").read()), raw=False)
    s = snap["snapshot"]
    # Keys instant-ngp's load_snapshot reads (testbed.cu) and from_json(NerfDataset) needs.
    assert s["version"] >= 1 and s["mode"] == "nerf" and s["density_grid_size"] == 128
    assert s["density_grid_binary"] == b"" and isinstance(s["training_step"], int)
    assert set(s["nerf"]["rgb"]) == {
        "rays_per_batch", "measured_batch_size", "measured_batch_size_before_compaction"}
    ds = s["nerf"]["dataset"]
    for key in ("n_images", "xforms", "render_aabb", "up", "offset", "envmap_resolution", "scale",
                "aabb_scale", "from_mitsuba"):
        assert key in ds, key
    assert ds["offset"] == pytest.approx([0.4, 0.55, 0.5]) and ds["scale"] == 0.25 and ds["aabb_scale"] == 2
    assert s["aabb"] == {"min": [-0.5] * 3, "max": [1.5] * 3}
    assert ds["is_hdr"] is False  # sigmoid colour = instant-ngp's logistic
    # nerf_matrix_to_ngp by hand: columns 1, 2 negated, translation * 0.25 + offset = (0.65,
    # 0.05, 0.6), rows cycled (y, z, x).
    want = np.array([[1, 0, 0, 0.05], [0, -1, 0, 0.6], [0, 0, -1, 0.65]], np.float64)
    np.testing.assert_allclose(ds["xforms"][0]["start"], want, atol=1e-12)
    meta = ds["metadata"][0]
    assert meta["principal_point"] == pytest.approx([0.5, 0.5]) and meta["focal_length"] == [30.0, 31.0]
    assert meta["lens"] == {"is_fisheye": False, "k1": 0.1, "k2": -0.01, "p1": 0.001, "p2": 0.002}
    # params_binary in tiny-cuda-nn order: the hash table is the last n_entries * F halves.
    flat = np.frombuffer(s["params_binary"], "<f2")
    assert s["n_params"] == flat.size
    np.testing.assert_array_equal(flat[-grid.n_params:], np.asarray(params["hash"], np.float16).ravel())
    w0 = flat[: 16 * 16].reshape(16, 16)  # (out, in), the encoding's 8 columns padded to 16
    np.testing.assert_array_equal(w0[:, :8], np.asarray(params["density"][0], np.float16).T)
    assert not w0[:, 8:].any()
