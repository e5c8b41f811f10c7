"""A two-stage checkpoint (tiny, random variables) through `nerfrpn detect` and `nerfrpn eval`:
category names and both scores per box, the RPN-only path, and per-category metrics."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from detect_helpers import rasterise, room

from nerfrpn_jax.cli import main
from nerfrpn_jax.data.layout import save_scene, save_split
from nerfrpn_jax.testing import random_model, shrink_two_stage

CATEGORIES = ("bed", "chair")


def tiny_two_stage_config():
    from nerfrpn_jax.train.config_utils import load_config

    config = Path(__file__).resolve().parents[2] / "configs" / "synth_rcnn_tiny.py"
    c = shrink_two_stage(load_config(str(config)))
    c.rcnn.categories = CATEGORIES
    return c


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    from nerfrpn_jax.train import config_utils, optim
    from nerfrpn_jax.train.checkpoint import RunCheckpoints
    from nerfrpn_jax.train.state import TrainState

    out = tmp_path_factory.mktemp("two_stage_workdir")
    config = tiny_two_stage_config()
    model = random_model(config, seed=5)
    params = model.variables["params"]
    state = TrainState(step=jnp.int32(4), params=params,
                       model_state={k: v for k, v in model.variables.items() if k != "params"},
                       opt_state=optim.make_optimizer(config.optim).init(params), rng=jax.random.PRNGKey(0))
    checkpoints = RunCheckpoints(out)
    checkpoints.save_best(4, jax.tree.map(np.asarray, jax.device_get(state)), {"step": 4})
    checkpoints.close()
    config_utils.write_config(config, out / "config.json")
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("two_stage_data")
    shape = (32, 28, 16)
    boxes = np.array([[9.0, 11.0, 5.0, 8.0, 5.0, 6.0, 0.4], [22.0, 18.0, 4.0, 5.0, 5.0, 5.0, 0.0]], np.float32)
    alpha = np.maximum(room(shape), rasterise(boxes, shape))
    grid = np.concatenate([np.full(shape + (3,), 0.5, np.float32), alpha[..., None]], -1)
    save_scene(root, "room_a", grid, (0, 0, 0), (3.2, 2.8, 1.6), boxes, density="alpha",
               categories=["bed", "chair"])
    save_split(f"{root}/tiny_split.npz", [], [], ["room_a"])
    return root


def test_detect_writes_categories_and_both_scores(workdir, dataset, tmp_path, capsys):
    out = tmp_path / "det"
    rc = main(["detect", "--features", str(dataset / "features" / "room_a.npz"), "--out", str(out),
               "--checkpoint", str(workdir), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    record = json.loads((out / "proposals.json").read_text())
    assert record["info"]["stage"] == "refine" and record["info"]["categories"] == list(CATEGORIES)
    assert record["num_proposals"] > 0
    for p in record["proposals"]:
        assert p["category"] in CATEGORIES and 0 <= p["category_score"] <= 1 and 0 <= p["rpn_score"] <= 1
    arrays = np.load(out / "proposals.npz")
    assert list(arrays["categories"]) == [p["category"] for p in record["proposals"]]
    assert (out / "topdown.png").stat().st_size > 0

    rpn_out = tmp_path / "rpn"
    rc = main(["detect", "--features", str(dataset / "features" / "room_a.npz"), "--out", str(rpn_out),
               "--checkpoint", str(workdir), "--stage", "rpn", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    rpn = json.loads((rpn_out / "proposals.json").read_text())
    assert rpn["info"]["stage"] == "rpn" and "category" not in rpn["proposals"][0]


def test_eval_reports_per_category_metrics(workdir, dataset, tmp_path, capsys):
    out = tmp_path / "metrics.json"
    rc = main(["eval", "--data-root", str(dataset), "--split-file", str(dataset / "tiny_split.npz"),
               "--checkpoint", str(workdir), "--stage", "rescore", "--json", str(out), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    assert "per-category" in capsys.readouterr().out
    cat = json.loads(out.read_text())["categories"]
    assert set(cat["ap_per_category"]) == set(CATEGORIES) and cat["num_scenes"] == 1
    assert cat["ap_per_category"]["bed"]["num_gt"] == 1
    assert np.asarray(cat["confusion"]["counts"]).sum() == 2  # each GT once: matched or missed
