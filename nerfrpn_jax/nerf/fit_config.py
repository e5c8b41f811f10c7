"""What a NeRF fit is configured by: `TrainConfig`, and the default field, render and
occupancy configs of `nerfrpn_jax.nerf.fit.fit`.

Backgrounds: with images that have an alpha channel the background is a random colour per
ray (and the target is composited onto it). With depth maps, pixels of depth 0 are misses
(they saw no surface): the fixed background is their median colour, they keep it in
training, and rays that hit something get a random background so that they must become
opaque. Otherwise the background is `TrainConfig.background`.

Losses (`nerfrpn_jax.nerf.losses`): photometric MSE; with depth, the L1 error of the rendered
depth, a window term that concentrates each ray's weights near the known surface, the misses'
opacity, and optionally a solidity prior behind surfaces.
"""

from __future__ import annotations

import dataclasses
import math

from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import hashgrid, occupancy, render


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Attributes:
      steps: optimisation steps.
      batch_rays: rays per step.
      lr, lr_final: Adam learning rate, decayed exponentially from lr to lr_final.
      adam_b1, adam_b2, adam_eps: Adam moments (instant-ngp: 0.9, 0.99, 1e-15).
      mlp_weight_decay: L2 on the MLP weights (not the hash table), instant-ngp's 1e-6.
      depth_weight: with depth given, weight of the L1 error of the rendered (expected)
        depth, in field units.
      depth_window_weight: with depth given, weight of one minus the share of a ray's
        compositing weight within ``depth_window`` metres of the known surface (each
        sample counted by the overlap of its interval with the window): sharp surfaces.
      depth_window: half width of that window, metres.
      empty_weight: with depth given, pixels of depth 0 saw no surface ("misses"): their
        opacity is penalised with this weight (0 to treat depth 0 as unknown only).
      solid_weight: with depth given, weight of a hinge pulling the log density (field
        units) up to ``solid_log_density`` at a random point within ``solid_depth``
        metres behind the known surface (past the depth window): a prior that objects are
        solid, as the oracle grids are. Free-space evidence from other views opposes it
        where the prior is wrong (thin parts).
      solid_depth, solid_log_density: see solid_weight (metres; log of density per
        field unit, 6.0 is sigma ~ 400, alpha(delta = 0.01) ~ 0.98).
      background_from_misses: with depth given, the fixed background colour is the median
        colour of the misses (when at least 0.1% of pixels are misses).
      random_background_for_hits: with depth given, training rays that hit a surface get a
        random background colour (so they must become opaque), misses the fixed one.
      occupancy_every: steps between occupancy-grid updates.
      occupancy_start: first step with an update (before it all cells are occupied).
      background: (3,) colour behind the scene for images without alpha, and for eval.
      holdout_every: every n-th frame of a single transforms.json is held out.
      field_margin: the field's cube extends this fraction beyond the scene box.
      seed: the run's seed (init, ray batches, jitter).
      checkpoint_every: steps between checkpoints (the last step is always saved).
      max_consecutive_nonfinite: `fit` raises `NonFiniteLossError` after this many
        consecutive steps with a non-finite loss or gradient (each one is skipped).
    """

    steps: int = 1500
    batch_rays: int = 2048
    lr: float = 1e-2
    lr_final: float = 1e-3
    adam_b1: float = 0.9
    adam_b2: float = 0.99
    adam_eps: float = 1e-15
    mlp_weight_decay: float = 1e-6
    depth_weight: float = 0.1
    depth_window_weight: float = 0.1
    depth_window: float = 0.03
    empty_weight: float = 0.1
    solid_weight: float = 0.001
    solid_depth: float = 0.05
    solid_log_density: float = 6.0
    background_from_misses: bool = True
    random_background_for_hits: bool = True
    occupancy_every: int = 16
    occupancy_start: int = 16
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    holdout_every: int = 8
    field_margin: float = 0.05
    seed: int = 0
    checkpoint_every: int = 1000
    max_consecutive_nonfinite: int = 20


def default_grid(image_side: int) -> hashgrid.HashGridConfig:
    """The default hash grid for images whose larger side is ``image_side`` pixels.

    instant-ngp's 16 levels x 2 features x 2^16 entries from resolution 16, with the finest
    level matched to what the images resolve: the next power of two >= twice the image side,
    within [256, 2048] (instant-ngp's 2048 suits ~1000-pixel captures). Levels finer than the
    images only add hash collisions and noise: on the bench room (128-pixel views) finest 1024
    -> 256 gained 0.8 dB held-out PSNR in the same number of steps.
    """
    finest = int(min(max(2 ** math.ceil(math.log2(max(2 * int(image_side), 1))), 256), 2048))
    return hashgrid.HashGridConfig.from_finest(
        n_levels=16, n_features=2, log2_table_size=16, base_resolution=16, finest_resolution=finest
    )


DEFAULT_GRID = default_grid(128)
# Training: 16 samples per ray in occupied, visible space, every ray in the loss. On the bench
# room this trained 2.7x more rays per second than 32 slots within a budget of 16 field
# evaluations per ray (which left ~45 % of each batch out of the loss) for 0.2 dB less PSNR at
# equal steps, recovered by rendering with 32 (`EVAL_SAMPLES_PER_RAY`).
DEFAULT_RENDER = render.RenderConfig(n_samples=16)
EVAL_SAMPLES_PER_RAY = 32
DEFAULT_OCCUPANCY = occupancy.OccupancyConfig()


def default_field_config(bbox_min, bbox_max, margin: float, grid=DEFAULT_GRID) -> field_lib.FieldConfig:
    """A field on the cube enclosing the scene box [bbox_min, bbox_max] (world metres),
    ``margin`` (a fraction) beyond it, with hash grid ``grid``."""
    return field_lib.FieldConfig(grid=grid, frame=field_lib.FieldFrame.enclosing(bbox_min, bbox_max, margin))
