"""Collision geometry of the furniture placement: BEV footprints and their overlap test.

A footprint is the BEV rectangle of an object's label box (world metres, yaw about +z
counter-clockwise). Since labelled objects stand on the floor, disjoint footprints mean
disjoint solids. These are the placement's own collision checks (hot inner loop, plain
float arithmetic); labels are computed from the parts by `primitives.local_extents`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from nerfrpn_jax.data.synth.room import KeepOut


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


def rotate_xy(v, yaw: float) -> np.ndarray:
    """(2,) the xy vector ``v`` turned by ``yaw`` radians counter-clockwise about +z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def keepout_footprint(k: KeepOut) -> Footprint:
    """The BEV rectangle of a keep-out box (axis-aligned, world metres)."""
    c = 0.5 * (k.lo + k.hi)
    h = 0.5 * (k.hi - k.lo)
    return Footprint(float(c[0]), float(c[1]), float(h[0]), float(h[1]), 0.0)
