"""The one-graph function is differentiable end to end: reverse-mode gradients of proposal
scores with respect to the field's hash tables and MLP weights match central finite
differences in float64."""

import jax
import jax.numpy as jnp
import numpy as np

from tests.pipeline.conftest import as_float64
from nerfrpn_jax.pipeline import graph

TOP_K = 5
EPS = 1e-6


def random_direction(params, parts, seed):
    """A unit-norm pytree like ``params``, non-zero only in the parts named (keys)."""
    rng = np.random.default_rng(seed)
    direction = jax.tree.map(np.zeros_like, params)
    for key in parts:
        direction[key] = jax.tree.map(lambda a: rng.normal(size=a.shape), params[key])
    norm = np.sqrt(sum(float(np.sum(a * a)) for a in jax.tree.leaves(direction)))
    return jax.tree.map(lambda a: a / norm, direction)


def test_score_gradients_match_central_differences(field, model, sampling_grid, directions):
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        params, field_config = as_float64(field[0]), field[1]
        variables = as_float64(model.variables)
        plan = graph.make_plan(field_config, sampling_grid, directions, trained_max_res=model.trained_max_res,
                               pad_multiple=max(model.detector.strides))

        def objectives(p):
            """(best proposal's score, sum of the top-k valid scores)."""
            props = graph.field_to_proposals(p, variables, model.detector, plan, top_k=TOP_K)
            scores = jnp.where(props["valid"], props["scores"], 0.0)
            return jnp.stack([scores[0], scores.sum()])

        def values_and_gradients(p):
            """Both objectives and their reverse-mode gradients (one executable, also used
            for the finite differences)."""
            values, vjp = jax.vjp(objectives, p)
            return values, [vjp(jnp.eye(2, dtype=values.dtype)[i])[0] for i in range(2)]

        compiled = jax.jit(values_and_gradients)
        values, gradients = compiled(params)
        assert values.dtype == np.float64 and values[0] > 0
        for seed, parts in enumerate((["hash"], ["density", "colour"])):
            v = random_direction(params, parts, seed)
            analytic = np.array([sum(float(np.vdot(np.asarray(g), a)) for g, a in
                                     zip(jax.tree.leaves(grad), jax.tree.leaves(v))) for grad in gradients])
            plus = compiled(jax.tree.map(lambda p, d: p + EPS * d, params, v))[0]
            minus = compiled(jax.tree.map(lambda p, d: p - EPS * d, params, v))[0]
            numeric = (np.asarray(plus) - np.asarray(minus)) / (2 * EPS)
            assert np.all(np.abs(numeric) > 1e-8), (parts, numeric)
            np.testing.assert_allclose(analytic, numeric, rtol=1e-3, err_msg=f"direction in {parts}")
    finally:
        jax.config.update("jax_enable_x64", previous)
