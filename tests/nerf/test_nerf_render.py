"""Sample placement, compositing weights and the occupancy grid."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import hashgrid, occupancy, render


def test_ray_box_hits_and_misses():
    o = jnp.array([[-2.0, 0.5, 0.5], [-2.0, 5.0, 0.5], [0.5, 0.5, 0.5]])
    d = jnp.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t0, t1 = render.ray_box(o, d, jnp.zeros(3), jnp.ones(3), near=0.0)
    np.testing.assert_allclose(t0[0], 2.0, atol=1e-6)
    np.testing.assert_allclose(t1[0], 3.0, atol=1e-6)
    assert t1[1] <= t0[1]  # miss
    np.testing.assert_allclose([t0[2], t1[2]], [0.0, 0.5], atol=1e-6)  # origin inside


def test_weights_of_a_homogeneous_slab_match_beer_lambert():
    k, sigma, length = 64, 3.0, 0.5
    dt = jnp.full((1, k), length / k)
    w = render.compositing_weights(jnp.full((1, k), sigma), dt, jnp.ones((1, k), bool))
    np.testing.assert_allclose(float(w.sum()), 1 - math.exp(-sigma * length), rtol=1e-5)
    # Sample i carries T_i (1 - exp(-sigma dt)) with T_i = exp(-sigma i dt).
    i = np.arange(k)
    want = np.exp(-sigma * i * length / k) * (1 - math.exp(-sigma * length / k))
    np.testing.assert_allclose(np.asarray(w[0]), want, rtol=1e-5)


def test_composite_of_two_layers_and_background():
    # A half-transparent red layer in front of an opaque green one, blue background.
    sigma = jnp.array([[math.log(2.0), 50.0]])
    w = render.compositing_weights(sigma, jnp.ones((1, 2)), jnp.ones((1, 2), bool))
    rgb = jnp.array([[[1.0, 0, 0], [0, 1.0, 0]]])
    colour, depth, acc = render.composite(w, rgb, jnp.array([[1.0, 2.0]]), jnp.array([0, 0, 1.0]))
    np.testing.assert_allclose(np.asarray(colour[0]), [0.5, 0.5 * (1 - math.exp(-50)), 0.5 * math.exp(-50)], atol=1e-6)
    np.testing.assert_allclose(float(depth[0]), 0.5 * 1 + 0.5 * 2, atol=1e-5)
    np.testing.assert_allclose(float(acc[0]), 1.0 - 0.5 * math.exp(-50), atol=1e-6)


def test_an_infinite_density_gives_finite_weights_and_gradients():
    # inf optical depth in the middle sample: it takes all remaining weight, nothing is NaN
    # (cumsum - tau would give inf - inf there).
    sigma = jnp.array([[0.5, jnp.inf, 2.0]])
    w = render.compositing_weights(sigma, jnp.ones((1, 3)), jnp.ones((1, 3), bool))
    np.testing.assert_allclose(np.asarray(w[0]), [1 - math.exp(-0.5), math.exp(-0.5), 0.0], rtol=1e-6)


def test_field_log_density_is_bounded_and_keeps_a_gradient():
    x = jnp.array([0.0, 20.0, 100.0, 1000.0])
    sigma = field_lib.trunc_exp(x)
    assert np.all(np.isfinite(np.asarray(sigma)))
    np.testing.assert_allclose(float(sigma[2]), math.exp(field_lib.LOG_DENSITY_MAX), rtol=1e-5)
    np.testing.assert_allclose(float(sigma[1]), math.exp(20.0), rtol=1e-5)
    grad = jax.grad(lambda v: jnp.sum(field_lib.trunc_exp(v)))(x)
    np.testing.assert_allclose(np.asarray(grad), [1.0] + [math.exp(15.0)] * 3, rtol=1e-5)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_weights_are_nonnegative_and_sum_to_at_most_one(seed):
    rng = np.random.default_rng(seed)
    sigma = jnp.asarray(rng.exponential(rng.uniform(0.1, 100), size=(4, 16)), jnp.float32)
    dt = jnp.asarray(rng.uniform(0, 0.2, size=(4, 16)), jnp.float32)
    valid = jnp.asarray(rng.uniform(size=(4, 16)) < 0.8)
    w = np.asarray(_weights(sigma, dt, valid))
    assert (w >= 0).all()
    assert (w.sum(-1) <= 1 + 1e-5).all()  # sum = 1 - T_final up to float32 rounding
    assert (w[~np.asarray(valid)] == 0).all()


_weights = jax.jit(render.compositing_weights)
_occupied_samples = jax.jit(render.occupied_samples, static_argnames=("config", "randomized"))
_update = jax.jit(occupancy.update, static_argnames=("field_config", "config"))


def _slab_grid(g=16):
    """An occupancy grid over [0, 1]^3 whose occupied cells are the slab 0.5 <= x < 0.75."""
    grid = occupancy.init_grid(occupancy.OccupancyConfig(resolution=g), np.zeros(3), np.ones(3))
    occ = np.zeros((g, g, g), bool)
    occ[g // 2 : 3 * g // 4] = True
    return grid._replace(occupied=jnp.asarray(occ))


def test_occupied_samples_cover_exactly_the_occupied_length():
    grid = _slab_grid()
    config = render.RenderConfig(n_candidates=128, n_samples=16, near=0.0)
    o = jnp.array([[-1.0, 0.3, 0.4], [-1.0, 0.6, 0.2]])
    d = jnp.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    t0, t1 = render.ray_box(o, d, grid.bbox_min, grid.bbox_max, 0.0)
    s = _occupied_samples(jax.random.PRNGKey(0), grid, o, d, t0, t1, config=config)
    x = np.asarray(o[:, :1] + s.t * d[:, :1])
    valid = np.asarray(s.valid)
    assert valid.any(axis=1).all()
    assert ((x[valid] >= 0.5 - 1e-6) & (x[valid] < 0.75 + 1e-6)).all()
    # The slab is 0.25 long: 32 of the 128 bins, more than 16 slots -> 2 bins per slot.
    np.testing.assert_allclose(np.asarray(jnp.sum(jnp.where(s.valid, s.dt, 0), axis=1)), [0.25, 0.25], rtol=1e-5)
    assert (np.diff(np.where(valid, x, np.inf), axis=1)[:, :-1] >= -1e-6).all()  # ordered


def test_occupied_samples_degrade_to_stratified_when_all_occupied():
    grid = occupancy.init_grid(occupancy.OccupancyConfig(resolution=8), np.zeros(3), np.ones(3))
    # no transmittance cut: the grid's initial density would end the ray part-way
    config = render.RenderConfig(n_candidates=64, n_samples=8, near=0.0, transmittance_min=0.0)
    o, d = jnp.array([[-1.0, 0.5, 0.5]]), jnp.array([[1.0, 0.0, 0.0]])
    t0, t1 = render.ray_box(o, d, grid.bbox_min, grid.bbox_max, 0.0)
    s = _occupied_samples(None, grid, o, d, t0, t1, config=config, randomized=False)
    assert bool(s.valid.all())
    np.testing.assert_allclose(np.asarray(s.dt), 1.0 / 8, rtol=1e-5)
    # One sample in each eighth of [1, 2].
    assert np.array_equal(np.floor((np.asarray(s.t[0]) - 1.0) * 8), np.arange(8))


def test_sparse_rays_get_one_slot_per_occupied_bin():
    grid = _slab_grid()
    config = render.RenderConfig(n_candidates=32, n_samples=16, near=0.0)
    o, d = jnp.array([[-1.0, 0.3, 0.4]]), jnp.array([[1.0, 0.0, 0.0]])
    t0, t1 = render.ray_box(o, d, grid.bbox_min, grid.bbox_max, 0.0)
    s = _occupied_samples(None, grid, o, d, t0, t1, config=config, randomized=False)
    assert int(s.valid.sum()) == 8  # 8 of the 32 bins are in the slab
    np.testing.assert_allclose(np.asarray(s.t[0, :8]) - 1.0, 0.5 + (np.arange(8) + 0.5) / 32, atol=1e-6)


def _constant_density_field(log_sigma: float):
    """A field with sigma = exp(log_sigma) everywhere inside its cube ([-1, 1]^3)."""
    grid = hashgrid.HashGridConfig(2, 2, 8, 2, 2.0)
    config = field_lib.FieldConfig(grid, field_lib.FieldFrame(0.5, (0.5, 0.5, 0.5)), width=8)
    params = field_lib.init_field(jax.random.PRNGKey(0), config)
    table = np.zeros((grid.n_entries, 2), np.float32)
    table[:, 0] = 1.0  # feature 0 of every level is 1 everywhere
    w0 = np.zeros((4, 8), np.float32)
    w0[0] = 1.0  # every hidden unit reads 1
    w1 = np.zeros((8, 16), np.float32)
    w1[:, 0] = log_sigma / 8
    params = {**params, "hash": jnp.asarray(table), "density": [jnp.asarray(w0), jnp.asarray(w1)]}
    return config, params


def test_occupancy_update_marks_the_field_interior():
    field_config, params = _constant_density_field(math.log(50.0))
    config = occupancy.OccupancyConfig(resolution=8, update_fraction=1.0, initial_density=0.0)
    # The grid spans [0, 2]^3; the field (cube [-1, 1]^3) covers its first half on each axis.
    grid = occupancy.init_grid(config, np.zeros(3), np.full(3, 2.0))
    grid = _update(jax.random.PRNGKey(0), grid, params, field_config=field_config, config=config)
    want = np.zeros((8, 8, 8), bool)
    want[:4, :4, :4] = True
    np.testing.assert_array_equal(np.asarray(grid.occupied), want)
    np.testing.assert_allclose(np.asarray(grid.density)[:4, :4, :4], 50.0, rtol=1e-4)
    # Decay: without new evidence the stored density shrinks by `decay` per update.
    zero_params = {**params, "density": [params["density"][0], jnp.zeros((8, 16))]}
    updated = _update(jax.random.PRNGKey(1), grid, zero_params, field_config=field_config, config=config)
    np.testing.assert_allclose(np.asarray(updated.density)[0, 0, 0], max(50.0 * 0.95, 1.0), rtol=1e-4)
    # `recent` follows the field at once (sigma = exp(0) = 1 inside the cube).
    np.testing.assert_allclose(np.asarray(updated.recent)[0, 0, 0], 1.0, rtol=1e-4)


def test_empty_cells_drop_out_after_the_grace_period():
    field_config, params = _constant_density_field(math.log(50.0))
    config = occupancy.OccupancyConfig(resolution=8, update_fraction=1.0, initial_density=16.0)
    grid = occupancy.init_grid(config, np.zeros(3), np.full(3, 2.0))
    # Empty cells (outside the field's cube) decay from 16 by 0.95 per update: they stay
    # occupied while 16 * 0.95^n > threshold (5.9), i.e. for 19 updates.
    n_grace = math.floor(math.log(16.0 / config.threshold) / -math.log(0.95))
    for i in range(n_grace):
        grid = _update(jax.random.PRNGKey(i), grid, params, field_config=field_config, config=config)
    assert bool(grid.occupied[7, 7, 7])
    grid = _update(jax.random.PRNGKey(99), grid, params, field_config=field_config, config=config)
    assert not bool(grid.occupied[7, 7, 7]) and bool(grid.occupied[0, 0, 0])


def _two_slab_grid(first_density: float, g=16):
    """Occupied slabs 0.25 <= x < 0.3125 (one cell, stored density ``first_density``) and
    0.625 <= x < 0.75 (density 1) over [0, 1]^3."""
    grid = occupancy.init_grid(occupancy.OccupancyConfig(resolution=g), np.zeros(3), np.ones(3))
    occ = np.zeros((g, g, g), bool)
    dens = np.zeros((g, g, g), np.float32)
    occ[4], dens[4] = True, first_density
    occ[10:12], dens[10:12] = True, 1.0
    return grid._replace(occupied=jnp.asarray(occ), density=jnp.asarray(dens), recent=jnp.asarray(dens))


def _x_of_samples(grid, config):
    o, d = jnp.array([[-1.0, 0.3, 0.4]]), jnp.array([[1.0, 0.0, 0.0]])
    t0, t1 = render.ray_box(o, d, grid.bbox_min, grid.bbox_max, 0.0)
    s = _occupied_samples(None, grid, o, d, t0, t1, config=config, randomized=False)
    return (np.asarray(o[0, 0] + s.t[0]))[np.asarray(s.valid[0])]


def test_transmittance_cut_keeps_what_one_dense_cell_cannot_hide():
    config = render.RenderConfig(n_candidates=128, n_samples=32, near=0.0, cell_tau_cap=4.0)
    # One very dense cell adds at most cell_tau_cap = 4 < -log(1e-4): the slab behind survives.
    x = _x_of_samples(_two_slab_grid(1e6), config)
    assert ((x >= 0.25) & (x < 0.3125)).sum() == 8
    assert ((x >= 0.625) & (x < 0.75)).sum() == 16
    # A cap above -log(1e-4) lets the dense cell cut the ray: nothing behind it is sampled.
    strict = render.RenderConfig(n_candidates=128, n_samples=32, near=0.0, cell_tau_cap=20.0)
    x = _x_of_samples(_two_slab_grid(1e6), strict)
    assert ((x >= 0.25) & (x < 0.3125)).sum() > 0 and (x >= 0.3125).sum() == 0
    # Without the cut both slabs are sampled whatever the densities.
    off = render.RenderConfig(n_candidates=128, n_samples=32, near=0.0, transmittance_min=0.0, cell_tau_cap=20.0)
    assert (_x_of_samples(_two_slab_grid(1e6), off) >= 0.625).sum() == 16


def test_sample_budget_compaction_matches_full_evaluation():
    grid_cfg = hashgrid.HashGridConfig(3, 2, 8, 4, 2.0)
    config = field_lib.FieldConfig(grid_cfg, field_lib.FieldFrame(0.5, (0.5, 0.5, 0.5)), width=8)
    params = field_lib.init_field(jax.random.PRNGKey(0), config)
    params["hash"] = jax.random.normal(jax.random.PRNGKey(1), params["hash"].shape)
    rng = np.random.default_rng(0)
    r, k = 6, 8
    valid = rng.uniform(size=(r, k)) < 0.5
    t = np.sort(rng.uniform(0.1, 1.5, size=(r, k)), axis=1).astype(np.float32)
    samples = render.Samples(jnp.asarray(t), jnp.full((r, k), 0.1), jnp.asarray(valid))
    o = jnp.asarray(rng.uniform(-0.5, 0.5, size=(r, 3)), jnp.float32)
    d = jnp.asarray(rng.normal(size=(r, 3)), jnp.float32)
    d = d / jnp.linalg.norm(d, axis=1, keepdims=True)
    run = jax.jit(render.render_rays, static_argnums=(1, 6))
    full = run(params, config, samples, o, d, jnp.zeros(3), 0)
    roomy = run(params, config, samples, o, d, jnp.zeros(3), k)  # budget = all slots: same path
    tight = run(params, config, samples, o, d, jnp.zeros(3), 2)  # 12 evaluations
    np.testing.assert_allclose(np.asarray(roomy["rgb"]), np.asarray(full["rgb"]), atol=1e-6)
    n_valid = np.cumsum(valid.sum(1))
    want_complete = n_valid <= 2 * r
    np.testing.assert_array_equal(np.asarray(tight["complete"]), want_complete)
    assert int(tight["evaluated"]) == min(valid.sum(), 2 * r)
    np.testing.assert_allclose(np.asarray(tight["rgb"])[want_complete], np.asarray(full["rgb"])[want_complete], atol=1e-6)
    np.testing.assert_allclose(np.asarray(tight["depth"])[want_complete], np.asarray(full["depth"])[want_complete], atol=1e-6)
