"""Training: configs (config_loader), data-parallel jit step + loop (trainer), orbax checkpoints
(checkpointing), logging, sharding, optimizer, and the benchmark (``python -m dem_jax.training.bench``)."""
from dem_jax.training.config_loader import ConfigKeyError, load_config, resolve_config_path
from dem_jax.training.trainer import NonFiniteError, train

__all__ = ["ConfigKeyError", "load_config", "resolve_config_path", "NonFiniteError", "train"]
