"""`nerfrpn nerf ...` end to end on the toy scene (few steps: checks plumbing, not quality)."""

import json
import os

import numpy as np
import pytest

from nerfrpn_jax import cli
from nerfrpn_jax.data import layout
from nerfrpn_jax.data.density import density_to_alpha


@pytest.fixture(scope="module")
def run_dir(toy_scene_dir, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("cli") / "run")
    assert cli.main(["nerf", "fit", "--data", toy_scene_dir, "--out", out, "--steps", "6",
                     "--batch-rays", "256", "--quiet"]) == 0
    return out


def test_fit_writes_a_run_folder(run_dir, capsys):
    for name in ("config.json", "cameras.json", "metrics.json", "checkpoints"):
        assert os.path.exists(os.path.join(run_dir, name))
    with open(os.path.join(run_dir, "metrics.json")) as f:
        metrics = json.load(f)
    assert metrics["steps"] == 6 and np.isfinite(metrics["psnr_test"])


def test_render_writes_a_png_and_reports_psnr(run_dir, tmp_path, capsys):
    out = str(tmp_path / "view.png")
    assert cli.main(["nerf", "render", "--run", run_dir, "--out", out, "--frame", "3",
                     "--depth-out", str(tmp_path / "depth.png")]) == 0
    from PIL import Image

    assert Image.open(out).size == (32, 32)
    assert os.path.isfile(tmp_path / "depth.png")
    assert "PSNR" in capsys.readouterr().out
    capsys.readouterr()
    assert cli.main(["nerf", "render", "--run", run_dir, "--out", out, "--frame", "99"]) == 2
    assert "--frame 99" in capsys.readouterr().err


def test_sample_and_bbox_from_and_snapshot_round_trip(run_dir, tmp_path):
    root = tmp_path / "ds"
    assert cli.main(["nerf", "sample", "--run", run_dir, "--out", str(root / "features/toy.npz"),
                     "--max-res", "16", "--quiet"]) == 0
    scene = layout.load_scene(str(root), "toy")
    assert max(scene.resolution) == 16 and scene.density_mode == "alpha"
    # A reference grid with boxes: the sampled grid must line up with it voxel for voxel.
    ref_root = tmp_path / "ref"
    boxes = np.array([[4.0, 5.0, 2.0, 2.0, 3.0, 2.0, 0.3]], np.float32)
    layout.save_scene(str(ref_root), "oracle", np.zeros((12, 10, 6, 4), np.float32),
                      [-1.1, -1.0, -0.2], [1.1, 0.9, 0.9], boxes, density="alpha", categories=["chair"])
    ref = str(ref_root / "features/oracle.npz")
    out_root = tmp_path / "nerf_ds"
    assert cli.main(["nerf", "sample", "--run", run_dir, "--out", str(out_root / "features/oracle.npz"),
                     "--bbox-from", ref, "--quiet"]) == 0
    sampled = layout.load_scene(str(out_root), "oracle")
    assert sampled.resolution == (12, 10, 6)
    np.testing.assert_allclose(sampled.frame.bbox_min, [-1.1, -1.0, -0.2])
    np.testing.assert_allclose(sampled.boxes, boxes)
    assert sampled.categories == ["chair"]
    # Export the run's field, import it back: the alpha grid must agree (fp16 weights).
    snap = str(tmp_path / "field.ingp")
    assert cli.main(["nerf", "export-ngp", "--run", run_dir, "--out", snap, "--no-density-grid"]) == 0
    imported = str(tmp_path / "imported.npz")
    assert cli.main(["nerf", "import-ngp", snap, "--out", imported, "--bbox-from", ref, "--quiet"]) == 0
    with np.load(imported) as f:
        grid = f["rgbsigma"]
        np.testing.assert_allclose(f["bbox_max"], [1.1, 0.9, 0.9])
    np.testing.assert_allclose(density_to_alpha(grid[..., 3], "alpha"), sampled.alpha, atol=2e-3)


def test_bad_arguments_are_reported(run_dir, tmp_path, capsys):
    assert cli.main(["nerf", "sample", "--run", run_dir, "--out", str(tmp_path / "a.npz"),
                     "--bbox-from", str(tmp_path / "x.npz"), "--enlarge", "0.1"]) == 2
    assert "--enlarge cannot be combined" in capsys.readouterr().err
    assert cli.main(["nerf", "sample", "--run", str(tmp_path), "--out", str(tmp_path / "a.npz")]) == 2
    assert "not a run folder" in capsys.readouterr().err
