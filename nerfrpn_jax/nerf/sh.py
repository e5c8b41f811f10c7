"""Real spherical-harmonics basis up to degree 4 (16 functions), for view directions.

Convention (the one of tiny-cuda-nn's "SphericalHarmonics" encoding): for a unit direction
``d = (x, y, z)`` with polar angle from +z and azimuth from +x,

    Y_{l, m}(d) = sqrt(2) * Im(Y_l^|m|)   for m < 0,
    Y_{l, 0}(d) = Y_l^0,
    Y_{l, m}(d) = sqrt(2) * Re(Y_l^m)     for m > 0,

where ``Y_l^m`` are the orthonormal complex harmonics *with* the Condon-Shortley phase
(e.g. ``Y_{1,-1} = -sqrt(3 / (4 pi)) y``). The output is ordered by degree, then m from -l
to l: index ``l^2 + l + m``. "Degree 4" means bands l = 0..3 (16 values), as in
instant-ngp. Each polynomial is written in Cartesian form; the constants are the
normalisations ``sqrt((2l + 1) / (4 pi) * (l - |m|)! / (l + |m|)!)`` (times sqrt(2) for
m != 0) multiplied out.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

SH_DEGREE = 4
SH_DIM = SH_DEGREE * SH_DEGREE

_PI = math.pi
# Band 0 and 1.
_C0 = math.sqrt(1.0 / (4.0 * _PI))
_C1 = math.sqrt(3.0 / (4.0 * _PI))
# Band 2: xy, yz, xz, and x^2 - y^2 share sqrt(15 / pi) / 2 (the last one halved).
_C2_A = 0.5 * math.sqrt(15.0 / _PI)
_C2_Z = 0.25 * math.sqrt(5.0 / _PI)
_C2_D = 0.25 * math.sqrt(15.0 / _PI)
# Band 3.
_C3_3 = 0.25 * math.sqrt(35.0 / (2.0 * _PI))
_C3_2 = 0.5 * math.sqrt(105.0 / _PI)
_C3_1 = 0.25 * math.sqrt(21.0 / (2.0 * _PI))
_C3_0 = 0.25 * math.sqrt(7.0 / _PI)
_C3_2D = 0.25 * math.sqrt(105.0 / _PI)


def sh_basis(directions: jnp.ndarray) -> jnp.ndarray:
    """Degree-4 real SH of unit directions.

    Args:
      directions: (..., 3) unit vectors (x, y, z) in the field's frame. Not normalised here.

    Returns:
      (..., 16) basis values, index ``l^2 + l + m``.
    """
    x, y, z = directions[..., 0], directions[..., 1], directions[..., 2]
    xx, yy, zz = x * x, y * y, z * z
    one = jnp.ones_like(x)
    values = [
        _C0 * one,
        # l = 1: m = -1, 0, 1
        -_C1 * y,
        _C1 * z,
        -_C1 * x,
        # l = 2
        _C2_A * x * y,
        -_C2_A * y * z,
        _C2_Z * (3.0 * zz - 1.0),
        -_C2_A * x * z,
        _C2_D * (xx - yy),
        # l = 3
        -_C3_3 * y * (3.0 * xx - yy),
        _C3_2 * x * y * z,
        -_C3_1 * y * (5.0 * zz - 1.0),
        _C3_0 * z * (5.0 * zz - 3.0),
        -_C3_1 * x * (5.0 * zz - 1.0),
        _C3_2D * z * (xx - yy),
        -_C3_3 * x * (xx - 3.0 * yy),
    ]
    return jnp.stack(values, axis=-1)
