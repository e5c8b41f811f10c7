"""The triangulated room and first-hit ray casting with Embree.

The mesh is a `trimesh.Trimesh`; rays are cast with Embree through embreex (the backend of
`trimesh.ray.ray_pyembree`), called directly to skip the wrapper's per-call re-normalising
and float64 round trips (experiments/bench_synth.py compares both). Embree works in
float32, so vertices and origins are shifted to the mesh's lower corner first (metre-scale
rooms keep ~1e-6 m precision). Embree reports the first triangle hit; the hit distance is then recomputed in
float64 as the ray/plane intersection with that triangle (exact for the mesh).
"""

from __future__ import annotations

import numpy as np

from nerfrpn_jax.data.synth.primitives import CYLINDER, PartTable, part_meshes


class RoomMesh:
    """Triangle mesh of a `PartTable` plus an Embree intersector.

    Attributes:
      vertices: (V, 3) float64 world metres.
      faces: (F, 3) int64.
      face_part: (F,) int32 part index of every face.
      face_normals: (F, 3) float64 unit outward normals.
    """

    def __init__(self, parts: PartTable):
        import trimesh
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.parts = parts
        self.vertices, self.faces, self.face_part = part_meshes(parts)
        self.mesh = trimesh.Trimesh(self.vertices, self.faces, process=False)
        self.face_normals = np.asarray(self.mesh.face_normals, np.float64)
        self._plane_point = self.vertices[self.faces[:, 0]]
        self._shift = self.vertices.min(axis=0)
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(
            scene=self._scene,
            vertices=(self.vertices - self._shift).astype(np.float32),
            indices=self.faces.astype(np.int32),
        )

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hits of rays.

        Args:
          origins: (N, 3) world metres.
          directions: (N, 3) unit vectors.
        Returns:
          t: (N,) float64 distance along each ray to the first hit (inf if none).
          face: (N,) int64 face index (-1 if none).
        """
        origins = np.asarray(origins, np.float64)
        directions = np.asarray(directions, np.float64)
        shifted = (origins - self._shift).astype(np.float32)
        face = np.asarray(self._scene.run(shifted, directions.astype(np.float32)), np.int64)
        t = np.full(len(origins), np.inf)
        hit = np.flatnonzero(face >= 0)
        f = face[hit]
        n = self.face_normals[f]
        denom = np.einsum("ij,ij->i", directions[hit], n)
        num = np.einsum("ij,ij->i", self._plane_point[f] - origins[hit], n)
        with np.errstate(divide="ignore", invalid="ignore"):
            th = num / denom
        ok = np.isfinite(th) & (th >= 0)
        t[hit[ok]] = th[ok]
        face[hit[~ok]] = -1
        return t, face

    def shading_normals(self, face: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(N, 3) unit normals at hit points: the face normal, or the smooth analytic normal
        on the side of a (elliptic) cylinder."""
        normals = self.face_normals[face].copy()
        pid = self.face_part[face]
        side = (self.parts.kind[pid] == CYLINDER) & (np.abs(normals[:, 2]) < 0.99)
        if side.any():
            ids = pid[side]
            local = self.parts.to_local(ids, points[side])
            half = 0.5 * self.parts.size[ids, :2]
            g = np.stack([local[:, 0] / half[:, 0] ** 2, local[:, 1] / half[:, 1] ** 2], axis=1)
            g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
            c, s = np.cos(self.parts.yaw[ids]), np.sin(self.parts.yaw[ids])
            smooth = np.stack(
                [c * g[:, 0] - s * g[:, 1], s * g[:, 0] + c * g[:, 1], normals[side, 2]], axis=1
            )
            normals[side] = smooth / np.linalg.norm(smooth, axis=1, keepdims=True)
        return normals
