"""What the NeRF fit (`nerfrpn_jax.nerf.fit`) and the detector loop (`nerfrpn_jax.train.loop`)
share: the non-finite step guard, its error and the progress bar.

The guard has two halves. Inside a jitted step, `all_finite` of the loss and gradients
decides, and `keep_where_finite` keeps the old parameters / optimizer state where it is False
(the step counter still advances). On the host, `NonFiniteGuard` counts the skipped steps and
says when too many came in a row.

Imports only jax, numpy and tqdm: it sits below nerf and train.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from nerfrpn_jax.errors import DivergedError


def all_finite(tree) -> jax.Array:
    """() bool: every element of every leaf of ``tree`` is finite (True for no leaves)."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def keep_where_finite(finite, new, old):
    """``new`` where the () bool ``finite`` holds, else ``old`` (trees of the same structure)."""
    return jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)


class NonFiniteLossError(DivergedError):
    """Too many consecutive non-finite training steps; the run was stopped (the message says
    where the last good checkpoint is and what to change)."""


@dataclasses.dataclass
class NonFiniteGuard:
    """Host-side count of skipped (non-finite) steps.

    Attributes:
      limit: consecutive non-finite steps that stop a run (`record` returns True).
      total: non-finite steps so far.
      consecutive: non-finite steps since the last finite one.
    """

    limit: int
    total: int = 0
    consecutive: int = 0

    def record(self, finite: bool) -> bool:
        """Counts one step; True when it makes ``limit`` consecutive non-finite steps."""
        if finite:
            self.consecutive = 0
            return False
        self.total += 1
        self.consecutive += 1
        return self.consecutive >= self.limit


def progress_bar(iterable=None, *, enabled: bool, **kwargs):
    """A tqdm bar (``dynamic_ncols``), disabled unless ``enabled``; ``kwargs`` go to tqdm."""
    from tqdm import tqdm

    return tqdm(iterable, disable=not enabled, dynamic_ncols=True, **kwargs)
