"""Range checks of a training config, run before anything is built or deleted.

``check_config(config)`` raises :class:`ConfigError` naming every field out of range at once, e.g.
``config.batch_size=0 must be >= 1; config.optim.b2=1.5 must be in [0, 1)``, and every name that no builder
knows (``NAMES``: heads, sizes, dtypes, vision and language kinds, data sources, ...), so train.py reports a typo
before it deletes (``--overwrite``) or collects anything. The builders' own ValueErrors (``trainer.setup``
re-raises them as ConfigError too) remain for what only building can tell.
"""
from __future__ import annotations

import math
from typing import Callable

from dem_jax.training.config_loader import get_dotted


class ConfigError(ValueError):
    """A config field is out of range or names something unknown (the message names the field)."""


def _at_least(lo):
    return (lambda v: v >= lo), f"must be >= {lo}"


def _above(lo):
    return (lambda v: v > lo), f"must be > {lo}"


def _unit(closed_top: bool):
    return ((lambda v: 0 <= v <= 1), "must be in [0, 1]") if closed_top else ((lambda v: 0 <= v < 1),
                                                                               "must be in [0, 1)")


# dotted key -> (predicate on the value, what it must be); keys a config lacks are skipped
RULES: dict[str, tuple[Callable, str]] = {
    "total_steps": _at_least(1),
    "batch_size": _at_least(1),
    "max_minutes": _at_least(0),
    "data.image_size": _at_least(16),
    "data.num_cameras": _at_least(1),
    "data.num_tasks": _at_least(1),
    "data.chunk": _at_least(1),
    "data.state_dim": _at_least(1),
    "data.action_dim": _at_least(1),
    "data.num_workers": _at_least(1),
    "data.collect.episodes_per_task": _at_least(1),
    "data.collect.num_worlds": _at_least(1),
    "data.collect.workers": _at_least(1),
    "model.vision_out_stage": ((lambda v: 1 <= v <= 7), "must be in [1, 4] (ConvNeXt), [1, 7] (EfficientNet) or "
                               "'final'"),
    "model.head_dim": _at_least(1),
    "model.head_depth": _at_least(1),
    "model.head_heads": _at_least(1),
    "model.ratio_r_eq_t": _unit(True),
    "model.dispersive_weight": _at_least(0),
    "model.dispersive_tau": _above(0),
    "model.num_sample_steps": _at_least(1),
    "model.diffusion_train_timesteps": _at_least(1),
    "model.replan_every": _at_least(1),
    "optim.head_lr": _at_least(0),
    "optim.vision_lr": _at_least(0),
    "optim.weight_decay": _at_least(0),
    "optim.b1": _unit(False),
    "optim.b2": _unit(False),
    "optim.eps": _above(0),
    "optim.warmup_steps": _at_least(0),
    "optim.grad_clip": _at_least(0),
    "sharding.fsdp_devices": _at_least(1),
    "sharding.fsdp_min_mb": _at_least(0),
    "checkpoint.every": _at_least(1),
    "checkpoint.keep": _at_least(1),
    "checkpoint.keep_best": _at_least(0),
    "log.every": _at_least(0),
    "eval.every": _at_least(0),
    "eval.episodes_per_task": _at_least(1),
    "eval.num_worlds": _at_least(1),
}
WORDS = {"model.vision_out_stage": ("final",)}  # non-numeric values a field also takes


def _names() -> dict[str, tuple]:
    """dotted key -> the names its builder accepts (imported lazily: the registries themselves)."""
    from dem_jax.heads import OBJECTIVES
    from dem_jax.heads.transformer import SIZES
    from dem_jax.heads.meanflow import PREDICTIONS
    from dem_jax.language.encoder import KINDS
    from dem_jax.model import DTYPES
    from dem_jax.vision import NAMES as VISION
    return {"data.source": ("lerobot", "synthetic"), "model.vision": VISION, "model.language": KINDS,
            "model.head": tuple(OBJECTIVES), "model.head_size": (*SIZES, "custom"), "model.vision_dtype": tuple(DTYPES),
            "model.head_dtype": tuple(DTYPES), "model.prediction": PREDICTIONS, "model.loss_space": ("u", "x"),
            "model.tangent": ("v", "model"), "optim.schedule": ("cosine", "constant"),
            "eval.compute_dtype": ("", *DTYPES)}


def check_config(config) -> None:
    """Raise :class:`ConfigError` listing every field of ``RULES`` (and cross-field rule) the config breaks."""
    problems = []
    for key, (ok, what) in RULES.items():
        v = get_dotted(config, key, None)
        if v is None or v in WORDS.get(key, ()):
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            words = f" or one of {list(WORDS[key])}" if key in WORDS else ""
            problems.append(f"config.{key}={v!r} must be a finite number{words}")
        elif not ok(v):
            problems.append(f"config.{key}={v!r} {what}")
    import difflib
    for key, allowed in _names().items():
        v = get_dotted(config, key, None)
        if v is not None and v not in allowed:
            near = difflib.get_close_matches(str(v), [str(a) for a in allowed], n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            problems.append(f"config.{key}={v!r} is not one of {list(allowed)}{hint}")
    stage, vision = get_dotted(config, "model.vision_out_stage", None), get_dotted(config, "model.vision", "")
    if isinstance(stage, int) and stage > 4 and not str(vision).startswith("efficientnet"):
        problems.append(f"config.model.vision_out_stage={stage} must be in [1, 4] for {vision}")
    chunk, replan = get_dotted(config, "data.chunk", None), get_dotted(config, "model.replan_every", None)
    if isinstance(chunk, int) and isinstance(replan, int) and replan > chunk >= 1:
        problems.append(f"config.model.replan_every={replan} must be <= config.data.chunk={chunk}")
    total, warmup = get_dotted(config, "total_steps", None), get_dotted(config, "optim.warmup_steps", None)
    if isinstance(total, int) and isinstance(warmup, int) and warmup > total >= 1:
        problems.append(f"config.optim.warmup_steps={warmup} must be <= config.total_steps={total}")
    if problems:
        raise ConfigError("; ".join(problems))
