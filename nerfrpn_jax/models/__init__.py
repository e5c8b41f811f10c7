"""Detector networks: 3D conv lowering, backbones, FPN, heads, targets, losses, post-processing.

Kept import-light: import the submodules you need (``nerfrpn_jax.models.conv3d``, ``.backbones``,
``.fpn``, ...).
"""
