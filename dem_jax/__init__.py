"""dem-jax: the Decoupled Embodiment Model (DEM) in JAX/Flax.

Importing this package applies the process-level XLA settings of :mod:`envs.runtime` (shared with the simulator).
"""
from envs import runtime as _runtime

_runtime.configure()

__version__ = "0.1.0"
