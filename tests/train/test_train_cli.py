"""`nerfrpn train` end to end with the real detector (tiny anchor RPN on VGG19, 32^3 rooms): two
steps, checkpoints and TensorBoard events; and its setup error messages. (Evaluation and the best
checkpoint are tested with the toy model in test_train_loop.py: the detector's post-processing
would add a compile here.)"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO, subprocess_env, tiny_overrides
from test_train_loop import read_scalars
from test_train_resume import _load_state


def _command(workdir, root, *extra) -> list[str]:
    config = str(REPO / "configs" / "synth_anchor_tiny.py")
    return [sys.executable, "-m", "nerfrpn_jax.cli", "train", "--config", config, "--workdir", str(workdir),
            "--no-progress", *extra]


def test_two_detector_steps_change_the_parameters_finitely(synth_root, tmp_path, compile_cache):
    overrides = tiny_overrides(synth_root, **{"train.num_steps": 2, "optim.lr": 1e-3})
    result = subprocess.run(_command(tmp_path, synth_root, *overrides), cwd=REPO, capture_output=True,
                            text=True, env=subprocess_env(cache_dir=compile_cache), timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "trained to step 2" in result.stdout
    log = (tmp_path / "train.log").read_text()
    assert "anchor RPN on vgg19" in log and "step 2: loss" in log
    one, two = _load_state(tmp_path, 1), _load_state(tmp_path, 2)
    params = [k for k in one if k.startswith("['params']")]
    assert params and all(np.all(np.isfinite(two[k])) for k in params)
    assert sum(not np.array_equal(one[k], two[k]) for k in params) > len(params) // 2
    assert any("batch_stats" in k and not np.array_equal(one[k], two[k]) for k in one)
    scalars = read_scalars(tmp_path / "tensorboard")
    assert [s for s, _ in scalars["train/objectness"]] == [1, 2]
    assert all(np.isfinite(v) for _, v in scalars["train/loss"])


@pytest.mark.parametrize("extra, code, message", [
    ([], 2, "features file not found"),  # a split file without the scenes
    (["--config.train.batch_size=3"], 2, "fewer than the global batch size"),
])
def test_cli_reports_setup_errors(tmp_path, extra, code, message, synth_root):
    root = synth_root
    if not extra:
        from nerfrpn_jax.data.layout import save_split

        root = tmp_path / "empty"
        save_split(root / "x_split.npz", ["a", "b"], [], [])
    cmd = _command(tmp_path / "run", root, *tiny_overrides(root), *extra)
    result = subprocess.run(cmd, env=subprocess_env(), cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == code, result.stderr[-2000:]
    assert message in result.stderr and "Traceback" not in result.stderr
    # A failed start leaves no empty checkpoint folders behind.
    assert not (tmp_path / "run").exists()
