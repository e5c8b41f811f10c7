"""A small deterministic training run on rooms whose objects are all rotated: the FCOS loss must
teach the yaw (issue 14).

Rooms: 32 x 32 x 16 voxel occupancy grids (float64 sub-sampled, then float32) with two solid
boxes each, yawed 15-35 degrees either way from the axes. Model: one stride-4 conv and one conv
as the backbone, the real `FCOSHead` (one level), `fcos_targets` and `losses.fcos_loss`. The
offset outputs start at the corner (-0.5, 0.5) of their range, where the first shipped model sat
(every box decoded axis-aligned). Metric: the median yaw error (modulo 90 degrees) of the boxes
decoded at the positive locations, against their GT, must fall well below its step-0 value
under the training loss with the offset term (``offset_weight`` 1). (Here, with the hull learnt
at the same time from a wrong start, the IoU loss alone also gets there: 20.2 -> 0.6 degrees
against 0.5 with the term, measured on 4 such rooms; the trap the term removes is the one next
to a right hull, tests/models/test_losses.py::test_iou_loss_alone_has_a_basin_at_the_wrong_corner.)
"""

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from nerfrpn_jax.models import fcos_head, fcos_targets, losses
from nerfrpn_jax.models.conv3d import Conv3D

SHAPE = (32, 32, 16)  # W, L, H voxels
STRIDE = 4
NUM_ROOMS = 2
STEPS = 150


def _occupancy(boxes, shape=SHAPE, samples=2):
    """(W, L, H) float32 fraction of each voxel inside any box (float64 point tests)."""
    axes = [np.arange(n) + 0.5 for n in shape]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    occ = np.zeros(shape)
    for dx in offsets:
        for dy in offsets:
            for dz in offsets:
                p = centres + np.array([dx, dy, dz])
                inside = np.zeros(shape, bool)
                for x, y, z, w, l, h, t in boxes:
                    d = p - np.array([x, y, z])
                    u = d[..., 0] * math.cos(t) + d[..., 1] * math.sin(t)
                    v = -d[..., 0] * math.sin(t) + d[..., 1] * math.cos(t)
                    inside |= (np.abs(u) <= w / 2) & (np.abs(v) <= l / 2) & (np.abs(d[..., 2]) <= h / 2)
                occ += inside
    return (occ / samples**3).astype(np.float32)


def _rooms(seed=0):
    """NUM_ROOMS rooms of two rotated boxes: grids (R, W, L, H, 1), boxes (R, 2, 7) voxels."""
    rng = np.random.default_rng(seed)
    grids, all_boxes = [], []
    for _ in range(NUM_ROOMS):
        boxes = []
        for cx in (9.0, 23.0):
            yaw = math.radians(rng.uniform(15, 35)) * rng.choice([-1, 1])
            boxes.append([cx, rng.uniform(12, 20), 6.0, rng.uniform(8, 10), rng.uniform(5, 7), 8.0, yaw])
        grids.append(_occupancy(boxes)[..., None])
        all_boxes.append(boxes)
    return np.stack(grids), np.asarray(all_boxes, np.float32)


class TinyFCOS(nn.Module):
    """Two convs (stride 4) as the backbone, then the real FCOS head on one level."""

    @nn.compact
    def __call__(self, grid):
        x = nn.relu(Conv3D(16, kernel_size=4, strides=4, lowering="lax")(grid))
        x = nn.relu(Conv3D(16, kernel_size=3, lowering="lax")(x))
        return fcos_head.FCOSHead(width=16, num_convs=1, num_levels=1, lowering="lax")([x])[0]


def _yaw_errors_deg(box_out, targets, locs, boxes):
    """Yaw errors (deg, modulo 90) of the boxes decoded at every positive, against their GT."""
    pos = np.asarray(targets["labels"])
    decoded = np.asarray(fcos_head.decode_boxes(box_out, locs, float(STRIDE)))[pos]
    gt = np.asarray(boxes)[np.nonzero(pos)[0], np.asarray(targets["matched"])[pos]]
    quarter = math.pi / 2
    return np.degrees(np.abs((decoded[:, 6] - gt[:, 6] + quarter / 2) % quarter - quarter / 2))


def _train(offset_weight):
    """(median yaw error at step 0, after STEPS steps (deg), number of positives)."""
    grids, boxes = _rooms()
    level = tuple(n // STRIDE for n in SHAPE)
    locs, strides, ranges = fcos_targets.pyramid_locations([level], [STRIDE], [(-1.0, math.inf)])
    valid = np.ones((NUM_ROOMS, locs.shape[0]), bool)
    targets = fcos_targets.fcos_targets(locs, strides, ranges, valid, boxes, np.ones(boxes.shape[:2], bool))
    assert np.all(np.asarray(targets["yaw_from_axis"])[np.asarray(targets["labels"])] > math.radians(14))

    model = TinyFCOS()
    init = model.init(jax.random.key(0, impl="rbg"), grids)["params"]
    # Start where the first shipped model sat: offsets at the corner (-0.5, 0.5), distances 1 stride.
    bias = init["FCOSHead_0"]["bbox_pred"]["bias"]
    init["FCOSHead_0"]["bbox_pred"]["bias"] = bias.at[:6].set(1.0).at[6:].set(jnp.array([-0.5, 0.5]))
    tx = optax.adam(3e-3)

    def forward(params):
        out = model.apply({"params": params}, grids)
        box = out["box"].reshape(NUM_ROOMS, -1, fcos_head.BOX_DIM)
        return out["cls_logits"].reshape(NUM_ROOMS, -1), box, out["centerness_logits"].reshape(NUM_ROOMS, -1)

    def loss(params):
        cls, box, ctr = forward(params)
        return losses.fcos_loss(cls, box, ctr, valid, targets, offset_weight=offset_weight)[0]

    @jax.jit
    def train(params):
        def step(_, carry):
            params, opt_state = carry
            updates, opt_state = tx.update(jax.grad(loss)(params), opt_state, params)
            return optax.apply_updates(params, updates), opt_state

        return jax.lax.fori_loop(0, STEPS, step, (params, tx.init(params)))[0]

    predict = jax.jit(lambda p: forward(p)[1])
    before = _yaw_errors_deg(predict(init), targets, locs, boxes)
    after = _yaw_errors_deg(predict(train(init)), targets, locs, boxes)
    return float(np.median(before)), float(np.median(after)), len(before)


def test_training_teaches_the_yaw_of_rotated_objects():
    before, after, positives = _train(1.0)
    assert positives >= 4 * NUM_ROOMS
    assert before > 15.0  # axis-aligned boxes for 15-35 degree objects
    assert after < 0.3 * before, (before, after)
