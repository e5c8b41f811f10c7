"""``nerfrpn data build``: a NeRF-sampled dataset from nothing, resumable at every stage.

Stages, each under ``root`` (a stage is skipped when its marker exists):

1. ``synth/``: procedural rooms with oracle grids, boxes, labels, split and posed renders
   (`nerfrpn_jax.data.synth.generate.generate_dataset` with images; ``nerfrpn data synth
   --images``), written whole (`files.staged_dir`); marker ``synth/synth_meta.json``, whose
   config must match the one asked for (else InputError: another --out or the same options).
2. ``runs/`` and ``nerf/`` ("fit"): one field per room (`nerfrpn_jax.nerf.fit_many.fit_many` of
   ``synth/nerf``), resumable per scene and per group checkpoint, each field sampled on its
   room's oracle grid, voxel for voxel, with the oracle boxes, labels and split (``--sample-to
   nerf --bbox-from synth``; a scene whose features exist is not sampled again), the split file
   ``nerf/synth_split.npz``; ``runs/summary.json`` must list every scene done.
3. ``merged/``: oracle and NeRF grids in one root (`nerfrpn_jax.data.merge.merge_datasets`,
   prefixes ``oracle_`` and ``nerf_``, each keeping its split), written whole; marker
   ``merged/merged_split.npz``.

``stop_after`` ("synth" or "fit") ends the build after that stage: e.g. renders made on one
machine and fitted on a GPU cluster later, or fields fitted without merging; a later call
without it goes on from there.

Processes. Under ``jax.distributed`` (the flags of ``nerfrpn train``: `nerfrpn_jax.distributed`)
process 0 alone runs the single-writer stages (synth, merge, the summary and split files),
every process fits its share of the rooms (fit-many's: scene i to process i % count), and all
meet at a barrier after each stage, so ``root`` must be one filesystem shared by every host.

It sits in nerf (not data) because it fits fields: data must not import nerf.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Optional

from nerfrpn_jax import distributed, files
from nerfrpn_jax.errors import DivergedError, InputError

SYNTH_DIR, RUNS_DIR, NERF_DIR, MERGED_DIR = "synth", "runs", "nerf", "merged"
ORACLE_PREFIX, NERF_PREFIX = "oracle_", "nerf_"
STOP_AFTER = ("synth", "fit")


def _check_synth(meta_path: str, synth_config) -> None:
    """InputError when the existing synth stage was made with another config."""
    with open(meta_path) as f:
        found = json.load(f).get("config") or {}
    # an option a root predates counts as its default (e.g. room_yaw "none")
    defaults = {f.name: f.default for f in dataclasses.fields(synth_config)
                if f.default is not dataclasses.MISSING and not dataclasses.is_dataclass(f.default)}
    found = {**defaults, **found}
    wanted = json.loads(json.dumps(dataclasses.asdict(synth_config)))
    if found != wanted:
        diff = sorted(k for k in set(wanted) | set(found) if found.get(k) != wanted.get(k))
        raise InputError(
            f"{meta_path}: this root's rooms were made with other options ({', '.join(diff)}: found "
            f"{[found.get(k) for k in diff]}, asked {[wanted.get(k) for k in diff]}); use another --out "
            "or the same options")


def build_dataset(
    root: str,
    *,
    num_scenes: int,
    seed: int = 0,
    max_res: int = 64,
    room_yaw: str = "none",
    shell: str = "box",
    yaw_mix: str = "walls",
    steps: Optional[int] = None,
    scenes_per_step: int = 4,
    image_size: int = 128,
    views_general: int = 100,
    views_per_object: int = 4,
    train_overrides: Optional[dict] = None,
    fit_kwargs: Optional[dict] = None,
    stop_after: Optional[str] = None,
    progress: bool = True,
) -> dict:
    """Runs the stages (module docstring) that are not done yet, on every process of the job.

    Args:
      root: output folder (shared by all processes).
      num_scenes, seed, max_res, room_yaw, shell, yaw_mix: as ``nerfrpn data synth`` (max_res
        voxels along each grid's longest side; the NeRF grids reuse the oracle grids' frames).
      steps, scenes_per_step: NeRF training steps (None: `TrainConfig`'s) and K of fit-many.
      image_size, views_general, views_per_object: the renders (`ViewConfig`).
      train_overrides: further `TrainConfig` fields; fit_kwargs: further `fit_many` keywords
        (grid, render and occupancy configs).
      stop_after: None, "synth" or "fit": the last stage to run.

    Returns:
      {"stages": {stage: "done" | "skipped" | "not run" (after stop_after)}, "process": this
      process's index, "fit": RUNS/summary.json with this process's fitted_here and
      diverged_here, "merged": {"out", "split_file", "scenes": count per split}, "root",
      "synth_config"}; no "fit" / "merged" for stages not run. A stage another process ran
      counts as done here.

    Raises:
      InputError: ``root`` holds rooms made with other options, or a bad ``stop_after``.
      RuntimeError: a room diverged on every attempt (RUNS/summary.json names it).
    """
    import jax

    from nerfrpn_jax.data import layout
    from nerfrpn_jax.data.merge import MERGED_SPLIT, MergeSource, merge_datasets
    from nerfrpn_jax.data.synth.generate import META_FILE, SynthConfig, generate_dataset
    from nerfrpn_jax.data.synth.transforms import ViewConfig
    from nerfrpn_jax.nerf import fit_many
    from nerfrpn_jax.nerf.fit_config import TrainConfig

    if stop_after not in (None, *STOP_AFTER):
        raise InputError(f"--stop-after must be one of {', '.join(STOP_AFTER)}, found {stop_after!r}")
    synth, runs = os.path.join(root, SYNTH_DIR), os.path.join(root, RUNS_DIR)
    nerf, merged = os.path.join(root, NERF_DIR), os.path.join(root, MERGED_DIR)
    views = ViewConfig(general=views_general, per_object=views_per_object, size=image_size)
    try:
        synth_config = SynthConfig(num_scenes=num_scenes, seed=seed, max_res=max_res, images=True,
                                   room_yaw=room_yaw, shell=shell, yaw_mix=yaw_mix, views=views)
    except ValueError as e:
        raise InputError(str(e)) from e
    meta = os.path.join(synth, META_FILE)
    made = os.path.isfile(meta)
    if made:
        _check_synth(meta, synth_config)
    primary = jax.process_index() == 0
    result = {"root": root, "process": jax.process_index(), "stages": {},
              "synth_config": dataclasses.asdict(synth_config)}
    stages = result["stages"]
    if made:
        stages["synth"] = "skipped"
    else:
        if primary:
            with files.staged_dir(synth, overwrite=True) as tmp:
                generate_dataset(tmp, synth_config, progress=progress)
        stages["synth"] = "done"
    distributed.barrier("nerfrpn data build: synth")
    if stop_after == "synth":
        return {**result, "stages": {**stages, "fit": "not run", "merge": "not run"}}

    config = TrainConfig(**{**({"steps": steps} if steps else {}), **(train_overrides or {})})
    fitted = fit_many.fit_many(
        os.path.join(synth, "nerf"), runs, config, scenes_per_step=scenes_per_step,
        sample_to=nerf, bbox_from=synth, progress=progress, **(fit_kwargs or {}),
    )
    # process 0 writes runs/summary.json after fit-many's own barrier
    distributed.barrier("nerfrpn data build: summary written")
    summary = {**files.read_json(os.path.join(runs, fit_many.SUMMARY_FILE)),
               "fitted_here": fitted["fitted_here"], "diverged_here": fitted["diverged_here"]}
    result["fit"] = summary
    stages["fit"] = "done" if fitted["fitted_here"] else "skipped"
    counts = summary.get("status_counts", {})
    if counts.get("done", 0) != summary["n_scenes"]:
        failed = [s["name"] for s in summary["scenes"] if s["status"] != "done"]
        shown = ", ".join(failed[:5]) + (f" and {len(failed) - 5} more" if len(failed) > 5 else "")
        raise DivergedError(
            f"{runs}: {len(failed)} of {summary['n_scenes']} rooms were not fitted ({shown}; {counts}); "
            f"see {os.path.join(runs, fit_many.SUMMARY_FILE)}, delete {os.path.join(runs, '.failed')} "
            f"to retry them")
    if stop_after == "fit":
        return {**result, "stages": {**stages, "merge": "not run"}}

    split_file = os.path.join(merged, MERGED_SPLIT)
    if os.path.isfile(split_file):
        stages["merge"] = "skipped"
    else:
        if primary:
            sources = [MergeSource(synth, prefix=ORACLE_PREFIX), MergeSource(nerf, prefix=NERF_PREFIX)]
            with files.staged_dir(merged, overwrite=True) as tmp:
                merge_datasets(tmp, sources)
        stages["merge"] = "done"
    distributed.barrier("nerfrpn data build: merge")
    split = layout.load_split(split_file)
    result["merged"] = {"out": merged, "split_file": split_file,
                        "scenes": {s: len(v) for s, v in split.items()}}
    return result
