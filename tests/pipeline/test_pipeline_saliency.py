"""Density saliency: the per-voxel gradient is the derivative of the top scores (checked by
central differences along it) and is written as an array and a top-down picture."""

import numpy as np

from nerfrpn_jax.pipeline import graph, saliency

TOP = 3


def test_saliency_is_the_scores_derivative_and_is_written(field, model, sampling_grid, directions, tmp_path):
    params, field_config = field
    plan = graph.make_plan(field_config, sampling_grid, directions, trained_max_res=model.trained_max_res,
                           pad_multiple=max(model.detector.strides))
    result = saliency.density_saliency(params, model.variables, model.detector, plan, top=TOP)
    gradient = result["gradient"]
    assert gradient.shape == sampling_grid.resolution and np.isfinite(gradient).all()
    np.testing.assert_array_equal(result["top_down"], np.abs(gradient).max(axis=2))
    assert result["valid"].sum() == TOP

    # The objective is the sum of the top scores; a step along the gradient raises it by
    # |gradient| per unit step (central difference, float32, the same executable).
    direction = gradient / np.linalg.norm(gradient)
    h = 1e-2

    def value(offset):
        return saliency.density_saliency(params, model.variables, model.detector, plan, top=TOP,
                                         alpha_offset=offset)["objective"]

    numeric = (value(h * direction) - value(-h * direction)) / (2 * h)
    np.testing.assert_allclose(numeric, np.linalg.norm(gradient), rtol=0.03)

    paths = saliency.write_saliency(tmp_path, result, title="tiny")
    with np.load(paths["npz"]) as data:
        np.testing.assert_array_equal(data["gradient"], gradient.astype(np.float32))
        assert data["boxes_voxel"].shape == (TOP, 7)
    from PIL import Image

    assert Image.open(paths["png"]).size[0] > 100


def test_detect_saliency_needs_a_field_and_the_model(tmp_path, capsys):
    from nerfrpn_jax.cli import main

    features = tmp_path / "grid.npz"
    np.savez(features, rgbsigma=np.zeros((8, 8, 8, 4), np.float32), bbox_min=np.zeros(3), bbox_max=np.ones(3))
    assert main(["detect", "--features", str(features), "--out", str(tmp_path / "o"), "--saliency"]) == 2
    assert "--saliency needs --nerf-run or --ngp" in capsys.readouterr().err
