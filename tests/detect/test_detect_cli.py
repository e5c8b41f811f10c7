"""`nerfrpn eval` and `nerfrpn detect` end to end with the threshold method, and their errors."""

import json

import numpy as np
import pytest
import trimesh
from PIL import Image

from detect_helpers import rasterise, room, write_dataset
from nerfrpn_jax.boxes import GridFrame
from nerfrpn_jax.cli import main
from nerfrpn_jax.data.layout import load_scene
from nerfrpn_jax.detect.baseline import threshold_detect
from nerfrpn_jax.evaluation import evaluate_proposals

SHAPE = (48, 40, 24)
LO, HI = (-2.4, -2.0, 0.0), (2.4, 2.0, 2.4)  # metres: 0.1 m voxels


def scene(seed):
    """A room with 3 yawed solids standing on its floor (voxels)."""
    rng = np.random.default_rng(seed)
    boxes = []
    for cx, cy in ((12.0, 12.0), (34.0, 14.0), (22.0, 29.0)):
        w, l, h = rng.uniform(5, 9), rng.uniform(3, 5), rng.uniform(4, 10)
        x, y = cx + rng.uniform(-2, 2), cy + rng.uniform(-2, 2)
        boxes.append([x, y, 2 + h / 2, w, l, h, rng.uniform(-1.5, 1.5)])
    boxes = np.array(boxes, np.float32)
    return np.maximum(room(SHAPE), rasterise(boxes, SHAPE)), boxes


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_rpn_data")
    scenes = [(f"room_{i}", *scene(i), LO, HI) for i in range(3)]
    split = write_dataset(root, scenes)
    return root, split


def test_eval_threshold_matches_evaluate_proposals(dataset, tmp_path, capsys):
    root, split = dataset
    out = tmp_path / "metrics.json"
    saved = tmp_path / "proposals"
    rc = main(["eval", "--data-root", str(root), "--split-file", str(split), "--split", "test",
               "--json", str(out), "--method", "threshold", "--quiet", "--save-proposals", str(saved)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Recall, top 2500" in text and "AP, top 2500" in text and "room_2" in text
    metrics = json.loads(out.read_text())
    for key in ("recall_25", "recall_50", "ap_25", "ap_50", "ar", "recall_50_top300", "recall_25_top1000",
                "ar_top2500", "num_gt", "per_scene", "timing", "method"):
        assert key in metrics, key
    assert metrics["method"]["method"] == "threshold"
    assert [row["name"] for row in metrics["per_scene"]] == ["room_0", "room_1", "room_2"]
    assert all(row["seconds"] >= 0 for row in metrics["per_scene"])

    scenes = [load_scene(root, f"room_{i}") for i in range(3)]
    results = [threshold_detect(s.alpha) for s in scenes]
    direct = evaluate_proposals([r.boxes for r in results], [r.scores for r in results],
                                [s.boxes for s in scenes])
    for key in ("recall_25", "recall_50", "ap_25", "ap_50", "ar", "recall_50_top300", "num_gt",
                "num_proposals"):
        assert metrics[key] == pytest.approx(direct[key]), key
    assert metrics["recall_50"] > 0.5  # the baseline finds most solids

    # --save-proposals: the same metrics recomputed from the files alone.
    index = json.loads((saved / "index.json").read_text())
    assert index["scenes"] == ["room_0", "room_1", "room_2"] and index["method"]["method"] == "threshold"
    boxes, scores, gts = [], [], []
    for name in index["scenes"]:
        with np.load(saved / name / "proposals.npz") as z:
            boxes.append(z["boxes_voxel"])
            scores.append(z["scores"])
        record = json.loads((saved / name / "proposals.json").read_text())
        gts.append(np.asarray(record["ground_truth"]["boxes_voxel"], np.float32).reshape(-1, 7))
    again = evaluate_proposals(boxes, scores, gts)
    for key in ("recall_25", "recall_50", "ap_25", "ap_50", "num_gt"):
        assert again[key] == pytest.approx(metrics[key]), key
    # A used folder is refused before any work, and nothing is written.
    rc = main(["eval", "--data-root", str(root), "--split-file", str(split), "--json", str(tmp_path / "m2.json"),
               "--method", "threshold", "--quiet", "--save-proposals", str(saved)])
    assert rc == 2 and "--save-proposals" in capsys.readouterr().err
    assert not (tmp_path / "m2.json").exists()


def test_detect_features_writes_consistent_outputs(dataset, tmp_path, capsys):
    root, _ = dataset
    out = tmp_path / "det"
    rc = main(["detect", "--features", str(root / "features" / "room_1.npz"), "--out", str(out),
               "--method", "threshold", "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "against the 3 ground-truth boxes" in text

    record = json.loads((out / "proposals.json").read_text())
    arrays = np.load(out / "proposals.npz")
    frame = GridFrame(tuple(arrays["bbox_min"]), tuple(arrays["bbox_max"]), tuple(arrays["resolution"]))
    assert frame == load_scene(root, "room_1").frame
    voxel, world = arrays["boxes_voxel"], arrays["boxes_world"]
    assert len(voxel) == record["num_proposals"] == len(record["proposals"]) > 0
    np.testing.assert_allclose(world, frame.voxel_to_world_boxes(voxel), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(frame.world_to_voxel_boxes(world), voxel, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose([p["voxel"] for p in record["proposals"]], voxel, rtol=1e-6)
    np.testing.assert_allclose([p["world"] for p in record["proposals"]], world, rtol=1e-6)
    np.testing.assert_allclose([p["score"] for p in record["proposals"]], arrays["scores"], rtol=1e-6)
    assert np.all(np.diff(arrays["scores"]) <= 0)
    assert record["metrics_vs_gt"]["recall_25"] > 0.5

    for png in ("topdown.png", "heatmap.png"):
        with Image.open(out / png) as image:
            assert image.size[0] > 200 and image.size[1] > 200
    mesh = trimesh.load(out / "proposals.ply", process=False)
    assert mesh.vertices.shape == (8 * len(voxel), 3) and mesh.faces.shape == (12 * len(voxel), 3)
    assert mesh.is_winding_consistent and mesh.volume > 0
    np.testing.assert_allclose(mesh.volume, np.prod(world[:, 3:6], axis=1).sum(), rtol=1e-4)
    glb = trimesh.load(out / "proposals.glb")
    assert {"proposals", "proposal_edges", "occupied_voxels"} <= set(glb.geometry)


def test_detect_standalone_file_without_ground_truth(dataset, tmp_path, capsys):
    root, _ = dataset
    source = np.load(root / "features" / "room_0.npz")
    lonely = tmp_path / "lonely.npz"
    np.savez(lonely, rgbsigma=source["rgbsigma"], bbox_min=source["bbox_min"], bbox_max=source["bbox_max"])
    out = tmp_path / "det"
    assert main(["detect", "--features", str(lonely), "--density", "alpha", "--out", str(out),
                 "--method", "threshold", "--quiet"]) == 0
    assert "no ground truth" in capsys.readouterr().out
    record = json.loads((out / "proposals.json").read_text())
    assert record["num_gt"] is None and "metrics_vs_gt" not in record and record["num_proposals"] > 0


def run_error(argv, capsys):
    rc = main(argv)
    return rc, capsys.readouterr().err


def test_bad_inputs_give_clear_errors(dataset, tmp_path, capsys):
    root, split = dataset
    rc, err = run_error(["detect", "--features", str(tmp_path / "nope.npz"), "--out", str(tmp_path / "o"),
                         "--method", "threshold"], capsys)
    assert rc == 2 and "nope.npz: features file not found" in err
    room0 = str(root / "features" / "room_0.npz")
    rc, err = run_error(["detect", "--features", room0, "--density", "ngp_exp",
                         "--out", str(tmp_path / "o"), "--method", "threshold"], capsys)
    assert rc == 2 and "'ngp_exp' was requested but the file records 'alpha'" in err
    with pytest.raises(SystemExit) as exit_info:  # a parser error: argparse exits with status 2
        main(["detect", "--features", room0, "--density", "bogus", "--out", str(tmp_path / "o")])
    assert exit_info.value.code == 2 and "invalid choice: 'bogus'" in capsys.readouterr().err
    lonely = tmp_path / "raw.npz"
    np.savez(lonely, rgbsigma=np.zeros((8, 8, 8, 4), np.float32), bbox_min=np.zeros(3), bbox_max=np.ones(3))
    rc, err = run_error(["detect", "--features", str(lonely), "--out", str(tmp_path / "o"),
                         "--method", "threshold"], capsys)
    assert rc == 2 and "density convention is required" in err
    rc, err = run_error(["eval", "--data-root", str(root), "--split-file", str(tmp_path / "none.npz"),
                         "--json", str(tmp_path / "m.json"), "--method", "threshold"], capsys)
    assert rc == 2 and "split file not found" in err
    rc, err = run_error(["eval", "--data-root", str(tmp_path), "--split-file", str(split),
                         "--json", str(tmp_path / "m.json"), "--method", "threshold"], capsys)
    assert rc == 2 and "features file not found" in err
    rc, err = run_error(["eval", "--data-root", str(root), "--split-file", str(split), "--split", "train",
                         "--json", str(tmp_path / "m.json"), "--method", "threshold"], capsys)
    assert rc == 2 and "lists no scenes" in err
    rc, err = run_error(["detect", "--nerf-run", str(tmp_path / "no_run"), "--out", str(tmp_path / "o"),
                         "--method", "threshold"], capsys)
    assert rc == 2 and "NeRF run folder not found" in err
    rc, err = run_error(["detect", "--features", room0, "--out", str(tmp_path / "o"),
                         "--checkpoint", str(tmp_path)], capsys)
    assert rc == 2 and "no checkpoint" in err


def test_missing_shipped_model_is_reported(dataset, tmp_path, capsys, monkeypatch):
    from nerfrpn_jax.train import trained_model

    monkeypatch.setattr(trained_model, "SHIPPED_DIR", tmp_path / "shipped")
    root, split = dataset
    rc, err = run_error(["eval", "--data-root", str(root), "--split-file", str(split),
                         "--json", str(tmp_path / "m.json")], capsys)
    assert rc == 2 and "no shipped model is installed" in err and "--method threshold" in err
    assert not (tmp_path / "m.json").exists()


def test_detect_ngp_snapshot_with_the_threshold_method(tmp_path, capsys):
    """An instant-ngp snapshot (written by our exporter from a random field) is imported,
    sampled on its box at --max-res and detected; the sampled grid is saved for reuse."""
    import jax

    from nerfrpn_jax.nerf import field as field_lib
    from nerfrpn_jax.nerf import ngp_snapshot
    from nerfrpn_jax.nerf.fit_config import default_field_config

    config = default_field_config(np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 1.0]), 0.05)
    params = field_lib.init_field(jax.random.PRNGKey(0), config)
    snapshot = tmp_path / "scene.ingp"
    ngp_snapshot.export_snapshot(str(snapshot), params, config, density_grid=False)
    out = tmp_path / "det"
    rc = main(["detect", "--ngp", str(snapshot), "--max-res", "16", "--out", str(out),
               "--method", "threshold", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    record = json.loads((out / "proposals.json").read_text())
    assert max(record["frame"]["resolution"]) == 16 and record["source"].startswith("instant-ngp snapshot")
    sampled = np.load(out / "sampled_features.npz")
    assert sampled["rgbsigma"].shape == tuple(record["frame"]["resolution"]) + (4,)
    assert str(sampled["density_mode"]) == "alpha"


def test_anisotropic_grid_has_voxel_boxes_only(dataset, tmp_path, capsys):
    """x and y voxels of different size: yawed boxes have no world form, so the world
    boxes are null / NaN and no 3D files are written; the voxel results are complete."""
    root, _ = dataset
    source = np.load(root / "features" / "room_0.npz")
    stretched = tmp_path / "stretched.npz"
    np.savez(stretched, rgbsigma=source["rgbsigma"], bbox_min=np.zeros(3), bbox_max=np.array([4.8, 8.0, 2.4]),
             density_mode=np.array("alpha"))
    out = tmp_path / "det"
    assert main(["detect", "--features", str(stretched), "--out", str(out), "--method", "threshold",
                 "--quiet"]) == 0
    captured = capsys.readouterr()
    assert "no .ply / .glb" in captured.err and "metres (n/a)" in captured.out
    record = json.loads((out / "proposals.json").read_text())
    assert record["num_proposals"] > 0 and record["proposals"][0]["world"] == [None] * 7
    assert record["units"]["world"].startswith("not available")
    assert np.isnan(np.load(out / "proposals.npz")["boxes_world"]).all()
    assert not (out / "proposals.ply").exists() and (out / "topdown.png").exists()
