"""RoI-frame box coder (paper eq. 7): hand values, inverse both ways, nearest yaw choice."""

import math

import jax
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from nerfrpn_jax.boxes import box_corners
from nerfrpn_jax.models import roi_coder as rc

_encode = jax.jit(rc.encode)
_decode = jax.jit(rc.decode)


def _random_boxes(rng, n):
    return np.stack([rng.uniform(0, 100, n), rng.uniform(0, 100, n), rng.uniform(0, 50, n),
                     rng.uniform(1, 40, n), rng.uniform(1, 40, n), rng.uniform(1, 30, n),
                     rng.uniform(-4, 4, n)], -1).astype(np.float32)


def test_hand_worked_deltas():
    roi = np.array([10.0, 20.0, 5.0, 4.0, 2.0, 3.0, math.pi / 2], np.float32)
    # Box moved +1 along world x = -1 along the RoI's l axis (l axis = (-sin, cos) = (-1, 0)),
    # +2 along world y = +2 along its w axis; sizes doubled / halved; yaw + 0.1.
    box = np.array([11.0, 22.0, 6.5, 8.0, 1.0, 3.0, math.pi / 2 + 0.1], np.float32)
    g = np.asarray(_encode(box, roi))
    want = [2.0 / 4.0, -1.0 / 2.0, 1.5 / 3.0, math.log(2), math.log(0.5), 0.0, 0.1 / (2 * math.pi)]
    np.testing.assert_allclose(g, want, atol=1e-6)
    wrapped = box.copy()
    wrapped[6] -= math.pi  # decode wraps yaw to [-pi/2, pi/2): the same box
    np.testing.assert_allclose(_decode(g, roi), wrapped, atol=1e-5)


def test_equivalent_parameterisations_give_the_same_deltas():
    roi = np.array([0.0, 0.0, 0.0, 5.0, 3.0, 2.0, 0.2], np.float32)
    box = np.array([1.0, -1.0, 0.5, 6.0, 2.0, 2.0, 0.3], np.float32)
    same = [box.copy() for _ in range(3)]
    same[0][6] += math.pi
    same[1][3:5], same[1][6] = box[[4, 3]], box[6] + math.pi / 2
    same[2][3:5], same[2][6] = box[[4, 3]], box[6] - math.pi / 2
    g = np.asarray(_encode(np.stack([box] + same), np.broadcast_to(roi, (4, 7))))
    np.testing.assert_allclose(g, np.broadcast_to(g[0], g.shape), atol=1e-5)
    np.testing.assert_allclose(g[0, 6], 0.1 / (2 * math.pi), atol=1e-6)


def test_decode_encode_round_trip_random():
    rng = np.random.default_rng(0)
    boxes, rois = _random_boxes(rng, 500), _random_boxes(rng, 500)
    g = np.asarray(_encode(boxes, rois))
    assert np.all(np.abs(g[:, 6]) <= 0.125 + 1e-6)
    out = np.asarray(_decode(g, rois))
    # Same physical box: the corners agree as sets.
    c_out, c_in = np.asarray(box_corners(out)), np.asarray(box_corners(boxes))
    dist = np.linalg.norm(c_out[:, :, None] - c_in[:, None], axis=-1).min(-1)
    assert dist.max() < 1e-3 * 100  # voxels, for coordinates up to 100


@settings(max_examples=50, deadline=None)
@given(g=st.lists(st.floats(-2, 2), min_size=6, max_size=6), gt=st.floats(-0.124, 0.124),
       yaw=st.floats(-4, 4))
def test_encode_decode_inverse(g, gt, yaw):
    roi = np.array([30.0, -5.0, 7.0, 9.0, 4.0, 6.0, yaw], np.float32)
    deltas = np.array(g + [gt], np.float32)
    back = np.asarray(_encode(_decode(deltas, roi), roi))
    np.testing.assert_allclose(back, deltas, atol=2e-4)
