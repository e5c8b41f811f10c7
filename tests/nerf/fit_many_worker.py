"""Subprocess entry point of the fit-many tests (XLA flags must be set before jax starts).

  python fit_many_worker.py devices --data DIR --out DIR --ref ROOT
      (2 forced host devices) fits DIR's scenes with K = 2 per device, the scene named
      ``a_bad`` fed NaN colours: run 1 is interrupted (KeyboardInterrupt) after the first
      group checkpoint, run 2 resumes, run 3 finds nothing to do. Samples into OUT/sampled with
      --bbox-from ROOT. Writes OUT/result.json (the three summaries, final params of b_s0 and
      c_s0copy).
  python fit_many_worker.py process --data DIR --out DIR --process-id I --num-processes N --port P
      one of N processes on 127.0.0.1 (1 CPU device each) joined through jax.distributed;
      process 1 then fits its scene c_s0copy with `nerf fit`'s `fit` too (OUT/../single.json).
"""

from __future__ import annotations

import argparse
import json
import os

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


def run_process(args) -> None:
    from nerfrpn_jax import distributed

    settings = distributed.resolve_settings(
        coordinator_address=f"127.0.0.1:{args.port}", num_processes=args.num_processes,
        process_id=args.process_id)
    distributed.initialize(settings, timeout_s=120)
    import jax

    from nerfrpn_jax.nerf import fit_many

    assert jax.process_count() == args.num_processes
    fit_many.fit_many(args.data, args.out, **tiny(), scenes_per_step=1, progress=False)
    if args.process_id == 1:  # the single-scene `nerf fit` of its scene, same settings
        import numpy as np

        from nerfrpn_jax.nerf import fit, run_folder

        kwargs = tiny()
        single_dir = os.path.join(os.path.dirname(args.out), "single")
        metrics = fit.fit(os.path.join(args.data, "c_s0copy"), single_dir, kwargs.pop("config"), progress=False,
                          **kwargs)
        flat = [np.concatenate([np.ravel(x) for x in jax.tree.leaves(run_folder.load_run(d).params)])
                for d in (single_dir, os.path.join(args.out, "c_s0copy"))]
        with open(os.path.join(os.path.dirname(args.out), "single.json"), "w") as f:
            json.dump({"psnr_test": metrics["psnr_test"], "params_max_diff": float(np.abs(flat[0] - flat[1]).max()),
                       "params_max": float(np.abs(flat[0]).max())}, f)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=("devices", "process"))
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--ref", default=None)
    p.add_argument("--process-id", type=int, default=0)
    p.add_argument("--num-processes", type=int, default=1)
    p.add_argument("--port", type=int, default=0)
    args = p.parse_args()
    {"devices": run_devices, "process": run_process}[args.mode](args)


if __name__ == "__main__":
    main()
