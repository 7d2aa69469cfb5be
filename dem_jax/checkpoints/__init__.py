"""Checkpoint I/O: hub-layout safetensors <-> flax param trees (see :mod:`dem_jax.checkpoints.hf`)."""
from dem_jax.checkpoints.hf import (CheckpointError, Rule, check_rules_cover, export_with_rules,
                                    load_with_rules, read_config, read_safetensors_dir,
                                    resolve_checkpoint_dir, strip_prefixes, validate_tensors,
                                    write_safetensors_dir)

__all__ = ["CheckpointError", "Rule", "check_rules_cover", "export_with_rules", "load_with_rules",
           "read_config", "read_safetensors_dir", "resolve_checkpoint_dir", "strip_prefixes", "validate_tensors",
           "write_safetensors_dir"]
