"""Primitives, analytic voxelisation, textures, footprint tests, corruption."""

import numpy as np
import pytest
import shapely.affinity
import shapely.geometry
from hypothesis import given, settings
from hypothesis import strategies as st

from nerfrpn_jax.boxes.convention import GridFrame
from nerfrpn_jax.data.synth.corruption import corrupt_grid, parse_corruption
from nerfrpn_jax.data.synth.voxelize import cubic_grid_frame, voxelize_alpha, voxel_albedo
from nerfrpn_jax.data.synth.collision import Footprint, footprints_overlap
from nerfrpn_jax.data.synth.primitives import PartTable, box, cylinder, local_extents, part_meshes
from nerfrpn_jax.data.synth.textures import PATTERNS, Material, albedo

RED = Material((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), 1, 0.2, 0)


def _frame(n=32, size=2.0):
    return GridFrame((-size / 2,) * 3, (size / 2,) * 3, (n, n, n))


def _volume_by_sampling(table, p, n=200_000, seed=0):
    """Monte-Carlo volume of part p from an independent inside test in its local frame."""
    rng = np.random.default_rng(seed)
    half = 0.5 * table.size[p]
    local = rng.uniform(-1, 1, (n, 3)) * half
    if table.kind[p] == 0:
        return float(np.prod(2 * half))
    t = local[:, 2] / (2 * half[2]) + 0.5
    scale = table.taper[p, 0] + (table.taper[p, 1] - table.taper[p, 0]) * t
    inside = (local[:, 0] / half[0]) ** 2 + (local[:, 1] / half[1]) ** 2 <= scale**2
    return float(inside.mean() * np.prod(2 * half))


def test_cubic_grid_frame_keeps_aspect_and_cubic_voxels():
    f = cubic_grid_frame((-2.0, -1.0, 0.0), (2.0, 1.3, 2.7), 64)
    assert f.resolution[0] == 64 and max(f.resolution) == 64
    np.testing.assert_allclose(f.voxel_size, 4.0 / 64)
    assert f.resolution[1] == int(np.ceil(2.3 / (4.0 / 64) - 1e-6))
    assert (
        np.asarray(f.bbox_min) <= (-2.0, -1.0, 0.0)
    ).all() and (np.asarray(f.bbox_max) >= (2.0, 1.3, 2.7)).all()
    with pytest.raises(ValueError):
        cubic_grid_frame((0, 0, 0), (1, 1, 1), 2)


def test_axis_aligned_box_occupancy_is_exact():
    """A grid-aligned box: every voxel's alpha is its exact covered fraction."""
    frame = _frame(16, 2.0)  # voxel 0.125 m
    lo, hi = np.array([-0.33, -0.2, 0.05]), np.array([0.41, 0.52, 0.31])
    table = PartTable.from_parts([box((lo + hi) / 2, hi - lo, RED)], [0], seed=0)
    alpha, pid = voxelize_alpha(table, frame)
    v = 0.125
    edges = np.arange(17) * v - 1.0
    cover = [
        np.clip(np.minimum(edges[1:], hi[a]) - np.maximum(edges[:-1], lo[a]), 0, None) / v for a in range(3)
    ]
    expected = cover[0][:, None, None] * cover[1][None, :, None] * cover[2][None, None, :]
    np.testing.assert_allclose(alpha, expected, atol=1e-6)
    assert ((pid == 0) == (expected > 0)).all()


@pytest.mark.parametrize(
    "part",
    [
        box((0.1, -0.05, 0.0), (0.7, 0.35, 0.5), RED, yaw=0.6),
        cylinder((0.0, 0.1, 0.05), 0.6, 0.4, RED),
        cylinder((0.05, 0.0, 0.0), (0.7, 0.4), 0.5, RED, taper=(1.0, 0.55), yaw=0.9),
    ],
    ids=["yawed box", "cylinder", "tapered elliptic frustum"],
)
def test_occupancy_integrates_to_the_volume(part):
    table = PartTable.from_parts([part], [0], seed=0)
    frame = _frame(32, 2.0)
    alpha, _ = voxelize_alpha(table, frame)
    volume = alpha.sum() * np.prod(frame.voxel_size)
    assert volume == pytest.approx(_volume_by_sampling(table, 0), rel=0.02)
    assert 0.0 <= alpha.min() and alpha.max() <= 1.0


def test_touching_parts_add_up_and_overlaps_cap_at_one():
    frame = _frame(8, 2.0)  # voxel 0.25 m, boundary at x = 0.1 splits voxels
    a = box((-0.45, 0, 0), (1.1, 0.5, 0.5), RED)
    b = box((0.55, 0, 0), (0.9, 0.5, 0.5), RED)
    alpha, _ = voxelize_alpha(PartTable.from_parts([a, b], [0, 1], seed=0), frame)
    assert alpha.sum() * 0.25**3 == pytest.approx(2.0 * 0.5 * 0.5, rel=1e-6)
    alpha2, _ = voxelize_alpha(PartTable.from_parts([a, a], [0, 0], seed=0), frame)
    assert alpha2.max() == 1.0


def test_local_extents_match_the_mesh():
    parts = [
        box((0.3, 0.1, 0.2), (0.5, 0.2, 0.4), RED, yaw=0.4),
        cylinder((-0.2, 0.3, 0.3), (0.4, 0.2), 0.6, RED, yaw=1.1),
    ]
    table = PartTable.from_parts(parts, [0, 0], seed=0)
    verts, faces, face_part = part_meshes(table)
    for yaw in (0.0, 0.7):
        lo, hi = local_extents(parts, yaw)
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.stack(
            [c * verts[:, 0] + s * verts[:, 1], -s * verts[:, 0] + c * verts[:, 1], verts[:, 2]], 1
        )
        # The mesh is inscribed in the analytic shapes: never outside, and close to tight.
        assert (local.min(0) >= lo - 1e-9).all() and (local.max(0) <= hi + 1e-9).all()
        np.testing.assert_allclose(local.min(0), lo, atol=0.01)
        np.testing.assert_allclose(local.max(0), hi, atol=0.01)
    lo, hi = table.world_aabb()
    np.testing.assert_allclose(lo.min(0), local_extents(parts)[0], atol=1e-9)


def test_meshes_are_closed_and_outward():
    import trimesh

    parts = [
        box((0, 0, 0), (0.5, 0.2, 0.4), RED, yaw=0.4), cylinder((1, 0, 0), 0.4, 0.6, RED, taper=(0.5, 1.0))
    ]
    table = PartTable.from_parts(parts, [0, 0], seed=0)
    verts, faces, face_part = part_meshes(table)
    for p in range(2):
        f = faces[face_part == p]
        m = trimesh.Trimesh(verts, f, process=True)
        assert m.is_watertight
        assert m.volume > 0  # outward winding
        exact = _volume_by_sampling(table, p)
        assert m.volume == pytest.approx(exact, rel=0.03)


def test_signed_distance_of_a_box():
    table = PartTable.from_parts([box((0, 0, 0), (2.0, 1.0, 1.0), RED, yaw=np.pi / 2)], [0], seed=0)
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 2.0, 0.0], [1.5, 0.0, 0.0], [0.0, 0.0, 0.75]])
    np.testing.assert_allclose(table.signed_distance(pts)[:, 0], [-0.5, 1.0, 1.0, 0.25], atol=1e-12)


def test_albedo_patterns_are_in_range_and_deterministic():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (500, 3))
    for k in range(len(PATTERNS)):
        args = (pts, np.tile([0.8, 0.2, 0.1], (500, 1)), np.tile([0.1, 0.3, 0.9], (500, 1)), np.full(500, k),
                np.full(500, 0.1), np.zeros(500, int), np.full(500, 3))
        a, b = albedo(*args), albedo(*args)
        assert a.shape == (500, 3) and np.array_equal(a, b)
        assert 0.0 <= a.min() and a.max() <= 1.0
        assert a.std(axis=0).max() > 0.005, PATTERNS[k]  # every pattern varies in space
    with pytest.raises(ValueError, match="pattern"):
        albedo(
            pts[:2],
            np.zeros((2, 3)),
            np.zeros((2, 3)),
            np.full(2, 99),
            np.ones(2),
            np.zeros(2, int),
            np.zeros(2, int),
        )


def test_voxel_albedo_uses_the_dominant_part():
    frame = _frame(8, 2.0)
    blue = Material((0.0, 0.0, 1.0), (0.0, 0.0, 1.0), 0, 0.2)
    green = Material((0.0, 1.0, 0.0), (0.0, 1.0, 0.0), 0, 0.2)
    table = PartTable.from_parts(
        [box((-0.5, 0, 0), (1.0, 2.0, 2.0), blue), box((0.5, 0, 0), (1.0, 2.0, 2.0), green)], [0, 1], seed=0
    )
    alpha, pid = voxelize_alpha(table, frame)
    rgb = voxel_albedo(table, frame, pid)
    assert (rgb[:4, ..., 2] > 0.8).all() and (rgb[:4, ..., 1] == 0).all()
    assert (rgb[4:, ..., 1] > 0.8).all() and (rgb[4:, ..., 2] == 0).all()


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-2, 2), min_size=2, max_size=2),
    st.lists(st.floats(0.05, 1.0), min_size=4, max_size=4),
    st.floats(-np.pi, np.pi),
    st.floats(-np.pi, np.pi),
)
def test_footprint_overlap_matches_shapely(offset, sizes, yaw_a, yaw_b):
    a = Footprint(0.0, 0.0, sizes[0], sizes[1], yaw_a)
    b = Footprint(offset[0], offset[1], sizes[2], sizes[3], yaw_b)
    pa, pb = (shapely.geometry.Polygon(f.corners()) for f in (a, b))
    area = pa.intersection(pb).area
    if area > 1e-6:
        assert footprints_overlap(a, b)
    elif pa.distance(pb) > 1e-6:
        assert not footprints_overlap(a, b)
    # Corners are those of the rotated rectangle.
    ref = shapely.affinity.rotate(
        shapely.geometry.box(-sizes[0], -sizes[1], sizes[0], sizes[1]), yaw_a, use_radians=True
    )
    assert pa.hausdorff_distance(ref) < 1e-9


def test_touching_footprints_do_not_overlap():
    a = Footprint(0.0, 0.0, 0.5, 0.25, 0.3)
    c, s = np.cos(0.3), np.sin(0.3)
    b = Footprint(1.0 * c, 1.0 * s, 0.5, 0.25, 0.3)  # flush along a's x axis
    assert not footprints_overlap(a, b)
    assert footprints_overlap(a, b._replace(cx=0.99 * c, cy=0.99 * s))


def test_parse_corruption():
    assert parse_corruption(None) == {} and parse_corruption("none") == {}
    assert parse_corruption("nerf")["blur"] == 0.7
    assert parse_corruption("blur=1.5, floaters=3") == {"blur": 1.5, "floaters": 3.0}
    for bad, match in (
        ("fog=1", "unknown corruption"),
        ("blur", "name=value"),
        ("blur=x", "not a number"),
        ("blur=-1", ">= 0"),
    ):
        with pytest.raises(ValueError, match=match):
            parse_corruption(bad)


def test_corruptions():
    rng = np.random.default_rng(0)
    alpha = np.zeros((24, 24, 24), np.float32)
    alpha[6:18, 6:18, 6:18] = 1.0
    rgb = np.zeros(alpha.shape + (3,), np.float32)
    rgb[alpha > 0] = (0.2, 0.6, 0.9)
    hollow, _ = corrupt_grid(alpha, rgb, {"hollow": 2}, np.random.default_rng(1))
    assert hollow[12, 12, 12] < 0.6 and hollow[6, 12, 12] == 1.0 and hollow[0, 0, 0] == 0.0
    blurred, brgb = corrupt_grid(alpha, rgb, {"blur": 1.0}, rng)
    assert blurred.sum() == pytest.approx(alpha.sum(), rel=1e-3)
    assert 0 < blurred[5, 12, 12] < 1 and np.allclose(brgb[12, 12, 12], (0.2, 0.6, 0.9), atol=1e-4)
    free = np.zeros(alpha.shape, bool)
    free[:, :, 20:] = True
    floaters, _ = corrupt_grid(alpha, rgb, {"floaters": 5}, np.random.default_rng(2), free_space=free)
    added = floaters - alpha
    assert added.max() > 0.15 and added[:, :, :14].max() < 1e-3
    a1, r1 = corrupt_grid(alpha, rgb, parse_corruption("nerf"), np.random.default_rng(3))
    a2, r2 = corrupt_grid(alpha, rgb, parse_corruption("nerf"), np.random.default_rng(3))
    assert np.array_equal(a1, a2) and np.array_equal(r1, r2)
    assert a1.dtype == np.float32 and 0 <= a1.min() and a1.max() <= 1 and 0 <= r1.min() and r1.max() <= 1
