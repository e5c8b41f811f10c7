"""Procedural rooms: labels against the geometry, non-interpenetration, grid, determinism."""

import numpy as np
import pytest
import shapely.geometry

from nerfrpn_jax.boxes.convention import box_corners_bev
from nerfrpn_jax.data.synth import CATEGORIES
from nerfrpn_jax.data.synth.placement import MAX_OBJECTS, MIN_OBJECTS
from nerfrpn_jax.data.synth.primitives import BACKGROUND, BOX, CLUTTER
from nerfrpn_jax.data.synth.recipes import lay_out
from nerfrpn_jax.data.synth.room import make_room
from nerfrpn_jax.data.synth.scene import generate_scene

SEEDS = (11, 12, 13)
EMPTY = -3  # owner code of voxels no part touches


def owner_grid(scene) -> np.ndarray:
    """(W, L, H) int32: labelled object index (>= 0) of each voxel's dominant part,
    `BACKGROUND` (-1) for the shell, `CLUTTER` (-2) for clutter, `EMPTY` (-3) for empty voxels."""
    owner = scene.parts.owner[np.maximum(scene.part_id, 0)]
    return np.where(scene.part_id >= 0, owner, EMPTY).astype(np.int32)


TURNED = 0.6  # room_yaw (radians) of the fixture's turned room
VARIED = 36  # seed of the fixture's "varied" shell room: a filled corner and a round pillar


@pytest.fixture(scope="module")
def scenes():
    """Box rooms, a turned one, a turned "varied" one (every invariant below holds for each)."""
    return [generate_scene(s, 40) for s in SEEDS] + [
        generate_scene(14, 40, room_yaw=TURNED), generate_scene(VARIED, 40, shell="varied", room_yaw=TURNED)]


def _object_parts(scene, k):
    return np.flatnonzero(scene.parts.owner == k)


def _sample_in_parts(parts, ids, rng, n_per_part=64):
    """Uniform points inside each listed part (world metres), by local sampling + rejection."""
    out = []
    for p in ids:
        half = 0.5 * parts.size[p]
        local = rng.uniform(-1, 1, (n_per_part * 3, 3)) * half * 0.999
        if parts.kind[p] != BOX:
            t = local[:, 2] / (2 * half[2]) + 0.5
            scale = parts.taper[p, 0] + (parts.taper[p, 1] - parts.taper[p, 0]) * t
            keep = (local[:, 0] / half[0]) ** 2 + (local[:, 1] / half[1]) ** 2 < (0.999 * scale) ** 2
            local = local[keep]
        local = local[:n_per_part]
        c, s = np.cos(parts.yaw[p]), np.sin(parts.yaw[p])
        world = np.stack(
            [c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], 1
        )
        out.append(world + parts.centre[p])
    return np.concatenate(out)


def _strictly_inside(parts, ids, points, margin=1e-4):
    """(N,) bool: the point lies inside one of the listed parts by more than ``margin`` (metres)."""
    inside = np.zeros(len(points), bool)
    for p in ids:
        d = points - parts.centre[p]
        c, s = np.cos(parts.yaw[p]), np.sin(parts.yaw[p])
        lx, ly, lz = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]
        half = 0.5 * parts.size[p] - margin
        in_z = np.abs(lz) < half[2]
        if parts.kind[p] == BOX:
            inside |= (np.abs(lx) < half[0]) & (np.abs(ly) < half[1]) & in_z
        else:
            t = np.clip(lz / parts.size[p, 2] + 0.5, 0, 1)
            scale = parts.taper[p, 0] + (parts.taper[p, 1] - parts.taper[p, 0]) * t
            inside |= ((lx / (half[0] * scale)) ** 2 + (ly / (half[1] * scale)) ** 2 < 1) & in_z
    return inside


def test_object_counts_and_categories():
    counts, cats = [], set()
    for seed in range(10):
        rng = np.random.default_rng(seed)
        _, lay = lay_out(make_room(rng), rng)
        counts.append(len(lay.objects))
        cats |= {o.category for o in lay.objects}
    assert all(MIN_OBJECTS <= n <= MAX_OBJECTS for n in counts), counts
    assert len(cats) >= 10, cats
    assert cats <= set(CATEGORIES)


def test_objects_stand_on_the_floor(scenes):
    for scene in scenes:
        bottoms = scene.boxes_world[:, 2] - 0.5 * scene.boxes_world[:, 5]
        np.testing.assert_allclose(bottoms, 0.0, atol=1e-5)
        lo, _ = scene.parts.world_aabb()
        for k in range(len(scene.categories)):
            assert lo[_object_parts(scene, k), 2].min() == pytest.approx(0.0, abs=1e-9)


def test_label_boxes_are_tight_around_their_parts(scenes):
    """Each part's points lie inside its object's box; the box is touched on all 6 sides."""
    rng = np.random.default_rng(0)
    for scene in scenes:
        for k, b in enumerate(scene.boxes_world.astype(np.float64)):
            ids = _object_parts(scene, k)
            pts = _sample_in_parts(scene.parts, ids, rng, 200)
            d = pts - b[:3]
            c, s = np.cos(b[6]), np.sin(b[6])
            local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
            half = 0.5 * b[3:6]
            assert (np.abs(local) <= half + 1e-4).all(), (scene.name, k)
            # Tight: the samples reach close to every face (within 8 % of the size or 5 cm).
            reach = np.abs(local).max(axis=0)
            assert (reach >= half - np.maximum(0.08 * 2 * half, 0.05)).all(), (scene.name, k, reach, half)


def test_no_two_objects_interpenetrate(scenes):
    rng = np.random.default_rng(1)
    for scene in scenes:
        corners = np.asarray(box_corners_bev(scene.boxes_world))
        polys = [shapely.geometry.Polygon(c) for c in corners]
        n = len(polys)
        for i in range(n):
            for j in range(i + 1, n):
                assert polys[i].intersection(polys[j]).area < 1e-6, (scene.name, i, j)
        # Primitive level: no sample of one object lies inside another object's parts.
        for i in range(n):
            pts = _sample_in_parts(scene.parts, _object_parts(scene, i), rng)
            others = np.flatnonzero((scene.parts.owner >= 0) & (scene.parts.owner != i))
            assert not _strictly_inside(scene.parts, others, pts).any(), (scene.name, i)
            shell = np.flatnonzero(scene.parts.owner == BACKGROUND)
            assert not _strictly_inside(scene.parts, shell, pts, margin=2e-3).any(), (scene.name, i)


def test_clutter_does_not_cut_into_objects(scenes):
    """Items on tops and shelves, pictures and doors stay outside the labelled objects' parts
    (rugs, 1 cm on the floor, are the one allowed exception: legs stand through them)."""
    rng = np.random.default_rng(3)
    for scene in scenes:
        p = scene.parts
        rug = (p.size[:, 2] <= 0.0101) & (np.abs(p.centre[:, 2] - 0.005) < 1e-9)
        others = np.flatnonzero((p.owner == CLUTTER) & ~rug)
        pts = _sample_in_parts(p, others, rng, 16)
        labelled = np.flatnonzero(p.owner >= 0)
        assert not _strictly_inside(p, labelled, pts, margin=1e-3).any(), scene.name


def test_some_objects_touch_walls_or_each_other(scenes):
    touching = 0
    for scene in scenes:
        corners = np.asarray(box_corners_bev(scene.boxes_world))
        polys = [shapely.geometry.Polygon(c) for c in corners]
        for i in range(len(polys)):
            for j in range(i + 1, len(polys)):
                touching += polys[i].distance(polys[j]) < 0.01
    assert touching >= 2


def test_grid_frame_and_voxel_boxes(scenes):
    for scene in scenes:
        f = scene.frame
        assert max(f.resolution) == 40
        np.testing.assert_allclose(f.voxel_size, f.voxel_size[0], rtol=1e-9)
        assert (np.asarray(f.bbox_min) <= scene.room.grid_min + 1e-9).all()
        assert (np.asarray(f.bbox_max) >= scene.room.grid_max - 1e-9).all()
        assert scene.rgbsigma.shape == tuple(f.resolution) + (4,)
        assert scene.rgbsigma.dtype == np.float32
        assert 0.0 <= scene.rgbsigma.min() and scene.rgbsigma.max() <= 1.0
        vs = f.voxel_size[0]
        expected = scene.boxes_world.astype(np.float64).copy()
        expected[:, :3] = (expected[:, :3] - np.asarray(f.bbox_min)) / vs
        expected[:, 3:6] /= vs
        np.testing.assert_allclose(scene.boxes_voxel, expected, rtol=1e-5, atol=1e-4)
        b = scene.boxes_world
        # canonical: w >= l, theta in [-pi/2, pi/2) up to float32 rounding
        assert (b[:, 3] >= b[:, 4]).all()
        assert (b[:, 6] >= -np.pi / 2 - 1e-6).all() and (b[:, 6] < np.pi / 2).all()


def test_boxes_contain_their_voxels(scenes):
    """Voxels an object dominates lie in its box; boxes hold far more density than free space."""
    for scene in scenes:
        alpha = scene.alpha.reshape(-1)
        owner = owner_grid(scene).reshape(-1)
        idx = np.indices(scene.alpha.shape).reshape(3, -1).T + 0.5  # voxel centres (voxel units)
        near_any = np.zeros(alpha.size, bool)
        box_means = []
        for k, b in enumerate(scene.boxes_voxel.astype(np.float64)):
            d = idx - b[:3]
            c, s = np.cos(b[6]), np.sin(b[6])
            local = np.abs(np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1))
            near = (local <= 0.5 * b[3:6] + 0.75).all(axis=1)  # within 3/4 voxel of the box
            near_any |= near
            mine = (owner == k) & (alpha > 0.05)
            assert mine.any(), (scene.name, k)
            assert near[mine].all(), (scene.name, k)
            inside = (local <= 0.5 * b[3:6]).all(axis=1)
            box_means.append(alpha[inside].mean())
        vs = scene.frame.voxel_size[0]
        world = np.asarray(scene.frame.voxel_to_world_points(idx))
        free = scene.room.inside(world, margin_lo=vs, margin_hi=vs) & ~near_any
        assert free.mean() > 0.2
        free_mean = alpha[free].mean()
        assert free_mean < 0.01, free_mean
        assert min(box_means) > max(10 * free_mean, 0.005), (scene.name, box_means, free_mean)
        assert np.median(box_means) > 0.05, box_means


def test_owner_codes(scenes):
    for scene in scenes:
        owner = owner_grid(scene)
        assert (owner == BACKGROUND).any() and (owner == CLUTTER).any()
        assert set(np.unique(scene.parts.owner)) >= set(range(len(scene.categories)))


def test_deterministic_per_seed():
    a = generate_scene(5, 24)
    b = generate_scene(5, 24)
    c = generate_scene(6, 24)
    assert np.array_equal(a.rgbsigma, b.rgbsigma)
    assert np.array_equal(a.boxes_voxel, b.boxes_voxel) and a.categories == b.categories
    assert a.rgbsigma.shape != c.rgbsigma.shape or not np.array_equal(a.rgbsigma, c.rgbsigma)
    # The layout does not depend on the grid resolution.
    d = generate_scene(5, 32)
    np.testing.assert_allclose(a.boxes_world, d.boxes_world)


def test_corrupted_scene_keeps_labels():
    clean = generate_scene(7, 24)
    noisy = generate_scene(7, 24, corrupt="nerf")
    again = generate_scene(7, 24, corrupt="nerf")
    np.testing.assert_array_equal(clean.boxes_voxel, noisy.boxes_voxel)
    assert np.array_equal(noisy.rgbsigma, again.rgbsigma)
    assert not np.array_equal(clean.alpha, noisy.alpha)
    assert noisy.corruption == {"hollow": 2.0, "blur": 0.7, "floaters": 12.0, "noise": 0.03}


def test_a_turned_room_stands_at_its_yaw(scenes):
    """room_yaw turns the finished room: the shell's voxels lie on the turned walls, objects
    backed onto a wall carry the room's yaw (modulo pi/2, up to their tilt), round objects stay
    boxed in the world axes, and the grid covers the turned shell."""
    from nerfrpn_jax.boxes.convention import yaw_from_axis

    turned = scenes[len(SEEDS)]  # the turned box room
    assert turned.room.yaw == TURNED
    square = np.array([o.furniture.round_footprint for o in turned.objects])
    on_wall = np.array([o.wall >= 0 for o in turned.objects]) & ~square
    assert on_wall.sum() >= 2
    d = (turned.boxes_world[on_wall, 6] - TURNED) / (np.pi / 2)
    np.testing.assert_allclose(d, np.round(d), atol=0.06 / (np.pi / 2))
    assert (np.abs(np.sin(2 * turned.boxes_world[square, 6])) < 1e-6).all()
    off_axis = np.degrees(yaw_from_axis(turned.boxes_world[~square, 6].astype(np.float64)))
    assert np.median(off_axis) > 25.0, off_axis
    # the shell: every solid background voxel is within 0.3 m of a face of the turned interior
    owner = owner_grid(turned)
    idx = np.argwhere((owner == BACKGROUND) & (turned.alpha > 0.5)) + 0.5
    world = np.asarray(turned.frame.voxel_to_world_points(idx))
    assert len(world) > 1000 and not turned.room.inside(world, 0.3, 0.3).any()
    assert turned.room.inside(world, -0.3, -0.3).all()
    corners = turned.room.to_world(np.array([[x, y, 0.0] for x in (-1, 1) for y in (-1, 1)])
                                   * np.r_[0.5 * turned.room.size[:2], 0.0])
    assert (corners[:, :2] >= turned.frame.bbox_min[:2]).all() and (corners[:, :2] <= turned.frame.bbox_max[:2]).all()
    assert turned.room.inside(turned.room.light_position)
    with pytest.raises(ValueError, match="already turned"):
        turned.room.turned(0.1)


def test_room_yaw_specs():
    from nerfrpn_jax.data.synth.generate import SynthConfig, scene_room_yaw

    assert scene_room_yaw("none", 3) == 0.0
    assert scene_room_yaw("30", 3) == pytest.approx(np.pi / 6)
    draws = [scene_room_yaw("uniform", s) for s in range(200)]
    assert draws == [scene_room_yaw("UNIFORM", s) for s in range(200)]
    assert -np.pi / 4 <= min(draws) < -0.6 and 0.6 < max(draws) < np.pi / 4
    for bad in ("sideways", "nan", "inf"):
        with pytest.raises(ValueError, match="room yaw"):
            SynthConfig(num_scenes=1, room_yaw=bad)


def test_varied_shell_adds_a_filled_corner_and_pillars_that_nothing_enters():
    box, varied = generate_scene(VARIED, 40), generate_scene(VARIED, 40, shell="varied")
    n = len(box.room.parts)
    assert varied.room.parts[:n] == box.room.parts  # the box shell itself is unchanged
    extra = varied.room.parts[n:]
    assert [p.kind for p in extra] == [BOX, 1]  # the corner block, a round pillar
    lo, hi = varied.room.interior_min, varied.room.interior_max
    corner = extra[0]
    c_lo, c_hi = np.subtract(corner.centre, np.divide(corner.size, 2)), np.add(corner.centre, np.divide(corner.size, 2))
    # The block fills a corner: it meets two walls, over 20-38 % of each side.
    touches = [np.isclose(c_lo[a], lo[a]) or np.isclose(c_hi[a], hi[a]) for a in (0, 1)]
    assert all(touches)
    frac = (c_hi - c_lo)[:2] / (hi - lo)[:2]
    assert ((frac > 0.199) & (frac < 0.381)).all(), frac
    # Nothing labelled enters a structure: sample every object's parts, test against the structures.
    ids = np.flatnonzero(varied.parts.owner >= 0)
    points = _sample_in_parts(varied.parts, ids, np.random.default_rng(0), n_per_part=16)
    structures = np.arange(n, len(varied.room.parts))  # the room's parts come first in the table
    assert not _strictly_inside(varied.parts, structures, points, margin=1e-3).any()
    # Their voxels are shell (never labelled), and no label box reaches into the block.
    owner = owner_grid(varied)
    assert (owner[varied.part_id >= 0][np.isin(varied.part_id[varied.part_id >= 0], structures)] == BACKGROUND).all()
    for b in varied.boxes_world:
        fp = shapely.geometry.Polygon(box_corners_bev(b[None])[0])
        block = shapely.geometry.box(c_lo[0], c_lo[1], c_hi[0], c_hi[1])
        assert fp.intersection(block).area < 1e-6
    with pytest.raises(ValueError, match="shell"):
        generate_scene(3, 24, shell="round")


def test_varied_shells_vary():
    """Over 24 seeds the option makes L-shaped rooms and pillars, in some but not all rooms."""
    counts = []
    for seed in range(24):
        room = generate_scene(seed, 16, shell="varied").room
        extra = room.parts[len(generate_scene(seed, 16).room.parts):]
        counts.append((sum(max(p.size[:2]) > 0.6 for p in extra), sum(max(p.size[:2]) <= 0.6 for p in extra)))
    corners, pillars = np.array(counts).T
    assert 6 <= corners.sum() <= 20 and corners.max() == 1
    assert 6 <= pillars.sum() <= 40 and pillars.max() <= 2


def test_free_yaw_mix_turns_the_objects_stood_away_from_the_walls():
    """yaw_mix "free": what `Layout.free` stands in the room takes a uniform yaw (and what is
    placed beside it turns along), so more of the objects away from the walls are off the axes
    (16 seeds: 27 of 47 against 21 of 56)."""
    from nerfrpn_jax.boxes.convention import yaw_from_axis

    share = {}
    for mix in ("walls", "free"):
        off = []
        for seed in range(16):
            scene = generate_scene(seed, 16, yaw_mix=mix)
            off += [np.degrees(yaw_from_axis(np.float64(b[6]))) > 10 for o, b in zip(scene.objects, scene.boxes_world)
                    if o.wall < 0 and not o.furniture.round_footprint]
        share[mix] = np.mean(off)
    assert share["free"] > share["walls"] + 0.15, share
    with pytest.raises(ValueError, match="yaw_mix"):
        generate_scene(3, 16, yaw_mix="random")


def test_scattered_yaw_mix_stands_wall_furniture_freely():
    """yaw_mix "scattered": nothing stands against a wall, and the furniture that would (beds,
    wardrobes, shelves, cabinets, desks, sofas, tv stands) mostly stands off the axes, where
    "free" leaves it along the walls (12 seeds: 42 of 56 against 0 of 65)."""
    from nerfrpn_jax.boxes.convention import yaw_from_axis

    wall_kinds = {"bed", "wardrobe", "bookshelf", "cabinet", "desk", "sofa", "tv_stand"}
    off = {}
    for mix in ("free", "scattered"):
        rows = []
        for seed in range(12):
            scene = generate_scene(seed, 16, yaw_mix=mix)
            if mix == "scattered":
                assert all(o.wall < 0 for o in scene.objects), seed
            rows += [np.degrees(yaw_from_axis(np.float64(b[6]))) > 10
                     for c, b in zip(scene.categories, scene.boxes_world) if c in wall_kinds]
        assert len(rows) >= 20, (mix, len(rows))
        off[mix] = np.mean(rows)
    assert off["free"] < 0.1 and off["scattered"] > 0.6, off


def test_room_options():
    s = generate_scene(3, 24, room_size=(4.0, 3.0, 2.6), room_type="bedroom", has_ceiling=False)
    assert s.room_type == "bedroom" and "bed" in s.categories
    np.testing.assert_allclose(s.room.size, (4.0, 3.0, 2.6))
    assert s.frame.resolution[0] == 24
    with pytest.raises(ValueError, match="room type"):
        generate_scene(3, 24, room_type="garage")
    with pytest.raises(ValueError, match="size"):
        generate_scene(3, 24, room_size=(1.0, 3.0, 2.6))


ROUND = ("plant", "floor_lamp", "ottoman", "coffee_table", "dining_table")


def test_round_footprints_are_round():
    """`Furniture.round_footprint` holds what it claims: the tight footprint has nearly the same
    extents in every horizontal frame (within 20 %: a plant's leaves are ellipses up to 0.85)."""
    from nerfrpn_jax.data.synth import furniture
    from nerfrpn_jax.data.synth.primitives import local_extents

    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(60):
        for category in ROUND:
            f = furniture.build(category, rng)
            if not f.round_footprint:
                continue
            seen.add(category)
            sizes = np.array([np.subtract(*local_extents(f.parts, yaw)[::-1])[:2]
                              for yaw in np.linspace(0.0, np.pi / 2, 7)])
            assert sizes.max() <= 1.2 * sizes.min(), (category, sizes)
    assert seen == set(ROUND)
    assert not furniture.build("sofa", rng).round_footprint


def test_round_objects_are_labelled_in_the_world_axes(scenes):
    """Plants and floor lamps (always round) carry yaw 0 modulo pi/2, whatever their placement's
    yaw: no yaw of their square box shows in the grid (`scene.object_box_world`)."""
    found = 0
    for scene in [*scenes, *(generate_scene(s, 40) for s in (21, 22, 23))]:
        for box, category in zip(scene.boxes_world, scene.categories):
            if category in ("plant", "floor_lamp"):
                found += 1
                assert abs(np.sin(2 * float(box[6]))) < 1e-6, (scene.name, category, box)
    assert found >= 3
