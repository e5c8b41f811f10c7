"""Removing detected objects from a NeRF (the paper's scene-editing application).

The edit is a function of the field, not of a sampled grid: the chosen boxes (world
metres, yaw-oriented, enlarged by a margin) go into ``FieldConfig.removed_boxes``
(`nerfrpn_jax.nerf.edit`), where `field.geometry` zeroes the density. The parameters are
unchanged and nothing is retrained. `edit_field` writes:

* ``OUT/`` a run folder every ``nerfrpn nerf`` command accepts (``config.json`` whose field
  records the removed boxes, ``cameras.json``, an orbax checkpoint with the parameters and
  an occupancy grid recomputed from the edited field where the boxes touch it), plus
  ``edit.json`` (what was removed, from where);
* ``OUT/field.ingp``: an instant-ngp snapshot of the edited field. instant-ngp has no density
  mask: its MLP weights are the original ones, and the edit lives in the snapshot's density
  grid (computed from the edited field, so the removed boxes' cells are empty and
  instant-ngp's ray marching skips them; cells the box only partly covers keep the
  object's density there, at instant-ngp's 128^3 cell resolution);
* ``OUT/before_after.png``: RGB and depth renders of a few cameras before and after.

Proposal files are ``proposals.json`` of ``nerfrpn detect`` (`nerfrpn_jax.detect.proposals`):
``proposals[i].world`` is the box in metres, ``score`` its score; IDs are list positions
(the ``rank`` field).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.errors import MissingInputError
from nerfrpn_jax.boxes import BOX_DIM, axis_aligned_hull
from nerfrpn_jax.nerf import edit as edit_lib
from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import fit_config, occupancy, rays, run_folder, views
from nerfrpn_jax.nerf import step as nerf_step
from nerfrpn_jax.nerf.render import RenderConfig

EDIT_FILE = "edit.json"
SNAPSHOT_FILE = "field.ingp"
PICTURE_FILE = "before_after.png"
DEFAULT_MARGIN = 0.05  # metres added on every side of a removed box
OCCUPANCY_UPDATES = 8  # jittered field evaluations per occupancy cell


def read_proposals(path) -> tuple[np.ndarray, np.ndarray]:
    """(N, 7) world boxes (metres) and (N,) scores of a ``proposals.json``, in file order.

    Raises:
      ValueError: unreadable file, missing keys, or a proposal without a world box (naming it).
    """
    path = Path(path)
    try:
        record = json.loads(path.read_text())
        entries = record["proposals"]
        boxes = [e["world"] for e in entries]
        scores = np.asarray([float(e["score"]) for e in entries], np.float64)
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a proposals.json of `nerfrpn detect` ({type(e).__name__}: {e})") from e
    for i, b in enumerate(boxes):
        if b is None or len(b) != BOX_DIM or not all(v is not None and np.isfinite(v) for v in b):
            raise ValueError(f"{path}: proposal {i} has no world box (found {b}); the grid's x and y voxel "
                             "sizes must agree for yawed boxes in metres")
    return np.asarray(boxes, np.float64).reshape(-1, BOX_DIM), scores


def choose(scores, *, remove=None, score_above=None) -> np.ndarray:
    """Indices of the proposals to remove: the listed IDs, or every score > ``score_above``.

    Raises:
      ValueError: neither or both given, an ID out of range, or nothing selected.
    """
    n = len(scores)
    if (remove is None) == (score_above is None):
        raise ValueError("give exactly one of --remove IDS and --score-above S")
    if remove is not None:
        ids = np.asarray(sorted({int(i) for i in remove}), np.int64)
        bad = ids[(ids < 0) | (ids >= n)]
        if len(bad):
            raise ValueError(f"--remove {int(bad[0])}: the proposals file has IDs 0..{n - 1}")
    else:
        ids = np.flatnonzero(np.asarray(scores) > float(score_above))
    if len(ids) == 0:
        raise ValueError(f"no proposal selected (score_above {score_above}; best score "
                         f"{float(np.max(scores)) if n else 'none'})")
    return ids


def _cells_touching(grid: occupancy.OccupancyGrid, boxes_world) -> np.ndarray:
    """(G, G, G) bool: cells whose world box meets the axis-aligned hull of any box."""
    g = grid.occupied.shape[0]
    lo, hi = np.asarray(grid.bbox_min, np.float64), np.asarray(grid.bbox_max, np.float64)
    edges = [np.linspace(lo[a], hi[a], g + 1) for a in range(3)]
    touched = np.zeros((g, g, g), bool)
    for hull in np.asarray(axis_aligned_hull(np.asarray(boxes_world, np.float32)), np.float64).reshape(-1, 6):
        sel = [(edges[a][1:] >= hull[a]) & (edges[a][:-1] <= hull[3 + a]) for a in range(3)]
        touched |= sel[0][:, None, None] & sel[1][None, :, None] & sel[2][None, None, :]
    return touched


def field_occupancy(params, field_config, occ_config: occupancy.OccupancyConfig, bbox_min, bbox_max, *,
                    previous: occupancy.OccupancyGrid | None = None, boxes_world=None, seed: int = 0):
    """The occupancy grid of a field: per cell the max density of `OCCUPANCY_UPDATES` jittered
    evaluations (`occupancy.update` with decay 1 over every cell, from an empty grid).

    With ``previous`` and ``boxes_world``, only the cells touching the boxes are evaluated (the
    same way) and take the new values; the others keep the previous grid's (a fitted run's
    grid stays as trained).
    """
    if previous is not None:
        return _reevaluate_cells(params, field_config, occ_config, previous,
                                 _cells_touching(previous, boxes_world), seed)
    g = occ_config.resolution
    empty = occupancy.OccupancyGrid(jnp.zeros((g, g, g), jnp.float32), jnp.zeros((g, g, g), bool),
                                    jnp.zeros((g, g, g), jnp.float32), jnp.asarray(bbox_min, jnp.float32),
                                    jnp.asarray(bbox_max, jnp.float32))
    sweep = dataclasses.replace(occ_config, decay=1.0, update_fraction=1.0)
    step = jax.jit(lambda key, grid, p: occupancy.update(key, grid, p, field_config, sweep))
    fresh = empty
    for key in jax.random.split(jax.random.PRNGKey(seed), OCCUPANCY_UPDATES):
        fresh = step(key, fresh, params)
    return fresh


def _reevaluate_cells(params, field_config, occ_config, previous: occupancy.OccupancyGrid, cells, seed):
    """``previous`` with the cells where ``cells`` (G, G, G) bool is true set to the max density of
    `OCCUPANCY_UPDATES` jittered evaluations (``recent``: the last one), and ``occupied``
    recomputed as in `occupancy.update` (only those cells are evaluated, not the whole grid)."""
    g = previous.occupied.shape[0]
    flat = jnp.asarray(np.flatnonzero(cells), jnp.int32)
    if flat.size == 0:
        return previous
    ijk = jnp.stack(jnp.unravel_index(flat, (g, g, g)), axis=-1).astype(jnp.float32)
    lo, hi = jnp.asarray(previous.bbox_min, jnp.float32), jnp.asarray(previous.bbox_max, jnp.float32)

    @jax.jit
    def densities(key, p):
        points = lo + (ijk + jax.random.uniform(key, ijk.shape)) / g * (hi - lo)
        return field_lib.geometry(jax.lax.stop_gradient(p), field_config, points)[0]

    sigmas = [densities(key, params) for key in jax.random.split(jax.random.PRNGKey(seed), OCCUPANCY_UPDATES)]
    def scatter(grid, values):
        return jnp.asarray(grid).reshape(-1).at[flat].set(values).reshape(g, g, g)

    density = scatter(previous.density, jnp.max(jnp.stack(sigmas), axis=0))
    recent = scatter(previous.recent, sigmas[-1])
    threshold = jnp.minimum(occ_config.threshold, density.mean())
    return previous._replace(density=density, recent=recent, occupied=density > threshold)


def write_run(run_dir, config: dict, cameras: dict, params, grid: occupancy.OccupancyGrid, step: int,
              train_config) -> Path:
    """Writes a run folder of `nerfrpn nerf fit` (`nerfrpn_jax.nerf.run_folder`) (``config.json`` last, so a folder
    without it is never taken for a run): the checkpoint holds ``params``, ``grid`` and a
    fresh optimizer state (an edited field is not trained further from its moments)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    field_config = field_lib.FieldConfig.from_dict(config["field"])
    fresh = nerf_step.init_state(jax.random.PRNGKey(0), field_config, train_config)
    state = fresh._replace(step=jnp.asarray(step, jnp.int32), params=jax.tree.map(jnp.asarray, params))
    run_folder.save_checkpoint(str(run_dir), state, grid)
    files.write_json(run_dir / run_folder.CAMERAS_FILE, cameras)
    files.write_json(run_dir / run_folder.CONFIG_FILE, config)
    return run_dir


def render_views(params, field_config, grid, cameras: rays.Cameras, indices, render_config, background):
    """[(rgb (H, W, 3), depth (H, W) metres along the ray)] of the cameras at ``indices``."""
    chunk = min(8192, cameras.width * cameras.height)
    return [views.render_image(params, grid, cameras, int(i), field_config, render_config, background, chunk)
            for i in indices]


def _depth_image(depth, far: float) -> np.ndarray:
    grey = np.clip(1.0 - np.asarray(depth) / max(far, 1e-6), 0.0, 1.0)
    return np.repeat(grey[..., None], 3, axis=-1)


def before_after_picture(before, after) -> np.ndarray:
    """(H * V, 4 W + gaps, 3) uint8: per view a row of RGB before, RGB after, depth before,
    depth after (depth as grey, near = white, shared scale)."""
    far = max(float(np.max(d)) for _, d in before + after)
    rows = []
    for (rgb0, d0), (rgb1, d1) in zip(before, after):
        tiles = [np.clip(rgb0, 0, 1), np.clip(rgb1, 0, 1), _depth_image(d0, far), _depth_image(d1, far)]
        gap = np.ones((rgb0.shape[0], 2, 3))
        rows.append(np.concatenate([t for tile in tiles for t in (tile, gap)][:-1], axis=1))
        rows.append(np.ones((2, rows[-1].shape[1], 3)))
    return np.round(np.concatenate(rows[:-1], axis=0) * 255).astype(np.uint8)


@dataclasses.dataclass
class EditSource:
    """A field to edit with what a run folder needs.

    Attributes:
      params, field_config: the field.
      config: the ``config.json`` dict of the run folder to write (its "field" is replaced).
      cameras: the ``cameras.json`` dict; ``cameras["all"]`` gives the views to render.
      grid: the occupancy grid, or None to compute it from the field.
      step: the checkpoint step.
      train_config, render_config, occupancy_config: the run's configs.
      source: where it came from (for edit.json).
    """

    params: dict
    field_config: object
    config: dict
    cameras: dict
    grid: occupancy.OccupancyGrid | None
    step: int
    train_config: object
    render_config: object
    occupancy_config: occupancy.OccupancyConfig
    source: str


def source_from_run(run_dir) -> EditSource:
    """A `nerfrpn nerf fit` run folder (or an edited one) as an `EditSource`."""
    run_dir = str(run_dir)
    if not os.path.isdir(run_dir):
        raise MissingInputError(f"{run_dir}: NeRF run folder not found")
    run = run_folder.load_run(run_dir)
    config = json.loads(Path(run_dir, run_folder.CONFIG_FILE).read_text())
    cameras = json.loads(Path(run_dir, run_folder.CAMERAS_FILE).read_text())
    occ = occupancy.OccupancyConfig(**config["occupancy"])
    return EditSource(run.params, run.field_config, config, cameras, run.grid, run.step, run.train_config,
                      run.render_config, occ, f"nerf run {run_dir} (step {run.step})")


def fresh_run_config(field_config, bbox_min, bbox_max, *, source: str, render_config=None,
                     occupancy_config=None, train_config=None) -> dict:
    """The ``config.json`` dict of a run folder for a field that was not fitted by
    `nerfrpn nerf fit` (an imported snapshot, a field built from an oracle grid)."""
    render_config = render_config or dataclasses.replace(
        fit_config.DEFAULT_RENDER, n_samples=fit_config.EVAL_SAMPLES_PER_RAY, sample_budget=0)
    return {
        "field": field_config.to_dict(),
        "render": dataclasses.asdict(render_config),
        "train_render": dataclasses.asdict(render_config),
        "occupancy": dataclasses.asdict(occupancy_config or fit_config.DEFAULT_OCCUPANCY),
        "train": dataclasses.asdict(train_config or fit_config.TrainConfig()),
        "scene": {"data": "", "json": "", "bbox_min": np.asarray(bbox_min, np.float64).tolist(),
                  "bbox_max": np.asarray(bbox_max, np.float64).tolist(), "bbox_source": source},
    }


def cameras_record(cameras: rays.Cameras, data_dir: str = "") -> dict:
    """The ``cameras.json`` dict with every camera both training and "all" views."""
    return {"train": cameras.to_dict(), "test": cameras.subset(np.zeros(0, np.int64)).to_dict(),
            "all": cameras.to_dict(), "test_indices": [], "data_dir": data_dir}


def ring_cameras(bbox_min, bbox_max, n: int = 4, size: int = 128):
    """`nerfrpn_jax.nerf.rays.Cameras` on a ring around a world box (metres), looking at its
    centre from above (70 degree field of view)."""
    from nerfrpn_jax.data.synth.cameras import Intrinsics, look_at

    lo, hi = np.asarray(bbox_min, np.float64), np.asarray(bbox_max, np.float64)
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) * 0.75
    intr = Intrinsics.from_fov(size, size, 70.0)
    c2w = np.stack([look_at(centre + radius * np.array([np.cos(a), np.sin(a), 0.6]), centre)
                    for a in np.arange(n) * 2 * np.pi / n])
    ones = np.ones(n)
    return rays.Cameras(c2w, ones * intr.fl_x, ones * intr.fl_y, ones * intr.cx, ones * intr.cy, size, size,
                        [f"ring_{i}" for i in range(n)])


def source_from_ngp(snapshot, cameras: rays.Cameras | None = None, data_dir: str = "") -> EditSource:
    """An instant-ngp snapshot as an `EditSource`: the scene box is the field's cube, the
    render and occupancy configs are `nerfrpn_jax.nerf.fit_config`'s defaults; the cameras are
    the capture's when given, else `ring_cameras` around the cube."""
    from nerfrpn_jax.nerf import ngp_snapshot

    snapshot = str(snapshot)
    if not os.path.isfile(snapshot):
        raise MissingInputError(f"{snapshot}: instant-ngp snapshot not found")
    snap = ngp_snapshot.import_snapshot(snapshot)
    lo, hi = snap.field_config.frame.world_aabb()
    cameras = ring_cameras(lo, hi) if cameras is None else cameras
    config = fresh_run_config(snap.field_config, lo, hi, source=f"instant-ngp snapshot {snapshot}")
    occ = occupancy.OccupancyConfig(**config["occupancy"])
    render_config = RenderConfig(**config["render"])
    return EditSource(snap.params, snap.field_config, config, cameras_record(cameras, data_dir), None, 0,
                      fit_config.TrainConfig(), render_config, occ, f"instant-ngp snapshot {snapshot}")


@dataclasses.dataclass
class EditResult:
    """What `edit_field` wrote and rendered.

    Attributes:
      record: the ``edit.json`` dict.
      field_config: the edited field's config (``removed_boxes`` set).
      grid: the edited field's occupancy grid.
      before, after: [(rgb (H, W, 3), depth (H, W) metres along the ray)] per rendered view.
    """

    record: dict
    field_config: object
    grid: occupancy.OccupancyGrid
    before: list
    after: list


def edit_field(source: EditSource, boxes_world, out_dir, *, margin: float = DEFAULT_MARGIN,
               views=3, removed_ids=None, snapshot: bool = True) -> EditResult:
    """Removes ``boxes_world`` (B, 7) metres grown by ``margin`` metres from the field of
    ``source`` and writes ``out_dir`` (module doc). ``views``: how many cameras (spread over
    ``cameras["all"]``) to render, or their indices; ``removed_ids`` go into edit.json."""
    out_dir = Path(out_dir)
    lo = np.asarray(source.config["scene"]["bbox_min"], np.float64)
    hi = np.asarray(source.config["scene"]["bbox_max"], np.float64)
    before_grid = source.grid
    if before_grid is None:
        before_grid = field_occupancy(source.params, source.field_config, source.occupancy_config, lo, hi)
    edited = edit_lib.remove_boxes(source.field_config, boxes_world, margin)
    added = np.asarray(edited.removed_boxes[len(source.field_config.removed_boxes):], np.float64)
    after_grid = field_occupancy(source.params, edited, source.occupancy_config, lo, hi,
                                 previous=before_grid, boxes_world=added)
    config = {**source.config, "field": edited.to_dict()}
    write_run(out_dir, config, source.cameras, source.params, after_grid, source.step, source.train_config)

    cameras = rays.Cameras.from_dict(source.cameras["all"])
    if isinstance(views, int):
        count = max(1, min(views, len(cameras)))
        indices = np.unique(np.linspace(0, len(cameras) - 1, count).round().astype(int))
    else:
        indices = np.asarray(views, np.int64)
    background = tuple(source.train_config.background)
    before = render_views(source.params, source.field_config, before_grid, cameras, indices,
                          source.render_config, background)
    after = render_views(source.params, edited, after_grid, cameras, indices, source.render_config,
                         background)
    files.save_png(out_dir / PICTURE_FILE, before_after_picture(before, after))
    record = {
        "source": source.source,
        "removed_ids": None if removed_ids is None else [int(i) for i in removed_ids],
        "boxes_world": np.asarray(boxes_world, np.float64).reshape(-1, BOX_DIM).tolist(),
        "margin_m": float(margin),
        "removed_boxes_world": added.tolist(),
        "box_format": "x, y, z, w, l, h, theta (metres, radians; yaw about +z counter-clockwise)",
        "rendered_views": [int(i) for i in indices],
        "picture": PICTURE_FILE,
        "picture_layout": "per view: RGB before, RGB after, depth before, depth after",
    }
    if snapshot:
        from nerfrpn_jax.nerf import ngp_snapshot

        ngp_snapshot.export_snapshot(str(out_dir / SNAPSHOT_FILE), source.params, edited)
        record["snapshot"] = SNAPSHOT_FILE
        record["snapshot_note"] = ("instant-ngp has no density mask: the edit is in the snapshot's density "
                                   "grid (128^3 cells), the MLP weights are the original ones")
    files.write_json(out_dir / EDIT_FILE, record)
    return EditResult(record, edited, after_grid, before, after)
