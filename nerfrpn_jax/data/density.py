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
without checks.

Plausibility (`check_plausible`, used when a file records no mode and the user names one):
an indoor scene is mostly free space with some opaque surfaces, so its alpha grid should
have some voxels with alpha > 0.5 and at most `MAX_OPAQUE_FRACTION` of them. When the chosen
mode fails that and another mode passes it (e.g. alpha values in [0, 1] read as 'ngp_exp'
give alpha <= 0.027 everywhere), the read stops with a message naming the modes that fit;
when no mode passes (an empty or solid grid), it only warns. Both evaluate ``1 - exp(-x)`` as ``-expm1(-x)`` on a clipped exponent,
so huge inputs give alpha = 1 with no overflow, warning or inf.
"""

from __future__ import annotations

import numpy as np

DENSITY_MODES = ("alpha", "ngp_exp", "relu", "sigma")
# Indoor rooms are mostly free space with some opaque surfaces; outside (0, this] fraction
# of voxels with alpha > 0.5 the density convention is probably wrong.
MAX_OPAQUE_FRACTION = 0.5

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
    import jax.numpy as jnp  # here, so that the CLI's parsers (which list DENSITY_MODES) load no jax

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


def implausibility(alpha: np.ndarray, mode: str) -> str | None:
    """Why an alpha grid does not look like an indoor scene read with ``mode``, or None."""
    alpha = np.asarray(alpha)
    if alpha.size == 0:
        return None
    opaque = float((alpha > 0.5).mean())
    if opaque == 0.0:
        return (f"no voxel has alpha > 0.5 (max {float(alpha.max()):.3g}) with density mode {mode!r}: "
                "the scene looks empty")
    if opaque > MAX_OPAQUE_FRACTION:
        return f"{opaque:.0%} of the voxels have alpha > 0.5 with density mode {mode!r}: the scene looks solid"
    return None


def modes_that_fit(values, *, delta: float = 0.01) -> list[str]:
    """The modes under which ``values`` are possible and give a plausible alpha grid."""
    fits = []
    for mode in DENSITY_MODES:
        try:
            alpha = density_to_alpha(values, mode, delta=delta)
        except ValueError:
            continue
        if implausibility(alpha, mode) is None:
            fits.append(mode)
    return fits


def check_plausible(values, alpha: np.ndarray, mode: str, *, delta: float = 0.01, source: str = "") -> str | None:
    """Stops a read whose ``mode`` makes an implausible scene when another mode fits.

    Args:
      values: the raw density channel; alpha: ``density_to_alpha(values, mode)``.

    Returns:
      None when plausible; a warning when no mode fits either (an empty or solid grid).

    Raises:
      ValueError: naming ``source``, what ``mode`` gives, and the modes that fit.
    """
    problem = implausibility(alpha, mode)
    if problem is None:
        return None
    where = f"{source}: " if source else ""
    others = [m for m in modes_that_fit(values, delta=delta) if m != mode]
    values = np.asarray(values)
    if others:
        raise ValueError(
            f"{where}{problem} (raw values in [{values.min():.4g}, {values.max():.4g}]); the file records "
            f"no density mode and these values fit {', '.join(repr(m) for m in others)}: pass "
            f"--density {others[0]}"
        )
    return f"{where}{problem}; no density mode makes it look like a room: check the file"
