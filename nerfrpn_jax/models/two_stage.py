"""The two-stage detector: the RPN (`detector`), its proposals as RoIs, rotated RoI align on the
FPN features and the second-stage head (paper supplement; reference notes section 9).

Variables. `TwoStageDetector` holds the RPN's submodules under the RPN's own names
(``features``: backbone + FPN, ``head``: the RPN head) and the second stage under ``rcnn``
(`rcnn_head.RCNNHead`), so an RPN checkpoint's variables are a subset of a two-stage model's
(``train.init_from`` warm-starts stage 2 from an RPN). ``apply(variables, grid, train)``
returns the RPN head's raw outputs exactly as `detector.Detector` does (the RPN-only path);
initialisation also initialises the second-stage head (on zero RoI features).

Per batch (static shapes throughout, units voxels, boxes in the `nerfrpn_jax.boxes` convention):

1. ``forward``: features (list of (B, W_l, L_l, H_l, C) levels) and the RPN outputs;
2. RoIs: `detector.proposals_from_outputs` with the second stage's own post-processing
   (``roi_nms_iou`` 0.3 and ``num_rois`` 2,500 in the paper): (B, N, 7) boxes, (B, N) valid;
3. `roi_align.multilevel_roi_align` per scene (vmapped), each RoI enlarged by ``enlarge``
   (1.2), max-pooled to ``output_size``^3 (3) bins from the FPN level its size selects;
   With ``grid_width`` > 0 (beyond the paper) the input grid itself is sampled in each RoI too,
   enlarged by ``grid_enlarge`` (1.5), to ``grid_pool_size``^3 (8) bins, trilinear and averaged
   (`roi_align.roi_align_3d` at stride 1);
4. ``classify``: `RCNNHead` on the pooled features (and the RoIs, for its ``roi_geometry``
   option, and the grid samples, for its grid branch) -> objectness logits, RoI-frame deltas,
   optional K + 1 category logits (category 0 = background, 1..K = the config's vocabulary in
   order);
5. training: `rcnn_targets.rcnn_targets` samples ``num_samples`` (256) RoIs (with the GT boxes
   appended, and ``jitter_gt`` jittered copies of each turned by up to ``jitter_yaw_deg``)
   before step 3 and `rcnn_losses.rcnn_loss` scores them; prediction:
   `rcnn_postprocess.rcnn_detections` (score >= 0.5, NMS 0.1, refined or re-scored RoIs).
   Beyond the paper, ``refine_steps`` > 1 iterates steps 3-4 at test time (iterative box
   regression, as Gidaris & Komodakis 2015 and Cascade R-CNN's test-time loop): each pass's
   refined boxes become the next pass's RoIs, and the last pass's head gives the deltas and the
   scores. The head is the same in every pass; a head trained with jittered GT RoIs
   (``jitter_gt``) corrects part of a RoI's error per pass (on validation rooms the yaw of
   rotated free-standing objects, which one pass moves only part of the way). With
   ``refine_top_k`` k, passes 2..K run on the k RoIs the first pass scores highest only (each
   RoI's passes are independent of the others'); the rest keep their first pass.

Freezing (``freeze_rpn``, the default for training on top of a trained RPN): the extractor and
the RPN head run in inference mode (batch-norm running statistics, no dropout) behind
``stop_gradient``, no RPN loss is added, and the trainer masks their updates
(`nerfrpn_jax.train.model.trainable_mask`). Fine-tuning (``freeze_rpn=False``) adds the RPN
loss weighted by ``rpn_loss_weight`` and trains everything; the RoIs themselves are always
``stop_gradient`` (as Faster R-CNN's approximate joint training).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from nerfrpn_jax.models import (
    anchor_head,
    anchors,
    fcos_head,
    rcnn_losses,
    rcnn_postprocess,
    rcnn_targets,
    roi_align,
    roi_coder,
)
from nerfrpn_jax.models.backbones import FeatureExtractor
from nerfrpn_jax.models.detector import (
    Detector,
    DetectorConfig,
    head_loss,
    proposals_from_outputs,
)
from nerfrpn_jax.models.rcnn_head import RCNNHead, objectness_scores

PAPER_NUM_ROIS = 2500
PAPER_ROI_NMS_IOU = 0.3
# Inference paths: "rpn" the RPN alone; "rescore" the RoIs scored by the second stage;
# "refine" the RoIs refined by its deltas too; "auto" (`resolve_stage`).
STAGES = ("auto", "rpn", "rescore", "refine")


@dataclasses.dataclass(frozen=True)
class SecondStageConfig:
    """Static settings of the second stage (paper defaults; units voxels).

    RoIs: ``num_rois`` proposals after NMS at ``roi_nms_iou``. RoI align: ``output_size``,
    ``sampling_ratio``, ``pool``, ``enlarge``, ``level_mode`` (`roi_align`). Head:
    ``head_convs``, ``conv_width``, ``roi_geometry``, ``grid_width`` (`rcnn_head.RCNNHead`;
    False / 0: the paper's head), ``categories`` (the K names of category ids 1..K; empty:
    no category output); the grid branch's RoI sampling ``grid_pool_size``, ``grid_enlarge``.
    Targets: ``fg_iou``, ``num_samples``, ``positive_fraction``, ``jitter_gt``,
    ``jitter_yaw_deg`` (`rcnn_targets.rcnn_targets`). Loss:
    ``box_weight`` (lambda), ``yaw_weight``, ``category_weight`` (`rcnn_losses.rcnn_loss`). Test time: ``score_threshold``, ``nms_iou``,
    ``max_detections`` (None: ``num_rois``), ``refine`` (False: re-score the RoIs only),
    ``refine_steps`` (passes of the head when refining, module doc), ``refine_top_k`` (passes
    2.. on this many RoIs, the first pass's best; None: all).
    Training: ``freeze_rpn``, ``rpn_loss_weight`` (module doc).
    """

    num_rois: int = PAPER_NUM_ROIS
    roi_nms_iou: float = PAPER_ROI_NMS_IOU
    output_size: int = 3
    sampling_ratio: int = 2
    pool: str = "max"
    enlarge: float = roi_align.DEFAULT_ENLARGE
    level_mode: str = "size"
    head_convs: int = 0
    conv_width: int | None = None
    roi_geometry: bool = False
    grid_width: int = 0
    grid_pool_size: int = 8
    grid_enlarge: float = 1.5
    categories: tuple = ()
    fg_iou: float = rcnn_targets.PAPER_FG_IOU
    num_samples: int = 256
    positive_fraction: float = 0.5
    jitter_gt: int = 0
    jitter_yaw_deg: float = 45.0
    box_weight: float = rcnn_losses.PAPER_BOX_WEIGHT
    yaw_weight: float = 1.0
    category_weight: float = 1.0
    score_threshold: float = rcnn_postprocess.PAPER_SCORE_THRESHOLD
    nms_iou: float = rcnn_postprocess.PAPER_NMS_IOU
    max_detections: int | None = None
    refine: bool = True
    refine_steps: int = 1
    refine_top_k: int | None = None
    freeze_rpn: bool = True
    rpn_loss_weight: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "categories", tuple(str(c) for c in self.categories))
        if len(set(self.categories)) != len(self.categories):
            raise ValueError(f"SecondStageConfig: categories must be distinct, found {self.categories}")
        if self.num_rois < 1 or self.num_samples < 1:
            raise ValueError(f"SecondStageConfig: num_rois and num_samples must be >= 1, found "
                             f"{self.num_rois}, {self.num_samples}")
        rules = (("grid_width", self.grid_width >= 0, ">= 0"), ("grid_pool_size", self.grid_pool_size >= 2, ">= 2"),
                 ("grid_enlarge", self.grid_enlarge > 0, "> 0"), ("jitter_gt", self.jitter_gt >= 0, ">= 0"),
                 ("jitter_yaw_deg", 0 <= self.jitter_yaw_deg <= 90, "in [0, 90]"),
                 ("yaw_weight", self.yaw_weight >= 0, ">= 0"),  # NaN fails every comparison
                 ("refine_steps", self.refine_steps >= 1, ">= 1"),
                 ("refine_top_k", self.refine_top_k is None or (isinstance(self.refine_top_k, int)
                                                                and not isinstance(self.refine_top_k, bool)
                                                                and self.refine_top_k >= 1), "an int >= 1 or None"))
        bad = [f"{name} {rule}, found {getattr(self, name)!r}" for name, ok, rule in rules if not ok]
        if bad:
            raise ValueError(f"SecondStageConfig: need {'; '.join(bad)}")

    @property
    def num_categories(self) -> int:
        return len(self.categories)


def second_stage_config(config: SecondStageConfig | Mapping | None = None) -> SecondStageConfig:
    """A `SecondStageConfig` from itself, a dict / ConfigDict of its fields, or None (defaults).

    Raises:
      ValueError: an unknown field (naming it) or an invalid value."""
    if isinstance(config, SecondStageConfig):
        return config
    fields = {} if config is None else dict(config.to_dict() if hasattr(config, "to_dict") else config)
    known = {f.name for f in dataclasses.fields(SecondStageConfig)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise ValueError(f"second_stage_config: unknown option(s) {unknown}; options: {sorted(known)}")
    return SecondStageConfig(**fields)


class TwoStageDetector(nn.Module):
    """RPN + second stage (module doc). ``__call__(grid (B, W, L, H, C), train)`` -> the RPN
    head's per-level raw outputs (as `Detector`)."""

    config: DetectorConfig = DetectorConfig()
    second: SecondStageConfig = SecondStageConfig()

    def setup(self):
        c = self.config
        self.features = FeatureExtractor(backbone_name=c.backbone, backbone_kwargs=dict(c.backbone_kwargs),
                                         fpn_channels=c.width, lowering=c.lowering,
                                         mixed_precision=c.mixed_precision, remat=c.remat, dtype=c.dtype)
        conv = dict(lowering=c.lowering, mixed_precision=c.mixed_precision)
        if c.head == "anchor":
            self.head = anchor_head.AnchorHead(width=c.width, num_anchors=len(anchors.anchor_ratios()),
                                               num_convs=c.head_convs, **conv)
        else:
            self.head = fcos_head.FCOSHead(width=c.width, num_convs=c.head_convs,
                                           num_levels=len(self.rpn.strides), num_groups=c.fcos_num_groups,
                                           num_scales=c.fcos_num_scales, **conv)
        s = self.second
        self.rcnn = RCNNHead(num_convs=s.head_convs, conv_width=s.conv_width,
                             roi_geometry=s.roi_geometry, grid_width=s.grid_width,
                             num_categories=s.num_categories, **conv)

    @property
    def rpn(self) -> Detector:
        """The RPN alone (same variables, the RPN's own post-processing)."""
        return Detector(self.config, parent=None)

    @property
    def roi_source(self) -> Detector:
        """The RPN with the second stage's RoI post-processing (``num_rois``, ``roi_nms_iou``)."""
        return Detector(dataclasses.replace(self.config, post_nms_top_k=self.second.num_rois,
                                            pre_nms_top_k=max(self.config.pre_nms_top_k, self.second.num_rois),
                                            nms_iou=self.second.roi_nms_iou), parent=None)

    @property
    def strides(self) -> tuple[int, ...]:
        return self.rpn.strides

    def forward(self, grid, train: bool = False):
        """(features: list of (B, W_l, L_l, H_l, C), RPN outputs: list of per-level dicts)."""
        features = self.features(grid, train)
        return features, self.head(features)

    def classify(self, pooled, rois, grid_pooled=None):
        """`RCNNHead` outputs of pooled RoI features (..., S, S, S, C), their RoIs (..., 7) and,
        with the grid branch, the input grid sampled in them (..., G, G, G, C_in)."""
        return self.rcnn(pooled, rois, grid_pooled)

    def __call__(self, grid, train: bool = False):
        features, outputs = self.forward(grid, train)
        if self.is_initializing():
            s = self.second.output_size
            width = features[0].shape[-1] * (len(features) if self.second.level_mode == "all" else 1)
            g = self.second.grid_pool_size
            grid_pooled = (jnp.zeros((1, g, g, g, grid.shape[-1]), features[0].dtype)
                           if self.second.grid_width else None)
            self.classify(jnp.zeros((1, s, s, s, width), features[0].dtype), jnp.ones((1, 7), jnp.float32),
                          grid_pooled)
        return outputs


def build_two_stage(config: DetectorConfig | Mapping | None = None,
                    second: SecondStageConfig | Mapping | None = None) -> TwoStageDetector:
    """A `TwoStageDetector` from RPN options (as `detector.build_detector`) and second-stage ones."""
    from nerfrpn_jax.models.detector import build_detector

    return TwoStageDetector(build_detector(config).config, second_stage_config(second))


def pool_rois(model: TwoStageDetector, features, rois, sizes, grid):
    """RoI align of a batch: features list of (B, W_l, L_l, H_l, C), rois (B, N, 7) voxels,
    sizes (B, 3) unpadded scene extent (voxels), grid (B, W, L, H, C_in) the input ->
    (pooled (B, N, S, S, S, C'), grid_pooled (B, N, G, G, G, C_in) or None without the grid
    branch)."""
    s = model.second
    sizes = jnp.asarray(sizes, jnp.float32)

    def one(feats, boxes, size):
        return roi_align.multilevel_roi_align(feats, boxes, model.strides, level_mode=s.level_mode,
                                              output_size=s.output_size, sampling_ratio=s.sampling_ratio,
                                              pool=s.pool, enlarge=s.enlarge, scene_size=size)

    def one_grid(volume, boxes, size):
        return roi_align.roi_align_3d(volume, boxes, 1.0, output_size=s.grid_pool_size, sampling_ratio=2,
                                      pool="avg", enlarge=s.grid_enlarge, scene_size=size)

    pooled = jax.vmap(one)(list(features), rois, sizes)
    return pooled, (jax.vmap(one_grid)(grid, rois, sizes) if s.grid_width else None)


def sizes_from_mask(mask):
    """(B, W, L, H) bool real voxels -> (B, 3) float32 extent (last real index + 1 per axis)."""
    out = []
    for axis in (1, 2, 3):
        other = tuple(a for a in (1, 2, 3) if a != axis)
        occupied = jnp.any(mask, axis=other)  # (B, n)
        index = jnp.arange(1, occupied.shape[1] + 1)
        out.append(jnp.max(jnp.where(occupied, index, 0), axis=1))
    return jnp.stack(out, axis=1).astype(jnp.float32)


def loss_fn(model: TwoStageDetector, params, state, batch, key, *, train: bool = True, rngs=None):
    """Training objective of the two-stage detector.

    Args:
      params, state: the ``"params"`` collection and the other collections.
      batch: as `detector.loss_fn`, plus optional ``labels`` (B, M) int32 category ids
        (1..K, < 1 unknown: `rcnn_targets`). The scene extent comes from ``batch["mask"]``
        (`sizes_from_mask`), so augmented batches need no updated ``sizes``.
      key: `jax.random` key (RPN anchor sampling and RoI sampling).
      train: training mode of the RPN when it is not frozen. rngs: e.g. {"dropout": key}.

    Returns:
      ``(loss, (parts, new_state))``; parts: ``rcnn_objectness``, ``rcnn_box``,
      ``rcnn_category``, ``rcnn_foreground`` and, when the RPN trains, its loss terms.
    """
    s = model.second
    rpn_key, roi_key = jax.random.split(key)
    variables = {"params": params, **state}
    frozen = s.freeze_rpn or not train
    if frozen:
        features, outputs = model.apply(variables, batch["grid"], False, method=TwoStageDetector.forward)
        features, outputs = jax.lax.stop_gradient((features, outputs))
        new_state, rpn_total, parts = dict(state), 0.0, {}
    else:
        mutable = list(state) or False
        result = model.apply(variables, batch["grid"], True, mutable=mutable, rngs=rngs or {},
                             method=TwoStageDetector.forward)
        (features, outputs), new_state = result if mutable else (result, state)
        rpn_total, parts = head_loss(model.rpn, outputs, batch, rpn_key)
        parts, new_state = dict(parts), dict(new_state)
    sizes = sizes_from_mask(batch["mask"])
    rois = proposals_from_outputs(model.roi_source, jax.lax.stop_gradient(outputs), batch["mask"], sizes)
    targets = rcnn_targets.rcnn_targets(
        roi_key, jax.lax.stop_gradient(rois["boxes"]), rois["valid"], batch["boxes"], batch["box_mask"],
        batch.get("labels") if s.num_categories else None, fg_iou=s.fg_iou,
        num_samples=s.num_samples, positive_fraction=s.positive_fraction, jitter_gt=s.jitter_gt,
        jitter_yaw_deg=s.jitter_yaw_deg)
    pooled, grid_pooled = pool_rois(model, features, targets["rois"], sizes, batch["grid"])
    head_out = model.apply(variables, pooled, targets["rois"], grid_pooled, method=TwoStageDetector.classify)
    rcnn_total, rcnn_parts = rcnn_losses.rcnn_loss(head_out, targets, box_weight=s.box_weight,
                                                   category_weight=s.category_weight, yaw_weight=s.yaw_weight)
    total = rcnn_total + s.rpn_loss_weight * rpn_total
    parts.update({"rcnn_objectness": rcnn_parts["objectness"], "rcnn_box": rcnn_parts["box"],
                  "rcnn_category": rcnn_parts["category"],
                  "rcnn_foreground": rcnn_parts["num_foreground"].astype(jnp.float32)})
    return total, (parts, new_state)


def stage_outputs(model: TwoStageDetector, variables, batch, refine_steps: int | None = None):
    """Inference up to the second-stage head: ``rois`` (B, N, 7), ``roi_scores`` (B, N) RPN
    scores, ``roi_valid`` (B, N), ``head`` (`RCNNHead` outputs on the RoIs) and
    ``rpn_outputs`` (the RPN head's raw outputs), from
    ``batch["grid"]``, ``batch["mask"]`` and ``batch["sizes"]`` (B, 3).

    With ``refine_steps`` k > 1 (None: the config's) the head runs k times, each pass on the
    boxes the previous one refined (module doc): ``rois`` are then the last pass's RoIs (the
    RPN's boxes refined k - 1 times) and ``head`` its outputs, so `detections` refining them
    gives the k-th refinement. With the config's ``refine_top_k`` t < N, passes 2..k run on the
    t valid RoIs of highest first-pass object probability; the other RoIs keep the RPN's box
    and the first pass's outputs. Static unrolled loop, static shapes."""
    steps = model.second.refine_steps if refine_steps is None else int(refine_steps)
    if steps < 1:
        raise ValueError(f"stage_outputs: refine_steps must be >= 1, found {refine_steps}")
    features, outputs = model.apply(variables, batch["grid"], False, method=TwoStageDetector.forward)
    rois = proposals_from_outputs(model.roi_source, outputs, batch["mask"], batch["sizes"])

    def head_on(boxes):
        pooled, grid_pooled = pool_rois(model, features, boxes, batch["sizes"], batch["grid"])
        return model.apply(variables, pooled, boxes, grid_pooled, method=TwoStageDetector.classify)

    boxes, valid = rois["boxes"], rois["valid"]
    head = head_on(boxes)
    if steps > 1:
        num = boxes.shape[1]
        top_k = min(model.second.refine_top_k or num, num)
        if top_k < num:
            scores = jnp.where(valid, objectness_scores(head["logits"]), -jnp.inf)
            index = jax.lax.top_k(scores, top_k)[1]  # (B, t)
            take = jax.vmap(lambda a, i: a[i])
            full_boxes, full_head = boxes, head
            boxes, valid, head = take(boxes, index), take(valid, index), jax.tree.map(lambda a: take(a, index), head)
        for _ in range(steps - 1):
            boxes = jnp.where(valid[..., None], roi_coder.decode(head["deltas"], boxes), boxes)
            head = head_on(boxes)
        if top_k < num:
            put = jax.vmap(lambda full, i, part: full.at[i].set(part))
            boxes = put(full_boxes, index, boxes)
            head = jax.tree.map(lambda full, part: put(full, index, part), full_head, head)
    return {"rois": boxes, "roi_scores": rois["scores"], "roi_valid": rois["valid"], "head": head,
            "rpn_outputs": outputs}


def detections(model: TwoStageDetector, stage: dict, *, refine: bool | None = None,
               score_threshold: float | None = None):
    """Final boxes from `stage_outputs` (`rcnn_postprocess.rcnn_detections` with the config's
    test-time settings; ``refine`` / ``score_threshold`` override them), plus ``rpn_scores``
    (B, K): the RPN score of each kept box's RoI."""
    s = model.second
    dets = dict(rcnn_postprocess.rcnn_detections(
        stage["rois"], stage["roi_valid"], stage["head"],
        score_threshold=s.score_threshold if score_threshold is None else score_threshold,
        nms_iou=s.nms_iou, max_output=s.max_detections or s.num_rois,
        refine=s.refine if refine is None else refine))
    dets["rpn_scores"] = jnp.take_along_axis(stage["roi_scores"], dets["roi_indices"], axis=1)
    return dets


def predict(model: TwoStageDetector, variables, batch):
    """Final detections of a batch (inference mode): ``boxes`` (B, K, 7) voxels, ``scores``
    (B, K) object probabilities, ``valid`` (B, K), with categories ``categories`` (B, K) in
    1..K and ``category_scores``; also the RoIs' RPN scores of the kept boxes (``rpn_scores``)."""
    return network_detections(model, variables, batch["grid"], batch["mask"], batch["sizes"])[0]


def resolve_stage(detector, stage: str = "auto") -> str:
    """The inference path of ``detector`` (a `Detector` or `TwoStageDetector`) for ``stage``
    in `STAGES`: "auto" is "rpn" for an RPN and, for a two-stage model, "refine" when its
    config refines, else "rescore".

    Raises:
      ValueError: an unknown stage, or a second-stage path asked of an RPN."""
    if stage not in STAGES:
        raise ValueError(f"stage must be one of {', '.join(STAGES)}, found {stage!r}")
    is_two_stage = isinstance(detector, TwoStageDetector)
    if stage == "auto":
        return ("refine" if detector.second.refine else "rescore") if is_two_stage else "rpn"
    if stage != "rpn" and not is_two_stage:
        raise ValueError(f"stage {stage!r} needs a two-stage model; this one is an RPN")
    return stage


def network_detections(detector, variables, grid, mask, sizes, stage: str = "auto"):
    """Boxes of a padded batch by ``stage`` (`resolve_stage`), inference mode, traceable.

    Args:
      detector: `Detector` or `TwoStageDetector`. variables: its variables.
      grid: (B, W, L, H, C) padded input. mask: (B, W, L, H) bool real voxels.
      sizes: (B, 3) unpadded extent, voxels.

    Returns:
      (detections, rpn_outputs): the RPN path's `proposals_from_outputs` dict (``boxes``
      (B, K, 7) voxels, ``scores``, ``valid``, ``levels``), or the second stage's `detections`
      plus ``rpn_scores`` (the RoI's RPN score per box); and the RPN head's raw outputs."""
    stage = resolve_stage(detector, stage)
    if stage == "rpn":
        rpn = detector.rpn if isinstance(detector, TwoStageDetector) else detector
        outputs = rpn.apply(variables, grid, False)
        return proposals_from_outputs(rpn, outputs, mask, sizes), outputs
    stage_out = stage_outputs(detector, variables, {"grid": grid, "mask": mask, "sizes": sizes},
                              refine_steps=None if stage == "refine" else 1)
    return detections(detector, stage_out, refine=stage == "refine"), stage_out["rpn_outputs"]
