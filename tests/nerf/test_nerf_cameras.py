"""Lens models of real captures: rays of distorted cameras against hand-computed directions and
against the forward models written out here in float64; transforms.json as nerfstudio and
COLMAP converters write it; a distorted capture whose rays reproduce its images."""

import json
import math
import os
import shutil

import numpy as np
import pytest
from PIL import Image

from nerfrpn_jax.nerf import camera_models, rays


def _camera(model, coeffs, fx, fy, cx, cy, width, height, c2w=None):
    c2w = np.eye(4) if c2w is None else c2w
    return rays.Cameras(c2w[None], np.array([fx]), np.array([fy]), np.array([cx]), np.array([cy]),
                        width, height, ["f"], [model], np.asarray([coeffs], np.float64))


def test_opencv_ray_by_hand():
    # k1 = 0.1, k2 = -0.05, p1 = 0.001, p2 = -0.002; the undistorted point (x, y) = (0.3, -0.2)
    # (OpenCV axes, y down): r^2 = 0.13, radial = 1 + 0.013 - 0.000845 = 1.012155,
    # x_d = 0.3036465 + 2 p1 x y (-0.00012) + p2 (r^2 + 2 x^2) (-0.00062) = 0.3029065,
    # y_d = -0.202431 + p1 (r^2 + 2 y^2) (0.00021) + 2 p2 x y (0.00024) = -0.201981.
    # With fx = 100, fy = 110 the centre of pixel (row 7, column 5) = (5.5, 7.5) is that point
    # when cx = 5.5 - 30.29065 and cy = 7.5 + 22.21791.
    cams = _camera("OPENCV", [0.1, -0.05, 0, 0, 0.001, -0.002], 100.0, 110.0,
                   5.5 - 30.29065, 7.5 + 22.21791, 12, 10)
    _, d = rays.camera_rays(cams, 0)
    want = np.array([0.3, 0.2, -1.0])  # OpenGL camera axes (y up, looking along -z)
    np.testing.assert_allclose(d[7, 5], want / np.linalg.norm(want), atol=1e-6)


def test_fisheye_ray_by_hand():
    # theta = 0.5 rad at azimuth (0.6, 0.8); k = (0.05, -0.01, 0.002, -0.0005):
    # theta_d = 0.5 (1 + 0.0125 - 0.000625 + 0.00003125 - 0.000001953125) = 0.5059521484375,
    # (x_d, y_d) = theta_d (0.6, 0.8) = (0.3035712890625, 0.40476171875).
    xd, yd = 0.3035712890625, 0.40476171875
    cams = _camera("OPENCV_FISHEYE", [0.05, -0.01, 0.002, -0.0005, 0, 0], 50.0, 50.0,
                   3.5 - 50 * xd, 2.5 - 50 * yd, 8, 6)
    _, d = rays.camera_rays(cams, 0)
    want = np.array([math.sin(0.5) * 0.6, -math.sin(0.5) * 0.8, -math.cos(0.5)])
    np.testing.assert_allclose(d[2, 3], want, atol=1e-6)


def _forward_opencv(d, k1, k2, k3, p1, p2):
    """OpenCV's radial-tangential model, written out (float64): OpenCV-axes direction -> x_d, y_d."""
    x, y = d[..., 0] / d[..., 2], d[..., 1] / d[..., 2]
    r2 = x**2 + y**2
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x**2),
            y * radial + p1 * (r2 + 2 * y**2) + 2 * p2 * x * y)


def _forward_fisheye(d, k1, k2, k3, k4):
    rho = np.hypot(d[..., 0], d[..., 1])
    theta = np.arctan2(rho, d[..., 2])
    theta_d = theta * (1 + k1 * theta**2 + k2 * theta**4 + k3 * theta**6 + k4 * theta**8)
    return theta_d * d[..., 0] / rho, theta_d * d[..., 1] / rho


@pytest.mark.parametrize("model,coeffs,fx", [
    ("OPENCV", [-0.28, 0.07, 0.0, 0, 0.0012, -0.0007], 60.0),  # barrel, like a GoPro-ish lens
    ("OPENCV", [0.12, -0.02, 0.004, 0, -0.002, 0.001], 45.0),  # pincushion with k3
    ("OPENCV_FISHEYE", [0.03, -0.01, 0.002, -0.0003, 0, 0], 22.0),  # corners past 90 degrees
])
def test_every_pixel_ray_reprojects_to_its_centre(model, coeffs, fx):
    width, height = 64, 48
    cx, cy = 31.3, 24.6
    rot = np.eye(4)
    c, s = math.cos(0.4), math.sin(0.4)
    rot[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    rot[:3, 3] = [0.5, -1.0, 2.0]
    cams = _camera(model, coeffs, fx, fx * 1.02, cx, cy, width, height, rot)
    o, d = rays.camera_rays(cams, 0)
    d_cam = np.asarray(d, np.float64) @ rot[:3, :3]  # world -> camera (OpenGL)
    d_cv = d_cam * np.array([1.0, -1.0, -1.0])
    if model == "OPENCV":
        k1, k2, k3, _, p1, p2 = coeffs
        xd, yd = _forward_opencv(d_cv, k1, k2, k3, p1, p2)
    else:
        xd, yd = _forward_fisheye(d_cv, *coeffs[:4])
        assert (d_cv[..., 2] < 0).any()  # the fisheye sees behind its image plane
    u, v = fx * xd + cx, fx * 1.02 * yd + cy
    uu, vv = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    # float32 directions: 1e-7 relative, under 1e-4 pixel at these focal lengths.
    np.testing.assert_allclose(u, uu, atol=2e-4)
    np.testing.assert_allclose(v, vv, atol=2e-4)
    np.testing.assert_allclose(o, np.broadcast_to(rot[:3, 3], o.shape), atol=1e-6)


def test_a_folding_lens_is_an_error_not_a_wrong_ray():
    # k1 = -0.6 over a wide view: the radial map x (1 + k1 r^2) turns back at r^2 = 1 / (3 * 0.6).
    cams = _camera("OPENCV", [-0.6, 0, 0, 0, 0, 0], 20.0, 20.0, 32, 32, 64, 64)
    with pytest.raises(camera_models.LensError, match="cannot be inverted at"):
        rays.camera_rays(cams, 0)


@pytest.mark.parametrize("keys,message", [
    ({"camera_model": "EQUIRECTANGULAR"}, "camera_model 'EQUIRECTANGULAR' is not supported"),
    ({"camera_model": "OPENCV", "k4": 0.1}, "rational model"),
    ({"camera_model": "OPENCV_FISHEYE", "p1": 0.01}, "no tangential terms"),
    ({"camera_model": "PINHOLE", "k1": 0.01}, "PINHOLE with non-zero distortion"),
    ({"latlong": True}, "'latlong'"),
    ({"k1": "a"}, "must be numbers"),
])
def test_unsupported_lenses_are_clear_errors(keys, message):
    with pytest.raises(camera_models.LensError, match=message):
        camera_models.read_lens(keys, {}, "t.json: frame 0")


def test_instant_ngp_lens_keys_without_camera_model():
    # instant-ngp's read_lens: non-zero k1.. make an OpenCV lens, is_fisheye a fisheye one.
    assert camera_models.read_lens({"k1": 0.0, "p1": 0.0}, {}, "w")[0] == "PINHOLE"
    assert camera_models.read_lens({"k1": 0.01}, {}, "w")[0] == "OPENCV"
    model, coeffs = camera_models.read_lens({"k1": 0.01, "is_fisheye": True}, {"k2": 0.002}, "w")
    assert model == "OPENCV_FISHEYE" and coeffs.tolist() == [0.01, 0.002, 0, 0, 0, 0]


# ----------------------------------------------------------------------------- transforms.json


def _copy(tmp_path, toy_scene_dir, edit):
    dst = tmp_path / "scene"
    shutil.copytree(toy_scene_dir, dst)
    meta = json.loads((dst / "transforms.json").read_text())
    edit(meta)
    (dst / "transforms.json").write_text(json.dumps(meta))
    return str(dst)


def test_nerfstudio_style_transforms(tmp_path, toy_scene_dir):
    applied = [[1, 0, 0, 0.5], [0, 0, 1, -0.2], [0, -1, 0, 0.1]]  # COLMAP -> file frame

    def edit(meta):
        meta.pop("camera_angle_x")
        meta.update(camera_model="OPENCV", k1=0.01, k2=-0.002, p1=0.0005, p2=0.0, applied_transform=applied,
                    aabb_scale=4)
        for i, f in enumerate(meta["frames"]):  # per-frame intrinsics (a multi-camera capture)
            f.update(fl_x=34.0 + i, fl_y=34.5 + i, cx=16.2, cy=15.8, w=32, h=32)
            f["file_path"] = f["file_path"] + ".png" if i % 2 else f["file_path"]
        meta["frames"][3]["k1"] = 0.02  # a per-frame coefficient wins over the top level

    capture = rays.read_scene(_copy(tmp_path, toy_scene_dir, edit), holdout_every=0)
    cams = capture.train.cameras
    np.testing.assert_allclose(cams.fx, 34.0 + np.arange(16))
    assert set(cams.models) == {"OPENCV"}
    np.testing.assert_allclose(cams.distortion[0], [0.01, -0.002, 0, 0, 0.0005, 0])
    assert cams.distortion[3, 0] == 0.02
    np.testing.assert_allclose(capture.applied_transform[:3], applied)
    assert capture.ngp_frame.aabb_scale == 4.0 and capture.ngp_frame_keys == ("aabb_scale",)
    # Round trip through the run folder's cameras.json keeps the lenses.
    again = rays.Cameras.from_dict(json.loads(json.dumps(cams.to_dict())))
    assert again.models == cams.models and np.array_equal(again.distortion, cams.distortion)


def test_z_depth_of_a_distorted_camera_becomes_ray_distance(tmp_path, toy_scene_dir):
    def edit(meta):
        meta.update(camera_model="OPENCV", k1=-0.1, k2=0.01)

    capture = rays.read_scene(_copy(tmp_path, toy_scene_dir, edit), holdout_every=0)
    cams = capture.train.cameras
    _, d = rays.camera_rays(cams, 0)
    z = np.load(os.path.join(toy_scene_dir, "depth/frame_000.npy"))
    cos = np.asarray(d, np.float64) @ cams.forward[0]
    np.testing.assert_allclose(capture.train.depth[0], z / cos, rtol=1e-5)


@pytest.mark.parametrize("edit,message", [
    (lambda m: m.update(applied_transform=[[1, 0], [0, 1]]), "applied_transform must be a finite 3x4"),
    (lambda m: m.update(applied_transform=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]), "not a rotation"),
    (lambda m: m.update(camera_model="FULL_OPENCV"), r"frame 0 \(images/frame_000\).*FULL_OPENCV"),
    (lambda m: m.update(aabb_scale=5), "aabb_scale 5.0 is not a power of two"),
])
def test_bad_capture_keys(tmp_path, toy_scene_dir, edit, message):
    with pytest.raises(ValueError, match=message):
        rays.read_scene(_copy(tmp_path, toy_scene_dir, edit))


# ----------------------------------------------------------------------------- a distorted capture


def test_distorted_capture_rays_reproduce_its_images(tmp_path):
    """Images of a distorted camera made from a supersampled pinhole render pushed through the
    OpenCV model written out above (no inversion involved: each distorted pixel takes the
    sample that lands nearest its centre); the rays read back from the capture must see what
    each pixel shows, and the same capture read as a pinhole must not."""
    from tests.nerf.conftest import LIGHT, look_at, render_view, toy_mesh

    mesh, colours = toy_mesh()
    size, ss = 48, 6
    k1, k2, p1, p2 = -0.3, 0.08, 0.002, -0.0015
    fx = 40.0
    c2w = look_at((2.4, 0.9, 1.3), (0.0, 0.0, 0.2))
    big = size * ss * 2  # wide enough to cover the distorted view
    rgb, _ = render_view(mesh, colours, c2w, big, big, fx * ss)
    uu, vv = np.meshgrid(np.arange(big) + 0.5, np.arange(big) + 0.5)
    d_cv = np.stack([(uu - big / 2) / (fx * ss), (vv - big / 2) / (fx * ss), np.ones_like(uu)], -1)
    d_cv = d_cv.reshape(-1, 3)
    xd, yd = _forward_opencv(d_cv, k1, k2, 0.0, p1, p2)
    u, v = fx * xd + size / 2, fx * yd + size / 2
    col, row = np.floor(u).astype(int), np.floor(v).astype(int)
    keep = np.flatnonzero((col >= 0) & (col < size) & (row >= 0) & (row < size))
    pixel = row[keep] * size + col[keep]
    dist = np.hypot(u[keep] - col[keep] - 0.5, v[keep] - row[keep] - 0.5)
    order = np.lexsort((dist, pixel))
    first = order[np.r_[True, pixel[order][1:] != pixel[order][:-1]]]
    assert len(first) == size * size and dist[first].max() < 0.15
    image = rgb.reshape(-1, 3)[keep[first]].reshape(size, size, 3)
    scene = tmp_path / "distorted"
    (scene / "images").mkdir(parents=True)
    Image.fromarray((image * 255 + 0.5).astype(np.uint8)).save(scene / "images" / "a.png")
    meta = {"camera_model": "OPENCV", "fl_x": fx, "fl_y": fx, "cx": size / 2, "cy": size / 2, "w": size,
            "h": size, "k1": k1, "k2": k2, "p1": p1, "p2": p2, "aabb": [[-1, -1, -0.1], [1, 1, 0.9]],
            "frames": [{"file_path": "images/a", "transform_matrix": c2w.tolist()}]}

    def wrong_pixels(meta):
        """Fraction of pixels whose ray sees a colour 0.1 off the image's."""
        (scene / "transforms.json").write_text(json.dumps(meta))
        capture = rays.read_scene(str(scene), holdout_every=0)
        o, d = rays.camera_rays(capture.train.cameras, 0)
        o, d = np.asarray(o, np.float64).reshape(-1, 3), np.asarray(d, np.float64).reshape(-1, 3)
        _, index_ray, index_tri = mesh.ray.intersects_location(o, d, multiple_hits=False)
        seen = np.zeros((size * size, 3))
        shade = 0.4 + 0.6 * np.clip(mesh.face_normals[index_tri] @ LIGHT, 0, 1)
        seen[index_ray] = colours[index_tri] * shade[:, None]
        return float((np.abs(seen - capture.train.rgb[0].reshape(-1, 3)).max(-1) > 0.1).mean())

    right = wrong_pixels(meta)
    wrong = wrong_pixels({k: v for k, v in meta.items() if k not in ("camera_model", "k1", "k2", "p1", "p2")})
    # Measured: 0.4% of pixels (edges the nearest sample misses by < 0.15 px) vs 2.8%.
    assert right < 0.01 and wrong > 5 * right


def test_cameras_of_runs_written_before_lenses_read_as_pinholes():
    old = {"c2w": [np.eye(4).tolist()], "fx": [20.0], "fy": [20.0], "cx": [8.0], "cy": [8.0],
           "width": 16, "height": 16, "names": ["a"]}
    cams = rays.Cameras.from_dict(old)
    assert cams.models == ["PINHOLE"] and not cams.distortion.any()
