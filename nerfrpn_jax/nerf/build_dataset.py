"""``nerfrpn data build``: a NeRF-sampled dataset from nothing, resumable at every stage.

Stages, each under ``root`` (a stage is skipped when its marker exists):

1. ``synth/``: procedural rooms with oracle grids, boxes, labels, split and posed renders
   (`nerfrpn_jax.data.synth.generate.generate_dataset` with images; ``nerfrpn data synth
   --images``), written whole (`files.staged_dir`); marker ``synth/synth_meta.json``.
2. ``runs/``: one field per room (`nerfrpn_jax.nerf.fit_many.fit_many` of ``synth/nerf``),
   resumable per scene and per group checkpoint; marker ``runs/summary.json`` with every
   scene done.
3. ``nerf/``: each field sampled on its room's oracle grid, voxel for voxel, with the oracle
   boxes, labels and split (``--sample-to nerf --bbox-from synth``; per scene, a scene whose
   features exist is not sampled again), with the split file ``nerf/synth_split.npz``.
4. ``merged/``: oracle and NeRF grids in one root (`nerfrpn_jax.data.merge.merge_datasets`,
   prefixes ``oracle_`` and ``nerf_``, each keeping its split), written whole; marker
   ``merged/merged_split.npz``.

It sits in nerf (not data) because it fits fields: data must not import nerf.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Optional

from nerfrpn_jax import files

SYNTH_DIR, RUNS_DIR, NERF_DIR, MERGED_DIR = "synth", "runs", "nerf", "merged"
ORACLE_PREFIX, NERF_PREFIX = "oracle_", "nerf_"


def build_dataset(
    root: str,
    *,
    num_scenes: int,
    seed: int = 0,
    max_res: int = 64,
    steps: Optional[int] = None,
    scenes_per_step: int = 4,
    image_size: int = 128,
    views_general: int = 100,
    views_per_object: int = 4,
    train_overrides: Optional[dict] = None,
    fit_kwargs: Optional[dict] = None,
    progress: bool = True,
) -> dict:
    """Runs the stages (module docstring) that are not done yet.

    Args:
      root: output folder.
      num_scenes, seed, max_res: as ``nerfrpn data synth`` (max_res voxels along each
        grid's longest side; the NeRF grids reuse the oracle grids' frames).
      steps, scenes_per_step: NeRF training steps (None: `TrainConfig`'s) and K of fit-many.
      image_size, views_general, views_per_object: the renders (`ViewConfig`).
      train_overrides: further `TrainConfig` fields; fit_kwargs: further `fit_many` keywords
        (grid, render and occupancy configs).

    Returns:
      {"stages": {stage: "done" | "skipped"}, "fit": fit-many summary, "merged": merge
      summary (or the split counts when skipped)}.
    """
    from nerfrpn_jax.data import layout
    from nerfrpn_jax.data.merge import MERGED_SPLIT, MergeSource, merge_datasets
    from nerfrpn_jax.data.synth.generate import META_FILE, SynthConfig, generate_dataset
    from nerfrpn_jax.data.synth.transforms import ViewConfig
    from nerfrpn_jax.nerf import fit_many
    from nerfrpn_jax.nerf.fit_config import TrainConfig

    synth, runs = os.path.join(root, SYNTH_DIR), os.path.join(root, RUNS_DIR)
    nerf, merged = os.path.join(root, NERF_DIR), os.path.join(root, MERGED_DIR)
    stages = {}
    views = ViewConfig(general=views_general, per_object=views_per_object, size=image_size)
    synth_config = SynthConfig(num_scenes=num_scenes, seed=seed, max_res=max_res, images=True, views=views)
    if os.path.isfile(os.path.join(synth, META_FILE)):
        stages["synth"] = "skipped"
    else:
        with files.staged_dir(synth, overwrite=True) as tmp:
            generate_dataset(tmp, synth_config, progress=progress)
        stages["synth"] = "done"

    config = TrainConfig(**{**({"steps": steps} if steps else {}), **(train_overrides or {})})
    summary = fit_many.fit_many(
        os.path.join(synth, "nerf"), runs, config, scenes_per_step=scenes_per_step,
        sample_to=nerf, bbox_from=synth, progress=progress, **(fit_kwargs or {}),
    )
    stages["fit+sample"] = "done" if summary.get("fitted_here") else "skipped"
    counts = summary.get("status_counts", {})
    if counts.get("done", 0) != summary["n_scenes"]:
        raise RuntimeError(f"{runs}: not every scene was fitted ({counts}); see {fit_many.SUMMARY_FILE}")
    if os.path.isfile(os.path.join(merged, MERGED_SPLIT)):
        stages["merge"] = "skipped"
        split = layout.load_split(os.path.join(merged, MERGED_SPLIT))
        merge = {"split_file": os.path.join(merged, MERGED_SPLIT), "scenes": {s: len(v) for s, v in split.items()}}
    else:
        sources = [MergeSource(synth, prefix=ORACLE_PREFIX), MergeSource(nerf, prefix=NERF_PREFIX)]
        with files.staged_dir(merged, overwrite=True) as tmp:
            merge = merge_datasets(tmp, sources)
        merge = {**merge, "split_file": os.path.join(merged, MERGED_SPLIT), "out": merged}
        stages["merge"] = "done"
    return {"stages": stages, "fit": summary, "merged": merge,
            "synth_config": dataclasses.asdict(synth_config)}
