"""Oriented 3D boxes: the convention, rotated IoU and NMS.

See `nerfrpn_jax.boxes.convention` for the box format (x, y, z, w, l, h, theta).
"""

from nerfrpn_jax.boxes.convention import (
    AABB_DIM,
    BOX_DIM,
    GridFrame,
    aabb_to_boxes,
    axis_aligned_hull,
    bev_hull_extent,
    box_corners,
    box_corners_bev,
    box_volume,
    canonicalize_boxes,
    nearest_parameterisation,
    validate_boxes,
    wrap_angle,
    yaw_from_axis,
)
from nerfrpn_jax.boxes.iou import (
    aligned_iou_3d,
    aligned_iou_3d_elementwise,
    rotated_diou_3d,
    rotated_giou_3d,
    rotated_iou_3d,
    rotated_iou_3d_elementwise,
    rotated_overlap_3d,
)
from nerfrpn_jax.boxes.nms import batched_nms_3d, nms_3d
