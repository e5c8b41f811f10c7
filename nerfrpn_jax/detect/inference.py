"""Running a trained detector on one grid: checkpoint loading, resampling, the network,
post-processing, and boxes mapped back to the input grid.

Checkpoints are training workdirs of `nerfrpn_jax.train` (``nerfrpn train``)::

    WORKDIR/config.json                       the resolved training config
    WORKDIR/checkpoints/best/<step>/          orbax: item "state" (TrainState dict), "meta"
    WORKDIR/checkpoints/latest/<step>/

`load_model` accepts WORKDIR (the best checkpoint, else the latest) or one step folder
``WORKDIR/checkpoints/{best,latest}/<step>``; without a path it loads the SHIPPED model,
a workdir of the same layout under ``nerfrpn_jax/assets/shipped/`` (`SHIPPED_DIR`), and
says clearly when none is installed. Only ``params`` and ``model_state`` are read (no
optimizer). The training voxel scale is the config's ``data.max_res`` (voxels on the
longest side of the training grids).

`ModelMethod.detect` on a (W, L, H, 4) grid, per stage (each compiled ahead of time once
per shape, so compile time is reported apart from run time):

1. ``resample``: to the training voxel scale (`nerfrpn_jax.pipeline.resample`), when the
   grid's longest side differs from ``data.max_res`` by more than 5 %;
2. zero padding at the high end with a validity mask (`nerfrpn_jax.data.batching.pad_batch`):
   every axis to a multiple of the coarsest stride (32) and to at least the cube the model
   was trained on (``data.max_res`` rounded up to that multiple). Training pads each batch to
   its split's largest shape, so the network learned what the zero padding around a scene
   looks like after a few layers (bias and normalisation make it non-zero), which differs
   from the convolutions' own zero border. Padded to only the next multiple of 32 (a 29-voxel
   axis to 32), the tiny synthetic model trained at 64^3 fell from 0.77 to 0.45 recall@0.5
   on val scenes (`_pad_shape`);
3. ``backbone_head``: ``Detector.apply`` (inference mode: batch-norm running averages);
4. ``postprocess``: `nerfrpn_jax.models.postprocess` as in `detector.predict` (reference
   notes section 6: top-k per level, sigmoid scores, out-of-scene and tiny boxes dropped
   with their scores, rotated NMS, top ``post_nms_top_k``); the scene size given to it is
   the input extent in resampled voxels;
5. the valid boxes are mapped back to input voxels (centres and sizes divided by the
   resampling factor, theta unchanged).

`ModelMethod.detect_field` samples a NeRF and runs 1-5 in ONE compiled program
(`nerfrpn_jax.pipeline.graph`, stage ``one_graph``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.detect.proposals import Heatmap, Proposals
from nerfrpn_jax.pipeline.resample import DEFAULT_TOLERANCE, Resampling, plan_resampling, resample_grid
from nerfrpn_jax.detect.sources import FieldInput, GridInput

SHIPPED_DIR = Path(__file__).resolve().parent.parent / "assets" / "shipped"
CONFIG_FILE = "config.json"
CHECKPOINT_KINDS = ("best", "latest")
PAD_MULTIPLE = 32


class CheckpointError(ValueError):
    """A checkpoint is missing or unusable (the message says what and where)."""


class ShippedModelMissing(CheckpointError, FileNotFoundError):
    """No shipped model is installed under `SHIPPED_DIR`."""


@dataclasses.dataclass
class LoadedModel:
    """A detector with its trained variables.

    Attributes:
      detector: the `nerfrpn_jax.models.detector.Detector` module.
      variables: {"params": ..., **model_state} (jnp arrays).
      config: the training config (ml_collections ConfigDict).
      trained_max_res: voxels on the longest side of the training grids.
      path: the step folder the variables came from.
      kind: "best", "latest" or "random" (`random_model`).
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
        }


def _step_dirs(directory: Path) -> list[Path]:
    if not directory.is_dir():
        return []
    steps = [p for p in directory.iterdir() if p.is_dir() and p.name.isdigit()]
    return sorted(steps, key=lambda p: int(p.name))


def find_checkpoint(path) -> tuple[Path, Path, str]:
    """(workdir, step folder, kind) for a workdir or a step folder (module doc).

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
            steps = _step_dirs(path / "checkpoints" / k)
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


def build_from_config(config):
    """The `Detector` of a training config (`nerfrpn_jax.train.model.detector_options`)."""
    from nerfrpn_jax.models.detector import build_detector
    from nerfrpn_jax.train.model import detector_options

    try:
        return build_detector(detector_options(config))
    except (AttributeError, KeyError, ValueError) as e:
        raise CheckpointError(f"the training config does not describe a detector: {e}") from e


def trained_max_res(config) -> int:
    try:
        value = int(config.data.max_res)
    except (AttributeError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(
            f"the training config records no data.max_res (training voxel scale): {e}") from e
    if value < 1:
        raise CheckpointError(f"the training config's data.max_res must be >= 1, found {value}")
    return value


def _restore_state(step_dir: Path) -> dict:
    """The raw "state" item of an orbax step folder (nested dicts of arrays)."""
    import orbax.checkpoint as ocp

    item = step_dir / "state"
    if not item.is_dir():
        raise CheckpointError(f"{step_dir}: no 'state' item (not a nerfrpn_jax.train checkpoint)")
    try:
        with ocp.StandardCheckpointer() as checkpointer:
            return checkpointer.restore(item.absolute())
    except Exception as e:  # orbax raises many types for unreadable checkpoints
        raise CheckpointError(f"{item}: cannot restore the checkpoint ({type(e).__name__}: {e})") from e


def _check_tree(restored, expected, where: str) -> None:
    got = jax.tree_util.tree_structure(restored)
    want = jax.tree_util.tree_structure(expected)
    if got != want:
        raise CheckpointError(f"{where}: the parameters do not match the model of config.json")
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(restored)[0], jax.tree.leaves(expected)):
        if tuple(np.shape(a)) != tuple(b.shape):
            raise CheckpointError(
                f"{where}: parameter {jax.tree_util.keystr(path)} has shape {np.shape(a)}, "
                f"the model expects {b.shape}"
            )


def abstract_variables(detector, channels: int = 4) -> dict:
    """Shapes of the detector's variables (no compilation; parameters do not depend on the
    grid size, so a 32^3 grid stands in)."""
    grid = jax.ShapeDtypeStruct((1, PAD_MULTIPLE, PAD_MULTIPLE, PAD_MULTIPLE, channels), jnp.float32)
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
    state = _restore_state(step_dir)
    for key in ("params", "model_state"):
        if key not in state:
            raise CheckpointError(f"{step_dir}: the state has no {key!r} (found {sorted(state)})")
    variables = {"params": state["params"], **(state["model_state"] or {})}
    _check_tree(variables, abstract_variables(detector), str(step_dir))
    variables = jax.tree.map(jnp.asarray, variables)
    return LoadedModel(detector, variables, config, trained_max_res(config), str(step_dir), kind,
                       int(step_dir.name), shipped)


def random_variables(detector, seed: int = 0) -> dict:
    """Random variables of the detector's structure, drawn on the host: He-normal kernels
    (std sqrt(2 / fan_in)), zero biases, unit norm scales and per-level scales, batch-norm
    mean 0 / var 1. Not the modules' own initialisers (whose compiled init takes ~40 s on
    a 2-core CPU even for the tiny model): for timing and tests only."""
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = str(getattr(path[-1], "key", path[-1]))
        shape, dtype = leaf.shape, leaf.dtype
        if name == "kernel":
            fan_in = int(np.prod(shape[:-1])) or 1
            return jnp.asarray(rng.normal(0.0, math.sqrt(2.0 / fan_in), shape), dtype)
        if name in ("bias", "mean"):
            return jnp.zeros(shape, dtype)
        return jnp.ones(shape, dtype)  # norm scales, batch-norm var, FCOS level scales

    return jax.tree_util.tree_map_with_path(draw, abstract_variables(detector))


def random_model(config, seed: int = 0) -> LoadedModel:
    """A detector of a training config with `random_variables` (for timing and tests)."""
    detector = build_from_config(config)
    return LoadedModel(detector, dict(random_variables(detector, seed)), config, trained_max_res(config), "",
                       "random", 0)


def level0_objectness(detector, outputs, mask) -> jax.Array:
    """(B, W_0, L_0) max over z (and anchors) of sigmoid(objectness logit) on level 0;
    0 on cells that only cover padding."""
    from nerfrpn_jax.models.padding import downsample_mask

    key = "logits" if detector.config.head == "anchor" else "cls_logits"
    logits = outputs[0][key]
    if logits.ndim == 5:  # anchors: (B, W, L, H, A)
        logits = logits.max(axis=-1)
    valid = downsample_mask(mask, detector.strides[0])
    return jnp.where(valid, jax.nn.sigmoid(logits), 0.0).max(axis=3)


def _pad_shape(shape, multiple: int, trained_max_res: int) -> tuple[int, int, int]:
    """(W', L', H'): each axis rounded up to ``multiple`` and at least ``trained_max_res``
    rounded up to it (module doc, step 2)."""
    floor = -(-int(trained_max_res) // multiple) * multiple
    return tuple(max(-(-int(n) // multiple) * multiple, floor) for n in shape)


def _pad(grid, multiple: int, trained_max_res: int):
    """(W, L, H, C) -> zero-padded (1, W', L', H', C) and mask (1, W', L', H') of shape
    `_pad_shape` (host numpy, `nerfrpn_jax.data.batching.pad_batch`)."""
    from nerfrpn_jax.data.batching import pad_batch

    target = _pad_shape(np.shape(grid)[:3], multiple, trained_max_res)
    batch = pad_batch([(np.asarray(grid, np.float32), np.zeros((0, 7), np.float32))], buckets=[target])
    return batch.grid, batch.mask


# Compiled stages shared by every ModelMethod of the process, keyed by (detector config,
# stage, static arguments, argument shapes): a second checkpoint of the same architecture,
# or a second scene of the same padded shape, compiles nothing.
_COMPILED: dict = {}


def _run_stage(key, fn, *args) -> tuple[object, float, float]:
    """(output, run seconds, compile seconds) of ``fn(*args)`` compiled ahead of time once
    per ``key`` and argument shapes."""
    shapes = tuple((tuple(np.shape(a)), str(getattr(a, "dtype", ""))) for a in jax.tree.leaves(args))
    key = (*key, shapes)
    compile_s = 0.0
    if key not in _COMPILED:
        t0 = time.perf_counter()
        _COMPILED[key] = jax.jit(fn).lower(*args).compile()
        compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(_COMPILED[key](*args))
    return out, time.perf_counter() - t0, compile_s


class ModelMethod:
    """The learned detector as a detection method (module doc)."""

    name = "model"

    def __init__(self, model: LoadedModel, *, input_scale: float | None = None,
                 tolerance: float = DEFAULT_TOLERANCE):
        self.model = model
        self.input_scale = input_scale
        self.tolerance = tolerance
        from nerfrpn_jax.models.detector import proposals_from_outputs

        detector = model.detector
        self._forward = lambda variables, grid: detector.apply(variables, grid, False)
        self._post = lambda outputs, mask, sizes: (proposals_from_outputs(detector, outputs, mask, sizes),
                                                   level0_objectness(detector, outputs, mask))

    @property
    def score_kind(self) -> str:
        if self.model.detector.config.head == "anchor":
            return "sigmoid(objectness logit)"
        return "sqrt(sigmoid(cls) * sigmoid(centerness))"

    def plan(self, shape) -> Resampling:
        return plan_resampling(shape, self.model.trained_max_res, tolerance=self.tolerance,
                               scale=self.input_scale)

    def describe(self) -> dict:
        return {"method": self.name, **self.model.describe(),
                "input_scale": self.input_scale, "resample_tolerance": self.tolerance}

    def detect(self, item: GridInput) -> Proposals:
        plan = self.plan(item.grid.shape[:3])
        timings = {}
        grid = jnp.asarray(item.grid, jnp.float32)
        if not plan.identity:
            grid, timings["resample"], timings["resample_compile"] = _run_stage(
                ("resample", plan), lambda g: resample_grid(g, plan), grid)
        return self._detect_resampled(grid, plan, item.frame, timings)

    def field_plan(self, field: FieldInput):
        """The static `nerfrpn_jax.pipeline.graph.SamplingPlan` of a field for this model."""
        from nerfrpn_jax.pipeline import graph

        return graph.make_plan(field.field_config, field.frame, field.directions,
                               trained_max_res=self.model.trained_max_res,
                               pad_multiple=max(self.model.detector.strides), delta=field.delta,
                               tolerance=self.tolerance, input_scale=self.input_scale)

    def detect_field(self, field: FieldInput) -> tuple[GridInput, Proposals]:
        """Samples the field and detects in ONE compiled program (`nerfrpn_jax.pipeline.graph`;
        stage ``one_graph``: sampling, resampling, padding, network, post-processing)."""
        from nerfrpn_jax.pipeline import graph

        detector = self.model.detector
        plan = self.field_plan(field)
        heat = lambda outputs, mask: level0_objectness(detector, outputs, mask)  # noqa: E731
        timings = {}
        out, timings["one_graph"], timings["one_graph_compile"] = _run_stage(
            ("one_graph", plan, detector.config),
            lambda p, v: graph.field_to_proposals(p, v, detector, plan, extras=heat), field.params,
            self.model.variables)
        item = GridInput(field.name, np.asarray(out["grid"], np.float32), field.frame, "alpha",
                         field.gt_boxes, field.source)
        valid = np.asarray(out["valid"])
        stride = detector.strides[0]
        heatmap = Heatmap(np.asarray(out["extras"])[0], stride / plan.resampling.scale,
                          f"level-0 objectness (sigmoid of the logit), stride {stride}")
        info = {**self.describe(), "resample_scale": plan.resampling.scale,
                "resampled_shape": list(plan.resampling.output_shape),
                "padded_shape": list(plan.padded_shape)}
        return item, Proposals(np.asarray(out["boxes"])[valid], np.asarray(out["scores"])[valid], field.frame,
                               self.name, self.score_kind, heatmap, timings, info)

    def _detect_resampled(self, grid, plan: Resampling, frame, timings: dict) -> Proposals:
        padded, mask = _pad(grid, max(self.model.detector.strides), self.model.trained_max_res)
        config = self.model.detector.config
        outputs, timings["backbone_head"], timings["backbone_head_compile"] = _run_stage(
            ("forward", config), self._forward, self.model.variables, padded)
        sizes = jnp.asarray(plan.valid_size, jnp.float32)[None]
        (props, heat), timings["postprocess"], timings["postprocess_compile"] = _run_stage(
            ("postprocess", config), self._post, outputs, mask, sizes)
        valid = np.asarray(props["valid"][0])
        boxes = plan.boxes_to_input(np.asarray(props["boxes"][0])[valid])
        scores = np.asarray(props["scores"][0])[valid]
        order = np.argsort(-scores, kind="stable")
        stride = self.model.detector.strides[0]
        heatmap = Heatmap(np.asarray(heat[0]), stride / plan.scale,
                          f"level-0 objectness (sigmoid of the logit), stride {stride}")
        info = {**self.describe(), "resample_scale": plan.scale, "resampled_shape": list(plan.output_shape),
                "padded_shape": list(padded.shape[1:4])}
        return Proposals(boxes[order], scores[order], frame, self.name, self.score_kind, heatmap, timings,
                         info)
