"""One-cycle schedule against the hand formula; clipped AdamW against a numpy computation."""

from __future__ import annotations

import math

import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from nerfrpn_jax.train import optim


def torch_one_cycle(t: int, peak: float, total: int, pct: float = 0.3, div: float = 25.0, final: float = 1e4):
    """PyTorch OneCycleLR (cos, two phases) written out in float64."""
    initial = peak / div
    phases = [(float(pct * total) - 1, initial, peak), (total - 1.0, peak, initial / final)]
    start = 0.0
    for i, (end, lo, hi) in enumerate(phases):
        if t <= end or i == len(phases) - 1:
            p = (t - start) / (end - start)
            return hi + (lo - hi) / 2 * (math.cos(math.pi * p) + 1)
        start = end
    raise AssertionError


@pytest.mark.parametrize("total", [100, 37, 10, 3])
def test_one_cycle_matches_the_hand_formula(total):
    schedule = optim.one_cycle_schedule(3e-4, total)
    steps = np.arange(total)
    got = np.asarray([float(schedule(jnp.asarray(t))) for t in steps])
    want = np.asarray([torch_one_cycle(int(t), 3e-4, total) for t in steps])
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-12)


def test_one_cycle_landmarks():
    total = 1000
    s = optim.one_cycle_schedule(3e-4, total)
    assert float(s(0)) == pytest.approx(3e-4 / 25, rel=1e-5)
    assert float(s(299)) == pytest.approx(3e-4, rel=1e-5)  # end of the 30% warm-up (0.3 T - 1)
    assert float(s(total - 1)) == pytest.approx(3e-4 / 25 / 1e4, rel=1e-4)
    assert float(s(total + 50)) == pytest.approx(float(s(total - 1)))  # held after the end
    lrs = np.asarray([float(s(t)) for t in range(total)])
    assert np.all(np.diff(lrs[:300]) > 0) and np.all(np.diff(lrs[299:]) < 0)


def test_one_cycle_rejects_bad_arguments():
    with pytest.raises(ValueError, match="total_steps"):
        optim.one_cycle_schedule(1e-3, 0)
    with pytest.raises(ValueError, match="warmup_fraction"):
        optim.one_cycle_schedule(1e-3, 10, warmup_fraction=1.0)


def _optim_config(**kw):
    base = dict(lr=1e-2, weight_decay=1e-3, b1=0.9, b2=0.999, eps=1e-8, schedule="constant",
                warmup_fraction=0.3, div_factor=25.0, final_div_factor=1e4, grad_clip_norm=0.1)
    base.update(kw)
    return ml_collections.ConfigDict(base)


def test_clipped_adamw_two_steps_match_numpy():
    cfg = _optim_config()
    tx = optim.make_optimizer(cfg)
    p = np.array([0.5, -1.0, 2.0], np.float64)
    grads = [np.array([3.0, -4.0, 0.0]), np.array([0.01, 0.02, -0.03])]
    lrs = [0.01, 0.002]
    state = tx.init(jnp.asarray(p, jnp.float32))
    params = jnp.asarray(p, jnp.float32)
    m = v = np.zeros(3)
    for k, (g, lr) in enumerate(zip(grads, lrs), start=1):
        state = optim.with_learning_rate(state, lr)
        updates, state = tx.update(jnp.asarray(g, jnp.float32), state, params)
        params = params + updates
        norm = np.linalg.norm(g)
        g = g * min(1.0, 0.1 / norm)  # clip the global norm to 0.1
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        m_hat, v_hat = m / (1 - 0.9 ** k), v / (1 - 0.999 ** k)
        p = p - lr * (m_hat / (np.sqrt(v_hat) + 1e-8) + 1e-3 * p)
        np.testing.assert_allclose(np.asarray(params), p, rtol=1e-5, atol=1e-7)
        assert float(state.hyperparams["learning_rate"]) == pytest.approx(lr)


def test_make_schedule_kinds():
    assert float(optim.make_schedule(_optim_config(), 10)(7)) == pytest.approx(1e-2)
    one = optim.make_schedule(_optim_config(schedule="one_cycle"), 10)
    assert float(one(0)) == pytest.approx(1e-2 / 25, rel=1e-5)
    with pytest.raises(ValueError, match="schedule must be one of"):
        optim.make_schedule(_optim_config(schedule="step"), 10)
