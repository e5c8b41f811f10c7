"""Lens models of real captures: which transforms.json keys name them, and pixel -> ray.

This module owns the lens conventions; `nerfrpn_jax.nerf.rays` imports it.

Models (the names of nerfstudio's ``camera_model`` key; COLMAP's of the same name):

* ``PINHOLE``: no distortion.
* ``OPENCV`` (OpenCV's / COLMAP's radial-tangential model): a point of the camera frame in
  OpenCV axes (x right, y down, z forward) at ``(x, y) = (X / Z, Y / Z)`` lands at
  ``x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)``,
  ``y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y``, ``r^2 = x^2 + y^2``.
* ``OPENCV_FISHEYE`` (OpenCV's fisheye / Kannala-Brandt): ``theta = atan2(sqrt(X^2 + Y^2), Z)``,
  ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)`` and
  ``(x_d, y_d) = theta_d (X, Y) / sqrt(X^2 + Y^2)``; no tangential terms.

In all models the pixel is ``(u, v) = (fx x_d + cx, fy y_d + cy)`` (u along the image's columns,
v down its rows; a pixel's centre is at ``+0.5``). Rays are found by inverting the model in
float64 with Newton's method (`undistort`); pixels where the model cannot be inverted (its
image folds over, or no real solution) raise a `LensError`, never a silently wrong ray.

Which keys select a model (`read_lens`, per frame or at the top level, per-frame first):

* ``camera_model`` (nerfstudio, COLMAP converters): "PINHOLE", "SIMPLE_PINHOLE", "OPENCV",
  "OPENCV_FISHEYE". Others ("EQUIRECTANGULAR", "FULL_OPENCV", ...) raise a `LensError`.
* without ``camera_model``, instant-ngp's rule (``read_lens`` in instant-ngp's
  ``src/nerf_loader.cu``): any of ``k1 k2 k3 k4 p1 p2`` non-zero makes the camera ``OPENCV``,
  or ``OPENCV_FISHEYE`` when ``is_fisheye`` is true; instant-ngp's other lens keys
  (``ftheta_p0``, ``latlong``, ``equirectangular``, ``orthographic``) raise a `LensError`.

``OPENCV`` with a non-zero ``k4`` is refused (OpenCV's own k4 belongs to its rational model,
which this module does not implement), and so is ``OPENCV_FISHEYE`` with non-zero p1 / p2.
"""

from __future__ import annotations

import numpy as np

PINHOLE = "PINHOLE"
OPENCV = "OPENCV"
OPENCV_FISHEYE = "OPENCV_FISHEYE"
MODELS = (PINHOLE, OPENCV, OPENCV_FISHEYE)
# Order of the coefficient vector everywhere in this package.
COEFF_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
_ALIASES = {"SIMPLE_PINHOLE": PINHOLE, "PERSPECTIVE": PINHOLE}
_NGP_UNSUPPORTED_KEYS = ("ftheta_p0", "latlong", "equirectangular", "orthographic")
_NEWTON_STEPS = 30
# Largest |forward model(undistorted) - distorted| accepted, in normalised image units.
_RESIDUAL_TOL = 1e-9


class LensError(ValueError):
    """A lens model or coefficient set this module does not support, or a pixel it cannot invert."""


def read_lens(meta: dict, frame: dict, where: str) -> tuple[str, np.ndarray]:
    """(model, (6,) float64 coefficients k1 k2 k3 k4 p1 p2) of one frame.

    Args:
      meta: the transforms.json top level; frame: the frame's dict (its keys win).
      where: named in error messages (e.g. "transforms.json: frame 3 (images/a.png)").
    """

    def get(key, default=None):
        return frame.get(key, meta.get(key, default))

    for key in _NGP_UNSUPPORTED_KEYS:
        if get(key) not in (None, False):
            raise LensError(f"{where}: lens key {key!r} (instant-ngp) is not supported; "
                            f"supported models: {', '.join(MODELS)}")
    try:
        coeffs = np.array([float(get(k, 0.0)) for k in COEFF_KEYS], np.float64)
    except (TypeError, ValueError):
        raise LensError(f"{where}: distortion coefficients {COEFF_KEYS} must be numbers") from None
    if not np.isfinite(coeffs).all():
        raise LensError(f"{where}: non-finite distortion coefficients {coeffs.tolist()}")
    named = get("camera_model")
    if named is not None:
        model = _ALIASES.get(str(named).upper(), str(named).upper())
        if model not in MODELS:
            raise LensError(f"{where}: camera_model {named!r} is not supported; "
                            f"expected one of {', '.join(MODELS)} (or SIMPLE_PINHOLE)")
    elif coeffs.any():
        model = OPENCV_FISHEYE if bool(get("is_fisheye", False)) else OPENCV
    else:
        model = PINHOLE
    k1, k2, k3, k4, p1, p2 = coeffs
    if model == PINHOLE and coeffs.any():
        raise LensError(f"{where}: camera_model PINHOLE with non-zero distortion {coeffs.tolist()}")
    if model == OPENCV and k4 != 0.0:
        raise LensError(f"{where}: OPENCV with k4 = {k4}: OpenCV's rational model (k4..k6) is not supported")
    if model == OPENCV_FISHEYE and (p1 != 0.0 or p2 != 0.0):
        raise LensError(f"{where}: OPENCV_FISHEYE has no tangential terms, found p1 = {p1}, p2 = {p2}")
    return model, coeffs


def distort(model: str, coeffs: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """The forward model: (..., 3) camera-frame directions, OpenCV axes (z > 0 in front) ->
    (..., 2) distorted normalised image coordinates (x_d, y_d). float64."""
    d = np.asarray(directions, np.float64)
    k1, k2, k3, k4, p1, p2 = np.asarray(coeffs, np.float64)
    if model == OPENCV_FISHEYE:
        rho = np.hypot(d[..., 0], d[..., 1])
        theta = np.arctan2(rho, d[..., 2])
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        ratio = np.where(rho > 0, theta_d / np.where(rho > 0, rho, 1.0), 1.0 / d[..., 2])
        return d[..., :2] * ratio[..., None]
    x, y = d[..., 0] / d[..., 2], d[..., 1] / d[..., 2]
    if model == PINHOLE:
        return np.stack([x, y], -1)
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], -1)


def undistort(model: str, coeffs: np.ndarray, xy_d: np.ndarray, where: str = "camera") -> np.ndarray:
    """The inverse of `distort`: (..., 2) distorted normalised coordinates -> (..., 3) unit
    camera-frame directions, OpenCV axes (z forward), float64.

    Raises:
      LensError: a coordinate whose Newton iteration does not converge to the forward model
        within 1e-9 (the message names ``where`` and how many pixels failed).
    """
    xy_d = np.asarray(xy_d, np.float64)
    k1, k2, k3, k4, p1, p2 = np.asarray(coeffs, np.float64)
    if model == PINHOLE or (model in MODELS and not np.any(coeffs)):  # zero coefficients: a pinhole
        d = np.concatenate([xy_d, np.ones_like(xy_d[..., :1])], -1)
    elif model == OPENCV_FISHEYE:
        theta_d = np.hypot(xy_d[..., 0], xy_d[..., 1])
        theta = theta_d.copy()
        for _ in range(_NEWTON_STEPS):
            t2 = theta * theta
            f = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
            df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            step = f / np.where(df > 0, df, np.nan)
            theta = theta - step
            if not np.nanmax(np.abs(step), initial=0.0) > 1e-15:
                break
        t2 = theta * theta
        dtheta = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        ok = np.isfinite(theta) & (theta >= 0) & (theta < np.pi) & (dtheta > 0)
        safe = np.where(theta_d > 0, theta_d, 1.0)
        s = np.sin(theta) / safe
        d = np.stack([xy_d[..., 0] * s, xy_d[..., 1] * s, np.cos(theta)], -1)
        d = np.where((theta_d > 0)[..., None], d, np.array([0.0, 0.0, 1.0]))
        _check(ok, d, model, coeffs, xy_d, where)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)
    elif model == OPENCV:
        x, y = xy_d[..., 0].copy(), xy_d[..., 1].copy()
        for _ in range(_NEWTON_STEPS):
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2 * k2 + r2 * 3 * k3)  # d radial / d r2
            fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xy_d[..., 0]
            fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - xy_d[..., 1]
            a = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x  # d fx / dx
            b = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y  # d fx / dy (= d fy / dx)
            c = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x  # d fy / dy
            det = a * c - b * b
            det = np.where(det != 0, det, np.nan)
            step_x, step_y = (c * fx - b * fy) / det, (a * fy - b * fx) / det
            x, y = x - step_x, y - step_y
            biggest = max(np.nanmax(np.abs(step_x), initial=0.0), np.nanmax(np.abs(step_y), initial=0.0))
            if not biggest > 1e-15:
                break
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2 * k2 + r2 * 3 * k3)
        det = ((radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x)
               * (radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x)
               - (2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y) ** 2)
        d = np.stack([x, y, np.ones_like(x)], -1)
        # det > 0 and radial > 0: the model is locally one-to-one and keeps the point in front.
        _check(np.isfinite(det) & (det > 0) & (radial > 0), d, model, coeffs, xy_d, where)
    else:
        raise LensError(f"{where}: unknown camera model {model!r}; expected one of {', '.join(MODELS)}")
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _check(ok, d, model, coeffs, xy_d, where) -> None:
    with np.errstate(invalid="ignore", divide="ignore"):
        residual = np.abs(distort(model, coeffs, np.where(ok[..., None], d, 1.0)) - xy_d).max(-1)
    bad = ~(ok & (residual <= _RESIDUAL_TOL))
    if bad.any():
        raise LensError(
            f"{where}: {model} coefficients {np.round(coeffs, 6).tolist()} cannot be inverted at "
            f"{int(bad.sum())} of {bad.size} pixels (the model folds over or has no solution there)"
        )


def pixel_directions(model, coeffs, fx, fy, cx, cy, width: int, height: int, where: str = "camera"):
    """(H, W, 3) unit ray directions of the pixel centres, camera frame in OpenGL axes
    (x right, y up, the camera looks along -z), float64."""
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    xd = (u[None, :] - cx) / fx
    yd = (v[:, None] - cy) / fy
    xy_d = np.stack(np.broadcast_arrays(xd, yd), -1)
    d = undistort(model, coeffs, xy_d, where)
    return d * np.array([1.0, -1.0, -1.0])  # OpenCV (y down, z forward) -> OpenGL
