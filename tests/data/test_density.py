"""Density conventions against float64 formulas written out here, and their error cases."""

import math
import warnings

import hypothesis.extra.numpy as hnp
import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nerfrpn_jax.data.density import DENSITY_MODES, density_to_alpha, density_to_alpha_jnp

POINTS = [-1e30, -1e4, -50.0, -3.0, -0.5, 0.0, 1e-6, 0.3, 1.0, 4.6, 7.0, 40.0, 100.0, 1e4, 3e38]


def oracle(value: float, mode: str, delta: float = 0.01) -> float:
    """The formulas of reference-notes section 1, one scalar at a time in Python floats."""
    if mode == "alpha":
        return value
    if mode == "ngp_exp":
        if value > 700:  # math.exp overflows; the limit is alpha = 1
            return 1.0
        return min(max(1.0 - math.exp(-math.exp(value) / 100.0), 0.0), 1.0)
    if mode == "relu":
        return min(max(1.0 - math.exp(-max(value, 0.0) / 100.0), 0.0), 1.0)
    return min(max(1.0 - math.exp(-value * delta), 0.0), 1.0)


@pytest.mark.parametrize("mode", ["ngp_exp", "relu"])
def test_raw_modes_match_formula(mode):
    values = np.array(POINTS, np.float64)
    expected = np.array([oracle(v, mode) for v in POINTS])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow warnings
        got = density_to_alpha(values, mode)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-7)
    assert np.isfinite(got).all()


def test_hand_values():
    # 1 - exp(-exp(0)/100) = 1 - exp(-0.01) = 0.00995016625...
    assert density_to_alpha(np.array([0.0]), "ngp_exp")[0] == pytest.approx(0.00995016625, rel=1e-6)
    # exp(ln 100) / 100 = 1 -> 1 - 1/e
    assert density_to_alpha(np.array([math.log(100.0)]), "ngp_exp")[0] == pytest.approx(1 - 1 / math.e, rel=1e-6)
    # relu: 50/100 -> 1 - exp(-0.5); negative -> 0
    np.testing.assert_allclose(density_to_alpha(np.array([50.0, -7.0]), "relu"), [1 - math.exp(-0.5), 0.0], rtol=1e-6)
    # sigma with delta 0.01 and 0.5
    assert density_to_alpha(np.array([100.0]), "sigma")[0] == pytest.approx(1 - 1 / math.e, rel=1e-6)
    assert density_to_alpha(np.array([2.0]), "sigma", delta=0.5)[0] == pytest.approx(1 - 1 / math.e, rel=1e-6)
    # alpha passes through
    np.testing.assert_array_equal(density_to_alpha(np.array([0.0, 0.25, 1.0]), "alpha"), [0.0, 0.25, 1.0])


def test_sigma_matches_formula():
    values = np.array([0.0, 1e-3, 1.0, 37.0, 500.0, 1e6, 3e38])
    for delta in (0.01, 0.1):
        expected = [oracle(v, "sigma", delta) for v in values]
        np.testing.assert_allclose(density_to_alpha(values, "sigma", delta=delta), expected, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize(
    "values, mode, fragment",
    [
        (np.array([0.0, 1.5]), "alpha", "[0, 1]"),
        (np.array([-0.2, 0.5]), "alpha", "ngp_exp"),
        (np.array([-1.0, 2.0]), "sigma", "sigma >= 0"),
        (np.array([0.0, np.nan]), "ngp_exp", "non-finite"),
        (np.array([np.inf]), "relu", "non-finite"),
        (np.array([0.5]), "exp", "unknown density mode"),
    ],
)
def test_impossible_values_name_the_source(values, mode, fragment):
    with pytest.raises(ValueError) as info:
        density_to_alpha(values, mode, source="scenes/room_7.npz")
    assert "scenes/room_7.npz" in str(info.value)
    assert fragment in str(info.value)


def test_alpha_error_reports_range():
    with pytest.raises(ValueError, match=r"found range \[-3, 12\]"):
        density_to_alpha(np.array([-3.0, 0.0, 12.0]), "alpha")


def test_sigma_bad_delta():
    with pytest.raises(ValueError, match="delta > 0"):
        density_to_alpha(np.array([1.0]), "sigma", delta=0.0)


def test_integer_and_empty_input():
    assert density_to_alpha(np.array([0, 1], np.uint8), "alpha").tolist() == [0.0, 1.0]
    assert density_to_alpha(np.zeros((0, 3)), "relu").shape == (0, 3)


@pytest.mark.parametrize("mode", DENSITY_MODES)
def test_jnp_twin_matches_numpy_under_jit(mode):
    rng = np.random.default_rng(0)
    if mode == "alpha":
        values = rng.uniform(0, 1, (4, 5, 6))
    elif mode == "sigma":
        values = rng.uniform(0, 800, (4, 5, 6))
    else:
        values = rng.uniform(-20, 120, (4, 5, 6))
    values = values.astype(np.float32)
    got = jax.jit(density_to_alpha_jnp, static_argnames="mode")(values, mode=mode)
    np.testing.assert_allclose(np.asarray(got), density_to_alpha(values, mode), rtol=1e-5, atol=1e-7)


def test_jnp_twin_clips_instead_of_raising():
    got = np.asarray(density_to_alpha_jnp(np.array([-1.0, 2.0, 3e38], np.float32), "alpha"))
    np.testing.assert_array_equal(got, [0.0, 1.0, 1.0])
    got = np.asarray(density_to_alpha_jnp(np.array([-5.0, 3e38], np.float32), "sigma"))
    np.testing.assert_array_equal(got, [0.0, 1.0])
    got = np.asarray(density_to_alpha_jnp(np.array([3e38, -3e38], np.float32), "ngp_exp"))
    assert np.isfinite(got).all() and got[0] == 1.0 and 0.0 <= got[1] < 1e-30


@settings(max_examples=60, deadline=None)
@given(
    values=hnp.arrays(np.float64, st.integers(1, 30), elements=st.floats(-1e6, 1e6)),
    mode=st.sampled_from(["ngp_exp", "relu"]),
)
def test_raw_modes_are_monotone_and_bounded(values, mode):
    values = np.sort(values)
    alpha = density_to_alpha(values, mode)
    assert ((alpha >= 0) & (alpha <= 1)).all()
    assert (np.diff(alpha) >= 0).all()
    expected = np.array([oracle(v, mode) for v in values])
    np.testing.assert_allclose(alpha, expected, rtol=1e-6, atol=1e-7)


def test_plausibility_names_the_mode_that_fits():
    from nerfrpn_jax.data.density import check_plausible, modes_that_fit

    rng = np.random.default_rng(0)
    alpha_values = (rng.uniform(0, 1, (16, 16, 8)) < 0.1).astype(np.float32)  # 10 % opaque
    assert "alpha" in modes_that_fit(alpha_values) and "ngp_exp" not in modes_that_fit(alpha_values)
    as_exp = density_to_alpha(alpha_values, "ngp_exp")
    assert as_exp.max() < 0.03
    with pytest.raises(ValueError, match=r"f\.npz: no voxel has alpha > 0\.5.*pass --density alpha"):
        check_plausible(alpha_values, as_exp, "ngp_exp", source="f.npz")
    assert check_plausible(alpha_values, density_to_alpha(alpha_values, "alpha"), "alpha") is None
    # Raw instant-ngp densities (log scale, negative in free space) fit ngp_exp, not alpha / sigma.
    raw = np.where(alpha_values > 0, 8.0, -6.0).astype(np.float32)
    assert modes_that_fit(raw) == ["ngp_exp"]
    # An empty grid fits no mode: a warning, not an error.
    empty = np.zeros((8, 8, 8), np.float32)
    warning = check_plausible(empty, density_to_alpha(empty, "alpha"), "alpha", source="e.npz")
    assert warning.startswith("e.npz: no voxel") and "no density mode" in warning
