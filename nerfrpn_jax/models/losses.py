"""RPN losses: elementwise terms and the anchor / FCOS objectives (paper eq. 3 and 6).

Anchor RPN (`anchor_loss`): ``L = L_obj + reg_weight * L_reg`` (reg_weight 5.0). ``L_obj`` is
the binary cross entropy averaged over the sampled anchors of the whole batch; ``L_reg`` sums
over sampled positives and divides by the number of sampled anchors (torchvision's RPN
normalisation), with either smooth L1 (beta 1/9) on the 8 deltas or an IoU-type loss on the
decoded boxes (``reg_loss`` in ``"smooth_l1", "iou", "linear_iou", "giou", "diou"``).

FCOS RPN (`fcos_loss`): ``L = L_cls + reg_weight * L_reg + L_ctr + offset_weight * L_off``
(reg_weight 1.0, offset_weight 0 in the paper). ``L_cls``: sigmoid focal loss (alpha 0.25,
gamma 2) summed over valid locations / max(num_pos, 1); ``L_reg``: IoU-type loss on boxes
decoded from the 8 outputs, weighted by the centerness target and divided by its sum; ``L_ctr``:
centerness BCE summed over positives / max(num_pos, 1); ``L_off`` (`offset_term`): smooth L1
(beta 1/9) of the raw midpoint offsets against their targets, summed over the two, at every
positive, with the seam rule for near-axis GTs (below), weighted and normalised as ``L_reg``.
Counts are taken over the whole batch, as the reference concatenates its images. As in the
reference, the FCOS boxes are decoded about the origin in units of the level stride (both
prediction and target), so the ``+1`` smoothing of the IoU loss acts on stride-unit volumes.

Midpoint offsets under IoU-type losses. Decoding clamps the offsets ``(alpha, beta)`` to
[-0.5, 0.5], and axis-aligned boxes (most of any indoor dataset) encode to the corner (0.5, -0.5)
of that range: a plain clamp lets the raw outputs drift past it, where every gradient is zero
and the yaw can never be learned again (the first shipped model predicted axis-aligned boxes
for every rotated object that way). So the losses decode through `clip_offsets`: the clamp in
the forward pass, the identity in the backward pass (straight-through), plus the L1 excess
``sum(relu(|offset| - 0.5))`` added to each positive's regression term, which pulls raw outputs
back into the range.

Why ``L_off``. The IoU loss alone does not teach the yaw. For a fixed hull the boxes that touch
all four hull edges form a loop (yaw modulo pi/2), which the offsets cut open at the axis-aligned
box: it is both corners (0.5, -0.5) and (-0.5, 0.5) of the range (`AXIS_CORNERS`), and a
near-axis yaw of either sign sits next to one of them. Each corner is a basin of the IoU loss:
descending from the "wrong" corner ends at a local minimum 18-36 degrees off the target's yaw
(4x2, 3x2.5, 2x2 and 6x1 stride boxes at 15 and 75 degrees, 2000 descent steps of 0.01;
experiments/diagnose_yaw.py), and the first shipped model's offsets sat next to (-0.5, 0.5) at
every positive while 74 % of the rotated targets lie on the other side. ``L_off`` is convex in
the offsets, so it pulls across.

The seam rule. A GT within ``offset_seam_yaw`` of an axis has its offsets next to one corner or
the other with the sign of its tilt, which a detector can barely see: regressing them plainly
averages the two corners into a 45-degree box (measured: 150 fine-tuning steps with the plain
term on rotated GTs only took the axis-aligned boxes' median yaw error from 2.1 to 19.5
degrees, experiments/results/yaw_remedies.json). So for those GTs ``L_off`` is the smaller of
the distance to their own offsets and the distance to the axis-aligned corner on the other side
of the seam: a prediction may sit at either corner (the box then is at most
``offset_seam_yaw`` off), and nothing is averaged. GTs farther from the axes have one target.

IoU-type losses: ``"iou"`` = ``-log((I + 1) / (U + 1))`` (UnitBox with the reference's +1),
``"linear_iou"`` = ``1 - IoU``, ``"giou"`` = ``1 - GIoU``, ``"diou"`` = ``1 - DIoU``, all on
rotated 3D boxes (`nerfrpn_jax.boxes`). Terms at masked-out entries are computed on harmless
stand-in boxes so that every loss and gradient is finite, including with no GT box at all.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.boxes import rotated_diou_3d, rotated_giou_3d, rotated_overlap_3d
from nerfrpn_jax.models import box_coder, fcos_head

IOU_LOSSES = ("iou", "linear_iou", "giou", "diou")
# ``offset_seam_yaw`` default: 10 degrees, the yaw error under which a box counts as axis-aligned
# in the evaluation (`nerfrpn_jax.evaluation`), above the generator's wall-aligned tilts (<= 2.9 deg).
DEFAULT_OFFSET_SEAM_YAW = math.radians(10.0)
# (2, 2) the two corners of the offset range (alpha, beta) that decode to the axis-aligned box.
AXIS_CORNERS = np.array([[0.5, -0.5], [-0.5, 0.5]], np.float32)
ANCHOR_REG_LOSSES = ("smooth_l1",) + IOU_LOSSES


def _safe_div(num, den):
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def clip_offsets(box):
    """(..., 8) box outputs / deltas with the last two (the midpoint offsets) clamped to
    [-0.5, 0.5] straight-through, and (...) their L1 excess over that range (module doc)."""
    offsets = box[..., 6:]
    clipped = offsets + jax.lax.stop_gradient(jnp.clip(offsets, -0.5, 0.5) - offsets)
    excess = jnp.sum(jax.nn.relu(jnp.abs(offsets) - 0.5), axis=-1)
    return jnp.concatenate([box[..., :6], clipped], axis=-1), excess


def sigmoid_bce(logits, targets):
    """Elementwise binary cross entropy with logits, numerically stable. Same shapes."""
    return jnp.maximum(logits, 0.0) - logits * targets + jnp.log1p(jnp.exp(-jnp.abs(logits)))


def sigmoid_focal_loss(logits, targets, alpha: float = 0.25, gamma: float = 2.0):
    """Elementwise focal loss (Lin et al. 2017), torchvision's ``sigmoid_focal_loss`` formula:
    ``a_t (1 - p_t)^gamma BCE`` with ``p_t = p y + (1 - p)(1 - y)``, ``a_t = a y + (1 - a)(1 - y)``
    (``alpha < 0`` disables the weighting)."""
    p = jax.nn.sigmoid(logits)
    p_t = p * targets + (1.0 - p) * (1.0 - targets)
    loss = sigmoid_bce(logits, targets) * (1.0 - p_t) ** gamma
    if alpha >= 0:
        loss = loss * (alpha * targets + (1.0 - alpha) * (1.0 - targets))
    return loss


def smooth_l1(diff, beta: float = 1.0 / 9.0):
    """Elementwise smooth L1 (Huber / beta) of a difference: 0.5 x^2 / beta below beta."""
    a = jnp.abs(diff)
    return jnp.where(a < beta, 0.5 * a * a / beta, a - 0.5 * beta)


def offset_term(offsets, target_offsets, near_axis, beta: float = 1.0 / 9.0):
    """Per-location ``L_off`` with the seam rule (module doc).

    Args:
      offsets: (..., 2) raw predicted midpoint offsets (alpha, beta).
      target_offsets: (..., 2) the GT's offsets (`box_coder.boxes_to_midpoint`).
      near_axis: (...) bool, True where the GT is within the seam window of an axis.
      beta: smooth-L1 beta, offset units.

    Returns:
      (...) smooth L1 summed over the two offsets, against the target, or where ``near_axis``
      against the nearer of the target and the axis-aligned corner across the seam from it.
    """
    own = jnp.sum(smooth_l1(offsets - target_offsets, beta), axis=-1)
    near_first = (target_offsets[..., 0] - target_offsets[..., 1] >= 0)[..., None]
    across = jnp.where(near_first, AXIS_CORNERS[1], AXIS_CORNERS[0])
    other = jnp.sum(smooth_l1(offsets - across, beta), axis=-1)
    return jnp.where(near_axis, jnp.minimum(own, other), own)


def box_iou_loss(pred, target, kind: str = "iou"):
    """Elementwise IoU-type loss of broadcastable (..., 7) yawed boxes -> (...) (module doc)."""
    if kind == "iou" or kind == "linear_iou":
        inter, union = rotated_overlap_3d(pred, target)
        if kind == "iou":
            return -jnp.log((inter + 1.0) / (union + 1.0))
        return 1.0 - _safe_div(inter, union)
    if kind == "giou":
        return 1.0 - rotated_giou_3d(pred, target)
    if kind == "diou":
        return 1.0 - rotated_diou_3d(pred, target)
    raise ValueError(f"box_iou_loss: kind must be one of {IOU_LOSSES}, found {kind!r}")


def anchor_loss(logits, deltas, anchors, targets, *, reg_loss: str = "smooth_l1",
                reg_weight: float = 5.0, smooth_l1_beta: float = 1.0 / 9.0):
    """The anchor RPN objective.

    Args:
      logits: (B, N) objectness logits; deltas: (B, N, 8) (`anchor_head.flatten_outputs`).
      anchors: (N, 6) anchors, voxels.
      targets: `anchor_targets.anchor_targets` output ((B, S) arrays).
      reg_loss: one of `ANCHOR_REG_LOSSES`.

    Returns:
      (total, {"objectness": L_obj, "box": L_reg}) scalars.
    """
    if reg_loss not in ANCHOR_REG_LOSSES:
        raise ValueError(f"anchor_loss: reg_loss must be one of {ANCHOR_REG_LOSSES}, found {reg_loss!r}")
    idx, valid, pos = targets["indices"], targets["valid"], targets["is_positive"]
    num_sampled = jnp.maximum(jnp.sum(valid), 1).astype(jnp.float32)
    s_logits = jnp.take_along_axis(logits, idx, axis=1)
    s_deltas = jnp.take_along_axis(deltas, idx[..., None], axis=1)
    obj = jnp.sum(jnp.where(valid, sigmoid_bce(s_logits, pos.astype(s_logits.dtype)), 0.0)) / num_sampled
    if reg_loss == "smooth_l1":
        per_anchor = jnp.sum(smooth_l1(s_deltas - targets["deltas"], smooth_l1_beta), axis=-1)
    else:
        s_deltas, excess = clip_offsets(s_deltas)
        pred_boxes = box_coder.decode_deltas(s_deltas, anchors[idx])
        per_anchor = box_iou_loss(pred_boxes, targets["gt_boxes"], reg_loss) + excess
    box = jnp.sum(jnp.where(pos, per_anchor, 0.0)) / num_sampled
    return obj + reg_weight * box, {"objectness": obj, "box": box}


# Stand-in FCOS box output: an axis-aligned cube of side 1 stride about the location.
_UNIT_BOX = np.array([0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, -0.5], np.float32)


def fcos_loss(cls_logits, box, centerness_logits, location_valid, targets, *,
              reg_loss: str = "iou", reg_weight: float = 1.0, focal_alpha: float = 0.25,
              focal_gamma: float = 2.0, offset_weight: float = 0.0,
              offset_seam_yaw: float = DEFAULT_OFFSET_SEAM_YAW, offset_beta: float = 1.0 / 9.0):
    """The FCOS RPN objective.

    Args:
      cls_logits, centerness_logits: (B, N); box: (B, N, 8) (`fcos_head.flatten_outputs`).
      location_valid: (B, N) bool, False on padding voxels (excluded from every term).
      targets: `fcos_targets.fcos_targets` output.
      reg_loss: one of `IOU_LOSSES`.
      offset_weight: weight of ``L_off`` (module doc); 0 is the paper's loss.
      offset_seam_yaw: radians; GTs this close to an axis (``targets["yaw_from_axis"]``) take
        the seam rule in ``L_off`` (module doc).
      offset_beta: smooth-L1 beta of ``L_off`` (offset units).

    Returns:
      (total, {"cls": L_cls, "box": L_reg, "centerness": L_ctr, "offset": L_off}) scalars.
    """
    if reg_loss not in IOU_LOSSES:
        raise ValueError(f"fcos_loss: reg_loss must be one of {IOU_LOSSES}, found {reg_loss!r}")
    pos = targets["labels"] & location_valid
    num_pos = jnp.maximum(jnp.sum(pos), 1).astype(jnp.float32)
    labels = pos.astype(cls_logits.dtype)
    focal = sigmoid_focal_loss(cls_logits, labels, focal_alpha, focal_gamma)
    cls = jnp.sum(jnp.where(location_valid, focal, 0.0)) / num_pos
    ctr_target = jnp.where(pos, targets["centerness"], 0.0)
    pred_box, excess = clip_offsets(jnp.where(pos[..., None], box, _UNIT_BOX))
    target_box = jnp.where(pos[..., None], targets["box"], _UNIT_BOX)
    origin = jnp.zeros(box.shape[:-1] + (3,), box.dtype)
    per_loc = box_iou_loss(fcos_head.decode_boxes(pred_box, origin, 1.0),
                           fcos_head.decode_boxes(target_box, origin, 1.0), reg_loss) + excess
    reg = _safe_div(jnp.sum(ctr_target * per_loc), jnp.sum(ctr_target))
    raw_offsets = jnp.where(pos[..., None], box, _UNIT_BOX)[..., 6:]
    near_axis = targets["yaw_from_axis"] <= offset_seam_yaw
    per_loc_off = offset_term(raw_offsets, target_box[..., 6:], near_axis, offset_beta)
    off = _safe_div(jnp.sum(jnp.where(pos, ctr_target * per_loc_off, 0.0)), jnp.sum(ctr_target))
    ctr_bce = sigmoid_bce(centerness_logits, ctr_target)
    ctr = jnp.sum(jnp.where(pos, ctr_bce, 0.0)) / num_pos
    total = cls + reg_weight * reg + ctr + offset_weight * off
    return total, {"cls": cls, "box": reg, "centerness": ctr, "offset": off}
