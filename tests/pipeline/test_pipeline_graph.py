"""The one-graph function: one executable per call, the staged path's proposals."""

import contextlib

import jax
import numpy as np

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


def make_plan(model, field_config, sampling_grid, directions):
    return graph.make_plan(field_config, sampling_grid, directions, trained_max_res=model.trained_max_res,
                           pad_multiple=max(model.detector.strides))


def test_one_call_compiles_one_executable_and_matches_the_staged_path(field, model, sampling_grid,
                                                                      directions):
    params, field_config = field
    plan = make_plan(model, field_config, sampling_grid, directions)
    assert plan.resampling.output_shape == (32, 24, 16) and plan.padded_shape == (32, 32, 32)
    fn = graph.compile_proposals(model.detector, plan)
    with count_compiles() as compiles:
        out = jax.block_until_ready(fn(params, model.variables))
    assert len(compiles) == 1
    with count_compiles() as again:
        jax.block_until_ready(fn(params, model.variables))
    assert again == [] and fn._cache_size() == 1

    # The staged path: sampling as one program, then the grid path of `nerfrpn detect --features`
    # (resampling, host padding, network, post-processing as separate programs).
    item = sources.sample_field(FieldInput("tiny", params, field_config, sampling_grid, np.asarray(directions)))
    staged = inference.ModelMethod(model).detect(item)
    valid = np.asarray(out["valid"])
    assert valid.sum() == len(staged) > 0
    np.testing.assert_allclose(np.asarray(out["scores"])[valid], staged.scores, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(out["boxes"])[valid], staged.boxes, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out["grid"]), item.grid, rtol=1e-6, atol=1e-6)
    assert not np.asarray(out["valid"])[valid.sum():].any()
