"""Datasets: the released NeRF-RPN layout, density conventions, batching, augmentation.

Modules: `layout` (read/write features/, obb/, aabb/, labels/, split files), `validate`
(the dataset QA report),
`density` (density channel -> alpha), `batching` (padding scenes into fixed-shape
batches), `augment` (jit-able flips, rot90, small rotation + scale), `synth` (procedural
rooms). The public names below are imported lazily so that ``import nerfrpn_jax.data.cli``
(and ``nerfrpn --help``) does not pull in jax.
"""

import importlib

_EXPORTS = {
    "DENSITY_MODES": "density",
    "density_to_alpha": "density",
    "density_to_alpha_jnp": "density",
    "DatasetError": "layout",
    "MissingFileError": "layout",
    "LabelledGrid": "layout",
    "save_scene": "layout",
    "save_split": "layout",
    "load_split": "layout",
    "load_scene": "layout",
    "list_scenes": "layout",
    "validate_dataset": "validate",
    "Batch": "batching",
    "pad_batch": "batching",
    "augment_scene": "augment",
    "augment_batch": "augment",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        module = importlib.import_module(f"nerfrpn_jax.data.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
