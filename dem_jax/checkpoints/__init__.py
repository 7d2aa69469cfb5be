"""Checkpoint I/O: hub-layout safetensors <-> flax param trees (:mod:`dem_jax.checkpoints.hf`) and the official
PyTorch DEM "dem-v1" files (:mod:`dem_jax.checkpoints.torch_io`: ``load_dem``, ``save_dem``; imported on use)."""
from dem_jax.checkpoints.hf import (CheckpointError, Rule, check_rules_cover, export_with_rules,
                                    load_with_rules, read_config, read_safetensors_dir,
                                    resolve_checkpoint_dir, strip_prefixes, validate_tensors,
                                    write_safetensors_dir)

__all__ = ["CheckpointError", "Rule", "check_rules_cover", "export_with_rules", "load_with_rules",
           "read_config", "read_safetensors_dir", "resolve_checkpoint_dir", "strip_prefixes", "validate_tensors",
           "write_safetensors_dir"]
