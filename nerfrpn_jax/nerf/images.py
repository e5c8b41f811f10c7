"""PNG output of renders: colour images and false-colour depth maps."""

from __future__ import annotations


import numpy as np

from nerfrpn_jax import files


def write_png(path: str, rgb: np.ndarray) -> None:
    """Writes (H, W, 3) float colours in [0, 1] (clipped) as an 8-bit PNG, atomically."""
    from PIL import Image

    image = Image.fromarray((np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8))
    _save(image, path)


def write_depth_png(path: str, depth: np.ndarray) -> None:
    """Writes (H, W) depths (metres) as a viridis PNG scaled to the 1st-99th percentile."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import colormaps
    from PIL import Image

    lo, hi = np.percentile(depth, [1, 99]) if depth.size else (0.0, 1.0)
    scaled = np.clip((depth - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    rgb = colormaps["viridis"](scaled)[..., :3]
    _save(Image.fromarray((rgb * 255.0 + 0.5).astype(np.uint8)), path)


def _save(image, path: str) -> None:
    with files.atomic_file(path) as f:
        image.save(f, format="PNG")
