"""Ctrl-C through the real entry point: exit 130 with one line, and outputs old or new, never mixed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _start(args: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # these cases interrupt a real compile (tests/conftest.py)
    return subprocess.Popen([sys.executable, "-m", "nerfrpn_jax.cli", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _interrupt_when(proc: subprocess.Popen, ready, timeout: float = 120.0) -> tuple[int, str]:
    """Sends SIGINT once ``ready()`` holds (polled), returns (exit status, stderr)."""
    deadline = time.monotonic() + timeout
    while not ready() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the command ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err


def _siblings(path: Path) -> list[str]:
    return sorted(p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}."))


def test_interrupt_while_writing_keeps_the_old_output_whole(tmp_path):
    out = tmp_path / "synth"
    first = subprocess.run([sys.executable, "-m", "nerfrpn_jax.cli", "data", "synth", "--out", str(out),
                            "--num-scenes", "1", "--max-res", "16", "--quiet"], cwd=REPO, capture_output=True,
                           text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    before = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    proc = _start(["data", "synth", "--out", str(out), "--overwrite", "--num-scenes", "200", "--max-res", "32",
                   "--quiet"])

    def writing():  # the staging sibling holds a scene already
        return any((tmp_path / s / "features").is_dir() and any((tmp_path / s / "features").iterdir())
                   for s in _siblings(out))

    code, err = _interrupt_when(proc, writing)
    assert code == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "nerfrpn data synth: interrupted"
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == before
    assert _siblings(out) == []


def test_interrupt_during_compilation_exits_cleanly(tmp_path):
    alpha = np.zeros((32, 32, 16), np.float32)
    alpha[:, :, :2] = 1.0
    alpha[8:14, 8:14, 2:8] = 1.0
    grid = np.concatenate([np.full(alpha.shape + (3,), 0.5, np.float32), alpha[..., None]], -1)
    features = tmp_path / "room.npz"
    np.savez(features, rgbsigma=grid, bbox_min=np.zeros(3), bbox_max=np.array([3.2, 3.2, 1.6]),
             density_mode=np.array("alpha"))
    out = tmp_path / "det"
    proc = _start(["detect", "--features", str(features), "--out", str(out), "--quiet"])
    started = time.monotonic()
    # The shipped model's first forward pass compiles for several seconds on this CPU.
    code, err = _interrupt_when(proc, lambda: time.monotonic() - started > 5.0)
    assert code == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "nerfrpn detect: interrupted"
    assert not out.exists() and _siblings(out) == []


SWALLOWED = """
import gc, time
from nerfrpn_jax import cli

def callback(phase, info):  # what XLA's gc callback does when SIGINT lands inside it
    gc.callbacks.remove(callback)
    raise KeyboardInterrupt

try:
    with cli._interruptible(["nerfrpn test"]):
        gc.callbacks.append(callback)
        gc.collect()
        time.sleep(3)
    print("not interrupted")
except KeyboardInterrupt:
    cli._exit_interrupted("nerfrpn test")
"""


def test_interrupt_swallowed_by_a_gc_callback_is_delivered_again():
    """Deterministic form of the compile case: a KeyboardInterrupt inside a gc callback is
    "Exception ignored" by Python; the CLI delivers it again and exits 130 with one line."""
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, "-c", SWALLOWED], env=env, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 130, (proc.returncode, proc.stdout, proc.stderr)
    assert "not interrupted" not in proc.stdout
    assert "Traceback" not in proc.stderr and "Exception ignored" not in proc.stderr, proc.stderr
    assert proc.stderr.strip().splitlines() == ["nerfrpn test: interrupted"], proc.stderr
