"""The dataset QA report: every scene of a split loaded and checked (`validate_dataset`),
and a hint when a scene's density convention looks wrong (`density_warning`).

Reading and its per-file checks live in `nerfrpn_jax.data.layout`; this module only
collects their errors and summarises the scenes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from nerfrpn_jax.data.density import implausibility
from nerfrpn_jax.data.layout import (
    FEATURES_DIR,
    SPLITS,
    DatasetError,
    list_scenes,
    load_scene,
    load_split,
)

def density_warning(alpha: np.ndarray, mode: str) -> str | None:
    """A hint that the density mode may be wrong for a scene (`density.implausibility`), or None."""
    problem = implausibility(alpha, mode)
    return None if problem is None else f"{problem}; check the density mode"


def validate_dataset(root, split_file, *, density: str | None = None, progress: bool = True) -> dict:
    """Loads and checks every scene of a split; never raises for a bad scene.

    Args:
      root: dataset directory.
      split_file: the split .npz (a bad split file does raise).
      density: density convention, as in `load_scene`.
      progress: show a tqdm bar.

    Returns:
      a JSON-serialisable summary: ``ok`` (bool), per split the number of scenes listed,
      ``missing`` (split -> names listed but without a features file), ``errors`` (scene ->
      message), ``warnings`` (scene -> `density_warning`; they do not make ``ok`` False),
      ``unlisted`` (scenes on disk in no split), ``duplicates`` (names in more than
      one split), ``n_boxes``, ``boxes_per_scene``, ``resolutions`` ("WxLxH" -> count),
      ``density_modes`` (mode -> count), ``mean_alpha`` and ``occupied_fraction`` (alpha >
      0.5) over loaded scenes.
    """
    from tqdm import tqdm

    root = Path(root)
    split = load_split(split_file)
    on_disk = set(list_scenes(root)) if (root / FEATURES_DIR).is_dir() else set()
    listed: dict[str, list[str]] = {}
    for s in SPLITS:
        for n in split[s]:
            listed.setdefault(n, []).append(s)
    summary: dict[str, Any] = {
        "root": str(root),
        "split_file": str(split_file),
        "scenes": {s: len(split[s]) for s in SPLITS},
        "missing": {s: [n for n in split[s] if n not in on_disk] for s in SPLITS},
        "unlisted": sorted(on_disk - set(listed)),
        "duplicates": sorted(n for n, where in listed.items() if len(where) > 1),
        "errors": {},
        "warnings": {},
        "n_boxes": 0,
        "resolutions": {},
        "density_modes": {},
    }
    alpha_sum = occupied = voxels = loaded = 0
    names = [n for n in listed if n in on_disk]
    for name in tqdm(names, desc="validate", unit="scene", disable=not progress):
        try:
            scene = load_scene(root, name, density=density)
        except (DatasetError, ValueError) as e:
            summary["errors"][name] = str(e)
            continue
        loaded += 1
        warning = density_warning(scene.alpha, scene.density_mode)
        if warning:
            summary["warnings"][name] = warning
        summary["n_boxes"] += len(scene.boxes)
        key = "x".join(str(v) for v in scene.resolution)
        summary["resolutions"][key] = summary["resolutions"].get(key, 0) + 1
        summary["density_modes"][scene.density_mode] = summary["density_modes"].get(scene.density_mode, 0) + 1
        alpha_sum += float(scene.alpha.sum(dtype=np.float64))
        occupied += int((scene.alpha > 0.5).sum())
        voxels += scene.alpha.size
    summary["loaded"] = loaded
    summary["boxes_per_scene"] = summary["n_boxes"] / loaded if loaded else 0.0
    summary["mean_alpha"] = alpha_sum / voxels if voxels else 0.0
    summary["occupied_fraction"] = occupied / voxels if voxels else 0.0
    summary["ok"] = not (
        summary["errors"] or any(summary["missing"].values()) or summary["duplicates"]
    )
    return summary
