"""The room shell (never labelled): floor, four walls, optional ceiling, door, windows, and
in the "varied" shell (`add_structures`) a filled corner that makes the room L-shaped and
free-standing pillars.

Room frame (metres, z up): the interior is ``[-Lx/2, Lx/2] x [-Ly/2, Ly/2] x [0, H]`` with
the floor at z = 0. The room is laid out in this frame; `Room.turned` then turns it by a yaw
about +z to stand in the world (the grid's frame) at an angle, as a real room stands in a NeRF's
arbitrary frame. ``Room.yaw`` is that turn (0: the room frame is the world frame). Walls are
solid slabs of thickness `WALL_THICKNESS` outside the interior, so the grid (which spans the
interior grown by `GRID_MARGIN`) sees them as thin solid layers, like the walls of a
reconstructed room.

Walls are numbered counter-clockwise starting with the south wall (y = -Ly/2): 0 south,
1 east (x = +Lx/2), 2 north, 3 west. An object standing against wall k with its back to the
wall has yaw ``k * pi / 2`` (its local +y, the front, then points along the wall's inward
normal, see `Wall`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from nerfrpn_jax.data.synth.furniture import metal, paint, wood
from nerfrpn_jax.data.synth.primitives import Part, box_from_bounds, cylinder, transform_parts
from nerfrpn_jax.data.synth.textures import CHECKER, NOISE, PLAIN, PLANKS, STRIPES, Material

WALL_THICKNESS = 0.15  # metres, also the floor and ceiling slab thickness
GRID_MARGIN = 0.15  # metres added around the interior on every side for the grid box
BASEBOARD_DEPTH = 0.012  # metres; furniture against a wall keeps at least this gap
SHELLS = ("box", "varied")  # `SynthConfig.shell`: four plain walls, or `add_structures`


@dataclasses.dataclass(frozen=True)
class Wall:
    """One wall, as the interior side seen from the room.

    Attributes:
      index: 0 south, 1 east, 2 north, 3 west.
      origin: (2,) room-frame xy of the wall's midpoint on the interior face.
      tangent: (2,) unit vector along the wall (the local x of an object backed onto it).
      normal: (2,) unit inward normal (an object's front direction).
      length: interior length along the wall, metres.
    """

    index: int
    origin: np.ndarray
    tangent: np.ndarray
    normal: np.ndarray
    length: float

    @property
    def yaw(self) -> float:
        """Yaw of an object whose back is against this wall."""
        return self.index * np.pi / 2


@dataclasses.dataclass(frozen=True)
class KeepOut:
    """A room-frame axis-aligned box no labelled object may enter (doorways, windows).

    ``lo``, ``hi``: (3,) metres. An object conflicts if its footprint overlaps the box's
    footprint and its top is above ``lo[2]``.
    """

    lo: np.ndarray
    hi: np.ndarray


@dataclasses.dataclass(frozen=True)
class Room:
    """A room shell.

    Attributes:
      size: (3,) interior (Lx, Ly, H) in metres.
      has_ceiling: whether the ceiling slab exists.
      parts: background parts in world metres.
      keepouts: regions furniture must avoid (in front of doors, on windows), room frame.
      light_position: (3,) world position of the main (ceiling) light, metres.
      openings: doors and windows as (wall index, s0, s1, z0, z1): the interval [s0, s1] of
        the wall coordinate (metres along `Wall.tangent` from its origin) and the heights
        they occupy, so wall decorations and baseboards can avoid them.
      yaw: radians CCW about +z from the room frame to the world (`turned`).
      structures: the room-frame bounds (lo, hi), each (3,) metres, of the solid structures
        `add_structures` put in the interior (a round pillar's are its square hull).

    The layout helpers (`walls`, ``keepouts``, ``openings``, `interior_min` / `interior_max`)
    are in the room frame; ``parts``, ``light_position``, `grid_min` / `grid_max` are world.
    """

    size: np.ndarray
    has_ceiling: bool
    parts: list[Part]
    keepouts: list[KeepOut]
    light_position: np.ndarray
    openings: list[tuple[int, float, float, float, float]]
    yaw: float = 0.0
    structures: tuple[tuple[np.ndarray, np.ndarray], ...] = ()

    @property
    def interior_min(self) -> np.ndarray:
        """(3,) lower corner of the interior, room frame, metres."""
        return np.array([-0.5 * self.size[0], -0.5 * self.size[1], 0.0])

    @property
    def interior_max(self) -> np.ndarray:
        return np.array([0.5 * self.size[0], 0.5 * self.size[1], self.size[2]])

    def to_world(self, points) -> np.ndarray:
        """(..., 3) room-frame points -> world metres."""
        return _turn(points, self.yaw)

    def to_room(self, points) -> np.ndarray:
        """(..., 3) world points -> room frame metres."""
        return _turn(points, -self.yaw)

    def inside(self, points, margin_lo=0.0, margin_hi=0.0) -> np.ndarray:
        """(...) bool: world points strictly inside the interior shrunk by ``margin_lo`` at its
        lower faces and ``margin_hi`` at its upper ones (metres, scalars or (3,)), and outside
        every structure's bounds grown by the same margins."""
        q = self.to_room(points)
        m_lo, m_hi = np.asarray(margin_lo, np.float64), np.asarray(margin_hi, np.float64)
        keep = ((q > self.interior_min + m_lo) & (q < self.interior_max - m_hi)).all(axis=-1)
        for lo, hi in self.structures:
            keep &= ~((q > lo - m_hi) & (q < hi + m_lo)).all(axis=-1)
        return keep

    @property
    def grid_min(self) -> np.ndarray:
        """World lower corner (metres) of the box the oracle grid must cover: the axis-aligned
        hull of the interior grown by `GRID_MARGIN`, turned by ``yaw``."""
        return self._grid_corners().min(axis=0)

    @property
    def grid_max(self) -> np.ndarray:
        return self._grid_corners().max(axis=0)

    def _grid_corners(self) -> np.ndarray:
        lo, hi = self.interior_min - GRID_MARGIN, self.interior_max + GRID_MARGIN
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        return self.to_world(corners)

    def turned(self, yaw: float) -> "Room":
        """This room (yaw 0) turned by ``yaw`` radians about +z through the interior's centre
        axis: parts and light move, the room-frame helpers stay."""
        if self.yaw != 0.0:
            raise ValueError(f"Room.turned: the room is already turned (yaw {self.yaw})")
        return dataclasses.replace(
            self, parts=transform_parts(self.parts, (0.0, 0.0), yaw),
            light_position=_turn(self.light_position, yaw), yaw=float(yaw))

    def walls(self) -> list[Wall]:
        lx, ly = 0.5 * self.size[0], 0.5 * self.size[1]
        spec = (
            ((0.0, -ly), (1.0, 0.0), (0.0, 1.0), 2 * lx),
            ((lx, 0.0), (0.0, 1.0), (-1.0, 0.0), 2 * ly),
            ((0.0, ly), (-1.0, 0.0), (0.0, -1.0), 2 * lx),
            ((-lx, 0.0), (0.0, -1.0), (1.0, 0.0), 2 * ly),
        )
        return [
            Wall(i, np.array(o), np.array(t), np.array(n), float(L)) for i, (o, t, n, L) in enumerate(spec)
        ]


def _turn(points, yaw: float) -> np.ndarray:
    """(..., 3) points turned by ``yaw`` radians CCW about +z."""
    p = np.asarray(points, np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1], p[..., 2]], axis=-1)


def _wall_box(
    wall: Wall, s0: float, s1: float, z0: float, z1: float, d0: float, d1: float, material: Material
) -> Part:
    """An axis-aligned slab on ``wall``: [s0, s1] along it, [d0, d1] from its face into the room."""
    a = wall.origin + wall.tangent * s0 + wall.normal * d0
    b = wall.origin + wall.tangent * s1 + wall.normal * d1
    lo = np.minimum(a, b)
    hi = np.maximum(a, b)
    return box_from_bounds((lo[0], lo[1], z0), (hi[0], hi[1], z1), material)


def _floor_material(rng: np.random.Generator) -> Material:
    kind = rng.choice(["planks", "tiles", "carpet"], p=[0.55, 0.3, 0.15])
    if kind == "planks":
        w = wood(rng)
        return Material(w.colour_a, w.colour_b, PLANKS, float(rng.uniform(0.12, 0.22)))
    if kind == "tiles":
        base = np.array([0.85, 0.83, 0.78]) * rng.uniform(0.5, 1.05)
        other = np.clip(base * rng.uniform(0.8, 0.95), 0, 1)
        return Material(tuple(np.clip(base, 0, 1)), tuple(other), CHECKER, float(rng.uniform(0.3, 0.6)))
    base = np.clip(np.array([0.55, 0.52, 0.48]) * rng.uniform(0.6, 1.3) + rng.uniform(-0.08, 0.08, 3), 0, 1)
    return Material(tuple(base), tuple(base * 0.8), NOISE, 0.03)


def _wall_material(rng: np.random.Generator) -> Material:
    base = np.array([0.93, 0.92, 0.88])
    if rng.random() < 0.45:
        tint = np.array(
            [[0.9, 0.95, 1.0], [1.0, 0.95, 0.85], [0.88, 0.97, 0.88], [1.0, 0.9, 0.88]]
        )[rng.integers(4)]
        base = base * tint * rng.uniform(0.85, 1.0)
    if rng.random() < 0.25:  # wallpaper
        return Material(
            tuple(base), tuple(base * rng.uniform(0.82, 0.92)), STRIPES, float(rng.uniform(0.08, 0.2)), 0
        )
    return Material(tuple(base), tuple(base), PLAIN, 0.5)


def make_room(rng: np.random.Generator, size=None, has_ceiling: bool | None = None) -> Room:
    """Draws a room shell.

    Args:
      rng: the random stream.
      size: optional (Lx, Ly, H) interior metres; default draws x, y in [3, 8] and H in [2.5, 3.2].
      has_ceiling: default True with probability 0.7.
    """
    if size is None:
        size = (rng.uniform(3.0, 8.0), rng.uniform(3.0, 8.0), rng.uniform(2.5, 3.2))
    size = np.asarray(size, np.float64)
    if size.shape != (3,) or (size[:2] < 2.0).any() or size[2] < 2.3:
        raise ValueError(f"make_room: size must be (Lx, Ly, H) with Lx, Ly >= 2 and H >= 2.3 m, found {size}")
    if has_ceiling is None:
        has_ceiling = bool(rng.random() < 0.7)
    lx, ly, h = 0.5 * size[0], 0.5 * size[1], size[2]
    t = WALL_THICKNESS
    floor_mat, wall_mat = _floor_material(rng), _wall_material(rng)
    parts = [box_from_bounds((-lx - t, -ly - t, -t), (lx + t, ly + t, 0.0), floor_mat)]
    parts += [
        box_from_bounds((-lx - t, -ly - t, 0.0), (lx + t, -ly, h), wall_mat),
        box_from_bounds((-lx - t, ly, 0.0), (lx + t, ly + t, h), wall_mat),
        box_from_bounds((lx, -ly, 0.0), (lx + t, ly, h), wall_mat),
        box_from_bounds((-lx - t, -ly, 0.0), (-lx, ly, h), wall_mat),
    ]
    ceiling_mat = Material((0.95, 0.95, 0.94), (0.95, 0.95, 0.94), PLAIN, 0.8)
    if has_ceiling:
        parts.append(box_from_bounds((-lx - t, -ly - t, h), (lx + t, ly + t, h + t), ceiling_mat))
    room = Room(size, has_ceiling, [], [], np.zeros(3), [])
    walls = room.walls()
    keepouts: list[KeepOut] = []
    openings: list[tuple[int, float, float, float, float]] = []

    # Door: a panel 3 cm proud of the wall with a frame and a handle; 0.9 m kept clear in front.
    wall = walls[int(rng.integers(4))]
    door_w, door_h = float(rng.uniform(0.8, 0.95)), float(rng.uniform(2.0, min(2.15, h - 0.2)))
    s_mid = float(
        rng.uniform(
            -0.5 * wall.length + 0.2 + 0.5 * door_w + 0.07, 0.5 * wall.length - 0.2 - 0.5 * door_w - 0.07
        ),
    )
    s0, s1 = s_mid - 0.5 * door_w, s_mid + 0.5 * door_w
    door_mat = wood(rng, 2) if rng.random() < 0.6 else paint(rng)
    frame_mat = Material((0.9, 0.9, 0.88), (0.9, 0.9, 0.88), PLAIN, 0.3) if rng.random() < 0.6 else door_mat
    parts.append(_wall_box(wall, s0, s1, 0.0, door_h, 0.0, 0.03, door_mat))
    parts.append(_wall_box(wall, s0 - 0.07, s0, 0.0, door_h + 0.07, 0.0, 0.04, frame_mat))
    parts.append(_wall_box(wall, s1, s1 + 0.07, 0.0, door_h + 0.07, 0.0, 0.04, frame_mat))
    parts.append(_wall_box(wall, s0, s1, door_h, door_h + 0.07, 0.0, 0.04, frame_mat))
    hs = s1 - 0.08 if rng.random() < 0.5 else s0 + 0.08
    parts.append(_wall_box(wall, hs - 0.06, hs + 0.06, 0.98, 1.0, 0.03, 0.08, metal(rng)))
    a = wall.origin + wall.tangent * (s0 - 0.15)
    b = wall.origin + wall.tangent * (s1 + 0.15) + wall.normal * 0.9
    keepouts.append(KeepOut(np.array([*np.minimum(a, b), 0.0]), np.array([*np.maximum(a, b), h])))
    openings.append((wall.index, s0 - 0.07, s1 + 0.07, 0.0, door_h + 0.07))

    # Windows: a bright glass panel with a frame and a sill.
    glass = Material((0.78, 0.86, 0.95), (0.9, 0.94, 0.98), NOISE, 0.4)
    for _ in range(int(rng.integers(0, 3))):
        wall = walls[int(rng.integers(4))]
        win_w = float(rng.uniform(0.8, min(1.8, wall.length - 0.8)))
        sill = float(rng.uniform(0.8, 1.0))
        top = min(sill + float(rng.uniform(1.0, 1.5)), h - 0.2)
        s_mid = float(
            rng.uniform(-0.5 * wall.length + 0.3 + 0.5 * win_w, 0.5 * wall.length - 0.3 - 0.5 * win_w)
        )
        s0, s1 = s_mid - 0.5 * win_w, s_mid + 0.5 * win_w
        if any(o[0] == wall.index and s0 - 0.15 < o[2] and o[1] < s1 + 0.15 for o in openings):
            continue
        white = Material((0.92, 0.92, 0.9), (0.92, 0.92, 0.9), PLAIN, 0.3)
        frame = white if rng.random() < 0.7 else wood(rng)
        parts.append(_wall_box(wall, s0, s1, sill, top, 0.0, 0.01, glass))
        parts.append(_wall_box(wall, s0 - 0.05, s0, sill, top, 0.0, 0.03, frame))
        parts.append(_wall_box(wall, s1, s1 + 0.05, sill, top, 0.0, 0.03, frame))
        parts.append(_wall_box(wall, s0 - 0.05, s1 + 0.05, top, top + 0.05, 0.0, 0.03, frame))
        parts.append(_wall_box(wall, s0 - 0.08, s1 + 0.08, sill - 0.04, sill, 0.0, 0.06, frame))
        parts.append(
            _wall_box(wall, s0, s1, 0.5 * (sill + top) - 0.02, 0.5 * (sill + top) + 0.02, 0.01, 0.03, frame)
        )
        a = wall.origin + wall.tangent * (s0 - 0.1)
        b = wall.origin + wall.tangent * (s1 + 0.1) + wall.normal * 0.1
        keepouts.append(
            KeepOut(np.array([*np.minimum(a, b), sill - 0.04]), np.array([*np.maximum(a, b), top + 0.05]))
        )
        openings.append((wall.index, s0 - 0.08, s1 + 0.08, sill - 0.04, top + 0.05))

    # Baseboards, interrupted by the door; east/west ones stop short of the corners.
    if rng.random() < 0.7:
        bb_mat = Material((0.9, 0.9, 0.88), (0.9, 0.9, 0.88), PLAIN, 0.3) if rng.random() < 0.6 else wood(rng)
        for wall in walls:
            inset = BASEBOARD_DEPTH if wall.index % 2 else 0.0
            lo, hi = -0.5 * wall.length + inset, 0.5 * wall.length - inset
            cuts = sorted((o[1], o[2]) for o in openings if o[0] == wall.index and o[3] < 0.1)
            start = lo
            for c0, c1 in cuts + [(hi, hi)]:
                if c0 - start > 0.05:
                    parts.append(_wall_box(wall, start, min(c0, hi), 0.0, 0.08, 0.0, BASEBOARD_DEPTH, bb_mat))
                start = max(start, c1)

    # Ceiling light fixture and the main light at the room centre, slightly offset.
    light = np.array([rng.uniform(-0.2, 0.2) * lx, rng.uniform(-0.2, 0.2) * ly, h - 0.25])
    if has_ceiling:
        lamp = Material((1.0, 0.98, 0.92), (1.0, 0.98, 0.92), PLAIN, 0.3)
        parts.append(cylinder((light[0], light[1], h - 0.03), float(rng.uniform(0.3, 0.5)), 0.06, lamp))
    return Room(size, has_ceiling, parts, keepouts, light, openings)


def add_structures(room: Room, rng: np.random.Generator) -> Room:
    """The "varied" shell: unlabelled structure that a box room lacks, in the room frame.

    * With probability 0.6 a filled corner: a solid block from floor to ceiling over the
      corner's [0.2, 0.38] x [0.2, 0.38] of the interior's sides, so the free floor is
      L-shaped: the first corner, in random order, whose walls hold no door or window within
      the block (none if there is no such corner; the centre, where the light hangs, stays free).
    * 0-2 pillars from floor to ceiling (square 0.25-0.5 m or round 0.25-0.45 m across),
      at least 0.3 m off the walls, clear of doorways and the block, not under the light.

    Each structure gets the walls' material and a `KeepOut` over it grown by 0.05 m, so no
    labelled object overlaps it; cameras keep clear of it like of any part. Draws from
    ``rng`` only (the caller's own stream, so box rooms of a seed are unchanged).
    """
    if room.yaw != 0.0:
        raise ValueError("add_structures: expects a room that is not turned yet")
    lx, ly, h = 0.5 * room.size[0], 0.5 * room.size[1], room.size[2]
    material = room.parts[1].material  # the south wall's
    parts, keepouts, structures = list(room.parts), list(room.keepouts), []
    top = h + (WALL_THICKNESS if room.has_ceiling else 0.0)

    def add(part: Part, lo, hi) -> None:
        parts.append(part)
        structures.append((lo, hi))
        keepouts.append(KeepOut(np.array([lo[0] - 0.05, lo[1] - 0.05, 0.0]),
                                np.array([hi[0] + 0.05, hi[1] + 0.05, h])))

    def blocked(lo, hi, margin: float) -> bool:
        return any(np.all(lo[:2] - margin < k.hi[:2]) and np.all(k.lo[:2] < hi[:2] + margin) for k in keepouts)

    if rng.random() < 0.6:
        fx, fy = rng.uniform(0.2, 0.38, 2)
        for c in rng.permutation(4):  # the first corner whose walls are free there
            sx, sy = (1 if c & 1 else -1), (1 if c & 2 else -1)
            x0, x1 = sorted((sx * lx, sx * lx * (1 - 2 * fx)))
            y0, y1 = sorted((sy * ly, sy * ly * (1 - 2 * fy)))
            lo, hi = np.array([x0, y0, 0.0]), np.array([x1, y1, top])
            if not blocked(lo, hi, 0.0):  # doors and windows have keep-outs on their walls
                add(box_from_bounds(lo, hi, material), lo, hi)
                break
    for _ in range(int(rng.choice(3, p=[0.4, 0.4, 0.2]))):
        round_pillar = rng.random() < 0.4
        half = 0.5 * float(rng.uniform(0.25, 0.45) if round_pillar else rng.uniform(0.25, 0.5))
        for _ in range(20):
            c = rng.uniform([-lx + 0.3 + half, -ly + 0.3 + half], [lx - 0.3 - half, ly - 0.3 - half])
            lo, hi = np.array([c[0] - half, c[1] - half, 0.0]), np.array([c[0] + half, c[1] + half, top])
            if not blocked(lo, hi, 0.3) and np.hypot(*(c - room.light_position[:2])) > half + 0.6:
                part = (cylinder((c[0], c[1], 0.5 * top), 2 * half, top, material) if round_pillar
                        else box_from_bounds(lo, hi, material))
                add(part, lo, hi)
                break
    return dataclasses.replace(room, parts=parts, keepouts=keepouts, structures=tuple(structures))
