"""The shipped model (nerfrpn_jax/assets/shipped/) loads and finds the objects of procedural
rooms it has not seen: oracle grids with NeRF-like corruption, and clean rooms standing turned
in the grid (`--room-yaw uniform`), whose rotated boxes test its yaw. It is two-stage: the RPN
alone (``stage="rpn"``, one view) and the default path (its second stage, with its branch on the
input grid, refining in 4 passes, scoring and naming the RPN's boxes, on four mirrored views
fused) are both checked, and the passes against one on rooms whose free-standing objects stand
at their own yaw (`--yaw-mix free`)."""

import dataclasses

import numpy as np
import pytest

from nerfrpn_jax.data.synth import CATEGORIES
from nerfrpn_jax.data.synth.generate import scene_room_yaw
from nerfrpn_jax.data.synth.scene import generate_scene
from nerfrpn_jax.detect import inference
from nerfrpn_jax.detect.sources import GridInput
from nerfrpn_jax.evaluation import blocked_rotated_iou_3d, evaluate_proposals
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


@pytest.fixture(scope="module")
def shipped():
    return load_model()


def _run(method, rooms):
    preds, scores, gts, yaw_rows, named = [], [], [], [], []
    for scene in rooms:
        item = GridInput(scene.name, scene.rgbsigma, scene.frame, "alpha", scene.boxes_voxel)
        props = method.detect(item)
        assert np.all(np.diff(props.scores) <= 0) and np.isfinite(props.boxes).all()
        preds.append(props.boxes)
        scores.append(props.scores)
        gts.append(scene.boxes_voxel)
        yaw_rows.append(best_proposal_yaw(props.boxes, scene.boxes_voxel))
        named.append((props, scene))
    metrics = evaluate_proposals(preds, scores, gts, top_ks=(300,), iou_thresholds=(0.25, 0.5))
    return metrics, yaw_summary(np.concatenate(yaw_rows))["rotated"], named


def test_shipped_rpn_detects_unseen_rooms(shipped):
    assert shipped.shipped and shipped.trained_max_res == 64
    assert shipped.detector.config.head == "fcos" and shipped.detector.config.nms_iou == 0.3
    metrics, rotated, _ = _run(inference.ModelMethod(shipped, stage="rpn", tta="none"), _rooms())
    # On these five rooms (64 boxes, 22 of them more than 10 deg off the axes) the shipped RPN
    # alone, one view, gives recall@0.25 0.922 (59 / 64), AP@0.25 0.811, recall@0.5 0.641
    # (41 / 64), AP@0.5 0.532, and on the rotated boxes a median yaw error of 5.9 deg with
    # recall@0.5 0.318 (7 / 22) (CPU; the model before the yaw work: 0.891 / 0.778 / 0.609 /
    # 0.467, 20.1 deg, 0.273). The thresholds sit a few boxes under; a model that proposes
    # axis-aligned boxes fails the yaw check, a broken checkpoint, padding or density path
    # fails them all.
    assert metrics["recall_25"] >= 0.86, metrics
    assert metrics["ap_25"] >= 0.74, metrics
    assert metrics["recall_50"] >= 0.56, metrics
    assert metrics["ap_50"] >= 0.46, metrics
    assert rotated["boxes"] == 22, rotated
    assert rotated["median_yaw_error_deg"] <= 10.0, rotated
    assert rotated["recall_50"] >= 0.25, rotated


def test_shipped_default_path_refines_fuses_and_names_the_objects(shipped):
    method = inference.ModelMethod(shipped)
    assert method.stage == "refine" and method.tta == "flips" and method.categories == tuple(CATEGORIES)
    metrics, rotated, named = _run(method, _rooms())
    correct = matched = 0
    for props, scene in named:
        assert len(props.categories) == len(props) and set(props.categories) <= set(CATEGORIES)
        iou = blocked_rotated_iou_3d(props.boxes, scene.boxes_voxel)
        for j, gt_category in enumerate(scene.categories):
            hits = np.flatnonzero(iou[:, j] > 0.25)
            if len(hits):  # the best-scored detection on this GT box
                matched += 1
                correct += props.categories[hits[0]] == gt_category
    # On the same five rooms the default path (second stage refining in 4 passes, passes 2-4 on
    # the first pass's 150 best RoIs, with its input-grid branch, four mirrored views fused) gives
    # recall@0.25 1.0 (64 / 64), AP@0.25 0.988, recall@0.5 0.969 (62 / 64), AP@0.5 0.955 (one
    # view: 0.865; the RPN alone: 0.532; the previous shipped model, S8c in 4 passes: 0.984 /
    # 0.966 / 0.938 / 0.927), rotated boxes 2.9 deg (one pass: 6.4) and recall@0.5 0.95 (21 / 22),
    # and the best-scored detection on each found GT box names its category right 64 times in 64
    # (CPU). Margins of a few boxes; a second stage that does not refine, a grid branch that does
    # not help, or categories at random (1 in 15) fail.
    assert metrics["recall_25"] >= 0.95, metrics
    assert metrics["ap_25"] >= 0.94, metrics
    assert metrics["recall_50"] >= 0.90, metrics
    assert metrics["ap_50"] >= 0.91, metrics
    assert correct / matched >= 0.9, (correct, matched)
    assert rotated["median_yaw_error_deg"] <= 6.0, rotated
    assert rotated["recall_50"] >= 0.8, rotated


FREE_SEEDS = (9_700_001, 9_700_002, 9_700_003)


def test_more_passes_turn_free_standing_objects_to_their_own_yaw(shipped):
    # Rooms along the grid axes whose chairs, tables and armchairs stand at a free yaw
    # (`--yaw-mix free`): the RPN's RoIs of them follow the walls, one pass of the second stage
    # turns them part of the way, the shipped ``rcnn.refine_steps`` passes the rest.
    rooms = [generate_scene(seed, 64, name=f"free_{seed}", yaw_mix="free") for seed in FREE_SEEDS]
    assert shipped.detector.second.refine_steps == 4
    one_pass = dataclasses.replace(shipped, detector=shipped.detector.clone(
        second=dataclasses.replace(shipped.detector.second, refine_steps=1)))
    metrics, rotated, _ = _run(inference.ModelMethod(shipped), rooms)
    metrics_one, rotated_one, _ = _run(inference.ModelMethod(one_pass), rooms)
    # Measured (CPU): 8 rotated GT boxes, their median yaw error 1.4 deg in 4
    # passes against 14.6 in one, recall@0.5 1.0 both; AP@0.5 1.0 / 0.95.
    assert rotated["boxes"] == rotated_one["boxes"] >= 6, rotated
    assert rotated["median_yaw_error_deg"] <= 6.0, (rotated, rotated_one)
    assert rotated_one["median_yaw_error_deg"] >= rotated["median_yaw_error_deg"] + 4.0, (rotated, rotated_one)
    assert metrics["ap_50"] >= metrics_one["ap_50"] - 0.02, (metrics, metrics_one)
