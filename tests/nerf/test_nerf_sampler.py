"""Grid sampler: resolution, frame, alpha formula, direction averaging, shared-graph gradient."""

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.boxes import GridFrame
from nerfrpn_jax.data.density import density_to_alpha
from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import hashgrid, sampler

GRID = hashgrid.HashGridConfig(4, 2, 10, 4, 2.0)

_sample = jax.jit(sampler.sample_grid, static_argnums=(1, 2), static_argnames=("density_out", "delta", "chunk"))


def _field(bbox_min, bbox_max, seed=0):
    config = field_lib.FieldConfig(GRID, field_lib.FieldFrame.enclosing(bbox_min, bbox_max), width=16)
    params = field_lib.init_field(jax.random.PRNGKey(seed), config)
    # A non-trivial field: large table values so density and colour vary in space.
    params["hash"] = jax.random.normal(jax.random.PRNGKey(seed + 1), params["hash"].shape)
    return config, params


def _constant_field(bbox_min, bbox_max, log_sigma):
    config = field_lib.FieldConfig(GRID, field_lib.FieldFrame.enclosing(bbox_min, bbox_max), width=16)
    params = field_lib.init_field(jax.random.PRNGKey(0), config)
    table = np.zeros((GRID.n_entries, 2), np.float32)
    table[:, 0] = 1.0
    w0 = np.zeros((8, 16), np.float32)
    w0[0] = 1.0
    w1 = np.zeros((16, 16), np.float32)
    w1[:, 0] = log_sigma / 16
    return config, {**params, "hash": jnp.asarray(table), "density": [jnp.asarray(w0), jnp.asarray(w1)]}


def test_grid_for_box_is_proportional_with_cubic_voxels():
    grid = sampler.grid_for_box([0, 0, 0], [4.0, 3.0, 2.5], max_res=40, enlarge=0.0)
    assert grid.resolution == (40, 30, 25)
    np.testing.assert_allclose(grid.voxel_size, 0.1)
    grid = sampler.grid_for_box([-1, 0, 0], [1.0, 0.73, 0.2], max_res=20, enlarge=0.05)
    vs = grid.voxel_size
    np.testing.assert_allclose(vs, vs[0])
    assert max(grid.resolution) == 20
    # Contains the enlarged box, centred on it.
    assert np.all(np.asarray(grid.bbox_min) <= [-1.1, -0.0365, -0.01] + np.float64(1e-9))
    assert np.all(np.asarray(grid.bbox_max) >= [1.1, 0.7665, 0.21] - np.float64(1e-9))
    np.testing.assert_allclose((np.asarray(grid.bbox_min) + grid.bbox_max) / 2, [0, 0.365, 0.1])


def test_voxel_centres_follow_the_grid_frame():
    grid = GridFrame((0.0, -1.0, 0.5), (2.0, 1.0, 1.5), (4, 8, 2))
    c = sampler.voxel_centres(grid)
    assert c.shape == (4, 8, 2, 3)
    idx = np.stack(np.meshgrid(*[np.arange(r) for r in grid.resolution], indexing="ij"), -1) + 0.5
    np.testing.assert_allclose(c, np.asarray(grid.voxel_to_world_points(idx)), atol=1e-6)


def test_alpha_formula_and_field_frame():
    # Field cube around the box [0, 2] x [0, 1] x [0, 1] is [0, 2] x [-0.5, 1.5] x [-0.5, 1.5].
    config, params = _constant_field([0, 0, 0], [2.0, 1.0, 1.0], math.log(80.0))
    grid = GridFrame((-1.0, -1.0, -1.0), (3.0, 2.0, 2.0), (8, 6, 6))  # voxel 0.5
    out = np.asarray(_sample(params, config, grid, sampler.sphere_directions(4)))
    assert out.shape == (8, 6, 6, 4)
    centres = sampler.voxel_centres(grid)
    inside = np.all((centres >= [0, -0.5, -0.5]) & (centres <= [2, 1.5, 1.5]), axis=-1)
    assert inside.any() and (~inside).any()
    np.testing.assert_allclose(out[..., 3][inside], 1 - math.exp(-80.0 * 0.01), rtol=1e-4)
    np.testing.assert_allclose(out[..., 3][~inside], 0.0, atol=1e-7)
    # delta is configurable; the raw output converts to the same alpha in mode ngp_exp.
    out2 = np.asarray(_sample(params, config, grid, sampler.sphere_directions(4), delta=0.05))
    np.testing.assert_allclose(out2[..., 3][inside], 1 - math.exp(-80.0 * 0.05), rtol=1e-4)
    raw = np.asarray(_sample(params, config, grid, sampler.sphere_directions(4), density_out="ngp_exp"))
    np.testing.assert_allclose(density_to_alpha(raw[..., 3], "ngp_exp"), out[..., 3], atol=1e-6)


def test_rgb_is_the_mean_over_view_directions():
    config, params = _field([0, 0, 0], [1.0, 1.0, 1.0])
    points = jnp.asarray(np.random.default_rng(0).uniform(size=(32, 3)), jnp.float32)
    dirs = jnp.asarray(sampler.sphere_directions(5))

    @jax.jit
    def both(params):
        _, g = field_lib.geometry(params, config, points)
        each = [field_lib.colour(params, config, g, jnp.broadcast_to(d, points.shape)) for d in dirs]
        return field_lib.colour_multi_view(params, config, g, dirs), jnp.mean(jnp.stack(each), axis=0)

    got, want = both(params)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6)


def test_view_directions_from_cameras_or_sphere():
    fwd = np.random.default_rng(0).normal(size=(50, 3))
    d = sampler.view_directions(fwd, max_directions=10)
    assert d.shape == (10, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-6)
    s = sampler.view_directions(None, max_directions=200)
    assert s.shape == (200, 3)
    assert np.abs(s.mean(0)).max() < 0.02  # evenly spread


def test_chunked_host_sampling_matches_the_pure_function():
    config, params = _field([0, 0, 0], [1.0, 0.8, 0.6])
    grid = sampler.grid_for_box([0, 0, 0], [1.0, 0.8, 0.6], max_res=10)
    dirs = sampler.sphere_directions(3)
    a = np.asarray(_sample(params, config, grid, dirs, chunk=100))
    b = sampler.sample_grid_chunked(params, config, grid, dirs, chunk=128, progress=False)
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_sampling_and_a_conv_share_one_graph_and_gradient():
    config, params = _field([0, 0, 0], [1.0, 1.0, 0.5])
    grid = sampler.grid_for_box([0, 0, 0], [1.0, 1.0, 0.5], max_res=8)
    dirs = jnp.asarray(sampler.sphere_directions(2))
    conv = nn.Conv(3, (3, 3, 3))
    conv_params = conv.init(jax.random.PRNGKey(3), jnp.zeros((1, *grid.resolution, 4)))

    @jax.jit
    def loss(field_params):
        rgbsigma = sampler.sample_grid(field_params, config, grid, dirs, chunk=64)
        return jnp.mean(conv.apply(conv_params, rgbsigma[None]) ** 2)

    grads = jax.grad(loss)(params)
    leaves = jax.tree_util.tree_leaves(grads)
    assert all(np.isfinite(np.asarray(g)).all() for g in leaves)
    assert float(jnp.abs(grads["hash"]).sum()) > 0
    assert all(float(jnp.abs(w).sum()) > 0 for w in grads["density"] + grads["colour"])


def test_sample_grid_rejects_bad_arguments():
    config, params = _field([0, 0, 0], [1.0, 1.0, 1.0])
    grid = GridFrame((0, 0, 0), (1, 1, 1), (2, 2, 2))
    with pytest.raises(ValueError, match="density_out"):
        sampler.sample_grid(params, config, grid, sampler.sphere_directions(2), density_out="sigma")
    with pytest.raises(ValueError, match="directions"):
        sampler.sample_grid(params, config, grid, np.zeros((0, 3)))
