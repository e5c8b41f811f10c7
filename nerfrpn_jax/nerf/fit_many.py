"""Fitting many scenes at once: stacked fields, one compiled step, every local device, every process.

`fit_many(data_dir, runs_dir, ...)` fits one field per scene folder of ``data_dir`` (each with
its ``transforms.json`` or ``transforms_train.json``, e.g. the generator's ``nerf/`` folder)
and writes under ``runs_dir``:

* ``<scene>/``: the run folder of ``nerfrpn nerf fit`` (`nerfrpn_jax.nerf.run_folder`),
  written whole (`nerfrpn_jax.files.staged_dir`) when the scene finishes, so loadable by
  ``nerf render / sample / export-ngp``;
* ``.partial/<scene>/``: the checkpoints of an unfinished fit (the group in progress);
* ``.failed/<scene>.json``: a scene that diverged on every attempt;
* ``summary.json``: every scene with its status, held-out PSNR, seconds and attempts.

Groups. A group is ``scenes_per_step`` (K) scenes per local device. Their parameters, optimizer
states and occupancy grids are stacked along a leading scene axis; one step, compiled once,
updates all of them: `jax.vmap` of `nerfrpn_jax.nerf.step.apply_step` over the K scenes of a
device inside `jax.pmap` over the devices (the detector's data parallelism is pmap too). Each
scene has its own host ray pool (`nerfrpn_jax.nerf.ray_pool`), PRNG key chain, occupancy grid
and non-finite guard.

What `nerf fit` holds static per scene is an array here: the field frame (scale and offset
from the scene box) is traced per scene (`ArrayFrame`), and the background colour travels
with each ray batch. So one compile of the step, the occupancy update and the held-out
renderer serves every scene of a shape, where `nerf fit` compiles all three once per scene.

Different image sizes and view counts: grouped by shape, no padding of images. Rays are
drawn on the host, so the compiled step depends on neither; it depends on the hash grid
(`fit_config.default_grid` of the training images' larger side: 128 and 100 pixel views share
one) and on whether the scene has depth. Scenes are grouped by that key; the last group of a
key is filled up with inactive copies of its first scene (computed, never written).

Non-finite steps change nothing in their scene (`apply_step`); a scene that reaches
``max_consecutive_nonfinite`` in a row is masked out (its slot runs on, ignored), reported,
and retried from scratch with seed ``seed + attempt`` in a later group, up to ``max_attempts``
attempts; then it is skipped (``.failed/<scene>.json``, status "diverged"). The other scenes
of its group are unaffected: vmapped scenes share no values.

Resume. A restart skips scenes whose run folder has its metrics.json, and scenes under
``.failed`` (delete that file to retry). Scenes with checkpoints in ``.partial`` go first,
grouped by their checkpoint step, so an interrupted group restarts from its last checkpoint
(``checkpoint_every`` steps). A resumed scene redraws its ray batches from a seed of
(seed, step): the restart is deterministic but not bit-identical to an uninterrupted fit.

Processes. Scene i of the sorted scene names belongs to process ``i % process_count``; each
process fits its share on its own local devices with no communication. At the end all
processes meet at a barrier (`nerfrpn_jax.distributed.barrier`) and process 0 writes the summary
from the run folders, so ``runs_dir`` must be one shared filesystem across hosts.

``sample_to``: each fitted scene's grid is sampled like ``nerf sample`` (alpha, RGB averaged
over the training view directions) into a dataset in the released layout
(`nerfrpn_jax.data.layout.save_scene`). With ``bbox_from`` (a dataset root holding the same
scene names) the grid reuses that scene's box and resolution voxel for voxel and its boxes and
labels, and the root's split file is copied (restricted to the sampled scenes) by process 0.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import functools
import json
import os
import shutil
import time
from typing import Any, Optional

import jax
import numpy as np

from nerfrpn_jax import distributed, files, training
from nerfrpn_jax.errors import InputError, MissingInputError
from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import hashgrid, occupancy, rays, render, run_folder, sampler
from nerfrpn_jax.nerf import step as step_lib
from nerfrpn_jax.nerf.fit_config import (
    DEFAULT_OCCUPANCY,
    DEFAULT_RENDER,
    EVAL_SAMPLES_PER_RAY,
    TrainConfig,
    default_field_config,
    default_grid,
)
from nerfrpn_jax.nerf.ray_pool import RayPool, scene_background
from nerfrpn_jax.nerf.views import psnr, ray_samples

SUMMARY_FILE = "summary.json"
PARTIAL_DIR = ".partial"
FAILED_DIR = ".failed"
ATTEMPT_FILE = "attempt.json"
# A unit frame for what does not depend on the frame (parameter init, compiled-step keys).
_UNIT_FRAME = field_lib.FieldFrame(1.0, (0.0, 0.0, 0.0))
_EVAL_CHUNK = 4096  # rays per held-out render call (fewer for smaller images: a power of two)


class ArrayFrame(field_lib.FieldFrame):
    """A `FieldFrame` whose ``scale`` () and ``offset`` (3,) are jax arrays (traced per scene
    under vmap), same maps. Not checked or hashable: built inside a compiled function from the
    arrays of `FieldFrame.enclosing` frames (aabb_scale 1)."""

    def __init__(self, scale, offset, aabb_scale: float = 1.0):  # noqa: D107 (bypasses the checks)
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "offset", offset)
        object.__setattr__(self, "aabb_scale", aabb_scale)


def _traced(field_config: field_lib.FieldConfig, scale, offset) -> field_lib.FieldConfig:
    return dataclasses.replace(field_config, frame=ArrayFrame(scale, offset))


def list_scene_dirs(data_dir: str) -> list[str]:
    """Sorted names of the folders of ``data_dir`` with a transforms.json or
    transforms_train.json (InputError when there are none)."""
    if not os.path.isdir(data_dir):
        raise MissingInputError(f"--data {data_dir}: folder not found")
    marks = ("transforms.json", "transforms_train.json")
    names = sorted(
        n for n in os.listdir(data_dir)
        if not n.startswith(".") and any(os.path.isfile(os.path.join(data_dir, n, f)) for f in marks)
    )
    if not names:
        raise InputError(f"--data {data_dir}: no scene folder with transforms.json or transforms_train.json")
    return names


# ----------------------------------------------------------------------------- compiled steps


def _slot_step(state, grid, batch, key, scale, offset, update_grid, *, field_config, occupancy_config,
               render_config, config):
    """One scene's step as in `nerfrpn_jax.nerf.fit.fit`: split the key chain, update the
    occupancy grid when the () bool ``update_grid`` (the same for every scene: a real branch),
    one `apply_step`. Returns (state, grid, key, stats)."""
    fc = _traced(field_config, scale, offset)
    key, k_step, k_occ = jax.random.split(key, 3)
    grid = jax.lax.cond(
        update_grid, lambda g: occupancy.update(k_occ, g, state.params, fc, occupancy_config),
        lambda g: g, grid,
    )
    state, stats = step_lib.apply_step(
        state, grid, batch, k_step, field_config=fc, render_config=render_config, config=config
    )
    return state, grid, key, stats


@functools.lru_cache(maxsize=None)
def _group_step(devices: tuple, field_config, occupancy_config, render_config, config):
    """pmap over ``devices`` of vmap over scenes of `_slot_step`: arrays (D, K, ...), the
    update flag shared."""
    fn = functools.partial(
        _slot_step, field_config=field_config, occupancy_config=occupancy_config,
        render_config=render_config, config=config,
    )
    axes = (0, 0, 0, 0, 0, 0, None)
    return jax.pmap(jax.vmap(fn, in_axes=axes), in_axes=axes, devices=list(devices), donate_argnums=(0, 1, 3))


@functools.partial(jax.jit, static_argnames=("n",))
def _advance_key(key, n: int):
    """The key of `fit`'s chain after ``n`` steps (each step keeps the first of 3 splits)."""
    return jax.lax.fori_loop(0, n, lambda _, k: jax.random.split(k, 3)[0], key)


@functools.partial(jax.jit, static_argnames=("field_config", "render_config"))
def _render_chunk(params, grid, batch, scale, offset, *, field_config, render_config):
    """`nerfrpn_jax.nerf.views.render_batch` with a traced frame: rgb (R, 3)."""
    fc = _traced(field_config, scale, offset)
    samples = ray_samples(jax.random.PRNGKey(0), grid, batch, fc, render_config, randomized=False)
    out = render.render_rays(params, fc, samples, batch["origins"], batch["directions"], batch["background"])
    return out["rgb"]


def _frame_arrays(field_config: field_lib.FieldConfig):
    frame = field_config.frame
    return np.float32(frame.scale), np.asarray(frame.offset, np.float32)


def evaluate_psnr(params, grid, posed, field_config, render_config, background) -> list[float]:
    """PSNR (dB) of each view of ``posed`` (posed images of `rays.read_scene`) rendered
    deterministically, as `nerfrpn_jax.nerf.fit.evaluate_views`, in fixed-size ray chunks
    with the frame as an array (one compile for every scene of a hash grid)."""
    scale, offset = _frame_arrays(field_config)
    unit = dataclasses.replace(field_config, frame=_UNIT_FRAME)
    cams = posed.cameras
    chunk = min(_EVAL_CHUNK, 1 << max(cams.width * cams.height - 1, 1).bit_length())
    bg = np.broadcast_to(np.float32(background), (chunk, 3))
    values = []
    for i in range(len(cams)):
        o, d = rays.camera_rays(cams, i)
        o, d = o.reshape(-1, 3), d.reshape(-1, 3)
        n = len(o)
        pad = (-n) % chunk
        o = np.concatenate([o, np.zeros((pad, 3), np.float32)])
        d = np.concatenate([d, np.tile(np.float32([[0, 0, 1]]), (pad, 1))])
        rgb = np.concatenate([
            np.asarray(_render_chunk(
                params, grid, {"origins": o[s:s + chunk], "directions": d[s:s + chunk], "background": bg},
                scale, offset, field_config=unit, render_config=render_config))
            for s in range(0, n + pad, chunk)
        ])[:n]
        target = posed.rgb[i].reshape(-1, 3)
        if posed.alpha is not None:
            a = posed.alpha[i].reshape(-1, 1)
            target = target * a + np.float32(background) * (1.0 - a)
        values.append(psnr(float(np.mean((np.clip(rgb, 0, 1) - target) ** 2))))
    return values


# ----------------------------------------------------------------------------- one scene


@dataclasses.dataclass
class _Slot:
    """One scene in a group: its data, configs and (host) training state."""

    name: str
    scene: Any  # what `rays.read_scene` returns
    attempt: int
    config: TrainConfig  # the scene's (seed + attempt, its background)
    field_config: field_lib.FieldConfig
    pool: RayPool
    state: step_lib.TrainState
    grid: occupancy.OccupancyGrid
    key: jax.Array
    start_step: int
    guard: training.NonFiniteGuard
    active: bool = True
    diverged: str = ""


@dataclasses.dataclass(frozen=True)
class _Settings:
    """What every scene of a `fit_many` call shares."""

    data_dir: str
    runs_dir: str
    config: TrainConfig
    grid_config: Optional[hashgrid.HashGridConfig]
    render_config: render.RenderConfig
    eval_render_config: render.RenderConfig
    occupancy_config: occupancy.OccupancyConfig
    with_depth: bool
    max_attempts: int


def _step_config(config: TrainConfig) -> TrainConfig:
    """The compiled step's config: the scene's seed and background do not enter the step."""
    return dataclasses.replace(config, seed=0, background=(0.0, 0.0, 0.0))


def _partial_dir(runs_dir: str, name: str) -> str:
    return os.path.join(runs_dir, PARTIAL_DIR, name)


def _checkpoint_tree(state, grid) -> dict:
    return {"step": state.step, "params": state.params, "opt_state": state.opt_state, "grid": grid._asdict()}


def _latest_partial(runs_dir: str, name: str) -> tuple[int, int]:
    """(attempt, checkpoint step) of a scene's partial fit; step 0 when there is none."""
    folder = _partial_dir(runs_dir, name)
    try:
        attempt = int(files.read_json(os.path.join(folder, ATTEMPT_FILE))["attempt"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0, 0
    ckpt = os.path.join(folder, run_folder.CHECKPOINT_DIR)
    steps = [int(s) for s in os.listdir(ckpt) if s.isdigit()] if os.path.isdir(ckpt) else []
    return attempt, max(steps, default=0)


def _restore(folder: str, step: int, state, grid):
    """The checkpoint at ``step`` of ``folder`` with the structure of (state, grid)."""
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype),
                          _checkpoint_tree(state, grid))
    _, tree = run_folder.restore_checkpoint(folder, target, step)
    state = step_lib.TrainState(tree["step"], tree["params"], tree["opt_state"])
    return jax.tree.map(np.asarray, state), jax.tree.map(np.asarray, occupancy.OccupancyGrid(**tree["grid"]))


def _prepare(settings: _Settings, name: str, attempt: int, resume_step: int) -> _Slot:
    """Reads a scene and makes its slot: fresh (as `fit.fit` with seed + attempt) or from the
    partial checkpoint at ``resume_step``."""
    scene_dir = os.path.join(settings.data_dir, name)
    scene = rays.read_scene(
        scene_dir, holdout_every=settings.config.holdout_every, with_depth=settings.with_depth
    )
    config = dataclasses.replace(settings.config, seed=settings.config.seed + attempt)
    config = dataclasses.replace(config, background=scene_background(scene.train, config))
    grid_config = settings.grid_config
    if grid_config is None:
        cams = scene.train.cameras
        grid_config = default_grid(max(cams.width, cams.height))
    field_config = default_field_config(scene.bbox_min, scene.bbox_max, config.field_margin, grid_config)
    key, k_init = jax.random.split(jax.random.PRNGKey(config.seed))
    state = step_lib.init_state(
        k_init, dataclasses.replace(field_config, frame=_UNIT_FRAME), _step_config(config)
    )
    grid = occupancy.init_grid(settings.occupancy_config, scene.bbox_min, scene.bbox_max)
    state, grid = jax.tree.map(np.asarray, state), jax.tree.map(np.asarray, grid)
    pool = RayPool(scene.train, config.background, config.seed, config.random_background_for_hits)
    if resume_step:
        state, grid = _restore(_partial_dir(settings.runs_dir, name), resume_step, state, grid)
        key = _advance_key(key, resume_step)
        pool.rng = np.random.default_rng([config.seed, resume_step])
    return _Slot(name, scene, attempt, config, field_config, pool, state, grid, np.asarray(key),
                 resume_step, training.NonFiniteGuard(config.max_consecutive_nonfinite))


def _filler(slot: _Slot, i: int) -> _Slot:
    """An inactive copy of ``slot`` that fills a group (its own ray stream; never written)."""
    pool = copy.copy(slot.pool)
    pool.rng = np.random.default_rng([slot.config.seed, 1 << 20, i])
    return dataclasses.replace(slot, pool=pool, guard=training.NonFiniteGuard(1 << 30))


def _shape_key(slot: _Slot):
    return (slot.field_config.grid, slot.scene.train.depth is not None, slot.start_step)


# ----------------------------------------------------------------------------- one group


def _stack(trees, devices: int):
    """Host trees -> one tree of (D, K, ...) numpy arrays (slots in device-major order)."""
    return jax.tree.map(lambda *x: np.stack(x).reshape(devices, -1, *np.shape(x[0])), *trees)


def _unstack(host_tree, i: int, k: int):
    """Slot ``i`` of a (D, K, ...) host tree (numpy: indexing device arrays compiles)."""
    return jax.tree.map(lambda x: x[i // k, i % k], host_tree)


@functools.lru_cache(maxsize=None)
def _to_devices(devices: tuple):
    """Identity pmap: (D, ...) host arrays -> the device arrays the group step returns, so that
    its first call sees the argument placement of every later one (one compile, not two)."""
    return jax.pmap(lambda tree: tree, devices=list(devices))


def _save_partial(settings: _Settings, slot: _Slot, state, grid) -> None:
    """RUNS/.partial/<scene>/: the attempt and the checkpoints (`run_folder.save_checkpoint`)."""
    folder = _partial_dir(settings.runs_dir, slot.name)
    files.write_json(os.path.join(folder, ATTEMPT_FILE), {"attempt": slot.attempt, "seed": slot.config.seed})
    run_folder.save_checkpoint(folder, state, grid)


def _run_group(settings: _Settings, slots: list[_Slot], devices: tuple, k: int, bar, info: dict) -> float:
    """Trains the slots of one group to ``config.steps`` (the list has len(devices) * k
    entries, inactive fillers included); returns the training seconds."""
    config = settings.config
    first = slots[0]
    unit_fc = dataclasses.replace(first.field_config, frame=_UNIT_FRAME)
    step_config = _step_config(config)
    n_dev = len(devices)
    states = _stack([s.state for s in slots], n_dev)
    grids = _stack([s.grid for s in slots], n_dev)
    keys = _stack([s.key for s in slots], n_dev)
    frames = [_frame_arrays(s.field_config) for s in slots]
    scales = _stack([f[0] for f in frames], n_dev)
    offsets = _stack([f[1] for f in frames], n_dev)
    states, grids, keys, scales, offsets = _to_devices(devices)((states, grids, keys, scales, offsets))
    fn = _group_step(devices, unit_fc, settings.occupancy_config, settings.render_config, step_config)
    start = time.perf_counter()
    for step in range(first.start_step, config.steps):
        update_grid = step >= config.occupancy_start and step % config.occupancy_every == 0
        batches = _stack([s.pool.batch(config.batch_rays) for s in slots], n_dev)
        states, grids, keys, stats = fn(states, grids, batches, keys, scales, offsets, np.bool_(update_grid))
        finite = np.asarray(stats["finite"]).reshape(-1)
        for i, slot in enumerate(slots):
            if slot.active and slot.guard.record(bool(finite[i])):
                slot.active = False
                slot.diverged = (f"{slot.guard.consecutive} consecutive non-finite steps (last: step {step}, "
                                 f"loss {float(np.asarray(stats['loss']).reshape(-1)[i])})")
        if step % 10 == 0 or step == config.steps - 1:
            mse = np.asarray(stats["mse"]).reshape(-1)
            live = [m for m, s in zip(mse, slots) if s.active]
            bar.set_postfix(group=info["group"], step=step + 1,
                            psnr=f"{psnr(float(np.mean(live))) if live else float('nan'):.2f}")
        if config.checkpoint_every and (step + 1) % config.checkpoint_every == 0 and step + 1 < config.steps:
            host_states, host_grids = jax.device_get((states, grids))
            for i, slot in enumerate(slots):
                if slot.active and slot.guard.consecutive == 0 and not info["filler"][i]:
                    _save_partial(settings, slot, _unstack(host_states, i, k), _unstack(host_grids, i, k))
    host_states, host_grids = jax.device_get((states, grids))
    seconds = time.perf_counter() - start
    for i, slot in enumerate(slots):
        slot.state, slot.grid = _unstack(host_states, i, k), _unstack(host_grids, i, k)
    return seconds


def _finish(settings: _Settings, slot: _Slot, seconds: float, extra: dict) -> dict:
    """Evaluates a trained slot and writes its run folder whole; returns the metrics."""
    scene = slot.scene
    held_out = scene.test if len(scene.test.cameras) else scene.train
    values = evaluate_psnr(slot.state.params, slot.grid, held_out, slot.field_config,
                           settings.eval_render_config, slot.config.background)
    config = settings.config
    metrics = {
        "psnr_test": float(np.mean(values)),
        "psnr_test_views": values,
        "eval_split": "test" if len(scene.test.cameras) else "train",
        "n_train_views": len(scene.train.cameras),
        "n_test_views": len(scene.test.cameras),
        "steps": config.steps,
        "train_seconds": seconds,
        "rays_per_second": (config.steps - slot.start_step) * config.batch_rays / max(seconds, 1e-9),
        "occupied_fraction": float(np.mean(slot.grid.occupied)),
        "nonfinite_steps": slot.guard.total,
        "background": list(slot.config.background),
        "bbox_source": scene.bbox_source,
        "fit_many": {**extra, "attempt": slot.attempt, "seed": slot.config.seed,
                     "resumed_from_step": slot.start_step},
    }
    scene_dir = os.path.join(settings.data_dir, slot.name)
    with files.staged_dir(os.path.join(settings.runs_dir, slot.name), overwrite=True) as tmp:
        run_folder.write_config(
            str(tmp), scene_dir, scene, field_config=slot.field_config,
            render_config=settings.eval_render_config, train_render_config=settings.render_config,
            occupancy_config=settings.occupancy_config, train_config=slot.config,
        )
        run_folder.write_cameras(str(tmp), scene)
        run_folder.save_checkpoint(str(tmp), slot.state, slot.grid)
        run_folder.write_metrics(str(tmp), metrics)
    shutil.rmtree(_partial_dir(settings.runs_dir, slot.name), ignore_errors=True)
    return metrics


# ----------------------------------------------------------------------------- sampling


def sample_run_to(run_dir: str, name: str, sample_to: str, bbox_from: Optional[str], max_res: int,
                  delta: float = sampler.DEFAULT_DELTA) -> str:
    """Samples the field of a run folder into ``sample_to`` (released layout) as scene
    ``name``, like ``nerf sample`` (module docstring for ``bbox_from``); returns the path."""
    from nerfrpn_jax.data import layout

    run = run_folder.load_run(run_dir)
    boxes, categories = np.zeros((0, 7), np.float32), None
    if bbox_from:
        ref = layout.load_scene(bbox_from, name)
        grid = ref.frame
        boxes, categories = ref.boxes, ref.categories
    else:
        grid = sampler.grid_for_box(run.bbox_min, run.bbox_max, max_res)
    directions = sampler.view_directions(run.train_cameras.forward, sampler.MAX_VIEW_DIRECTIONS)
    rgbsigma = sampler.sample_grid_chunked(
        run.params, run.field_config, grid, directions, density_out="alpha", delta=delta, progress=False
    )
    extra = {"scale": np.float64(run.field_config.frame.scale),
             "offset": np.asarray(run.field_config.frame.offset, np.float64), "delta": np.float64(delta)}
    return str(layout.save_scene(sample_to, name, rgbsigma, grid.bbox_min, grid.bbox_max, boxes,
                                 density="alpha", categories=categories, extra=extra))


def write_split(sample_to: str, bbox_from: str) -> Optional[str]:
    """Copies ``bbox_from``'s split file into ``sample_to``, restricted to the scenes there."""
    from nerfrpn_jax.data import layout

    source = layout.resolve_split_file(bbox_from)
    split = layout.load_split(source)
    have = set(layout.list_scenes(sample_to))
    kept = [[n for n in split[s] if n in have] for s in layout.SPLITS]
    return str(layout.save_split(os.path.join(sample_to, source.name), *kept))


# ----------------------------------------------------------------------------- the driver


def _scene_record(runs_dir: str, name: str) -> dict:
    metrics_path = os.path.join(runs_dir, name, run_folder.METRICS_FILE)
    if os.path.isfile(metrics_path):
        with open(metrics_path) as f:
            m = json.load(f)
        many = m.get("fit_many", {})
        return {"name": name, "status": "done", "psnr_test": m.get("psnr_test"),
                "seconds": m.get("train_seconds"), "attempts": many.get("attempt", 0) + 1,
                "process": many.get("process"), "run_dir": os.path.join(runs_dir, name)}
    failed = os.path.join(runs_dir, FAILED_DIR, name + ".json")
    if os.path.isfile(failed):
        with open(failed) as f:
            return {"name": name, **json.load(f)}
    return {"name": name, "status": "pending", "psnr_test": None, "seconds": None, "attempts": 0}


def write_summary(runs_dir: str, names: list[str], extra: dict) -> dict:
    """RUNS/summary.json from the run folders: every scene's status (done / diverged /
    pending), held-out PSNR (dB), training seconds, attempts and process."""
    scenes = [_scene_record(runs_dir, n) for n in names]
    counts = collections.Counter(s["status"] for s in scenes)
    done = [s["psnr_test"] for s in scenes if s["status"] == "done"]
    summary = {"n_scenes": len(names), "status_counts": dict(counts),
               "psnr_test_mean": float(np.mean(done)) if done else None, **extra, "scenes": scenes}
    files.write_json(os.path.join(runs_dir, SUMMARY_FILE), summary)
    return summary


def fit_many(
    data_dir: str,
    runs_dir: str,
    config: TrainConfig = TrainConfig(),
    *,
    scenes_per_step: int = 4,
    grid_config: Optional[hashgrid.HashGridConfig] = None,
    render_config: render.RenderConfig = DEFAULT_RENDER,
    occupancy_config: occupancy.OccupancyConfig = DEFAULT_OCCUPANCY,
    eval_render_config: Optional[render.RenderConfig] = None,
    with_depth: bool = True,
    max_attempts: int = 2,
    sample_to: Optional[str] = None,
    bbox_from: Optional[str] = None,
    max_res: int = 160,
    devices=None,
    progress: bool = True,
) -> dict:
    """Fits every scene folder of ``data_dir`` into ``runs_dir`` (module docstring).

    Args:
      config, grid_config, render_config, occupancy_config, eval_render_config: as
        `nerfrpn_jax.nerf.fit.fit` (the same settings give the same fields up to float
        rounding: same init, keys and ray batches per seed).
      scenes_per_step: K, scenes per device in one step.
      max_attempts: fits of a diverging scene (seeds seed, seed + 1, ...) before it is skipped.
      sample_to, bbox_from, max_res: see the module docstring (``max_res`` voxels along the
        longest side without ``bbox_from``).
      devices: local devices to spread groups over (default all of this process's).

    Returns:
      the summary (also RUNS/summary.json, written by process 0) of this call: n_scenes,
      status_counts, psnr_test_mean, fitted_here, seconds, scenes_per_hour (fitted here), and
      per scene name, status, psnr_test, seconds, attempts, process.
    """
    if scenes_per_step < 1:
        raise InputError(f"--scenes-per-step must be >= 1, found {scenes_per_step}")
    if bbox_from and not sample_to:
        raise InputError("--bbox-from needs --sample-to")
    names = list_scene_dirs(data_dir)
    if bbox_from:
        from nerfrpn_jax.data import layout

        missing = [n for n in names if not os.path.isfile(layout.features_path(bbox_from, n))]
        if missing:
            raise MissingInputError(
                f"--bbox-from {bbox_from}: no features/<scene>.npz for scene(s) {', '.join(missing[:5])}"
            )
    eval_render_config = eval_render_config or dataclasses.replace(
        render_config, n_samples=max(render_config.n_samples, EVAL_SAMPLES_PER_RAY), sample_budget=0
    )
    settings = _Settings(data_dir, runs_dir, config, grid_config, render_config, eval_render_config,
                         occupancy_config, with_depth, max_attempts)
    devices = tuple(devices or jax.local_devices())
    process, n_processes = jax.process_index(), jax.process_count()
    share = names[process::n_processes]
    os.makedirs(runs_dir, exist_ok=True)

    def finished(n):
        return (os.path.isfile(os.path.join(runs_dir, n, run_folder.METRICS_FILE))
                or os.path.isfile(os.path.join(runs_dir, FAILED_DIR, n + ".json")))

    todo = [n for n in share if not finished(n)]
    partial = {n: _latest_partial(runs_dir, n) for n in todo}
    # Resumed scenes first, by checkpoint step: the interrupted group forms again.
    todo.sort(key=lambda n: (-partial[n][1], share.index(n)))
    queue = collections.deque((n, partial[n][0], partial[n][1]) for n in todo)
    bar = training.progress_bar(total=len(share), initial=len(share) - len(todo), desc="nerf fit-many",
                                unit="scene", enabled=progress)
    group_size = len(devices) * scenes_per_step
    buckets: dict[Any, list[_Slot]] = {}
    fitted, failed, start, groups = [], [], time.perf_counter(), 0

    def run(bucket: list[_Slot]) -> None:
        nonlocal groups
        filler = [False] * len(bucket) + [True] * (group_size - len(bucket))
        slots = bucket + [_filler(bucket[0], i) for i in range(group_size - len(bucket))]
        info = {"group": groups, "filler": filler}
        seconds = _run_group(settings, slots, devices, scenes_per_step, bar, info)
        for i, slot in enumerate(bucket):
            extra = {"process": process, "group": groups, "slot": i,
                     "device": str(devices[i // scenes_per_step]), "scenes_in_group": len(bucket)}
            if slot.active:
                m = _finish(settings, slot, seconds, extra)
                if sample_to:
                    sample_run_to(os.path.join(runs_dir, slot.name), slot.name, sample_to, bbox_from, max_res)
                fitted.append(slot.name)
                bar.set_postfix(last=slot.name, psnr=f"{m['psnr_test']:.2f}")
                bar.update()
                continue
            shutil.rmtree(_partial_dir(runs_dir, slot.name), ignore_errors=True)
            if slot.attempt + 1 < max_attempts:
                bar.write(f"nerf fit-many: {slot.name} diverged ({slot.diverged}); retrying with seed "
                          f"{config.seed + slot.attempt + 1}")
                queue.append((slot.name, slot.attempt + 1, 0))
            else:
                record = {"status": "diverged", "message": slot.diverged, "attempts": slot.attempt + 1,
                          "process": process, "psnr_test": None, "seconds": seconds}
                files.write_json(os.path.join(runs_dir, FAILED_DIR, slot.name + ".json"), record)
                bar.write(f"nerf fit-many: {slot.name} diverged on {slot.attempt + 1} attempts; skipped")
                failed.append(slot.name)
                bar.update()
        groups += 1

    while queue or any(buckets.values()):
        if queue:
            name, attempt, resume_step = queue.popleft()
            slot = _prepare(settings, name, attempt, resume_step)
            bucket = buckets.setdefault(_shape_key(slot), [])
            bucket.append(slot)
            if len(bucket) == group_size:
                run(buckets.pop(_shape_key(slot)))
        else:
            key = max(buckets, key=lambda k: len(buckets[k]))
            run(buckets.pop(key))
    bar.close()
    if sample_to:  # scenes fitted by an earlier call that stopped before sampling them
        from nerfrpn_jax.data import layout

        for name in share:
            done = os.path.isfile(os.path.join(runs_dir, name, run_folder.METRICS_FILE))
            if done and not os.path.isfile(layout.features_path(sample_to, name)):
                sample_run_to(os.path.join(runs_dir, name), name, sample_to, bbox_from, max_res)
    seconds = time.perf_counter() - start
    distributed.barrier("nerf fit-many: every share done")
    extra = {"fitted_here": fitted, "diverged_here": failed, "seconds": seconds,
             "scenes_per_hour": len(fitted) / seconds * 3600 if fitted and seconds > 0 else None,
             "scenes_per_step": scenes_per_step, "local_devices": len(devices), "processes": n_processes}
    if process == 0:
        if sample_to and bbox_from:
            extra["split_file"] = write_split(sample_to, bbox_from)
        return write_summary(runs_dir, names, extra)
    return {"n_scenes": len(names), **extra}
