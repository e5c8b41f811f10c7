"""Procedural solid textures: an albedo for any 3D point of a part, in the part's own frame.

Textures are *solid* (functions of the 3D point, not of a surface parameterisation), so the
same function colours the ray-cast images at hit points and the oracle grid at voxel
centres, and the two always agree. Every function is vectorised over points: inputs are
(N, 3) points in metres in the part's local frame, plus per-point material parameters
gathered from a `PartTable`; outputs are (N, 3) linear RGB albedo in [0, 1].

Patterns (`PATTERNS`):

* ``plain``: colour A with a faint low-frequency value noise (so flat walls are not
  perfectly uniform, which helps multi-view matching).
* ``stripes``: A/B bands of period ``scale`` along local axis ``axis`` (upholstery, wallpaper).
* ``checker``: A/B 3D checkerboard of cell ``scale`` (tiles, cushions).
* ``noise``: two-octave value noise blending A and B at feature size ``scale`` (stone,
  fabric, foliage).
* ``wood``: growth rings around local axis ``axis`` of spacing ``scale``, perturbed by noise.
* ``planks``: floor boards of width ``scale`` along local x, each board a random tint of A/B
  with staggered joints along y.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

PATTERNS = ("plain", "stripes", "checker", "noise", "wood", "planks")
PLAIN, STRIPES, CHECKER, NOISE, WOOD, PLANKS = range(len(PATTERNS))


class Material(NamedTuple):
    """A part's appearance.

    Attributes:
      colour_a: (3,) linear RGB in [0, 1], the main colour.
      colour_b: (3,) linear RGB in [0, 1], the pattern's second colour.
      pattern: index into `PATTERNS`.
      scale: pattern feature size in metres (stripe period, checker cell, ring spacing,
        plank width, noise feature size).
      axis: local axis (0, 1, 2 = x, y, z) of stripes and wood rings.
    """

    colour_a: tuple[float, float, float]
    colour_b: tuple[float, float, float]
    pattern: int = PLAIN
    scale: float = 0.1
    axis: int = 0


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random values in [0, 1) for integer lattice points (any shape)."""
    h = (
        ix.astype(np.uint32) * np.uint32(0x8DA6B343)
        ^ iy.astype(np.uint32) * np.uint32(0xD8163841)
        ^ iz.astype(np.uint32) * np.uint32(0xCB1AB31F)
        ^ seed.astype(np.uint32) * np.uint32(0x165667B1)
    )
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


_NOISE_PERIOD = 32  # lattice cells before the noise repeats (a power of two)
_NOISE_TABLE = np.random.default_rng(0x7E87).random(_NOISE_PERIOD**3).astype(np.float32)


def value_noise(points: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Smooth 3D value noise in [0, 1] at unit feature size.

    Lattice values come from a fixed random table (period `_NOISE_PERIOD` cells, far larger
    than any part's pattern) shifted per seed, interpolated with smoothstep weights.

    Args:
      points: (N, 3) coordinates in noise cells.
      seed: (N,) integer seeds (decorrelates parts).
    Returns:
      (N,) float32.
    """
    base = np.floor(points)
    frac = (points - base).astype(np.float32)
    t = frac * frac * (3.0 - 2.0 * frac)  # smoothstep weights, (N, 3)
    m = _NOISE_PERIOD - 1
    cell = base.astype(np.int64) + np.asarray(seed, np.int64)[:, None] * np.array([7, 13, 29])
    x0, y0, z0 = cell[:, 0] & m, (cell[:, 1] & m) * _NOISE_PERIOD, (cell[:, 2] & m) * _NOISE_PERIOD**2
    x1 = (cell[:, 0] + 1) & m
    y1 = ((cell[:, 1] + 1) & m) * _NOISE_PERIOD
    z1 = ((cell[:, 2] + 1) & m) * _NOISE_PERIOD**2
    tx, ty, tz = t[:, 0], t[:, 1], t[:, 2]
    table = _NOISE_TABLE

    def lerp_x(y, z):
        a = table[x0 + y + z]
        return a + tx * (table[x1 + y + z] - a)

    def lerp_xy(z):
        a = lerp_x(y0, z)
        return a + ty * (lerp_x(y1, z) - a)

    lower = lerp_xy(z0)
    return lower + tz * (lerp_xy(z1) - lower)


def _fbm(points: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Two octaves of `value_noise`, in [0, 1]."""
    return (2.0 * value_noise(points, seed) + value_noise(2.03 * points + 17.0, seed + 1)) / 3.0


def albedo(
    points: np.ndarray,
    colour_a: np.ndarray,
    colour_b: np.ndarray,
    pattern: np.ndarray,
    scale: np.ndarray,
    axis: np.ndarray,
    seed: np.ndarray,
) -> np.ndarray:
    """Evaluates the solid textures at points given in each point's part-local frame.

    Args:
      points: (N, 3) metres, part-local coordinates (origin at the part centre).
      colour_a, colour_b: (N, 3) linear RGB.
      pattern: (N,) indices into `PATTERNS`.
      scale: (N,) metres, pattern feature size.
      axis: (N,) local axis 0/1/2.
      seed: (N,) integer per-part seed.
    Returns:
      (N, 3) float32 linear RGB albedo in [0, 1].
    """
    points = np.asarray(points, np.float64)
    n = len(points)
    colour_a = np.asarray(colour_a, np.float32)
    colour_b = np.asarray(colour_b, np.float32)
    blend = np.zeros(n, np.float32)  # 0 -> colour A, 1 -> colour B
    gain = np.ones(n, np.float32)  # brightness factor applied after blending
    scale = np.maximum(np.asarray(scale, np.float64), 1e-4)
    rows = np.arange(n)
    for kind in np.unique(pattern):
        m = pattern == kind
        p = points[m] / scale[m, None]
        s = seed[m]
        if kind == PLAIN:
            gain[m] = 0.94 + 0.12 * value_noise(p * 0.25, s)
        elif kind == STRIPES:
            u = p[rows[: len(p)], axis[m]]
            blend[m] = (np.sin(2.0 * np.pi * u) > 0.0).astype(np.float32)
            gain[m] = 0.95 + 0.1 * value_noise(p * 2.0, s)
        elif kind == CHECKER:
            cells = np.floor(p).astype(np.int64)
            blend[m] = (cells.sum(axis=1) & 1).astype(np.float32)
            gain[m] = 0.95 + 0.1 * value_noise(p * 3.0, s)
        elif kind == NOISE:
            blend[m] = np.clip(1.6 * (_fbm(p, s) - 0.5) + 0.5, 0.0, 1.0)
        elif kind == WOOD:
            ax = axis[m]
            # Radial distance from the grain axis, in ring spacings, wobbled by noise.
            others = np.stack([(ax + 1) % 3, (ax + 2) % 3], axis=1)
            # The ring centre lies far off the part, so the grain reads as near-parallel lines.
            r0 = p[rows[: len(p)], others[:, 0]] * 0.35 + 23.0
            r1 = p[rows[: len(p)], others[:, 1]] * 0.35 + 11.0
            along = p[rows[: len(p)], ax]
            wobble = value_noise(np.stack([r0, r1, along * 0.15], axis=1), s)
            rings = np.hypot(r0, r1) * 2.0 + 1.5 * wobble
            blend[m] = (0.5 + 0.5 * np.sin(2.0 * np.pi * rings)) ** 3
            gain[m] = 0.9 + 0.2 * value_noise(p * np.array([4.0, 4.0, 0.3]), s)
        elif kind == PLANKS:
            board = np.floor(p[:, 0]).astype(np.int64)
            # Joints every ~8 board widths along y, staggered per board.
            offset = _hash01(board, board * 0 + 7, board * 0, s) * 8.0
            segment = np.floor((p[:, 1] + offset) / 8.0).astype(np.int64)
            tint = _hash01(board, segment, board * 0 + 3, s)
            blend[m] = tint
            along = (p[:, 1] + offset) / 8.0 - segment
            across = p[:, 0] - board
            groove = (np.minimum(across, 1.0 - across) < 0.03) | (np.minimum(along, 1.0 - along) < 0.004)
            gain[m] = np.where(groove, 0.55, 0.92 + 0.16 * value_noise(p * np.array([2.0, 0.15, 2.0]), s))
        else:
            raise ValueError(f"albedo: unknown pattern index {kind}; expected 0..{len(PATTERNS) - 1}")
    rgb = colour_a + blend[:, None] * (colour_b - colour_a)
    return np.clip(rgb * gain[:, None], 0.0, 1.0).astype(np.float32)
