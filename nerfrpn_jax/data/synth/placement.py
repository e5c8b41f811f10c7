"""Furniture layout: where each labelled object stands, and the clutter around it.

Objects are placed one group at a time (a bed with its nightstands, a table with its chairs,
a sofa with a coffee table, armchairs and a lamp, a desk with a chair, a run of bookcases, ...)
by rejection sampling. Every labelled object stands on the floor (z = 0) and its footprint
(the BEV rectangle of its label box) must

* lie inside the room, at least `room.BASEBOARD_DEPTH` from every wall,
* stay out of the door's clearance and, if it is taller than a window's sill, off the window,
* not overlap any other object's footprint. Touching is allowed and deliberately produced
  (nightstands flush against beds, chairs pushed against tables, bookcases side by side,
  anything backed onto a wall), because those are the hard cases for a detector.

Since objects stand on the floor, disjoint footprints mean disjoint solids. Yaws are either
aligned with the walls (possibly with a small tilt) or free, depending on the group.

The footprint tests below are the placement's own collision checks (hot inner loop, plain
float arithmetic); labels are computed from the parts by `primitives.local_extents`.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import numpy as np

from nerfrpn_jax.data.synth import furniture as fur
from nerfrpn_jax.data.synth.primitives import Part, box, local_extents, transform_parts
from nerfrpn_jax.data.synth.room import BASEBOARD_DEPTH, KeepOut, Room
from nerfrpn_jax.data.synth.textures import NOISE, PLAIN, STRIPES, Material

MIN_OBJECTS, MAX_OBJECTS = 4, 20


class Footprint(NamedTuple):
    """A BEV rectangle in world metres: centre (cx, cy), half sizes along its own axes, yaw."""

    cx: float
    cy: float
    hw: float
    hl: float
    yaw: float

    def corners(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        local = np.array([[-self.hw, -self.hl], [self.hw, -self.hl], [self.hw, self.hl], [-self.hw, self.hl]])
        return local @ np.array([[c, s], [-s, c]]) + np.array([self.cx, self.cy])


def footprints_overlap(a: Footprint, b: Footprint, tol: float = 1e-9) -> bool:
    """True if the interiors of two rectangles intersect (separating-axis test; touching is not overlap)."""
    d = np.array([b.cx - a.cx, b.cy - a.cy])
    for yaw in (a.yaw, b.yaw):
        for axis in (np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])):
            ra = a.hw * abs(np.cos(a.yaw) * axis[0] + np.sin(a.yaw) * axis[1]) + a.hl * abs(
                -np.sin(a.yaw) * axis[0] + np.cos(a.yaw) * axis[1]
            )
            rb = b.hw * abs(np.cos(b.yaw) * axis[0] + np.sin(b.yaw) * axis[1]) + b.hl * abs(
                -np.sin(b.yaw) * axis[0] + np.cos(b.yaw) * axis[1]
            )
            if abs(d @ axis) >= ra + rb - tol:
                return False
    return True


def _rotate(v, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


@dataclasses.dataclass
class PlacedObject:
    """A labelled object placed in the room.

    Attributes:
      furniture: the object in its own frame (footprint centred on the origin).
      position: (2,) world xy (metres) of the object's origin.
      yaw: radians about +z.
      wall: index of the wall it is backed onto, or -1.
    """

    furniture: fur.Furniture
    position: np.ndarray
    yaw: float
    wall: int = -1

    @property
    def category(self) -> str:
        return self.furniture.category

    @property
    def half_extents(self) -> np.ndarray:
        """(3,) half sizes (w/2, l/2) and full height, metres, in the object frame."""
        lo, hi = local_extents(self.furniture.parts)
        return np.array([0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1]), hi[2]])

    @property
    def footprint(self) -> Footprint:
        hw, hl, _ = self.half_extents
        return Footprint(
            float(self.position[0]), float(self.position[1]), float(hw), float(hl), float(self.yaw)
        )

    def to_world(self, local_xy) -> np.ndarray:
        return _rotate(local_xy, self.yaw) + self.position

    def world_parts(self) -> list[Part]:
        return transform_parts(self.furniture.parts, self.position, self.yaw)


class Layout:
    """Mutable placement state of one room: labelled objects, clutter parts."""

    def __init__(self, room: Room, rng: np.random.Generator, max_objects: int = MAX_OBJECTS):
        self.room = room
        self.rng = rng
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
            if height > k.lo[2] and footprints_overlap(fp, _keepout_footprint(k)):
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
        """Backs the object onto a wall (its front faces the room), anywhere along it."""
        lengths = np.array([w.length for w in self.walls])
        hw, hl = _half_xy(furniture)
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
            obj = self.add(PlacedObject(furniture, pos, w.yaw + tilt, w.index))
            if obj is not None:
                return obj
        return None

    def free(self, furniture: fur.Furniture, tries: int = 40, aligned_p: float = 0.5,
             centre_bias: float = 0.0, face_centre: bool = False) -> PlacedObject | None:
        """Stands the object anywhere (optionally pulled towards the room centre)."""
        hw, hl = _half_xy(furniture)
        r = np.hypot(hw, hl)
        for _ in range(tries):
            span = np.maximum(self._hi - r, 1e-3)
            pos = self.rng.uniform(-span, span) * (1.0 - centre_bias)
            if face_centre:
                d = -pos
                yaw = float(np.arctan2(-d[0], d[1])) + float(self.rng.normal(0, 0.15))
            elif self.rng.random() < aligned_p:
                yaw = float(self.rng.integers(4) * np.pi / 2 + self.rng.normal(0.0, 0.03))
            else:
                yaw = float(self.rng.uniform(-np.pi, np.pi))
            obj = self.add(PlacedObject(furniture, pos, yaw))
            if obj is not None:
                return obj
        return None

    def in_corner(self, furniture: fur.Furniture, tries: int = 12) -> PlacedObject | None:
        """Puts a small object near a room corner, a few centimetres off both walls."""
        hw, hl = _half_xy(furniture)
        r = max(hw, hl)
        for _ in range(tries):
            sx, sy = self.rng.choice([-1, 1], 2)
            gap = self.rng.uniform(0.0, 0.15, 2)
            pos = np.array([sx * (self._hi[0] - r - gap[0]), sy * (self._hi[1] - r - gap[1])])
            if self.rng.random() < 0.5:
                yaw = float(np.arctan2(pos[0], -pos[1]))  # facing the room centre
            else:
                yaw = float(self.rng.uniform(-np.pi, np.pi))
            obj = self.add(PlacedObject(furniture, pos, yaw))
            if obj is not None:
                return obj
        return None

    def beside(
        self, anchor: PlacedObject, furniture: fur.Furniture, offset_local, rel_yaw: float = 0.0
    ) -> PlacedObject | None:
        """Places the object at ``offset_local`` (metres, anchor frame) with yaw anchor + rel_yaw."""
        pos = anchor.to_world(offset_local)
        return self.add(
            PlacedObject(furniture, pos, anchor.yaw + rel_yaw, anchor.wall if rel_yaw == 0 else -1)
        )


def _half_xy(furniture: fur.Furniture) -> tuple[float, float]:
    lo, hi = local_extents(furniture.parts)
    return 0.5 * float(hi[0] - lo[0]), 0.5 * float(hi[1] - lo[1])


def _reach(furniture: fur.Furniture, tilt: float) -> float:
    """Half extent along its own local y of an object turned by ``tilt`` radians: how far
    it reaches towards a neighbour it faces (or backs onto)."""
    hw, hl = _half_xy(furniture)
    return hl * abs(np.cos(tilt)) + hw * abs(np.sin(tilt))


def _keepout_footprint(k: KeepOut) -> Footprint:
    c = 0.5 * (k.lo + k.hi)
    h = 0.5 * (k.hi - k.lo)
    return Footprint(float(c[0]), float(c[1]), float(h[0]), float(h[1]), 0.0)


# ----------------------------------------------------------------------------- groups


def _touch_gap(rng: np.random.Generator) -> float:
    """Gap between neighbours: exactly touching 40 % of the time, else up to 3 cm."""
    return 0.0 if rng.random() < 0.4 else float(rng.uniform(0.0, 0.03))


def bed_group(lay: Layout) -> None:
    rng = lay.rng
    walls = sorted(range(4), key=lambda i: -lay.walls[i].length + rng.uniform(0, 1.5))
    bed = None
    for w in walls[:2]:
        bed = lay.against_wall(fur.build("bed", rng), wall=w, tries=25)
        if bed:
            break
    if bed is None:
        return
    bhw, bhl = _half_xy(bed.furniture)
    sides = [-1, 1] if rng.random() < 0.6 else [int(rng.choice([-1, 1]))]
    for side in sides:
        ns = fur.build("nightstand", rng)
        hw, hl = _half_xy(ns)
        lay.beside(bed, ns, (side * (bhw + _touch_gap(rng) + hw), -bhl + hl))


def dining_group(lay: Layout) -> None:
    rng = lay.rng
    table = lay.free(fur.build("dining_table", rng), aligned_p=0.6, centre_bias=0.5)
    if table is None:
        return
    thw, thl = _half_xy(table.furniture)
    round_top = table.furniture.parts[0].kind == 1
    chair_proto = [fur.build("chair", rng)]
    same = rng.random() < 0.8  # a matching set
    slots = []
    if round_top:
        # Chairs face the middles of the label box's sides (a chair on a diagonal would
        # enter the box around the round top).
        for k in rng.permutation(4)[: int(rng.integers(2, 5))]:
            slots.append((k * np.pi / 2, None))
    else:
        per_side = max(1, int((2 * thw - 0.1) // 0.62))
        xs = (np.arange(per_side) + 0.5) / per_side * 2 * thw - thw
        for side in (-1, 1):
            for x in xs:
                if rng.random() < 0.85:
                    slots.append((None, (x, side)))
        if rng.random() < 0.5:
            for side in (-1, 1):
                slots.append((None, ("end", side)))
    for phi, rect in slots:
        ch = chair_proto[0] if same else fur.build("chair", rng)
        gap = 0.0 if rng.random() < 0.3 else float(rng.uniform(0.0, 0.15))
        jitter = float(rng.normal(0, 0.06))
        chl = _reach(ch, jitter)
        if phi is not None:
            r = thw * abs(np.cos(phi)) + thl * abs(np.sin(phi)) + gap + chl
            lay.beside(table, ch, (r * np.cos(phi), r * np.sin(phi)), phi + np.pi / 2 + jitter)
        elif rect[0] == "end":
            side = rect[1]
            lay.beside(table, ch, (side * (thw + gap + chl), 0.0), side * np.pi / 2 + jitter)
        else:
            x, side = rect
            rel = np.pi if side > 0 else 0.0
            lay.beside(table, ch, (x, side * (thl + gap + chl)), rel + jitter)


def sofa_group(lay: Layout) -> None:
    rng = lay.rng
    walls = sorted(range(4), key=lambda i: -lay.walls[i].length + rng.uniform(0, 2.0))
    sofa = None
    for w in walls[:3]:
        sofa = lay.against_wall(fur.build("sofa", rng), wall=w, tries=20)
        if sofa:
            break
    if sofa is None:
        sofa = lay.free(fur.build("sofa", rng), centre_bias=0.3, face_centre=False, aligned_p=0.8)
        if sofa is None:
            return
    shw, shl = _half_xy(sofa.furniture)
    table = None
    if rng.random() < 0.85:
        ct = fur.build("coffee_table", rng)
        chw, chl = _half_xy(ct)
        tilt = float(rng.normal(0, 0.03))
        y = shl + float(rng.uniform(0.3, 0.55)) + _reach(ct, tilt)
        table = lay.beside(sofa, ct, (float(rng.uniform(-0.1, 0.1)), y), tilt)
        if table is not None and rng.random() < 0.6:
            rug_size = (2 * chw + rng.uniform(0.5, 1.2), 2 * chl + rng.uniform(0.6, 1.4))
            add_rug(lay, table.position, table.yaw, rug_size)
    centre_y = shl + 0.45 + (0.3 if table is None else _half_xy(table.furniture)[1])
    for side in [s for s in (-1, 1) if rng.random() < 0.45]:
        ac = fur.build("armchair", rng)
        tilt = float(rng.normal(0, 0.2))
        x = side * (max(shw - 0.2, 0.55) + float(rng.uniform(0.1, 0.4)) + _reach(ac, tilt))
        lay.beside(sofa, ac, (x, centre_y), side * np.pi / 2 + tilt)
    if rng.random() < 0.45:
        lamp = fur.build("floor_lamp", rng)
        lhw, lhl = _half_xy(lamp)
        side = int(rng.choice([-1, 1]))
        lay.beside(
            sofa, lamp, (side * (shw + _touch_gap(rng) + lhw), -shl + lhl + float(rng.uniform(0.0, 0.15)))
        )
    # A TV stand facing the sofa from the opposite wall.
    if sofa.wall >= 0 and rng.random() < 0.75:
        tv = lay.against_wall(fur.build("tv_stand", rng), wall=(sofa.wall + 2) % 4, tries=20)
        if tv is not None:
            put_on_top(lay, tv, fur.television(rng))


def desk_group(lay: Layout) -> None:
    rng = lay.rng
    desk = lay.against_wall(fur.build("desk", rng), tries=30)
    if desk is None:
        return
    dhw, dhl = _half_xy(desk.furniture)
    ch = fur.build("chair", rng)
    gap = 0.0 if rng.random() < 0.3 else float(rng.uniform(0.0, 0.12))
    tilt = float(rng.normal(0, 0.1))
    lay.beside(desk, ch, (float(rng.uniform(-0.2, 0.2)) * dhw, dhl + gap + _reach(ch, tilt)), np.pi + tilt)
    if rng.random() < 0.5:
        put_on_top(lay, desk, fur.monitor(rng))
    if rng.random() < 0.4:
        bs = fur.build("bookshelf", rng)
        hw, hl = _half_xy(bs)
        side = int(rng.choice([-1, 1]))
        lay.beside(desk, bs, (side * (dhw + _touch_gap(rng) + hw), -dhl + hl))


def bookshelf_run(lay: Layout) -> None:
    """One to three bookcases side by side along a wall, touching."""
    rng = lay.rng
    first = lay.against_wall(fur.build("bookshelf", rng), tries=30)
    if first is None:
        return
    prev = first
    for _ in range(int(rng.integers(0, 3))):
        nxt = fur.build("bookshelf", rng)
        phw, phl = _half_xy(prev.furniture)
        hw, hl = _half_xy(nxt)
        side = 1
        placed = lay.beside(prev, nxt, (side * (phw + _touch_gap(rng) + hw), -phl + hl))
        if placed is None:
            break
        prev = placed


def storage_group(lay: Layout) -> None:
    """A wardrobe, sometimes with a cabinet or bookcase touching its side."""
    rng = lay.rng
    wr = lay.against_wall(fur.build("wardrobe", rng), tries=30)
    if wr is None or rng.random() < 0.5:
        return
    other = fur.build(str(rng.choice(["cabinet", "bookshelf"])), rng)
    whw, whl = _half_xy(wr.furniture)
    hw, hl = _half_xy(other)
    side = int(rng.choice([-1, 1]))
    lay.beside(wr, other, (side * (whw + _touch_gap(rng) + hw), -whl + hl))


def _single(category: str, where: str) -> Callable[[Layout], None]:
    def group(lay: Layout) -> None:
        f = fur.build(category, lay.rng)
        if where == "wall":
            lay.against_wall(f)
        elif where == "corner":
            lay.in_corner(f) or lay.free(f, tries=15)
        elif where == "facing":
            lay.free(f, face_centre=True)
        else:
            lay.free(f)

    group.__name__ = f"{category}_{where}"
    return group


# Room types: (mandatory first group, [(group, weight, repeatable)]).
_Group = Callable[[Layout], None]
ROOM_TYPES: dict[str, tuple[_Group, list[tuple[_Group, float, bool]]]] = {
    "bedroom": (bed_group, [
        (storage_group, 0.8, False),
        (_single("cabinet", "wall"), 0.5, True),
        (desk_group, 0.35, False),
        (_single("armchair", "facing"), 0.3, False),
        (_single("plant", "corner"), 0.5, True),
        (_single("floor_lamp", "corner"), 0.3, False),
        (bookshelf_run, 0.3, False),
        (_single("ottoman", "free"), 0.2, False),
    ]),
    "living": (sofa_group, [
        (bookshelf_run, 0.5, False),
        (_single("cabinet", "wall"), 0.5, True),
        (_single("plant", "corner"), 0.7, True),
        (dining_group, 0.4, False),
        (_single("armchair", "facing"), 0.3, True),
        (_single("ottoman", "free"), 0.3, True),
        (_single("floor_lamp", "corner"), 0.3, False),
        (_single("tv_stand", "wall"), 0.15, False),
    ]),
    "dining": (dining_group, [
        (_single("cabinet", "wall"), 0.7, True),
        (_single("plant", "corner"), 0.6, True),
        (bookshelf_run, 0.3, False),
        (_single("floor_lamp", "corner"), 0.3, False),
        (sofa_group, 0.2, False),
        (_single("chair", "free"), 0.2, True),
    ]),
    "study": (desk_group, [
        (bookshelf_run, 0.8, True),
        (_single("cabinet", "wall"), 0.5, False),
        (_single("armchair", "facing"), 0.4, False),
        (_single("plant", "corner"), 0.5, True),
        (_single("floor_lamp", "corner"), 0.4, False),
        (desk_group, 0.2, False),
        (_single("sofa", "wall"), 0.2, False),
        (_single("ottoman", "free"), 0.2, False),
    ]),
}
_FILLERS = (
    _single("plant", "corner"),
    _single("ottoman", "free"),
    _single("floor_lamp", "corner"),
    _single("chair", "free"),
    _single("plant", "free"),
)


def lay_out(room: Room, rng: np.random.Generator, room_type: str | None = None,
            target: int | None = None) -> tuple[str, Layout]:
    """Places 4..20 labelled objects and their clutter. Returns (room type, layout).

    Raises:
      RuntimeError: if fewer than `MIN_OBJECTS` fit after the fillers (rooms are >= 3 m wide,
        so this does not happen for the default size range).
    """
    if room_type is None:
        room_type = str(rng.choice(list(ROOM_TYPES)))
    if room_type not in ROOM_TYPES:
        raise ValueError(f"unknown room type {room_type!r}; expected one of {', '.join(ROOM_TYPES)}")
    area = float(room.size[0] * room.size[1])
    if target is None:
        target = int(np.clip(round(area * rng.uniform(0.28, 0.5)), MIN_OBJECTS, MAX_OBJECTS))
    lay = Layout(room, rng, max_objects=MAX_OBJECTS)
    first, others = ROOM_TYPES[room_type]
    first(lay)
    used: set[str] = set()
    weights = np.array([w for _, w, _ in others])
    for _ in range(40):
        if len(lay.objects) >= target:
            break
        i = int(rng.choice(len(others), p=weights / weights.sum()))
        group, _, repeatable = others[i]
        if not repeatable and group.__name__ in used:
            continue
        used.add(group.__name__)
        group(lay)
    for _ in range(40):
        if len(lay.objects) >= MIN_OBJECTS:
            break
        _FILLERS[int(rng.integers(len(_FILLERS)))](lay)
    if len(lay.objects) < MIN_OBJECTS:
        raise RuntimeError(f"lay_out: only {len(lay.objects)} objects fit in a {room.size} room")
    decorate(lay)
    return room_type, lay


# ----------------------------------------------------------------------------- clutter


def put_on_top(lay: Layout, obj: PlacedObject, item: list[Part]) -> bool:
    """Stands an item (parts around its own origin, base at z = 0) on the object's first top
    support, centred with a small random offset; False if it does not fit."""
    tops = [s for s in obj.furniture.supports if s.kind == "top"]
    if not tops or not item:
        return False
    s = tops[0]
    lo, hi = local_extents(item)
    if hi[0] - lo[0] > s.x1 - s.x0 or hi[1] - lo[1] > s.y1 - s.y0 or hi[2] > s.clearance:
        return False
    x = 0.5 * (s.x0 + s.x1) + lay.rng.uniform(-0.1, 0.1) * (s.x1 - s.x0 - (hi[0] - lo[0]))
    y = 0.5 * (s.y0 + s.y1)
    local = transform_parts(item, (x, y, s.z), 0.0)
    lay.clutter += transform_parts(local, obj.position, obj.yaw)
    return True


def _dress_top(lay: Layout, obj: PlacedObject, support: fur.Support) -> None:
    rng = lay.rng
    placed: list[Footprint] = []
    for _ in range(int(rng.integers(0, 4))):
        item = fur.clutter_item(rng, support.clearance)
        if not item:
            continue
        yaw = float(rng.uniform(-np.pi, np.pi)) if rng.random() < 0.5 else float(rng.normal(0, 0.1))
        lo, hi = local_extents(item, 0.0)
        hw, hl = 0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1])
        for _ in range(8):
            x = rng.uniform(support.x0, support.x1)
            y = rng.uniform(support.y0, support.y1)
            fp = Footprint(float(x), float(y), float(hw), float(hl), yaw)
            c = fp.corners()
            inside = (c[:, 0] >= support.x0).all() and (c[:, 0] <= support.x1).all() and (
                c[:, 1] >= support.y0).all() and (c[:, 1] <= support.y1).all()
            if inside and not any(footprints_overlap(fp, q) for q in placed):
                placed.append(fp)
                centred = transform_parts(item, (-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, 0.0), 0.0)
                local = transform_parts(centred, (x, y, support.z), yaw)
                lay.clutter += transform_parts(local, obj.position, obj.yaw)
                break


def _dress_shelf(lay: Layout, obj: PlacedObject, support: fur.Support) -> None:
    """A row of upright books (with gaps) from a random end of the shelf."""
    rng = lay.rng
    if rng.random() < 0.15:
        return
    depth = support.y1 - support.y0
    x = support.x0 + rng.uniform(0.0, 0.1)
    end = support.x1 - rng.uniform(0.0, 0.3) * (support.x1 - support.x0)
    while x < end:
        if rng.random() < 0.08:  # a gap in the row
            x += rng.uniform(0.05, 0.2)
            continue
        item = fur.book(rng, support.clearance, depth - 0.01)
        if not item:
            return
        t, d = item[0].size[0], item[0].size[1]
        if x + t > support.x1:
            break
        y = support.y1 - 0.5 * d - rng.uniform(0.0, 0.02)
        local = transform_parts(item, (x + 0.5 * t, y, support.z), 0.0)
        lay.clutter += transform_parts(local, obj.position, obj.yaw)
        x += t + (0.0 if rng.random() < 0.7 else 0.002)


def add_rug(lay: Layout, centre_xy, yaw: float, size) -> None:
    """A 1 cm rug (unlabelled) under/around a spot, clipped to stay inside the room."""
    rng = lay.rng
    half_room = 0.5 * lay.room.size[:2] - 0.05
    hw, hl = 0.5 * size[0], 0.5 * size[1]
    fp = Footprint(float(centre_xy[0]), float(centre_xy[1]), hw, hl, yaw)
    if (np.abs(fp.corners()) > half_room).any():
        return
    a = fur._jitter(rng, fur._FABRICS[rng.integers(len(fur._FABRICS))], 0.1)
    b = fur._jitter(rng, fur._FABRICS[rng.integers(len(fur._FABRICS))], 0.1)
    kind = int(rng.choice([STRIPES, NOISE, PLAIN]))
    mat = Material(a, b, kind, float(rng.uniform(0.1, 0.3)), int(rng.integers(2)))
    lay.clutter.append(box((centre_xy[0], centre_xy[1], 0.005), (2 * hw, 2 * hl, 0.01), mat, yaw))


def _reach_height(obj: PlacedObject) -> float:
    """Metres up to which an object and the clutter it may carry on top can reach."""
    tops = [s.z + s.clearance for s in obj.furniture.supports if s.kind == "top"]
    return max([obj.half_extents[2]] + tops)


def _wall_frames(lay: Layout) -> None:
    """0-3 pictures on walls, away from doors, windows and anything tall in front."""
    rng = lay.rng
    h_room = lay.room.size[2]
    placed: list[tuple[int, float, float, float, float]] = []
    for _ in range(int(rng.integers(0, 4))):
        wall = lay.walls[int(rng.integers(4))]
        fw, fh = float(rng.uniform(0.3, 1.2)), float(rng.uniform(0.3, 0.9))
        zc = min(float(rng.uniform(1.3, 1.7)), h_room - 0.15 - 0.5 * fh)
        z0, z1 = zc - 0.5 * fh, zc + 0.5 * fh
        s = float(rng.uniform(-0.5 * wall.length + 0.5 * fw + 0.1, 0.5 * wall.length - 0.5 * fw - 0.1))
        s0, s1 = s - 0.5 * fw, s + 0.5 * fw
        blocked = any(o[0] == wall.index and s0 < o[2] and o[1] < s1 and z0 < o[4] and o[3] < z1
                      for o in lay.room.openings + placed)
        centre = wall.origin + wall.tangent * s + wall.normal * 0.0125
        fp = Footprint(float(centre[0]), float(centre[1]), 0.5 * fw, 0.05, wall.yaw)
        blocked = blocked or any(
            _reach_height(o) > z0 and footprints_overlap(fp, o.footprint) for o in lay.objects
        )
        if blocked:
            continue
        placed.append((wall.index, s0, s1, z0, z1))
        frame_mat = fur.wood(rng) if rng.random() < 0.5 else fur.metal(rng)
        pic_a = fur._jitter(rng, fur._FABRICS[rng.integers(len(fur._FABRICS))], 0.2)
        pic_b = fur._jitter(rng, fur._FABRICS[rng.integers(len(fur._FABRICS))], 0.2)
        pic = Material(pic_a, pic_b, NOISE, float(rng.uniform(0.05, 0.2)))
        frame = box((0, 0.0125, zc), (fw, 0.025, fh), frame_mat)
        picture = box((0, 0.0255, zc), (fw - 0.08, 0.001, fh - 0.08), pic)
        lay.clutter += transform_parts([frame, picture], wall.origin + wall.tangent * s, wall.yaw)


def decorate(lay: Layout) -> None:
    """Clutter on every support, a rug now and then, pictures on the walls."""
    rng = lay.rng
    for obj in list(lay.objects):
        for s in obj.furniture.supports:
            if s.kind == "shelf":
                _dress_shelf(lay, obj, s)
            elif rng.random() < 0.65 and obj.category != "tv_stand":
                _dress_top(lay, obj, s)
    if rng.random() < 0.35:
        size = rng.uniform([0.8, 0.6], [2.4, 1.8])
        pos = rng.uniform(-0.3, 0.3, 2) * lay.room.size[:2]
        add_rug(lay, pos, float(rng.integers(2) * np.pi / 2), size)
    _wall_frames(lay)
