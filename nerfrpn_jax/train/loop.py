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
run computes the same updates as an uninterrupted one.

Non-finite steps are skipped by the train step itself; the loop logs each one with its
scenes, and after ``config.train.max_consecutive_nonfinite`` consecutive ones raises
`NonFiniteLossError`. No checkpoint is written while a run of non-finite steps is ongoing,
so the newest checkpoint is the last good state.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from nerfrpn_jax.train import config_utils, input_pipeline, optim
from nerfrpn_jax.train import step as step_lib
from nerfrpn_jax.train.state import TrainableModel, TrainState, create_train_state, replicate, to_host, unreplicate_to_host

log = logging.getLogger("nerfrpn_jax.train")


class NonFiniteLossError(RuntimeError):
    """Too many consecutive non-finite training steps; the run was stopped."""


class TrainSetupError(ValueError):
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
    out = {"loss": float(metrics["loss"]), "grad_norm": float(metrics["grad_norm"]), "lr": float(metrics["lr"])}
    out.update({k: float(v) for k, v in metrics["parts"].items()})
    return out


def _first_device(tree):
    return jax.tree.map(lambda x: x[0], tree)


class _Logger:
    """TensorBoard writer (process 0 only) + a log file handler."""

    def __init__(self, workdir: Path, enabled: bool, purge_step: int | None):
        self.writer = None
        self.handler = None
        if not enabled:
            return
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(logdir=str(workdir / "tensorboard"), purge_step=purge_step)
        self.handler = logging.FileHandler(workdir / "train.log")
        self.handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(self.handler)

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


def evaluate(
    predict_fn,
    replicated_state,
    info: input_pipeline.SplitInfo,
    source: input_pipeline.SceneSource,
    *,
    local_devices: int,
    per_device: int,
    eval_config,
) -> dict:
    """Proposals for every scene of ``info`` (pmapped ``predict_fn``) -> `evaluate_proposals`."""
    from nerfrpn_jax.evaluation import evaluate_proposals

    pred_boxes, pred_scores, gt_boxes = [], [], []
    for batch in input_pipeline.eval_batches(source, info, local_devices=local_devices, per_device=per_device):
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
      ValueError / FileNotFoundError: a bad config, dataset or workdir (clear message).
    """
    from tqdm import tqdm

    from nerfrpn_jax.train.checkpoint import RunCheckpoints

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    # pmap over all devices of all processes unless a (single-process) subset is asked for:
    # an explicit device list would confine the collectives to this process.
    pmap_devices = list(devices) if devices else None
    if pmap_devices is not None and jax.process_count() > 1:
        raise TrainSetupError("an explicit device list is only supported in a single-process run")
    devices = pmap_devices or jax.local_devices()
    local_devices = len(devices)
    process_index, process_count = jax.process_index(), jax.process_count()
    is_main = process_index == 0
    tc, dc = config.train, config.data

    if not dc.root:
        raise TrainSetupError("set the dataset directory: --config.data.root=DIR")
    augment = step_lib.augment_kwargs(config.augment)
    rot90 = augment is not None and augment["p_rot90"] > 0
    train_names = input_pipeline.load_split_names(dc.root, dc.split_file, dc.train_split)
    train_info = input_pipeline.scan_split(
        dc.root, train_names, pad_multiple=dc.pad_multiple, square_xy=rot90,
        pad_shape=tuple(dc.pad_shape) if dc.pad_shape else None, max_boxes=dc.max_boxes,
    )
    eval_info = None
    if config.eval.every_epochs > 0 or config.eval.at_end:
        eval_names = input_pipeline.load_split_names(dc.root, dc.split_file, dc.eval_split)
        if eval_names:
            eval_info = input_pipeline.scan_split(
                dc.root, eval_names, pad_multiple=dc.pad_multiple, max_boxes=dc.max_boxes,
            )
        else:
            log.warning("split %r is empty: no evaluation", dc.eval_split)
    source = source or input_pipeline.SceneSource(dc.root, density=dc.density, cache_size=dc.cache_scenes)
    try:
        batches = input_pipeline.TrainBatches(
            source, train_info, seed=dc.shuffle_seed, global_batch=tc.batch_size, process_index=process_index,
            process_count=process_count, local_devices=local_devices, prefetch=dc.prefetch, workers=dc.workers,
        )
        num_steps = total_steps(tc, batches.steps_per_epoch)
    except ValueError as e:
        raise TrainSetupError(str(e)) from e

    if model is None:
        from nerfrpn_jax.train.model import build_trainable

        model = build_trainable(config)
    tx = optim.make_optimizer(config.optim)
    schedule = optim.make_schedule(config.optim, num_steps)
    example = _first_device(batches.batch(0).arrays)
    state = create_train_state(model, tx, example, config.seed)

    checkpoints = RunCheckpoints(workdir, keep=tc.keep_checkpoints, best_metric=config.eval.best_metric)
    best_value, best_step = None, None
    if checkpoints.latest_step() is not None and not resume:
        raise TrainSetupError(
            f"{workdir} already holds checkpoints (latest step {checkpoints.latest_step()}): "
            "pass --resume to continue that run, or use a new --workdir"
        )
    if resume and checkpoints.latest_step() is not None:
        host_state, meta = checkpoints.restore_latest(to_host(state))
        state = jax.tree.map(np.asarray, host_state)
        best_value, best_step = meta.get("best_value"), meta.get("best_step")
    saved_config = workdir / "config.json"
    if resume and saved_config.is_file():
        import json

        changes = config_utils.config_differences(
            json.loads(saved_config.read_text()), json.loads(config_utils.config_to_json(config)))
        for line in changes:
            log.warning("config changed on resume: %s", line)
    if is_main:
        config_utils.write_config(config, saved_config)

    start = int(state.step)
    logger = _Logger(workdir, is_main, purge_step=start if start > 0 else None)
    log.info(
        "%s; %d train scenes padded to %s (max %d boxes), %d steps/epoch, steps %d -> %d, "
        "global batch %d on %d process(es) x %d device(s)%s",
        model.description or "model", len(train_info), train_info.pad_shape, train_info.max_boxes,
        batches.steps_per_epoch, start, num_steps, tc.batch_size, process_count, local_devices,
        f", resumed from step {start}" if start else "",
    )

    p_state = replicate(state, devices, axis_name=step_lib.AXIS_NAME)
    p_train = step_lib.pmap_train_step(
        step_lib.make_train_step(model, tx, schedule, augment=augment), devices=pmap_devices)
    p_predict = jax.pmap(step_lib.make_predict_step(model), axis_name=step_lib.AXIS_NAME, devices=pmap_devices)
    eval_every = int(config.eval.every_epochs) * batches.steps_per_epoch
    evaluations = []

    def host_state():
        return unreplicate_to_host(p_state)

    def save_latest(step: int):
        checkpoints.save_latest(step, host_state(), {"step": step, "best_value": best_value, "best_step": best_step})

    consecutive_bad = 0
    window: list[dict] = []
    bar = tqdm(total=num_steps, initial=start, disable=not (progress and is_main), dynamic_ncols=True,
               desc="train", unit="step")
    timer_start, timed_steps = None, 0
    try:
        for step, batch in batches.iterate(start, num_steps):
            p_state, metrics = p_train(p_state, batch.arrays)
            metrics = jax.device_get(metrics)
            done = step + 1
            if timer_start is None:  # the first step includes compilation
                timer_start = time.perf_counter()
            else:
                timed_steps += 1
            scalars = _scalar_metrics(_first_device(metrics))
            if not bool(metrics["finite"][0]):
                consecutive_bad += 1
                bad_inputs = [n for dev, ok in zip(batch.names, metrics["input_finite"]) for n, o in zip(dev, ok)
                              if n and not o]
                where = f"process {process_index}: " if process_count > 1 else ""
                log.warning(
                    "%sstep %d: non-finite loss %s on scenes %s%s; update skipped (%d consecutive, limit %d)",
                    where, step, scalars["loss"], ", ".join(batch.flat_names()),
                    f" (non-finite input grid: {', '.join(bad_inputs)})" if bad_inputs else "",
                    consecutive_bad, tc.max_consecutive_nonfinite,
                )
                logger.scalars("train", {"nonfinite_steps": consecutive_bad}, done)
                if consecutive_bad >= tc.max_consecutive_nonfinite:
                    last = checkpoints.latest_step()
                    raise NonFiniteLossError(
                        f"stopped after {consecutive_bad} consecutive non-finite training steps (last: step {step}, "
                        f"scenes {', '.join(batch.flat_names())}). Parameters were not updated by those steps; "
                        + (f"the last good checkpoint is step {last} in {workdir / 'checkpoints' / 'latest'}. "
                           if last is not None else "no checkpoint was written yet. ")
                        + "Check the data (nerfrpn data validate) and the density convention, or lower "
                        "config.optim.lr; raise config.train.max_consecutive_nonfinite to tolerate more."
                    )
            else:
                consecutive_bad = 0
                window.append(scalars)

            rate = timed_steps / (time.perf_counter() - timer_start) if timed_steps else float("nan")
            bar.set_postfix({k: f"{v:.4g}" for k, v in scalars.items() if k not in ("lr", "grad_norm")}
                            | {"steps/s": f"{rate:.3g}"}, refresh=False)
            bar.update(1)
            if window and (done % tc.log_every_steps == 0 or done == num_steps):
                mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
                logger.scalars("train", mean | {"steps_per_sec": rate}, done)
                log.info("step %d: %s, %.3g steps/s", done,
                         ", ".join(f"{k} {v:.4g}" for k, v in mean.items()), rate)
                window = []

            evaluate_now = eval_info is not None and (
                (eval_every > 0 and done % eval_every == 0) or (done == num_steps and config.eval.at_end))
            if evaluate_now:
                metrics_eval = evaluate(
                    p_predict, p_state, eval_info, source, local_devices=local_devices,
                    per_device=config.eval.batch_per_device, eval_config=config.eval)
                evaluations.append((done, metrics_eval))
                headline = _headline(metrics_eval)
                logger.scalars("eval", headline, done)
                value = metrics_eval.get(config.eval.best_metric)
                log.info("step %d: eval on %s (%d scenes): %s", done, dc.eval_split, len(eval_info),
                         ", ".join(f"{k} {v:.4f}" for k, v in headline.items()))
                if consecutive_bad == 0 and checkpoints.is_improvement(value, best_value):
                    best_value, best_step = float(value), done
                    checkpoints.save_best(done, host_state(), {"step": done, "best_value": best_value,
                                                              "best_step": best_step, "metrics": headline})
                    log.info("step %d: new best %s %.4f", done, config.eval.best_metric, best_value)
            checkpoint_now = (tc.checkpoint_every_steps > 0 and done % tc.checkpoint_every_steps == 0) \
                or done == num_steps or evaluate_now
            if checkpoint_now:
                if consecutive_bad == 0:
                    save_latest(done)
                else:
                    log.warning("step %d: checkpoint skipped during a run of non-finite steps", done)
    finally:
        bar.close()
        logger.close()
        checkpoints.close()
    final = host_state()
    log.info("finished at step %d%s", int(final.step),
             f"; best {config.eval.best_metric} {best_value:.4f} at step {best_step}" if best_value is not None else "")
    return TrainResult(state=final, step=int(final.step), evaluations=evaluations, workdir=workdir)
