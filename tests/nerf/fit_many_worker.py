"""Subprocess entry point of the fit-many tests (XLA flags must be set before jax starts).

  python fit_many_worker.py devices --data DIR --out DIR --ref ROOT
      (2 forced host devices) fits DIR's scenes with K = 2 per device, the scene named
      ``a_bad`` fed NaN colours: run 1 is interrupted (KeyboardInterrupt) after the first
      group checkpoint, run 2 resumes, run 3 finds nothing to do. Samples into OUT/sampled with
      --bbox-from ROOT. Writes OUT/result.json (the three summaries, final params of b_s0 and
      c_s0copy).
  python fit_many_worker.py build --out ROOT --process-id I --num-processes N --port P
      one of N processes on 127.0.0.1 (1 CPU device each) joined through jax.distributed (the
      flags of `nerfrpn_jax.distributed`), building a 2-room dataset with `data build` three
      times (`run_build`); process 1 also fits its room with `nerf fit`'s `fit`
      (ROOT/../single.json); each process writes ROOT/../result_<I>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil

STEPS, CHECKPOINT_EVERY, BATCH = 12, 6, 128


class Interrupted(KeyboardInterrupt):
    pass


def tiny():
    from nerfrpn_jax.nerf import fit_config, hashgrid, occupancy, render

    grid = hashgrid.HashGridConfig.from_finest(
        n_levels=4, n_features=2, log2_table_size=10, base_resolution=8, finest_resolution=64
    )
    return dict(
        config=fit_config.TrainConfig(steps=STEPS, batch_rays=BATCH, occupancy_start=4, occupancy_every=4,
                                      checkpoint_every=CHECKPOINT_EVERY, max_consecutive_nonfinite=3),
        grid_config=grid,
        render_config=render.RenderConfig(n_candidates=32, n_samples=8, near=0.05),
        occupancy_config=occupancy.OccupancyConfig(resolution=8, initial_density=8.0),
    )


def run_devices(args) -> None:
    import jax
    import numpy as np

    from nerfrpn_jax.nerf import fit_many, run_folder

    assert len(jax.local_devices()) == 2, jax.local_devices()
    prepare = fit_many._prepare

    def poisoned_prepare(settings, name, attempt, resume_step):
        slot = prepare(settings, name, attempt, resume_step)
        if name == "a_bad":
            draw = slot.pool.batch
            slot.pool.batch = lambda n: dict(draw(n), rgb=np.full((n, 3), np.nan, np.float32))
        return slot

    fit_many._prepare = poisoned_prepare
    save = fit_many._save_partial
    saved = []

    def interrupting_save(settings, slot, state, grid):
        save(settings, slot, state, grid)
        saved.append(slot.name)
        if len(saved) == 3:
            raise Interrupted

    kwargs = dict(tiny(), scenes_per_step=2, sample_to=os.path.join(args.out, "sampled"), bbox_from=args.ref,
                  progress=False)
    runs = os.path.join(args.out, "runs")
    fit_many._save_partial = interrupting_save
    try:
        fit_many.fit_many(args.data, runs, **kwargs)
        raise AssertionError("run 1 was not interrupted")
    except Interrupted:
        pass
    fit_many._save_partial = save
    partial = sorted(os.listdir(os.path.join(runs, fit_many.PARTIAL_DIR)))
    second = fit_many.fit_many(args.data, runs, **kwargs)
    third = fit_many.fit_many(args.data, runs, **kwargs)
    params = {}
    for n in ("b_s0", "c_s0copy"):
        leaves = jax.tree.leaves(run_folder.load_run(os.path.join(runs, n)).params)
        params[n] = np.concatenate([np.ravel(x) for x in leaves])
    out = {"saved": saved, "partial": partial, "second": second, "third": third,
           "same_params_max_diff": float(np.abs(params["b_s0"] - params["c_s0copy"]).max()),
           "params_norm": float(np.abs(params["b_s0"]).max())}
    with open(os.path.join(args.out, "result.json"), "w") as f:
        json.dump(out, f)


def run_build(args) -> None:
    """2 processes: `data build` stopped after synth, then the rest; process 1 fits its room with
    `fit.fit` too; then merged/ and one sampled grid are deleted (a crash mid-merge / before a
    sample) and a rerun redoes only those. Each process writes ROOT/../result_<id>.json."""
    import dataclasses

    from nerfrpn_jax import distributed

    parser = argparse.ArgumentParser()
    distributed.add_flags(parser)
    flags = parser.parse_args(["--coordinator-address", f"127.0.0.1:{args.port}", "--num-processes",
                               str(args.num_processes), "--process-id", str(args.process_id)])
    distributed.initialize(distributed.settings_from_args(flags), timeout_s=120)
    import jax
    import numpy as np
    from jax.experimental import multihost_utils

    from nerfrpn_jax.nerf import build_dataset as bd
    from nerfrpn_jax.nerf import fit, fit_many, run_folder

    assert jax.process_count() == args.num_processes
    kwargs = tiny()
    root = args.out
    build = {"num_scenes": 2, "seed": 0, "max_res": 16, "scenes_per_step": 1, "image_size": 16,
             "views_general": 6, "views_per_object": 0, "progress": False,
             "train_overrides": dataclasses.asdict(kwargs.pop("config")), "fit_kwargs": kwargs}
    first = bd.build_dataset(root, stop_after="synth", **build)
    listing_after_first = sorted(os.listdir(root))
    names = fit_many.list_scene_dirs(os.path.join(root, bd.SYNTH_DIR, "nerf"))
    single_dir = os.path.join(os.path.dirname(root), "single")
    if args.process_id == 1:  # `nerf fit` of this process's room, same settings; meanwhile process 0
        kwargs = tiny()       # compiles fit-many's functions into the shared compilation cache
        metrics = fit.fit(os.path.join(root, bd.SYNTH_DIR, "nerf", names[1]), single_dir,
                          kwargs.pop("config"), progress=False, **kwargs)
    second = bd.build_dataset(root, **build)

    def mtimes():
        paths = [os.path.join(bd.SYNTH_DIR, "synth_meta.json"),
                 os.path.join(bd.MERGED_DIR, "merged_split.npz")]
        paths += [os.path.join(bd.RUNS_DIR, n, run_folder.METRICS_FILE) for n in names]
        paths += [os.path.join(bd.NERF_DIR, "features", n + ".npz") for n in names]
        return {p: os.stat(os.path.join(root, p)).st_mtime_ns for p in paths}

    before = mtimes()
    if args.process_id == 1:
        flat = [np.concatenate([np.ravel(x) for x in jax.tree.leaves(run_folder.load_run(d).params)])
                for d in (single_dir, os.path.join(root, bd.RUNS_DIR, names[1]))]
        with open(os.path.join(os.path.dirname(root), "single.json"), "w") as f:
            json.dump({"name": names[1], "psnr_test": metrics["psnr_test"],
                       "params_max_diff": float(np.abs(flat[0] - flat[1]).max()),
                       "params_max": float(np.abs(flat[0]).max())}, f)
    multihost_utils.sync_global_devices("test: second build checked")
    if args.process_id == 0:  # a crash inside the merge stage, and one before the last room's sample
        shutil.rmtree(os.path.join(root, bd.MERGED_DIR))
        os.remove(os.path.join(root, bd.NERF_DIR, "features", names[1] + ".npz"))
    multihost_utils.sync_global_devices("test: outputs deleted")
    third = bd.build_dataset(root, **build)
    after = mtimes()
    from orbax.checkpoint._src.multihost import multihost

    with open(os.path.join(os.path.dirname(root), f"result_{args.process_id}.json"), "w") as f:
        json.dump({"first": first, "listing_after_first": listing_after_first, "second": second,
                   "third": third, "before": before, "after": after, "names": names,
                   "orbax_process_index": multihost.process_index()}, f)  # the save patch undone


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=("devices", "build"))
    p.add_argument("--data", default=None)
    p.add_argument("--out", required=True)
    p.add_argument("--ref", default=None)
    p.add_argument("--process-id", type=int, default=0)
    p.add_argument("--num-processes", type=int, default=1)
    p.add_argument("--port", type=int, default=0)
    args = p.parse_args()
    {"devices": run_devices, "build": run_build}[args.mode](args)


if __name__ == "__main__":
    main()
