"""Furniture built from parts: one builder per labelled category, plus small clutter items.

Every builder takes a numpy ``Generator`` and returns a `Furniture` in the object's own
frame (metres): origin at the centre of the footprint on the floor (z = 0), local +y is the
object's *front* (the side a person uses; the back goes against a wall), local x its width.
Sizes are drawn from realistic ranges (`CATEGORIES` gives the category names). The label box
of an object is the tight box of all its parts in this frame (`primitives.local_extents`);
`_finish` re-centres the parts so that box is centred on the origin in x and y.

Clutter (books, vases, table lamps, monitors, TVs, ...) is built by `clutter_item` and
placed on a furniture's `Support` surfaces by the room layout; it is never labelled.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from nerfrpn_jax.data.synth.primitives import (
    Part,
    box,
    box_from_bounds,
    cylinder,
    local_extents,
    transform_parts,
)
from nerfrpn_jax.data.synth.textures import CHECKER, NOISE, PLAIN, STRIPES, WOOD, Material


class Support(NamedTuple):
    """A horizontal surface that can carry clutter, in the object frame (metres):
    the rectangle [x0, x1] x [y0, y1] at height z, with free height ``clearance`` above."""

    x0: float
    x1: float
    y0: float
    y1: float
    z: float
    clearance: float
    kind: str = "top"  # "top" (tables, cabinets) or "shelf" (inside bookcases: books)


class Furniture(NamedTuple):
    """A labelled object in its own frame: category name, parts, clutter supports, and whether
    its footprint is round (a disc, or within 20 % of one: a plant, a floor lamp, a pouf, a round
    table), so that no yaw of its square label box shows in its shape (`scene.object_box_world`
    labels such objects in the world axes)."""

    category: str
    parts: list[Part]
    supports: list[Support]
    round_footprint: bool = False


# ----------------------------------------------------------------------------- materials


def _jitter(rng: np.random.Generator, rgb, amount: float = 0.06) -> tuple[float, float, float]:
    c = np.clip(
        np.asarray(rgb) * (1.0 + rng.uniform(-amount, amount)) + rng.uniform(-amount, amount, 3) * 0.5, 0, 1
    )
    return tuple(float(x) for x in c)


_WOODS = ((0.78, 0.62, 0.43), (0.45, 0.30, 0.19), (0.58, 0.33, 0.21), (0.86, 0.80, 0.70), (0.28, 0.20, 0.14))
_FABRICS = (
    (0.55, 0.55, 0.57), (0.78, 0.72, 0.62), (0.20, 0.26, 0.42), (0.18, 0.45, 0.46), (0.80, 0.62, 0.22),
    (0.42, 0.46, 0.26), (0.52, 0.17, 0.20), (0.30, 0.30, 0.32), (0.85, 0.84, 0.80), (0.62, 0.40, 0.45),
)
_PAINTS = ((0.92, 0.92, 0.90), (0.72, 0.73, 0.74), (0.55, 0.63, 0.55), (0.62, 0.72, 0.80), (0.14, 0.14, 0.15),
           (0.80, 0.74, 0.62))
_METALS = ((0.10, 0.10, 0.11), (0.62, 0.63, 0.65), (0.72, 0.56, 0.30))


def wood(rng: np.random.Generator, axis: int = 0) -> Material:
    """Wood grain with rings around local ``axis`` (the board's long direction)."""
    a = _jitter(rng, _WOODS[rng.integers(len(_WOODS))])
    b = tuple(float(x) for x in np.asarray(a) * rng.uniform(0.62, 0.8))
    return Material(a, b, WOOD, float(rng.uniform(0.012, 0.03)), axis)


def fabric(rng: np.random.Generator) -> Material:
    """Upholstery: plain, mottled, striped or checked."""
    a = _jitter(rng, _FABRICS[rng.integers(len(_FABRICS))])
    kind = rng.choice([PLAIN, NOISE, STRIPES, CHECKER], p=[0.35, 0.35, 0.18, 0.12])
    if kind in (STRIPES, CHECKER):
        b = _jitter(rng, _FABRICS[rng.integers(len(_FABRICS))])
        scale = float(rng.uniform(0.05, 0.14))
    else:
        b = tuple(float(x) for x in np.asarray(a) * rng.uniform(0.7, 0.85))
        scale = float(rng.uniform(0.015, 0.05))
    return Material(a, b, int(kind), scale, int(rng.integers(2)))


def paint(rng: np.random.Generator) -> Material:
    """Painted or lacquered board."""
    a = _jitter(rng, _PAINTS[rng.integers(len(_PAINTS))], 0.03)
    return Material(a, a, PLAIN, 0.3)


def metal(rng: np.random.Generator) -> Material:
    a = _jitter(rng, _METALS[rng.integers(len(_METALS))], 0.03)
    return Material(a, a, PLAIN, 0.2)


def board(rng: np.random.Generator, axis: int = 0) -> Material:
    """Cabinet-maker's board: wood (60 %) or paint."""
    return wood(rng, axis) if rng.random() < 0.6 else paint(rng)


def _solid(rgb) -> Material:
    c = tuple(float(x) for x in rgb)
    return Material(c, c, PLAIN, 0.2)


# ----------------------------------------------------------------------------- helpers


def _legs(w, d, h, thick, inset, material: Material, round_legs: bool, z0: float = 0.0) -> list[Part]:
    """Four legs of height h under a w x d rectangle, ``inset`` from its edges."""
    out = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx = sx * (0.5 * w - inset - 0.5 * thick)
            cy = sy * (0.5 * d - inset - 0.5 * thick)
            if round_legs:
                out.append(cylinder((cx, cy, z0 + 0.5 * h), thick, h, material))
            else:
                out.append(box((cx, cy, z0 + 0.5 * h), (thick, thick, h), material))
    return out


def _handle(x, y_front, z, material: Material, vertical: bool) -> Part:
    size = (0.012, 0.02, 0.12) if vertical else (0.12, 0.02, 0.012)
    return box((x, y_front + 0.01, z), size, material)


def _drawer_fronts(w, d, z0, z1, n, material: Material, handle: Material, columns: int = 1) -> list[Part]:
    """n rows x columns of drawer fronts (1.5 cm proud of the carcass front at y = d/2)."""
    out = []
    gap = 0.004
    row_h = (z1 - z0) / n
    col_w = w / columns
    for r in range(n):
        for c in range(columns):
            x_lo, x_hi = -0.5 * w + c * col_w + gap, -0.5 * w + (c + 1) * col_w - gap
            z_lo, z_hi = z0 + r * row_h + gap, z0 + (r + 1) * row_h - gap
            out.append(box_from_bounds((x_lo, 0.5 * d, z_lo), (x_hi, 0.5 * d + 0.015, z_hi), material))
            out.append(_handle(0.5 * (x_lo + x_hi), 0.5 * d + 0.015, 0.5 * (z_lo + z_hi), handle, False))
    return out


def _doors(w, d, z0, z1, n, material: Material, handle: Material) -> list[Part]:
    """n vertical doors (1.8 cm proud) with vertical handles near the meeting edges."""
    out = []
    gap = 0.004
    door_w = w / n
    for i in range(n):
        x_lo, x_hi = -0.5 * w + i * door_w + gap, -0.5 * w + (i + 1) * door_w - gap
        out.append(box_from_bounds((x_lo, 0.5 * d, z0 + gap), (x_hi, 0.5 * d + 0.018, z1 - gap), material))
        hx = x_hi - 0.05 if (i % 2 == 0 and i + 1 < n) or n == 1 else x_lo + 0.05
        hz = z0 + min(0.55 * (z1 - z0), 1.05 - z0) if z1 - z0 > 1.2 else 0.5 * (z0 + z1)
        out.append(_handle(hx, 0.5 * d + 0.018, hz, handle, True))
    return out


def _finish(category: str, parts: list[Part], supports: list[Support],
            round_footprint: bool = False) -> Furniture:
    """Re-centres parts and supports so the tight footprint is centred on the origin."""
    lo, hi = local_extents(parts)
    cx, cy = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
    parts = transform_parts(parts, (-cx, -cy), 0.0)
    supports = [s._replace(x0=s.x0 - cx, x1=s.x1 - cx, y0=s.y0 - cy, y1=s.y1 - cy) for s in supports]
    return Furniture(category, parts, supports, round_footprint)


# ----------------------------------------------------------------------------- categories


def bed(rng: np.random.Generator) -> Furniture:
    """Frame on legs, headboard at the back (-y), mattress, duvet, pillows, maybe a footboard."""
    w = float(rng.choice([0.95, 1.25, 1.45, 1.65, 1.85]) + rng.uniform(-0.05, 0.05))
    d = float(rng.uniform(1.95, 2.15))
    frame_mat, sheet, duvet = board(rng, 1), _solid(_jitter(rng, (0.92, 0.92, 0.9), 0.04)), fabric(rng)
    leg_h = float(rng.uniform(0.06, 0.2))
    frame_h = float(rng.uniform(0.18, 0.3))
    mattress_h = float(rng.uniform(0.18, 0.26))
    head_t = float(rng.uniform(0.05, 0.1))
    head_h = float(rng.uniform(0.85, 1.25))
    y_back = -0.5 * d
    parts = [
        box_from_bounds((-0.5 * w, y_back + head_t, leg_h), (0.5 * w, 0.5 * d, leg_h + frame_h), frame_mat),
        box_from_bounds((-0.5 * w, y_back, 0.0), (0.5 * w, y_back + head_t, head_h), frame_mat),
    ]
    parts += transform_parts(
        _legs(w, d - head_t, leg_h, 0.06, 0.03, frame_mat, rng.random() < 0.4), (0.0, 0.5 * head_t), 0.0
    )
    top = leg_h + frame_h
    m_lo = (-0.5 * w + 0.02, y_back + head_t + 0.01, top)
    m_hi = (0.5 * w - 0.02, 0.5 * d - 0.02, top + mattress_h)
    parts.append(box_from_bounds(m_lo, m_hi, sheet))
    # Duvet over the lower two thirds, slightly proud of the mattress.
    z_m = top + mattress_h
    duvet_y0 = y_back + head_t + 0.35 * (d - head_t)
    parts.append(
        box_from_bounds((-0.5 * w + 0.01, duvet_y0, z_m), (0.5 * w - 0.01, 0.5 * d - 0.01, z_m + 0.05), duvet)
    )
    n_pillows = 1 if w < 1.2 else 2
    pw = (w - 0.12) / n_pillows - 0.04
    for i in range(n_pillows):
        x0 = -0.5 * w + 0.06 + i * (pw + 0.04) + 0.02
        parts.append(
            box_from_bounds(
                (x0, y_back + head_t + 0.04, z_m), (x0 + pw, y_back + head_t + 0.42, z_m + 0.12), sheet
            ),
        )
    if rng.random() < 0.3:  # footboard, in front of the frame
        parts.append(
            box_from_bounds((-0.5 * w, 0.5 * d, 0.0), (0.5 * w, 0.5 * d + 0.04, top + 0.15), frame_mat)
        )
    return _finish("bed", parts, [])


def nightstand(rng: np.random.Generator) -> Furniture:
    """Carcass with 1-2 drawers, optionally on legs; a top for a lamp or books."""
    w, d, h = float(rng.uniform(0.4, 0.6)), float(rng.uniform(0.35, 0.45)), float(rng.uniform(0.45, 0.62))
    body, handle = board(rng), metal(rng)
    leg_h = float(rng.uniform(0.0, 0.15))
    parts = []
    if leg_h > 0.03:
        parts += _legs(w, d, leg_h, 0.035, 0.02, body, rng.random() < 0.5)
    else:
        leg_h = 0.0
    parts.append(box_from_bounds((-0.5 * w, -0.5 * d, leg_h), (0.5 * w, 0.5 * d - 0.015, h), body))
    n = int(rng.integers(1, 3))
    parts += transform_parts(
        _drawer_fronts(w - 0.03, d, leg_h + 0.02, h - 0.03, n, body, handle), (0, -0.015), 0
    )
    return _finish("nightstand", parts, [Support(-0.5 * w, 0.5 * w, -0.5 * d, 0.5 * d, h, 0.6)])


def wardrobe(rng: np.random.Generator) -> Furniture:
    """Tall carcass on a plinth with 2-4 doors and handles."""
    w, d, h = float(rng.uniform(0.9, 2.0)), float(rng.uniform(0.55, 0.62)), float(rng.uniform(1.9, 2.3))
    body = board(rng, 2)
    door = board(rng, 2) if rng.random() < 0.4 else body
    handle = metal(rng)
    plinth = 0.08
    parts = [
        box_from_bounds((-0.5 * w + 0.02, -0.5 * d, 0.0), (0.5 * w - 0.02, 0.5 * d - 0.05, plinth), body),
        box_from_bounds((-0.5 * w, -0.5 * d, plinth), (0.5 * w, 0.5 * d - 0.018, h), body),
    ]
    n_doors = int(np.clip(round(w / 0.5), 2, 4))
    parts += transform_parts(_doors(w, d, plinth, h - 0.02, n_doors, door, handle), (0, -0.018), 0)
    return _finish("wardrobe", parts, [])


def bookshelf(rng: np.random.Generator) -> Furniture:
    """Open bookcase: sides, top, plinth, back panel and 2-6 shelves (books are clutter)."""
    w, d, h = float(rng.uniform(0.6, 1.2)), float(rng.uniform(0.26, 0.4)), float(rng.uniform(1.1, 2.1))
    mat = board(rng)
    t = float(rng.uniform(0.018, 0.03))
    plinth = float(rng.uniform(0.04, 0.09))
    parts = [
        box_from_bounds((-0.5 * w, -0.5 * d, 0.0), (-0.5 * w + t, 0.5 * d, h), mat),
        box_from_bounds((0.5 * w - t, -0.5 * d, 0.0), (0.5 * w, 0.5 * d, h), mat),
        box_from_bounds((-0.5 * w + t, -0.5 * d, h - t), (0.5 * w - t, 0.5 * d, h), mat),
        box_from_bounds((-0.5 * w + t, -0.5 * d + 0.01, 0.0), (0.5 * w - t, 0.5 * d, plinth), mat),
        box_from_bounds((-0.5 * w + t, -0.5 * d, 0.0), (0.5 * w - t, -0.5 * d + 0.01, h - t), mat),
    ]
    n_shelves = int(np.clip(round((h - plinth) / rng.uniform(0.3, 0.4)), 2, 6))
    spacing = (h - t - plinth) / n_shelves
    supports = []
    for i in range(n_shelves):
        z = plinth + i * spacing
        if i > 0:
            parts.append(
                box_from_bounds((-0.5 * w + t, -0.5 * d + 0.01, z - t), (0.5 * w - t, 0.5 * d, z), mat)
            )
        supports.append(
            Support(-0.5 * w + t, 0.5 * w - t, -0.5 * d + 0.01, 0.5 * d, z, spacing - t - 0.01, "shelf")
        )
    supports.append(Support(-0.5 * w, 0.5 * w, -0.5 * d, 0.5 * d, h, 0.4))
    return _finish("bookshelf", parts, supports)


def cabinet(rng: np.random.Generator) -> Furniture:
    """Sideboard / dresser / chest of drawers."""
    w, d, h = float(rng.uniform(0.8, 1.8)), float(rng.uniform(0.4, 0.52)), float(rng.uniform(0.7, 1.1))
    body = board(rng)
    front = board(rng) if rng.random() < 0.35 else body
    handle = metal(rng)
    leg_h = float(rng.uniform(0.08, 0.2)) if rng.random() < 0.6 else 0.0
    parts = _legs(w, d, leg_h, 0.04, 0.03, body, rng.random() < 0.5) if leg_h else []
    parts.append(box_from_bounds((-0.5 * w, -0.5 * d, leg_h), (0.5 * w, 0.5 * d - 0.015, h), body))
    if rng.random() < 0.5:
        fronts = _drawer_fronts(w - 0.02, d, leg_h + 0.02, h - 0.03, int(rng.integers(2, 5)), front, handle,
                                columns=1 if w < 1.1 else 2)
    else:
        fronts = _doors(w - 0.02, d, leg_h + 0.02, h - 0.03, 2 if w < 1.2 else 3, front, handle)
    parts += transform_parts(fronts, (0, -0.015), 0)
    return _finish("cabinet", parts, [Support(-0.5 * w, 0.5 * w, -0.5 * d, 0.5 * d, h, 0.6)])


def desk(rng: np.random.Generator) -> Furniture:
    """Top on four legs, on two panels, or on a panel and a drawer pedestal."""
    w, d, h = float(rng.uniform(1.0, 1.6)), float(rng.uniform(0.55, 0.75)), float(rng.uniform(0.72, 0.77))
    top_mat = board(rng)
    leg_mat = metal(rng) if rng.random() < 0.5 else top_mat
    handle = metal(rng)
    t = float(rng.uniform(0.025, 0.04))
    parts = [box_from_bounds((-0.5 * w, -0.5 * d, h - t), (0.5 * w, 0.5 * d, h), top_mat)]
    style = rng.integers(3)
    if style == 0:
        parts += _legs(w, d, h - t, 0.045, 0.03, leg_mat, rng.random() < 0.4)
    else:  # two side panels, or one panel plus a drawer pedestal
        parts.append(
            box_from_bounds(
                (-0.5 * w + 0.01, -0.5 * d + 0.02, 0), (-0.5 * w + 0.035, 0.5 * d - 0.02, h - t), leg_mat
            ),
        )
        if style == 1:
            parts.append(
                box_from_bounds(
                    (0.5 * w - 0.035, -0.5 * d + 0.02, 0), (0.5 * w - 0.01, 0.5 * d - 0.02, h - t), leg_mat
                ),
            )
        else:
            pw = float(rng.uniform(0.35, 0.45))
            parts.append(
                box_from_bounds(
                    (0.5 * w - pw, -0.5 * d + 0.02, 0), (0.5 * w - 0.01, 0.5 * d - 0.035, h - t), top_mat
                ),
            )
            drawers = _drawer_fronts(pw - 0.01, d - 0.07, 0.02, h - t - 0.01, 3, top_mat, handle)
            parts += transform_parts(drawers, (0.5 * w - 0.5 * pw - 0.005, -0.015), 0)
        parts.append(
            box_from_bounds(
                (-0.5 * w + 0.035, -0.5 * d + 0.02, h - t - 0.3),
                (0.5 * w - 0.035, -0.5 * d + 0.04, h - t),
                leg_mat,
            ),
        )
    return _finish("desk", parts, [Support(-0.5 * w, 0.5 * w, -0.5 * d, 0.5 * d, h, 0.7)])


def dining_table(rng: np.random.Generator) -> Furniture:
    """Rectangular top on legs with aprons, or a round/oval top on a pedestal."""
    h = float(rng.uniform(0.72, 0.77))
    mat = wood(rng) if rng.random() < 0.75 else paint(rng)
    leg_mat = mat if rng.random() < 0.7 else metal(rng)
    t = float(rng.uniform(0.03, 0.05))
    if rng.random() < 0.3:  # round or oval top on a pedestal
        dx = float(rng.uniform(0.8, 1.2))
        dy = dx if rng.random() < 0.6 else float(dx * rng.uniform(0.65, 0.85))
        parts = [
            cylinder((0, 0, h - 0.5 * t), (dx, dy), t, mat),
            cylinder((0, 0, 0.5 * (h - t)), 0.12, h - t - 0.03, leg_mat),
            cylinder((0, 0, 0.015), min(dx, dy) * 0.55, 0.03, leg_mat),
        ]
        supports = [Support(-0.33 * dx, 0.33 * dx, -0.33 * dy, 0.33 * dy, h, 0.6)]
        round_top = dx == dy
    else:
        w, d = float(rng.uniform(1.1, 2.0)), float(rng.uniform(0.75, 1.0))
        parts = [box_from_bounds((-0.5 * w, -0.5 * d, h - t), (0.5 * w, 0.5 * d, h), mat)]
        parts += _legs(w, d, h - t, float(rng.uniform(0.04, 0.07)), 0.04, leg_mat, rng.random() < 0.4)
        for sy in (-1, 1):  # aprons
            parts.append(box_from_bounds((-0.5 * w + 0.1, sy * (0.5 * d - 0.06) - 0.01, h - t - 0.08),
                                         (0.5 * w - 0.1, sy * (0.5 * d - 0.06) + 0.01, h - t), leg_mat))
        supports = [Support(-0.45 * w, 0.45 * w, -0.4 * d, 0.4 * d, h, 0.6)]
        round_top = False
    return _finish("dining_table", parts, supports, round_top)


def coffee_table(rng: np.random.Generator) -> Furniture:
    """Low rectangular table (maybe with a lower shelf) or a round one on three legs."""
    h = float(rng.uniform(0.35, 0.48))
    mat = board(rng)
    leg_mat = metal(rng) if rng.random() < 0.4 else mat
    t = float(rng.uniform(0.025, 0.05))
    if rng.random() < 0.3:
        dx = float(rng.uniform(0.6, 1.0))
        parts = [cylinder((0, 0, h - 0.5 * t), dx, t, mat)]
        for k in range(3):
            a = 2 * np.pi * k / 3 + 0.3
            parts.append(
                cylinder((0.3 * dx * np.cos(a), 0.3 * dx * np.sin(a), 0.5 * (h - t)), 0.035, h - t, leg_mat)
            )
        supports = [Support(-0.3 * dx, 0.3 * dx, -0.3 * dx, 0.3 * dx, h, 0.5)]
        round_top = True
    else:
        w, d = float(rng.uniform(0.8, 1.3)), float(rng.uniform(0.5, 0.75))
        parts = [box_from_bounds((-0.5 * w, -0.5 * d, h - t), (0.5 * w, 0.5 * d, h), mat)]
        parts += _legs(w, d, h - t, 0.04, 0.03, leg_mat, rng.random() < 0.5)
        if rng.random() < 0.5:  # lower shelf between the legs
            parts.append(
                box_from_bounds(
                    (-0.5 * w + 0.07, -0.5 * d + 0.07, 0.1), (0.5 * w - 0.07, 0.5 * d - 0.07, 0.12), mat
                ),
            )
        supports = [Support(-0.45 * w, 0.45 * w, -0.4 * d, 0.4 * d, h, 0.5)]
        round_top = False
    return _finish("coffee_table", parts, supports, round_top)


def chair(rng: np.random.Generator) -> Furniture:
    """Seat on four legs, back posts and a back panel at the rear (-y)."""
    w, d = float(rng.uniform(0.4, 0.5)), float(rng.uniform(0.42, 0.52))
    seat_h, h = float(rng.uniform(0.43, 0.48)), float(rng.uniform(0.8, 0.98))
    frame = wood(rng, 2) if rng.random() < 0.6 else metal(rng)
    seat = fabric(rng) if rng.random() < 0.5 else frame
    t = float(rng.uniform(0.04, 0.07))
    leg = float(rng.uniform(0.03, 0.045))
    round_legs = rng.random() < 0.4
    parts = [box_from_bounds((-0.5 * w, -0.5 * d, seat_h - t), (0.5 * w, 0.5 * d, seat_h), seat)]
    parts += _legs(w, d, seat_h - t, leg, 0.01, frame, round_legs)
    # Back: two posts and a panel (or slats) at the rear edge.
    y0 = -0.5 * d + 0.01
    for sx in (-1, 1):
        x = sx * (0.5 * w - 0.01 - 0.5 * leg)
        parts.append(box((x, y0 + 0.5 * leg, 0.5 * (seat_h + h)), (leg, leg, h - seat_h), frame))
    panel_z0 = seat_h + (h - seat_h) * float(rng.uniform(0.25, 0.55))
    parts.append(
        box_from_bounds(
            (-0.5 * w + 0.01 + leg, y0, panel_z0),
            (0.5 * w - 0.01 - leg, y0 + 0.025, h - 0.02),
            seat if rng.random() < 0.5 else frame,
        ),
    )
    return _finish("chair", parts, [])


def armchair(rng: np.random.Generator) -> Furniture:
    """Upholstered base, seat cushion, back and two arms on short legs."""
    w, d, h = float(rng.uniform(0.72, 0.95)), float(rng.uniform(0.72, 0.92)), float(rng.uniform(0.72, 0.98))
    cover, leg_mat = fabric(rng), wood(rng) if rng.random() < 0.6 else metal(rng)
    leg_h = float(rng.uniform(0.05, 0.15))
    base_h = float(rng.uniform(0.2, 0.28))
    arm_w, arm_h = float(rng.uniform(0.1, 0.18)), float(rng.uniform(0.55, 0.68))
    back_t = float(rng.uniform(0.14, 0.22))
    z0 = leg_h
    parts = _legs(w, d, leg_h, 0.04, 0.04, leg_mat, rng.random() < 0.6)
    parts.append(
        box_from_bounds(
            (-0.5 * w + arm_w, -0.5 * d + back_t, z0), (0.5 * w - arm_w, 0.5 * d, z0 + base_h), cover
        ),
    )
    parts.append(
        box_from_bounds(
            (-0.5 * w + arm_w + 0.01, -0.5 * d + back_t + 0.01, z0 + base_h),
            (0.5 * w - arm_w - 0.01, 0.5 * d - 0.01, z0 + base_h + 0.12),
            cover,
        ),
    )
    parts.append(box_from_bounds((-0.5 * w, -0.5 * d, z0), (0.5 * w, -0.5 * d + back_t, h), cover))
    for sx in (-1, 1):
        x_lo, x_hi = (-0.5 * w, -0.5 * w + arm_w) if sx < 0 else (0.5 * w - arm_w, 0.5 * w)
        parts.append(box_from_bounds((x_lo, -0.5 * d + back_t, z0), (x_hi, 0.5 * d, arm_h), cover))
    return _finish("armchair", parts, [])


def sofa(rng: np.random.Generator) -> Furniture:
    """Base, back and arms with 2-4 seat and back cushions, on short legs."""
    w, d, h = float(rng.uniform(1.5, 2.6)), float(rng.uniform(0.8, 1.0)), float(rng.uniform(0.72, 0.92))
    cover = fabric(rng)
    cushion = cover if rng.random() < 0.6 else fabric(rng)
    leg_mat = wood(rng) if rng.random() < 0.6 else metal(rng)
    leg_h = float(rng.uniform(0.04, 0.12))
    base_h = float(rng.uniform(0.22, 0.3))
    arm_w, arm_h = float(rng.uniform(0.12, 0.25)), float(rng.uniform(0.55, 0.68))
    back_t = float(rng.uniform(0.16, 0.25))
    z0 = leg_h
    parts = _legs(w, d, leg_h, 0.045, 0.05, leg_mat, rng.random() < 0.5)
    parts.append(
        box_from_bounds((-0.5 * w + arm_w, -0.5 * d, z0), (0.5 * w - arm_w, 0.5 * d, z0 + base_h), cover)
    )
    parts.append(
        box_from_bounds(
            (-0.5 * w + arm_w, -0.5 * d, z0 + base_h), (0.5 * w - arm_w, -0.5 * d + back_t, h), cover
        ),
    )
    for x_lo, x_hi in ((-0.5 * w, -0.5 * w + arm_w), (0.5 * w - arm_w, 0.5 * w)):
        parts.append(box_from_bounds((x_lo, -0.5 * d, z0), (x_hi, 0.5 * d, arm_h), cover))
    n = int(np.clip(round((w - 2 * arm_w) / 0.65), 2, 4))
    seat_w = (w - 2 * arm_w) / n
    for i in range(n):  # seat and back cushions
        x_lo = -0.5 * w + arm_w + i * seat_w + 0.005
        x_hi = x_lo + seat_w - 0.01
        parts.append(
            box_from_bounds(
                (x_lo, -0.5 * d + back_t + 0.005, z0 + base_h),
                (x_hi, 0.5 * d - 0.01, z0 + base_h + 0.13),
                cushion,
            ),
        )
        parts.append(
            box_from_bounds(
                (x_lo, -0.5 * d + back_t, z0 + base_h + 0.13),
                (x_hi, -0.5 * d + back_t + 0.14, h - 0.06),
                cushion,
            ),
        )
    return _finish("sofa", parts, [])


def floor_lamp(rng: np.random.Generator) -> Furniture:
    """Disc base, thin pole and a tapered shade."""
    h = float(rng.uniform(1.4, 1.8))
    stand = metal(rng)
    shade = _solid(
        _jitter(
            rng, (0.93, 0.88, 0.78) if rng.random() < 0.7 else _FABRICS[rng.integers(len(_FABRICS))], 0.04
        ),
    )
    base_d = float(rng.uniform(0.24, 0.36))
    shade_d = float(rng.uniform(0.32, 0.5))
    shade_h = float(rng.uniform(0.22, 0.34))
    pole_d = float(rng.uniform(0.02, 0.035))
    parts = [
        cylinder((0, 0, 0.015), base_d, 0.03, stand),
        cylinder((0, 0, 0.03 + 0.5 * (h - shade_h - 0.03)), pole_d, h - shade_h - 0.03, stand),
        cylinder(
            (0, 0, h - 0.5 * shade_h), shade_d, shade_h, shade, taper=(1.0, float(rng.uniform(0.55, 0.85)))
        ),
    ]
    return _finish("floor_lamp", parts, [], round_footprint=True)


def tv_stand(rng: np.random.Generator) -> Furniture:
    """Low unit: closed compartments with doors left and right, an open shelf between."""
    w, d, h = float(rng.uniform(1.2, 2.0)), float(rng.uniform(0.35, 0.5)), float(rng.uniform(0.4, 0.6))
    body, front, handle = board(rng), board(rng), metal(rng)
    t = 0.025
    leg_h = float(rng.uniform(0.05, 0.15)) if rng.random() < 0.5 else 0.0
    parts = _legs(w, d, leg_h, 0.04, 0.03, body, False) if leg_h else []
    z0 = leg_h
    open_w = w * float(rng.uniform(0.3, 0.5))
    parts += [
        box_from_bounds((-0.5 * w, -0.5 * d, z0), (0.5 * w, 0.5 * d, z0 + t), body),
        box_from_bounds((-0.5 * w, -0.5 * d, h - t), (0.5 * w, 0.5 * d, h), body),
        box_from_bounds((-0.5 * w, -0.5 * d, z0 + t), (0.5 * w, -0.5 * d + 0.01, h - t), body),
        # closed compartments left and right of the open middle
        box_from_bounds((-0.5 * w, -0.5 * d + 0.01, z0 + t), (-0.5 * open_w, 0.5 * d - 0.018, h - t), body),
        box_from_bounds((0.5 * open_w, -0.5 * d + 0.01, z0 + t), (0.5 * w, 0.5 * d - 0.018, h - t), body),
        box_from_bounds(
            (-0.5 * open_w, -0.5 * d + 0.01, 0.5 * (z0 + h) - 0.01),
            (0.5 * open_w, 0.5 * d, 0.5 * (z0 + h) + 0.01),
            body,
        ),
    ]
    side_w = 0.5 * (w - open_w)
    for sx in (-1, 1):
        doors = _doors(side_w, d, z0 + t, h - t, 1, front, handle)
        parts += transform_parts(doors, (sx * 0.5 * (open_w + side_w), -0.018), 0)
    supports = [Support(-0.5 * w, 0.5 * w, -0.5 * d, 0.5 * d, h, 1.2),
                Support(
                    -0.5 * open_w,
                    0.5 * open_w,
                    -0.5 * d + 0.01,
                    0.5 * d,
                    z0 + t,
                    0.5 * (h - z0) - t - 0.02,
                    "shelf",
                )]
    return _finish("tv_stand", parts, supports)


def plant(rng: np.random.Generator) -> Furniture:
    """Tapered pot with 2-4 stacked tapering foliage layers."""
    pot_d = float(rng.uniform(0.22, 0.45))
    pot_h = float(rng.uniform(0.2, 0.45))
    pot = paint(rng) if rng.random() < 0.6 else Material(
        _jitter(rng, (0.62, 0.36, 0.24)), _jitter(rng, (0.5, 0.3, 0.2)), NOISE, 0.03
    )
    leaf_a = _jitter(rng, (0.2, 0.42, 0.16), 0.1)
    leaf = Material(
        leaf_a, tuple(float(x) for x in np.asarray(leaf_a) * 0.55), NOISE, float(rng.uniform(0.02, 0.05))
    )
    parts = [cylinder((0, 0, 0.5 * pot_h), pot_d, pot_h, pot, taper=(float(rng.uniform(0.7, 0.9)), 1.0))]
    z = pot_h
    n = int(rng.integers(2, 5))
    total = float(rng.uniform(0.3, 1.3))
    spread = float(rng.uniform(1.1, 1.8)) * pot_d
    for i in range(n):
        seg = total / n
        d_bot = spread * (1.0 - 0.6 * i / n)
        d_top = spread * (1.0 - 0.6 * (i + 1) / n)
        if i == 0:
            d_bot = spread * 0.8
        big = max(d_bot, d_top)
        parts.append(cylinder((0, 0, z + 0.5 * seg), (big, big * rng.uniform(0.85, 1.0)), seg, leaf,
                              taper=(d_bot / big, d_top / big), yaw=float(rng.uniform(0, np.pi))))
        z += seg
    return _finish("plant", parts, [], round_footprint=True)


def ottoman(rng: np.random.Generator) -> Furniture:
    """Pouf, ottoman or stool."""
    h = float(rng.uniform(0.38, 0.48))
    style = rng.integers(3)
    if style == 0:  # round pouf
        dia = float(rng.uniform(0.4, 0.6))
        parts = [cylinder((0, 0, 0.5 * h), dia, h, fabric(rng))]
    elif style == 1:  # upholstered box ottoman on feet
        w, d = float(rng.uniform(0.45, 0.9)), float(rng.uniform(0.4, 0.6))
        mat = wood(rng)
        parts = _legs(w, d, 0.06, 0.04, 0.03, mat, True)
        parts.append(box_from_bounds((-0.5 * w, -0.5 * d, 0.06), (0.5 * w, 0.5 * d, h), fabric(rng)))
    else:  # stool: round seat on three or four legs
        dia = float(rng.uniform(0.32, 0.4))
        mat = wood(rng, 2)
        parts = [cylinder((0, 0, h - 0.02), dia, 0.04, mat)]
        n = int(rng.integers(3, 5))
        for k in range(n):
            a = 2 * np.pi * k / n
            parts.append(
                cylinder(
                    (0.3 * dia * np.cos(a), 0.3 * dia * np.sin(a), 0.5 * (h - 0.04)), 0.03, h - 0.04, mat
                ),
            )
    return _finish("ottoman", parts, [], round_footprint=style != 1)


BUILDERS: dict[str, Callable[[np.random.Generator], Furniture]] = {
    "bed": bed,
    "nightstand": nightstand,
    "wardrobe": wardrobe,
    "bookshelf": bookshelf,
    "cabinet": cabinet,
    "desk": desk,
    "dining_table": dining_table,
    "coffee_table": coffee_table,
    "chair": chair,
    "armchair": armchair,
    "sofa": sofa,
    "floor_lamp": floor_lamp,
    "tv_stand": tv_stand,
    "plant": plant,
    "ottoman": ottoman,
}
CATEGORIES: tuple[str, ...] = tuple(BUILDERS)


def build(category: str, rng: np.random.Generator) -> Furniture:
    """Builds one object of ``category`` (one of `CATEGORIES`)."""
    if category not in BUILDERS:
        raise ValueError(f"unknown furniture category {category!r}; expected one of {', '.join(CATEGORIES)}")
    return BUILDERS[category](rng)


# ----------------------------------------------------------------------------- clutter


def book(rng: np.random.Generator, max_height: float, max_depth: float) -> list[Part]:
    """One upright book (spine along y), base at z = 0; [] if none fits under max_height."""
    h = min(float(rng.uniform(0.17, 0.3)), max_height - 0.01)
    if h < 0.1:
        return []
    t = float(rng.uniform(0.015, 0.05))
    d = min(float(rng.uniform(0.12, 0.2)), max_depth)
    cover = _jitter(rng, _FABRICS[rng.integers(len(_FABRICS))], 0.15)
    return [box((0, 0, 0.5 * h), (t, d, h), Material(cover, cover, PLAIN, 0.1))]


def vase(rng: np.random.Generator) -> list[Part]:
    h, d = float(rng.uniform(0.15, 0.4)), float(rng.uniform(0.08, 0.16))
    return [cylinder((0, 0, 0.5 * h), d, h, paint(rng), taper=(float(rng.uniform(0.6, 1.0)), 1.0))]


def bowl(rng: np.random.Generator) -> list[Part]:
    return [cylinder((0, 0, 0.04), float(rng.uniform(0.15, 0.3)), 0.08, paint(rng), taper=(0.6, 1.0))]


def book_stack(rng: np.random.Generator) -> list[Part]:
    parts, z = [], 0.0
    w, d = float(rng.uniform(0.15, 0.25)), float(rng.uniform(0.2, 0.3))
    for _ in range(int(rng.integers(1, 5))):
        t = float(rng.uniform(0.02, 0.05))
        c = _jitter(rng, _FABRICS[rng.integers(len(_FABRICS))], 0.15)
        offset = rng.uniform(-0.01, 0.01, 2)
        parts.append(
            box(
                (offset[0], offset[1], z + 0.5 * t),
                (w, d, t),
                Material(c, c, PLAIN, 0.1),
                float(rng.uniform(-0.15, 0.15)),
            ),
        )
        z += t
    return parts


def table_lamp(rng: np.random.Generator) -> list[Part]:
    stand, h = metal(rng), float(rng.uniform(0.35, 0.5))
    shade = _solid(_jitter(rng, (0.93, 0.88, 0.78), 0.05))
    return [
        cylinder((0, 0, 0.01), 0.14, 0.02, stand),
        cylinder((0, 0, 0.02 + 0.5 * (h - 0.2)), 0.02, h - 0.2, stand),
        cylinder((0, 0, h - 0.09), 0.28, 0.18, shade, taper=(1.0, 0.7)),
    ]


def monitor(rng: np.random.Generator) -> list[Part]:
    """A computer screen on a foot, facing +y."""
    screen_w = float(rng.uniform(0.5, 0.7))
    black = _solid((0.05, 0.05, 0.06))
    return [
        box((0, 0, 0.005), (0.22, 0.18, 0.01), black),
        box((0, -0.02, 0.12), (0.04, 0.03, 0.22), black),
        box((0, 0.0, 0.23 + 0.29 * screen_w), (screen_w, 0.025, 0.58 * screen_w),
            Material((0.02, 0.03, 0.05), (0.1, 0.12, 0.2), NOISE, 0.2)),
    ]


def small_box(rng: np.random.Generator) -> list[Part]:
    w, d, h = (float(x) for x in rng.uniform([0.1, 0.1, 0.05], [0.3, 0.25, 0.2]))
    return [box((0, 0, 0.5 * h), (w, d, h), paint(rng) if rng.random() < 0.5 else fabric(rng))]


def television(rng: np.random.Generator) -> list[Part]:
    """A flat TV on a foot, facing +y."""
    sw = float(rng.uniform(0.9, 1.4))
    sh = sw * 0.57
    black = _solid((0.04, 0.04, 0.05))
    return [
        box((0, 0, 0.01), (0.35, 0.2, 0.02), black),
        box((0, -0.03, 0.06), (0.06, 0.04, 0.1), black),
        box(
            (0, 0, 0.1 + 0.5 * sh),
            (sw, 0.05, sh),
            Material((0.02, 0.02, 0.03), (0.08, 0.1, 0.16), NOISE, 0.3),
        ),
    ]


_TOP_ITEMS = (
    (vase, 0.22), (bowl, 0.14), (book_stack, 0.22), (table_lamp, 0.16), (small_box, 0.16), (monitor, 0.1)
)


def clutter_item(rng: np.random.Generator, max_height: float) -> list[Part]:
    """A random unlabelled item for a table or cabinet top, base at z = 0, around the origin;
    [] if the drawn item is taller than ``max_height`` metres."""
    makers, weights = zip(*_TOP_ITEMS)
    p = np.asarray(weights) / sum(weights)
    item = makers[int(rng.choice(len(makers), p=p))](rng)
    return item if local_extents(item)[1][2] <= max_height else []
