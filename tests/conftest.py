"""Suite-wide settings, read before any test module imports jax.

A persistent XLA compilation cache shared by the pytest workers and every process they start
(the CLI cases, notebooks, multi-process runs): the same model, step or sampler compiled in many
tests is compiled once per suite. Entries are keyed by the program, jax version and flags, so a
stale entry is never used for a different program. ``NERFRPN_TEST_XLA_CACHE`` names the folder
(default: ``<tmp>/nerfrpn-jax-xla-cache``); an empty value turns the cache off.
"""

import os
import tempfile

_cache = os.environ.get("NERFRPN_TEST_XLA_CACHE", os.path.join(tempfile.gettempdir(), "nerfrpn-jax-xla-cache"))
if _cache:
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _cache)
    # Compiles of half a second and more (the default of 1 s leaves out most test-sized graphs).
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
