"""Second-stage targets on hand-built scenes: matching thresholds, appended GT, balanced seeded
sampling with static shapes, deltas, category targets with and without labels."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.boxes import rotated_iou_3d
from nerfrpn_jax.models import rcnn_targets as rt
from nerfrpn_jax.models import roi_coder

GT = np.array([[10.0, 10.0, 5.0, 4.0, 4.0, 4.0, 0.0],
               [30.0, 10.0, 5.0, 6.0, 2.0, 4.0, 0.5]], np.float32)


def _shifted(box, dx):
    b = box.copy()
    b[0] += dx
    return b


# RoIs: IoU with GT 0 of a 4-wide cube shifted by dx along x is (4 - dx) / (4 + dx).
# dx = 1: 0.6 (fg), dx = 2.4: 0.25 (fg, the boundary), dx = 2.5: 0.2308 (bg), far away (bg),
# one near GT 1 (fg, label 2), one invalid slot that would be fg.
ROIS = np.stack([_shifted(GT[0], 1.0), _shifted(GT[0], 2.4), _shifted(GT[0], 2.5),
                 np.array([60.0, 60.0, 5.0, 4.0, 4.0, 4.0, 0.0], np.float32),
                 _shifted(GT[1], 0.3), GT[0]])
ROI_VALID = np.array([True, True, True, True, True, False])
LABELS = np.array([3, 2], np.int32)

# Called eagerly: the variants then share the one compiled (jitted) IoU matrix.
_targets = rt.rcnn_targets


N = 64  # every call uses (B, N, M) = (2, 64, 2) and S = 16: one compilation per variant
S = 16


def _batch():
    """Scene 0: the hand-built RoIs, then invalid rows. Scene 1: 30 foreground candidates near
    GT 0, 30 far-away background ones, 4 invalid rows."""
    rng = np.random.default_rng(0)
    rois = np.zeros((2, N, 7), np.float32)
    rois[..., 3:6] = 1.0
    rois[0, :6] = ROIS
    rois[1, :30] = GT[0] + np.array([1.0, 0, 0, 0, 0, 0, 0]) * rng.uniform(0, 1, (30, 1))
    rois[1, 30:60] = [80.0, 80.0, 5.0, 4.0, 4.0, 4.0, 0.0]
    valid = np.zeros((2, N), bool)
    valid[0, :6] = ROI_VALID
    valid[1, :60] = True
    return rois, valid, np.stack([GT, GT]), np.ones((2, 2), bool), np.stack([LABELS, LABELS])


def test_match_rois_thresholds():
    labels, matched, iou = rt.match_rois(ROIS, ROI_VALID, GT, np.ones(2, bool))
    np.testing.assert_allclose(iou[:3], [0.6, 0.25, 1.5 / 6.5], atol=1e-5)
    np.testing.assert_array_equal(labels, [1, 1, 0, 0, 1, -1])
    np.testing.assert_array_equal(np.asarray(matched)[[0, 1, 2, 4]], [0, 0, 0, 1])
    assert iou[5] == -1.0
    labels, _, _ = rt.match_rois(ROIS, ROI_VALID, GT, np.ones(2, bool), fg_iou=0.5, bg_iou=0.24)
    np.testing.assert_array_equal(labels, [1, -1, 0, 0, 1, -1])
    with pytest.raises(ValueError, match="bg_iou"):
        rt.match_rois(ROIS, ROI_VALID, GT, np.ones(2, bool), fg_iou=0.2, bg_iou=0.3)


def test_sample_contents_and_deltas():
    t = _targets(jax.random.PRNGKey(0), *_batch(), num_samples=S)
    t = jax.tree.map(lambda a: np.asarray(a[0]), t)
    # Scene 0, N' = 64 + 2 rows: fg = RoIs 0, 1, 4 and both appended GT (rows 64, 65): 5 <= 8,
    # all taken; then the 2 background RoIs; the other 9 slots unused.
    np.testing.assert_array_equal(t["is_foreground"], [1] * 5 + [0] * 11)
    np.testing.assert_array_equal(t["valid"], [1] * 7 + [0] * 9)
    assert set(t["indices"][:5]) == {0, 1, 4, 64, 65} and set(t["indices"][5:7]) == {2, 3}
    all_rois = np.concatenate([_batch()[0][0], GT])
    np.testing.assert_allclose(t["rois"][:7], all_rois[t["indices"][:7]])
    matched = np.where(np.isin(t["indices"][:5], [4, 65]), 1, 0)
    np.testing.assert_allclose(t["matched_boxes"][:5], GT[matched])
    np.testing.assert_allclose(t["iou"][:5][t["indices"][:5] >= 64], 1.0, atol=1e-5)
    np.testing.assert_allclose(t["deltas"][:5], roi_coder.encode(GT[matched], t["rois"][:5]),
                               atol=1e-6)
    assert np.all(t["deltas"][5:] == 0)
    np.testing.assert_array_equal(t["categories"][:7], np.concatenate([LABELS[matched], [0, 0]]))
    np.testing.assert_array_equal(t["category_valid"], t["valid"])


def test_sampling_is_seeded_and_balanced():
    args = _batch()
    a = _targets(jax.random.PRNGKey(1), *args, num_samples=S)
    b = _targets(jax.random.PRNGKey(1), *args, num_samples=S)
    c = _targets(jax.random.PRNGKey(2), *args, num_samples=S)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    # Scene 1: 31 fg candidates (30 + GT 0; GT 1 has no RoI near it, its own row is fg too: 32),
    # 30 background: exactly S / 2 of each, all slots used.
    assert int(a["is_foreground"][1].sum()) == S // 2 and bool(a["valid"][1].all())
    assert not np.array_equal(np.sort(a["indices"][1, :8]), np.sort(c["indices"][1, :8]))
    assert a["deltas"].shape == (2, S, 7) and a["indices"].dtype == jnp.int32


def test_no_valid_gt_and_unlabelled_scenes():
    rois, valid, gt, mask, labels = _batch()
    t = _targets(jax.random.PRNGKey(0), rois, valid, gt, np.zeros_like(mask), labels,
                 num_samples=S)
    assert not bool(t["is_foreground"].any())
    np.testing.assert_array_equal(t["valid"].sum(1), [5, S])  # background only
    assert np.all(np.isfinite(np.asarray(t["deltas"]))) and np.all(np.asarray(t["deltas"]) == 0)
    assert not bool(t["category_valid"].any())  # no valid labelled GT: no category targets
    # Scene 0 labelled, scene 1 unknown labels (-1): background has a target only in scene 0,
    # the foreground of scene 1 none.
    labels = np.array([[3, 2], [-1, -1]], np.int32)
    t = _targets(jax.random.PRNGKey(0), rois, valid, gt, mask, labels, num_samples=S)
    np.testing.assert_array_equal(t["category_valid"][0], t["valid"][0])
    assert not bool(t["category_valid"][1].any())
    # An explicit has_labels=True for scene 1 trains its background as class 0.
    t = _targets(jax.random.PRNGKey(0), rois, valid, gt, mask, labels, np.array([True, True]),
                 num_samples=S)
    bg1 = np.asarray(t["valid"][1] & ~t["is_foreground"][1])
    np.testing.assert_array_equal(np.asarray(t["category_valid"][1]), bg1)
    np.testing.assert_array_equal(np.asarray(t["categories"][1])[bg1], 0)


def test_without_appended_gt_and_bad_shapes():
    rois, valid, gt, mask, labels = _batch()
    # Two more invalid rows keep the (66, 2) IoU matrix of the appended-GT calls.
    pad = lambda a: np.concatenate([a, np.repeat(a[:, -1:], 2, 1)], 1)
    t = _targets(jax.random.PRNGKey(0), pad(rois), pad(valid), gt, mask, labels, num_samples=S,
                 append_gt=False)
    assert int(t["is_foreground"][0].sum()) == 3 and int(t["valid"][0].sum()) == 5
    assert int(np.max(t["indices"])) < N
    with pytest.raises(ValueError, match=r"rois \(B, N, 7\)"):
        rt.rcnn_targets(jax.random.PRNGKey(0), ROIS, ROI_VALID, gt, mask)
    with pytest.raises(ValueError, match="gt_labels shape"):
        rt.rcnn_targets(jax.random.PRNGKey(0), rois, valid, gt, mask, labels[:, :1])


def test_jittered_gt_copies_stay_within_their_ranges_and_are_seeded():
    boxes = jnp.asarray(np.stack([GT, GT]))
    a = np.asarray(rt.jitter_boxes(jax.random.PRNGKey(3), boxes, 3, 45.0))
    assert a.shape == (2, 6, 7)
    np.testing.assert_array_equal(a, rt.jitter_boxes(jax.random.PRNGKey(3), boxes, 3, 45.0))
    src = np.tile(np.stack([GT, GT]), (1, 3, 1))  # copy-major
    f = rt.JITTER_FRACTION
    assert np.all(np.abs(a[..., :3] - src[..., :3]) <= f * src[..., 3:6] + 1e-5)
    assert np.all(np.abs(np.log(a[..., 3:6] / src[..., 3:6])) <= f + 1e-5)
    turn = (a[..., 6] - src[..., 6] + np.pi / 2) % np.pi - np.pi / 2  # yaw modulo a half turn
    assert np.all(np.abs(turn) <= np.deg2rad(45.0) + 1e-5) and np.std(turn) > 0.1
    assert np.all((a[..., 6] >= -np.pi / 2) & (a[..., 6] < np.pi / 2))


def test_jittered_gt_rows_are_appended_after_the_gt_and_teach_the_yaw():
    rois, valid, gt, mask, labels = _batch()
    t = rt.rcnn_targets(jax.random.PRNGKey(0), rois, valid, gt, mask, labels, num_samples=S,
                        jitter_gt=4, jitter_yaw_deg=40.0)
    idx, fg = np.asarray(t["indices"]), np.asarray(t["is_foreground"])
    assert idx.max() < N + 2 * (1 + 4)
    jittered = fg & (idx >= N + 2)
    assert jittered.any()
    # a jittered RoI's yaw target undoes its turn: decoded, it is its GT box again
    decoded = np.asarray(roi_coder.decode(t["deltas"], t["rois"]))
    np.testing.assert_allclose(
        np.asarray(rotated_iou_3d(jnp.asarray(decoded[jittered]), jnp.asarray(GT))).max(axis=1), 1.0,
        atol=1e-4)
    assert np.abs(np.asarray(t["deltas"])[..., 6][jittered]).max() > 0.01
    # without jitter the sample is that of the plain call (same key use)
    plain = rt.rcnn_targets(jax.random.PRNGKey(0), rois, valid, gt, mask, labels, num_samples=S)
    again = rt.rcnn_targets(jax.random.PRNGKey(0), rois, valid, gt, mask, labels, num_samples=S, jitter_gt=0)
    np.testing.assert_array_equal(plain["indices"], again["indices"])
