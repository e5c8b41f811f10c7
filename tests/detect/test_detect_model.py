"""The learned-detector path on a tiny randomly initialised model, saved in the checkpoint
format of `nerfrpn_jax.train` (config.json + orbax checkpoints/best/<step>)."""

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from detect_helpers import rasterise, room, write_dataset
from nerfrpn_jax.boxes import GridFrame
from nerfrpn_jax.cli import main
from nerfrpn_jax.detect import inference
from nerfrpn_jax.pipeline.resample import plan_resampling, resample_grid
from nerfrpn_jax.detect.sources import GridInput
from nerfrpn_jax.testing import random_model
from nerfrpn_jax.train.trained_model import load_model

TRAINED_MAX_RES = 32


def tiny_config():
    from nerfrpn_jax.train.config_utils import load_config

    c = load_config(str(Path(__file__).resolve().parents[2] / "configs" / "synth_fcos_tiny.py"))
    c.model.fpn_channels = 16
    c.model.head_convs = 1
    c.model.lowering = "lax"  # compiles fastest at this size
    c.postprocess.pre_nms_top_k = 64
    c.postprocess.post_nms_top_k = 32
    c.postprocess.nms_iou = 0.3
    c.data.max_res = TRAINED_MAX_RES
    return c


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A workdir written like `nerfrpn train` writes one, with random variables."""
    from nerfrpn_jax.train import config_utils, optim
    from nerfrpn_jax.train.checkpoint import RunCheckpoints
    from nerfrpn_jax.train.state import TrainState

    workdir = tmp_path_factory.mktemp("tiny_workdir")
    config = tiny_config()
    model = random_model(config, seed=3)
    params = model.variables["params"]
    model_state = {k: v for k, v in model.variables.items() if k != "params"}
    tx = optim.make_optimizer(config.optim)
    state = TrainState(step=jnp.int32(11), params=params, model_state=model_state, opt_state=tx.init(params),
                       rng=jax.random.PRNGKey(0))
    checkpoints = RunCheckpoints(workdir)
    checkpoints.save_best(11, jax.tree.map(np.asarray, jax.device_get(state)), {"step": 11})
    checkpoints.close()
    config_utils.write_config(config, workdir / "config.json")
    return workdir, model


@pytest.fixture(scope="module")
def method(checkpoint):
    return inference.ModelMethod(load_model(checkpoint[0]))


def test_load_model_restores_the_saved_variables(checkpoint, method):
    workdir, model = checkpoint
    loaded = method.model
    assert loaded.kind == "best" and loaded.step == 11 and loaded.trained_max_res == TRAINED_MAX_RES
    assert not loaded.shipped
    for a, b in zip(jax.tree.leaves(loaded.variables), jax.tree.leaves(model.variables)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    again = load_model(workdir / "checkpoints" / "best" / "11")
    assert again.path == loaded.path


def scene_grid(shape):
    boxes = np.array([[shape[0] * 0.3, shape[1] * 0.4, 2 + shape[2] * 0.2, shape[0] * 0.25, shape[1] * 0.15,
                       shape[2] * 0.4, 0.4]], np.float32)
    alpha = np.maximum(room(shape), rasterise(boxes, shape))
    rgb = np.full(shape + (3,), 0.5, np.float32)
    return np.concatenate([rgb, alpha[..., None]], -1), boxes


def test_model_boxes_map_back_from_the_trained_scale(method):
    """A grid twice the trained scale is resampled by 1/2; the proposals are those of the
    model on the resampled grid, with centres and sizes doubled and theta kept."""
    grid, _ = scene_grid((64, 56, 32))
    frame = GridFrame((0.0, 0.0, 0.0), (6.4, 5.6, 3.2), (64, 56, 32))
    big = method.detect(GridInput("big", grid, frame, "alpha"))
    plan = plan_resampling(grid.shape[:3], TRAINED_MAX_RES)
    assert plan.scale == 0.5 and big.info["resample_scale"] == 0.5
    small_grid = np.asarray(resample_grid(grid, plan))
    small = inference.ModelMethod(method.model, input_scale=1.0).detect(
        GridInput("small", small_grid, GridFrame((0.0, 0.0, 0.0), (6.4, 5.6, 3.2), (32, 28, 16)), "alpha"))
    assert len(big) == len(small) > 0
    np.testing.assert_allclose(big.boxes[:, :6], 2 * small.boxes[:, :6], rtol=1e-6)
    np.testing.assert_array_equal(big.boxes[:, 6], small.boxes[:, 6])
    np.testing.assert_array_equal(big.scores, small.scores)
    np.testing.assert_allclose(big.boxes_world(), small.boxes_world(), rtol=1e-5, atol=1e-5)
    # boxes keep their centres inside the scene, scores are probabilities, the heat map covers the grid
    assert np.all((big.boxes[:, :3] >= 0) & (big.boxes[:, :3] <= np.array(grid.shape[:3])))
    assert np.all((big.scores > 0) & (big.scores <= 1)) and np.all(np.diff(big.scores) <= 0)
    assert big.heatmap.values.shape == (8, 8) and big.heatmap.cell_voxels == 8.0
    assert set(big.timings) >= {"resample", "backbone_head", "postprocess"}


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def test_postprocessing_of_hand_built_head_outputs(method):
    """`ModelMethod`'s post-processing stage on hand-set FCOS outputs of a 32^3 padded grid
    whose last 4 x voxels are padding (scene 28 x 32 x 32), against proposals worked out by
    hand (reference notes sections 5-6: locations i * stride + stride // 2, hull from the six
    distances in strides, (alpha, beta) = (0.5, -0.5) an axis-aligned box and (0, 0) the
    45-degree square inscribed in a square hull; score sqrt(sigmoid(cls) sigmoid(ctr))).
    Every other location has zero distances (a zero-size box, dropped as tiny)."""
    from tests.boxes.oracles import iou3d_shapely, same_physical_boxes

    detector = method.model.detector
    assert detector.strides == (4, 8, 16, 32) and detector.config.nms_iou == 0.3
    shapes = [(8, 8, 8), (4, 4, 4), (2, 2, 2), (1, 1, 1)]
    cls = [np.full((1, *sh), -10.0, np.float32) for sh in shapes]
    ctr = [np.full((1, *sh), -10.0, np.float32) for sh in shapes]
    box = [np.zeros((1, *sh, 8), np.float32) for sh in shapes]

    def put(level, cell, cls_logit, ctr_logit, distances, offsets):
        cls[level][(0, *cell)] = cls_logit
        ctr[level][(0, *cell)] = ctr_logit
        box[level][(0, *cell)] = (*distances, *offsets)

    # A: level 0 at (10, 14, 6) voxels; hull (6, 8, 4)..(18, 20, 10), axis-aligned
    put(0, (2, 3, 1), 4.0, 2.0, (1.0, 1.5, 0.5, 2.0, 1.5, 1.0), (0.5, -0.5))
    # B: level 0 at (14, 14, 6), the same hull, lower score: suppressed by A (IoU 1)
    put(0, (3, 3, 1), 3.0, 2.0, (2.0, 1.5, 0.5, 1.0, 1.5, 1.0), (0.5, -0.5))
    # C: level 1 at (12, 20, 4); square hull (4, 12, 0)..(20, 28, 8) -> a 45-degree square
    put(1, (1, 2, 0), 2.0, 1.0, (1.0, 1.0, 0.5, 1.0, 1.0, 0.5), (0.0, 0.0))
    # D: level 2 at (8, 8, 8); hull x 8..72: centre x 40 outside the scene, dropped
    put(2, (0, 0, 0), 5.0, 5.0, (0.0, 0.0, 0.0, 4.0, 0.5, 0.5), (0.5, -0.5))
    # E: level 0 at (30, 2, 2), a cell of padding only (x 28..31): dropped though its box
    # (hull x 10..34, centre 22) lies in the scene
    put(0, (7, 0, 0), 6.0, 6.0, (5.0, 0.5, 0.5, 1.0, 0.5, 0.5), (0.5, -0.5))

    a = np.array([12.0, 14.0, 7.0, 12.0, 12.0, 6.0, 0.0])
    c = np.array([12.0, 20.0, 4.0, 16 / math.sqrt(2), 16 / math.sqrt(2), 8.0, math.pi / 4])
    assert iou3d_shapely(a, c) < 0.3  # both survive NMS (240 / 1648 = 0.146 by hand)
    outputs = [{"cls_logits": jnp.asarray(cl), "box": jnp.asarray(bx), "centerness_logits": jnp.asarray(ct)}
               for cl, bx, ct in zip(cls, box, ctr)]
    mask = jnp.zeros((1, 32, 32, 32), bool).at[:, :28].set(True)
    sizes = jnp.asarray([[28.0, 32.0, 32.0]])
    props, heat = jax.jit(method._post)(outputs, mask, sizes)
    valid = np.asarray(props["valid"][0])
    boxes, scores = np.asarray(props["boxes"][0])[valid], np.asarray(props["scores"][0])[valid]
    order = np.argsort(-scores)
    boxes, scores = boxes[order], scores[order]
    np.testing.assert_allclose(scores, [math.sqrt(_sigmoid(4.0) * _sigmoid(2.0)),
                                        math.sqrt(_sigmoid(2.0) * _sigmoid(1.0))], rtol=1e-5)
    assert same_physical_boxes(boxes, np.stack([a, c]), 1e-4), boxes
    # the level-0 heat map: max over z of sigmoid(cls), 0 on padding-only cells
    heat = np.asarray(heat[0])
    assert heat.shape == (8, 8) and heat[7, 0] == 0.0
    np.testing.assert_allclose([heat[2, 3], heat[3, 3], heat[0, 0]],
                               [_sigmoid(4.0), _sigmoid(3.0), _sigmoid(-10.0)], rtol=1e-5)


def test_detect_cli_with_a_checkpoint(checkpoint, tmp_path, capsys):
    workdir, _ = checkpoint
    grid, boxes = scene_grid((32, 28, 16))
    root = tmp_path / "data"
    write_dataset(root, [("room_a", grid[..., 3], boxes, (0.0, 0.0, 0.0), (3.2, 2.8, 1.6))])
    out = tmp_path / "det"
    rc = main(["detect", "--features", str(root / "features" / "room_a.npz"), "--out", str(out),
               "--checkpoint", str(workdir), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert f"checkpoint {workdir}" in text and "trained max-res 32" in text
    record = json.loads((out / "proposals.json").read_text())
    assert record["method"] == "model" and record["info"]["step"] == 11 and record["num_proposals"] > 0
    assert record["info"]["resample_scale"] == 1.0
    arrays = np.load(out / "proposals.npz")
    frame = GridFrame(tuple(arrays["bbox_min"]), tuple(arrays["bbox_max"]), tuple(arrays["resolution"]))
    np.testing.assert_allclose(arrays["boxes_world"], frame.voxel_to_world_boxes(arrays["boxes_voxel"]),
                               atol=1e-5)
    for name in ("topdown.png", "heatmap.png", "proposals.ply", "proposals.glb"):
        assert (out / name).stat().st_size > 0


def test_demo_quick_runs_end_to_end_with_a_checkpoint(checkpoint, tmp_path, capsys):
    """`python -m nerfrpn_jax.demo --quick` with the tiny checkpoint: every stage runs and every
    file is written (a 32-voxel room: the padded shape of the tests above, whose compiled
    stages it reuses when it runs in the same process)."""
    from nerfrpn_jax import demo

    workdir, _ = checkpoint
    out = tmp_path / "demo"
    assert demo.main(["--out", str(out), "--quick", "--quiet", "--checkpoint", str(workdir)]) == 0
    text = capsys.readouterr().out
    assert "[5/5] summary" in text and f"learned detector: checkpoint {workdir}" in text
    summary = json.loads((out / "demo_summary.json").read_text())
    runs = {(r["method"], r["grid"]) for r in summary["results"]}
    assert runs == {("threshold", "oracle"), ("threshold", "nerf"), ("model", "oracle"), ("model", "nerf")}
    assert summary["what_ran"]["quick"] is True and len(summary["stages"]) == 5
    assert (out / "nerf_grid" / "features" / "synth_00000.npz").is_file()
    for folder in ("threshold_oracle", "model_nerf"):
        for name in ("proposals.json", "proposals.npz", "topdown.png", "heatmap.png"):
            assert (out / folder / name).is_file(), (folder, name)
    # `make demo` twice: the second run replaces the first (the NeRF run folder included)
    assert demo.main(["--out", str(out), "--quick", "--quiet", "--checkpoint", str(workdir)]) == 0
    assert "[5/5] summary" in capsys.readouterr().out
    assert json.loads((out / "demo_summary.json").read_text())["what_ran"] == summary["what_ran"]


def test_inputs_are_padded_to_at_least_the_trained_cube():
    # training pads every batch to its split's largest shape (the cube of max_res here):
    # inference pads as large, never to just the next multiple of 32
    assert inference._pad_shape((64, 38, 29), 32, 64) == (64, 64, 64)
    assert inference._pad_shape((100, 20, 64), 32, 64) == (128, 64, 64)
    assert inference._pad_shape((20, 20, 20), 32, 48) == (64, 64, 64)
    grid, mask = inference._pad(np.ones((40, 30, 20, 4), np.float32), 32, 64)
    assert grid.shape == (1, 64, 64, 64, 4) and mask.shape == (1, 64, 64, 64)
    assert int(mask.sum()) == 40 * 30 * 20 and bool(mask[0, :40, :30, :20].all())
