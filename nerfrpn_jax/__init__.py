"""nerfrpn-jax: NeRF-RPN (CVPR 2023) in JAX/Flax.

Finds yaw-oriented 3D boxes of objects directly in a grid sampled from a radiance field.
Layers, lowest first (a lower layer never imports a higher one; checked by
``../shared/tools/check_layering.py``):

  errors, argtypes               the user-fixable error hierarchy, range-checked CLI numbers
  files, training                atomic writes and robust reads; the loops' non-finite guard
  boxes                          the box convention, rotated IoU, NMS
  evaluation <- boxes            proposal metrics
  data <- boxes                  the released layout, densities, augmentation, procedural rooms
  models <- boxes                backbones, FPN, heads, targets, losses, RoI align, stage 2
  nerf <- data                   the hash-grid field, fitting, sampling, instant-ngp snapshots
  train <- models, data          configs, checkpoints (the one owner of their format), the loop
  testing <- train               random detectors for tests and benchmarks
  pipeline <- nerf, models       NeRF to boxes in one traced graph, saliency, scene editing
  detect <- nerf, models, train, evaluation, pipeline    eval / detect for users
  view <- detect                 the browser viewer
  */cli.py, cli, demo            argument parsing on top; imported only by ``nerfrpn_jax.cli``
"""

__version__ = "0.1.0"
