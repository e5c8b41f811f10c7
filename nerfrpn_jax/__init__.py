"""nerfrpn-jax: NeRF-RPN (CVPR 2023) in JAX/Flax.

Finds yaw-oriented 3D boxes of objects directly in a grid sampled from a radiance field.
Layers, lowest first (a lower layer never imports a higher one):
  boxes -> evaluation, data -> nerf, models -> train -> cli.
"""

__version__ = "0.1.0"
