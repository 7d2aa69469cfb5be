"""A policy's inference weights, prepared once when the weights are loaded (never inside the jitted call).

``prepare(params, config, vision_module, head, language) -> dict`` returns ``params`` with

- ``vision`` / ``head`` cast to ``config.inference_dtype`` (one convert kernel per weight fewer per call and
  half the weight bytes read in bf16; the numbers are those of flax's own cast to the compute dtype),
  the vision tower first folded (:func:`dem_jax.vision.fold_convnext`) when ``vision_module`` is the folded
  ConvNeXt (``config.vision_fold``);
- ``head_fast`` with ``config.fast_head``: the AdaLN modulations of the sampler's fixed ``(r, t)`` steps
  and the blocks' K|V kernels side by side (:func:`dem_jax.heads.transformer.inference_constants`);
- ``language`` in the encoder's own compute dtype with ``config.language_per_step``.

``pack_call(prepared, config) -> (buffers, layout)`` packs what the per-call program reads into one buffer
per dtype (:mod:`dem_jax.packing`; ``config.packed_max_elems`` keeps large leaves separate).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from dem_jax.heads.meanflow import sample_times
from dem_jax.heads.transformer import inference_constants
from dem_jax.packing import pack
from dem_jax.vision import fold_convnext

#: compute-dtype names of the configs (``PolicyConfig.inference_dtype``, ``evaluate.py --compute-dtype``)
DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def dtype(name: str):
    """``"float32"`` | ``"bfloat16"`` -> the jnp dtype; a clear ``ValueError`` for another name."""
    if name in DTYPES:
        return DTYPES[name]
    raise ValueError(f"unknown dtype {name!r}; expected one of {sorted(DTYPES)}")


def cast_floating(tree: Any, dtype) -> Any:
    """Floating leaves of ``tree`` cast to ``dtype``; integer / bool leaves unchanged."""
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def prepare(params: dict, config, vision_module, head, language=None) -> dict:
    """``params {"vision", "head", ["language"]}`` -> the same dict plus the prepared entries (see the module
    docstring). ``config`` is a :class:`dem_jax.policy.PolicyConfig`; ``head`` the float32 head module."""
    dt = dtype(config.inference_dtype)
    fold = getattr(vision_module, "folded", False) and "vision" in params
    src = {**params, "vision": fold_convnext(params["vision"])} if fold else params
    out = {k: cast_floating(v, dt) for k, v in src.items() if k in ("vision", "head")}
    if config.fast_head and "head" in params:
        out["head_fast"] = inference_constants(head, params["head"], sample_times(config.nfe), dt)
    if config.language_per_step and language is not None:
        ldt = getattr(language.module, "dtype", None) or jnp.float32
        out["language"] = cast_floating(params.get("language", language.params), ldt)
    return {**params, **out}


def pack_call(prepared: dict, config) -> tuple[dict, tuple]:
    """The per-call weights of ``prepared`` (vision, head, head_fast, per-step language) -> (buffers, layout)
    of :func:`dem_jax.packing.pack`."""
    names = ("vision", "head", "head_fast") + (("language",) if config.language_per_step else ())
    return pack({k: prepared[k] for k in names if k in prepared}, config.packed_max_elems)
