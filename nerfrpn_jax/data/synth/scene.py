"""One procedural room: `generate_scene(seed, max_res)` -> `SynthScene`.

The whole scene is a deterministic function of ``(seed, max_res, room options, corruption)``:
the room shell, the furniture layout and clutter, the parts' textures, the oracle grid and
its corruption all draw from streams derived from ``seed`` (the grid resolution never
changes the layout, so the same seed at max-res 64 and 160 is the same room).

``shell`` "varied" adds unlabelled structure to the box room before anything is placed
(`room.add_structures`: a filled corner, pillars), drawn from a stream of its own, so the
"box" rooms of a seed are the same with or without the option.

``room_yaw`` turns the finished room about +z before it is gridded: the walls, and with them
every wall-aligned bed, sofa and wardrobe, then stand at that yaw in the grid, as rooms do in a
NeRF's arbitrary frame. The layout is drawn in the room frame, but round objects are boxed in
the world axes and collide in those, so a seed's turned room need not hold the same objects as
its unturned one.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from nerfrpn_jax.boxes.convention import GridFrame, canonicalize_boxes
from nerfrpn_jax.data.synth.corruption import corrupt_grid, parse_corruption
from nerfrpn_jax.data.synth.voxelize import cubic_grid_frame, voxelize_alpha, voxel_albedo
from nerfrpn_jax.data.synth.placement import MAX_OBJECTS, PlacedObject
from nerfrpn_jax.data.synth.recipes import YAW_MIXES, lay_out
from nerfrpn_jax.data.synth.collision import rotate_xy
from nerfrpn_jax.data.synth.primitives import BACKGROUND, CLUTTER, PartTable, transform_parts
from nerfrpn_jax.data.synth.room import SHELLS, Room, add_structures, make_room



@dataclasses.dataclass(frozen=True, eq=False)
class SynthScene:
    """A generated room with its labels and oracle grid.

    Attributes:
      name: scene name (file stem in the released layout).
      seed: the seed it was generated from.
      room_type: "bedroom", "living", "dining" or "study".
      room: the shell (interior size, light, doors/windows).
      objects: the labelled objects as placed (object frame + pose).
      parts: every part of the room (world metres); ``parts.owner`` is the object index,
        `primitives.BACKGROUND` or `primitives.CLUTTER`.
      categories: (N,) category names of the labelled objects.
      boxes_world: (N, 7) float32 label boxes (x, y, z, w, l, h, theta) in world metres,
        canonical (w >= l, theta in [-pi/2, pi/2)); the tight box of each object's parts in
        its own yaw frame.
      boxes_voxel: (N, 7) float32 the same boxes in voxel units of ``frame``.
      frame: the grid's world <-> voxel map (cubic voxels, longest side max_res).
      rgbsigma: (W, L, H, 4) float32: albedo RGB in [0, 1] and alpha in [0, 1] (density
        convention "alpha"), after corruption if any.
      part_id: (W, L, H) int32 dominant part of each voxel of the clean grid (-1 if empty).
      corruption: the corruption applied ({} for the clean oracle).
    """

    name: str
    seed: int
    room_type: str
    room: Room
    objects: list[PlacedObject]
    parts: PartTable
    categories: list[str]
    boxes_world: np.ndarray
    boxes_voxel: np.ndarray
    frame: GridFrame
    rgbsigma: np.ndarray
    part_id: np.ndarray
    corruption: dict[str, float]

    @property
    def alpha(self) -> np.ndarray:
        """(W, L, H) alpha channel."""
        return self.rgbsigma[..., 3]

    @functools.cached_property
    def mesh(self):
        """The triangulated room for ray casting (`mesh.RoomMesh`), built on first use."""
        from nerfrpn_jax.data.synth.mesh import RoomMesh

        return RoomMesh(self.parts)


def object_box_world(obj: PlacedObject) -> np.ndarray:
    """(7,) tight label box of an object's parts in the frame of `PlacedObject.box_yaw` (its own
    yaw, or the world axes for a round footprint), world metres (not canonical)."""
    lo, hi = obj.box_extents()
    centre = 0.5 * (lo + hi)
    x, y = obj.position + rotate_xy(centre[:2], obj.box_yaw)
    size = hi - lo
    return np.array([x, y, centre[2], size[0], size[1], size[2], obj.box_yaw], np.float64)


def generate_scene(
    seed: int,
    max_res: int = 64,
    *,
    name: str | None = None,
    room_type: str | None = None,
    room_size=None,
    has_ceiling: bool | None = None,
    corrupt: str | dict | None = None,
    room_yaw: float = 0.0,
    shell: str = "box",
    yaw_mix: str = "walls",
    supersample: int = 4,
) -> SynthScene:
    """Generates one room.

    Args:
      seed: integer seed; everything is a deterministic function of it and the options.
      max_res: voxels along the grid's longest side (others proportional, cubic voxels).
      name: scene name (default ``f"synth_{seed}"``).
      room_type: "bedroom", "living", "dining", "study" or None (random).
      room_size: optional (Lx, Ly, H) interior metres (default: random 3-8 x 3-8 x 2.5-3.2).
      has_ceiling: force the ceiling on/off (default random, 70 % on).
      corrupt: corruption spec (see `corruption.parse_corruption`), None for the clean oracle.
      room_yaw: radians CCW about +z by which the room stands turned in the world (module doc).
      shell: "box" (four plain walls) or "varied" (`room.add_structures`).
      yaw_mix: "walls" (objects stood freely follow the walls half of the time), "free"
        (they take a uniform yaw) or "scattered" (every object is stood freely at a uniform
        yaw): `recipes.lay_out`'s ``yaw_mix``.
      supersample: sub-samples per axis for the occupancy of round parts.
    """
    seed = int(seed)
    spec = parse_corruption(corrupt)
    layout_rng, texture_rng, corrupt_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3)
    )
    if yaw_mix not in YAW_MIXES:
        raise ValueError(f"generate_scene: yaw_mix must be one of {', '.join(YAW_MIXES)}, found {yaw_mix!r}")
    if shell not in SHELLS:
        raise ValueError(f"generate_scene: shell must be one of {', '.join(SHELLS)}, found {shell!r}")
    room = make_room(layout_rng, room_size, has_ceiling)
    if shell == "varied":
        room = add_structures(room, np.random.default_rng(np.random.SeedSequence([seed, 0x5348454C])))
    room_type, lay = lay_out(room, layout_rng, room_type, axes_yaw=-room_yaw, yaw_mix=yaw_mix)
    objects, clutter = list(lay.objects), list(lay.clutter)
    if room_yaw != 0.0:
        room = room.turned(room_yaw)
        objects = [o.turned(room_yaw) for o in objects]
        clutter = transform_parts(clutter, (0.0, 0.0), room_yaw)
    parts, owners = list(room.parts), [BACKGROUND] * len(room.parts)
    for k, obj in enumerate(objects):
        world = obj.world_parts()
        parts += world
        owners += [k] * len(world)
    parts += clutter
    owners += [CLUTTER] * len(clutter)
    table = PartTable.from_parts(parts, owners, seed=int(texture_rng.integers(2**31 - 1)))
    boxes_world = padded_box_op(canonicalize_boxes, np.stack([object_box_world(o) for o in objects]))
    frame = cubic_grid_frame(room.grid_min, room.grid_max, max_res)
    alpha, part_id = voxelize_alpha(table, frame, supersample)
    rgb = voxel_albedo(table, frame, part_id)
    if spec:
        interior = _interior_mask(frame, room)
        alpha, rgb = corrupt_grid(alpha, rgb, spec, corrupt_rng, free_space=interior & (alpha < 0.05))
    boxes_voxel = padded_box_op(frame.world_to_voxel_boxes, boxes_world)
    return SynthScene(
        name=name if name is not None else f"synth_{seed}",
        seed=seed,
        room_type=room_type,
        room=room,
        objects=objects,
        parts=table,
        categories=[o.category for o in objects],
        boxes_world=boxes_world,
        boxes_voxel=boxes_voxel,
        frame=frame,
        rgbsigma=np.concatenate([rgb, alpha[..., None]], axis=-1).astype(np.float32),
        part_id=part_id,
        corruption=spec,
    )


def padded_box_op(fn, boxes: np.ndarray) -> np.ndarray:
    """Applies a jnp box function to (N, 7) boxes padded to (MAX_OBJECTS, 7), so every scene
    reuses one compiled shape instead of compiling per object count. Returns the first N
    rows of the result (shape (N, ...)) as float32 numpy."""
    n = len(boxes)
    padded = np.ones((max(MAX_OBJECTS, n), 7), np.float32)
    padded[:n] = boxes
    return np.asarray(fn(padded), np.float32)[:n]


def _interior_mask(frame: GridFrame, room: Room) -> np.ndarray:
    """(W, L, H) bool: voxel centres strictly inside the room interior."""
    axes = [
        frame.bbox_min[a] + (np.arange(frame.resolution[a]) + 0.5) * frame.voxel_size[a] for a in range(3)
    ]
    xy = np.stack(np.meshgrid(axes[0], axes[1], [0.5 * room.size[2]], indexing="ij"), axis=-1)[:, :, 0]
    in_xy = room.inside(xy)
    in_z = (axes[2] > 0.0) & (axes[2] < room.size[2])
    return in_xy[:, :, None] & in_z[None, None, :]
