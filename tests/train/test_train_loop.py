"""The loop with the toy model: logging, evaluation, best / latest checkpoints, resume, NaN stop."""

from __future__ import annotations

import json
import logging
import struct

import numpy as np
import pytest

from conftest import tiny_config
from nerfrpn_jax.train import input_pipeline as ip
from nerfrpn_jax.train.checkpoint import META_ITEM, RunCheckpoints, find_checkpoint, read_state
from nerfrpn_jax.train.loop import NonFiniteLossError, TrainSetupError, train
from train_toy import toy_trainable


def read_scalars(logdir) -> dict[str, list[tuple[int, float]]]:
    """All scalar summaries of the TFRecord event files under ``logdir``: tag -> [(step, value)]."""
    from tensorboardX.proto import event_pb2

    out: dict[str, list] = {}
    for path in sorted(logdir.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        pos = 0
        while pos < len(data):
            (length,) = struct.unpack("<Q", data[pos:pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12:pos + 12 + length])
            pos += 12 + length + 4
            for value in event.summary.value:
                out.setdefault(value.tag, []).append((event.step, value.simple_value))
    return out


def _config(root, **extra):
    base = {"train.num_steps": 3, "eval.every_epochs": 1, "eval.at_end": True, "train.keep_checkpoints": 5,
            "optim.schedule": "constant", "optim.lr": 0.05}
    return tiny_config(root, **(base | extra))


@pytest.fixture(scope="module")
def toy_run(synth_root, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("toy_run")
    return train(_config(synth_root), workdir, model=toy_trainable(), progress=False)


def test_run_writes_config_events_and_checkpoints(toy_run):
    workdir = toy_run.workdir
    assert toy_run.step == 3 and int(toy_run.state.step) == 3
    assert json.loads((workdir / "config.json").read_text())["train"]["num_steps"] == 3
    assert "step 3" in (workdir / "train.log").read_text()
    scalars = read_scalars(workdir / "tensorboard")
    assert [s for s, _ in scalars["train/loss"]] == [1, 2, 3]
    tags = {"train/lr", "train/grad_norm", "train/mse", "train/steps_per_sec", "eval/recall_50", "eval/ap_25"}
    assert tags <= set(scalars)
    assert [s for s, _ in scalars["eval/recall_50"]] == [1, 2, 3]  # 1 step per epoch, eval every epoch
    checkpoints = RunCheckpoints(workdir)
    try:
        assert checkpoints.latest.all_steps() == [1, 2, 3] and checkpoints.best_step() is not None
    finally:
        checkpoints.close()


def test_best_checkpoint_tracks_recall_50(toy_run):
    recalls = [(step, m["recall_50"]) for step, m in toy_run.evaluations]
    assert [s for s, _ in recalls] == [1, 2, 3]
    best_step = max(recalls, key=lambda sr: (sr[1], -sr[0]))[0]  # first of the highest
    # a workdir is read through its best checkpoint, as inference and warm starts read it
    _, step_dir, kind = find_checkpoint(toy_run.workdir)
    assert kind == "best" and int(step_dir.name) == best_step == int(read_state(step_dir)["step"])
    meta = json.loads((step_dir / META_ITEM / "metadata").read_text())  # orbax JsonSave's file
    assert meta["best_step"] == best_step
    assert meta["metrics"]["recall_50"] == pytest.approx(dict(recalls)[best_step])
    checkpoints = RunCheckpoints(toy_run.workdir)
    try:
        assert checkpoints.best_step() == best_step
        latest, _ = checkpoints.restore_latest(toy_run.state)
        np.testing.assert_array_equal(latest.params["out"]["kernel"], toy_run.state.params["out"]["kernel"])
    finally:
        checkpoints.close()


def test_existing_run_needs_resume_and_resume_continues(toy_run, synth_root):
    with pytest.raises(TrainSetupError, match="pass --resume"):
        train(_config(synth_root), toy_run.workdir, model=toy_trainable(), progress=False)
    resumed = train(_config(synth_root, **{"train.num_steps": 4, "eval.every_epochs": 0}), toy_run.workdir,
                    resume=True, model=toy_trainable(), progress=False)
    assert resumed.step == 4 and [s for s, _ in resumed.evaluations] == [4]
    moved = np.abs(resumed.state.params["out"]["kernel"] - toy_run.state.params["out"]["kernel"]).max()
    assert 0 < moved < 1


class PoisonedSource(ip.SceneSource):
    """Returns a NaN voxel in one scene from the ``after``-th load on."""

    def __init__(self, root, poisoned: str, after: int):
        super().__init__(root)
        self.poisoned, self.after, self.loads = poisoned, after, 0

    def load(self, name):
        grid, boxes = super().load(name)
        self.loads += 1
        if name == self.poisoned and self.loads > self.after:
            grid = grid.copy()
            grid[1, 1, 1, 0] = np.nan
        return grid, boxes


def test_nonfinite_steps_are_logged_and_stop_the_run(synth_root, tmp_path, caplog):
    names = ip.load_split_names(synth_root, "", "train")
    source = PoisonedSource(synth_root, names[1], after=5)  # load 0 is the init example; 2 per step
    config = _config(synth_root, **{"train.num_steps": 8, "train.max_consecutive_nonfinite": 3,
                                    "eval.every_epochs": 0, "eval.at_end": False})
    with caplog.at_level(logging.WARNING, logger="nerfrpn_jax.train"):
        with pytest.raises(NonFiniteLossError, match="3 consecutive non-finite") as info:
            train(config, tmp_path, source=source, model=toy_trainable(), progress=False)
    assert "last good checkpoint is step 2" in str(info.value) and names[1] in str(info.value)
    warnings = [r.getMessage() for r in caplog.records if "non-finite loss" in r.getMessage()]
    assert len(warnings) == 3 and all(f"non-finite input grid: {names[1]}" in w for w in warnings)
    assert "step 2:" in warnings[0] and "update skipped (1 consecutive, limit 3)" in warnings[0]
    checkpoints = RunCheckpoints(tmp_path)
    try:
        assert checkpoints.latest_step() == 2  # nothing written during the non-finite steps
    finally:
        checkpoints.close()
