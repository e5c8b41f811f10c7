"""`nerf import-ngp --transforms` and the instant-ngp transforms.json of `export-ngp`, on
hand-built snapshots (see test_nerf_ngp_frames) and hand-made cameras."""

import json

import numpy as np
import pytest

from nerfrpn_jax import cli
from nerfrpn_jax.nerf import camera_models, ngp_snapshot, rays
from nerfrpn_jax.nerf import cli as nerf_cli
from tests.nerf.test_nerf_ngp_frames import _snapshot, _write

AABB = [[-2.0, -1.0, 0.0], [2.0, 3.0, 1.0]]  # instant-ngp: scale 1/4, world offset (0.5, 0.25, 0.375)


def _capture_json(tmp_path, **keys):
    c2w = np.eye(4)
    c2w[:3, 3] = [0.0, 1.0, 2.0]
    meta = {"fl_x": 20.0, "w": 16, "h": 16,
            "frames": [{"file_path": "images/a", "transform_matrix": c2w.tolist()}]}
    meta.update(keys)
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps(meta))
    return str(path)


def test_import_with_the_capture_it_was_trained_on(tmp_path):
    snap = _write(tmp_path / "s.ingp", _snapshot(scale=0.25, offset=(0.5, 0.25, 0.375)), "gzip")
    out = str(tmp_path / "grid.npz")
    assert cli.main(["nerf", "import-ngp", snap, "--out", out, "--max-res", "8", "--quiet",
                     "--transforms", _capture_json(tmp_path, aabb=AABB)]) == 0
    with np.load(out) as f:  # the capture's aabb (enlarged by the default margin) is the box
        assert (f["bbox_min"] <= np.array(AABB[0])).all() and (f["bbox_max"] >= np.array(AABB[1])).all()
        assert (f["bbox_max"] - f["bbox_min"]).max() < 4.5


def test_import_refuses_a_capture_in_another_frame(tmp_path, capsys):
    # Same numbers with the offset read in the cycled order: the bug this check exists for.
    snap = _write(tmp_path / "s.ingp", _snapshot(scale=0.25, offset=(0.25, 0.375, 0.5)), "gzip")
    assert cli.main(["nerf", "import-ngp", snap, "--out", str(tmp_path / "g.npz"), "--max-res", "8", "--quiet",
                     "--transforms", _capture_json(tmp_path, aabb=AABB)]) == 2
    assert "not the capture it was trained on" in capsys.readouterr().err


def test_transforms_for_instant_ngp_follow_its_reading_rules(tmp_path):
    frame = ngp_snapshot.frame_from_ngp(0.25, (0.4, 0.55, 0.5), 4)
    c2w = np.tile(np.eye(4), (2, 1, 1))
    c2w[1, :3, 3] = [1.0, 2.0, 3.0]
    cams = rays.Cameras(c2w, np.array([20.0, 21.0]), np.array([20.5, 21.5]), np.array([8.0, 8.1]),
                        np.array([7.9, 8.0]), 16, 16, ["images/a", "images/b.png"],
                        ["OPENCV", "OPENCV_FISHEYE"],
                        np.array([[0.1, -0.02, 0, 0, 0.001, 0.002], [0.05, -0.01, 0.002, -0.0003, 0, 0]]))
    out = tmp_path / "ngp" / "transforms.json"
    out.parent.mkdir()
    nerf_cli.write_ngp_transforms(str(out), cams, frame, str(tmp_path / "data"))
    meta = json.loads(out.read_text())
    again, keys = ngp_snapshot.ngp_frame_from_transforms(meta)
    assert keys == ("scale", "aabb_scale", "offset") and again == frame
    assert meta["offset"] == pytest.approx([0.4, 0.55, 0.5])  # world order, as nerf_loader.cu reads it
    assert [f["file_path"] for f in meta["frames"]] == ["../data/images/a", "../data/images/b.png"]
    for i, f in enumerate(meta["frames"]):  # no camera_model key: instant-ngp's own lens keys
        model, coeffs = camera_models.read_lens({}, f, "x")
        assert model == cams.models[i] and np.allclose(coeffs, cams.distortion[i])
