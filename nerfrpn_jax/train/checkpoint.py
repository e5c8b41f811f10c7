"""Orbax checkpoints of a run: the latest state, and the best state by a validation metric.

Layout under the workdir::

    checkpoints/latest/<step>/   state (TrainState as host arrays) + meta (JSON)
    checkpoints/best/<step>/     the same, for the evaluation with the highest ``best_metric``

The state is stored as its flax state dict (nested dicts of arrays) and restored into the
structure of a target state. ``meta`` holds what a resume needs besides the state (``step``,
``best_value``, ``best_step``) and, for best checkpoints, the metrics that made them best.

Atomicity: orbax writes each checkpoint into a temporary directory and renames it to
``<step>`` only when every item is complete, so a process killed mid-save leaves either the
previous checkpoints or the new one, never a partial ``<step>``; leftover temporary
directories are removed when the next run opens the directory. Saves are synchronous.
In a multi-process run every process calls the same methods (orbax coordinates them; the
replicated host arrays are written once), and the workdir must be on a shared filesystem.
"""

from __future__ import annotations

import math
from pathlib import Path

import orbax.checkpoint as ocp
from flax import serialization

LATEST_DIR, BEST_DIR = "latest", "best"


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
        root = Path(workdir).absolute() / "checkpoints"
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
            args=ocp.args.Composite(state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta)),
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
            args=ocp.args.Composite(state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore()),
        )
        return serialization.from_state_dict(target_state, restored.state), dict(restored.meta)

    def restore_latest(self, target_state):
        """(state, meta) of the latest checkpoint, with ``target_state``'s tree structure.

        Raises FileNotFoundError when there is none.
        """
        step = self.latest.latest_step()
        if step is None:
            raise FileNotFoundError(f"no checkpoint under {self.latest.directory}")
        return self._restore(self.latest, step, target_state)

    def restore_best(self, target_state):
        step = self.best.latest_step()
        if step is None:
            raise FileNotFoundError(f"no best checkpoint under {self.best.directory}")
        return self._restore(self.best, step, target_state)

    def close(self) -> None:
        self.latest.close()
        self.best.close()
