"""Ray casting and posed images: depth against an independent ray/triangle oracle,
transforms.json conventions, camera placement."""

import json

import numpy as np
import pytest
from PIL import Image

from nerfrpn_jax.data.synth.cameras import Intrinsics, look_at, world_rays
from nerfrpn_jax.data.synth.render import BACKGROUND_RGB, render_views
from nerfrpn_jax.data.synth.scene import generate_scene
from nerfrpn_jax.data.synth.transforms import DEPTH_UNIT, ViewConfig, load_transforms, write_nerf_scene


@pytest.fixture(scope="module")
def scene():
    # A room turned in the world (room_yaw): cameras are drawn in its own frame, rays in the world;
    # its "varied" shell has a pillar the cameras keep clear of.
    return generate_scene(21, 32, has_ceiling=True, room_yaw=0.5, shell="varied")


@pytest.fixture(scope="module")
def capture(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("nerf") / scene.name
    views = ViewConfig(general=12, per_object=1, size=40, fov_x=70.0, test_every=4)
    transforms = write_nerf_scene(scene, out, views)
    return out, transforms


def _moller_trumbore(origin, direction, triangles):
    """Nearest hit distance of one ray against (F, 3, 3) triangles, float64, inf if none."""
    v0, v1, v2 = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e1, e2 = v1 - v0, v2 - v0
    p = np.cross(direction, e2)
    det = (e1 * p).sum(1)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - v0
    u = (s * p).sum(1) * inv
    q = np.cross(s, e1)
    v = (q * direction).sum(1) * inv
    t = (e2 * q).sum(1) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
    return t[hit].min() if hit.any() else np.inf


def test_depth_matches_an_independent_ray_triangle_oracle(scene):
    mesh = scene.mesh
    tris = mesh.vertices[mesh.faces]
    intr = Intrinsics.from_fov(24, 24, 75.0)
    c2w = look_at((0.3 * scene.room.size[0] - 0.2, -0.3 * scene.room.size[1], 1.5), (0.0, 0.5, 0.5))
    _, depth = render_views(mesh, intr, c2w[None], scene.room.light_position)
    origins, dirs, zfac = world_rays(intr, c2w)
    rng = np.random.default_rng(0)
    for i in rng.choice(len(dirs), 40, replace=False):
        t = _moller_trumbore(origins[i], dirs[i], tris)
        assert np.isfinite(t)  # closed room: every ray hits something
        assert depth[0].reshape(-1)[i] == pytest.approx(t * zfac[i], abs=1e-4)


def test_vertical_rays_hit_part_tops_at_their_analytic_height(scene):
    """Rays straight down land on a top face (hit height == part centre + h/2) or on the
    sloped side of a frustum that narrows upwards (lamp shades, foliage)."""
    mesh = scene.mesh
    rng = np.random.default_rng(2)
    xy = rng.uniform(scene.room.interior_min[:2] + 0.01, scene.room.interior_max[:2] - 0.01, (400, 2))
    z0 = scene.room.size[2] - 0.01
    origins = scene.room.to_world(np.concatenate([xy, np.full((400, 1), z0)], 1))
    origins = origins[scene.room.inside(origins)][:300]  # not inside the pillar
    assert len(origins) == 300
    t, face = mesh.cast(origins, np.tile([0.0, 0.0, -1.0], (300, 1)))
    assert (face >= 0).all()
    part = mesh.face_part[face]
    top = scene.parts.centre[part, 2] + 0.5 * scene.parts.size[part, 2]
    on_top = mesh.face_normals[face, 2] > 1 - 1e-9
    np.testing.assert_allclose((z0 - t)[on_top], top[on_top], atol=1e-9)
    sloped = part[~on_top]
    assert (scene.parts.taper[sloped, 1] < scene.parts.taper[sloped, 0]).all()
    assert ((z0 - t)[~on_top] < top[~on_top]).all()
    assert (scene.parts.owner[part] >= 0).any()  # some rays land on furniture


def test_transforms_json_is_standard_and_consistent(scene, capture):
    out, transforms = capture
    data, intr, c2w = load_transforms(out / "transforms.json")
    assert data == json.loads((out / "transforms.json").read_text())
    assert data["w"] == data["h"] == 40
    assert data["camera_angle_x"] == pytest.approx(np.radians(70.0))
    assert data["fl_x"] == pytest.approx(20.0 / np.tan(np.radians(35.0)))
    np.testing.assert_allclose(data["bbox_min"], scene.frame.bbox_min)
    np.testing.assert_allclose(data["bbox_max"], scene.frame.bbox_max)
    files = [f["file_path"] for f in data["frames"]]
    assert sorted(data["train_filenames"] + data["test_filenames"]) == sorted(files)
    assert data["test_filenames"] and not set(data["train_filenames"]) & set(data["test_filenames"])
    kinds = [f["kind"] for f in data["frames"]]
    assert kinds.count("general") == 12 and kinds.count("closeup") >= len(scene.categories) - 1
    # Rotation parts are orthonormal with det +1; bottom rows are (0, 0, 0, 1).
    r = c2w[:, :3, :3]
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)
    np.testing.assert_allclose(c2w[:, 3], np.broadcast_to([0, 0, 0, 1], (len(c2w), 4)))


def test_depth_pngs_reproject_to_the_surface(scene, capture):
    """Back-project depth pixels with the stored pose; the world points lie on the mesh and
    project back to the same pixel (OpenGL axes: camera looks down -z, y up)."""
    out, _ = capture
    data, intr, c2w = load_transforms(out / "transforms.json")
    rng = np.random.default_rng(1)
    for f, pose in list(zip(data["frames"], c2w))[::5]:
        depth_mm = np.asarray(Image.open(out / f["depth_file_path"]))
        assert depth_mm.dtype == np.uint16 and depth_mm.shape == (40, 40)
        rgb = np.asarray(Image.open(out / f["file_path"]))
        assert rgb.shape == (40, 40, 3) and rgb.dtype == np.uint8 and rgb.std() > 3
        rows, cols = rng.integers(0, 40, 8), rng.integers(0, 40, 8)
        z = depth_mm[rows, cols] * data["depth_unit_scale_factor"]
        assert (z > 0).all()
        u, v = cols + 0.5, rows + 0.5
        cam = np.stack([(u - intr.cx) / intr.fl_x * z, -(v - intr.cy) / intr.fl_y * z, -z], 1)
        world = cam @ pose[:3, :3].T + pose[:3, 3]
        # On a surface: the independent oracle along the same ray agrees within the mm rounding.
        dist = scene.parts.signed_distance(world).min(axis=1)
        assert (np.abs(dist) < 0.02).all(), dist
        uv, zz = intr.project(pose, world)
        np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-6)
        np.testing.assert_allclose(zz, z, atol=1e-9)
    assert DEPTH_UNIT == data["depth_unit_scale_factor"] == 0.001


def test_cameras_are_inside_the_room_and_clear_of_furniture(scene, capture):
    _, transforms = capture
    eyes = np.array([f["transform_matrix"] for f in transforms["frames"]])[:, :3, 3]
    assert scene.room.structures and scene.room.inside(eyes).all()
    assert (scene.parts.signed_distance(eyes).min(axis=1) > 0.15).all()


def test_closeups_frame_their_object(scene, capture):
    _, transforms = capture
    intr = Intrinsics.from_fov(40, 40, 70.0)
    for f in transforms["frames"]:
        if f["kind"] != "closeup":
            continue
        centre = scene.boxes_world[f["object_index"], :3][None].astype(np.float64)
        uv, z = intr.project(np.array(f["transform_matrix"]), centre)
        assert z[0] > 0 and (np.abs(uv[0] - 20.0) < 4.0).all()


def test_render_is_deterministic_and_lit(scene):
    intr = Intrinsics.from_fov(16, 16, 60.0)
    c2w = look_at((0.0, 0.0, 1.6), (1.0, 0.5, 0.8))[None]
    a, da = render_views(scene.mesh, intr, c2w, scene.room.light_position)
    b, db = render_views(scene.mesh, intr, c2w, scene.room.light_position)
    assert np.array_equal(a, b) and np.array_equal(da, db)
    assert a.dtype == np.float32 and 0 <= a.min() and a.max() <= 1 and a.std() > 0.01


def test_rays_escape_a_room_without_ceiling():
    open_room = generate_scene(4, 16, has_ceiling=False)
    intr = Intrinsics.from_fov(8, 8, 60.0)
    up = look_at((0.0, 0.0, 1.5), (0.0, 0.01, 5.0))[None]  # looking at the sky
    rgb, depth = render_views(open_room.mesh, intr, up, open_room.room.light_position)
    assert (depth == 0).all()
    np.testing.assert_allclose(rgb.reshape(-1, 3), np.broadcast_to(BACKGROUND_RGB, (64, 3)))


def test_intrinsics_validation():
    with pytest.raises(ValueError):
        Intrinsics.from_fov(0, 10, 60.0)
    with pytest.raises(ValueError):
        ViewConfig(general=0)
