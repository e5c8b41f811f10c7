"""The checkpoint format of a training run: written here, found and read here (one owner).

Layout of a training workdir (``nerfrpn train``)::

    WORKDIR/config.json                   the resolved training config (`CONFIG_FILE`)
    WORKDIR/checkpoints/latest/<step>/    orbax items "state" (TrainState as host arrays) + "meta" (JSON)
    WORKDIR/checkpoints/best/<step>/      the same, for the evaluation with the highest ``best_metric``

The state is stored as its flax state dict (nested dicts of arrays) and restored into the
structure of a target state. ``meta`` holds what a resume needs besides the state (``step``,
``best_value``, ``best_step``) and, for best checkpoints, the metrics that made them best.

Atomicity: orbax writes each checkpoint into a temporary directory and renames it to
``<step>`` only when every item is complete, so a process killed mid-save leaves either the
previous checkpoints or the new one, never a partial ``<step>``; leftover temporary
directories are removed when the next run opens the directory. Saves are synchronous.
In a multi-process run every process calls the same methods (orbax coordinates them; the
replicated host arrays are written once), and the workdir must be on a shared filesystem.

Writing and resuming: `RunCheckpoints`. Reading for another use (inference, warm starts):
`find_checkpoint` (a workdir -> its best, else latest, step folder), `load_training_config`,
`read_state` (the raw "state" item) and `check_variables` (restored arrays against the
variables a model expects); `nerfrpn_jax.train.trained_model` builds a detector from them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization

from nerfrpn_jax.errors import InputError

CONFIG_FILE = "config.json"
CHECKPOINTS_DIR = "checkpoints"
LATEST_DIR, BEST_DIR = "latest", "best"
CHECKPOINT_KINDS = (BEST_DIR, LATEST_DIR)  # the order `find_checkpoint` looks in
STATE_ITEM, META_ITEM = "state", "meta"


class CheckpointError(InputError):
    """A checkpoint is missing or unusable (the message says what and where)."""


def _manager(directory: Path, max_to_keep: int) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep,
        create=True,
        cleanup_tmp_directories=True,
        enable_async_checkpointing=False,
    )
    return ocp.CheckpointManager(directory, options=options)


class RunCheckpoints:
    """The latest and best checkpoints of one workdir.

    Args:
      workdir: the run directory (``checkpoints/`` is created inside).
      keep: how many latest checkpoints to keep (>= 1).
      best_metric: the metric key that ranks evaluations (higher is better).
    """

    def __init__(self, workdir, *, keep: int = 2, best_metric: str = "recall_50"):
        root = Path(workdir).absolute() / CHECKPOINTS_DIR
        self.best_metric = best_metric
        self.latest = _manager(root / LATEST_DIR, max(1, int(keep)))
        self.best = _manager(root / BEST_DIR, 1)

    def latest_step(self) -> int | None:
        return self.latest.latest_step()

    def best_step(self) -> int | None:
        return self.best.latest_step()

    @staticmethod
    def _save(manager, step: int, state, meta: dict) -> None:
        tree = serialization.to_state_dict(state)
        manager.save(
            int(step),
            args=ocp.args.Composite(**{STATE_ITEM: ocp.args.StandardSave(tree),
                                       META_ITEM: ocp.args.JsonSave(meta)}),
            force=True,
        )
        manager.wait_until_finished()

    def save_latest(self, step: int, state, meta: dict) -> None:
        """Saves ``state`` (a pytree of host numpy arrays) and ``meta`` (JSON-able) at ``step``."""
        if self.latest.latest_step() == int(step):
            return
        self._save(self.latest, step, state, meta)

    def is_improvement(self, value: float, best_value: float | None) -> bool:
        """Whether ``value`` of ``best_metric`` beats ``best_value`` (NaN never does)."""
        if value is None or not math.isfinite(value):
            return False
        return best_value is None or value > best_value

    def save_best(self, step: int, state, meta: dict) -> None:
        """Replaces the best checkpoint with ``state`` at ``step`` (call after `is_improvement`)."""
        if self.best.latest_step() == int(step):
            return
        self._save(self.best, step, state, meta)

    @staticmethod
    def _restore(manager, step: int, target_state):
        target = serialization.to_state_dict(target_state)
        restored = manager.restore(
            int(step),
            args=ocp.args.Composite(**{STATE_ITEM: ocp.args.StandardRestore(target),
                                       META_ITEM: ocp.args.JsonRestore()}),
        )
        return serialization.from_state_dict(target_state, restored[STATE_ITEM]), dict(restored[META_ITEM])

    def restore_latest(self, target_state):
        """(state, meta) of the latest checkpoint, with ``target_state``'s tree structure.

        Raises CheckpointError when there is none.
        """
        step = self.latest.latest_step()
        if step is None:
            raise CheckpointError(f"no checkpoint under {self.latest.directory}")
        return self._restore(self.latest, step, target_state)

    def close(self) -> None:
        """Closes both managers (idempotent)."""
        if not getattr(self, "_closed", False):
            self.latest.close()
            self.best.close()
            self._closed = True


def saved_latest_step(workdir) -> int | None:
    """The step of the newest ``checkpoints/latest/<step>`` of ``workdir`` (None if none), read
    from the folder names without opening a manager (which would create the folders)."""
    steps = _step_dirs(Path(workdir) / CHECKPOINTS_DIR / LATEST_DIR)
    return int(steps[-1].name) if steps else None


def _step_dirs(directory: Path) -> list[Path]:
    if not directory.is_dir():
        return []
    steps = [p for p in directory.iterdir() if p.is_dir() and p.name.isdigit()]
    return sorted(steps, key=lambda p: int(p.name))


def find_checkpoint(path) -> tuple[Path, Path, str]:
    """(workdir, step folder, kind) of a workdir (its best checkpoint, else its latest) or of
    one step folder ``WORKDIR/checkpoints/{best,latest}/<step>``.

    Raises:
      CheckpointError: no config.json, or no checkpoint step under checkpoints/best or
        checkpoints/latest.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: checkpoint not found")
    if path.name.isdigit() and path.parent.name in CHECKPOINT_KINDS:
        workdir, step_dir, kind = path.parent.parent.parent, path, path.parent.name
    else:
        workdir = path
        step_dir, kind = None, None
        for k in CHECKPOINT_KINDS:
            steps = _step_dirs(path / CHECKPOINTS_DIR / k)
            if steps:
                step_dir, kind = steps[-1], k
                break
        if step_dir is None:
            raise CheckpointError(
                f"{path}: no checkpoint: expected a training workdir with checkpoints/best/<step>/ or "
                "checkpoints/latest/<step>/ (from `nerfrpn train`), or such a step folder"
            )
    if not (workdir / CONFIG_FILE).is_file():
        raise CheckpointError(
            f"{workdir}: {CONFIG_FILE} not found next to checkpoints/ (needed to build the model)")
    return workdir, step_dir, kind


def load_training_config(workdir):
    """The ml_collections config saved in ``workdir/config.json``."""
    import ml_collections

    path = Path(workdir) / CONFIG_FILE
    try:
        return ml_collections.ConfigDict(json.loads(path.read_text()))
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: cannot read the training config ({e})") from e


def read_state(step_dir) -> dict:
    """The raw "state" item of a step folder: the TrainState dict (nested dicts of host
    arrays: ``step``, ``params``, ``model_state``, ``opt_state``, ``rng``), no target needed."""
    item = Path(step_dir) / STATE_ITEM
    if not item.is_dir():
        raise CheckpointError(f"{step_dir}: no {STATE_ITEM!r} item (not a nerfrpn_jax.train checkpoint)")
    try:
        with ocp.StandardCheckpointer() as checkpointer:
            return checkpointer.restore(item.absolute())
    except Exception as e:  # orbax raises many types for unreadable checkpoints
        raise CheckpointError(f"{item}: cannot restore the checkpoint ({type(e).__name__}: {e})") from e


def check_variables(restored, expected, where: str) -> None:
    """Raises CheckpointError unless ``restored`` has the tree structure and leaf shapes of
    ``expected`` (e.g. `jax.eval_shape` of the model's init); ``where`` names the checkpoint."""
    got = jax.tree_util.tree_structure(restored)
    want = jax.tree_util.tree_structure(expected)
    if got != want:
        raise CheckpointError(f"{where}: the parameters do not match the model of {CONFIG_FILE}")
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(restored)[0], jax.tree.leaves(expected)):
        if tuple(np.shape(a)) != tuple(b.shape):
            raise CheckpointError(
                f"{where}: parameter {jax.tree_util.keystr(path)} has shape {np.shape(a)}, "
                f"the model expects {b.shape}"
            )
