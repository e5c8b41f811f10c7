"""Exact resume: a training process killed with SIGKILL mid-run and resumed ends where an
uninterrupted run ends -- parameters, batch-norm statistics and optimizer state alike (toy
model of train_toy.py through `nerfrpn_jax.train.loop.train`, one-cycle schedule,
augmentation on, prefetching loader, checkpoints every 2 steps)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np

from conftest import HERE, subprocess_env

NUM_STEPS = 10


def _command(workdir, root, *extra) -> list[str]:
    return [sys.executable, str(HERE / "train_worker.py"), "train", "--root", str(root),
            "--out", str(workdir), "--steps", str(NUM_STEPS), *extra]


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
    full = subprocess.Popen(_command(full_dir, synth_root), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    victim = subprocess.Popen(_command(killed_dir, synth_root), env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 900
    while not _finished_steps(killed_dir) and victim.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert victim.poll() is None, "the run ended before it could be killed"
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait()
    kept = _finished_steps(killed_dir)
    assert kept and max(kept) < NUM_STEPS, kept

    resumed = subprocess.run(_command(killed_dir, synth_root, "--resume"), env=env, capture_output=True,
                             text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stdout[-2000:] + resumed.stderr[-3000:]
    assert f"resumed from step {max(kept)}" in (killed_dir / "train.log").read_text()
    out, _ = full.communicate(timeout=900)
    assert full.returncode == 0, out[-3000:]

    a, b = np.load(full_dir / "final.npz"), np.load(killed_dir / "final.npz")
    assert int(a["step"]) == int(b["step"]) == NUM_STEPS and sorted(a.files) == sorted(b.files)
    assert any(k.startswith("model_state/") for k in a.files)  # batch-norm statistics
    for key in a.files:
        np.testing.assert_allclose(a[key], b[key], rtol=1e-6, atol=1e-9, err_msg=key)
    opt_a, opt_b = _load_state(full_dir, NUM_STEPS), _load_state(killed_dir, NUM_STEPS)
    moments = [k for k in opt_a if "opt_state" in k and "'mu'" in k]
    assert moments and sorted(opt_a) == sorted(opt_b)
    for key in opt_a:
        np.testing.assert_allclose(opt_a[key], opt_b[key], rtol=1e-6, atol=1e-9, err_msg=key)
    first = _load_state(full_dir, _finished_steps(full_dir)[0])
    assert any(not np.array_equal(opt_a[k], first[k]) for k in opt_a if "params" in k)
    assert not any("tmp" in p.name for p in (killed_dir / "checkpoints" / "latest").iterdir())
