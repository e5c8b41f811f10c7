"""The shipped model (nerfrpn_jax/assets/shipped/) loads and finds the objects of procedural
rooms it has not seen: oracle grids with NeRF-like corruption, and clean rooms standing turned
in the grid (`--room-yaw uniform`), whose rotated boxes test its yaw."""

import numpy as np

from nerfrpn_jax.data.synth.generate import scene_room_yaw
from nerfrpn_jax.data.synth.scene import generate_scene
from nerfrpn_jax.detect import inference
from nerfrpn_jax.detect.sources import GridInput
from nerfrpn_jax.evaluation import evaluate_proposals
from nerfrpn_jax.evaluation.yaw import best_proposal_yaw, yaw_summary
from nerfrpn_jax.train.trained_model import load_model

# Far from the training scenes' seeds (scene_seed(S, i), i < 300, S in 21, 22, 31, 32).
CORRUPTED_SEEDS = (9_100_001, 9_100_002, 9_100_003)
TURNED_SEEDS = (9_300_001, 9_300_002)


def _rooms():
    for seed in CORRUPTED_SEEDS:
        yield generate_scene(seed, 64, name=f"unseen_{seed}", corrupt="nerf")
    for seed in TURNED_SEEDS:
        yield generate_scene(seed, 64, name=f"turned_{seed}", room_yaw=scene_room_yaw("uniform", seed))


def test_shipped_model_loads_and_detects_unseen_rooms():
    model = load_model()
    assert model.shipped and model.trained_max_res == 64
    assert model.detector.config.head == "fcos" and model.detector.config.nms_iou == 0.3
    method = inference.ModelMethod(model)
    preds, scores, gts, yaw_rows = [], [], [], []
    for scene in _rooms():
        item = GridInput(scene.name, scene.rgbsigma, scene.frame, "alpha", scene.boxes_voxel)
        props = method.detect(item)
        assert np.all(np.diff(props.scores) <= 0) and np.isfinite(props.boxes).all()
        preds.append(props.boxes)
        scores.append(props.scores)
        gts.append(scene.boxes_voxel)
        yaw_rows.append(best_proposal_yaw(props.boxes, scene.boxes_voxel))
    metrics = evaluate_proposals(preds, scores, gts, top_ks=(300,), iou_thresholds=(0.25, 0.5))
    rotated = yaw_summary(np.concatenate(yaw_rows))["rotated"]
    # On these five rooms (64 boxes, 22 of them more than 10 deg off the axes) the shipped model
    # gives recall@0.25 0.906 (58 / 64), AP@0.25 0.793, recall@0.5 0.609 (39 / 64), AP@0.5
    # 0.529, and on the rotated boxes a median yaw error of 6.4 deg with recall@0.5 0.364
    # (8 / 22) (CPU; the previous model: 0.891 / 0.778 / 0.609 / 0.467, 20.1 deg, 0.273).
    # The thresholds sit a few boxes under; a model that proposes axis-aligned boxes fails the
    # yaw check, a broken checkpoint, padding or density path fails them all.
    assert metrics["recall_25"] >= 0.85, metrics
    assert metrics["ap_25"] >= 0.72, metrics
    assert metrics["recall_50"] >= 0.53, metrics
    assert metrics["ap_50"] >= 0.45, metrics
    assert rotated["boxes"] == 22, rotated
    assert rotated["median_yaw_error_deg"] <= 10.0, rotated
    assert rotated["recall_50"] >= 0.3, rotated
