"""transforms.json reading: conventions, scene box, and bad input naming the frame."""

import json
import math
import os
import shutil

import numpy as np
import pytest
from PIL import Image

from nerfrpn_jax.nerf import rays


def _scene(tmp_path, toy_scene_dir, edit=None):
    dst = tmp_path / "scene"
    shutil.copytree(toy_scene_dir, dst)
    meta = json.loads((dst / "transforms.json").read_text())
    if edit is not None:
        edit(meta, dst)
    (dst / "transforms.json").write_text(json.dumps(meta))
    return str(dst)


def test_reads_the_toy_scene(toy_scene_dir):
    scene = rays.read_scene(toy_scene_dir, holdout_every=8)
    assert len(scene.train.cameras) == 14 and len(scene.test.cameras) == 2
    assert scene.train.rgb.shape == (14, 32, 32, 3)
    assert scene.bbox_source == "bbox_min/bbox_max"
    np.testing.assert_allclose(scene.bbox_min, [-1, -1, -0.1])
    assert scene.train.depth is not None
    np.testing.assert_array_equal(scene.test_indices, [4, 12])
    # Focal from camera_angle_x = 50 deg over 32 pixels; principal point at the centre.
    np.testing.assert_allclose(scene.train.cameras.fx, 16 / math.tan(math.radians(25)))
    np.testing.assert_allclose(scene.train.cameras.cx, 16.0)


def test_rays_and_depth_conventions(toy_scene_dir):
    scene = rays.read_scene(toy_scene_dir, holdout_every=0)
    cams = scene.train.cameras
    o, d = rays.camera_rays(cams, 0)
    assert o.shape == d.shape == (32, 32, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, rtol=1e-5)
    # The four central pixels straddle the optical axis: their mean is the forward direction.
    centre = d[15:17, 15:17].reshape(-1, 3).mean(0)
    np.testing.assert_allclose(centre / np.linalg.norm(centre), cams.forward[0], atol=1e-6)
    # Row 0 is the top of the image: its rays point up relative to the bottom row's.
    up = cams.c2w[0, :3, 1]
    assert (d[0] @ up).mean() > (d[-1] @ up).mean()
    # Depth is stored as distance along the unit ray: the hit point lies on the surface
    # whose z-depth the file holds.
    z = np.load(os.path.join(toy_scene_dir, "depth/frame_000.npy"))
    hit = z > 0
    t = scene.train.depth[0]
    points = o[hit] + t[hit][:, None] * d[hit]
    np.testing.assert_allclose((points - o[hit]) @ cams.forward[0], z[hit], rtol=1e-4)


def test_intrinsics_keys_and_extensionless_paths(tmp_path, toy_scene_dir):
    def edit(meta, _):
        del meta["camera_angle_x"]
        meta.update(fl_x=30.0, fl_y=31.0, cx=15.0, cy=17.0)
        for f in meta["frames"]:
            f["file_path"] = f["file_path"] + ".png"  # with extension this time

    scene = rays.read_scene(_scene(tmp_path, toy_scene_dir, edit))
    cams = scene.train.cameras
    np.testing.assert_allclose([cams.fx[0], cams.fy[0], cams.cx[0], cams.cy[0]], [30, 31, 15, 17])


def test_scene_box_from_aabb_or_cameras(tmp_path, toy_scene_dir):
    def aabb(meta, _):
        meta.pop("bbox_min"), meta.pop("bbox_max")
        meta["aabb"] = [[-2, -2, -1], [2, 2, 1]]

    scene = rays.read_scene(_scene(tmp_path, toy_scene_dir, aabb))
    assert scene.bbox_source == "aabb"
    np.testing.assert_allclose(scene.bbox_max, [2, 2, 1])

    def none(meta, _):
        meta.pop("bbox_min"), meta.pop("bbox_max")

    shutil.rmtree(tmp_path / "scene")
    scene = rays.read_scene(_scene(tmp_path, toy_scene_dir, none))
    assert scene.bbox_source == "cameras"
    c = np.concatenate([scene.train.cameras.centres, scene.test.cameras.centres])
    assert (scene.bbox_min <= c.min(0)).all() and (scene.bbox_max >= c.max(0)).all()


def _drop_frames(meta, _):
    meta["frames"] = []


def _missing_image(meta, dst):
    os.remove(dst / "images/frame_003.png")


def _unreadable_image(meta, dst):
    (dst / "images/frame_003.png").write_bytes(b"this is not a png")


def _nan_pose(meta, _):
    meta["frames"][3]["transform_matrix"][0][3] = float("nan")


def _bad_pose_shape(meta, _):
    meta["frames"][3]["transform_matrix"] = [[1, 0, 0], [0, 1, 0]]


def _mixed_sizes(meta, dst):
    Image.new("RGB", (20, 32)).save(dst / "images/frame_003.png")
    meta.pop("w"), meta.pop("h")


def _no_pose(meta, _):
    del meta["frames"][3]["transform_matrix"]


@pytest.mark.parametrize(
    "edit,message",
    [
        (_drop_frames, "missing or empty 'frames'"),
        (_missing_image, r"frame 3 \(images/frame_003\): image file not found"),
        (_unreadable_image, r"frame 3 \(images/frame_003\): cannot read image"),
        (_nan_pose, r"frame 3 \(images/frame_003\): transform_matrix has non-finite values"),
        (_bad_pose_shape, r"frame 3 .*4x4 or 3x4"),
        (_mixed_sizes, r"frame 3 \(images/frame_003\): image is 20x32, earlier frames are 32x32"),
        (_no_pose, r"frame 3 .*missing 'transform_matrix'"),
    ],
)
def test_bad_transforms_name_the_frame(tmp_path, toy_scene_dir, edit, message):
    path = _scene(tmp_path, toy_scene_dir, edit)
    with pytest.raises(ValueError, match=message):
        rays.read_scene(path)


def test_declared_size_mismatch_and_missing_json(tmp_path, toy_scene_dir):
    def edit(meta, _):
        meta["w"] = 40

    with pytest.raises(ValueError, match=r"frame 0 .*image is 32x32, the json says 40x32"):
        rays.read_scene(_scene(tmp_path, toy_scene_dir, edit))
    with pytest.raises(ValueError, match="no transforms.json"):
        rays.read_scene(str(tmp_path))
    (tmp_path / "transforms.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        rays.read_scene(str(tmp_path))
