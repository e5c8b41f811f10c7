"""Pinhole cameras and the capture trajectory of a room (like the 3D-FRONT NeRF data).

Conventions (instant-ngp / nerfstudio ``transforms.json``):

* ``c2w``: (4, 4) camera-to-world matrix in world metres with OpenGL camera axes: the camera
  looks down its -z axis, +y is up in the image, +x is right.
* Pixel (row i, column j) has its centre at image coordinates (u, v) = (j + 0.5, i + 0.5);
  its ray direction in camera axes is ((u - cx) / fl_x, -(v - cy) / fl_y, -1).
* Depth is z-depth: the distance along the camera's viewing axis (-z), in metres.

The trajectory has "general" views spread through the room at eye height, looking around
(towards random objects or random directions, slightly downwards), and "close-up" views of
every labelled object from its open side. Every camera is inside the room, at least
`CLEARANCE` metres from every part (so never inside furniture), and sees something at least
`MIN_VIEW_DISTANCE` metres ahead.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from nerfrpn_jax.data.synth.mesh import RoomMesh

CLEARANCE = 0.2  # metres from any part surface
MIN_VIEW_DISTANCE = 0.6  # metres to the surface seen at the image centre


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (no distortion)."""

    width: int
    height: int
    fl_x: float
    fl_y: float
    cx: float
    cy: float

    @staticmethod
    def from_fov(width: int, height: int, fov_x_degrees: float) -> "Intrinsics":
        """Square pixels, principal point at the image centre, horizontal field of view."""
        if width < 1 or height < 1 or not 1.0 < fov_x_degrees < 179.0:
            raise ValueError(
                "Intrinsics: need width, height >= 1 and 1 < fov < 179 degrees, "
                f"found {width}, {height}, {fov_x_degrees}"
            )
        fl = 0.5 * width / np.tan(0.5 * np.radians(fov_x_degrees))
        return Intrinsics(int(width), int(height), float(fl), float(fl), 0.5 * width, 0.5 * height)

    @property
    def camera_angle_x(self) -> float:
        return float(2.0 * np.arctan(0.5 * self.width / self.fl_x))

    @property
    def camera_angle_y(self) -> float:
        return float(2.0 * np.arctan(0.5 * self.height / self.fl_y))

    def camera_directions(self) -> np.ndarray:
        """(H, W, 3) float64 unnormalised ray directions in camera axes (z = -1)."""
        u = np.arange(self.width) + 0.5
        v = np.arange(self.height) + 0.5
        x = (u[None, :] - self.cx) / self.fl_x
        y = -(v[:, None] - self.cy) / self.fl_y
        return np.stack(np.broadcast_arrays(x, y, -np.ones_like(x * y)), axis=-1)

    def project(self, c2w: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixel coordinates (N, 2) as (u, v), and z-depth (N,) metres."""
        w2c = np.linalg.inv(c2w)
        cam = points @ w2c[:3, :3].T + w2c[:3, 3]
        depth = -cam[:, 2]
        u = self.cx + self.fl_x * cam[:, 0] / depth
        v = self.cy - self.fl_y * cam[:, 1] / depth
        return np.stack([u, v], axis=1), depth


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) OpenGL camera-to-world matrix of a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:  # looking straight up or down
        right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, cam_up, -forward, eye
    return c2w


def world_rays(intr: Intrinsics, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays of one camera.

    Returns origins (H*W, 3), unit directions (H*W, 3) in world metres, and (H*W,) the factor
    that turns distance along a ray into z-depth.
    """
    d_cam = intr.camera_directions().reshape(-1, 3)
    norm = np.linalg.norm(d_cam, axis=1)
    d_world = (d_cam / norm[:, None]) @ c2w[:3, :3].T
    origins = np.broadcast_to(c2w[:3, 3], d_world.shape)
    return np.ascontiguousarray(origins), d_world, 1.0 / norm


def _clear(scene, points: np.ndarray) -> np.ndarray:
    """(N,) bool: inside the room interior (0.25 m off walls/ceiling) and CLEARANCE from all parts."""
    inside = scene.room.inside(points, margin_lo=(0.25, 0.25, 0.2), margin_hi=0.25)
    clear = np.zeros(len(points), bool)
    if inside.any():
        clear[inside] = scene.parts.signed_distance(points[inside]).min(axis=1) > CLEARANCE
    return clear


def _centre_distance(mesh: RoomMesh, eyes: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = targets - eyes
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return mesh.cast(eyes, d)


def general_views(scene, rng: np.random.Generator, n: int, max_tries: int = 60) -> list[np.ndarray]:
    """n eye-height views spread over the room (positions drawn in the room frame, world poses)."""
    lo = scene.room.interior_min[:2] + 0.3
    hi = scene.room.interior_max[:2] - 0.3
    h = scene.room.size[2]
    eye_lo, eye_hi = min(1.1, h - 0.5), min(1.8, h - 0.35)
    centres = scene.boxes_world[:, :3]
    out: list[np.ndarray] = []
    for _ in range(max_tries):
        if len(out) >= n:
            break
        m = 4 * (n - len(out))
        eyes = np.concatenate([rng.uniform(lo, hi, (m, 2)), rng.uniform(eye_lo, eye_hi, (m, 1))], axis=1)
        eyes = scene.room.to_world(eyes)
        eyes = eyes[_clear(scene, eyes)]
        if len(eyes) == 0:
            continue
        k = len(eyes)
        look_at_object = rng.random(k) < 0.5
        yaw = rng.uniform(-np.pi, np.pi, k)
        pitch = rng.uniform(-0.55, 0.1, k)
        targets = eyes + np.stack(
            [np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], 1
        )
        obj_targets = centres[rng.integers(len(centres), size=k)] + rng.normal(0, 0.15, (k, 3))
        targets = np.where(look_at_object[:, None], obj_targets, targets)
        t, _ = _centre_distance(scene.mesh, eyes, targets)
        for eye, target in zip(eyes[t > MIN_VIEW_DISTANCE], targets[t > MIN_VIEW_DISTANCE]):
            if len(out) < n and abs(target[2] - eye[2]) < 0.98 * np.linalg.norm(target - eye):
                out.append(look_at(eye, target))
    return out


def closeup_views(
    scene, rng: np.random.Generator, per_object: int, fov_x: float, max_tries: int = 40
) -> list[tuple[np.ndarray, int]]:
    """``per_object`` views of each labelled object framing it from a free side (object index kept)."""
    out = []
    mesh = scene.mesh
    for k, (b, obj) in enumerate(zip(scene.boxes_world, scene.objects)):
        centre = b[:3].astype(np.float64)
        radius = 0.5 * float(np.linalg.norm(b[3:6]))
        dist_fit = radius / np.tan(0.5 * np.radians(fov_x)) / 0.85
        found = 0
        for _ in range(max_tries):
            if found >= per_object:
                break
            m = 16
            front = obj.yaw + np.pi / 2  # direction of the object's local +y (its front)
            azim = front + rng.normal(0.0, 1.0, m)
            elev = rng.uniform(0.15, 0.7, m)
            dist = rng.uniform(0.8, 1.3, m) * max(dist_fit, 0.7)
            eyes = centre + dist[:, None] * np.stack(
                [np.cos(azim) * np.cos(elev), np.sin(azim) * np.cos(elev), np.sin(elev)], 1
            )
            eyes = eyes[_clear(scene, eyes)]
            if len(eyes) == 0:
                continue
            targets = np.broadcast_to(centre, eyes.shape)
            t, face = _centre_distance(mesh, eyes, targets)
            owner = np.where(face >= 0, scene.parts.owner[mesh.face_part[np.maximum(face, 0)]], -9)
            sees = (owner == k) | (t >= 0.9 * np.linalg.norm(targets - eyes, axis=1))
            for eye in eyes[sees]:
                if found < per_object:
                    out.append((look_at(eye, centre + rng.normal(0, 0.03, 3)), k))
                    found += 1
    return out


def trajectory(scene, rng: np.random.Generator, n_general: int, per_object: int, fov_x: float):
    """The capture: general views then close-ups.

    Returns:
      c2w: (V, 4, 4) float64 camera-to-world matrices.
      kinds: (V,) list of "general" / "closeup".
      objects: (V,) int, the framed object's index for close-ups, -1 for general views.
    """
    general = general_views(scene, rng, n_general)
    close = closeup_views(scene, rng, per_object, fov_x)
    c2w = np.array(general + [c for c, _ in close], np.float64).reshape(-1, 4, 4)
    kinds = ["general"] * len(general) + ["closeup"] * len(close)
    objects = np.array([-1] * len(general) + [k for _, k in close], np.int64)
    return c2w, kinds, objects
