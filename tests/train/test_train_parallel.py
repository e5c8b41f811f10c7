"""Data parallelism: 1 vs 2 local devices, and 2 processes on 127.0.0.1, give the same training.

All runs train the toy model (train_toy.py) for 3 steps on the same global batches of 2
augmented scenes, in subprocesses started together: one with 2 forced host devices
(XLA_FLAGS must be set before jax starts) training on 1 and then on 2 of them, and two
processes of 1 CPU device each joined through jax.distributed (gloo collectives).
"""

from __future__ import annotations

import socket
import subprocess
import sys

import numpy as np
import pytest

from conftest import HERE, subprocess_env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(synth_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("parallel")
    worker = [sys.executable, str(HERE / "train_worker.py")]
    port = _free_port()
    data = ["--root", str(synth_root)]
    commands = [(worker + ["devices", *data, "--out", str(out / "devices")], subprocess_env(devices=2))]
    commands += [(worker + ["process", *data, "--out", str(out / "processes"), "--process-id", str(i),
                            "--num-processes", "2", "--port", str(port)], subprocess_env()) for i in range(2)]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for cmd, env in commands]
    logs = [p.communicate(timeout=300)[0] for p in procs]
    for p, log in zip(procs, logs):
        assert p.returncode == 0, log[-3000:]
    load = lambda path: dict(np.load(path))  # noqa: E731
    return {
        "devices_1": load(out / "devices" / "devices_1.npz"),
        "devices_2": load(out / "devices" / "devices_2.npz"),
        "process_0": load(out / "processes" / "process_0.npz"),
        "process_1": load(out / "processes" / "process_1.npz"),
        "out": out,
    }


def _variables(run) -> dict:
    return {k: v for k, v in run.items() if k.startswith(("params/", "model_state/"))}


def _assert_close(a: dict, b: dict, **tol):
    assert sorted(a) == sorted(b) and any(k.startswith("model_state/") for k in a)
    for key in a:
        np.testing.assert_allclose(a[key], b[key], err_msg=key, **tol)


def test_two_devices_equal_one_device_on_the_same_global_batch(runs):
    one, two = runs["devices_1"], runs["devices_2"]
    assert int(one["step"]) == int(two["step"]) == 3
    _assert_close(_variables(one), _variables(two), rtol=1e-5, atol=1e-6)


def test_two_processes_agree_and_equal_one_device(runs):
    a, b = runs["process_0"], runs["process_1"]
    assert int(a["devices"]) == int(b["devices"]) == 2 and int(a["step"]) == int(b["step"]) == 3
    _assert_close(_variables(a), _variables(b), rtol=0, atol=0)  # identical replicas
    _assert_close(_variables(a), _variables(runs["devices_1"]), rtol=1e-5, atol=1e-6)
    assert (runs["out"] / "processes" / "run" / "checkpoints" / "latest" / "3").is_dir()


def test_training_moved_the_parameters(runs):
    """Guards the comparisons above against a run that never updated anything."""
    moved = [np.abs(v).max() for k, v in runs["devices_1"].items() if k.startswith("params/bn/bias")]
    assert moved and min(moved) > 1e-3  # BN biases start at 0
