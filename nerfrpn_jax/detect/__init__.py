"""Detection for users: `nerfrpn eval`, `nerfrpn detect`, the threshold baseline.

Modules: `baseline` (alpha threshold + room-structure removal + connected components,
`ThresholdMethod`), `inference` (`ModelMethod`: a trained detector's network and
post-processing; the checkpoint and the shipped model are read by
`nerfrpn_jax.train.trained_model`), `sources` (features files, NeRF runs, instant-ngp
snapshots), `proposals` (the result type and its JSON / npz files), `visualize` (PNG
pictures, .ply / .glb boxes), `split_eval` (a method evaluated over a dataset split,
`evaluate_proposals`), `cli` (the two commands). Resampling to a detector's voxel scale
lives in `nerfrpn_jax.pipeline.resample`, next to the one-graph function that also uses it.
Names below are imported lazily so that ``nerfrpn --help`` does not pull in jax.
"""

import importlib

_EXPORTS = {
    "ThresholdConfig": "baseline",
    "ThresholdMethod": "baseline",
    "threshold_detect": "baseline",
    "ModelMethod": "inference",
    "GridInput": "sources",
    "FieldInput": "sources",
    "grid_from_features": "sources",
    "Proposals": "proposals",
    "save_proposals": "proposals",
    "evaluate_method_on_split": "split_eval",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        module = importlib.import_module(f"nerfrpn_jax.detect.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
