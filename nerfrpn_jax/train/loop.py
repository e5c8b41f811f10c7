"""The training loop: data, model, pmapped steps, logging, evaluation and checkpoints.

`train(config, workdir)` runs ``config.train.num_steps`` iterations (or
``num_epochs x steps_per_epoch`` when that is 0) of the pmapped train step
(`nerfrpn_jax.train.step`) over all local devices of every process, and writes under
``workdir``:

* ``config.json``: the resolved config;
* ``train.log``: the log (process 0);
* ``tensorboard/``: TensorBoard event files (tensorboardX): ``train/loss``, ``train/<part>``,
  ``train/lr``, ``train/grad_norm``, ``train/steps_per_sec``, ``train/nonfinite_steps`` and
  ``eval/<metric>`` (recall, AR, AP of `nerfrpn_jax.evaluation.evaluate_proposals`);
* ``checkpoints/latest`` and ``checkpoints/best`` (`nerfrpn_jax.train.checkpoint`): latest
  every ``checkpoint_every_steps``, at every evaluation and at the end; best whenever an
  evaluation improves ``config.eval.best_metric`` (recall_50 by default).

``resume=True`` restores the latest checkpoint: step, parameters, batch-norm statistics,
optimizer state (so the schedule position), the base key and the best metric so far. The
data order and augmentation are functions of the step (input_pipeline, step), so a resumed
run computes the same updates as an uninterrupted one. ``config.train.init_from`` warm-starts a
fresh run from another detector checkpoint (`warm_start`: fine-tuning); a resume ignores it.

Non-finite steps are skipped by the train step itself; the loop logs each one with its
scenes, and after ``config.train.max_consecutive_nonfinite`` consecutive ones raises
`NonFiniteLossError`. No checkpoint is written while a run of non-finite steps is ongoing,
so the newest checkpoint is the last good state.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np
from flax import traverse_util

from nerfrpn_jax import files
from nerfrpn_jax.errors import InputError
from nerfrpn_jax.train import config_utils, input_pipeline, optim
from nerfrpn_jax.train import step as step_lib
from nerfrpn_jax.train.checkpoint import CONFIG_FILE, RunCheckpoints, saved_latest_step
from nerfrpn_jax.train.state import (
    TrainableModel,
    TrainState,
    create_train_state,
    replicate,
    unreplicate_to_host,
)
from nerfrpn_jax.training import NonFiniteGuard, NonFiniteLossError, progress_bar

log = logging.getLogger("nerfrpn_jax.train")


class TrainSetupError(InputError):
    """The config, dataset or workdir does not allow a run to start (the message says why)."""


@dataclasses.dataclass
class TrainResult:
    """What `train` returns.

    Attributes:
      state: the final `TrainState` as host numpy arrays.
      step: iterations done.
      evaluations: [(step, metrics dict), ...] of the evaluations of this call.
      workdir: the run directory.
    """

    state: TrainState
    step: int
    evaluations: list
    workdir: Path


def total_steps(train_config, steps_per_epoch: int) -> int:
    """``num_steps`` if positive, else ``num_epochs * steps_per_epoch``."""
    if train_config.num_steps > 0:
        return int(train_config.num_steps)
    if train_config.num_epochs < 1:
        raise TrainSetupError("set config.train.num_steps or config.train.num_epochs to a positive number")
    return int(train_config.num_epochs) * int(steps_per_epoch)


def _scalar_metrics(metrics: dict) -> dict[str, float]:
    out = {k: float(metrics[k]) for k in ("loss", "grad_norm", "lr")}
    out.update({k: float(v) for k, v in metrics["parts"].items()})
    return out


def _first_device(tree):
    return jax.tree.map(lambda x: x[0], tree)


class _Logger:
    """TensorBoard writer (process 0 only) + a log file handler."""

    def __init__(self, workdir: Path, enabled: bool, purge_step: int | None):
        self.writer = None
        self.handler = None
        self.saved_level = None
        if not enabled:
            return
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(logdir=str(workdir / "tensorboard"), purge_step=purge_step)
        self.handler = logging.FileHandler(workdir / "train.log")
        self.handler.setLevel(logging.INFO)
        self.handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(self.handler)
        if log.getEffectiveLevel() > logging.INFO:  # the log file always gets INFO records
            self.saved_level = log.level
            log.setLevel(logging.INFO)

    def scalars(self, prefix: str, values: dict, step: int) -> None:
        if self.writer is None:
            return
        for key, value in values.items():
            if isinstance(value, int | float | np.floating | np.integer) and math.isfinite(float(value)):
                self.writer.add_scalar(f"{prefix}/{key}", float(value), step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        if self.handler is not None:
            log.removeHandler(self.handler)
            self.handler.close()
        if self.saved_level is not None:
            log.setLevel(self.saved_level)


def evaluate_train_state(
    predict_fn,
    replicated_state,
    info: input_pipeline.SplitInfo,
    source: input_pipeline.SceneSource,
    *,
    local_devices: int,
    per_device: int,
    eval_config,
) -> dict:
    """The training state's proposals for every scene of ``info`` (pmapped ``predict_fn``)
    scored by `evaluate_proposals`.

    In a multi-process run every process evaluates the whole split on its own devices (the
    same scenes, the same replicated parameters), so all processes get the same metrics and
    take the same best-checkpoint decision without exchanging proposals.
    """
    from nerfrpn_jax.evaluation import evaluate_proposals

    pred_boxes, pred_scores, gt_boxes = [], [], []
    batches = input_pipeline.eval_batches(source, info, local_devices=local_devices, per_device=per_device)
    for batch in batches:
        out = jax.device_get(predict_fn(replicated_state, batch.arrays))
        arrays = batch.arrays
        for d in range(local_devices):
            for i in range(per_device):
                if not arrays["valid"][d, i]:
                    continue
                keep = np.asarray(out["valid"][d, i], bool)
                pred_boxes.append(np.asarray(out["boxes"][d, i][keep], np.float64))
                pred_scores.append(np.asarray(out["scores"][d, i][keep], np.float64))
                gt_boxes.append(np.asarray(arrays["boxes"][d, i][arrays["box_mask"][d, i]], np.float64))
    return evaluate_proposals(
        pred_boxes, pred_scores, gt_boxes, top_ks=tuple(eval_config.top_ks),
        iou_thresholds=tuple(eval_config.iou_thresholds),
    )


def _headline(metrics: dict) -> dict[str, float]:
    return {k: v for k, v in metrics.items() if isinstance(v, float) and not k.startswith("per_scene")}


@dataclasses.dataclass
class _Setup:
    """What a run needs besides its state: data, model, optimizer, schedule."""

    train_info: input_pipeline.SplitInfo
    eval_info: input_pipeline.SplitInfo | None
    source: input_pipeline.SceneSource
    batches: input_pipeline.TrainBatches
    num_steps: int
    augment: dict | None
    model: TrainableModel
    tx: object
    schedule: object
    example: dict


def _prepare(config, *, source, model, local_devices: int) -> _Setup:
    """Scans the splits, fixes the batch geometry, builds the model and the optimizer."""
    tc, dc = config.train, config.data
    augment = step_lib.augment_kwargs(config.augment)
    train_names = input_pipeline.load_split_names(dc.root, dc.split_file, dc.train_split)
    train_info = input_pipeline.scan_split(
        dc.root, train_names, pad_multiple=dc.pad_multiple,
        square_xy=augment is not None and augment["p_rot90"] > 0,
        pad_shape=tuple(dc.pad_shape) if dc.pad_shape else None, max_boxes=dc.max_boxes,
    )
    longest = max(max(shape) for shape in train_info.shapes)
    if dc.max_res and longest != dc.max_res:
        log.warning("the longest grid side in %s is %d voxels, but config.data.max_res is %d (preset %s): "
                    "check that the preset matches the data", dc.train_split, longest, dc.max_res, dc.preset)
    eval_info = None
    if config.eval.every_epochs > 0 or config.eval.at_end:
        eval_names = input_pipeline.load_split_names(dc.root, dc.split_file, dc.eval_split)
        if eval_names:
            eval_info = input_pipeline.scan_split(dc.root, eval_names, pad_multiple=dc.pad_multiple,
                                                  max_boxes=dc.max_boxes)
        else:
            log.warning("split %r is empty: no evaluation", dc.eval_split)
    from nerfrpn_jax.train.model import category_names

    source = source or input_pipeline.SceneSource(dc.root, density=dc.density, cache_size=dc.cache_scenes,
                                                  categories=category_names(config))
    try:
        batches = input_pipeline.TrainBatches(
            source, train_info, seed=dc.shuffle_seed, global_batch=tc.batch_size,
            process_index=jax.process_index(), process_count=jax.process_count(), local_devices=local_devices,
            prefetch=dc.prefetch, workers=dc.workers,
        )
        num_steps = total_steps(tc, batches.steps_per_epoch)
        if model is None:
            from nerfrpn_jax.train.model import build_trainable

            model = build_trainable(config)
        tx = optim.make_optimizer(config.optim)
        schedule = optim.make_schedule(config.optim, num_steps)
    except ValueError as e:
        raise TrainSetupError(str(e)) from e
    example = _first_device(batches.batch(0).arrays)
    return _Setup(train_info, eval_info, source, batches, num_steps, augment, model, tx, schedule, example)


def _nonfinite_error(count: int, step: int, names: list[str], last_checkpoint: int | None, workdir: Path):
    where = (f"the last good checkpoint is step {last_checkpoint} in {workdir / 'checkpoints' / 'latest'}. "
             if last_checkpoint is not None else "no checkpoint was written yet. ")
    return NonFiniteLossError(
        f"stopped after {count} consecutive non-finite training steps (last: step {step}, scenes "
        f"{', '.join(names)}). Parameters were not updated by those steps; {where}Check the data "
        "(nerfrpn data validate) and its density convention, or lower config.optim.lr; raise "
        "config.train.max_consecutive_nonfinite to tolerate more."
    )


def train(
    config,
    workdir,
    *,
    resume: bool = False,
    source: input_pipeline.SceneSource | None = None,
    model: TrainableModel | None = None,
    devices: Sequence | None = None,
    progress: bool = True,
) -> TrainResult:
    """Trains per ``config`` in ``workdir`` (module docstring).

    Args:
      config: the ml_collections config (configs/*.py).
      workdir: run directory (created).
      resume: continue from the latest checkpoint in ``workdir`` (a fresh start when there is
        none). Without it, a workdir that already holds checkpoints is refused.
      source: scene loader (default: `input_pipeline.SceneSource` over ``config.data.root``).
      model: the `TrainableModel` (default: `nerfrpn_jax.train.model.build_trainable(config)`).
      devices: a subset of the local devices to use in a single-process run (default: all
        devices of all processes).
      progress: show a tqdm bar (process 0).

    Raises:
      NonFiniteLossError: ``config.train.max_consecutive_nonfinite`` consecutive non-finite steps.
      TrainSetupError: a config, workdir or batch geometry that cannot work (clear message).
      nerfrpn_jax.data.layout.DatasetError: missing or malformed data.
    """
    if not config.data.root:
        raise TrainSetupError("set the dataset directory: --config.data.root=DIR")
    # pmap over all devices of all processes unless a (single-process) subset is asked for:
    # an explicit device list would confine the collectives to this process.
    pmap_devices = list(devices) if devices else None
    if pmap_devices is not None and jax.process_count() > 1:
        raise TrainSetupError("an explicit device list is only supported in a single-process run")
    workdir = Path(workdir)
    latest = saved_latest_step(workdir)
    if latest is not None and not resume:
        raise TrainSetupError(
            f"{workdir} already holds checkpoints (latest step {latest}): "
            "pass --resume to continue that run, or use a new --workdir"
        )
    # Data, model and batch geometry are checked before anything is written to the workdir.
    setup = _prepare(config, source=source, model=model,
                     local_devices=len(pmap_devices or jax.local_devices()))
    workdir.mkdir(parents=True, exist_ok=True)
    checkpoints = RunCheckpoints(workdir, keep=config.train.keep_checkpoints,
                                 best_metric=config.eval.best_metric)
    try:
        return _Run(config, workdir, setup, checkpoints, pmap_devices, resume).loop(progress)
    finally:
        checkpoints.close()


def warm_start(state: TrainState, source: str, tx) -> tuple[TrainState, str]:
    """``state`` with the parameters and model state (batch-norm statistics) of the detector
    checkpoint ``source`` (a workdir, a checkpoints/{best,latest}/<step> folder, or "shipped")
    and a fresh optimizer state (step, key and schedule start from scratch), and a note naming
    the checkpoint for the log. A two-stage model may start from an RPN checkpoint: its
    second-stage parameters (``params["rcnn"]``), absent there, keep their initialisation (so
    do the second-stage layers a two-stage checkpoint lacks, e.g. the grid branch of
    `rcnn_head.RCNNHead`, added beside the checkpoint's head); an
    RPN may start from a two-stage checkpoint (the shipped model is one): it takes the RPN's
    variables and leaves the second stage's.

    Raises:
      TrainSetupError: the checkpoint's variables do not match the configured model (the first
        differing name or shape is named).
      CheckpointError: ``source`` is not a readable checkpoint.
    """
    from nerfrpn_jax.train.trained_model import load_model

    loaded = load_model(None if source == "shipped" else source)
    params = loaded.variables["params"]
    model_state = {k: v for k, v in loaded.variables.items() if k != "params"}
    rpn_of_two_stage = "rcnn" in params and "rcnn" not in state.params
    if rpn_of_two_stage:
        params = {k: v for k, v in params.items() if k != "rcnn"}
    for name, new, old in (("params", params, state.params), ("model_state", model_state, state.model_state)):
        got = jax.tree_util.tree_flatten_with_path(new)[0]
        want = jax.tree_util.tree_flatten_with_path(old)[0]
        got_shapes = {jax.tree_util.keystr(p): np.shape(a) for p, a in got}
        kept = 0
        for path, leaf in want:
            key = jax.tree_util.keystr(path)
            if name == "params" and key.startswith("['rcnn']") and key not in got_shapes:
                kept += 1  # stage 2 on top of an RPN checkpoint
                continue
            if got_shapes.get(key) != np.shape(leaf):
                found = "missing" if key not in got_shapes else f"shape {got_shapes[key]}"
                raise TrainSetupError(
                    f"train.init_from={source}: {name}{key} is {found} in {loaded.path}, the "
                    f"configured model has shape {np.shape(leaf)}"
                )
        if len(got) != len(want) - kept:
            raise TrainSetupError(f"train.init_from={source}: {len(got)} {name} arrays, the model has "
                                  f"{len(want)}")
    if "rcnn" in state.params:  # the kept second-stage arrays, beside the loaded ones
        merged = {**traverse_util.flatten_dict(state.params["rcnn"]),
                  **traverse_util.flatten_dict(params.get("rcnn", {}))}
        params = {**params, "rcnn": traverse_util.unflatten_dict(merged)}
    params = jax.tree.map(np.asarray, params)
    state = state.replace(params=params, model_state=jax.tree.map(np.asarray, model_state),
                          opt_state=tx.init(params))
    return state, (f"warm start from {loaded.path} ({loaded.kind} checkpoint, step {loaded.step}"
                   f"{'; its RPN only' if rpn_of_two_stage else ''})")


class _Run:
    """One call of `train`: the replicated state and the loop around the pmapped steps."""

    def __init__(self, config, workdir: Path, setup: _Setup, checkpoints, pmap_devices, resume: bool):
        self.config, self.workdir, self.setup, self.checkpoints = config, workdir, setup, checkpoints
        self.is_main = jax.process_index() == 0
        self.best_value, self.best_step = None, None
        self.evaluations: list = []
        self.guard = NonFiniteGuard(config.train.max_consecutive_nonfinite)
        self.start_note = ""
        state = self._initial_state(resume)
        self._write_config(resume)
        self.start = int(state.step)
        devices = pmap_devices or jax.local_devices()
        self.local_devices = len(devices)
        self.p_state = replicate(state, devices, axis_name=step_lib.AXIS_NAME)
        from nerfrpn_jax.train.model import trainable_mask

        self.p_train = step_lib.pmap_train_step(
            step_lib.make_train_step(setup.model, setup.tx, setup.schedule, augment=setup.augment,
                                     trainable=trainable_mask(config, state.params)),
            devices=pmap_devices)
        self.p_predict = jax.pmap(step_lib.make_predict_step(setup.model), axis_name=step_lib.AXIS_NAME,
                                  devices=pmap_devices)

    def _initial_state(self, resume: bool) -> TrainState:
        s, seed = self.setup, self.config.seed
        if resume and self.checkpoints.latest_step() is not None:
            # the restore target only needs shapes and dtypes: no initialisation is run
            abstract = jax.eval_shape(lambda: create_train_state(s.model, s.tx, s.example, seed))
            target = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), abstract)
            try:
                state, meta = self.checkpoints.restore_latest(target)
            except (ValueError, KeyError, TypeError) as e:
                changed = "; ".join(self._config_changes()[:6]) or "no recorded setting differs"
                raise TrainSetupError(
                    f"--resume: the checkpoint in {self.workdir} does not fit this config's model "
                    f"(changed: {changed}); resume with the run's own config or use a new --workdir"
                ) from e
            self.best_value, self.best_step = meta.get("best_value"), meta.get("best_step")
            return state
        if resume:
            log.info("no checkpoint in %s: starting from scratch", self.workdir)
        state = create_train_state(s.model, s.tx, s.example, seed)
        source = self.config.train.get("init_from", "")
        if source:
            state, note = warm_start(state, source, s.tx)
            self.start_note = f", {note}"
        return state

    def _config_changes(self) -> list[str]:
        """``key: old -> new`` between the workdir's config.json and this config ([] if none)."""
        path = self.workdir / CONFIG_FILE
        if not path.is_file():
            return []
        old = files.read_json(path, "config", error=TrainSetupError)
        return config_utils.config_differences(old, json.loads(config_utils.config_to_json(self.config)))

    def _write_config(self, resume: bool) -> None:
        path = self.workdir / CONFIG_FILE
        if resume:
            for line in self._config_changes():
                log.warning("config changed on resume: %s", line)
        if self.is_main:
            config_utils.write_config(self.config, path)

    def host_state(self) -> TrainState:
        return unreplicate_to_host(self.p_state)

    def loop(self, progress: bool) -> TrainResult:
        s, tc = self.setup, self.config.train
        logger = _Logger(self.workdir, self.is_main, purge_step=self.start if self.start > 0 else None)
        log.info(
            "%s; %d train scenes padded to %s (max %d boxes), %d steps/epoch, steps %d -> %d, "
            "global batch %d on %d process(es) x %d device(s)%s",
            s.model.description or "model", len(s.train_info), s.train_info.pad_shape, s.train_info.max_boxes,
            s.batches.steps_per_epoch, self.start, s.num_steps, tc.batch_size, jax.process_count(),
            self.local_devices, f", resumed from step {self.start}" if self.start else self.start_note,
        )
        bar = progress_bar(total=s.num_steps, initial=self.start, enabled=progress and self.is_main,
                           desc="train", unit="step")
        window: list[dict] = []
        timer_start, timed_steps = None, 0
        try:
            for step, batch in s.batches.iterate(self.start, s.num_steps):
                self.p_state, metrics = self.p_train(self.p_state, batch.arrays)
                metrics = jax.device_get(metrics)
                done = step + 1
                if timer_start is None:  # the first step includes compilation
                    timer_start = time.perf_counter()
                else:
                    timed_steps += 1
                rate = timed_steps / (time.perf_counter() - timer_start) if timed_steps else float("nan")
                scalars = _scalar_metrics(_first_device(metrics))
                finite = bool(metrics["finite"][0])
                stop = self.guard.record(finite)
                if finite:
                    window.append(scalars)
                else:
                    self._on_nonfinite(step, batch, metrics, scalars, logger, stop)
                bar.set_postfix({k: f"{v:.4g}" for k, v in scalars.items() if k not in ("lr", "grad_norm")}
                                | {"steps/s": f"{rate:.3g}"}, refresh=False)
                bar.update(1)
                if window and (done % tc.log_every_steps == 0 or done == s.num_steps):
                    mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
                    logger.scalars("train", mean | {"steps_per_sec": rate}, done)
                    log.info("step %d: %s, %.3g steps/s", done,
                             ", ".join(f"{k} {v:.4g}" for k, v in mean.items()), rate)
                    window = []
                evaluated = self._maybe_evaluate(done, logger)
                if evaluated or done == s.num_steps or (
                        tc.checkpoint_every_steps > 0 and done % tc.checkpoint_every_steps == 0):
                    self._save_latest(done)
        finally:
            bar.close()
            logger.close()
        final = self.host_state()
        log.info("finished at step %d%s", int(final.step),
                 f"; best {self.config.eval.best_metric} {self.best_value:.4f} at step {self.best_step}"
                 if self.best_value is not None else "")
        return TrainResult(state=final, step=int(final.step), evaluations=self.evaluations,
                           workdir=self.workdir)

    def _on_nonfinite(self, step: int, batch, metrics: dict, scalars: dict, logger: _Logger,
                      stop: bool) -> None:
        limit = self.guard.limit
        names = batch.flat_names()
        bad_inputs = [n for dev_names, ok in zip(batch.names, metrics["input_finite"])
                      for n, o in zip(dev_names, ok) if n and not o]
        log.warning(
            "%sstep %d: non-finite loss %s on scenes %s%s; update skipped (%d consecutive, limit %d)",
            f"process {jax.process_index()}: " if jax.process_count() > 1 else "", step, scalars["loss"],
            ", ".join(names), f" (non-finite input grid: {', '.join(bad_inputs)})" if bad_inputs else "",
            self.guard.consecutive, limit,
        )
        logger.scalars("train", {"nonfinite_steps": self.guard.consecutive}, step + 1)
        if stop:
            raise _nonfinite_error(self.guard.consecutive, step, names, self.checkpoints.latest_step(),
                                   self.workdir)

    def _maybe_evaluate(self, done: int, logger: _Logger) -> bool:
        s, ec = self.setup, self.config.eval
        every = int(ec.every_epochs) * s.batches.steps_per_epoch
        due = (every > 0 and done % every == 0) or (done == s.num_steps and ec.at_end)
        if s.eval_info is None or not due:
            return False
        metrics = evaluate_train_state(self.p_predict, self.p_state, s.eval_info, s.source,
                           local_devices=self.local_devices, per_device=ec.batch_per_device, eval_config=ec)
        self.evaluations.append((done, metrics))
        headline = _headline(metrics)
        logger.scalars("eval", headline, done)
        log.info("step %d: eval on %s (%d scenes): %s", done, self.config.data.eval_split, len(s.eval_info),
                 ", ".join(f"{k} {v:.4f}" for k, v in headline.items()))
        value = metrics.get(ec.best_metric)
        if self.guard.consecutive == 0 and self.checkpoints.is_improvement(value, self.best_value):
            self.best_value, self.best_step = float(value), done
            self.checkpoints.save_best(done, self.host_state(), self._meta(done) | {"metrics": headline})
            log.info("step %d: new best %s %.4f", done, ec.best_metric, self.best_value)
        return True

    def _meta(self, step: int) -> dict:
        return {"step": step, "best_value": self.best_value, "best_step": self.best_step}

    def _save_latest(self, done: int) -> None:
        if self.guard.consecutive:
            log.warning("step %d: no checkpoint during a run of non-finite steps", done)
            return
        self.checkpoints.save_latest(done, self.host_state(), self._meta(done))
