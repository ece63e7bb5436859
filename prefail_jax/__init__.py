"""PREFAIL-JAX: proactive failure prediction for fast non-prehensile robot manipulation.

Subpackages: ``prefail_jax.sim`` (randomized UR5 lift-and-place rollouts on MJX and C MuJoCo),
``prefail_jax.labeling`` (historical-backtracking labels) and ``prefail_jax.model`` (the risk network).
"""

__version__ = "0.1.0"

from prefail_jax import cache as _cache

COMPILATION_CACHE = _cache.enable()
"""The persistent compilation cache's directory (None: off; see ``prefail_jax.cache``)."""
