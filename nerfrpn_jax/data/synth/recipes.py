"""Room recipes: which furniture groups a room type gets, and `lay_out` that places them.

Objects are placed one group at a time (a bed with its nightstands, a table with its chairs,
a sofa with a coffee table, armchairs and a lamp, a desk with a chair, a run of bookcases, ...)
with the strategies of `placement.Layout`. Yaws are either aligned with the walls (possibly
with a small tilt) or free, depending on the group. After the groups, `clutter.decorate`.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from nerfrpn_jax.data.synth import furniture as fur
from nerfrpn_jax.data.synth.clutter import add_rug, decorate, put_on_top
from nerfrpn_jax.data.synth.placement import (
    MAX_OBJECTS,
    MIN_OBJECTS,
    Layout,
    half_xy,
    reach,
)
from nerfrpn_jax.data.synth.room import Room


YAW_MIXES = ("walls", "free", "scattered")  # `SynthConfig.yaw_mix`: `lay_out`'s ``yaw_mix``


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
    bhw, bhl = half_xy(bed.furniture)
    sides = [-1, 1] if rng.random() < 0.6 else [int(rng.choice([-1, 1]))]
    for side in sides:
        ns = fur.build("nightstand", rng)
        hw, hl = half_xy(ns)
        lay.beside(bed, ns, (side * (bhw + _touch_gap(rng) + hw), -bhl + hl))


def dining_group(lay: Layout) -> None:
    rng = lay.rng
    table = lay.free(fur.build("dining_table", rng), aligned_p=0.6, centre_bias=0.5)
    if table is None:
        return
    thw, thl = half_xy(table.furniture)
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
        chl = reach(ch, jitter)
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
    shw, shl = half_xy(sofa.furniture)
    table = None
    if rng.random() < 0.85:
        ct = fur.build("coffee_table", rng)
        chw, chl = half_xy(ct)
        tilt = float(rng.normal(0, 0.03))
        y = shl + float(rng.uniform(0.3, 0.55)) + reach(ct, tilt)
        table = lay.beside(sofa, ct, (float(rng.uniform(-0.1, 0.1)), y), tilt)
        if table is not None and rng.random() < 0.6:
            rug_size = (2 * chw + rng.uniform(0.5, 1.2), 2 * chl + rng.uniform(0.6, 1.4))
            add_rug(lay, table.position, table.yaw, rug_size)
    centre_y = shl + 0.45 + (0.3 if table is None else half_xy(table.furniture)[1])
    for side in [s for s in (-1, 1) if rng.random() < 0.45]:
        ac = fur.build("armchair", rng)
        tilt = float(rng.normal(0, 0.2))
        x = side * (max(shw - 0.2, 0.55) + float(rng.uniform(0.1, 0.4)) + reach(ac, tilt))
        lay.beside(sofa, ac, (x, centre_y), side * np.pi / 2 + tilt)
    if rng.random() < 0.45:
        lamp = fur.build("floor_lamp", rng)
        lhw, lhl = half_xy(lamp)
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
    dhw, dhl = half_xy(desk.furniture)
    ch = fur.build("chair", rng)
    gap = 0.0 if rng.random() < 0.3 else float(rng.uniform(0.0, 0.12))
    tilt = float(rng.normal(0, 0.1))
    lay.beside(desk, ch, (float(rng.uniform(-0.2, 0.2)) * dhw, dhl + gap + reach(ch, tilt)), np.pi + tilt)
    if rng.random() < 0.5:
        put_on_top(lay, desk, fur.monitor(rng))
    if rng.random() < 0.4:
        bs = fur.build("bookshelf", rng)
        hw, hl = half_xy(bs)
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
        phw, phl = half_xy(prev.furniture)
        hw, hl = half_xy(nxt)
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
    whw, whl = half_xy(wr.furniture)
    hw, hl = half_xy(other)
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
            target: int | None = None, axes_yaw: float = 0.0, yaw_mix: str = "walls") -> tuple[str, Layout]:
    """Places 4..20 labelled objects and their clutter. Returns (room type, layout).

    ``axes_yaw``: the world axes' yaw in the room frame (minus the turn the room will get), in
    which round objects are boxed and collide (`placement.PlacedObject.axes_yaw`). ``yaw_mix``
    (one of `YAW_MIXES`): "walls", objects stood freely in the room (`Layout.free`: tables,
    sofas, ottomans, ... and what is placed beside them) follow the walls half of the time;
    "free", they take a uniform yaw; "scattered", every object, those that would stand
    against a wall too (beds, wardrobes, shelves), is stood freely at a uniform yaw: rooms
    no one furnishes, made so that an object's yaw says nothing about the walls' (training
    data that keeps a detector from reading the yaw off the room).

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
    if yaw_mix not in YAW_MIXES:
        raise ValueError(f"lay_out: yaw_mix must be one of {', '.join(YAW_MIXES)}, found {yaw_mix!r}")
    lay = Layout(room, rng, max_objects=MAX_OBJECTS, axes_yaw=axes_yaw, free_yaw=yaw_mix != "walls",
                 scatter=yaw_mix == "scattered")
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
