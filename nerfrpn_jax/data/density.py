"""Density conventions of the released NeRF-RPN grids, and their conversion to alpha.

The fourth channel of an ``rgbsigma`` grid holds a density whose meaning depends on the
NeRF that produced it. The detector always consumes alpha, the opacity of one voxel-sized
step, in [0, 1]. The modes (the name must be given explicitly; a wrong one is the most
common cause of near-zero AP on the released data):

* ``"alpha"``: already alpha in [0, 1] (Hypersim).
* ``"ngp_exp"``: the raw pre-activation value ``s`` of instant-ngp's exp density (3D-FRONT):
  ``alpha = clip(1 - exp(-exp(s) / 100), 0, 1)``.
* ``"relu"``: the raw pre-activation value of a ReLU density (ScanNet):
  ``alpha = clip(1 - exp(-relu(s) / 100), 0, 1)``.
* ``"sigma"``: a physical density sigma >= 0 per unit length (the paper's formula):
  ``alpha = clip(1 - exp(-sigma * delta), 0, 1)``, delta = 0.01 by default.

`density_to_alpha` is the host-side version that also rejects values a mode cannot
produce (naming the file they came from); `density_to_alpha_jnp` is the jit-able twin
without checks. Both evaluate ``1 - exp(-x)`` as ``-expm1(-x)`` on a clipped exponent,
so huge inputs give alpha = 1 with no overflow, warning or inf.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

DENSITY_MODES = ("alpha", "ngp_exp", "relu", "sigma")

# exp(_MAX_EXPONENT) / 100 ~ 1e11 already gives alpha == 1 exactly in float64, and
# exp(60) is far from float32/float64 overflow.
_MAX_EXPONENT = 60.0
# ngp_exp/relu divide the activated density by this (the released data's step scale).
_ACTIVATED_SCALE = 100.0


def check_density_mode(mode: str, source: str = "") -> str:
    """Returns ``mode`` if it is one of `DENSITY_MODES`, else raises a ValueError."""
    if mode not in DENSITY_MODES:
        where = f"{source}: " if source else ""
        raise ValueError(
            f"{where}unknown density mode {mode!r}; expected one of {', '.join(DENSITY_MODES)}"
        )
    return mode


def _describe(values: np.ndarray) -> str:
    return f"found range [{np.min(values):.6g}, {np.max(values):.6g}]"


def density_to_alpha(values, mode: str, *, delta: float = 0.01, source: str = "") -> np.ndarray:
    """Converts a density grid to alpha on the host, rejecting impossible values.

    Args:
      values: array-like of any shape (e.g. (W, L, H)), the density channel in convention
        ``mode``. Integer input is taken at face value (divide uint8 grids by 255 first).
      mode: one of `DENSITY_MODES`.
      delta: step length for mode ``"sigma"`` (same length unit as 1 / sigma).
      source: the file the values came from, named in error messages.

    Returns:
      float32 array of the same shape with values in [0, 1].

    Raises:
      ValueError: unknown mode; NaN or inf; mode ``"alpha"`` with values outside [0, 1];
        mode ``"sigma"`` with negative values or a non-positive delta.
    """
    check_density_mode(mode, source)
    where = f"{source}: " if source else ""
    values = np.asarray(values)
    if not np.issubdtype(values.dtype, np.number) or np.issubdtype(values.dtype, np.complexfloating):
        raise ValueError(f"{where}density values must be real numbers, found dtype {values.dtype}")
    values = values.astype(np.float64)
    if values.size == 0:
        return values.astype(np.float32)
    finite = np.isfinite(values)
    if not finite.all():
        raise ValueError(
            f"{where}density channel has {int((~finite).sum())} non-finite (NaN/inf) values"
        )
    if mode == "alpha":
        if values.min() < 0.0 or values.max() > 1.0:
            raise ValueError(
                f"{where}density mode 'alpha' needs values in [0, 1], {_describe(values)}; "
                "raw NeRF densities need mode 'ngp_exp' (exp activation, e.g. 3D-FRONT), "
                "'relu' (e.g. ScanNet) or 'sigma'"
            )
        return values.astype(np.float32)
    if mode == "sigma":
        if not delta > 0:
            raise ValueError(f"{where}density mode 'sigma' needs delta > 0, found {delta}")
        if values.min() < 0.0:
            raise ValueError(
                f"{where}density mode 'sigma' needs sigma >= 0, {_describe(values)}; "
                "negative values suggest a raw pre-activation density: mode 'ngp_exp' or 'relu'"
            )
        optical_depth = values * delta
    elif mode == "ngp_exp":
        optical_depth = np.exp(np.minimum(values, _MAX_EXPONENT)) / _ACTIVATED_SCALE
    else:  # relu
        optical_depth = np.maximum(values, 0.0) / _ACTIVATED_SCALE
    return np.clip(-np.expm1(-optical_depth), 0.0, 1.0).astype(np.float32)


def density_to_alpha_jnp(values, mode: str, *, delta: float = 0.01):
    """jit-able `density_to_alpha` without value checks (``mode`` must be static).

    Out-of-range inputs are clipped instead of rejected: alpha to [0, 1], sigma to >= 0.
    Shapes: any -> same, dtype float32 unless ``values`` is float64 with x64 enabled.
    """
    check_density_mode(mode)
    values = jnp.asarray(values)
    if not jnp.issubdtype(values.dtype, jnp.floating):
        values = values.astype(jnp.float32)
    if mode == "alpha":
        return jnp.clip(values, 0.0, 1.0)
    if mode == "sigma":
        optical_depth = jnp.maximum(values, 0.0) * delta
    elif mode == "ngp_exp":
        optical_depth = jnp.exp(jnp.minimum(values, _MAX_EXPONENT)) / _ACTIVATED_SCALE
    else:  # relu
        optical_depth = jnp.maximum(values, 0.0) / _ACTIVATED_SCALE
    return jnp.clip(-jnp.expm1(-optical_depth), 0.0, 1.0)
