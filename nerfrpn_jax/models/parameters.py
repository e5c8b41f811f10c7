"""Counting the parameters of a model: the one counter of the package."""

from __future__ import annotations

import jax
import numpy as np


def count_parameters(tree) -> int:
    """Number of scalars in a pytree of arrays or of `jax.ShapeDtypeStruct`s (e.g. a model's
    ``params``, or `jax.eval_shape` of its init)."""
    return int(sum(np.prod(np.shape(x), dtype=np.int64) for x in jax.tree.leaves(tree)))
