"""A NeRF run folder (``RUN_DIR``): what `nerfrpn_jax.nerf.fit.fit` writes and `load_run` reads.

* ``config.json``: field, render, occupancy and training configs, the scene box;
* ``cameras.json``: the training and held-out cameras (render and sample need no images);
* ``checkpoints/<step>/``: orbax checkpoints of params, optimizer state and occupancy grid;
* ``metrics.json``: held-out PSNR and timing, written at the end of a fit.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import threading
from typing import Optional

import jax
import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import occupancy, rays, render
from nerfrpn_jax.nerf.fit_config import TrainConfig
from nerfrpn_jax.nerf.step import TrainState, init_state

CONFIG_FILE = "config.json"
CAMERAS_FILE = "cameras.json"
METRICS_FILE = "metrics.json"
CHECKPOINT_DIR = "checkpoints"


def write_config(
    run_dir: str, scene_dir: str, scene, *, field_config: field_lib.FieldConfig,
    render_config: render.RenderConfig, train_render_config: render.RenderConfig,
    occupancy_config: occupancy.OccupancyConfig, train_config: TrainConfig,
) -> None:
    """RUN_DIR/config.json: the configs (``render_config`` renders, ``train_render_config``
    was the train step's) and the scene (``scene_dir``, its transforms file and box)."""
    cfg = {
        "field": field_config.to_dict(),
        "render": dataclasses.asdict(render_config),
        "train_render": dataclasses.asdict(train_render_config),
        "occupancy": dataclasses.asdict(occupancy_config),
        "train": dataclasses.asdict(train_config),
        "scene": {
            "data": os.path.abspath(scene_dir),
            "json": scene.path,
            "bbox_min": scene.bbox_min.tolist(),
            "bbox_max": scene.bbox_max.tolist(),
            "bbox_source": scene.bbox_source,
        },
    }
    files.write_json(os.path.join(run_dir, CONFIG_FILE), cfg)


def write_cameras(run_dir: str, scene) -> None:
    """RUN_DIR/cameras.json: the scene's train, test and all cameras, the held-out indices."""
    files.write_json(
        os.path.join(run_dir, CAMERAS_FILE),
        {
            "train": scene.train.cameras.to_dict(),
            "test": scene.test.cameras.to_dict(),
            "all": scene.all_cameras.to_dict(),
            "test_indices": [int(i) for i in scene.test_indices],
            "data_dir": os.path.dirname(os.path.abspath(scene.path)),
        },
    )


def write_metrics(run_dir: str, metrics: dict) -> None:
    """RUN_DIR/metrics.json."""
    files.write_json(os.path.join(run_dir, METRICS_FILE), metrics)


def _checkpointer(run_dir: str, owner: int):
    """An orbax manager of RUN_DIR/checkpoints/ that only process ``owner`` takes part in: its
    barriers, directory creation and commit are this process's alone (orbax skips a sync
    whose process set is {this process}), so no other process of the job waits for it."""
    import orbax.checkpoint as ocp

    local = ocp.options.MultiprocessingOptions(primary_host=owner, active_processes={owner})
    options = ocp.CheckpointManagerOptions(max_to_keep=2, enable_async_checkpointing=False,
                                           multiprocessing_options=local)
    return ocp.CheckpointManager(os.path.abspath(os.path.join(run_dir, CHECKPOINT_DIR)), options=options,
                                 item_handlers=ocp.StandardCheckpointHandler(multiprocessing_options=local))


_SAVE_LOCK = threading.Lock()


@contextlib.contextmanager
def _as_process_zero():
    """While saving a run folder in a multi-process job, orbax's process index reads 0.

    Why (orbax-checkpoint 0.12.13; no supported option covers it): a run folder belongs to one
    process (`nerf fit-many` gives each process its own scenes), and orbax has no mode for a
    process-local checkpoint in a multi-process job. Its options pick who coordinates
    (``MultiprocessingOptions(primary_host, active_processes)``, used by `_checkpointer`), but
    the numpy, scalar and string type handlers write their data only where
    ``multihost.process_index() == 0`` (hard-coded in ``_src/serialization/type_handlers.py``),
    and the jax.Array handler refuses fully addressable (process-local) arrays when
    ``jax.process_count() > 1``. Without this, process 1 writes a checkpoint that is committed
    (commit_success.txt) but holds no arrays, and its restore fails. Reading needs no patch:
    `load_run` restores with ``primary_host = active_processes = {this process}``.

    Scope: saves only (`save_checkpoint`), synchronous (async checkpointing off, waited for
    inside), the real function restored in ``finally``. Thread safety: the attribute is
    process-global, so another thread using orbax during a save would also see index 0; saves
    are serialised by a lock, and fit-many runs no other orbax work meanwhile. A no-op with one
    process.
    """
    if jax.process_count() == 1:
        yield
        return
    from orbax.checkpoint._src.multihost import multihost

    with _SAVE_LOCK:
        real = multihost.process_index
        multihost.process_index = lambda: 0
        try:
            yield
        finally:
            multihost.process_index = real


def save_checkpoint(run_dir: str, state: TrainState, grid: occupancy.OccupancyGrid) -> None:
    """RUN_DIR/checkpoints/<step>/: state and occupancy grid (the newest two are kept)."""
    import orbax.checkpoint as ocp

    # Host copies: orbax refuses process-local device arrays in a multi-process job.
    tree = jax.device_get(
        {"step": state.step, "params": state.params, "opt_state": state.opt_state, "grid": grid._asdict()}
    )
    with _as_process_zero(), _checkpointer(run_dir, owner=0) as manager:
        manager.save(int(state.step), args=ocp.args.StandardSave(tree), force=True)
        manager.wait_until_finished()


def restore_checkpoint(run_dir: str, target, step: Optional[int] = None):
    """(step, tree) of RUN_DIR/checkpoints/<step> (default the latest; step None and tree None
    when there is none) with the structure and dtypes of ``target`` (abstract arrays), on this
    process alone."""
    import orbax.checkpoint as ocp

    with _checkpointer(run_dir, owner=jax.process_index()) as manager:
        step = manager.latest_step() if step is None else step
        if step is None:
            return None, None
        return step, manager.restore(step, args=ocp.args.StandardRestore(target))


@dataclasses.dataclass
class Run:
    """A trained field loaded from a run folder."""

    field_config: field_lib.FieldConfig
    render_config: render.RenderConfig  # rendering (evaluation)
    train_config: TrainConfig
    params: field_lib.Params
    grid: occupancy.OccupancyGrid
    train_cameras: rays.Cameras
    test_cameras: rays.Cameras
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    step: int
    train_render_config: Optional[render.RenderConfig] = None  # what the train step used


def _configs_from_json(cfg: dict):
    field_config = field_lib.FieldConfig.from_dict(cfg["field"])
    render_config = render.RenderConfig(**cfg["render"])
    occ = occupancy.OccupancyConfig(**cfg["occupancy"])
    t = dict(cfg["train"])
    t["background"] = tuple(t["background"])
    return field_config, render_config, occ, TrainConfig(**t)


def load_run(run_dir: str) -> Run:
    """Loads the latest checkpoint of a run folder (ValueError if there is none)."""
    config_path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.isfile(config_path):
        raise ValueError(f"{run_dir}: not a run folder (no {CONFIG_FILE})")
    with open(config_path) as f:
        cfg = json.load(f)
    field_config, render_config, occ_config, train_config = _configs_from_json(cfg)
    with open(os.path.join(run_dir, CAMERAS_FILE)) as f:
        cams = json.load(f)
    lo, hi = np.asarray(cfg["scene"]["bbox_min"]), np.asarray(cfg["scene"]["bbox_max"])
    abstract_state = jax.eval_shape(
        lambda: init_state(jax.random.PRNGKey(0), field_config, train_config)
    )
    abstract_grid = jax.eval_shape(lambda: occupancy.init_grid(occ_config, lo, hi))
    target = {
        "step": abstract_state.step,
        "params": abstract_state.params,
        "opt_state": abstract_state.opt_state,
        "grid": abstract_grid._asdict(),
    }
    step, tree = restore_checkpoint(run_dir, target)
    if step is None:
        raise ValueError(f"{run_dir}: no checkpoint in {CHECKPOINT_DIR}/")
    return Run(
        field_config, render_config, train_config, tree["params"],
        occupancy.OccupancyGrid(**tree["grid"]),
        rays.Cameras.from_dict(cams["train"]), rays.Cameras.from_dict(cams["test"]),
        lo, hi, int(step), render.RenderConfig(**cfg.get("train_render", cfg["render"])),
    )
