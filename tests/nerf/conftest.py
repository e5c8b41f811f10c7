"""A tiny posed-image scene for the NeRF tests: coloured boxes on a slab, ray cast with trimesh.

World frame: metres, z up. The scene box is [-1, 1] x [-1, 1] x [-0.1, 0.9]; cameras sit on a
ring of radius 2.6 at height 1.4 looking at (0, 0, 0.2). Colours are Lambertian (view
independent), misses are black, depth is z-depth in a .npy per frame.
"""

import json
import os

import numpy as np
import pytest
import trimesh
from PIL import Image

BBOX_MIN = (-1.0, -1.0, -0.1)
BBOX_MAX = (1.0, 1.0, 0.9)
# (centre, size, colour) of the solid parts.
PARTS = [
    ((0.0, 0.0, -0.05), (1.9, 1.9, 0.1), (0.8, 0.8, 0.75)),
    ((-0.4, -0.3, 0.25), (0.5, 0.6, 0.5), (0.9, 0.2, 0.2)),
    ((0.45, 0.35, 0.35), (0.4, 0.4, 0.7), (0.2, 0.3, 0.9)),
    ((0.4, -0.5, 0.12), (0.5, 0.3, 0.24), (0.2, 0.8, 0.3)),
]
LIGHT = np.array([0.4, 0.3, 0.87]) / np.linalg.norm([0.4, 0.3, 0.87])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 camera-to-world in OpenGL axes (camera looks along -z)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    true_up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, true_up, back, eye
    return m


def toy_mesh():
    meshes, colours = [], []
    for centre, size, colour in PARTS:
        m = trimesh.creation.box(extents=size)
        m.apply_translation(centre)
        meshes.append(m)
        colours.append(np.tile(colour, (len(m.faces), 1)))
    return trimesh.util.concatenate(meshes), np.concatenate(colours)


def render_view(mesh, face_colours, c2w, width, height, focal):
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d_cam = np.stack([(u - width / 2) / focal, -(v - height / 2) / focal, -np.ones_like(u)], -1)
    d = d_cam.reshape(-1, 3) @ c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(c2w[:3, 3], d.shape)
    locations, index_ray, index_tri = mesh.ray.intersects_location(o, d, multiple_hits=False)
    rgb = np.zeros((width * height, 3))
    zdepth = np.zeros(width * height)
    normals = mesh.face_normals[index_tri]
    shade = 0.4 + 0.6 * np.clip(normals @ LIGHT, 0.0, 1.0)
    rgb[index_ray] = face_colours[index_tri] * shade[:, None]
    forward = -c2w[:3, 2]
    zdepth[index_ray] = (locations - c2w[:3, 3]) @ forward
    return rgb.reshape(height, width, 3), zdepth.reshape(height, width)


def make_toy_scene(path, n_views: int = 16, size: int = 32, with_depth: bool = True, seed: int = 0):
    """Writes transforms.json, images/*.png (and depth/*.npy) under ``path``."""
    rng = np.random.default_rng(seed)
    mesh, colours = toy_mesh()
    os.makedirs(os.path.join(path, "images"), exist_ok=True)
    if with_depth:
        os.makedirs(os.path.join(path, "depth"), exist_ok=True)
    angle_x = np.deg2rad(50.0)
    focal = 0.5 * size / np.tan(0.5 * angle_x)
    frames = []
    for i in range(n_views):
        phi = 2 * np.pi * i / n_views + rng.uniform(-0.1, 0.1)
        eye = (2.6 * np.cos(phi), 2.6 * np.sin(phi), 1.4 + rng.uniform(-0.2, 0.2))
        c2w = look_at(eye, (0.0, 0.0, 0.2))
        rgb, zdepth = render_view(mesh, colours, c2w, size, size, focal)
        name = f"images/frame_{i:03d}"
        Image.fromarray((np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)).save(
            os.path.join(path, name + ".png")
        )
        frame = {"file_path": name, "transform_matrix": c2w.tolist()}
        if with_depth:
            np.save(os.path.join(path, f"depth/frame_{i:03d}.npy"), zdepth.astype(np.float32))
            frame["depth_file_path"] = f"depth/frame_{i:03d}.npy"
        frames.append(frame)
    meta = {
        "camera_angle_x": float(angle_x),
        "w": size,
        "h": size,
        "bbox_min": list(BBOX_MIN),
        "bbox_max": list(BBOX_MAX),
        "frames": frames,
    }
    with open(os.path.join(path, "transforms.json"), "w") as f:
        json.dump(meta, f, indent=1)
    return path


def toy_occupancy(points: np.ndarray) -> np.ndarray:
    """(..., 3) world points -> (...,) bool inside a solid part."""
    inside = np.zeros(points.shape[:-1], bool)
    for centre, size, _ in PARTS:
        inside |= np.all(np.abs(points - np.asarray(centre)) <= np.asarray(size) / 2, axis=-1)
    return inside


@pytest.fixture(scope="session")
def toy_scene_dir(tmp_path_factory):
    return make_toy_scene(str(tmp_path_factory.mktemp("toy_scene")))
