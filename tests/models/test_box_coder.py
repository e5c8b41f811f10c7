"""Midpoint-offset coder: round trips, the vertex rule, clamps, rectification, gradients."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from nerfrpn_jax.boxes import box_corners_bev, canonicalize_boxes, rotated_iou_3d_elementwise
from nerfrpn_jax.models import box_coder as bc

SPECIAL_YAWS = [0.0, 1e-6, -1e-6, 1e-3, -1e-3, math.pi / 2, -math.pi / 2, math.pi / 2 - 1e-6,
                -math.pi / 2 + 1e-6, float(np.float32(math.pi / 2)), math.pi, -math.pi, 3.0, -3.0]


def _random_boxes(rng, n, yaws=None):
    yaws = rng.uniform(-4, 4, n) if yaws is None else np.asarray(yaws)
    n = len(yaws)
    return np.stack([rng.uniform(0, 100, n), rng.uniform(0, 100, n), rng.uniform(0, 50, n),
                     rng.uniform(1, 40, n), rng.uniform(1, 40, n), rng.uniform(1, 30, n), yaws],
                    -1).astype(np.float32)


def _anchors_near(rng, boxes):
    centre = boxes[:, :3] + rng.uniform(-4, 4, (len(boxes), 3))
    half = rng.uniform(4, 32, (len(boxes), 3))
    return np.concatenate([centre - half, centre + half], -1).astype(np.float32)


_roundtrip = jax.jit(lambda b, a: bc.decode_deltas(bc.encode_deltas(b, a), a))
_encode = jax.jit(bc.boxes_to_midpoint, static_argnames="snap_tol")
_decode = jax.jit(bc.midpoint_to_boxes)
_iou = jax.jit(rotated_iou_3d_elementwise)


def _canonical_params(boxes):
    """Canonical (w >= l) parameters with yaw as a unit vector doubled (mod-pi invariant)."""
    c = np.asarray(canonicalize_boxes(boxes), np.float64)
    return np.concatenate([c[:, :6], np.cos(2 * c[:, 6:]), np.sin(2 * c[:, 6:])], -1)


def test_round_trip_every_yaw():
    rng = np.random.default_rng(0)
    yaws = np.concatenate([rng.uniform(-4, 4, 2000), SPECIAL_YAWS, np.linspace(-math.pi, math.pi, 721)])
    boxes = _random_boxes(rng, 0, yaws)
    anchors = _anchors_near(rng, boxes)
    out = np.asarray(_roundtrip(boxes, anchors))
    assert np.all(np.asarray(_iou(out, boxes)) > 0.999)
    # Parameters agree up to the box symmetries (w <-> l with yaw + pi/2, yaw mod pi), except
    # where the snap rule moved a yaw by < 1e-4 rad; skip near-square boxes whose w/l order
    # is not stable.
    ok = np.abs(boxes[:, 3] - boxes[:, 4]) > 0.5
    np.testing.assert_allclose(_canonical_params(out)[ok], _canonical_params(boxes)[ok], atol=2e-3)


@settings(max_examples=60, deadline=None)
@given(theta=st.floats(-7, 7), w=st.floats(0.5, 80), l=st.floats(0.5, 80), h=st.floats(0.5, 40),
       shift=st.floats(-5, 5))
@example(theta=6.103515625e-05, w=1.0, l=33.0, h=1.0, shift=0.0)  # snapped: a 33 x 1 box turned 6e-5
def test_round_trip_property(theta, w, l, h, shift):
    """Decoding the encoding gives the box back, as snapped (`bc.snap_yaw`: a yaw within
    1e-4 rad of an axis is encoded as on it, which costs a long thin box up to ~0.1 % IoU)."""
    box = np.array([[40.0, 30.0, 20.0, w, l, h, theta]], np.float32)
    anchor = np.array([[20 + shift, 10.0, 5.0, 60.0, 50 - shift, 35.0]], np.float32)
    out = _roundtrip(box, anchor)
    snapped = box.copy()
    snapped[0, 6] = float(bc.snap_yaw(jnp.float32(theta)))
    assert float(_iou(out, snapped)[0]) > 0.999


def test_decoded_yaw_range_and_hull():
    rng = np.random.default_rng(1)
    boxes = _random_boxes(rng, 500)
    hull, offsets = _encode(boxes)
    out = np.asarray(_decode(hull, offsets))
    assert np.all(out[:, 6] >= -math.pi / 2) and np.all(out[:, 6] < math.pi / 2)
    assert np.all(np.abs(np.asarray(offsets)) <= 0.5)
    corners = np.asarray(box_corners_bev(boxes))
    np.testing.assert_allclose(np.asarray(hull)[:, [0, 1]], corners.min(1), atol=1e-3)
    np.testing.assert_allclose(np.asarray(hull)[:, [3, 4]], corners.max(1), atol=1e-3)


def test_offsets_are_the_hull_touching_vertices():
    """alpha, beta against an oracle: x of the max-y corner and y of the max-x corner."""
    rng = np.random.default_rng(2)
    boxes = _random_boxes(rng, 300)
    boxes[:, 6] = rng.uniform(0.01, math.pi / 2 - 0.01, 300) * rng.choice([-1, 1], 300)
    corners = np.asarray(box_corners_bev(boxes), np.float64)
    top = corners[np.arange(300), corners[:, :, 1].argmax(1)]
    right = corners[np.arange(300), corners[:, :, 0].argmax(1)]
    extent = corners.max(1) - corners.min(1)
    alpha = (top[:, 0] - boxes[:, 0]) / extent[:, 0]
    beta = (right[:, 1] - boxes[:, 1]) / extent[:, 1]
    _, offsets = _encode(boxes)
    np.testing.assert_allclose(np.asarray(offsets), np.stack([alpha, beta], -1), atol=2e-5)


def test_axis_aligned_rule_and_snap():
    base = np.array([10, 10, 10, 6, 2, 3, 0], np.float32)
    yaws = [0.0, -math.pi / 2, float(np.float32(math.pi / 2)), -5e-5, 5e-5, math.pi / 2 - 5e-5, math.pi]
    boxes = np.stack([np.r_[base[:6], y] for y in yaws]).astype(np.float32)
    _, offsets = _encode(boxes)
    np.testing.assert_allclose(np.asarray(offsets), [[0.5, -0.5]] * len(yaws), atol=1e-6)
    # Without the snap a tiny negative yaw flips to the other vertex pair (both are exact).
    _, raw = _encode(boxes[3:4], snap_tol=0.0)
    np.testing.assert_allclose(np.asarray(raw), [[-0.5, 0.5]], atol=5e-4)
    out = _decode(*_encode(boxes[3:4], snap_tol=0.0))
    assert float(_iou(out, boxes[3:4])[0]) > 0.9999


def test_decode_clamps():
    anchor = np.array([[0, 0, 0, 10, 20, 30]], np.float32)
    deltas = np.array([[0, 0, 0, 50.0, -2.0, 10.0, 0.9, -3.0]], np.float32)
    decode = jax.jit(bc.decode_deltas)
    out = np.asarray(decode(deltas, anchor))
    clamped = deltas.copy()
    clamped[0, [3, 5]] = bc.LOG_RATIO_CLIP
    clamped[0, 6:] = [0.5, -0.5]
    np.testing.assert_allclose(out, np.asarray(decode(clamped, anchor)), rtol=1e-6)
    assert out[0, 5] == pytest.approx(30 * 1000 / 16, rel=1e-5)  # h = h_a * 1000/16
    # offsets (0.5, -0.5): the decoded box is the hull itself.
    np.testing.assert_allclose(out[0, 3:6], [10 * 1000 / 16, 20 * math.exp(-2), 30 * 1000 / 16], rtol=1e-5)


def test_rectification_scales_vertices_to_the_longest():
    """For a skewed parallelogram, the rectangle keeps both vertex directions and takes the
    longer centre-to-vertex distance (float64 oracle)."""
    rng = np.random.default_rng(3)
    n = 200
    lo = rng.uniform(0, 50, (n, 3))
    size = rng.uniform(1, 40, (n, 3))
    hull = np.concatenate([lo, lo + size], -1)
    offsets = rng.uniform(-0.5, 0.5, (n, 2))
    out = np.asarray(_decode(hull.astype(np.float32), offsets.astype(np.float32)), np.float64)
    v0 = np.stack([offsets[:, 0] * size[:, 0], 0.5 * size[:, 1]], -1)
    v1 = np.stack([0.5 * size[:, 0], offsets[:, 1] * size[:, 1]], -1)
    r = np.maximum(np.linalg.norm(v0, axis=-1), np.linalg.norm(v1, axis=-1))[:, None]
    v0 *= r / np.linalg.norm(v0, axis=-1, keepdims=True)
    v1 *= r / np.linalg.norm(v1, axis=-1, keepdims=True)
    corners = np.asarray(box_corners_bev(out.astype(np.float32)), np.float64) - out[:, None, :2]
    scale = size.max()
    for v in (v0, v1):
        assert np.all(np.min(np.linalg.norm(corners - v[:, None], axis=-1), axis=1) < 1e-4 * scale)
    np.testing.assert_allclose(out[:, :3], lo + size / 2, rtol=1e-6)


def test_gradients_finite_at_degenerate_inputs():
    hull = jnp.array([[0, 0, 0, 4, 4, 4], [0, 0, 0, 4, 4, 4], [1, 1, 1, 1, 1, 1], [0, 0, 0, 4, 0, 2]],
                     jnp.float32)
    offsets = jnp.array([[0.5, 0.5], [-0.5, -0.5], [0.1, 0.2], [0.0, 0.0]], jnp.float32)
    grads = jax.jit(jax.grad(lambda h, o: jnp.sum(_decode(h, o)), argnums=(0, 1)))(hull, offsets)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads)
    boxes = jnp.array([[1, 1, 1, 0, 0, 0, 0.3], [1, 1, 1, 2, 3, 4, 0.0]], jnp.float32)
    grad = jax.jit(jax.grad(lambda b: jnp.sum(bc.encode_deltas(b, jnp.array([[0, 0, 0, 2, 2, 2.0]])))))(boxes)
    assert bool(jnp.all(jnp.isfinite(grad)))
