"""Training: configs (config_loader, config_check), data-parallel jit step + loop (trainer), orbax checkpoints
(checkpointing), logging, sharding, optimizer, and the benchmark (``python -m dem_jax.bench.training``)."""
from dem_jax.training.config_check import ConfigError, check_config
from dem_jax.training.config_loader import ConfigKeyError, load_config, resolve_config_path
from dem_jax.training.trainer import NonFiniteError, train

__all__ = ["ConfigError", "check_config", "ConfigKeyError", "load_config", "resolve_config_path", "NonFiniteError",
           "train"]
