"""The shared loop pieces: the non-finite guard (in-step selection and host count)."""

import jax.numpy as jnp
import numpy as np

from nerfrpn_jax import training


def test_all_finite_looks_at_every_leaf():
    assert bool(training.all_finite({"a": jnp.ones(3), "b": (jnp.zeros(2),)}))
    assert not bool(training.all_finite({"a": jnp.ones(3), "b": (jnp.array([0.0, jnp.inf]),)}))
    assert not bool(training.all_finite([jnp.array([[1.0, jnp.nan]])]))
    assert bool(training.all_finite({}))


def test_keep_where_finite_selects_the_whole_tree():
    new, old = {"w": jnp.full(2, 2.0), "b": jnp.ones(())}, {"w": jnp.zeros(2), "b": jnp.zeros(())}
    kept = training.keep_where_finite(jnp.array(True), new, old)
    np.testing.assert_array_equal(kept["w"], [2.0, 2.0])
    kept = training.keep_where_finite(jnp.array(False), new, old)
    np.testing.assert_array_equal(kept["w"], [0.0, 0.0])
    assert float(kept["b"]) == 0.0


def test_guard_counts_and_stops_at_the_consecutive_limit():
    guard = training.NonFiniteGuard(limit=3)
    steps = [True, False, False, True, False, False]
    assert [guard.record(f) for f in steps] == [False] * 6
    assert (guard.total, guard.consecutive) == (4, 2)
    assert guard.record(False) and guard.consecutive == 3 and guard.total == 5
