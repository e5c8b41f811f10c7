"""The inputs `nerfrpn detect` accepts, as grids or as fields to sample.

* `grid_from_features`: a features ``.npz`` of the released layout (rgbsigma, bbox_min,
  bbox_max, ...). Inside a dataset (``ROOT/features/NAME.npz`` with ``ROOT/obb/NAME.npy``)
  the scene is read by `nerfrpn_jax.data.layout.load_scene` and brings its ground truth;
  a file on its own is read with the same checks and has none.
* `field_from_run`: a run folder of ``nerfrpn nerf fit`` (latest checkpoint).
* `field_from_ngp`: an instant-ngp snapshot (``.msgpack`` / ``.ingp``) via the importer
  of `nerfrpn_jax.nerf.ngp_snapshot` (box: `nerfrpn_jax.nerf.grid_export.occupied_box`).

A field is sampled on a `GridFrame`: the run's scene box (or the snapshot's occupied
box) at ``max_res`` voxels on the longest side (`nerfrpn_jax.nerf.sampler.grid_for_box`),
or voxel for voxel the grid of a reference features file (``bbox_from``), whose ground
truth then comes along when it lies in a dataset.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from nerfrpn_jax.errors import MissingInputError
from nerfrpn_jax.boxes import GridFrame


@dataclasses.dataclass
class GridInput:
    """A grid to detect in.

    Attributes:
      name: scene name (file stem).
      grid: (W, L, H, 4) float32: R, G, B in [0, 1] and alpha in [0, 1].
      frame: world (metres) <-> voxel map.
      density_mode: the convention the density was stored in.
      gt_boxes: (G, 7) float32 voxel boxes, or None when unknown.
      source: where it came from (for the report).
    """

    name: str
    grid: np.ndarray
    frame: GridFrame
    density_mode: str
    gt_boxes: np.ndarray | None = None
    source: str = ""

    @property
    def alpha(self) -> np.ndarray:
        return self.grid[..., 3]


@dataclasses.dataclass
class FieldInput:
    """A radiance field and the grid to sample it on (`nerfrpn_jax.nerf.sampler`).

    Attributes:
      name: scene name.
      params, field_config: the field (`nerfrpn_jax.nerf.field`).
      frame: the sampling grid.
      directions: (D, 3) unit view directions RGB is averaged over.
      delta: alpha = 1 - exp(-sigma * delta), field units.
      gt_boxes: (G, 7) voxel boxes of ``frame``, or None.
      source: where it came from.
    """

    name: str
    params: object
    field_config: object
    frame: GridFrame
    directions: np.ndarray
    delta: float = 0.01
    gt_boxes: np.ndarray | None = None
    source: str = ""


def grid_from_features(path, density: str | None = None) -> GridInput:
    """A features .npz as a `GridInput` (module doc).

    Args:
      path: the file.
      density: density convention (`nerfrpn_jax.data.DENSITY_MODES`); None uses the mode
        the file records (the released data records none, so there it is required).

    Raises:
      MissingFileError: the file does not exist.
      DatasetError (a ValueError): a missing key, bad shape or values, an unknown or
        disagreeing density mode; the message names the file.
    """
    from nerfrpn_jax.data import layout

    path = Path(path)
    if not path.is_file():
        raise layout.MissingFileError(f"{path}: features file not found")
    where = layout.scene_location(path)
    if where is not None and layout.obb_path(*where).is_file():
        scene = layout.load_scene(where[0], where[1], density=density)
        return GridInput(scene.name, scene.grid(), scene.frame, scene.density_mode, scene.boxes, str(path))

    scene = layout.load_features(path, density=density)
    return GridInput(scene.name, scene.grid(), scene.frame, scene.density_mode, None, str(path))


def reference_grid(path) -> tuple[GridFrame, np.ndarray | None]:
    """The GridFrame of a features file (`layout.read_grid_frame`), and its ground truth when
    it lies in a dataset with an obb file."""
    from nerfrpn_jax.data import layout

    frame = layout.read_grid_frame(path)
    where = layout.scene_location(path)
    gt = None
    if where is not None and layout.obb_path(*where).is_file():
        gt = layout.load_ground_truth(*where, frame.resolution)[0]
    return frame, gt


def _sampling_grid(default_box, max_res: int, bbox_from) -> tuple[GridFrame, np.ndarray | None]:
    from nerfrpn_jax.nerf import sampler

    if bbox_from:
        return reference_grid(bbox_from)
    return sampler.grid_for_box(default_box[0], default_box[1], max_res), None


def field_from_run(run_dir, *, max_res: int = 160, bbox_from=None, max_directions: int = 32) -> FieldInput:
    """A `nerfrpn nerf fit` run as a `FieldInput` (grid: the run's scene box at
    ``max_res``, or the grid of ``bbox_from``)."""
    from nerfrpn_jax.nerf import run_folder, sampler

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise MissingInputError(f"{run_dir}: NeRF run folder not found")
    run = run_folder.load_run(str(run_dir))
    frame, gt = _sampling_grid((run.bbox_min, run.bbox_max), max_res, bbox_from)
    directions = sampler.view_directions(run.train_cameras.forward, max_directions)
    name = Path(bbox_from).stem if bbox_from else run_dir.name
    return FieldInput(name, run.params, run.field_config, frame, directions, gt_boxes=gt,
                      source=f"nerf run {run_dir} (step {run.step})")


def field_from_ngp(snapshot, *, max_res: int = 160, bbox_from=None, num_directions: int = 32) -> FieldInput:
    """An instant-ngp snapshot as a `FieldInput` (grid: the snapshot's occupied box at
    ``max_res``, or the grid of ``bbox_from``; RGB averaged over directions on a sphere)."""
    from nerfrpn_jax.nerf import ngp_snapshot, sampler
    from nerfrpn_jax.nerf.grid_export import occupied_box

    snapshot = Path(snapshot)
    if not snapshot.is_file():
        raise MissingInputError(f"{snapshot}: instant-ngp snapshot not found")
    snap = ngp_snapshot.import_snapshot(str(snapshot))
    frame, gt = _sampling_grid(occupied_box(snap), max_res, bbox_from)
    name = Path(bbox_from).stem if bbox_from else snapshot.name.split(".")[0]
    return FieldInput(name, snap.params, snap.field_config, frame, sampler.sphere_directions(num_directions),
                      gt_boxes=gt, source=f"instant-ngp snapshot {snapshot}")


def sample_field(field: FieldInput) -> GridInput:
    """Samples a field on its grid (one jit-compiled graph; alpha by the paper's formula)."""
    import jax

    from nerfrpn_jax.nerf import sampler

    fn = jax.jit(lambda p: sampler.sample_grid(p, field.field_config, field.frame, field.directions,
                                               density_out="alpha", delta=field.delta))
    grid = np.asarray(fn(field.params), np.float32)
    return GridInput(field.name, grid, field.frame, "alpha", field.gt_boxes, field.source)
