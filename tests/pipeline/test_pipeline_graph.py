"""The one-graph function: one executable per call, the staged path's proposals."""

import contextlib

import jax
import numpy as np
import pytest

from nerfrpn_jax.detect import inference, sources
from nerfrpn_jax.detect.sources import FieldInput
from nerfrpn_jax.pipeline import graph


@contextlib.contextmanager
def count_compiles():
    """Counts XLA backend compilations (jax.monitoring's compile events) inside the block."""
    events = []

    def listen(name, duration, **kwargs):
        if name == "/jax/core/compile/backend_compile_duration":
            events.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield events
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def test_one_call_compiles_one_executable_and_matches_the_staged_path(field, model, sampling_grid,
                                                                      directions):
    """`ModelMethod.detect_field` (what `nerfrpn detect --nerf-run / --ngp` runs) is the
    one-graph function: the first call compiles one executable, the second none; its
    proposals are those of sampling, then the grid path (resampling, host padding, network
    and post-processing as separate programs)."""
    params, field_config = field
    plan = graph.make_plan(field_config, sampling_grid, directions, trained_max_res=model.trained_max_res,
                           pad_multiple=max(model.detector.strides))
    assert plan.resampling.output_shape == (32, 24, 16) and plan.padded_shape == (32, 32, 32)
    method = inference.ModelMethod(model)
    field_input = FieldInput("tiny", params, field_config, sampling_grid, np.asarray(directions))
    with count_compiles() as compiles:
        item, one = method.detect_field(field_input)
    assert len(compiles) == 1 and set(one.timings) == {"one_graph", "one_graph_compile"}
    with count_compiles() as again:
        _, repeat = method.detect_field(field_input)
    assert again == []
    np.testing.assert_array_equal(repeat.boxes, one.boxes)

    staged_item = sources.sample_field(field_input)
    staged = method.detect(staged_item)
    assert len(one) == len(staged) > 0
    np.testing.assert_allclose(one.scores, staged.scores, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(one.boxes, staged.boxes, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(item.grid, staged_item.grid, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(one.heatmap.values, staged.heatmap.values, rtol=1e-5, atol=1e-6)
    assert one.heatmap.cell_voxels == staged.heatmap.cell_voxels


def test_a_two_stage_model_runs_in_one_graph_too(field, model, two_stage_model, sampling_grid, directions):
    """With a second stage the default path (refine, two passes of the head) is still one
    executable, and its boxes, scores, categories and RPN scores are the staged path's;
    ``stage="rpn"`` gives the RPN's."""
    params, field_config = field
    field_input = FieldInput("tiny", params, field_config, sampling_grid, np.asarray(directions))
    method = inference.ModelMethod(two_stage_model)
    assert method.stage == "refine"
    with count_compiles() as compiles:
        _, one = method.detect_field(field_input)
    assert len(compiles) == 1 and set(one.timings) == {"one_graph", "one_graph_compile"}
    staged = method.detect(sources.sample_field(field_input))
    assert len(one) == len(staged) > 0 and two_stage_model.detector.second.refine_steps == 2
    np.testing.assert_allclose(one.scores, staged.scores, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(one.boxes, staged.boxes, rtol=1e-4, atol=1e-4)
    assert one.categories == staged.categories and set(one.categories) <= {"bed", "chair"}
    np.testing.assert_allclose(one.rpn_scores, staged.rpn_scores, rtol=1e-5, atol=1e-6)
    _, rpn = inference.ModelMethod(two_stage_model, stage="rpn").detect_field(field_input)
    assert rpn.categories is None and rpn.rpn_scores is None and len(rpn) > 0
    with pytest.raises(ValueError, match=r"stage 'refine' needs a two-stage model"):
        inference.ModelMethod(model, stage="refine")  # an RPN
    with pytest.raises(ValueError, match=r"stage must be one of auto, rpn, rescore, refine"):
        inference.ModelMethod(two_stage_model, stage="both")


@pytest.mark.parametrize("which", ["rpn", "two_stage"])
def test_flip_tta_runs_in_one_graph_and_matches_the_staged_path(which, field, model, two_stage_model,
                                                                sampling_grid, directions):
    """``tta="flips"``: the four mirrored views and their fusion are in the one executable too,
    and give the staged path's boxes (views, network, post-processing and fusion as programs)."""
    params, field_config = field
    field_input = FieldInput("tiny", params, field_config, sampling_grid, np.asarray(directions))
    method = inference.ModelMethod(model if which == "rpn" else two_stage_model, tta="flips")
    assert method.describe()["tta"] == "flips"
    with count_compiles() as compiles:
        _, one = method.detect_field(field_input)
    assert len(compiles) == 1
    staged = method.detect(sources.sample_field(field_input))
    assert {"tta_views", "fusion"} <= set(staged.timings)
    assert len(one) == len(staged) > 0
    np.testing.assert_allclose(one.scores, staged.scores, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(one.boxes, staged.boxes, rtol=1e-4, atol=1e-4)
    plain = inference.ModelMethod(method.model, tta="none").detect(sources.sample_field(field_input))
    assert not np.allclose(plain.scores[: len(one)], one.scores[: len(plain)])  # fused scores differ
    with pytest.raises(ValueError, match=r"tta must be one of none, flips, found 'rot90'"):
        inference.ModelMethod(model, tta="rot90")
