"""`nerf fit-many` and `data build`: many toy scenes fitted in one vmapped step over 2 forced host
devices; a diverging scene is retried, then skipped, without touching its neighbours; an
interrupted run resumes from its group checkpoint; a finished one does nothing. `data build` over
2 processes on 127.0.0.1: every room fitted exactly once, by its process, the dataset in the
released layout, a stopped or broken build resumed without redoing finished stages.

The fits run in subprocesses started together (XLA flags must be set before jax starts): one
with 2 forced host devices (fit_many_worker.py devices), and two joined by jax.distributed
(fit_many_worker.py build).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.nerf.conftest import make_toy_scene

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
GOOD = ["b_s0", "c_s0copy", "d_s1"]


def _env(devices=None, cache=None) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", TF_CPP_MIN_LOG_LEVEL="2")
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(REPO), env.get("PYTHONPATH", "")])
    flags = ["--xla_backend_optimization_level=0"]  # faster compiles, same semantics
    if devices:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    env["XLA_FLAGS"] = " ".join(flags)
    if cache:
        env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _reference_root(root: Path, names) -> Path:
    """A dataset in the released layout with one labelled box per scene and a split file."""
    from nerfrpn_jax.data import layout

    from tests.nerf.conftest import BBOX_MAX, BBOX_MIN

    for name in names:
        box = np.array([[4.0, 4.0, 2.0, 2.0, 3.0, 2.0, 0.3]], np.float32)
        layout.save_scene(root, name, np.zeros((8, 8, 4, 4), np.float32), BBOX_MIN, BBOX_MAX, box,
                          density="alpha", categories=["chair"])
    layout.save_split(root / "toy_split.npz", ["a_bad", "b_s0", "c_s0copy"], ["d_s1"], [])
    return root


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("fit_many")
    data = base / "data"
    for name, seed in (("a_bad", 2), ("b_s0", 0), ("d_s1", 1)):
        make_toy_scene(str(data / name), n_views=6, size=12, seed=seed)
    shutil.copytree(data / "b_s0", data / "c_s0copy")
    ref = _reference_root(base / "ref", ["a_bad", *GOOD])
    worker = [sys.executable, str(HERE / "fit_many_worker.py")]
    port = _free_port()
    commands = [(worker + ["devices", "--data", str(data), "--out", str(base / "devices"), "--ref", str(ref)],
                 _env(devices=2))]
    commands += [(worker + ["build", "--out", str(base / "build" / "root"), "--process-id", str(i),
                            "--num-processes", "2", "--port", str(port)], _env(cache=base / "cache"))
                 for i in range(2)]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for cmd, env in commands]
    logs = [p.communicate(timeout=600)[0] for p in procs]
    for p, log in zip(procs, logs):
        assert p.returncode == 0, log[-3000:]
    with open(base / "devices" / "result.json") as f:
        result = json.load(f)
    build = []
    for i in range(2):
        with open(base / "build" / f"result_{i}.json") as f:
            build.append(json.load(f))
    return {"base": base, "devices": result, "build": build, "logs": logs}


def test_two_devices_fit_every_good_scene_and_skip_the_diverging_one(runs):
    second = runs["devices"]["second"]
    by_name = {s["name"]: s for s in second["scenes"]}
    assert sorted(by_name) == ["a_bad", *GOOD] and second["status_counts"] == {"done": 3, "diverged": 1}
    assert by_name["a_bad"]["status"] == "diverged" and by_name["a_bad"]["attempts"] == 2
    for name in GOOD:
        assert by_name[name]["status"] == "done" and by_name[name]["psnr_test"] > 8.0, by_name[name]
    runs_dir = runs["base"] / "devices" / "runs"
    devices = set()
    for name in GOOD:
        with open(runs_dir / name / "metrics.json") as f:
            many = json.load(f)["fit_many"]
        devices.add(many["device"])
    assert len(devices) == 2  # the resumed group of 3 (+ 1 filler) spans both devices
    # b_s0 and c_s0copy (the same data and seed) shared their first group with the NaN scene,
    # b_s0 on its device: the same result shows that nothing leaked between vmapped scenes.
    assert runs["devices"]["params_norm"] > 0.01
    assert runs["devices"]["same_params_max_diff"] < 1e-5


def test_interrupted_group_resumes_from_its_checkpoint_and_a_rerun_does_nothing(runs):
    result = runs["devices"]
    assert sorted(result["saved"]) == GOOD and result["partial"] == GOOD  # interrupted at step 6
    runs_dir = runs["base"] / "devices" / "runs"
    for name in GOOD:
        with open(runs_dir / name / "metrics.json") as f:
            assert json.load(f)["fit_many"]["resumed_from_step"] == 6
        listing = sorted(os.listdir(runs_dir / name))
        assert listing == ["cameras.json", "checkpoints", "config.json", "metrics.json"]
    assert not os.listdir(runs_dir / ".partial")
    third = result["third"]
    assert third["fitted_here"] == [] and third["status_counts"] == result["second"]["status_counts"]


def test_sample_to_reuses_the_reference_grid_boxes_labels_and_split(runs):
    from nerfrpn_jax.data import layout

    sampled = runs["base"] / "devices" / "sampled"
    assert layout.list_scenes(sampled) == GOOD
    split = layout.load_split(sampled / "toy_split.npz")
    assert split == {"train": ["b_s0", "c_s0copy"], "val": ["d_s1"], "test": []}
    scene = layout.load_scene(sampled, "b_s0")
    ref = layout.load_scene(runs["base"] / "ref", "b_s0")
    assert scene.resolution == (8, 8, 4) and scene.frame == ref.frame
    np.testing.assert_array_equal(scene.boxes, ref.boxes)
    assert scene.categories == ["chair"] and scene.density_mode == "alpha"
    assert 0.0 < float(scene.alpha.max()) <= 1.0


def test_data_build_over_two_processes_fits_every_room_exactly_once(runs):
    root = runs["base"] / "build" / "root"
    names = runs["build"][0]["names"]
    with open(root / "runs" / "summary.json") as f:
        summary = json.load(f)
    assert summary["status_counts"] == {"done": 2} and summary["processes"] == 2
    owners = {}
    for name in names:
        with open(root / "runs" / name / "metrics.json") as f:
            owners[name] = json.load(f)["fit_many"]["process"]
    assert owners == {names[0]: 0, names[1]: 1}  # room i -> process i % 2
    fitted = [r["second"]["fit"]["fitted_here"] for r in runs["build"]]
    assert fitted == [[names[0]], [names[1]]]  # each room once, by its owner
    assert [b["second"]["process"] for b in runs["build"]] == [0, 1]
    # Process 1 saved run folders with orbax's index patched to 0 (`run_folder._as_process_zero`):
    # they restore (its samples, the nerf fit comparison), and the real index is back.
    assert [b["orbax_process_index"] for b in runs["build"]] == [0, 1]


def test_data_build_writes_the_released_layout_that_the_loaders_read(runs):
    from nerfrpn_jax.data import layout

    root = runs["base"] / "build" / "root"
    names = runs["build"][0]["names"]
    synth_split = layout.load_split(root / "synth" / "synth_split.npz")
    assert sorted(n for split in synth_split.values() for n in split) == names

    def both(rooms):
        return sorted(p + n for p in ("oracle_", "nerf_") for n in rooms)

    assert layout.load_split(root / "nerf" / "synth_split.npz") == synth_split
    merged_split = layout.load_split(root / "merged" / "merged_split.npz")
    for split in layout.SPLITS:  # each source keeps its split
        assert sorted(merged_split[split]) == both(synth_split[split])
    assert sorted(layout.list_scenes(root / "merged")) == both(names)
    for name in names:
        oracle = layout.load_scene(root / "synth", name)
        sampled = layout.load_scene(root / "merged", "nerf_" + name)
        assert sampled.frame == oracle.frame and sampled.resolution == oracle.resolution
        assert max(sampled.resolution) == 16 and sampled.density_mode == "alpha"
        np.testing.assert_array_equal(sampled.boxes, oracle.boxes)
        assert sampled.categories == oracle.categories and len(sampled.boxes) > 0
        assert 0.0 < float(sampled.alpha.max()) <= 1.0
        copied = layout.load_scene(root / "merged", "oracle_" + name)
        np.testing.assert_array_equal(copied.alpha, oracle.alpha)


def test_data_build_resumes_without_redoing_finished_stages(runs):
    first, second, third = (runs["build"][0][k] for k in ("first", "second", "third"))
    assert first["stages"] == {"synth": "done", "fit": "not run", "merge": "not run"}
    assert runs["build"][0]["listing_after_first"] == ["synth"]  # --stop-after synth
    assert second["stages"] == {"synth": "skipped", "fit": "done", "merge": "done"}
    # Third run, after merged/ and the second room's sample were deleted: only those are redone.
    for r in runs["build"]:
        assert r["third"]["stages"] == {"synth": "skipped", "fit": "skipped", "merge": "done"}
        assert r["third"]["fit"]["fitted_here"] == []
    assert third["merged"]["scenes"] == second["merged"]["scenes"]
    names = runs["build"][0]["names"]
    before, after = runs["build"][0]["before"], runs["build"][0]["after"]
    changed = sorted(p for p in before if before[p] != after[p])
    assert changed == ["merged/merged_split.npz", f"nerf/features/{names[1]}.npz"], changed
    assert f"runs/{names[0]}/metrics.json" in before and len(before) == 2 + 2 * len(names)


def test_fit_many_equals_single_nerf_fit_with_the_same_settings(runs):
    """Process 1's fit-many of its room against `fit.fit` of it: same init, keys and batches;
    only float rounding differs (the frame traced, not a constant)."""
    with open(runs["base"] / "build" / "single.json") as f:
        single = json.load(f)
    with open(runs["base"] / "build" / "root" / "runs" / single["name"] / "metrics.json") as f:
        many = json.load(f)
    assert many["psnr_test"] == pytest.approx(single["psnr_test"], abs=0.02)
    assert single["params_max"] > 0.01 and single["params_max_diff"] < 1e-3 * single["params_max"], single


def test_cli_data_build_stops_after_synth_and_refuses_a_root_made_with_other_options(tmp_path, capsys):
    from nerfrpn_jax.cli import main

    root = tmp_path / "root"
    args = ["data", "build", "--out", str(root), "--num-scenes", "1", "--max-res", "8", "--image-size", "8",
            "--views-general", "2", "--views-per-object", "0", "--stop-after", "synth", "--quiet"]
    assert main(args) == 0
    assert "stopped after synth" in capsys.readouterr().out
    assert sorted(os.listdir(root)) == ["synth"] and (root / "synth" / "nerf" / "synth_00000").is_dir()
    args[args.index("--num-scenes") + 1] = "2"
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "num_scenes" in err and "synth_meta.json" in err, err


def test_cli_data_build_names_the_rooms_that_never_fitted(tmp_path, capsys, monkeypatch):
    """A room that diverged on every attempt ends the build with exit status 3 and one line."""
    from nerfrpn_jax import files
    from nerfrpn_jax.cli import main
    from nerfrpn_jax.nerf import fit_many

    args = ["data", "build", "--out", str(tmp_path / "root"), "--num-scenes", "1", "--max-res", "8",
            "--image-size", "8", "--views-general", "2", "--views-per-object", "0", "--quiet"]
    assert main(args + ["--stop-after", "synth"]) == 0

    def every_attempt_diverges(data_dir, runs, config, **kwargs):
        files.write_json(os.path.join(runs, fit_many.SUMMARY_FILE), {
            "n_scenes": 1, "status_counts": {"diverged": 1},
            "scenes": [{"name": "synth_00000", "status": "diverged", "attempts": 2}]})
        return {"fitted_here": 0, "diverged_here": 1}

    monkeypatch.setattr(fit_many, "fit_many", every_attempt_diverges)
    capsys.readouterr()
    assert main(args) == 3
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "synth_00000" in err and ".failed" in err, err
    assert "Traceback" not in err


def test_cli_data_build_takes_the_multi_process_flags(tmp_path, capsys):
    from nerfrpn_jax.cli import main

    code = main(["data", "build", "--out", str(tmp_path / "root"), "--num-scenes", "1",
                 "--num-processes", "2"])
    assert code == 2 and "--coordinator-address" in capsys.readouterr().err
    assert not (tmp_path / "root").exists()


def test_cli_rejects_bbox_from_without_sample_to(tmp_path, capsys):
    from nerfrpn_jax.cli import main

    make_toy_scene(str(tmp_path / "data" / "s"), n_views=2, size=4)
    code = main(["nerf", "fit-many", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "runs"),
                 "--bbox-from", str(tmp_path)])
    assert code == 2 and "--bbox-from needs --sample-to" in capsys.readouterr().err
    code = main(["nerf", "fit-many", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "runs")])
    assert code == 2 and "folder not found" in capsys.readouterr().err
