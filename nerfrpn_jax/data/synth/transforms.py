"""Posed images of a room for NeRF fitting, written as a standard ``transforms.json``.

Layout under ``<out>/`` (one scene)::

    transforms.json
    images/r_0000.png ...   RGB, 8 bit
    depth/r_0000.png ...    z-depth, 16-bit PNG in millimetres (0 = no hit)

``transforms.json`` follows the instant-ngp / nerfstudio convention: shared intrinsics
(``camera_angle_x``, ``camera_angle_y``, ``fl_x``, ``fl_y``, ``cx``, ``cy``, ``w``, ``h``,
``camera_model`` "OPENCV" with zero distortion) and ``frames[]`` with ``file_path``,
``depth_file_path`` and ``transform_matrix`` (camera-to-world, OpenGL axes: the camera looks
down -z, y up) in the SAME world frame (metres, z up) as the oracle grid, whose box is
given as ``bbox_min`` / ``bbox_max`` (and ``grid_resolution``). Depth in metres is
``png_value * depth_unit_scale_factor`` (nerfstudio's key; 0.001). Held-out views (every
``test_every``-th general view) are listed in ``test_filenames`` (= ``val_filenames``);
the others in ``train_filenames``. Each frame also records ``kind`` ("general" or
"closeup") and ``object_index`` (the framed object's box index, -1 for general views).
``room_min`` / ``room_max`` are the interior in the room's own frame, which stands turned by
``room_yaw`` radians about +z in the world (`room.Room`).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.data.synth.cameras import Intrinsics, trajectory
from nerfrpn_jax.data.synth.render import render_views

DEPTH_UNIT = 0.001  # metres per unit of the 16-bit depth PNGs


@dataclasses.dataclass(frozen=True)
class ViewConfig:
    """How many views of which size.

    Attributes:
      general: eye-height views spread through the room.
      per_object: close-up views of every labelled object.
      size: image width = height in pixels.
      fov_x: horizontal field of view, degrees.
      test_every: every n-th general view is held out (0: none).
      depth: also write depth PNGs.
    """

    general: int = 100
    per_object: int = 4
    size: int = 128
    fov_x: float = 70.0
    test_every: int = 8
    depth: bool = True

    def __post_init__(self):
        if self.general < 1 or self.per_object < 0 or self.size < 8 or self.test_every < 0:
            raise ValueError(
                f"ViewConfig: need general >= 1, per_object >= 0, size >= 8, test_every >= 0, found {self}"
            )


def write_nerf_scene(scene, out_dir, views: ViewConfig = ViewConfig(), progress: bool = False) -> dict:
    """Renders the capture of ``scene`` and writes it under ``out_dir``; returns the
    transforms dict (also written as ``out_dir/transforms.json``, last, atomically)."""
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    if views.depth:
        (out / "depth").mkdir(exist_ok=True)
    rng = np.random.default_rng(np.random.SeedSequence([scene.seed, 0x4E455246]))
    intr = Intrinsics.from_fov(views.size, views.size, views.fov_x)
    c2w, kinds, objects = trajectory(scene, rng, views.general, views.per_object, views.fov_x)
    rgb, depth = render_views(scene.mesh, intr, c2w, scene.room.light_position, progress=progress)
    frames, train, test = [], [], []
    n_general = 0
    for i in range(len(c2w)):
        file_path = f"images/r_{i:04d}.png"
        files.save_png(out / file_path, compress_level=1, image=np.round(rgb[i] * 255).astype(np.uint8))
        frame = {
            "file_path": file_path,
            "transform_matrix": c2w[i].tolist(),
            "kind": kinds[i],
            "object_index": int(objects[i]),
        }
        if views.depth:
            frame["depth_file_path"] = f"depth/r_{i:04d}.png"
            mm = np.clip(np.round(depth[i] / DEPTH_UNIT), 0, 65535).astype(np.uint16)
            files.save_png(out / frame["depth_file_path"], compress_level=1, image=mm)
        every = views.test_every
        held_out = kinds[i] == "general" and every > 0 and n_general % every == every - 1
        n_general += kinds[i] == "general"
        (test if held_out else train).append(file_path)
        frames.append(frame)
    transforms = {
        "camera_model": "OPENCV",
        "camera_angle_x": intr.camera_angle_x,
        "camera_angle_y": intr.camera_angle_y,
        "fl_x": intr.fl_x, "fl_y": intr.fl_y, "cx": intr.cx, "cy": intr.cy,
        "w": intr.width, "h": intr.height,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "depth_unit_scale_factor": DEPTH_UNIT,
        "depth_kind": "z-depth along the camera's -z axis; 0 = no surface",
        "world_units": "metres",
        "up": [0.0, 0.0, 1.0],
        "bbox_min": list(scene.frame.bbox_min),
        "bbox_max": list(scene.frame.bbox_max),
        "grid_resolution": list(scene.frame.resolution),
        "room_min": scene.room.interior_min.tolist(),
        "room_max": scene.room.interior_max.tolist(),
        "room_yaw": scene.room.yaw,
        "light_position": scene.room.light_position.tolist(),
        "scene": scene.name,
        "seed": scene.seed,
        "frames": frames,
        "train_filenames": train,
        "val_filenames": list(test),
        "test_filenames": test,
    }
    files.write_json(out / "transforms.json", transforms)
    return transforms


def load_transforms(path) -> tuple[dict, Intrinsics, np.ndarray]:
    """Reads a transforms.json -> (dict, intrinsics, (V, 4, 4) c2w).

    Raises:
      ValueError: a missing key or a malformed matrix (naming the file).
    """
    path = Path(path)
    with open(path) as f:
        data = json.load(f)
    try:
        w, h = int(data["w"]), int(data["h"])
        if "fl_x" in data:
            intr = Intrinsics(w, h, float(data["fl_x"]), float(data.get("fl_y", data["fl_x"])),
                              float(data.get("cx", 0.5 * w)), float(data.get("cy", 0.5 * h)))
        else:
            fl = 0.5 * w / np.tan(0.5 * float(data["camera_angle_x"]))
            intr = Intrinsics(w, h, fl, fl, 0.5 * w, 0.5 * h)
        c2w = np.array([f["transform_matrix"] for f in data["frames"]], np.float64)
    except KeyError as e:
        raise ValueError(f"{path}: missing key {e}") from None
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4):
        raise ValueError(f"{path}: transform_matrix entries must be 4x4, found array of shape {c2w.shape}")
    return data, intr, c2w
