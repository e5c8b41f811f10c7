"""`nerfrpn data synth` and `nerfrpn data validate` end to end on a tiny setting."""

import json

import numpy as np
import pytest

from nerfrpn_jax.cli import main
from nerfrpn_jax.data.layout import load_scene, load_split
from nerfrpn_jax.data.synth.generate import SynthConfig, scene_seed, split_names
from nerfrpn_jax.data.synth.scene import generate_scene

TINY = ["--num-scenes", "2", "--seed", "3", "--max-res", "32",
        "--views-general", "4", "--views-per-object", "1", "--image-size", "24"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    assert main(["data", "synth", "--out", str(out), *TINY, "--images", "--preview", "--quiet"]) == 0
    return out


def test_synth_writes_the_released_layout(dataset):
    split = load_split(dataset / "synth_split.npz")
    names = sorted(split["train"] + split["val"] + split["test"])
    assert names == ["synth_00000", "synth_00001"]
    meta = json.loads((dataset / "synth_meta.json").read_text())
    assert meta["density"] == "alpha" and len(meta["scenes"]) == 2
    for i, name in enumerate(names):
        scene = load_scene(dataset, name)
        assert scene.density_mode == "alpha" and max(scene.resolution) == 32
        # The files hold exactly what the Python API generates from the derived seed.
        ref = generate_scene(scene_seed(3, i), 32)
        np.testing.assert_array_equal(scene.boxes, ref.boxes_voxel)
        np.testing.assert_allclose(scene.alpha, ref.alpha)
        assert scene.categories == ref.categories
        assert (dataset / "preview" / f"{name}.png").stat().st_size > 5000
        transforms = json.loads((dataset / "nerf" / name / "transforms.json").read_text())
        np.testing.assert_allclose(transforms["bbox_min"], scene.frame.bbox_min)
        for f in transforms["frames"]:
            assert (dataset / "nerf" / name / f["file_path"]).is_file()
            assert (dataset / "nerf" / name / f["depth_file_path"]).is_file()


def test_validate_passes_then_fails_on_bad_data(dataset, tmp_path, capsys):
    split = str(dataset / "synth_split.npz")
    assert main(["data", "validate", "--root", str(dataset), "--split-file", split, "--quiet"]) == 0
    assert "ok" in capsys.readouterr().out
    # A copy with one broken features file and one missing scene.
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad, ignore=shutil.ignore_patterns("nerf", "preview"))
    (bad / "features" / "synth_00000.npz").write_bytes(b"not an npz")
    (bad / "features" / "synth_00001.npz").unlink()
    assert main(
        ["data", "validate", "--root", str(bad), "--split-file", str(bad / "synth_split.npz"), "--quiet"]
    ) == 1
    err = capsys.readouterr().err
    assert "synth_00000" in err and "synth_00001" in err


def test_synth_is_deterministic_and_rejects_bad_options(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        args = ["--num-scenes", "1", "--seed", "9", "--max-res", "16", "--corrupt", "--quiet"]
        assert main(["data", "synth", "--out", str(out), *args]) == 0
    fa, fb = np.load(a / "features" / "synth_00000.npz"), np.load(b / "features" / "synth_00000.npz")
    assert np.array_equal(fa["rgbsigma"], fb["rgbsigma"])
    assert main(
        ["data", "synth", "--out", str(tmp_path / "c"), "--num-scenes", "1", "--corrupt", "fog=2"]
    ) == 2
    assert "unknown corruption" in capsys.readouterr().err
    with pytest.raises(ValueError):
        SynthConfig(num_scenes=0)
    with pytest.raises(ValueError, match="shell must be one of box, varied"):
        SynthConfig(num_scenes=1, shell="round")


def test_synth_varied_shell(tmp_path):
    """--shell varied is recorded in the metadata and changes rooms of the same seeds."""
    base = ["--num-scenes", "2", "--seed", "4", "--max-res", "16", "--quiet"]
    varied, box = tmp_path / "v", tmp_path / "b"
    assert main(["data", "synth", "--out", str(varied), *base, "--shell", "varied"]) == 0
    assert main(["data", "synth", "--out", str(box), *base]) == 0
    assert json.loads((varied / "synth_meta.json").read_text())["config"]["shell"] == "varied"
    grids = [[np.load(root / "features" / f"synth_0000{i}.npz")["rgbsigma"] for i in range(2)] for root in (varied, box)]
    assert any(not np.array_equal(v, b) for v, b in zip(*grids))


def test_split_is_deterministic_and_about_80_10_10():
    names = [f"s{i}" for i in range(50)]
    train, val, test = split_names(names, 4)
    assert (len(train), len(val), len(test)) == (40, 5, 5)
    assert (train, val, test) == split_names(names, 4)
    assert split_names(names, 5) != (train, val, test)
    assert split_names(["a", "b"], 0)[2] and not split_names(["a"], 0)[2]
