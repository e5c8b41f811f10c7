"""Real SH basis against scipy's complex harmonics and hand-worked values."""

import math

import numpy as np
import pytest
from scipy.special import sph_harm_y

from nerfrpn_jax.nerf.sh import SH_DIM, sh_basis


def _scipy_real_sh(directions: np.ndarray) -> np.ndarray:
    x, y, z = directions.T
    theta = np.arccos(np.clip(z, -1, 1))  # polar
    phi = np.arctan2(y, x)  # azimuth
    out = []
    for l in range(4):
        for m in range(-l, l + 1):
            ylm = sph_harm_y(l, abs(m), theta, phi)  # with Condon-Shortley phase
            if m < 0:
                out.append(math.sqrt(2) * ylm.imag)
            elif m == 0:
                out.append(ylm.real)
            else:
                out.append(math.sqrt(2) * ylm.real)
    return np.stack(out, axis=-1)


def test_matches_scipy_on_random_directions():
    d = np.random.default_rng(0).normal(size=(64, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    got = np.asarray(sh_basis(d.astype(np.float32)))
    assert got.shape == (64, SH_DIM)
    np.testing.assert_allclose(got, _scipy_real_sh(d), atol=2e-6)


def test_known_values_along_axes():
    # +z: only the m = 0 functions are non-zero: sqrt((2l + 1) / (4 pi)).
    got = np.asarray(sh_basis(np.array([0.0, 0.0, 1.0], np.float32)))
    want = np.zeros(16)
    for l in range(4):
        want[l * l + l] = math.sqrt((2 * l + 1) / (4 * math.pi))
    np.testing.assert_allclose(got, want, atol=1e-6)
    # +x: Y_{1,1} = -sqrt(3 / (4 pi)) (the Condon-Shortley sign).
    got = np.asarray(sh_basis(np.array([1.0, 0.0, 0.0], np.float32)))
    assert got[3] == pytest.approx(-math.sqrt(3 / (4 * math.pi)), abs=1e-6)
    assert got[1] == pytest.approx(0.0, abs=1e-7)


def test_orthonormal_on_the_sphere():
    # Monte-Carlo with many points: the Gram matrix of the basis is 4 pi / n * B^T B ~ I.
    d = np.random.default_rng(1).normal(size=(200_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    b = np.asarray(sh_basis(d.astype(np.float32)), np.float64)
    gram = 4 * math.pi * b.T @ b / len(d)
    np.testing.assert_allclose(gram, np.eye(16), atol=0.03)
