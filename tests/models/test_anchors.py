"""Anchor generation: the 13 ratios, counts, layout, sizes and centres."""

import itertools

import numpy as np
import pytest

from nerfrpn_jax.models import anchors as an


def test_thirteen_distinct_ratios_closed_under_permutation():
    ratios = an.anchor_ratios()
    assert ratios.shape == (13, 3)
    as_set = {tuple(r) for r in ratios}
    assert len(as_set) == 13
    for r in ratios:
        assert all(p in as_set for p in itertools.permutations(r))
    assert {tuple(sorted(r)) for r in ratios} == {tuple(map(float, r)) for r in an.BASE_RATIOS}
    np.testing.assert_array_equal(ratios[0], [1, 1, 1])


def test_pyramid_counts_sizes_and_layout():
    shapes = [(4, 3, 2), (2, 2, 1), (1, 1, 1), (1, 1, 1)]
    levels = an.pyramid_anchors(shapes)
    ratios = an.anchor_ratios()
    for shape, stride, size, anchors in zip(shapes, an.PAPER_STRIDES, an.PAPER_SIZES, levels):
        anchors = np.asarray(anchors).reshape(*shape, 13, 6)
        assert anchors.shape[:3] == tuple(shape)
        extent = anchors[..., 3:] - anchors[..., :3]
        np.testing.assert_allclose(extent, np.broadcast_to(size * ratios, extent.shape))
        centre = 0.5 * (anchors[..., :3] + anchors[..., 3:])
        for i, j, k in itertools.product(*(range(n) for n in shape)):
            np.testing.assert_allclose(centre[i, j, k], np.broadcast_to(
                (np.array([i, j, k]) + 0.5) * stride, (13, 3)))
    # Level 0 of a 160^3 grid: 40^3 cells x 13 anchors.
    assert an.level_anchors((40, 40, 40), 4, 8.0, ratios).shape == (40**3 * 13, 6)


def test_reference_corner_offset_and_volume_normalisation():
    ratios = an.anchor_ratios()
    corner = np.asarray(an.level_anchors((2, 1, 1), 8, 16.0, ratios, center_offset=0.0))
    np.testing.assert_allclose(0.5 * (corner[13:, :3] + corner[13:, 3:]), [[8, 0, 0]] * 13)
    normed = np.asarray(an.level_anchors((1, 1, 1), 8, 16.0, ratios, normalize_volume=True))
    np.testing.assert_allclose(np.prod(normed[:, 3:] - normed[:, :3], axis=-1), 16.0**3, rtol=1e-5)


def test_bad_arguments():
    with pytest.raises(ValueError, match="3 level shapes, 4 strides"):
        an.pyramid_anchors([(1, 1, 1)] * 3)
    with pytest.raises(ValueError, match="3 positive numbers"):
        an.anchor_ratios([(1, 2)])
