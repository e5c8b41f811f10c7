"""Running a trained detector on one grid: resampling, the network, post-processing, and
boxes mapped back to the input grid.

The detector comes as a `nerfrpn_jax.train.trained_model.LoadedModel` (`load_model` there
reads training checkpoints and the shipped model); its training voxel scale is
``trained_max_res`` (the config's ``data.max_res``).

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

Test-time augmentation (``tta="flips"``, the default of a config whose ``postprocess.tta``
says so, as the shipped model's does): step 3 runs on each of the four mirrored views of the
padded grid (stage ``tta_views`` makes them), step 4 on the four together, and stage ``fusion``
fuses their boxes (`nerfrpn_jax.models.tta`: weighted box fusion at ``postprocess.tta_fuse_iou``);
the heatmap is the unmirrored view's.

Two-stage models (`nerfrpn_jax.models.two_stage.TwoStageDetector`): ``stage`` picks the path.
``"rpn"`` runs the RPN alone (steps 3-4 as above, the RPN's own post-processing); ``"refine"``
(the default when the checkpoint's config refines) and ``"rescore"`` run step 3 as
`two_stage.stage_outputs` (the RPN, its RoIs after the RoI NMS, RoI align, the second-stage
head; ``rcnn.refine_steps`` passes of it when refining) and step 4 as `two_stage.detections`
(object probability >= the score threshold, NMS 0.1) on the refined or the unchanged RoIs; the boxes then carry a category name (the
checkpoint's vocabulary), its probability and their RoI's RPN score.

`ModelMethod.detect_field` samples a NeRF and runs 1-5 in ONE compiled program
(`nerfrpn_jax.pipeline.graph`, stage ``one_graph``), on any stage of a two-stage model too.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.detect.proposals import Heatmap, Proposals
from nerfrpn_jax.pipeline.resample import DEFAULT_TOLERANCE, Resampling, plan_resampling, resample_grid
from nerfrpn_jax.detect.sources import FieldInput, GridInput

if TYPE_CHECKING:
    from nerfrpn_jax.train.trained_model import LoadedModel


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
                 tolerance: float = DEFAULT_TOLERANCE, stage: str = "auto", tta: str | None = None):
        """``tta``: "none" or "flips" (None: the config's ``postprocess.tta``, "none" when absent)."""
        self.model = model
        self.input_scale = input_scale
        self.tolerance = tolerance
        from nerfrpn_jax.models import tta as tta_lib
        from nerfrpn_jax.models import two_stage

        post_config = model.config.get("postprocess", {})
        try:
            self.tta = tta_lib.check_tta(post_config.get("tta", "none") if tta is None else tta)
        except ValueError as e:
            raise ValueError(f"{e} ({model.path})") from None
        self.fuse_iou = float(post_config.get("tta_fuse_iou", tta_lib.DEFAULT_FUSE_IOU))
        from nerfrpn_jax.models.detector import proposals_from_outputs

        detector = model.detector
        is_two_stage = isinstance(detector, two_stage.TwoStageDetector)
        try:
            stage = two_stage.resolve_stage(detector, stage)
        except ValueError as e:
            raise ValueError(f"{e} ({model.path})") from None
        self.stage = stage
        self.categories = tuple(detector.second.categories) if is_two_stage else ()
        self._rpn = detector.rpn if is_two_stage else detector
        if stage == "rpn":
            rpn = self._rpn
            self._forward = lambda variables, grid, mask, sizes: rpn.apply(variables, grid, False)
            self._post = lambda outputs, mask, sizes: (proposals_from_outputs(rpn, outputs, mask, sizes),
                                                       level0_objectness(rpn, outputs, mask))
        else:
            def forward(variables, grid, mask, sizes):
                return two_stage.stage_outputs(detector, variables, {"grid": grid, "mask": mask, "sizes": sizes},
                                               refine_steps=None if self.stage == "refine" else 1)

            def post(stage_out, mask, sizes):
                del sizes
                dets = two_stage.detections(detector, stage_out, refine=self.stage == "refine")
                return dets, level0_objectness(detector.rpn, stage_out["rpn_outputs"], mask)

            self._forward, self._post = forward, post

    @property
    def score_kind(self) -> str:
        if self.stage != "rpn":
            return ("softmax object probability of the second stage on "
                    + ("refined RoIs" if self.stage == "refine" else "the RPN's RoIs (re-scored)"))
        if self.model.detector.config.head == "anchor":
            return "sigmoid(objectness logit)"
        return "sqrt(sigmoid(cls) * sigmoid(centerness))"

    def plan(self, shape) -> Resampling:
        return plan_resampling(shape, self.model.trained_max_res, tolerance=self.tolerance,
                               scale=self.input_scale)

    def describe(self) -> dict:
        return {"method": self.name, **self.model.describe(), "stage": self.stage,
                "categories": list(self.categories), "tta": self.tta,
                **({"tta_fuse_iou": self.fuse_iou} if self.tta != "none" else {}),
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
        stage ``one_graph``: sampling, resampling, padding, network, post-processing), on any
        stage of the model."""
        from nerfrpn_jax.pipeline import graph

        rpn = self._rpn
        plan = self.field_plan(field)
        timings = {}
        heat = lambda outputs, mask: level0_objectness(rpn, outputs, mask)  # noqa: E731
        out, timings["one_graph"], timings["one_graph_compile"] = _run_stage(
            ("one_graph", plan, self.model.detector.config, getattr(self.model.detector, "second", None),
             self.stage, self.tta, self.fuse_iou),
            lambda p, v: graph.field_to_proposals(p, v, self.model.detector, plan, extras=heat,
                                                  stage=self.stage, tta=self.tta, fuse_iou=self.fuse_iou),
            field.params,
            self.model.variables)
        item = GridInput(field.name, np.asarray(out["grid"], np.float32), field.frame, "alpha",
                         field.gt_boxes, field.source)
        keep = np.flatnonzero(np.asarray(out["valid"]))  # by descending score
        stride = rpn.strides[0]
        heatmap = Heatmap(np.asarray(out["extras"])[0], stride / plan.resampling.scale,
                          f"level-0 objectness (sigmoid of the logit), stride {stride}")
        info = {**self.describe(), "resample_scale": plan.resampling.scale,
                "resampled_shape": list(plan.resampling.output_shape),
                "padded_shape": list(plan.padded_shape)}
        return item, Proposals(np.asarray(out["boxes"])[keep], np.asarray(out["scores"])[keep], field.frame,
                               self.name, self.score_kind, heatmap, timings, info,
                               **self._stage_extras(out, keep))

    def _stage_extras(self, props: dict, keep) -> dict:
        """Second-stage fields of the kept boxes (``keep``: indices into one scene's (K,)
        arrays, in output order): RPN scores, category names and probabilities."""
        if self.stage == "rpn":
            return {}
        extras = {"rpn_scores": np.asarray(props["rpn_scores"])[keep]}
        if self.categories:
            extras["categories"] = [self.categories[i - 1] for i in np.asarray(props["categories"])[keep]]
            extras["category_scores"] = np.asarray(props["category_scores"])[keep]
        return extras

    def _detect_resampled(self, grid, plan: Resampling, frame, timings: dict) -> Proposals:
        padded, mask = _pad(grid, max(self.model.detector.strides), self.model.trained_max_res)
        detector = self.model.detector
        config = (detector.config, getattr(detector, "second", None), self.stage)
        sizes = jnp.asarray(plan.valid_size, jnp.float32)[None]
        if self.tta != "none":
            from nerfrpn_jax.models import tta as tta_lib

            (view_grid, view_mask, view_sizes), timings["tta_views"], timings["tta_views_compile"] = _run_stage(
                ("tta_views",), tta_lib.flip_views, padded, mask, sizes)
        else:
            view_grid, view_mask, view_sizes = padded, mask, sizes
        forward_key = ("forward", *config[:2], self.stage == "rpn")  # rescore / refine share it
        # One view at a time (`models.tta.tta_detections`): one compiled batch-1 program.
        runs = [_run_stage(forward_key, self._forward, self.model.variables, view_grid[v:v + 1],
                           view_mask[v:v + 1], view_sizes[v:v + 1]) for v in range(view_grid.shape[0])]
        outputs = runs[0][0] if len(runs) == 1 else jax.tree.map(
            lambda *parts: jnp.concatenate(parts), *(r[0] for r in runs))
        timings["backbone_head"] = sum(r[1] for r in runs)
        timings["backbone_head_compile"] = sum(r[2] for r in runs)
        (props, heat), timings["postprocess"], timings["postprocess_compile"] = _run_stage(
            ("postprocess", config), self._post, outputs, view_mask, view_sizes)
        if self.tta != "none":
            props, timings["fusion"], timings["fusion_compile"] = _run_stage(
                ("fusion", self.fuse_iou), lambda d, m: tta_lib.fuse_views(d, m, self.fuse_iou), props, mask)
            heat = heat[:1]
        valid = np.asarray(props["valid"][0])
        boxes = plan.boxes_to_input(np.asarray(props["boxes"][0])[valid])
        scores = np.asarray(props["scores"][0])[valid]
        order = np.argsort(-scores, kind="stable")
        extras = self._stage_extras(jax.tree.map(lambda a: a[0], props), np.flatnonzero(valid)[order])
        stride = self.model.detector.strides[0]
        heatmap = Heatmap(np.asarray(heat[0]), stride / plan.scale,
                          f"level-0 objectness (sigmoid of the logit), stride {stride}")
        info = {**self.describe(), "resample_scale": plan.scale, "resampled_shape": list(plan.output_shape),
                "padded_shape": list(padded.shape[1:4])}
        return Proposals(boxes[order], scores[order], frame, self.name, self.score_kind, heatmap, timings,
                         info, **extras)
