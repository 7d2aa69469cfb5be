"""dem-jax: the Decoupled Embodiment Model (DEM) in JAX/Flax.

Importing this package applies the process-level XLA settings of :mod:`dem_jax.runtime`.
"""
from dem_jax import runtime as _runtime

_runtime.configure()

__version__ = "0.1.0"
