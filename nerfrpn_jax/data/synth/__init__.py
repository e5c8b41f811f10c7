"""Procedural indoor rooms: the project's stand-in for 3D-FRONT.

`generate_scene(seed, max_res)` builds one furnished room (labelled first-level objects
with tight yaw-oriented boxes, unlabelled clutter, walls/floor/ceiling as background) and
its anti-aliased oracle grid; `transforms.write_nerf_scene` renders posed images for NeRF
fitting; `generate.generate_dataset` writes a whole dataset in the released layout.
Modules, lowest first: textures, primitives, furniture, room, collision, placement, clutter,
recipes, voxelize, corruption, scene, mesh, cameras, render, transforms, preview, generate.
"""

from nerfrpn_jax.data.synth.furniture import CATEGORIES
from nerfrpn_jax.data.synth.generate import SynthConfig, generate_dataset
from nerfrpn_jax.data.synth.scene import SynthScene, generate_scene
from nerfrpn_jax.data.synth.transforms import ViewConfig, load_transforms, write_nerf_scene

__all__ = [
    "CATEGORIES",
    "SynthConfig",
    "SynthScene",
    "ViewConfig",
    "generate_dataset",
    "generate_scene",
    "load_transforms",
    "write_nerf_scene",
]
