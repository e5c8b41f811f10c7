"""A trained detector read back from its checkpoint: `load_model` -> `LoadedModel`.

A checkpoint is a training workdir of `nerfrpn_jax.train` (format: `nerfrpn_jax.train.checkpoint`).
`load_model` accepts WORKDIR (the best checkpoint, else the latest) or one step folder
``WORKDIR/checkpoints/{best,latest}/<step>``; without a path it loads the SHIPPED model,
a workdir of the same layout under ``nerfrpn_jax/assets/shipped/`` (`SHIPPED_DIR`), and
says clearly when none is installed. Only ``params`` and ``model_state`` are read (no
optimizer). The training voxel scale is the config's ``data.max_res`` (voxels on the
longest side of the training grids).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp

from nerfrpn_jax.errors import MissingInputError
from nerfrpn_jax.train.checkpoint import (
    CONFIG_FILE,
    CheckpointError,
    check_variables,
    find_checkpoint,
    load_training_config,
    read_state,
)

SHIPPED_DIR = Path(__file__).resolve().parent.parent / "assets" / "shipped"
# The stand-in grid side for the variables' shapes (the coarsest stride of every backbone).
_SHAPE_GRID = 32


class ShippedModelMissing(CheckpointError, MissingInputError):
    """No shipped model is installed under `SHIPPED_DIR`."""


@dataclasses.dataclass
class LoadedModel:
    """A detector with its trained variables.

    Attributes:
      detector: the `nerfrpn_jax.models.detector.Detector` module, or a
        `nerfrpn_jax.models.two_stage.TwoStageDetector` (its config records the category
        vocabulary, ``rcnn.categories``, with the checkpoint).
      variables: {"params": ..., **model_state} (jnp arrays).
      config: the training config (ml_collections ConfigDict).
      trained_max_res: voxels on the longest side of the training grids.
      path: the step folder the variables came from.
      kind: "best", "latest" or "random" (`nerfrpn_jax.testing.random_model`).
      step: the training step.
      shipped: whether it is the shipped model.
    """

    detector: object
    variables: dict
    config: object
    trained_max_res: int
    path: str
    kind: str
    step: int
    shipped: bool = False

    def describe(self) -> dict:
        c = self.config
        return {
            "checkpoint": self.path,
            "checkpoint_kind": self.kind,
            "step": self.step,
            "shipped": self.shipped,
            "config_name": str(c.get("name", "")),
            "head": c.model.head,
            "backbone": c.model.backbone,
            "strides": list(self.detector.strides),
            "trained_max_res": self.trained_max_res,
            "nms_iou": float(self.detector.config.nms_iou),
            "post_nms_top_k": int(self.detector.config.post_nms_top_k),
            "two_stage": self.categories is not None,
            **({"categories": list(self.categories)} if self.categories else {}),
        }

    @property
    def categories(self) -> tuple[str, ...] | None:
        """The two-stage vocabulary (category ids 1..K), () without categories, None for an RPN."""
        second = getattr(self.detector, "second", None)
        return None if second is None else tuple(second.categories)


def build_from_config(config):
    """The `Detector` of a training config (`nerfrpn_jax.train.model.detector_options`), or a
    `TwoStageDetector` for a two-stage config (`nerfrpn_jax.train.model.build_model`)."""
    from nerfrpn_jax.train.model import build_model

    try:
        return build_model(config)
    except (AttributeError, KeyError, ValueError) as e:
        raise CheckpointError(f"the training config does not describe a detector: {e}") from e


def trained_max_res(config) -> int:
    """Voxels on the longest side of the training grids (``config.data.max_res``)."""
    try:
        value = int(config.data.max_res)
    except (AttributeError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(
            f"the training config records no data.max_res (training voxel scale): {e}") from e
    if value < 1:
        raise CheckpointError(f"the training config's data.max_res must be >= 1, found {value}")
    return value


def abstract_variables(detector, channels: int = 4) -> dict:
    """Shapes of the detector's variables (no compilation; parameters do not depend on the
    grid size, so a 32^3 grid stands in)."""
    grid = jax.ShapeDtypeStruct((1, _SHAPE_GRID, _SHAPE_GRID, _SHAPE_GRID, channels), jnp.float32)
    return jax.eval_shape(lambda g: detector.init(jax.random.PRNGKey(0), g, False), grid)


def load_model(checkpoint=None) -> LoadedModel:
    """Loads a detector checkpoint, or the shipped model when ``checkpoint`` is None.

    Raises:
      ShippedModelMissing: no checkpoint given and none shipped.
      CheckpointError: a missing or unusable checkpoint (naming the path).
    """
    shipped = checkpoint is None
    if shipped:
        if not (SHIPPED_DIR / CONFIG_FILE).is_file():
            raise ShippedModelMissing(
                f"no shipped model is installed (expected a training workdir with {CONFIG_FILE} and "
                f"checkpoints/ under {SHIPPED_DIR}); train one with `nerfrpn train` and pass "
                "--checkpoint WORKDIR, or use --method threshold"
            )
        checkpoint = SHIPPED_DIR
    workdir, step_dir, kind = find_checkpoint(checkpoint)
    config = load_training_config(workdir)
    detector = build_from_config(config)
    state = read_state(step_dir)
    for key in ("params", "model_state"):
        if key not in state:
            raise CheckpointError(f"{step_dir}: the state has no {key!r} (found {sorted(state)})")
    variables = {"params": state["params"], **(state["model_state"] or {})}
    check_variables(variables, abstract_variables(detector), str(step_dir))
    variables = jax.tree.map(jnp.asarray, variables)
    return LoadedModel(detector, variables, config, trained_max_res(config), str(step_dir), kind,
                       int(step_dir.name), shipped)
