"""Padding scenes of different resolutions into fixed-shape batches.

Released grids keep their scene's aspect ratio, so every scene has its own (W, L, H). To
let jit see only a few shapes, `pad_batch` pads each grid at its HIGH end (the scene stays
at voxel origin, so box coordinates are unchanged) to one common shape: either the
batch's largest extent rounded up to a multiple (32 by default, which also keeps the
backbone's stride-16/32 levels aligned) or the smallest of a configured list of bucket
shapes that fits. Padded voxels are zero and marked invalid in ``mask``; padded box rows
are zero and marked invalid in ``box_mask``, and every consumer must honour the masks.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from nerfrpn_jax.boxes import BOX_DIM, validate_boxes

GRID_CHANNELS = 4  # R, G, B, alpha


@dataclasses.dataclass(frozen=True)
class Batch:
    """A padded batch (host numpy arrays).

    Attributes:
      grid: (B, W, L, H, 4) float32, channels R, G, B, alpha; zero where padded.
      mask: (B, W, L, H) bool, True on voxels of the scene, False on padding.
      boxes: (B, G, 7) float32 boxes (x, y, z, w, l, h, theta) in voxels; zero rows where padded.
      box_mask: (B, G) bool, True for real boxes.
      sizes: (B, 3) int32 unpadded (W, L, H) of each scene.
      names: B scene names ("" for raw arrays without one).
    """

    grid: np.ndarray
    mask: np.ndarray
    boxes: np.ndarray
    box_mask: np.ndarray
    sizes: np.ndarray
    names: tuple[str, ...]

    def arrays(self) -> dict[str, np.ndarray]:
        """The array fields as a dict, ready for a jitted step (``names`` left out)."""
        return {
            "grid": self.grid,
            "mask": self.mask,
            "boxes": self.boxes,
            "box_mask": self.box_mask,
            "sizes": self.sizes,
        }

    def __len__(self) -> int:
        return len(self.names)


def padded_shape(
    shapes: Sequence[Sequence[int]],
    *,
    buckets: Sequence[Sequence[int]] | None = None,
    multiple: int = 32,
    square_xy: bool = False,
) -> tuple[int, int, int]:
    """The common (W, L, H) that grids of the given shapes are padded to.

    Without ``buckets``: the element-wise maximum, each rounded up to ``multiple``
    (``square_xy`` then sets W = L = max(W, L), which lets rot90 run under jit). With
    ``buckets``: the smallest bucket (by voxel count, ties by list order) whose every axis is
    at least the maximum (and, with ``square_xy``, with W == L).

    Raises:
      ValueError: no shapes, bad ``multiple``, or no bucket fits (naming the largest shape).
    """
    if len(shapes) == 0:
        raise ValueError("padded_shape: empty batch")
    need = np.max(np.asarray(shapes, np.int64).reshape(len(shapes), 3), axis=0)
    if buckets is None:
        if not (isinstance(multiple, int | np.integer) and multiple >= 1):
            raise ValueError(f"padded_shape: multiple must be a positive integer, found {multiple!r}")
        out = -(-need // multiple) * multiple
        if square_xy:
            out[:2] = out[:2].max()
        return tuple(int(v) for v in out)
    candidates = []
    for order, bucket in enumerate(buckets):
        b = np.asarray(bucket, np.int64).reshape(-1)
        if b.shape != (3,) or (b < 1).any():
            raise ValueError(f"padded_shape: bucket {bucket!r} is not a (W, L, H) of positive integers")
        if (b >= need).all() and (not square_xy or b[0] == b[1]):
            candidates.append((int(np.prod(b)), order, tuple(int(v) for v in b)))
    if not candidates:
        raise ValueError(
            f"padded_shape: no bucket fits a grid of shape {tuple(int(v) for v in need)}"
            f"{' with W == L' if square_xy else ''}; buckets are {[tuple(b) for b in buckets]}"
        )
    return min(candidates)[2]


def _as_item(item, index: int):
    """LabelledGrid | (grid, boxes) | (grid, boxes, name) -> (grid (W,L,H,4), boxes (N,7), name)."""
    from nerfrpn_jax.data.layout import LabelledGrid

    if isinstance(item, LabelledGrid):
        return item.grid(), item.boxes, item.name
    if isinstance(item, tuple | list) and len(item) in (2, 3):
        grid, boxes = item[0], item[1]
        name = str(item[2]) if len(item) == 3 else ""
        return np.asarray(grid), boxes, name
    raise ValueError(
        f"pad_batch: item {index} must be a LabelledGrid or a (grid, boxes[, name]) tuple, "
        f"found {type(item).__name__}"
    )


def pad_batch(
    scenes_or_arrays,
    *,
    buckets: Sequence[Sequence[int]] | None = None,
    multiple: int = 32,
    max_boxes: int | None = None,
    square_xy: bool = False,
) -> Batch:
    """Pads scenes to one shape and stacks them.

    Args:
      scenes_or_arrays: a sequence of `LabelledGrid` objects or of ``(grid, boxes)`` /
        ``(grid, boxes, name)`` tuples with grid (W, L, H, 4) (R, G, B, alpha) and boxes
        (N, 7) in voxels.
      buckets: optional list of (W, L, H) shapes to choose from (see `padded_shape`).
      multiple: without buckets, pad each axis to a multiple of this.
      max_boxes: fixed box capacity G (for a fixed jit shape); None uses the batch's
        largest box count (at least 1).
      square_xy: make W == L (needed for rot90 augmentation under jit).

    Returns:
      a `Batch`.

    Raises:
      ValueError: an empty batch, a malformed grid or box array (naming the item), no
        fitting bucket, or more boxes in a scene than ``max_boxes``.
    """
    items = [_as_item(item, i) for i, item in enumerate(scenes_or_arrays)]
    if not items:
        raise ValueError("pad_batch: empty batch")
    grids, boxes_list, names = [], [], []
    for i, (grid, boxes, name) in enumerate(items):
        label = f"pad_batch: item {i}{f' ({name})' if name else ''}"
        if grid.ndim != 4 or grid.shape[-1] != GRID_CHANNELS:
            raise ValueError(f"{label}: grid must be (W, L, H, 4) = R, G, B, alpha; found {grid.shape}")
        boxes = np.asarray(boxes)
        boxes = np.zeros((0, BOX_DIM), np.float32) if boxes.size == 0 else boxes
        if boxes.ndim != 2:
            raise ValueError(f"{label}: boxes must be (N, 7), found {boxes.shape}")
        grids.append(grid)
        boxes_list.append(validate_boxes(boxes, name=f"{label}: boxes").astype(np.float32))
        names.append(name)

    shape = padded_shape(
        [g.shape[:3] for g in grids], buckets=buckets, multiple=multiple, square_xy=square_xy
    )
    counts = [len(b) for b in boxes_list]
    if max_boxes is None:
        capacity = max(1, max(counts))
    else:
        capacity = int(max_boxes)
        worst = int(np.argmax(counts))
        if counts[worst] > capacity:
            raise ValueError(
                f"pad_batch: item {worst}{f' ({names[worst]})' if names[worst] else ''} has {counts[worst]} "
                f"boxes, more than max_boxes={capacity}"
            )

    batch = len(items)
    grid_out = np.zeros((batch, *shape, GRID_CHANNELS), np.float32)
    mask = np.zeros((batch, *shape), bool)
    boxes_out = np.zeros((batch, capacity, BOX_DIM), np.float32)
    box_mask = np.zeros((batch, capacity), bool)
    sizes = np.zeros((batch, 3), np.int32)
    for i, (grid, boxes) in enumerate(zip(grids, boxes_list)):
        w, l, h = grid.shape[:3]
        grid_out[i, :w, :l, :h] = grid
        mask[i, :w, :l, :h] = True
        boxes_out[i, : len(boxes)] = boxes
        box_mask[i, : len(boxes)] = True
        sizes[i] = (w, l, h)
    return Batch(grid_out, mask, boxes_out, box_mask, sizes, tuple(names))
