"""NeRF-like corruption of an oracle grid: what a grid sampled from a fitted NeRF looks like.

A radiance field fitted to images constrains surfaces, not volumes, and leaves artefacts in
empty space. The operations (all seeded, applied in this order, each optional):

* ``hollow=K``: voxels deeper than K voxels inside solids get a random, spatially smooth
  alpha in [0, 0.6] times their value (interiors are unconstrained by images);
* ``blur=S``: Gaussian blur of std S voxels on alpha and on alpha-premultiplied colour
  (surfaces are soft; colour bleeds only where there is density);
* ``floaters=N``: N small Gaussian blobs of density (radius 0.5-2 voxels, peak alpha 0.2-0.9,
  random grey-ish colour) in free space inside the room;
* ``noise=S``: additive Gaussian noise of std S on alpha (where alpha > 0.01 or near
  surfaces) and on colour, then clipped to [0, 1].

Specs are strings: ``"none"``, ``"nerf"`` (a moderate preset: hollow=2, blur=0.7,
floaters=12, noise=0.03) or comma-separated ``name=value`` pairs, e.g.
``"blur=1.0,floaters=30"``.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

CORRUPTIONS = ("hollow", "blur", "floaters", "noise")
PRESETS = {"none": {}, "nerf": {"hollow": 2.0, "blur": 0.7, "floaters": 12.0, "noise": 0.03}}


def parse_corruption(spec: str | dict | None) -> dict[str, float]:
    """``"nerf"`` / ``"none"`` / ``"blur=1,floaters=20"`` / a dict -> {name: value}.

    Raises:
      ValueError: unknown name, unparsable or negative value.
    """
    if spec is None:
        return {}
    if isinstance(spec, dict):
        items = dict(spec)
    else:
        spec = spec.strip()
        if spec in PRESETS:
            return dict(PRESETS[spec])
        items = {}
        for token in filter(None, (t.strip() for t in spec.split(","))):
            if token in PRESETS:
                items.update(PRESETS[token])
                continue
            name, sep, value = token.partition("=")
            if not sep:
                raise ValueError(
                    f"corruption spec {spec!r}: expected name=value or a preset "
                    f"({', '.join(PRESETS)}), found {token!r}"
                )
            try:
                items[name.strip()] = float(value)
            except ValueError:
                raise ValueError(
                    f"corruption spec {spec!r}: value of {name!r} is not a number: {value!r}"
                ) from None
    out = {}
    for name, value in items.items():
        if name not in CORRUPTIONS:
            raise ValueError(f"unknown corruption {name!r}; expected one of {', '.join(CORRUPTIONS)}")
        value = float(value)
        if not np.isfinite(value) or value < 0:
            raise ValueError(f"corruption {name!r} must be a finite value >= 0, found {value}")
        out[name] = value
    return out


def corrupt_grid(
    alpha: np.ndarray,
    rgb: np.ndarray,
    spec: dict[str, float],
    rng: np.random.Generator,
    free_space: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Applies the corruptions in ``spec`` (see `parse_corruption`).

    Args:
      alpha: (W, L, H) float32 in [0, 1].
      rgb: (W, L, H, 3) float32 in [0, 1].
      spec: {name: value}.
      rng: random stream (all randomness comes from it).
      free_space: optional (W, L, H) bool mask of where floaters may appear (default: where
        alpha < 0.05).
    Returns:
      (alpha, rgb) corrupted copies, float32 in [0, 1].
    """
    alpha = np.array(alpha, np.float32)
    rgb = np.array(rgb, np.float32)
    shape = alpha.shape
    if spec.get("hollow", 0) > 0:
        depth = ndimage.distance_transform_edt(alpha > 0.5)
        inside = depth > spec["hollow"]
        smooth = ndimage.gaussian_filter(rng.random(shape).astype(np.float32), 1.5)
        smooth = np.clip((smooth - smooth.min()) / max(np.ptp(smooth), 1e-6), 0, 1) * 0.6
        alpha = np.where(inside, alpha * smooth, alpha)
    if spec.get("blur", 0) > 0:
        s = spec["blur"]
        premult = ndimage.gaussian_filter(rgb * alpha[..., None], (s, s, s, 0))
        alpha = ndimage.gaussian_filter(alpha, s)
        rgb = np.where(alpha[..., None] > 1e-4, premult / np.maximum(alpha[..., None], 1e-4), 0.0)
    n_floaters = int(round(spec.get("floaters", 0)))
    if n_floaters > 0:
        mask = free_space if free_space is not None else alpha < 0.05
        candidates = np.argwhere(mask)
        if len(candidates):
            grid = np.indices(shape, dtype=np.float32)
            for idx in candidates[rng.integers(len(candidates), size=n_floaters)]:
                radius = rng.uniform(0.5, 2.0)
                peak = rng.uniform(0.2, 0.9)
                lo = np.maximum(idx - 5, 0)
                hi = np.minimum(idx + 6, shape)
                sl = tuple(slice(a, b) for a, b in zip(lo, hi))
                d2 = sum((grid[a][sl] - idx[a]) ** 2 for a in range(3))
                blob = peak * np.exp(-0.5 * d2 / radius**2)
                colour = np.clip(rng.uniform(0.3, 0.8) + rng.normal(0, 0.08, 3), 0, 1)
                stronger = blob > alpha[sl]
                rgb[sl] = np.where(stronger[..., None], colour, rgb[sl])
                alpha[sl] = np.maximum(alpha[sl], blob)
    if spec.get("noise", 0) > 0:
        s = spec["noise"]
        near = ndimage.maximum_filter(alpha, size=3) > 0.01
        alpha = alpha + near * rng.normal(0.0, s, shape).astype(np.float32)
        rgb = rgb + rng.normal(0.0, s, rgb.shape).astype(np.float32)
    return np.clip(alpha, 0, 1).astype(np.float32), np.clip(rgb, 0, 1).astype(np.float32)
