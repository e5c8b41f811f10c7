"""Exact resume: `nerfrpn train` killed with SIGKILL mid-run and resumed ends where an
uninterrupted run ends (tiny anchor RPN on VGG19, tiny synthetic data, one-cycle schedule,
augmentation on), parameters, batch-norm statistics and optimizer state alike."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import REPO, subprocess_env, tiny_overrides

NUM_STEPS = 8


def _command(workdir, root, *extra) -> list[str]:
    overrides = tiny_overrides(root, **{"train.num_steps": NUM_STEPS, "train.checkpoint_every_steps": 2,
                                        "train.log_every_steps": 2, "data.prefetch": 2})
    config = str(REPO / "configs" / "synth_anchor_tiny.py")
    return [sys.executable, "-m", "nerfrpn_jax.cli", "train", "--config", config, "--workdir", str(workdir),
            "--no-progress", *overrides, *extra]


def _finished_steps(workdir) -> list[int]:
    d = workdir / "checkpoints" / "latest"
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []


def _load_state(workdir, step: int) -> dict:
    import jax
    import orbax.checkpoint as ocp

    restored = ocp.PyTreeCheckpointer().restore(workdir / "checkpoints" / "latest" / str(step) / "state")
    leaves = jax.tree_util.tree_flatten_with_path(restored)[0]
    return {jax.tree_util.keystr(k): np.asarray(v) for k, v in leaves}


def test_sigkill_then_resume_matches_an_uninterrupted_run(synth_root, tmp_path, compile_cache):
    env = subprocess_env(cache_dir=compile_cache)
    full_dir, killed_dir = tmp_path / "full", tmp_path / "killed"
    full = subprocess.Popen(_command(full_dir, synth_root), env=env, cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    victim = subprocess.Popen(_command(killed_dir, synth_root), env=env, cwd=REPO, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 400
    while not _finished_steps(killed_dir) and victim.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert victim.poll() is None, "the run ended before it could be killed"
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait()
    kept = _finished_steps(killed_dir)
    assert kept and max(kept) < NUM_STEPS, kept

    resumed = subprocess.run(_command(killed_dir, synth_root, "--resume"), env=env, cwd=REPO,
                             capture_output=True, text=True, timeout=400)
    assert resumed.returncode == 0, resumed.stdout[-2000:] + resumed.stderr[-3000:]
    assert f"resumed from step {max(kept)}" in resumed.stderr
    out, _ = full.communicate(timeout=400)
    assert full.returncode == 0, out[-3000:]

    assert _finished_steps(full_dir)[-1] == _finished_steps(killed_dir)[-1] == NUM_STEPS
    a, b = _load_state(full_dir, NUM_STEPS), _load_state(killed_dir, NUM_STEPS)
    assert sorted(a) == sorted(b)
    assert any("batch_stats" in k for k in a) and any("mu" in k for k in a)  # BN statistics, Adam moments
    for key in a:
        np.testing.assert_allclose(a[key], b[key], rtol=1e-6, atol=1e-8, err_msg=key)
    early = _load_state(full_dir, _finished_steps(full_dir)[0])
    changed = [k for k in a if "params" in k and not np.array_equal(a[k], early[k])]
    assert changed, "the parameters did not move after the first checkpoint"
    assert not any(p.name.endswith("tmp") for p in (killed_dir / "checkpoints" / "latest").iterdir())


@pytest.mark.parametrize("extra, code, message", [
    ([], 1, "features file not found"),  # a split file without the scenes
    (["--config.train.batch_size=3"], 2, "fewer than the global batch size"),
])
def test_cli_reports_setup_errors(tmp_path, extra, code, message, synth_root):
    root = tmp_path / "empty" if code == 1 else synth_root
    (tmp_path / "empty").mkdir()
    if code == 1:
        from nerfrpn_jax.data.layout import save_split

        save_split(root / "x_split.npz", ["a", "b"], [], [])
    cmd = _command(tmp_path / "run", root, *extra)
    result = subprocess.run(cmd, env=subprocess_env(), cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == code, result.stderr[-2000:]
    assert message in result.stderr
