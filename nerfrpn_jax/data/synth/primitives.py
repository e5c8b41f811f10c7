"""Geometric primitives that every synthetic room is built from, and what we compute on them.

Two kinds of part, both upright (yaw about +z only), described in world metres:

* ``BOX``: a cuboid of full sizes ``size = (w, l, h)`` along its local x, y, z axes.
* ``CYLINDER``: an upright elliptic frustum. Its cross-section at the bottom and top face is
  an ellipse of semi-axes ``taper[0] * size[:2] / 2`` and ``taper[1] * size[:2] / 2``,
  linearly interpolated in between; ``max(taper) == 1`` so ``size`` is the part's tight
  box in its local frame. ``taper = (1, 1)`` is a plain (elliptic) cylinder.

A part's ``centre`` is the centre of that tight local box (mid-height, not the base), and
its local x axis points along ``(cos yaw, sin yaw)`` as in `nerfrpn_jax.boxes.convention`.

`PartTable` stores all parts of a room as arrays (structure of arrays), so the grid
rasteriser, the renderer and the texture functions work on gathered parameters instead of
Python objects. `part_meshes` triangulates parts (cylinders with `CYLINDER_SECTIONS`
segments whose vertices include the ellipse extremes, so mesh and analytic extents agree).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import numpy as np

from nerfrpn_jax.data.synth.textures import Material

BOX, CYLINDER = 0, 1
CYLINDER_SECTIONS = 24  # a multiple of 4: the mesh reaches the ellipse's axis extremes

# Owner codes of parts that belong to no labelled object.
BACKGROUND = -1  # floor, walls, ceiling, doors, windows, baseboards
CLUTTER = -2  # unlabelled small items: books, vases, rugs, frames, lamps on tables


class Part(NamedTuple):
    """One primitive. Coordinates in metres, in whatever frame the caller is building in
    (object-local while furniture is assembled, world once placed)."""

    kind: int
    centre: tuple[float, float, float]
    size: tuple[float, float, float]
    material: Material
    yaw: float = 0.0
    taper: tuple[float, float] = (1.0, 1.0)


def box(centre, size, material: Material, yaw: float = 0.0) -> Part:
    """A cuboid part centred at ``centre`` (metres) with full sizes ``size`` (w, l, h)."""
    return Part(BOX, tuple(map(float, centre)), tuple(map(float, size)), material, float(yaw))


def box_from_bounds(lo, hi, material: Material) -> Part:
    """An unrotated cuboid spanning [lo, hi] (each (3,) metres)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    return box(0.5 * (lo + hi), hi - lo, material)


def cylinder(centre, diameter, height, material: Material, taper=(1.0, 1.0), yaw: float = 0.0) -> Part:
    """An upright (elliptic) frustum: ``diameter`` is a float or (dx, dy) at the wider end."""
    d = np.broadcast_to(np.asarray(diameter, np.float64), (2,))
    t = (float(taper[0]), float(taper[1]))
    if max(t) != 1.0 or min(t) <= 0.0:
        raise ValueError(f"cylinder: taper must lie in (0, 1] with max 1, found {t}")
    return Part(
        CYLINDER,
        tuple(map(float, centre)),
        (float(d[0]), float(d[1]), float(height)),
        material,
        float(yaw),
        t,
    )


def transform_parts(parts: Sequence[Part], position, yaw: float) -> list[Part]:
    """Rotates parts by ``yaw`` about +z through the origin, then translates by ``position``
    ((2,) or (3,) metres). Returns new parts (their yaws add)."""
    pos = np.zeros(3)
    pos[: len(position)] = position
    c, s = np.cos(yaw), np.sin(yaw)
    out = []
    for p in parts:
        x, y, z = p.centre
        centre = (c * x - s * y + pos[0], s * x + c * y + pos[1], z + pos[2])
        out.append(p._replace(centre=centre, yaw=p.yaw + yaw))
    return out


def local_extents(parts: Sequence[Part], yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Tight axis-aligned bounds of parts in a frame rotated by ``yaw`` (exact for both kinds).

    Returns (lo (3,), hi (3,)) in metres: the tight box of the union in that frame, e.g. the
    label OBB of an object in its own yaw frame.
    """
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for p in parts:
        rel = p.yaw - yaw
        c, s = np.cos(rel), np.sin(rel)
        cr, sr = np.cos(-yaw), np.sin(-yaw)
        cx = cr * p.centre[0] - sr * p.centre[1]
        cy = sr * p.centre[0] + cr * p.centre[1]
        hw, hl = 0.5 * p.size[0], 0.5 * p.size[1]
        if p.kind == BOX:
            ex = abs(c) * hw + abs(s) * hl
            ey = abs(s) * hw + abs(c) * hl
        else:  # rotated ellipse: support function along the frame axes
            ex = np.hypot(c * hw, s * hl)
            ey = np.hypot(s * hw, c * hl)
        half = np.array([ex, ey, 0.5 * p.size[2]])
        centre = np.array([cx, cy, p.centre[2]])
        lo = np.minimum(lo, centre - half)
        hi = np.maximum(hi, centre + half)
    return lo, hi


@dataclasses.dataclass(frozen=True)
class PartTable:
    """All parts of a room as arrays; P = number of parts. World metres, radians.

    Attributes:
      kind: (P,) int8, BOX or CYLINDER.
      centre: (P, 3) float64 centre of each part's tight local box.
      size: (P, 3) float64 full sizes along local x, y, z.
      yaw: (P,) float64 yaw about +z (CCW).
      taper: (P, 2) float64 bottom/top cross-section scale (boxes: 1, 1).
      colour_a, colour_b: (P, 3) float32 linear RGB.
      pattern: (P,) int8 texture pattern index (see `textures.PATTERNS`).
      pattern_scale: (P,) float64 metres.
      pattern_axis: (P,) int8 local axis.
      seed: (P,) int64 texture seed.
      owner: (P,) int32 labelled object index >= 0, or BACKGROUND / CLUTTER.
    """

    kind: np.ndarray
    centre: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    taper: np.ndarray
    colour_a: np.ndarray
    colour_b: np.ndarray
    pattern: np.ndarray
    pattern_scale: np.ndarray
    pattern_axis: np.ndarray
    seed: np.ndarray
    owner: np.ndarray

    @staticmethod
    def from_parts(parts: Sequence[Part], owners: Sequence[int], seed: int) -> "PartTable":
        """Packs parts with their owner codes; texture seeds derive from ``seed``."""
        if len(parts) != len(owners):
            raise ValueError(f"PartTable: {len(parts)} parts but {len(owners)} owners")
        if not parts:
            raise ValueError("PartTable: no parts")
        m = [p.material for p in parts]
        rng = np.random.default_rng(seed)
        return PartTable(
            kind=np.array([p.kind for p in parts], np.int8),
            centre=np.array([p.centre for p in parts], np.float64),
            size=np.array([p.size for p in parts], np.float64),
            yaw=np.array([p.yaw for p in parts], np.float64),
            taper=np.array([p.taper for p in parts], np.float64),
            colour_a=np.array([x.colour_a for x in m], np.float32),
            colour_b=np.array([x.colour_b for x in m], np.float32),
            pattern=np.array([x.pattern for x in m], np.int8),
            pattern_scale=np.array([x.scale for x in m], np.float64),
            pattern_axis=np.array([x.axis for x in m], np.int8),
            seed=rng.integers(0, 2**31 - 1, len(parts)),
            owner=np.asarray(owners, np.int32),
        )

    def __len__(self) -> int:
        return len(self.kind)

    def world_aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, 3) lower and upper world bounds of every part (exact)."""
        c, s = np.abs(np.cos(self.yaw)), np.abs(np.sin(self.yaw))
        hw, hl = 0.5 * self.size[:, 0], 0.5 * self.size[:, 1]
        box_x, box_y = c * hw + s * hl, s * hw + c * hl
        ell_x, ell_y = np.hypot(c * hw, s * hl), np.hypot(s * hw, c * hl)
        is_box = self.kind == BOX
        half = np.stack(
            [np.where(is_box, box_x, ell_x), np.where(is_box, box_y, ell_y), 0.5 * self.size[:, 2]], axis=1
        )
        return self.centre - half, self.centre + half

    def to_local(self, part_ids: np.ndarray, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> each point's part-local frame (N, 3), for parts ``part_ids`` (N,)."""
        d = points - self.centre[part_ids]
        c, s = np.cos(self.yaw[part_ids]), np.sin(self.yaw[part_ids])
        return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Approximate signed distance (metres) from points (N, 3) to every part: (N, P).

        Exact for boxes; for frusta the radial term uses the ellipse's normalised radius times
        its smaller semi-axis (a lower bound of the true distance outside for circles, which
        is what clearance checks need). Negative inside.
        """
        pts = np.asarray(points, np.float64)[:, None, :]  # (N, 1, 3)
        d = pts - self.centre[None]
        c, s = np.cos(self.yaw)[None], np.sin(self.yaw)[None]
        lx = c * d[..., 0] + s * d[..., 1]
        ly = -s * d[..., 0] + c * d[..., 1]
        lz = d[..., 2]
        half = 0.5 * self.size[None]
        # Box SDF.
        q = np.stack([np.abs(lx), np.abs(ly), np.abs(lz)], -1) - half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        box_sd = outside + np.minimum(q.max(-1), 0.0)
        # Frustum SDF (approximate).
        t = np.clip(lz / np.maximum(self.size[None, :, 2], 1e-9) + 0.5, 0.0, 1.0)
        scale = self.taper[None, :, 0] + (self.taper[None, :, 1] - self.taper[None, :, 0]) * t
        a = np.maximum(half[..., 0] * scale, 1e-9)
        b = np.maximum(half[..., 1] * scale, 1e-9)
        radial = (np.hypot(lx / a, ly / b) - 1.0) * np.minimum(a, b)
        vertical = np.abs(lz) - half[..., 2]
        cyl_sd = np.where(
            (radial > 0) & (vertical > 0), np.hypot(radial, vertical), np.maximum(radial, vertical)
        )
        return np.where(self.kind[None] == BOX, box_sd, cyl_sd)


def _box_mesh() -> tuple[np.ndarray, np.ndarray]:
    """Unit cube [-0.5, 0.5]^3: 8 vertices, 12 outward-wound triangles."""
    v = np.array([[x, y, z] for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], np.float64)
    f = np.array(
        [
            [0, 2, 1], [1, 2, 3],  # bottom (z-)
            [4, 5, 6], [5, 7, 6],  # top (z+)
            [0, 1, 4], [1, 5, 4],  # y-
            [2, 6, 3], [3, 6, 7],  # y+
            [0, 4, 2], [2, 4, 6],  # x-
            [1, 3, 5], [3, 7, 5],  # x+
        ],
        np.int64,
    )
    return v, f


def _cylinder_mesh(sections: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit-diameter, unit-height cylinder template: ring vertices (2S), then 2 cap centres.

    Returns vertices (2S + 2, 3) with x, y, z in [-0.5, 0.5] and faces (4S, 3) wound
    outward. Bottom ring indices [0, S), top ring [S, 2S), then the bottom and top centres.
    """
    phi = 2.0 * np.pi * np.arange(sections) / sections
    ring = 0.5 * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    bottom = np.concatenate([ring, np.full((sections, 1), -0.5)], axis=1)
    top = np.concatenate([ring, np.full((sections, 1), 0.5)], axis=1)
    v = np.concatenate([bottom, top, [[0.0, 0.0, -0.5], [0.0, 0.0, 0.5]]], axis=0)
    i = np.arange(sections)
    j = (i + 1) % sections
    cb, ct = 2 * sections, 2 * sections + 1
    side1 = np.stack([i, j, sections + i], axis=1)
    side2 = np.stack([j, sections + j, sections + i], axis=1)
    cap_b = np.stack([np.full(sections, cb), j, i], axis=1)
    cap_t = np.stack([np.full(sections, ct), sections + i, sections + j], axis=1)
    return v, np.concatenate([side1, side2, cap_b, cap_t], axis=0).astype(np.int64)


_BOX_V, _BOX_F = _box_mesh()
_CYL_V, _CYL_F = _cylinder_mesh(CYLINDER_SECTIONS)


def part_meshes(parts: PartTable) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulates every part in world coordinates.

    Returns:
      vertices (V, 3) float64 metres, faces (F, 3) int64 (outward winding), and
      face_part (F,) int32: the part index of every face.
    """
    verts, faces, face_part = [], [], []
    offset = 0
    for kind, template_v, template_f in ((BOX, _BOX_V, _BOX_F), (CYLINDER, _CYL_V, _CYL_F)):
        ids = np.flatnonzero(parts.kind == kind)
        if len(ids) == 0:
            continue
        local = np.broadcast_to(template_v, (len(ids),) + template_v.shape).copy()  # (K, V0, 3)
        if kind == CYLINDER:
            is_top = local[..., 2] > 0
            scale = np.where(is_top, parts.taper[ids, 1, None], parts.taper[ids, 0, None])
            local[..., :2] *= scale[..., None]
        local = local * parts.size[ids, None, :]
        c, s = np.cos(parts.yaw[ids])[:, None], np.sin(parts.yaw[ids])[:, None]
        world = np.stack(
            [c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1], local[..., 2]], -1
        ) + parts.centre[ids, None, :]
        n0 = template_v.shape[0]
        verts.append(world.reshape(-1, 3))
        f = template_f[None] + (offset + n0 * np.arange(len(ids)))[:, None, None]
        faces.append(f.reshape(-1, 3))
        face_part.append(np.repeat(ids, len(template_f)).astype(np.int32))
        offset += n0 * len(ids)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(face_part)
