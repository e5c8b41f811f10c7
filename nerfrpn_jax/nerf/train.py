"""Fitting a field to posed images: the train step, the loop, run folders and evaluation.

A run folder (``RUN_DIR``) holds

* ``config.json``: field, render, occupancy and training configs, the scene box;
* ``cameras.json``: the training and held-out cameras (render and sample need no images);
* ``checkpoints/<step>/``: orbax checkpoints of params, optimizer state and occupancy grid;
* ``metrics.json``: held-out PSNR and timing, written at the end of `fit`.

The train step is one jitted pure function ``(state, grid, batch, key) -> (state, stats)``.
Ray batches are drawn on the host (uniform over all training pixels), so the compiled
step does not depend on the number of images.

Backgrounds: with images that have an alpha channel the background is a random colour per
ray (and the target is composited onto it). With depth maps, pixels of depth 0 are misses
(they saw no surface): the fixed background is their median colour, they keep it in
training, and rays that hit something get a random background so that they must become
opaque. Otherwise the background is `TrainConfig.background`.

Losses: photometric MSE; with depth, the L1 error of the rendered depth, a window term
that concentrates each ray's weights near the known surface, the misses' opacity, and
optionally a solidity prior behind surfaces (see `TrainConfig`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from nerfrpn_jax import files
from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import hashgrid, occupancy, rays, render

CONFIG_FILE = "config.json"
CAMERAS_FILE = "cameras.json"
METRICS_FILE = "metrics.json"
CHECKPOINT_DIR = "checkpoints"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Attributes:
      steps: optimisation steps.
      batch_rays: rays per step.
      lr, lr_final: Adam learning rate, decayed exponentially from lr to lr_final.
      adam_b1, adam_b2, adam_eps: Adam moments (instant-ngp: 0.9, 0.99, 1e-15).
      mlp_weight_decay: L2 on the MLP weights (not the hash table), instant-ngp's 1e-6.
      depth_weight: with depth given, weight of the L1 error of the rendered (expected)
        depth, in field units.
      depth_window_weight: with depth given, weight of one minus the share of a ray's
        compositing weight within ``depth_window`` metres of the known surface (each
        sample counted by the overlap of its interval with the window): sharp surfaces.
      depth_window: half width of that window, metres.
      empty_weight: with depth given, pixels of depth 0 saw no surface ("misses"): their
        opacity is penalised with this weight (0 to treat depth 0 as unknown only).
      solid_weight: with depth given, weight of a hinge pulling the log density (field
        units) up to ``solid_log_density`` at a random point within ``solid_depth``
        metres behind the known surface (past the depth window): a prior that objects are
        solid, as the oracle grids are. Free-space evidence from other views opposes it
        where the prior is wrong (thin parts).
      solid_depth, solid_log_density: see solid_weight (metres; log of density per
        field unit, 6.0 is sigma ~ 400, alpha(delta = 0.01) ~ 0.98).
      background_from_misses: with depth given, the fixed background colour is the median
        colour of the misses (when at least 0.1% of pixels are misses).
      random_background_for_hits: with depth given, training rays that hit a surface get a
        random background colour (so they must become opaque), misses the fixed one.
      occupancy_every: steps between occupancy-grid updates.
      occupancy_start: first step with an update (before it all cells are occupied).
      background: (3,) colour behind the scene for images without alpha, and for eval.
      holdout_every: every n-th frame of a single transforms.json is held out.
      field_margin: the field's cube extends this fraction beyond the scene box.
      seed: the run's seed (init, ray batches, jitter).
      checkpoint_every: steps between checkpoints (the last step is always saved).
      max_consecutive_nonfinite: `fit` raises `NonFiniteLossError` after this many
        consecutive steps with a non-finite loss or gradient (each one is skipped).
    """

    steps: int = 1500
    batch_rays: int = 2048
    lr: float = 1e-2
    lr_final: float = 1e-3
    adam_b1: float = 0.9
    adam_b2: float = 0.99
    adam_eps: float = 1e-15
    mlp_weight_decay: float = 1e-6
    depth_weight: float = 0.1
    depth_window_weight: float = 0.1
    depth_window: float = 0.03
    empty_weight: float = 0.1
    solid_weight: float = 0.001
    solid_depth: float = 0.05
    solid_log_density: float = 6.0
    background_from_misses: bool = True
    random_background_for_hits: bool = True
    occupancy_every: int = 16
    occupancy_start: int = 16
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    holdout_every: int = 8
    field_margin: float = 0.05
    seed: int = 0
    checkpoint_every: int = 1000
    max_consecutive_nonfinite: int = 20


class NonFiniteLossError(RuntimeError):
    """Too many consecutive non-finite NeRF train steps; the fit was stopped."""


def default_grid(image_side: int) -> hashgrid.HashGridConfig:
    """The default hash grid for images whose larger side is ``image_side`` pixels.

    instant-ngp's 16 levels x 2 features x 2^16 entries from resolution 16, with the finest
    level matched to what the images resolve: the next power of two >= twice the image side,
    within [256, 2048] (instant-ngp's 2048 suits ~1000-pixel captures). Levels finer than the
    images only add hash collisions and noise: on the bench room (128-pixel views) finest 1024
    -> 256 gained 0.8 dB held-out PSNR in the same number of steps.
    """
    finest = int(min(max(2 ** math.ceil(math.log2(max(2 * int(image_side), 1))), 256), 2048))
    return hashgrid.HashGridConfig.from_finest(
        n_levels=16, n_features=2, log2_table_size=16, base_resolution=16, finest_resolution=finest
    )


DEFAULT_GRID = default_grid(128)
# Training: 16 samples per ray in occupied, visible space, every ray in the loss. On the bench
# room this trained 2.7x more rays per second than 32 slots within a budget of 16 field
# evaluations per ray (which left ~45 % of each batch out of the loss) for 0.2 dB less PSNR at
# equal steps, recovered by rendering with 32 (`EVAL_SAMPLES_PER_RAY`).
DEFAULT_RENDER = render.RenderConfig(n_samples=16)
EVAL_SAMPLES_PER_RAY = 32
DEFAULT_OCCUPANCY = occupancy.OccupancyConfig()


class TrainState(NamedTuple):
    step: jax.Array
    params: field_lib.Params
    opt_state: Any


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    schedule = optax.exponential_decay(
        config.lr, max(config.steps, 1), config.lr_final / config.lr
    )
    decay_mask = {"hash": False, "density": True, "colour": True}
    return optax.chain(
        optax.add_decayed_weights(
            config.mlp_weight_decay,
            mask=lambda p: {k: jax.tree_util.tree_map(lambda _: decay_mask[k], v) for k, v in p.items()},
        ),
        optax.scale_by_adam(config.adam_b1, config.adam_b2, config.adam_eps),
        optax.scale_by_learning_rate(schedule),
    )


@functools.partial(jax.jit, static_argnums=(1, 2))
def init_state(key, field_config: field_lib.FieldConfig, config: TrainConfig) -> TrainState:
    """Fresh parameters and optimizer state (one compiled call, not hundreds of small ones)."""
    params = field_lib.init_field(key, field_config)
    return TrainState(jnp.zeros((), jnp.int32), params, make_optimizer(config).init(params))


def _ray_samples(key, grid, batch, field_config, render_config: render.RenderConfig, randomized: bool):
    o, d = batch["origins"], batch["directions"]
    t_near, t_far = render.ray_box(o, d, grid.bbox_min, grid.bbox_max, render_config.near)
    if render_config.skip_empty:
        return render.occupied_samples(
            key, grid, o, d, t_near, t_far, render_config, randomized, field_config.frame.scale
        )
    return render.stratified_samples(key, t_near, t_far, render_config.n_samples, randomized)


def depth_window_loss(weights, samples: render.Samples, depth, window: float):
    """(R,) one minus the compositing weight within ``window`` metres of ``depth`` (R,).

    Sample i stands for the interval ``t_i -+ dt_i / 2``; it counts with the fraction of
    that interval inside ``[depth - window, depth + window]``, so the loss has a gradient
    even when no sample centre falls in the window.
    """
    lo = jnp.maximum(samples.t - samples.dt / 2, depth[:, None] - window)
    hi = jnp.minimum(samples.t + samples.dt / 2, depth[:, None] + window)
    share = jnp.clip(hi - lo, 0.0, None) / jnp.maximum(samples.dt, 1e-9)
    return 1.0 - jnp.sum(weights * share, axis=-1)


def _solid_loss(params, field_config, batch, key, config: TrainConfig):
    """(R,) hinge on the log density at a random point up to ``solid_depth`` metres behind
    each ray's known surface (just past the depth window): objects are solid."""
    u = jax.random.uniform(jax.random.fold_in(key, 7), batch["depth"].shape)
    t = batch["depth"] + config.depth_window + u * config.solid_depth
    points = batch["origins"] + t[:, None] * batch["directions"]
    _, g = field_lib.geometry(params, field_config, points)
    return jax.nn.relu(config.solid_log_density - g[..., 0])


def _masked_mean(values, mask):
    return jnp.sum(jnp.where(mask, values, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def _loss(params, grid, batch, key, field_config, render_config, config):
    samples = _ray_samples(key, grid, batch, field_config, render_config, randomized=True)
    out = render.render_rays(
        params, field_config, samples, batch["origins"], batch["directions"], batch["background"],
        render_config.sample_budget,
    )
    complete = out["complete"]  # rays cut by the sample budget are left out of the loss
    mse = _masked_mean(jnp.mean((out["rgb"] - batch["rgb"]) ** 2, axis=-1), complete)
    loss = mse
    stats = {
        "mse": mse,
        "samples": jnp.sum(samples.valid),
        "evaluated": out["evaluated"],
        "complete": jnp.mean(complete),
    }
    if "depth" in batch:
        hit = (batch["depth"] > 0) & complete
        l1 = jnp.abs(out["depth"] - batch["depth"]) * field_config.frame.scale
        depth_l1 = _masked_mean(l1, hit)
        window = depth_window_loss(out["weights"], samples, batch["depth"], config.depth_window)
        depth_window = _masked_mean(window, hit)
        loss = loss + config.depth_weight * depth_l1 + config.depth_window_weight * depth_window
        stats["depth_l1"] = depth_l1
        stats["depth_window"] = depth_window
        if config.solid_weight > 0:
            solid = _solid_loss(params, field_config, batch, key, config)
            loss = loss + config.solid_weight * _masked_mean(solid, hit)
            stats["solid"] = _masked_mean(solid, hit)
        if config.empty_weight > 0:
            empty = _masked_mean(out["opacity"], (batch["depth"] <= 0) & complete)
            loss = loss + config.empty_weight * empty
            stats["empty"] = empty
    stats["loss"] = loss
    return loss, stats


@functools.partial(
    jax.jit, static_argnames=("field_config", "render_config", "config"), donate_argnums=(0,)
)
def train_step(state: TrainState, grid, batch, key, *, field_config, render_config, config):
    """One Adam step on a batch of rays.

    Args:
      state: the train state (donated).
      grid: the occupancy grid.
      batch: origins, directions (R, 3) world; rgb (R, 3) target; background (R, 3);
        optionally depth (R,) metres along the unit ray (0 = unknown).
      key: PRNG key for the sample jitter.

    Returns:
      (new state, stats dict of scalars: loss, mse, samples (evaluated, valid), ...,
      finite). A step whose loss or gradients are not finite changes nothing but the step
      counter (``finite`` False); `fit` stops after ``max_consecutive_nonfinite`` of them.
    """
    grad_fn = jax.grad(_loss, has_aux=True)
    grads, stats = grad_fn(state.params, grid, batch, key, field_config, render_config, config)
    updates, opt_state = make_optimizer(config).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    finite = jnp.isfinite(stats["loss"]) & jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)])
    )
    keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)  # noqa: E731
    stats["finite"] = finite
    return TrainState(state.step + 1, keep(params, state.params), keep(opt_state, state.opt_state)), stats


update_occupancy = jax.jit(
    occupancy.update, static_argnames=("field_config", "config"), donate_argnums=(1,)
)


@functools.partial(jax.jit, static_argnames=("field_config", "render_config"))
def render_batch(params, grid, batch, *, field_config, render_config):
    """Deterministic rendering of a batch of rays: rgb (R, 3), depth (R,), opacity (R,)."""
    samples = _ray_samples(jax.random.PRNGKey(0), grid, batch, field_config, render_config, randomized=False)
    out = render.render_rays(
        params, field_config, samples, batch["origins"], batch["directions"], batch["background"]
    )
    return {k: out[k] for k in ("rgb", "depth", "opacity")}


def render_image(
    params, grid, cameras: rays.Cameras, index: int, field_config, render_config,
    background=(0.0, 0.0, 0.0), chunk: int = 8192,
):
    """Renders camera ``index``: rgb (H, W, 3) float32 and depth (H, W) metres."""
    o, d = rays.camera_rays(cameras, index)
    h, w = o.shape[:2]
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    n = o.shape[0]
    pad = (-n) % chunk
    o = np.concatenate([o, np.zeros((pad, 3), np.float32)])
    d = np.concatenate([d, np.tile(np.float32([[0, 0, 1]]), (pad, 1))])
    bg = np.broadcast_to(np.float32(background), (chunk, 3))
    rgb, depth = [], []
    for s in range(0, n + pad, chunk):
        batch = {"origins": o[s : s + chunk], "directions": d[s : s + chunk], "background": bg}
        out = render_batch(
            params, grid, batch, field_config=field_config, render_config=render_config
        )
        rgb.append(np.asarray(out["rgb"]))
        depth.append(np.asarray(out["depth"]))
    rgb = np.concatenate(rgb)[:n].reshape(h, w, 3)
    depth = np.concatenate(depth)[:n].reshape(h, w)
    return rgb, depth


def psnr(mse: float) -> float:
    return float(-10.0 * math.log10(max(mse, 1e-10)))


class _RayPool:
    """All training pixels as flat host arrays, and seeded batch drawing."""

    def __init__(self, posed: rays.PosedImages, background, seed: int, random_background_for_hits: bool = False):
        o, d = rays.camera_rays(posed.cameras)
        self.origins = o.reshape(-1, 3)
        self.directions = d.reshape(-1, 3)
        self.rgb = posed.rgb.reshape(-1, 3)
        self.alpha = None if posed.alpha is None else posed.alpha.reshape(-1)
        self.depth = None if posed.depth is None else posed.depth.reshape(-1)
        self.background = np.float32(background)
        self.random_hits = random_background_for_hits and self.depth is not None
        self.rng = np.random.default_rng(seed)

    def __len__(self):
        return len(self.origins)

    def batch(self, n: int) -> dict:
        idx = self.rng.integers(0, len(self), n)
        rgb = self.rgb[idx]
        if self.alpha is not None:
            bg = self.rng.uniform(size=(n, 3)).astype(np.float32)
            a = self.alpha[idx, None]
            rgb = rgb * a + bg * (1.0 - a)
        elif self.random_hits:
            # Rays that hit a surface must be opaque: a random colour behind them makes any
            # transparency costly. Misses (depth 0) show the known background.
            bg = self.rng.uniform(size=(n, 3)).astype(np.float32)
            bg[self.depth[idx] <= 0] = self.background
        else:
            bg = np.broadcast_to(self.background, (n, 3))
        out = {
            "origins": self.origins[idx],
            "directions": self.directions[idx],
            "rgb": rgb.astype(np.float32),
            "background": np.ascontiguousarray(bg, np.float32),
        }
        if self.depth is not None:
            out["depth"] = self.depth[idx]
        return out


def _target_image(posed: rays.PosedImages, i: int, background) -> np.ndarray:
    rgb = posed.rgb[i]
    if posed.alpha is not None:
        a = posed.alpha[i][..., None]
        rgb = rgb * a + np.float32(background) * (1.0 - a)
    return rgb


def evaluate_views(params, grid, posed: rays.PosedImages, field_config, render_config, background):
    """PSNR (dB) of each view of ``posed`` rendered deterministically, and the renders."""
    values, images = [], []
    for i in range(len(posed.cameras)):
        rgb, _ = render_image(params, grid, posed.cameras, i, field_config, render_config, background)
        target = _target_image(posed, i, background)
        values.append(psnr(float(np.mean((np.clip(rgb, 0, 1) - target) ** 2))))
        images.append(rgb)
    return values, images


def scene_background(posed: rays.PosedImages, config: TrainConfig) -> tuple[float, float, float]:
    """The fixed background colour: the misses' median colour (see `TrainConfig`), else
    ``config.background``."""
    if config.background_from_misses and posed.depth is not None and posed.alpha is None:
        miss = posed.depth == 0
        if miss.mean() >= 1e-3:
            return tuple(float(v) for v in np.median(posed.rgb[miss], axis=0))
    return tuple(float(v) for v in config.background)


def default_field_config(bbox_min, bbox_max, margin: float, grid=DEFAULT_GRID) -> field_lib.FieldConfig:
    return field_lib.FieldConfig(grid=grid, frame=field_lib.FieldFrame.enclosing(bbox_min, bbox_max, margin))


# ----------------------------------------------------------------------------- run folders


def _checkpointer(run_dir: str):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=2, enable_async_checkpointing=False)
    return ocp.CheckpointManager(os.path.abspath(os.path.join(run_dir, CHECKPOINT_DIR)), options=options)


def save_checkpoint(run_dir: str, state: TrainState, grid: occupancy.OccupancyGrid) -> None:
    import orbax.checkpoint as ocp

    tree = {"step": state.step, "params": state.params, "opt_state": state.opt_state, "grid": grid._asdict()}
    with _checkpointer(run_dir) as manager:
        manager.save(int(state.step), args=ocp.args.StandardSave(tree), force=True)
        manager.wait_until_finished()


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
    import orbax.checkpoint as ocp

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
    with _checkpointer(run_dir) as manager:
        step = manager.latest_step()
        if step is None:
            raise ValueError(f"{run_dir}: no checkpoint in {CHECKPOINT_DIR}/")
        tree = manager.restore(step, args=ocp.args.StandardRestore(target))
    return Run(
        field_config, render_config, train_config, tree["params"],
        occupancy.OccupancyGrid(**tree["grid"]),
        rays.Cameras.from_dict(cams["train"]), rays.Cameras.from_dict(cams["test"]),
        lo, hi, int(step), render.RenderConfig(**cfg.get("train_render", cfg["render"])),
    )


# ----------------------------------------------------------------------------- the loop


def fit(
    scene_dir: str,
    run_dir: str,
    config: TrainConfig = TrainConfig(),
    grid_config: Optional[hashgrid.HashGridConfig] = None,
    render_config: render.RenderConfig = DEFAULT_RENDER,
    occupancy_config: occupancy.OccupancyConfig = DEFAULT_OCCUPANCY,
    eval_render_config: Optional[render.RenderConfig] = None,
    progress: bool = True,
    scene: Optional[rays.Capture] = None,
) -> dict:
    """Fits a field to a scene folder and writes a run folder.

    ``grid_config`` None takes `default_grid` of the training images' larger side;
    ``eval_render_config`` None renders (held-out views, and later `render` / `load_run`) like
    ``render_config`` with at least `EVAL_SAMPLES_PER_RAY` samples per ray and no budget.

    Returns:
      the metrics dict also written to RUN_DIR/metrics.json: psnr_test (mean over held-out
      views, dB), psnr_test_views, eval_split ("test", or "train" when nothing is held
      out), steps, train_seconds, rays_per_second (rays drawn), trained_rays_per_second
      (rays that entered the loss), occupied_fraction, nonfinite_steps
      (skipped updates), bbox_source.

    Raises:
      NonFiniteLossError: ``config.max_consecutive_nonfinite`` consecutive non-finite steps.
    """
    from tqdm import tqdm

    if scene is None:
        scene = rays.read_scene(scene_dir, holdout_every=config.holdout_every)
    os.makedirs(run_dir, exist_ok=True)
    config = dataclasses.replace(config, background=scene_background(scene.train, config))
    if grid_config is None:
        cams = scene.train.cameras
        grid_config = default_grid(max(cams.width, cams.height))
    field_config = default_field_config(scene.bbox_min, scene.bbox_max, config.field_margin, grid_config)
    eval_render_config = eval_render_config or dataclasses.replace(
        render_config, n_samples=max(render_config.n_samples, EVAL_SAMPLES_PER_RAY), sample_budget=0
    )
    cfg = {
        "field": field_config.to_dict(),
        "render": dataclasses.asdict(eval_render_config),
        "train_render": dataclasses.asdict(render_config),
        "occupancy": dataclasses.asdict(occupancy_config),
        "train": dataclasses.asdict(config),
        "scene": {
            "data": os.path.abspath(scene_dir),
            "json": scene.path,
            "bbox_min": scene.bbox_min.tolist(),
            "bbox_max": scene.bbox_max.tolist(),
            "bbox_source": scene.bbox_source,
        },
    }
    files.write_json(os.path.join(run_dir, CONFIG_FILE), cfg)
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

    key = jax.random.PRNGKey(config.seed)
    key, k_init = jax.random.split(key)
    state = init_state(k_init, field_config, config)
    grid = occupancy.init_grid(occupancy_config, scene.bbox_min, scene.bbox_max)
    pool = _RayPool(scene.train, config.background, config.seed, config.random_background_for_hits)

    bar = tqdm(range(config.steps), desc="nerf fit", disable=not progress, dynamic_ncols=True)
    start = time.perf_counter()
    stats, samples_per_ray = {}, []
    nonfinite_steps = consecutive_nonfinite = 0
    trained_rays = 0.0  # rays that entered the loss (within the sample budget)
    for step in bar:
        key, k_step, k_occ = jax.random.split(key, 3)
        if step >= config.occupancy_start and step % config.occupancy_every == 0:
            grid = update_occupancy(k_occ, grid, state.params, field_config=field_config, config=occupancy_config)
        batch = pool.batch(config.batch_rays)
        state, stats = train_step(
            state, grid, batch, k_step,
            field_config=field_config, render_config=render_config, config=config,
        )
        trained_rays += float(stats["complete"]) * config.batch_rays
        if bool(stats["finite"]):
            consecutive_nonfinite = 0
        else:
            nonfinite_steps += 1
            consecutive_nonfinite += 1
            if consecutive_nonfinite >= config.max_consecutive_nonfinite:
                raise NonFiniteLossError(
                    f"nerf fit {scene_dir}: {consecutive_nonfinite} consecutive non-finite steps "
                    f"(last: step {step}, loss {float(stats['loss'])}); checkpoints in "
                    f"{os.path.join(run_dir, CHECKPOINT_DIR)} predate them. Lower TrainConfig.lr "
                    "or raise max_consecutive_nonfinite."
                )
        if step % 10 == 0 or step == config.steps - 1:
            mse = float(stats["mse"])
            bar.set_postfix(loss=f"{float(stats['loss']):.4f}", psnr=f"{psnr(mse):.2f}",
                            occ=f"{float(occupancy.occupied_fraction(grid)):.3f}",
                            spr=f"{float(stats['samples']) / config.batch_rays:.1f}")
            samples_per_ray.append(float(stats["samples"]) / config.batch_rays)
        if (config.checkpoint_every and (step + 1) % config.checkpoint_every == 0
                and step + 1 < config.steps and consecutive_nonfinite == 0):
            save_checkpoint(run_dir, state, grid)
    jax.block_until_ready(state.params)
    train_seconds = time.perf_counter() - start
    save_checkpoint(run_dir, state, grid)

    held_out = scene.test if len(scene.test.cameras) else scene.train
    values, _ = evaluate_views(
        state.params, grid, held_out, field_config, eval_render_config, config.background
    )
    metrics = {
        "psnr_test": float(np.mean(values)),
        "psnr_test_views": values,
        "eval_split": "test" if len(scene.test.cameras) else "train",
        "n_train_views": len(scene.train.cameras),
        "n_test_views": len(scene.test.cameras),
        "psnr_train_batch_last": psnr(float(stats["mse"])) if stats else None,
        "steps": config.steps,
        "train_seconds": train_seconds,
        "rays_per_second": config.steps * config.batch_rays / max(train_seconds, 1e-9),
        "trained_rays_per_second": trained_rays / max(train_seconds, 1e-9),
        "occupied_fraction": float(occupancy.occupied_fraction(grid)),
        "valid_samples_per_ray_mean": float(np.mean(samples_per_ray)) if samples_per_ray else None,
        "valid_samples_per_ray_last": samples_per_ray[-1] if samples_per_ray else None,
        "nonfinite_steps": nonfinite_steps,
        "background": list(config.background),
        "bbox_source": scene.bbox_source,
    }
    files.write_json(os.path.join(run_dir, METRICS_FILE), metrics)
    return metrics
