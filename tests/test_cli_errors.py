"""Bad input through the real `nerfrpn` entry point: one line naming what is wrong, never a traceback.

Each case runs ``nerfrpn ARGS`` on tiny files made once per session (`bad`), and asserts the exit
status, that the output has no "Traceback", and that the message names the file, key or option
at fault (every fragment of ``expect``). Placeholders in ARGS and ``expect`` are keys of `bad`
(``{npz_truncated}``, ``{root}``, ...). The cases share one subprocess (tests/cli_batch.py: the
CLI's `main`, output captured, one interpreter start); a few also run as
``python -m nerfrpn_jax.cli ARGS`` processes of their own, for the real exit status and stderr.
The Makefile's ``--dist loadfile`` keeps a test file on one worker, so the batch runs once.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class Case:
    id: str
    args: str
    expect: tuple[str, ...]
    status: int = 2
    stream: str = "err"  # where the message is: "err" or "out"


def _write_features(path: Path, alpha: np.ndarray, **extra) -> None:
    rgb = np.full(alpha.shape + (3,), 0.5, np.float32)
    np.savez(path, rgbsigma=np.concatenate([rgb, alpha[..., None]], -1).astype(np.float32),
             bbox_min=np.zeros(3), bbox_max=np.asarray(alpha.shape, np.float64) * 0.1, **extra)


def _room_alpha(shape=(32, 32, 16)) -> np.ndarray:
    alpha = np.zeros(shape, np.float32)
    alpha[:, :, :2] = 1.0
    alpha[8:14, 8:14, 2:8] = 1.0
    alpha[20:26, 18:28, 2:6] = 1.0
    return alpha


def _nerf_scene(folder: Path, frames: list[dict] | None = None, drop: tuple[str, ...] = (), size: int = 8,
                images: bool = True) -> Path:
    """A tiny transforms.json capture (black images) with optional damage."""
    from PIL import Image

    (folder / "images").mkdir(parents=True, exist_ok=True)
    if frames is None:
        frames = []
        for i in range(3):
            c2w = np.eye(4)
            c2w[:3, 3] = [0.0, -2.0 + 0.1 * i, 0.5]
            frames.append({"file_path": f"images/{i:03d}.png", "transform_matrix": c2w.tolist()})
    if images:
        for f in frames:
            target = folder / f["file_path"]
            if not target.suffix:
                target = target.with_suffix(".png")
            Image.fromarray(np.zeros((size, size, 3), np.uint8)).save(target)
    meta = {"camera_angle_x": 0.9, "w": size, "h": size, "bbox_min": [-1, -1, 0], "bbox_max": [1, 1, 1],
            "frames": frames}
    for key in drop:
        meta.pop(key)
    (folder / "transforms.json").write_text(json.dumps(meta))
    return folder


@pytest.fixture(scope="session")
def bad(tmp_path_factory) -> dict[str, str]:
    """Tiny good and bad inputs; returns placeholder -> path."""
    from nerfrpn_jax.data.layout import save_scene, save_split

    d = tmp_path_factory.mktemp("bad_inputs")
    p: dict[str, Path] = {"tmp": d}
    # A good dataset of two scenes (alpha recorded) and its split.
    root = d / "root"
    boxes = np.array([[11, 11, 5, 6, 6, 6, 0.0], [23, 23, 4, 6, 10, 4, 0.3]], np.float32)
    alpha = _room_alpha()
    grid = np.concatenate([np.full(alpha.shape + (3,), 0.5, np.float32), alpha[..., None]], -1)
    for name in ("a", "b"):
        save_scene(root, name, grid, np.zeros(3), np.array([3.2, 3.2, 1.6]), boxes, density="alpha")
    p["root"] = root
    p["split"] = save_split(root / "split.npz", ["a"], [], ["b"])
    p["features"] = root / "features" / "a.npz"
    p["empty_split"] = save_split(d / "empty_split.npz", [], [], [])
    # The same scenes with no recorded density mode (as the released data), values alpha-like.
    nomode = d / "root_nomode"
    for sub in ("features", "obb"):
        (nomode / sub).mkdir(parents=True)
    _write_features(nomode / "features" / "a.npz", alpha)
    np.save(nomode / "obb" / "a.npy", boxes)
    p["root_nomode"] = nomode
    p["split_nomode"] = save_split(nomode / "split.npz", [], [], ["a"])
    # Features files: truncated, garbage, wrong kinds, no mode + alpha values, tiny grid, NaN.
    good = p["features"].read_bytes()
    (d / "truncated.npz").write_bytes(good[: len(good) // 2])
    p["npz_truncated"] = d / "truncated.npz"
    (d / "garbage.npz").write_bytes(os.urandom(2048))
    p["npz_garbage"] = d / "garbage.npz"
    (d / "empty.npz").write_bytes(b"")
    p["npz_empty"] = d / "empty.npz"
    np.save(d / "array.npy", alpha)
    p["npy"] = d / "array.npy"
    from PIL import Image

    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(d / "image.png")
    p["png"] = d / "image.png"
    np.savez(d / "nokeys.npz", something=np.zeros(3))
    p["npz_nokeys"] = d / "nokeys.npz"
    _write_features(d / "alpha_no_mode.npz", alpha)
    p["alpha_no_mode"] = d / "alpha_no_mode.npz"
    nan = alpha.copy()
    nan[0, 0, 0] = np.nan
    _write_features(d / "nan.npz", nan, density_mode=np.array("alpha"))
    p["npz_nan"] = d / "nan.npz"
    np.savez(d / "objects.npz", train_scenes=np.array(["a", None], dtype=object), val_scenes=[], test_scenes=[])
    p["split_objects"] = d / "objects.npz"
    (d / "split_truncated.npz").write_bytes(p["split"].read_bytes()[:40])
    p["split_truncated"] = d / "split_truncated.npz"
    # Snapshots that are not snapshots.
    (d / "random.ingp").write_bytes(os.urandom(4096))
    p["ngp_random"] = d / "random.ingp"
    (d / "empty.msgpack").write_bytes(b"")
    p["ngp_empty"] = d / "empty.msgpack"
    (d / "gzip_garbage.ingp").write_bytes(gzip.compress(os.urandom(1024)))
    p["ngp_gzip_garbage"] = d / "gzip_garbage.ingp"
    # Places that cannot be written.
    (d / "a_file").write_text("not a folder")
    p["under_file"] = d / "a_file" / "out"
    p["a_file"] = d / "a_file"
    used = d / "used_out"
    used.mkdir()
    (used / "old.txt").write_text("another run")
    p["used_out"] = used
    # Config files.
    (d / "syntax.py").write_text("def get_config(:\n")
    p["config_syntax"] = d / "syntax.py"
    (d / "no_get_config.py").write_text("x = 1\n")
    p["config_no_get"] = d / "no_get_config.py"
    # Captures (transforms.json folders).
    p["nerf_none"] = d / "nerf_none"
    p["nerf_none"].mkdir()
    p["nerf_badjson"] = d / "nerf_badjson"
    p["nerf_badjson"].mkdir()
    (p["nerf_badjson"] / "transforms.json").write_text("{frames: [}")
    p["nerf_noimage"] = _nerf_scene(d / "nerf_noimage", images=False)
    corrupt = _nerf_scene(d / "nerf_corruptimage")
    (corrupt / "images" / "001.png").write_bytes(b"\x89PNG garbage")
    p["nerf_corruptimage"] = corrupt
    nan_pose = [{"file_path": "images/000.png", "transform_matrix": [[float("nan")] * 4] * 4}]
    p["nerf_nanpose"] = _nerf_scene(d / "nerf_nanpose", frames=nan_pose)
    p["nerf_noframes"] = _nerf_scene(d / "nerf_noframes", frames=[])
    p["nerf_nofocal"] = _nerf_scene(d / "nerf_nofocal", drop=("camera_angle_x",))
    mixed = _nerf_scene(d / "nerf_mixed")
    Image.fromarray(np.zeros((12, 10, 3), np.uint8)).save(mixed / "images" / "002.png")
    p["nerf_mixed"] = mixed
    p["not_a_run"] = d / "nerf_none"
    return {k: str(v) for k, v in p.items()}


def run_cli(args: list[str], timeout: float = 240) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("NERFRPN_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "nerfrpn_jax.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=REPO)


CASES = [
    # data validate
    Case("validate-truncated-split", "data validate --data-root {root} --split-file {split_truncated} --quiet",
         ("{split_truncated}", "not a readable .npz")),
    Case("validate-object-split", "data validate --data-root {root} --split-file {split_objects} --quiet",
         ("{split_objects}", "object")),
    Case("validate-png-split", "data validate --data-root {root} --split-file {png} --quiet",
         ("{png}", "PNG image")),
    Case("validate-missing-root", "data validate --data-root {tmp}/nope --split-file {split} --quiet",
         ("nope",)),
    Case("validate-empty-split", "data validate --data-root {root} --split-file {empty_split} --quiet",
         ("{empty_split}", "no scenes"), status=1),
    Case("validate-json-empty-split", "data validate --data-root {root} --split-file {empty_split} --quiet --json",
         ("lists no scenes",), status=1, stream="out"),
    Case("validate-unknown-density", "data validate --data-root {root} --split-file {split} --density exp",
         ("--density", "invalid choice")),
    # data synth / merge
    Case("synth-zero-scenes", "data synth --out {tmp}/s0 --num-scenes 0", ("--num-scenes", ">= 1")),
    Case("synth-negative-seed", "data synth --out {tmp}/s1 --num-scenes 1 --seed -1", ("--seed",)),
    Case("synth-bad-fov", "data synth --out {tmp}/s2 --num-scenes 1 --fov 300", ("--fov", "[1, 179]")),
    Case("synth-bad-corruption", "data synth --out {tmp}/s3 --num-scenes 1 --corrupt fog=2", ("fog",)),
    Case("synth-bad-room-yaw", "data synth --out {tmp}/s4 --num-scenes 1 --room-yaw sideways",
         ("room yaw", "'sideways'")),
    Case("build-bad-room-yaw", "data build --out {tmp}/b0 --num-scenes 1 --room-yaw nan", ("room yaw", "'nan'")),
    Case("synth-used-out", "data synth --out {used_out} --num-scenes 1 --quiet", ("{used_out}", "--overwrite")),
    Case("synth-under-file", "data synth --out {under_file} --num-scenes 1 --quiet", ("{a_file}", "is a file")),
    Case("merge-used-out", "data merge --out {used_out} --source {root}", ("{used_out}", "not empty")),
    Case("merge-bad-source-key", "data merge --out {tmp}/m1 --source {root},colour=red", ("colour",)),
    Case("merge-missing-source", "data merge --out {tmp}/m2 --source {tmp}/nope", ("nope",)),
    # detect: inputs
    Case("detect-truncated-features", "detect --features {npz_truncated} --out {tmp}/d1 --method threshold",
         ("{npz_truncated}", "not a readable .npz")),
    Case("detect-garbage-features", "detect --features {npz_garbage} --out {tmp}/d2 --method threshold",
         ("{npz_garbage}", "expected a .npz archive")),
    Case("detect-npy-features", "detect --features {npy} --out {tmp}/d3 --method threshold",
         ("{npy}", "is a .npy array")),
    Case("detect-png-features", "detect --features {png} --out {tmp}/d4 --method threshold",
         ("{png}", "is a PNG image")),
    Case("detect-empty-features", "detect --features {npz_empty} --out {tmp}/d5 --method threshold",
         ("{npz_empty}", "empty file")),
    Case("detect-nokeys-features", "detect --features {npz_nokeys} --out {tmp}/d6 --method threshold",
         ("{npz_nokeys}", "rgbsigma")),
    Case("detect-nan-features", "detect --features {npz_nan} --out {tmp}/d7 --method threshold",
         ("{npz_nan}", "non-finite")),
    Case("detect-missing-features", "detect --features {tmp}/nope.npz --out {tmp}/d8 --method threshold",
         ("nope.npz",)),
    Case("detect-alpha-read-as-ngp-exp",
         "detect --features {alpha_no_mode} --density ngp_exp --out {tmp}/d9 --method threshold",
         ("{alpha_no_mode}", "pass --density alpha")),
    Case("detect-no-density-mode", "detect --features {alpha_no_mode} --out {tmp}/d10 --method threshold",
         ("{alpha_no_mode}", "density convention is required")),
    Case("detect-unknown-density", "detect --features {features} --density exp --out {tmp}/d11",
         ("--density", "invalid choice")),
    Case("detect-density-for-nerf-run", "detect --nerf-run {not_a_run} --density alpha --out {tmp}/d12",
         ("--density applies to --features only",)),
    Case("detect-missing-run", "detect --nerf-run {tmp}/nope --out {tmp}/d13 --method threshold", ("nope",)),
    Case("detect-missing-ngp", "detect --ngp {tmp}/nope.ingp --out {tmp}/d14 --method threshold",
         ("nope.ingp",)),
    # detect: options and outputs
    Case("detect-negative-top-k", "detect --features {features} --out {tmp}/d20 --top-k -1", ("--top-k", ">= 0")),
    Case("detect-negative-export-top-k", "detect --features {features} --out {tmp}/d21 --export-top-k -5",
         ("--export-top-k",)),
    Case("detect-zero-max-res", "detect --nerf-run {not_a_run} --out {tmp}/d22 --max-res 0", ("--max-res",)),
    Case("detect-bad-input-scale", "detect --features {features} --out {tmp}/d23 --input-scale 0",
         ("--input-scale",)),
    Case("detect-bad-alpha-threshold", "detect --features {features} --out {tmp}/d24 --alpha-threshold 2",
         ("--alpha-threshold", "[0, 1]")),
    Case("detect-text-top-k", "detect --features {features} --out {tmp}/d25 --top-k many",
         ("--top-k", "'many'")),
    Case("detect-used-out", "detect --features {features} --out {used_out} --method threshold",
         ("{used_out}", "--overwrite")),
    Case("detect-out-under-file", "detect --features {features} --out {under_file} --method threshold",
         ("{a_file}", "is a file")),
    Case("detect-out-is-file", "detect --features {features} --out {a_file} --method threshold",
         ("{a_file}", "is a file")),
    Case("detect-not-a-checkpoint", "detect --features {features} --out {tmp}/d26 --checkpoint {root}",
         ("{root}", "checkpoint")),
    # eval
    Case("eval-negative-max-scenes", "eval --data-root {root} --split-file {split} --json {tmp}/e.json "
         "--max-scenes -1", ("--max-scenes", ">= 1")),
    Case("eval-zero-max-scenes", "eval --data-root {root} --split-file {split} --json {tmp}/e.json "
         "--max-scenes 0", ("--max-scenes", ">= 1")),
    Case("eval-json-under-file", "eval --data-root {root} --split-file {split} --json {under_file}.json "
         "--method threshold", ("{a_file}", "is a file")),
    Case("eval-json-suffix", "eval --data-root {root} --split-file {split} --json {tmp}/metrics.txt "
         "--method threshold", ("--json", ".json")),
    Case("eval-truncated-split", "eval --data-root {root} --split-file {split_truncated} --json {tmp}/e.json "
         "--method threshold", ("{split_truncated}", "not a readable .npz")),
    Case("eval-unknown-split", "eval --data-root {root} --split-file {split} --split dev --json {tmp}/e.json",
         ("--split", "invalid choice")),
    Case("eval-alpha-read-as-ngp-exp", "eval --data-root {root_nomode} --split-file {split_nomode} "
         "--density ngp_exp --json {tmp}/e.json --method threshold", ("a.npz", "pass --density alpha")),
    Case("eval-missing-root", "eval --data-root {tmp}/nope --split-file {split} --json {tmp}/e.json "
         "--method threshold", ("nope",)),
    # train
    Case("train-config-syntax-error", "train --config {config_syntax} --workdir {tmp}/t1",
         ("{config_syntax}", "syntax error at line 1")),
    Case("train-config-without-get-config", "train --config {config_no_get} --workdir {tmp}/t2",
         ("{config_no_get}", "get_config")),
    Case("train-missing-config", "train --config {tmp}/none.py --workdir {tmp}/t3", ("none.py", "not found")),
    Case("train-preset-on-config-without-presets",
         "train --config configs/synth_fcos_tiny.py:hypersim --workdir {tmp}/t4", ("takes no preset",)),
    Case("train-unknown-preset", "train --config configs/fcos_vgg19.py:nope --workdir {tmp}/t5", ("'nope'",)),
    Case("train-unknown-override", "train --config configs/synth_fcos_tiny.py --workdir {tmp}/t6 "
         "--config.optim.learning_rat=1", ("learning_rat",)),
    Case("train-no-workdir", "train --config configs/synth_fcos_tiny.py", ("--workdir",)),
    Case("train-workdir-under-file", "train --config configs/synth_fcos_tiny.py --workdir {under_file} "
         "--config.data.root={root}", ("{a_file}", "is a file")),
    Case("train-no-data-root", "train --config configs/synth_fcos_tiny.py --workdir {tmp}/t7",
         ("--config.data.root",)),
    Case("train-missing-data-root", "train --config configs/synth_fcos_tiny.py --workdir {tmp}/t8 "
         "--config.data.root={tmp}/nope", ("nope",)),
    # nerf: captures
    Case("nerf-fit-no-transforms", "nerf fit --data {nerf_none} --out {tmp}/f1", ("{nerf_none}", "transforms")),
    Case("nerf-fit-invalid-json", "nerf fit --data {nerf_badjson} --out {tmp}/f2",
         ("transforms.json", "not valid JSON")),
    Case("nerf-fit-missing-image", "nerf fit --data {nerf_noimage} --out {tmp}/f3", ("000.png",)),
    Case("nerf-fit-corrupt-image", "nerf fit --data {nerf_corruptimage} --out {tmp}/f4", ("001.png",)),
    Case("nerf-fit-nan-pose", "nerf fit --data {nerf_nanpose} --out {tmp}/f5", ("frame 0", "finite")),
    Case("nerf-fit-no-frames", "nerf fit --data {nerf_noframes} --out {tmp}/f6", ("transforms.json", "frames")),
    Case("nerf-fit-no-focal", "nerf fit --data {nerf_nofocal} --out {tmp}/f7", ("transforms.json", "focal")),
    Case("nerf-fit-mixed-sizes", "nerf fit --data {nerf_mixed} --out {tmp}/f8", ("002.png",)),
    Case("nerf-fit-zero-steps", "nerf fit --data {nerf_mixed} --out {tmp}/f9 --steps 0", ("--steps", ">= 1")),
    Case("nerf-fit-used-out", "nerf fit --data {nerf_mixed} --out {used_out}", ("{used_out}", "--overwrite")),
    Case("nerf-fit-out-under-file", "nerf fit --data {nerf_mixed} --out {under_file}", ("{a_file}", "is a file")),
    # nerf: run folders and snapshots
    Case("nerf-render-not-a-run", "nerf render --run {not_a_run} --out {tmp}/r.png", ("{not_a_run}", "run")),
    Case("nerf-sample-not-a-run", "nerf sample --run {not_a_run} --out {tmp}/s.npz", ("{not_a_run}", "run")),
    Case("nerf-export-not-a-run", "nerf export-ngp --run {not_a_run} --out {tmp}/e.ingp", ("{not_a_run}", "run")),
    Case("nerf-sample-out-not-npz", "nerf sample --run {not_a_run} --out {tmp}/s.txt", ("--out", ".npz")),
    Case("nerf-render-out-under-file", "nerf render --run {not_a_run} --out {under_file}.png",
         ("{a_file}", "is a file")),
    Case("nerf-import-random", "nerf import-ngp {ngp_random} --out {tmp}/i1.npz", ("{ngp_random}", "snapshot")),
    Case("nerf-import-empty", "nerf import-ngp {ngp_empty} --out {tmp}/i2.npz", ("{ngp_empty}", "empty")),
    Case("nerf-import-gzip-garbage", "nerf import-ngp {ngp_gzip_garbage} --out {tmp}/i3.npz",
         ("{ngp_gzip_garbage}", "snapshot")),
    Case("nerf-import-missing", "nerf import-ngp {tmp}/none.ingp --out {tmp}/i4.npz", ("none.ingp",)),
    Case("detect-ngp-random", "detect --ngp {ngp_random} --out {tmp}/d30 --method threshold",
         ("{ngp_random}", "snapshot")),
    Case("detect-ngp-gzip-garbage", "detect --ngp {ngp_gzip_garbage} --out {tmp}/d31 --method threshold",
         ("{ngp_gzip_garbage}", "snapshot")),
    # view
    Case("view-truncated-features", "view --features {npz_truncated} --export {tmp}/v.html",
         ("{npz_truncated}",)),
    Case("view-bad-proposals", "view --features {features} --proposals {png} --export {tmp}/v2.html",
         ("{png}",)),
]


def _fill(text: str, paths: dict[str, str]) -> str:
    return text.format(**paths)


@pytest.fixture(scope="session")
def batch(bad, tmp_path_factory) -> dict[str, dict]:
    """Every case through tests/cli_batch.py in one subprocess: id -> status, stdout, stderr."""
    d = tmp_path_factory.mktemp("cli_batch")
    (d / "cases.json").write_text(json.dumps({c.id: _fill(c.args, bad).split() for c in CASES}))
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("NERFRPN_DEBUG", None)
    subprocess.run([sys.executable, str(REPO / "tests" / "cli_batch.py"), str(d / "cases.json"),
                    str(d / "results.json")], check=True, timeout=900, env=env, cwd=REPO)
    return json.loads((d / "results.json").read_text())


def _check(case: Case, bad: dict, status: int, stdout: str, stderr: str) -> None:
    message = stderr if case.stream == "err" else stdout
    assert "Traceback" not in stderr + stdout, stderr
    assert status == case.status, (status, stderr, stdout)
    for fragment in case.expect:
        assert _fill(fragment, bad) in message, (fragment, message)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_gets_one_clear_line(case, bad, batch):
    result = batch[case.id]
    _check(case, bad, result["status"], result["stdout"], result["stderr"])


OWN_PROCESS = ("validate-truncated-split", "detect-alpha-read-as-ngp-exp", "train-unknown-override",
               "nerf-fit-no-frames")


@pytest.mark.parametrize("case_id", OWN_PROCESS)
def test_bad_input_in_a_process_of_its_own(case_id, bad):
    case = next(c for c in CASES if c.id == case_id)
    result = run_cli(_fill(case.args, bad).split())
    _check(case, bad, result.returncode, result.stdout, result.stderr)


def test_cases_are_many_and_distinct():
    assert len({c.id for c in CASES}) == len(CASES)


def _leaf_parsers(parser):
    import argparse

    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield parser
        return
    for sub in subs[0].choices.values():
        yield from _leaf_parsers(sub)


def test_every_command_help_shows_an_example_and_defaults():
    from nerfrpn_jax.cli import build_parser

    leaves = list(_leaf_parsers(build_parser()))
    assert len(leaves) >= 15
    for leaf in leaves:
        text = leaf.format_help()
        assert "example" in text and "  nerfrpn " in text, leaf.prog
        formatter = leaf._get_formatter()
        for action in leaf._actions:
            if action.option_strings and action.default not in (None, False, "==SUPPRESS=="):
                assert "default" in formatter._get_help_string(action), (leaf.prog, action.dest)


def test_renamed_options_keep_their_old_spellings(bad):
    """The same thing has one name everywhere; the old spellings stay as aliases."""
    from nerfrpn_jax.cli import build_parser

    parser = build_parser()
    for new, old in (("--holdout-every", "--test-every"),):
        a = parser.parse_args(["data", "synth", "--out", "x", "--num-scenes", "1", new, "3"])
        b = parser.parse_args(["data", "synth", "--out", "x", "--num-scenes", "1", old, "3"])
        assert a.test_every == b.test_every == 3
    a = parser.parse_args(["data", "validate", "--root", "r", "--split-file", "s"])
    assert a.data_root == "r"
    a = parser.parse_args(["nerf", "import-ngp", "--ngp", "s.ingp", "--out", "o.npz", "--n-dirs", "4"])
    b = parser.parse_args(["nerf", "import-ngp", "s.ingp", "--out", "o.npz", "--max-dirs", "4"])
    assert (a.ngp, a.n_dirs) == (b.snapshot, b.n_dirs) == ("s.ingp", 4)
