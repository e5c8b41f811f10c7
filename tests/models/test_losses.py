"""RPN losses: elementwise terms against numpy formulas, the anchor and FCOS objectives,
finiteness of values and gradients with padded voxels and with no GT box."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.models import anchor_targets as at
from nerfrpn_jax.models import detector, fcos_head, padding
from nerfrpn_jax.models import anchors as an
from nerfrpn_jax.models import fcos_targets as ft
from nerfrpn_jax.models import losses


def _np_sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def test_focal_bce_smooth_l1_against_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(0, 4, 500)
    y = (rng.uniform(size=500) < 0.3).astype(np.float64)
    p = _np_sigmoid(x)
    bce = -(y * np.log(p) + (1 - y) * np.log(1 - p))
    p_t = np.where(y == 1, p, 1 - p)
    a_t = np.where(y == 1, 0.25, 0.75)
    focal = a_t * (1 - p_t) ** 2 * bce
    fns = jax.jit(lambda x, y: (losses.sigmoid_bce(x, y), losses.sigmoid_focal_loss(x, y),
                                losses.smooth_l1(x, 1 / 9)))
    got = fns(x.astype(np.float32), y.astype(np.float32))
    np.testing.assert_allclose(got[0], bce, rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(got[1], focal, rtol=2e-5, atol=1e-7)
    a = np.abs(x)
    np.testing.assert_allclose(got[2], np.where(a < 1 / 9, 4.5 * a * a, a - 1 / 18), rtol=1e-5)
    # Stable at extreme logits.
    extreme = losses.sigmoid_bce(jnp.array([-200.0, 200.0]), jnp.array([1.0, 0.0]))
    np.testing.assert_allclose(extreme, [200.0, 200.0])


def test_box_iou_losses():
    a = np.array([[0, 0, 0, 2, 2, 2, 0.3], [0, 0, 0, 2, 2, 2, 0.0], [0, 0, 0, 2, 1, 1, 0.0]], np.float32)
    b = np.array([[0, 0, 0, 2, 2, 2, 0.3], [10, 0, 0, 2, 2, 2, 0.0], [0.5, 0, 0, 1, 1, 1, 0.0]], np.float32)
    got = jax.jit(lambda a, b: [losses.box_iou_loss(a, b, k) for k in losses.IOU_LOSSES])(a, b)
    iou, lin, giou, diou = (np.asarray(g) for g in got)
    np.testing.assert_allclose([iou[0], lin[0], giou[0], diou[0]], 0.0, atol=1e-5)
    # Disjoint unit-8 cubes: I = 0, U = 16.
    assert iou[1] == pytest.approx(math.log(17.0), rel=1e-5) and lin[1] == pytest.approx(1.0)
    assert giou[1] == pytest.approx(1 + (48 - 16) / 48, rel=1e-4)  # enclosing 12 x 2 x 2
    assert diou[1] == pytest.approx(1 + 100 / (144 + 4 + 4), rel=1e-4)
    # Pair 3: [0, 1] x [-.5, .5]^2 inside [-1, 1] x [-.5, .5]^2: I = 1, U = 2.
    assert iou[2] == pytest.approx(-math.log(2.0 / 3.0), rel=1e-5)
    assert lin[2] == pytest.approx(0.5, rel=1e-5)
    with pytest.raises(ValueError, match="kind must be one of"):
        losses.box_iou_loss(a, b, "l1")


# ----------------------------------------------------------------------------------------
# Anchor objective

SHAPES = [(4, 4, 2), (2, 2, 1), (1, 1, 1), (1, 1, 1)]
STRIDES = (4, 8, 16, 32)


def _gt_batch():
    gt = np.array([
        [[8.0, 6.0, 4.0, 8.0, 5.0, 6.0, 0.4], [3.0, 10.0, 4.0, 6.0, 4.0, 4.0, 0.0],
         [0.0] * 7],
        [[0.0] * 7] * 3,
    ], np.float32)
    mask = np.array([[True, True, False], [False, False, False]])
    return gt, mask


@pytest.fixture(scope="module")
def anchor_case():
    anchors = jnp.concatenate(an.pyramid_anchors(SHAPES))
    n = anchors.shape[0]
    valid = np.ones((2, n), bool)
    valid[0, : 13 * 8] = False  # padded cells
    gt, mask = _gt_batch()
    targets = jax.jit(at.anchor_targets)(jax.random.key(0), anchors, valid, gt, mask)
    return anchors, valid, gt, mask, targets


def _perfect_anchor_outputs(anchors, targets, n):
    deltas = jnp.zeros((2, n, 8))
    idx = targets["indices"]
    put = jax.vmap(lambda d, i, t, p: d.at[i].set(jnp.where(p[:, None], t, d[i])))
    return put(deltas, idx, targets["deltas"], targets["is_positive"])


def test_anchor_loss_values(anchor_case):
    anchors, _, _, _, targets = anchor_case
    n = anchors.shape[0]
    rng = np.random.default_rng(1)
    logits = jnp.asarray(rng.normal(size=(2, n)), jnp.float32)
    deltas = _perfect_anchor_outputs(anchors, targets, n)
    total, parts = jax.jit(losses.anchor_loss)(logits, deltas, anchors, targets)
    valid, pos, idx = (np.asarray(targets[k]) for k in ("valid", "is_positive", "indices"))
    x = np.take_along_axis(np.asarray(logits, np.float64), idx, 1)
    p = _np_sigmoid(x)
    bce = -(pos * np.log(p) + (1 - pos) * np.log(1 - p))
    assert float(parts["objectness"]) == pytest.approx(bce[valid].mean(), rel=1e-5)
    assert float(parts["box"]) == pytest.approx(0.0, abs=1e-6)
    assert float(total) == pytest.approx(float(parts["objectness"]), rel=1e-6)
    # An offset on the positives' dx: smooth L1 of 0.5 (linear branch) per positive / sampled.
    shifted = deltas.at[..., 0].add(0.5)
    _, parts = jax.jit(losses.anchor_loss)(logits, shifted, anchors, targets)
    expected = pos.sum() * (0.5 - 1 / 18) / valid.sum()
    assert float(parts["box"]) == pytest.approx(expected, rel=1e-5)
    # The IoU-type switch on decoded boxes: perfect deltas give ~0.
    linear_iou = jax.jit(functools.partial(losses.anchor_loss, reg_loss="linear_iou"))
    _, parts = linear_iou(logits, deltas, anchors, targets)
    assert float(parts["box"]) == pytest.approx(0.0, abs=1e-4)
    with pytest.raises(ValueError, match="reg_loss must be one of"):
        losses.anchor_loss(logits, deltas, anchors, targets, reg_loss="l2")


def test_anchor_loss_gradients_finite_with_no_gt_and_padding(anchor_case):
    anchors, valid, gt, mask, _ = anchor_case
    n = anchors.shape[0]

    def objective(outputs, valid, gt, mask):
        targets = at.anchor_targets(jax.random.key(0), anchors, valid, gt, mask)
        return losses.anchor_loss(outputs[0], outputs[1], anchors, targets)[0]

    vg = jax.jit(jax.value_and_grad(objective))
    outputs = (jnp.zeros((2, n)), jnp.full((2, n, 8), 0.1))
    for m in (mask, np.zeros_like(mask)):
        value, grads = vg(outputs, valid, gt, m)
        assert np.isfinite(float(value)) and all(bool(jnp.isfinite(g).all()) for g in grads)
        # Padded anchors receive no gradient.
        assert float(jnp.abs(grads[0][0, : 13 * 8]).max()) == 0.0


# ----------------------------------------------------------------------------------------
# FCOS objective, through the detector's `head_loss` on synthetic head outputs (one compiled
# value-and-grad shared by the tests below; the rotated-IoU gradient is slow to compile).

FCOS_SHAPES = [(8, 8, 4), (4, 4, 2), (2, 2, 1), (1, 1, 1)]
_LOCS, _STRIDES, _RANGES = ft.pyramid_locations(FCOS_SHAPES, STRIDES)
_N = _LOCS.shape[0]
_DET = detector.build_detector(head="fcos", width=16)


def _split_levels(flat, tail=()):
    out, start = [], 0
    for shape in FCOS_SHAPES:
        size = int(np.prod(shape))
        out.append(flat[:, start:start + size].reshape((flat.shape[0],) + shape + tail))
        start += size
    return out


def _voxel_mask(cells):
    """(B, 8, 8, 4) level-0 cell validity -> (B, 32, 32, 16) voxel mask."""
    for axis in (1, 2, 3):
        cells = jnp.repeat(cells, 4, axis=axis)
    return cells


def _fcos_objective(outputs, cells, gt, mask):
    cls, box, ctr = outputs
    levels = [{"cls_logits": c, "box": b, "centerness_logits": t} for c, b, t in
              zip(_split_levels(cls), _split_levels(box, (8,)), _split_levels(ctr))]
    batch = {"mask": _voxel_mask(cells), "boxes": gt, "box_mask": mask}
    total, parts = detector.head_loss(_DET, levels, batch, jax.random.key(0))
    valid = _flat_valid(batch["mask"])
    return total, (parts, ft.fcos_targets(_LOCS, _STRIDES, _RANGES, valid, gt, mask))


def _flat_valid(voxel_mask):
    return fcos_head.flatten_valid([padding.downsample_mask(voxel_mask, s) for s in STRIDES])


_fcos_vg = jax.jit(jax.value_and_grad(_fcos_objective, has_aux=True))


def _cells(padded=False):
    cells = np.ones((2, 8, 8, 4), bool)
    if padded:
        cells[:, 4:] = False  # the scenes end at x = 16 voxels
    return cells


def _fcos_gt():
    gt = np.array([
        [[10.0, 12.0, 6.0, 10.0, 6.0, 6.0, 0.5], [20.0, 8.0, 5.0, 6.0, 6.0, 6.0, 0.0],
         [14.0, 20.0, 8.0, 20.0, 12.0, 10.0, -0.3]],
        [[12.0, 12.0, 6.0, 8.0, 8.0, 5.0, 1.0], [0.0] * 7, [0.0] * 7],
    ], np.float32)
    return gt, np.array([[True, True, True], [True, False, False]])


def _fcos_outputs(rng):
    return (jnp.asarray(rng.normal(-2, 1, (2, _N)), jnp.float32),
            jnp.asarray(np.concatenate([rng.uniform(0, 3, (2, _N, 6)), rng.uniform(-0.5, 0.5, (2, _N, 2))],
                                       -1), jnp.float32),
            jnp.asarray(rng.normal(0, 1, (2, _N)), jnp.float32))


def test_fcos_loss_values():
    rng = np.random.default_rng(2)
    gt, mask = _fcos_gt()
    cells = _cells()
    outputs = _fcos_outputs(rng)
    (total, (parts, targets)), _ = _fcos_vg(outputs, cells, gt, mask)
    pos = np.asarray(targets["labels"])
    assert pos.sum() > 5
    x = np.asarray(outputs[0], np.float64)
    p = _np_sigmoid(x)
    focal = np.where(pos, 0.25 * (1 - p) ** 2 * -np.log(p), 0.75 * p**2 * -np.log(1 - p))
    assert float(parts["cls"]) == pytest.approx(focal.sum() / pos.sum(), rel=1e-4)
    c = np.asarray(targets["centerness"], np.float64)
    pc = _np_sigmoid(np.asarray(outputs[2], np.float64))
    bce = -(c * np.log(pc) + (1 - c) * np.log(1 - pc))
    assert float(parts["centerness"]) == pytest.approx(bce[pos].sum() / pos.sum(), rel=1e-4)
    assert float(total) == pytest.approx(float(parts["cls"] + parts["box"] + parts["centerness"]), rel=1e-6)
    # Perfect box outputs: the regression term vanishes.
    perfect = (outputs[0], jnp.where(pos[..., None], targets["box"], outputs[1]), outputs[2])
    (_, (parts, _)), _ = _fcos_vg(perfect, cells, gt, mask)
    assert float(parts["box"]) == pytest.approx(0.0, abs=1e-4)


def test_clip_offsets_is_a_straight_through_clamp_with_an_excess_penalty():
    box = jnp.array([[1.0, 2, 3, 4, 5, 6, -1.4, 1.5], [1.0, 2, 3, 4, 5, 6, 0.2, -0.5]])
    clipped, excess = losses.clip_offsets(box)
    np.testing.assert_allclose(np.asarray(clipped[:, 6:]), [[-0.5, 0.5], [0.2, -0.5]])
    np.testing.assert_allclose(np.asarray(clipped[:, :6]), np.asarray(box[:, :6]))
    np.testing.assert_allclose(np.asarray(excess), [0.9 + 1.0, 0.0], atol=1e-6)
    grad = jax.grad(lambda b: jnp.sum(losses.clip_offsets(b)[0] * jnp.arange(8.0)))(box)
    np.testing.assert_allclose(np.asarray(grad), np.broadcast_to(np.arange(8.0), (2, 8)))


def test_fcos_offsets_past_the_clamp_still_learn_the_yaw():
    # Raw offsets far outside [-0.5, 0.5] (where a plain clamp has zero gradient): descent on
    # the loss must move them back towards the range at the positives of rotated boxes.
    rng = np.random.default_rng(4)
    gt, mask = _fcos_gt()
    cls, box, ctr = _fcos_outputs(rng)
    box = box.at[..., 6].set(-1.4).at[..., 7].set(1.5)
    (_, (_, targets)), grads = _fcos_vg((cls, box, ctr), _cells(), gt, mask)
    pos = np.asarray(targets["labels"])
    g = np.asarray(grads[1])[pos][:, 6:]
    assert pos.sum() > 5
    assert np.all(g[:, 0] < 0) and np.all(g[:, 1] > 0), g  # increase alpha, decrease beta


@pytest.mark.parametrize("case", ["padded_voxels", "no_gt"])
def test_fcos_loss_gradients_finite(case):
    rng = np.random.default_rng(3)
    gt, mask = _fcos_gt()
    cells = _cells(padded=case == "padded_voxels")
    if case == "no_gt":
        mask[:] = False
    valid = np.asarray(_flat_valid(_voxel_mask(cells)))
    outputs = _fcos_outputs(rng)
    (total, (parts, targets)), grads = _fcos_vg(outputs, cells, gt, mask)
    assert np.isfinite(float(total)) and all(bool(jnp.isfinite(g).all()) for g in grads)
    if case == "no_gt":
        assert not np.asarray(targets["labels"]).any() and float(parts["box"]) == 0.0
    else:
        assert (~valid).sum() > 100 and np.asarray(targets["labels"]).any()
    # Padded locations contribute nothing.
    assert float(jnp.abs(grads[0][~valid]).max(initial=0.0)) == 0.0
    assert float(jnp.abs(grads[1][~valid]).max(initial=0.0)) == 0.0


def test_fcos_loss_rejects_unknown_kind():
    with pytest.raises(ValueError, match="reg_loss must be one of"):
        losses.fcos_loss(jnp.zeros((1, 2)), jnp.zeros((1, 2, 8)), jnp.zeros((1, 2)), jnp.ones((1, 2), bool),
                         {"labels": jnp.zeros((1, 2), bool)}, reg_loss="smooth_l1")



# ----------------------------------------------------------------------------------------
# Yaw gradients (issue 14): one location at the GT centre, stride 1, the prediction carrying the
# GT's hull and chosen midpoint offsets.

_CORNERS = {"corner (0.5, -0.5)": (0.5, -0.5), "corner (-0.5, 0.5)": (-0.5, 0.5)}


def _one_location(gt_box):
    gt = jnp.asarray([gt_box], jnp.float32)
    t = ft.assign_locations(gt[:, :3], jnp.ones(1), jnp.asarray([[-1.0, math.inf]]), jnp.ones(1, bool),
                            gt, jnp.ones(1, bool))
    assert bool(t["labels"][0])
    return {k: v[None] for k, v in t.items()}  # batch of 1


def _offset_loss(offsets, targets, offset_weight):
    box = targets["box"].at[..., 6:].set(offsets)
    return losses.fcos_loss(jnp.zeros((1, 1)), box, jnp.zeros((1, 1)), jnp.ones((1, 1), bool), targets,
                            offset_weight=offset_weight)[0]


_offset_vg = jax.jit(jax.value_and_grad(_offset_loss))


def _decoded_yaw_error_deg(offsets, targets, gt_box):
    box = targets["box"][0, 0].at[6:].set(jnp.clip(offsets, -0.5, 0.5))
    theta = float(fcos_head.decode_boxes(box, jnp.asarray(gt_box[:3]), 1.0)[6])
    quarter = math.pi / 2
    return math.degrees(abs((theta - gt_box[6] + quarter / 2) % quarter - quarter / 2))


def _descend(start, targets, offset_weight, steps=300, lr=0.01):
    offsets = jnp.asarray(start, jnp.float32)
    for _ in range(steps):
        offsets = offsets - lr * _offset_vg(offsets, targets, offset_weight)[1]
    return offsets


def _check_gradient(offsets, targets, offset_weight):
    """Non-zero and finite at ``offsets``, a descent direction there, and equal to central finite
    differences at a point 4 % closer to the range's centre (the exact corners are kinks of the
    rectification's max(r0, r1), where jnp returns the mean of the two one-sided slopes)."""
    offsets = jnp.asarray(offsets, jnp.float32)
    value, grad = _offset_vg(offsets, targets, offset_weight)
    grad = np.asarray(grad, np.float64)
    norm = np.linalg.norm(grad)
    assert np.all(np.isfinite(grad)) and norm > 0.05, grad
    step = jnp.asarray(1e-3 * grad / norm, jnp.float32)
    assert float(_offset_vg(offsets - step, targets, offset_weight)[0]) < float(value)
    inner = 0.96 * offsets
    grad_inner = np.asarray(_offset_vg(inner, targets, offset_weight)[1], np.float64)
    h = 1e-3
    for k in range(2):
        e = jnp.zeros(2).at[k].set(h)
        fd = (float(_offset_vg(inner + e, targets, offset_weight)[0])
              - float(_offset_vg(inner - e, targets, offset_weight)[0])) / (2 * h)
        assert fd == pytest.approx(grad_inner[k], rel=0.05, abs=0.02), (k, fd, grad_inner)


@pytest.mark.parametrize("yaw_deg", [30.0, -25.0])
@pytest.mark.parametrize("corner", list(_CORNERS))
def test_yaw_gradient_at_an_axis_aligned_prediction_of_a_rotated_target(yaw_deg, corner):
    gt_box = np.array([16.0, 16.0, 8.0, 8.0, 5.0, 6.0, math.radians(yaw_deg)])
    targets = _one_location(gt_box)
    start = _CORNERS[corner]
    assert _decoded_yaw_error_deg(jnp.asarray(start), targets, gt_box) > 20.0
    for weight in (0.0, 1.0):
        _check_gradient(start, targets, weight)
    # With the offset term, descent from either corner reaches the target's yaw.
    assert _decoded_yaw_error_deg(_descend(start, targets, 1.0), targets, gt_box) < 2.0


def test_iou_loss_alone_has_a_basin_at_the_wrong_corner():
    """The diagnosis behind the offset term (losses module doc): descent on the IoU loss from the
    corner on the far side of the target stops at a box 10+ degrees off the target's yaw."""
    gt_box = np.array([16.0, 16.0, 8.0, 6.0, 5.0, 6.0, math.radians(15.0)])
    targets = _one_location(gt_box)
    errors = {name: _decoded_yaw_error_deg(_descend(c, targets, 0.0), targets, gt_box)
              for name, c in _CORNERS.items()}
    assert errors["corner (0.5, -0.5)"] < 2.0  # the near side works
    assert errors["corner (-0.5, 0.5)"] > 10.0, errors


@pytest.mark.parametrize("start", [(0.2, -0.1), (-0.25, 0.05)])
def test_yaw_gradient_at_a_rotated_prediction_of_an_axis_aligned_target(start):
    gt_box = np.array([16.0, 16.0, 8.0, 8.0, 5.0, 6.0, 0.0])
    targets = _one_location(gt_box)
    assert float(targets["yaw_from_axis"][0, 0]) == 0.0
    assert _decoded_yaw_error_deg(jnp.asarray(start), targets, gt_box) > 15.0
    for weight in (0.0, 1.0):
        _check_gradient(start, targets, weight)
        assert _decoded_yaw_error_deg(_descend(start, targets, weight), targets, gt_box) < 2.0


def test_offset_term_values():
    """L_off: smooth L1 (beta 1/9) of the raw offsets against the GT's, at every positive; a
    near-axis GT also accepts the axis-aligned corner across the seam from its offsets."""
    rotated = _one_location(np.array([16.0, 16.0, 8.0, 8.0, 5.0, 6.0, math.radians(30.0)]))
    tilted = _one_location(np.array([16.0, 16.0, 8.0, 8.0, 5.0, 6.0, math.radians(-3.0)]))
    straight = _one_location(np.array([16.0, 16.0, 8.0, 8.0, 5.0, 6.0, 0.0]))
    near_own = (0.3 - 1 / 18) + 4.5 * 0.05**2
    cases = (
        (rotated, rotated["box"][..., 6:] + jnp.array([0.3, -0.05]), near_own),
        (tilted, tilted["box"][..., 6:] + jnp.array([0.3, -0.05]), near_own),
        # Axis-aligned GT (offsets (0.5, -0.5)) predicted at the other corner, 0.05 inside it.
        (straight, jnp.array([[[-0.45, 0.45]]]), 2 * 4.5 * 0.05**2),
    )
    for targets, offsets, expected in cases:
        box = targets["box"].at[..., 6:].set(offsets)
        _, parts = losses.fcos_loss(jnp.zeros((1, 1)), box, jnp.zeros((1, 1)), jnp.ones((1, 1), bool),
                                    targets, offset_weight=2.0)
        assert float(parts["offset"]) == pytest.approx(expected, rel=1e-4)
    # Past the seam window the GT has one target: the far corner costs its full distance.
    box = straight["box"].at[..., 6:].set(jnp.array([-0.45, 0.45]))
    _, parts = losses.fcos_loss(jnp.zeros((1, 1)), box, jnp.zeros((1, 1)), jnp.ones((1, 1), bool), straight,
                                offset_weight=2.0, offset_seam_yaw=-1.0)
    assert float(parts["offset"]) == pytest.approx(2 * (0.95 - 1 / 18), rel=1e-4)


def _shared_descent(yaws_deg, seam_deg, steps=400, lr=0.01):
    """One offset pair shared by locations whose GTs differ only in yaw (a detector that cannot
    tell them apart), descended from near the corner (0.5, -0.5) on the FCOS loss with the offset
    term; -> per-GT yaw errors, deg."""
    gts = [np.array([16.0, 16.0, 8.0, 8.0, 5.0, 6.0, math.radians(y)]) for y in yaws_deg]
    each = [_one_location(g) for g in gts]
    targets = {k: jnp.concatenate([t[k] for t in each], axis=1) for k in each[0]}
    n = len(gts)

    def loss(offsets):
        box = targets["box"].at[..., 6:].set(jnp.broadcast_to(offsets, (1, n, 2)))
        return losses.fcos_loss(jnp.zeros((1, n)), box, jnp.zeros((1, n)), jnp.ones((1, n), bool), targets,
                                offset_weight=1.0, offset_seam_yaw=math.radians(seam_deg))[0]

    grad = jax.jit(jax.grad(loss))
    offsets = jnp.asarray([0.45, -0.45])
    for _ in range(steps):
        offsets = offsets - lr * grad(offsets)
    return [_decoded_yaw_error_deg(offsets, {"box": t["box"]}, g) for t, g in zip(each, gts)]


def test_seam_rule_keeps_near_axis_boxes_within_their_tilt():
    """What the seam rule buys (losses module doc): near-axis GTs on both sides of the seam that
    the detector cannot tell apart (one tilted 7 degrees, two tilted -3). Regressed plainly, the
    shared offsets follow the 7-degree GT's and the other two are 11+ degrees off; with the seam
    rule the -3-degree GTs accept the axis-aligned corner, and no box is off by more than the
    largest tilt."""
    plain = _shared_descent([7.0, -3.0, -3.0], seam_deg=0.0)
    seam = _shared_descent([7.0, -3.0, -3.0], seam_deg=10.0)
    assert max(plain) > 10.0, plain
    assert max(seam) < 7.0, seam
