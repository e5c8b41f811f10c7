"""The shipped model (nerfrpn_jax/assets/shipped/) loads and finds the objects of procedural
rooms it has not seen (oracle grids with NeRF-like corruption, as in its training data)."""

import numpy as np

from nerfrpn_jax.data.synth.scene import generate_scene
from nerfrpn_jax.detect import inference
from nerfrpn_jax.detect.sources import GridInput
from nerfrpn_jax.evaluation import evaluate_proposals
from nerfrpn_jax.train.trained_model import load_model

# Far from the training scenes' seeds (scene_seed(0, i), i < 360).
SEEDS = (9_100_001, 9_100_002, 9_100_003)


def test_shipped_model_loads_and_detects_unseen_rooms():
    model = load_model()
    assert model.shipped and model.trained_max_res == 64
    assert model.detector.config.head == "fcos" and model.detector.config.nms_iou == 0.3
    method = inference.ModelMethod(model)
    preds, scores, gts = [], [], []
    for seed in SEEDS:
        scene = generate_scene(seed, 64, name=f"unseen_{seed}", corrupt="nerf")
        item = GridInput(scene.name, scene.rgbsigma, scene.frame, "alpha", scene.boxes_voxel)
        props = method.detect(item)
        assert np.all(np.diff(props.scores) <= 0) and np.isfinite(props.boxes).all()
        preds.append(props.boxes)
        scores.append(props.scores)
        gts.append(scene.boxes_voxel)
    metrics = evaluate_proposals(preds, scores, gts, top_ks=(300,), iou_thresholds=(0.25, 0.5))
    # On these three rooms (38 boxes) the shipped model gives recall@0.25 0.947 (36 / 38),
    # AP@0.25 0.865, recall@0.5 0.763 (29 / 38) and AP@0.5 0.640 (CPU; 0.780 / 0.658 / 0.505
    # before round objects were boxed in the world axes); on the 36-room test split
    # 0.957 / 0.833 at 0.25 (README). The thresholds sit a few points under: one more box lost
    # at 0.25 passes, two fail; a broken checkpoint, padding or density path gives far less.
    assert metrics["recall_25"] >= 0.9, metrics
    assert metrics["ap_25"] >= 0.74, metrics
    assert metrics["recall_50"] >= 0.6, metrics
    assert metrics["ap_50"] >= 0.45, metrics
