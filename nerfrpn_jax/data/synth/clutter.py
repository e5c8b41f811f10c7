"""Clutter around the placed furniture: items on tops and shelves, rugs, wall pictures.

Unlabelled: the parts go to `placement.Layout.clutter`, never to the labels.
"""

from __future__ import annotations

import numpy as np

from nerfrpn_jax.data.synth import furniture as fur
from nerfrpn_jax.data.synth.collision import Footprint, footprints_overlap
from nerfrpn_jax.data.synth.placement import Layout, PlacedObject
from nerfrpn_jax.data.synth.primitives import Part, box, local_extents, transform_parts
from nerfrpn_jax.data.synth.textures import NOISE, PLAIN, STRIPES, Material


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
