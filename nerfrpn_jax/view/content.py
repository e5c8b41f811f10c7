"""What `nerfrpn view` shows, read and checked, in WORLD metres of the grid's frame.

* the grid's voxels with alpha > ``min_alpha`` as points at their centres, in their RGB
  (`ViewContent.points_world`, ``colours``, ``alpha``; at most ``max_points``, an evenly
  seeded subsample);
* ground-truth boxes from the dataset's ``obb/NAME.npy`` next to ``features/NAME.npz``
  (`nerfrpn_jax.data.layout`), with the categories of ``labels/NAME.json`` when present;
* proposals from a ``proposals.json`` of `nerfrpn_jax.detect.proposals.save_proposals` (its
  grid frame must be the features file's) or from a detector checkpoint run on the grid;
  an entry's optional ``"category"`` is shown as its label;
* the training and held-out cameras of a ``nerfrpn nerf fit`` run folder (``cameras.json``).

Boxes follow `nerfrpn_jax.boxes`: (x, y, z, w, l, h, theta), centre, full sizes, yaw about
+z counter-clockwise; they are kept in voxels of the grid and in metres (the world form needs
equal x and y voxel sizes, `GridFrame.voxel_to_world_boxes`). Cameras are stored with OpenCV
axes (x right, y down, +z forward), the convention of viser's frusta; ``cameras.json`` has
OpenGL axes (x right, y up, looking along -z).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.errors import MissingInputError
from nerfrpn_jax.boxes import BOX_DIM, GridFrame

# OpenGL camera axes (x right, y up, -z forward) -> OpenCV (x right, y down, +z forward).
GL_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclasses.dataclass
class BoxSet:
    """Oriented boxes of one kind, best first for proposals.

    Attributes:
      boxes_voxel: (N, 7) float64 in voxels of the grid.
      boxes_world: (N, 7) float64 in metres of the grid's world frame.
      scores: (N,) float64 descending, or None (ground truth).
      categories: N category names, or None when unknown.
      source: the file (or checkpoint) they came from.
    """

    boxes_voxel: np.ndarray
    boxes_world: np.ndarray
    scores: np.ndarray | None = None
    categories: list[str] | None = None
    source: str = ""

    def __len__(self) -> int:
        return len(self.boxes_voxel)


@dataclasses.dataclass
class CameraSet:
    """Pinhole cameras of a capture.

    Attributes:
      c2w: (N, 4, 4) float64 camera-to-world with OpenCV axes, metres.
      fov_y: (N,) vertical field of view, radians.
      aspect: image width / height.
      held_out: (N,) bool, True for the run's held-out (test) views.
      names: (N,) frame file names.
    """

    c2w: np.ndarray
    fov_y: np.ndarray
    aspect: float
    held_out: np.ndarray
    names: list[str]

    def __len__(self) -> int:
        return len(self.c2w)


@dataclasses.dataclass
class ViewContent:
    """Everything the viewer draws (module doc).

    Attributes:
      name: scene name.
      frame: the grid's world <-> voxel map.
      points_world: (P, 3) float32 voxel centres, metres.
      colours: (P, 3) uint8 their RGB.
      alpha: (P,) float32 their opacity, all > the ``min_alpha`` they were read with.
      gt, proposals: the boxes, or None when not asked for.
      cameras: the run's cameras, or None.
      density_mode: the density convention the features file was read with.
    """

    name: str
    frame: GridFrame
    points_world: np.ndarray
    colours: np.ndarray
    alpha: np.ndarray
    gt: BoxSet | None = None
    proposals: BoxSet | None = None
    cameras: CameraSet | None = None
    density_mode: str = ""


def load_content(
    features,
    *,
    density: str | None = None,
    gt: bool = False,
    proposals=None,
    checkpoint=None,
    nerf_run=None,
    min_alpha: float = 0.05,
    max_points: int = 300_000,
    max_proposals: int = 200,
    seed: int = 0,
) -> ViewContent:
    """Reads what the viewer shows (module doc).

    Args:
      features: a features ``.npz`` (released layout).
      density: its density convention (None: as recorded in the file).
      gt: also read the ground truth (the dataset's obb file must exist).
      proposals: a ``proposals.json`` path, or None.
      checkpoint: run the learned detector instead: a training workdir or step folder, or
        ``"shipped"`` for the shipped model; None: no detection. Not with ``proposals``.
      nerf_run: a ``nerfrpn nerf fit`` run folder whose cameras to show, or None.
      min_alpha: keep voxels with alpha above this (the viewer's slider starts here).
      max_points: at most this many points (seeded subsample).
      max_proposals: keep the best this many proposals.
      seed: subsampling seed.

    Raises:
      FileNotFoundError: a missing file or folder.
      ValueError: bad input (named), e.g. ``--gt`` outside a dataset, a proposals file of
        another grid, x and y voxel sizes that differ.
    """
    from nerfrpn_jax.data import layout
    from nerfrpn_jax.detect import sources

    if proposals is not None and checkpoint is not None:
        raise ValueError("give proposals (a proposals.json) or a checkpoint to detect with, not both")
    path = Path(features)
    where = layout.scene_location(path)
    in_dataset = where is not None and layout.obb_path(*where).is_file()
    if gt and not in_dataset:
        expected = layout.obb_path(*where) if where else "ROOT/obb/NAME.npy for a file ROOT/features/NAME.npz"
        raise ValueError(f"{path}: --gt: no ground truth for this file: expected {expected} "
                         "(released layout)")
    scene = (layout.load_scene(where[0], where[1], density=density) if in_dataset
             else layout.load_features(path, density=density))
    frame = scene.frame
    try:
        frame.voxel_to_world_boxes(np.zeros((1, BOX_DIM)))  # raises for unequal x and y voxel sizes
    except ValueError as e:
        raise ValueError(f"{path}: the viewer draws boxes in metres, which this grid cannot give: {e}") from e

    points, colours, alpha = occupied_points(scene.rgb, scene.alpha, frame, min_alpha, max_points, seed)
    content = ViewContent(scene.name, frame, points, colours, alpha, density_mode=scene.density_mode)
    if gt:
        content.gt = box_set(frame, scene.boxes, categories=scene.categories,
                             source=str(layout.obb_path(*where)))
    if proposals is not None:
        content.proposals = read_proposals(proposals, frame, str(path), max_proposals)
    elif checkpoint is not None:
        grid_input = sources.GridInput(scene.name, scene.grid(), frame, scene.density_mode,
                                       scene.boxes if in_dataset else None, str(path))
        content.proposals = detect_proposals(grid_input, checkpoint, max_proposals)
    if nerf_run is not None:
        content.cameras = read_run_cameras(nerf_run)
    return content


def occupied_points(rgb, alpha, frame: GridFrame, min_alpha: float, max_points: int, seed: int = 0):
    """Voxel centres (metres) with alpha > ``min_alpha``: (P, 3) float32 points, (P, 3) uint8
    colours, (P,) float32 alpha; at most ``max_points`` (seeded subsample, in grid order)."""
    alpha = np.asarray(alpha, np.float32)
    idx = np.argwhere(alpha > min_alpha)
    if len(idx) > max_points:
        keep = np.random.default_rng(seed).choice(len(idx), max_points, replace=False)
        idx = idx[np.sort(keep)]
    ijk = tuple(idx.T)
    points = np.asarray(frame.voxel_to_world_points(idx.astype(np.float64) + 0.5), np.float32)
    colours = np.round(np.clip(np.asarray(rgb, np.float32)[ijk], 0.0, 1.0) * 255).astype(np.uint8)
    return points.reshape(-1, 3), colours.reshape(-1, 3), alpha[ijk].reshape(-1)


def box_set(frame: GridFrame, boxes_voxel, *, scores=None, categories=None, source: str = "") -> BoxSet:
    """A `BoxSet` from (N, 7) voxel boxes of ``frame``."""
    voxel = np.asarray(boxes_voxel, np.float64).reshape(-1, BOX_DIM)
    world = np.asarray(frame.voxel_to_world_boxes(voxel), np.float64) if len(voxel) else voxel.copy()
    return BoxSet(voxel, world, None if scores is None else np.asarray(scores, np.float64).reshape(-1),
                  None if categories is None else [str(c) for c in categories], source)


def _frame_matches(record: dict, frame: GridFrame) -> bool:
    res = tuple(int(v) for v in record["resolution"])
    lo, hi = np.asarray(record["bbox_min_m"], np.float64), np.asarray(record["bbox_max_m"], np.float64)
    tol = 1e-6 * float(np.max(np.asarray(frame.bbox_max) - np.asarray(frame.bbox_min)))
    return (res == frame.resolution and np.allclose(lo, frame.bbox_min, rtol=0, atol=tol)
            and np.allclose(hi, frame.bbox_max, rtol=0, atol=tol))


def read_proposals(path, frame: GridFrame, features: str = "the features file",
                   max_proposals: int = 200) -> BoxSet:
    """Reads a ``proposals.json`` (`nerfrpn_jax.detect.proposals`) detected on ``frame``'s
    grid; keeps the best ``max_proposals`` by score."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"{path}: proposals file not found")
    record = files.read_json(path, "proposals file")
    if not isinstance(record, dict) or not isinstance(record.get("proposals"), list) or "frame" not in record:
        raise ValueError(f"{path}: expected a proposals.json of `nerfrpn detect` (keys frame, proposals)")
    try:
        same = _frame_matches(record["frame"], frame)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: key frame: expected resolution, bbox_min_m, bbox_max_m ({e})") from e
    if not same:
        f = record["frame"]
        raise ValueError(
            f"{path}: detected on another grid (resolution {f['resolution']}, bbox {f['bbox_min_m']} .. "
            f"{f['bbox_max_m']}) than {features} (resolution {list(frame.resolution)}, bbox "
            f"{list(frame.bbox_min)} .. {list(frame.bbox_max)})"
        )
    entries = record["proposals"]
    boxes, scores, categories = [], [], []
    for i, entry in enumerate(entries):
        try:
            box = np.asarray(entry["voxel"], np.float64)
            score = float(entry["score"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: proposals[{i}]: expected keys voxel (7 numbers) and score "
                             f"({e})") from e
        if box.shape != (BOX_DIM,) or not np.isfinite(box).all() or not np.isfinite(score):
            raise ValueError(f"{path}: proposals[{i}]: voxel must be 7 finite numbers and score finite, "
                             f"found {entry['voxel']!r}, {entry['score']!r}")
        boxes.append(box)
        scores.append(score)
        categories.append(entry.get("category"))
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")[:max_proposals]
    has_categories = any(c is not None for c in categories)
    return box_set(frame, np.asarray(boxes, np.float64).reshape(-1, BOX_DIM)[order],
                   scores=np.asarray(scores, np.float64)[order],
                   categories=[str(categories[i] or "") for i in order] if has_categories else None,
                   source=str(path))


def detect_proposals(grid_input, checkpoint, max_proposals: int = 200) -> BoxSet:
    """Runs the learned detector (`nerfrpn_jax.detect.inference`) on a `GridInput`;
    ``checkpoint`` ``"shipped"`` means the shipped model."""
    from nerfrpn_jax.detect.inference import ModelMethod
    from nerfrpn_jax.train.trained_model import load_model

    model = load_model(None if str(checkpoint) == "shipped" else checkpoint)
    found = ModelMethod(model).detect(grid_input).top(max_proposals)
    return box_set(grid_input.frame, found.boxes, scores=found.scores, source=model.path)


def read_run_cameras(run_dir) -> CameraSet:
    """The training then held-out cameras of a ``nerfrpn nerf fit`` run folder."""
    from nerfrpn_jax.nerf.rays import Cameras
    from nerfrpn_jax.nerf.run_folder import CAMERAS_FILE

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise MissingInputError(f"{run_dir}: NeRF run folder not found")
    path = run_dir / CAMERAS_FILE
    if not path.is_file():
        raise MissingInputError(f"{path}: not found ({run_dir} is not a `nerfrpn nerf fit` run folder)")
    record = files.read_json(path, "cameras file")
    try:
        sets = [Cameras.from_dict(record[k]) for k in ("train", "test")]
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: expected keys train and test with c2w, fx, fy, cx, cy, width, height, "
                         f"names ({e})") from e
    c2w = np.concatenate([c.c2w for c in sets]).reshape(-1, 4, 4).copy()
    c2w[:, :3, :3] = c2w[:, :3, :3] @ GL_TO_CV
    fy = np.concatenate([c.fy for c in sets])
    height = sets[0].height if len(sets[0]) else sets[1].height
    width = sets[0].width if len(sets[0]) else sets[1].width
    return CameraSet(c2w, 2.0 * np.arctan(0.5 * height / fy), width / max(height, 1),
                     np.concatenate([np.zeros(len(sets[0]), bool), np.ones(len(sets[1]), bool)]),
                     [n for c in sets for n in c.names])
