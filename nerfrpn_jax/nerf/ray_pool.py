"""The host ray pool: every training pixel as flat arrays, and seeded batches of rays.

Batches are uniform over all training pixels. Backgrounds (see
`nerfrpn_jax.nerf.fit_config`): images with alpha get a random colour per ray, the target
composited onto it; with depth and ``random_background_for_hits``, rays that hit a surface get
a random colour and misses (depth 0) the fixed one (`scene_background`); otherwise the fixed one.
"""

from __future__ import annotations

import numpy as np

from nerfrpn_jax.nerf import rays
from nerfrpn_jax.nerf.fit_config import TrainConfig


class RayPool:
    """All training pixels of ``posed`` as flat host arrays, and seeded batch drawing.

    ``batch(n)``: origins, directions (n, 3) world, rgb (n, 3) target, background (n, 3),
    and depth (n,) metres when the images have depth.
    """

    def __init__(
        self, posed: rays.PosedImages, background, seed: int, random_background_for_hits: bool = False
    ):
        o, d = rays.camera_rays(posed.cameras)
        self.origins = o.reshape(-1, 3)
        self.directions = d.reshape(-1, 3)
        self.rgb = posed.rgb.reshape(-1, 3)
        self.alpha = None if posed.alpha is None else posed.alpha.reshape(-1)
        self.depth = None if posed.depth is None else posed.depth.reshape(-1)
        self.background = np.float32(background)
        self.random_hits = random_background_for_hits and self.depth is not None
        self.rng = np.random.default_rng(seed)

    def __len__(self):
        return len(self.origins)

    def batch(self, n: int) -> dict:
        idx = self.rng.integers(0, len(self), n)
        rgb = self.rgb[idx]
        if self.alpha is not None:
            bg = self.rng.uniform(size=(n, 3)).astype(np.float32)
            a = self.alpha[idx, None]
            rgb = rgb * a + bg * (1.0 - a)
        elif self.random_hits:
            # Rays that hit a surface must be opaque: a random colour behind them makes any
            # transparency costly. Misses (depth 0) show the known background.
            bg = self.rng.uniform(size=(n, 3)).astype(np.float32)
            bg[self.depth[idx] <= 0] = self.background
        else:
            bg = np.broadcast_to(self.background, (n, 3))
        out = {
            "origins": self.origins[idx],
            "directions": self.directions[idx],
            "rgb": rgb.astype(np.float32),
            "background": np.ascontiguousarray(bg, np.float32),
        }
        if self.depth is not None:
            out["depth"] = self.depth[idx]
        return out


def scene_background(posed: rays.PosedImages, config: TrainConfig) -> tuple[float, float, float]:
    """The fixed background colour: the misses' median colour (see `TrainConfig`), else
    ``config.background``."""
    if config.background_from_misses and posed.depth is not None and posed.alpha is None:
        miss = posed.depth == 0
        if miss.mean() >= 1e-3:
            return tuple(float(v) for v in np.median(posed.rgb[miss], axis=0))
    return tuple(float(v) for v in config.background)

