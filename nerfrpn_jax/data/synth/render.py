"""Ray-cast rendering of a room: RGB with simple Lambertian shading, and z-depth.

Colour = solid-texture albedo at the first hit (the same function as the grid's colours,
see `textures`) times the light arriving there:

* ambient: a hemisphere term, brighter on up-facing surfaces;
* a fixed directional "window" light (no shadows);
* the ceiling point light of the room, with hard shadows (one shadow ray per pixel) and a
  soft distance falloff.

Everything is view-independent (Lambertian), so the images are consistent across views, as
a NeRF expects. Rays that escape (only possible without a ceiling) get `BACKGROUND_RGB` and
depth 0.
"""

from __future__ import annotations

import numpy as np

from nerfrpn_jax.data.synth.cameras import Intrinsics, world_rays
from nerfrpn_jax.data.synth.mesh import RoomMesh
from nerfrpn_jax.data.synth.textures import albedo

BACKGROUND_RGB = np.array([0.86, 0.9, 0.95], np.float32)
AMBIENT, AMBIENT_UP = 0.38, 0.06
SUN_DIRECTION = np.array([0.45, -0.3, 0.84]) / np.linalg.norm([0.45, -0.3, 0.84])  # towards the light
SUN_STRENGTH = 0.22
LAMP_STRENGTH = 0.75
LAMP_FALLOFF = 3.0  # metres at which the lamp's contribution halves


def shade(
    mesh: RoomMesh, origins: np.ndarray, directions: np.ndarray, light_position: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Casts rays and shades their first hits.

    Args:
      mesh: the room.
      origins, directions: (N, 3) world metres / unit vectors.
      light_position: (3,) world position of the point light.
    Returns:
      rgb: (N, 3) float32 in [0, 1].
      t: (N,) float64 distance along each ray (inf for escaped rays).
    """
    parts = mesh.parts
    t, face = mesh.cast(origins, directions)
    rgb = np.broadcast_to(BACKGROUND_RGB, (len(t), 3)).copy()
    hit = np.flatnonzero(face >= 0)
    if len(hit) == 0:
        return rgb, t
    points = origins[hit] + directions[hit] * t[hit, None]
    f = face[hit]
    pid = mesh.face_part[f]
    n = mesh.shading_normals(f, points)
    flip = np.einsum("ij,ij->i", n, directions[hit]) > 0
    n[flip] *= -1.0
    base = albedo(
        parts.to_local(pid, points), parts.colour_a[pid], parts.colour_b[pid], parts.pattern[pid],
        parts.pattern_scale[pid], parts.pattern_axis[pid], parts.seed[pid],
    )
    light = AMBIENT + AMBIENT_UP * n[:, 2] + SUN_STRENGTH * np.maximum(n @ SUN_DIRECTION, 0.0)
    to_lamp = np.asarray(light_position, np.float64) - points
    dist = np.linalg.norm(to_lamp, axis=1)
    to_lamp /= np.maximum(dist, 1e-9)[:, None]
    facing = np.einsum("ij,ij->i", n, to_lamp)
    lit = facing > 0
    visible = np.zeros(len(hit), bool)
    if lit.any():
        shadow_t, _ = mesh.cast(points[lit] + n[lit] * 2e-3, to_lamp[lit])
        visible[lit] = shadow_t >= dist[lit] - 2e-3
    lamp = LAMP_STRENGTH * np.maximum(facing, 0.0) * visible / (1.0 + (dist / LAMP_FALLOFF) ** 2)
    rgb[hit] = np.clip(base * (light + lamp)[:, None], 0.0, 1.0)
    return rgb, t


def render_views(mesh: RoomMesh, intr: Intrinsics, c2w: np.ndarray, light_position: np.ndarray,
                 progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Renders views.

    Args:
      mesh: the room.
      intr: shared intrinsics.
      c2w: (V, 4, 4) OpenGL camera-to-world matrices, world metres.
      light_position: (3,) the room's point light.
      progress: show a tqdm bar over views.
    Returns:
      rgb: (V, H, W, 3) float32 in [0, 1].
      depth: (V, H, W) float32 z-depth in metres, 0 where the ray escaped.
    """
    c2w = np.asarray(c2w, np.float64).reshape(-1, 4, 4)
    v, h, w = len(c2w), intr.height, intr.width
    rgb = np.zeros((v, h, w, 3), np.float32)
    depth = np.zeros((v, h, w), np.float32)
    batch = max(1, (1 << 18) // (h * w))  # about 262k rays per Embree call
    views = range(0, v, batch)
    if progress:
        from tqdm import tqdm

        views = tqdm(views, desc="render", unit="batch", leave=False)
    for start in views:
        stop = min(start + batch, v)
        rays = [world_rays(intr, c) for c in c2w[start:stop]]
        origins = np.concatenate([r[0] for r in rays])
        dirs = np.concatenate([r[1] for r in rays])
        zfac = np.concatenate([r[2] for r in rays])
        colour, t = shade(mesh, origins, dirs, light_position)
        z = np.where(np.isfinite(t), t * zfac, 0.0)
        rgb[start:stop] = colour.reshape(stop - start, h, w, 3)
        depth[start:stop] = z.reshape(stop - start, h, w)
    return rgb, depth
