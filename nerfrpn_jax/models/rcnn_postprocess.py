"""From second-stage outputs on the RoIs to the final scored (and categorised) boxes.

Per scene (paper supplement, test time):

1. the object probability ``softmax(logits)[1]`` of every valid RoI (`rcnn_head.objectness_scores`);
2. boxes: the RoIs refined by their deltas (`roi_coder.decode`), or the RoIs themselves with
   ``refine=False`` (objectness re-scoring only);
3. candidates kept when valid, score >= ``score_threshold`` (0.5) and every side >= ``min_size``;
4. greedy rotated 3D NMS at ``nms_iou`` (0.1) across all candidates (`nerfrpn_jax.boxes.nms_3d`),
   up to ``max_output`` survivors by descending score.

With category logits, each box also gets its best object category (background excluded) and
that category's probability (`rcnn_head.category_predictions`). Static shapes; scenes run one
after the other with `lax.map` (each NMS keeps its data-dependent fast path).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nerfrpn_jax.boxes import nms_3d
from nerfrpn_jax.models import roi_coder
from nerfrpn_jax.models.rcnn_head import category_predictions, objectness_scores

PAPER_SCORE_THRESHOLD = 0.5
PAPER_NMS_IOU = 0.1


def rcnn_detections(rois, roi_valid, outputs, *, score_threshold: float = PAPER_SCORE_THRESHOLD,
                    nms_iou: float = PAPER_NMS_IOU, max_output: int | None = None,
                    refine: bool = True, min_size: float = 1e-3):
    """Final detections of a batch.

    Args:
      rois: (B, N, 7) voxels (the RPN's proposals). roi_valid: (B, N) bool.
      outputs: `rcnn_head.RCNNHead` outputs on those RoIs: ``logits`` (B, N, 2), ``deltas``
        (B, N, 7), optionally ``category_logits`` (B, N, K + 1).
      max_output: static number of output slots K' (None: N).

    Returns:
      dict: ``boxes`` (B, K', 7) voxels, ``scores`` (B, K') object probabilities, ``valid``
      (B, K') bool, ``roi_indices`` (B, K') int32 into the RoIs; with category logits also
      ``categories`` (B, K') int32 in 1..K and ``category_scores`` (B, K'). Invalid slots hold 0.
    """
    rois = jnp.asarray(rois, jnp.float32)
    max_output = rois.shape[1] if max_output is None else int(max_output)
    with_categories = "category_logits" in outputs

    def one(args):
        boxes, valid, out = args
        scores = objectness_scores(out["logits"])
        if refine:
            boxes = roi_coder.decode(out["deltas"], boxes)
        keep = (valid & (scores >= score_threshold)
                & jnp.all(boxes[:, 3:6] >= min_size, axis=-1) & jnp.all(jnp.isfinite(boxes), -1))
        idx, ok = nms_3d(jnp.where(keep[:, None], boxes, 1.0), jnp.where(keep, scores, -jnp.inf),
                         nms_iou, max_output, valid=keep)
        ok = ok & keep[idx]
        result = {
            "boxes": jnp.where(ok[:, None], boxes[idx], 0.0),
            "scores": jnp.where(ok, scores[idx], 0.0),
            "valid": ok,
            "roi_indices": jnp.where(ok, idx, 0).astype(jnp.int32),
        }
        if with_categories:
            cat, prob = category_predictions(out["category_logits"][idx])
            result["categories"] = jnp.where(ok, cat, 0)
            result["category_scores"] = jnp.where(ok, prob, 0.0)
        return result

    return jax.lax.map(one, (rois, jnp.asarray(roi_valid, bool), dict(outputs)))
