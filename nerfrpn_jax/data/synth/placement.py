"""Furniture placement by rejection sampling: `PlacedObject` and the `Layout` sampler.

Every labelled object stands on the floor (z = 0) and its footprint (the BEV rectangle of
its label box, `collision.Footprint`) must

* lie inside the room, at least `room.BASEBOARD_DEPTH` from every wall,
* stay out of the door's clearance and, if it is taller than a window's sill, off the window,
* not overlap any other object's footprint. Touching is allowed and deliberately produced
  (nightstands flush against beds, chairs pushed against tables, bookcases side by side,
  anything backed onto a wall), because those are the hard cases for a detector.

`Layout` holds the placement state of one room and its strategies (against a wall, free,
in a corner, beside an anchor). The room recipes that call them are `recipes`, the
clutter around the objects `clutter`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from nerfrpn_jax.data.synth import furniture as fur
from nerfrpn_jax.data.synth.collision import (
    Footprint,
    footprints_overlap,
    keepout_footprint,
    rotate_xy,
)
from nerfrpn_jax.data.synth.primitives import Part, local_extents, transform_parts
from nerfrpn_jax.data.synth.room import BASEBOARD_DEPTH, Room

MIN_OBJECTS, MAX_OBJECTS = 4, 20


@dataclasses.dataclass
class PlacedObject:
    """A labelled object placed in the room.

    Attributes:
      furniture: the object in its own frame (footprint centred on the origin).
      position: (2,) xy (metres) of the object's origin: room frame in the layout, world once
        `turned` with its room.
      yaw: radians about +z.
      wall: index of the wall it is backed onto, or -1.
      axes_yaw: yaw (radians) of the world's axes in the frame it is placed in: 0, or minus the
        turn of a room laid out in its own frame and then turned (`room.Room.turned`).
    """

    furniture: fur.Furniture
    position: np.ndarray
    yaw: float
    wall: int = -1
    axes_yaw: float = 0.0

    @property
    def category(self) -> str:
        return self.furniture.category

    @property
    def box_yaw(self) -> float:
        """Yaw (radians) of the object's label box: its own, or the world axes' (``axes_yaw``)
        for a round footprint (`Furniture.round_footprint`), whose square box shows no yaw in
        the grid."""
        return float(self.axes_yaw) if self.furniture.round_footprint else float(self.yaw)

    def turned(self, yaw: float) -> "PlacedObject":
        """The object turned with its room by ``yaw`` radians about +z through the origin."""
        return dataclasses.replace(self, position=rotate_xy(self.position, yaw), yaw=self.yaw + yaw,
                                   axes_yaw=self.axes_yaw + yaw)

    def box_extents(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) (3,) tight bounds of the parts, metres, in the label box's frame about the
        object's origin (`box_yaw`)."""
        return local_extents(self.furniture.parts, self.box_yaw - self.yaw)

    @property
    def half_extents(self) -> np.ndarray:
        """(3,) half sizes (w/2, l/2) and full height, metres, in the label box's frame."""
        lo, hi = self.box_extents()
        return np.array([0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1]), hi[2]])

    @property
    def footprint(self) -> Footprint:
        lo, hi = self.box_extents()
        centre = self.position + rotate_xy(0.5 * (lo[:2] + hi[:2]), self.box_yaw)
        return Footprint(float(centre[0]), float(centre[1]), float(0.5 * (hi[0] - lo[0])),
                         float(0.5 * (hi[1] - lo[1])), self.box_yaw)

    def to_world(self, local_xy) -> np.ndarray:
        return rotate_xy(local_xy, self.yaw) + self.position

    def world_parts(self) -> list[Part]:
        return transform_parts(self.furniture.parts, self.position, self.yaw)


class Layout:
    """Mutable placement state of one room: labelled objects, clutter parts."""

    def __init__(self, room: Room, rng: np.random.Generator, max_objects: int = MAX_OBJECTS,
                 axes_yaw: float = 0.0, free_yaw: bool = False, scatter: bool = False):
        self.room = room
        self.rng = rng
        self.axes_yaw = float(axes_yaw)  # `PlacedObject.axes_yaw` of every object placed
        self.free_yaw = bool(free_yaw or scatter)  # `free` ignores its aligned_p: every yaw uniform
        self.scatter = bool(scatter)  # `against_wall` stands the object freely instead
        self.max_objects = max_objects
        self.objects: list[PlacedObject] = []
        self.clutter: list[Part] = []
        self.walls = room.walls()
        half = 0.5 * room.size[:2] - BASEBOARD_DEPTH
        self._lo, self._hi = -half, half

    @property
    def full(self) -> bool:
        return len(self.objects) >= self.max_objects

    # -- tests

    def fits(self, obj: PlacedObject) -> bool:
        if self.full:
            return False
        fp = obj.footprint
        corners = fp.corners()
        if (corners < self._lo - 1e-7).any() or (corners > self._hi + 1e-7).any():
            return False
        height = obj.half_extents[2]
        for k in self.room.keepouts:
            if height > k.lo[2] and footprints_overlap(fp, keepout_footprint(k)):
                return False
        return not any(footprints_overlap(fp, o.footprint) for o in self.objects)

    def add(self, obj: PlacedObject | None) -> PlacedObject | None:
        if obj is not None and self.fits(obj):
            self.objects.append(obj)
            return obj
        return None

    # -- strategies (each returns the placed object or None)

    def against_wall(self, furniture: fur.Furniture, wall: int | None = None, tries: int = 40,
                     tilt_p: float = 0.25) -> PlacedObject | None:
        """Backs the object onto a wall (its front faces the room), anywhere along it; in a
        scattering layout (``scatter``) stands it freely at a uniform yaw instead (`free`)."""
        if self.scatter:
            return self.free(furniture, tries=tries)
        lengths = np.array([w.length for w in self.walls])
        hw, hl = half_xy(furniture)
        for _ in range(tries):
            w = self.walls[wall if wall is not None else int(self.rng.choice(4, p=lengths / lengths.sum()))]
            tilt = float(self.rng.uniform(-0.05, 0.05)) if self.rng.random() < tilt_p else 0.0
            along = hw * abs(np.cos(tilt)) + hl * abs(np.sin(tilt))
            depth = hw * abs(np.sin(tilt)) + hl * abs(np.cos(tilt))
            if 2 * along > w.length - 2 * BASEBOARD_DEPTH:
                continue
            s = self.rng.uniform(
                -0.5 * w.length + along + BASEBOARD_DEPTH, 0.5 * w.length - along - BASEBOARD_DEPTH
            )
            gap = BASEBOARD_DEPTH + (0.0 if self.rng.random() < 0.4 else self.rng.uniform(0.0, 0.04))
            pos = w.origin + w.tangent * s + w.normal * (depth + gap)
            obj = self.add(PlacedObject(furniture, pos, w.yaw + tilt, w.index, self.axes_yaw))
            if obj is not None:
                return obj
        return None

    def free(self, furniture: fur.Furniture, tries: int = 40, aligned_p: float = 0.5,
             centre_bias: float = 0.0, face_centre: bool = False) -> PlacedObject | None:
        """Stands the object anywhere (optionally pulled towards the room centre), at a yaw
        along the walls with probability ``aligned_p`` (0 when the layout's ``free_yaw``)."""
        hw, hl = half_xy(furniture)
        r = np.hypot(hw, hl)
        for _ in range(tries):
            span = np.maximum(self._hi - r, 1e-3)
            pos = self.rng.uniform(-span, span) * (1.0 - centre_bias)
            if face_centre:
                d = -pos
                yaw = float(np.arctan2(-d[0], d[1])) + float(self.rng.normal(0, 0.15))
            elif not self.free_yaw and self.rng.random() < aligned_p:
                yaw = float(self.rng.integers(4) * np.pi / 2 + self.rng.normal(0.0, 0.03))
            else:
                yaw = float(self.rng.uniform(-np.pi, np.pi))
            obj = self.add(PlacedObject(furniture, pos, yaw, axes_yaw=self.axes_yaw))
            if obj is not None:
                return obj
        return None

    def in_corner(self, furniture: fur.Furniture, tries: int = 12) -> PlacedObject | None:
        """Puts a small object near a room corner, a few centimetres off both walls."""
        hw, hl = half_xy(furniture)
        r = max(hw, hl)
        for _ in range(tries):
            sx, sy = self.rng.choice([-1, 1], 2)
            gap = self.rng.uniform(0.0, 0.15, 2)
            pos = np.array([sx * (self._hi[0] - r - gap[0]), sy * (self._hi[1] - r - gap[1])])
            if self.rng.random() < 0.5:
                yaw = float(np.arctan2(pos[0], -pos[1]))  # facing the room centre
            else:
                yaw = float(self.rng.uniform(-np.pi, np.pi))
            obj = self.add(PlacedObject(furniture, pos, yaw, axes_yaw=self.axes_yaw))
            if obj is not None:
                return obj
        return None

    def beside(
        self, anchor: PlacedObject, furniture: fur.Furniture, offset_local, rel_yaw: float = 0.0
    ) -> PlacedObject | None:
        """Places the object at ``offset_local`` (metres, anchor frame) with yaw anchor + rel_yaw."""
        pos = anchor.to_world(offset_local)
        return self.add(
            PlacedObject(furniture, pos, anchor.yaw + rel_yaw, anchor.wall if rel_yaw == 0 else -1,
                         self.axes_yaw)
        )


def half_xy(furniture: fur.Furniture) -> tuple[float, float]:
    """Half sizes (w/2, l/2) of the object's footprint in its own frame, metres."""
    lo, hi = local_extents(furniture.parts)
    return 0.5 * float(hi[0] - lo[0]), 0.5 * float(hi[1] - lo[1])


def reach(furniture: fur.Furniture, tilt: float) -> float:
    """Half extent along its own local y of an object turned by ``tilt`` radians: how far
    it reaches towards a neighbour it faces (or backs onto)."""
    hw, hl = half_xy(furniture)
    return hl * abs(np.cos(tilt)) + hw * abs(np.sin(tilt))
