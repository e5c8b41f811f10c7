"""NeRF to boxes as ONE pure function: one `jax.jit`, one executable, differentiable.

`field_to_proposals(field_params, variables, detector, plan)` runs, with static shapes:

1. sampling: the field (`nerfrpn_jax.nerf.field`: our hash-grid field, or one imported
   from instant-ngp by `nerfrpn_jax.nerf.ngp_snapshot`) on the voxel centres of
   ``plan.grid`` (`nerfrpn_jax.nerf.sampler.sample_grid`), RGB averaged over the plan's
   view directions;
2. density convention: alpha = 1 - exp(-sigma * delta), sigma per field unit
   (`nerfrpn_jax.data.density` mode "sigma", applied inside the sampler);
3. resampling to the detector's voxel scale (`nerfrpn_jax.pipeline.resample`);
4. zero padding at the high end to ``plan.padded_shape`` with a validity mask: every axis
   a multiple of the coarsest stride and at least the training cube (the rule of
   `nerfrpn_jax.detect.inference`, step 2);
5. backbone, FPN and head (``Detector.apply``, inference mode);
6. decoding, top-k per level, rotated NMS and the ``post_nms_top_k`` best
   (`nerfrpn_jax.models.detector.proposals_from_outputs`); for a two-stage model at a
   second-stage ``stage`` (`nerfrpn_jax.models.two_stage.network_detections`) its RoIs, RoI
   align, the second-stage head and its post-processing instead; with ``tta="flips"``
   steps 5-6 run on four mirrored views and their boxes are fused (`nerfrpn_jax.models.tta`);
7. boxes mapped back to voxels of ``plan.grid`` (centres and sizes over the resampling
   factor, theta unchanged).

The staged path of `detect.inference.ModelMethod.detect_field` runs the same library
functions as three programs with host copies in between; here `jax.jit` of the whole
function compiles to one executable (`compile_proposals`), and its gradient with respect to
the field parameters flows through sampling, resampling and the network (NMS and top-k only
select: the selected scores are differentiable functions of the field).

Boxes are (x, y, z, w, l, h, theta) (`nerfrpn_jax.boxes`) in voxels of the sampling grid;
``plan.grid.voxel_to_world_boxes`` gives metres.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.boxes import GridFrame
from nerfrpn_jax.data.batching import padded_shape
from nerfrpn_jax.models import tta as tta_lib
from nerfrpn_jax.models import two_stage
from nerfrpn_jax.models.detector import Detector
from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import sampler
from nerfrpn_jax.pipeline.resample import DEFAULT_TOLERANCE, Resampling, plan_resampling, resample_grid


@dataclasses.dataclass(frozen=True)
class SamplingPlan:
    """Everything static about one field -> boxes graph (hashable: one plan, one executable).

    Attributes:
      field_config: the field's architecture and world <-> field frame.
      grid: the sampling grid (world metres, (W, L, H) voxels).
      directions: (D, 3) unit world view directions RGB is averaged over, as nested tuples.
      delta: the paper's step length for alpha, field units.
      resampling: input grid -> detector voxel scale.
      padded_shape: (W', L', H') the resampled grid is zero-padded to.
      chunk: voxels per step of the sampler's `lax.map` (`default_chunk`).
    """

    field_config: field_lib.FieldConfig
    grid: GridFrame
    directions: tuple
    delta: float
    resampling: Resampling
    padded_shape: tuple[int, int, int]
    chunk: int

    def directions_array(self) -> np.ndarray:
        """(D, 3) float32."""
        return np.asarray(self.directions, np.float32).reshape(-1, 3)


def make_plan(field_config: field_lib.FieldConfig, grid: GridFrame, directions, *, trained_max_res: int,
              pad_multiple: int, delta: float = sampler.DEFAULT_DELTA, tolerance: float = DEFAULT_TOLERANCE,
              input_scale: float | None = None) -> SamplingPlan:
    """The plan of a field sampled on ``grid`` for a detector trained at ``trained_max_res``
    voxels on the longest side whose coarsest stride is ``pad_multiple``.

    ``tolerance`` and ``input_scale`` as in `nerfrpn_jax.pipeline.resample.plan_resampling`.
    """
    dirs = np.asarray(directions, np.float32)
    if dirs.ndim != 2 or dirs.shape[1] != 3 or len(dirs) < 1:
        raise ValueError(f"make_plan: directions must be (D, 3) with D >= 1, found {dirs.shape}")
    resampling = plan_resampling(grid.resolution, trained_max_res, tolerance=tolerance, scale=input_scale)
    padded = padded_shape([resampling.output_shape, (int(trained_max_res),) * 3], multiple=int(pad_multiple))
    chunk = default_chunk(int(np.prod(grid.resolution)), len(dirs), field_config.width)
    return SamplingPlan(field_config, grid, tuple(map(tuple, dirs.tolist())), float(delta), resampling,
                        padded, chunk)


def default_chunk(n_voxels: int, n_directions: int, width: int) -> int:
    """The sampler's chunk (`nerfrpn_jax.nerf.sampler.default_chunk`), but at most a quarter
    of the grid: with one chunk the `lax.map` loop disappears and XLA constant-folds the
    field over the (constant) voxel centres, ~10 s of compile time for a 64^3 grid on CPU."""
    return max(1, min(sampler.default_chunk(n_directions, width), -(-n_voxels // 4)))


def sample_for_detector(field_params, plan: SamplingPlan, alpha_offset=None):
    """Steps 1-4: (W, L, H, 4) sampled grid (R, G, B, alpha), and the (1, W', L', H', 4)
    padded detector input with its (1, W', L', H') bool mask. ``alpha_offset`` (W, L, H),
    when given, is added to the sampled alpha (its gradient is the score's sensitivity to
    the density at each voxel, `nerfrpn_jax.pipeline.saliency`)."""
    grid = sampler.sample_grid(field_params, plan.field_config, plan.grid, plan.directions_array(),
                               density_out="alpha", delta=plan.delta, chunk=plan.chunk)
    if alpha_offset is not None:
        grid = grid.at[..., 3].add(alpha_offset)
    resampled = resample_grid(grid, plan.resampling)
    extra = [(0, p - n) for p, n in zip(plan.padded_shape, resampled.shape[:3])]
    if any(e < 0 for _, e in extra):
        raise ValueError(f"sample_for_detector: resampled grid {resampled.shape[:3]} is larger than the "
                         f"plan's padded shape {plan.padded_shape}")
    padded = jnp.pad(resampled, extra + [(0, 0)])[None]
    mask = jnp.pad(jnp.ones(resampled.shape[:3], bool), extra)[None]
    return grid, padded, mask


def field_to_proposals(field_params, variables, detector: Detector, plan: SamplingPlan, *,
                       top_k: int | None = None, extras: Callable | None = None, alpha_offset=None,
                       stage: str = "auto", tta: str = "none", fuse_iou: float = tta_lib.DEFAULT_FUSE_IOU) -> dict:
    """Field parameters -> proposals (module doc), pure and traceable.

    Args:
      field_params: the field's parameter pytree (`nerfrpn_jax.nerf.field`).
      variables: the detector's variables ({"params": ..., **state}).
      detector: the module (static): a `Detector` or a `two_stage.TwoStageDetector`.
      plan: static `SamplingPlan`.
      top_k: keep the first k of the ``post_nms_top_k`` slots (static; None: all).
      extras: optional ``fn(outputs, mask) -> pytree`` of the head's raw outputs and the
        padded mask, evaluated in the same graph (e.g. an objectness heatmap).
      alpha_offset: optional (W, L, H) added to the sampled alpha (`sample_for_detector`).
      stage: static inference path of a two-stage model (`two_stage.resolve_stage`).
      tta, fuse_iou: static test-time augmentation ("none" or "flips", `nerfrpn_jax.models.tta`).

    Returns:
      dict: ``boxes`` (K, 7) voxels of ``plan.grid``, ``scores`` (K,) by descending score
      (0 in invalid slots), ``valid`` (K,) bool, ``grid`` the sampled (W, L, H, 4) grid,
      ``extras`` when asked for, and the path's own fields: ``levels`` (K,) int32 for the RPN;
      ``roi_indices``, ``rpn_scores`` and, with categories, ``categories`` (K,) int32 1..K
      and ``category_scores`` for a second stage.
    """
    grid, padded, mask = sample_for_detector(field_params, plan, alpha_offset)
    sizes = jnp.asarray(plan.resampling.valid_size, jnp.float32)[None]
    if tta_lib.check_tta(tta) == "flips":
        dets, outputs = tta_lib.tta_detections(detector, variables, padded, mask, sizes, stage, fuse_iou)
    else:
        dets, outputs = two_stage.network_detections(detector, variables, padded, mask, sizes, stage)
    props = jax.tree.map(lambda a: a[0], dets)
    k = props["scores"].shape[0] if top_k is None else min(int(top_k), props["scores"].shape[0])
    props = jax.tree.map(lambda a: a[:k], props)
    boxes = jnp.where(props["valid"][:, None], plan.resampling.boxes_to_input(props["boxes"]), 0.0)
    out = {**props, "boxes": boxes, "grid": grid}
    if extras is not None:
        out["extras"] = extras(outputs, mask)
    return out


_COMPILED: dict = {}


def compile_proposals(detector: Detector, plan: SamplingPlan, *, top_k: int | None = None,
                      extras: Callable | None = None, key=None, stage: str = "auto", tta: str = "none",
                      fuse_iou: float = tta_lib.DEFAULT_FUSE_IOU):
    """``jax.jit`` of `field_to_proposals` with the static parts bound:
    ``fn(field_params, variables) -> dict``. Cached per (detector configs, plan, top_k, key,
    stage, tta, fuse_iou), so a second field of the same plan compiles nothing; ``key`` names
    ``extras`` (callables are not compared)."""
    cache_key = (detector.config, getattr(detector, "second", None), plan, top_k,
                 key if extras is not None else None, stage, tta, fuse_iou)
    if cache_key not in _COMPILED:
        _COMPILED[cache_key] = jax.jit(
            lambda p, v: field_to_proposals(p, v, detector, plan, top_k=top_k, extras=extras, stage=stage,
                                            tta=tta, fuse_iou=fuse_iou))
    return _COMPILED[cache_key]


def score_objective(field_params, variables, detector: Detector, plan: SamplingPlan, *, ranks=None,
                    top_k: int | None = None):
    """Sum of the scores of the proposals at ``ranks`` (indices into the descending list;
    None: every valid slot of the first ``top_k``): the scalar to differentiate. NMS and
    top-k select which proposals count; their scores are smooth in the field parameters."""
    props = field_to_proposals(field_params, variables, detector, plan, top_k=top_k)
    scores = jnp.where(props["valid"], props["scores"], 0.0)
    if ranks is not None:
        scores = scores[jnp.asarray(ranks, jnp.int32)]
    return scores.sum()
