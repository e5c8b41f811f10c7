"""A whole synthetic dataset in the released NeRF-RPN layout (`nerfrpn data synth`).

Output under ``out``::

    features/<scene>.npz, obb/<scene>.npy, aabb/<scene>.npy, labels/<scene>.json
                              via `nerfrpn_jax.data.layout.save_scene` (boxes in voxels,
                              density convention "alpha")
    synth_split.npz           train/val/test scene names, ~80/10/10, deterministic
    synth_meta.json           the options and per-scene statistics
    nerf/<scene>/             with images: transforms.json, images/, depth/ (`transforms`)
    preview/<scene>.png       with preview: density top view + boxes, and a rendered view

Scene i is named ``synth_{i:05d}`` and generated from the seed
``SeedSequence([seed, i])``, so every scene is reproducible on its own and the dataset does
not depend on the number of worker processes.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import multiprocessing
import time
from pathlib import Path

import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.data.synth.recipes import YAW_MIXES
from nerfrpn_jax.data.synth.room import SHELLS
from nerfrpn_jax.data.synth.transforms import ViewConfig

SPLIT_FILE = "synth_split.npz"
META_FILE = "synth_meta.json"


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """Options of one dataset.

    Attributes:
      num_scenes: how many rooms.
      seed: the dataset seed.
      max_res: voxels along each grid's longest side.
      images: also render posed images (nerf/<scene>/).
      preview: also write preview/<scene>.png.
      corrupt: corruption spec (see `corruption.parse_corruption`) or None.
      room_yaw: how each room stands in the grid (`scene_room_yaw`): "none" (walls along the
        grid axes), "uniform" (a yaw per room, U[-45, 45) degrees), or a fixed angle in degrees.
      shell: "box" (four plain walls) or "varied" (a filled corner and pillars:
        `nerfrpn_jax.data.synth.room.add_structures`).
      yaw_mix: "walls" (objects stood freely in the room follow the walls half of the time),
        "free" (a uniform yaw for each of them) or "scattered" (every object stood freely at
        a uniform yaw, wall furniture too).
      views: image options.
    """

    num_scenes: int
    seed: int = 0
    max_res: int = 64
    images: bool = False
    preview: bool = False
    corrupt: str | None = None
    room_yaw: str = "none"
    shell: str = "box"
    yaw_mix: str = "walls"
    views: ViewConfig = ViewConfig()

    def __post_init__(self):
        if self.num_scenes < 1:
            raise ValueError(f"SynthConfig: num_scenes must be >= 1, found {self.num_scenes}")
        if self.max_res < 8:
            raise ValueError(f"SynthConfig: max_res must be >= 8, found {self.max_res}")
        scene_room_yaw(self.room_yaw, 0)  # validates the spec
        if self.shell not in SHELLS:
            raise ValueError(f"SynthConfig: shell must be one of {', '.join(SHELLS)}, found {self.shell!r}")
        if self.yaw_mix not in YAW_MIXES:
            raise ValueError(f"SynthConfig: yaw_mix must be one of {', '.join(YAW_MIXES)}, found {self.yaw_mix!r}")


def scene_name(index: int) -> str:
    return f"synth_{index:05d}"


def scene_seed(seed: int, index: int) -> int:
    """The generator seed of scene ``index`` of a dataset with seed ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def scene_room_yaw(spec: str, seed: int) -> float:
    """The room yaw (radians) of the scene with generator seed ``seed`` under ``spec``
    (`SynthConfig.room_yaw`); "uniform" draws from a stream of its own, so the layout of a
    seed is the same with every spec.

    Raises:
      ValueError: for a spec that is none of "none", "uniform" or a finite number of degrees.
    """
    spec = str(spec).strip().lower()
    if spec == "none":
        return 0.0
    if spec == "uniform":
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x59415721]))
        return float(rng.uniform(-np.pi / 4, np.pi / 4))
    try:
        degrees = float(spec)
    except ValueError:
        degrees = float("nan")
    if not np.isfinite(degrees):
        raise ValueError(f"room yaw must be 'none', 'uniform' or degrees, found {spec!r}")
    return float(np.radians(degrees))


def split_names(names: list[str], seed: int) -> tuple[list[str], list[str], list[str]]:
    """Deterministic ~80/10/10 split (val and test get >= 1 scene from 3 scenes on; with 2
    scenes one is test). Returns sorted (train, val, test)."""
    n = len(names)
    order = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5B117])).permutation(n)
    n_val = max(1, round(0.1 * n)) if n >= 3 else 0
    n_test = max(1, round(0.1 * n)) if n >= 2 else 0
    picked = [names[i] for i in order]
    test, val, train = picked[:n_test], picked[n_test:n_test + n_val], picked[n_test + n_val:]
    return sorted(train), sorted(val), sorted(test)


def make_one(out: str, index: int, config: SynthConfig) -> dict:
    """Generates and writes scene ``index``; returns its statistics (runs in workers too)."""
    from nerfrpn_jax.data.layout import save_scene
    from nerfrpn_jax.data.synth.scene import generate_scene

    t0 = time.perf_counter()
    name = scene_name(index)
    seed = scene_seed(config.seed, index)
    scene = generate_scene(seed, config.max_res, name=name, corrupt=config.corrupt,
                           room_yaw=scene_room_yaw(config.room_yaw, seed), shell=config.shell,
                           yaw_mix=config.yaw_mix)
    t_grid = time.perf_counter() - t0
    save_scene(
        out, name, scene.rgbsigma, scene.frame.bbox_min, scene.frame.bbox_max, scene.boxes_voxel,
        density="alpha", categories=scene.categories,
        extra={
            "seed": np.int64(scene.seed),
            "room_type": np.array(scene.room_type),
            "room_size": scene.room.size.astype(np.float32),
            "room_yaw": np.float32(scene.room.yaw),
            "boxes_world": scene.boxes_world,
        },
    )
    stats = {
        "name": name,
        "seed": scene.seed,
        "room_type": scene.room_type,
        "n_objects": len(scene.categories),
        "categories": scene.categories,
        "resolution": list(scene.frame.resolution),
        "room_size": [round(float(v), 4) for v in scene.room.size],
        "room_yaw_deg": round(float(np.degrees(scene.room.yaw)), 4),
        "grid_seconds": round(t_grid, 4),
    }
    if config.images:
        t1 = time.perf_counter()
        from nerfrpn_jax.data.synth.transforms import write_nerf_scene

        transforms = write_nerf_scene(scene, Path(out) / "nerf" / name, config.views)
        stats["n_views"] = len(transforms["frames"])
        stats["image_seconds"] = round(time.perf_counter() - t1, 4)
    if config.preview:
        from nerfrpn_jax.data.synth.preview import write_preview

        (Path(out) / "preview").mkdir(parents=True, exist_ok=True)
        write_preview(scene, str(Path(out) / "preview" / f"{name}.png"))
    stats["seconds"] = round(time.perf_counter() - t0, 4)
    return stats


def generate_dataset(out, config: SynthConfig, workers: int = 1, progress: bool = True) -> dict:
    """Writes the dataset under ``out`` (see the module docstring); returns the metadata dict.

    ``workers`` > 1 generates scenes in that many spawned processes (results are identical).
    """
    from tqdm import tqdm

    from nerfrpn_jax.data.layout import save_split

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stats: list[dict] = []
    bar = tqdm(total=config.num_scenes, desc="synth", unit="scene", disable=not progress)
    if workers <= 1:
        for i in range(config.num_scenes):
            stats.append(make_one(str(out), i, config))
            bar.update()
    else:
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            futures = [pool.submit(make_one, str(out), i, config) for i in range(config.num_scenes)]
            for f in concurrent.futures.as_completed(futures):
                stats.append(f.result())
                bar.update()
    bar.close()
    stats.sort(key=lambda s: s["name"])
    names = [s["name"] for s in stats]
    train, val, test = split_names(names, config.seed)
    save_split(out / SPLIT_FILE, train, val, test)
    counts = collections.Counter(c for s in stats for c in s["categories"])
    meta = {
        "config": {**dataclasses.asdict(config), "views": dataclasses.asdict(config.views)},
        "density": "alpha",
        "split_file": SPLIT_FILE,
        "split_sizes": {"train": len(train), "val": len(val), "test": len(test)},
        "n_boxes": int(sum(s["n_objects"] for s in stats)),
        "category_counts": dict(sorted(counts.items())),
        "scenes": stats,
    }
    files.write_json(out / META_FILE, meta)
    return meta
