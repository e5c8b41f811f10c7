"""`nerfrpn data merge`: prefixed links, kept splits, oversampled train scenes, clear errors."""

import numpy as np
import pytest

from nerfrpn_jax import cli
from nerfrpn_jax.data import layout, validate
from nerfrpn_jax.data.merge import MERGED_SPLIT, MergeSource, merge_datasets, parse_source


def _dataset(root, names, split=None, value=0.5):
    rng = np.random.default_rng(0)
    for n in names:
        grid = np.concatenate([rng.uniform(size=(8, 8, 4, 3)), np.full((8, 8, 4, 1), value)], -1)
        boxes = np.array([[4.0, 4.0, 2.0, 2.0, 3.0, 2.0, 0.3]])
        layout.save_scene(root, n, grid, [0, 0, 0], [1, 1, 0.5], boxes, density="alpha", categories=["chair"])
    if split:
        layout.save_split(root / "a_split.npz", *split)
    return root


def test_merge_keeps_splits_prefixes_and_repeats(tmp_path):
    a = _dataset(tmp_path / "a", ["s0", "s1", "s2"], split=(["s0", "s1"], ["s2"], []))
    b = _dataset(tmp_path / "b", ["s0", "s1"], value=0.9)
    summary = merge_datasets(tmp_path / "m", [MergeSource(str(a)), MergeSource(str(b), prefix="nerf_", split="train", repeat=3)])
    splits = layout.load_split(tmp_path / "m" / MERGED_SPLIT)
    assert splits["train"] == ["s0", "s1", "nerf_s0", "nerf_s0_r1", "nerf_s0_r2", "nerf_s1", "nerf_s1_r1", "nerf_s1_r2"]
    assert splits["val"] == ["s2"] and splits["test"] == []
    assert summary["scenes"] == {"train": 8, "val": 1, "test": 0}
    merged = layout.load_scene(tmp_path / "m", "nerf_s1_r2")
    assert merged.categories == ["chair"] and np.allclose(merged.alpha, 0.9)
    assert (tmp_path / "m" / "features" / "s0.npz").is_symlink()
    assert validate.validate_dataset(tmp_path / "m", tmp_path / "m" / MERGED_SPLIT, progress=False)["ok"]


def test_merge_errors_name_the_problem(tmp_path):
    a = _dataset(tmp_path / "a", ["s0"], split=(["s0"], [], []))
    with pytest.raises(layout.DatasetError, match="comes from both"):
        merge_datasets(tmp_path / "m", [MergeSource(str(a)), MergeSource(str(a))])
    with pytest.raises(ValueError, match="repeat must be >= 1"):
        parse_source(f"{a},repeat=0")
    with pytest.raises(ValueError, match="key=value"):
        parse_source(f"{a},weight=2")
    merge_datasets(tmp_path / "m2", [MergeSource(str(a))])
    with pytest.raises(layout.DatasetError, match="already exists"):
        merge_datasets(tmp_path / "m2", [MergeSource(str(a))])


def test_merge_cli(tmp_path, capsys):
    a = _dataset(tmp_path / "a", ["s0", "s1"], split=(["s0"], [], ["s1"]))
    assert cli.main(["data", "merge", "--out", str(tmp_path / "m"), "--source", f"{a},prefix=x_", "--copy"]) == 0
    assert "scenes per split {'train': 1, 'val': 0, 'test': 1}" in capsys.readouterr().out
    assert not (tmp_path / "m" / "features" / "x_s0.npz").is_symlink()
    assert cli.main(["data", "merge", "--out", str(tmp_path / "n"), "--source", str(tmp_path / "nothing")]) == 2


def test_merge_cli_refuses_a_used_out_and_overwrite_replaces_it(tmp_path, capsys):
    a = _dataset(tmp_path / "a", ["s0", "s1"], split=(["s0"], [], ["s1"]))
    out = tmp_path / "m"
    out.mkdir()
    (out / "stale.txt").write_text("from another run")
    args = ["data", "merge", "--out", str(out), "--source", f"{a},prefix=x_"]
    assert cli.main(args) == 2
    assert "not empty" in capsys.readouterr().err and (out / "stale.txt").exists()
    assert cli.main([*args, "--overwrite"]) == 0
    assert not (out / "stale.txt").exists() and (out / "merged_split.npz").is_file()
    assert str(out / "merged_split.npz") in capsys.readouterr().out
