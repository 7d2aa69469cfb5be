"""A policy's inference weights, prepared once when the weights are loaded (never inside the jitted call).

``prepare(params, options, model, nfe) -> dict`` returns ``params`` with

- ``vision`` / ``head`` cast to ``options.dtype`` (one convert kernel per weight fewer per call and
  half the weight bytes read in bf16; the numbers are those of flax's own cast to the compute dtype),
  the vision tower first folded (:func:`dem_jax.vision.fold_convnext`) when ``vision_module`` is the folded
  ConvNeXt (``options.vision_fold``);
- ``head_fast`` with ``options.fast_head`` (MeanFlow heads): the AdaLN modulations of the sampler's fixed
  ``(r, t)`` steps and the blocks' K|V kernels side by side (:func:`dem_jax.heads.transformer.inference_constants`);
- ``language`` in the encoder's own compute dtype when the tower runs inside the call (``options.language_per_step``
  or a fine-tuned tower).

``pack_call(prepared, options) -> (buffers, layout)`` packs what the per-call program reads into one buffer
per dtype (:mod:`dem_jax.inference.packing`; ``options.packed_max_elems`` keeps large leaves separate).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from dem_jax.heads.meanflow import sample_times
from dem_jax.heads.transformer import inference_constants
from dem_jax.model import dtype
from dem_jax.inference.packing import pack
from dem_jax.inference.convnext_fold import fold_convnext


def cast_floating(tree: Any, dtype) -> Any:
    """Floating leaves of ``tree`` cast to ``dtype``; integer / bool leaves unchanged."""
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def prepare(params: dict, options, model, nfe: int) -> dict:
    """``params {"vision", "head", ["language"]}`` -> the same dict plus the prepared entries (see the module
    docstring). ``options``: :class:`dem_jax.policy.InferenceOptions`; ``model``: the inference
    :class:`dem_jax.model.DEMModel` (its vision module says whether to fold); ``nfe``: the sampler's steps."""
    dt = dtype(options.dtype)
    fold = getattr(model.vision.module, "folded", False) and "vision" in params
    src = {**params, "vision": fold_convnext(params["vision"])} if fold else params
    out = {k: cast_floating(v, dt) for k, v in src.items() if k in ("vision", "head")}
    if options.fast_head and "head" in params and model.objective.name == "meanflow":
        out["head_fast"] = inference_constants(model.head, params["head"], sample_times(nfe), dt)
    if options.language_per_step or "language" in params:
        ldt = getattr(model.language.module, "dtype", None) or jnp.float32
        out["language"] = cast_floating(params.get("language", model.language.params), ldt)
    return {**params, **out}


def pack_call(prepared: dict, options) -> tuple[dict, tuple]:
    """The per-call weights of ``prepared`` (vision, head, head_fast, an in-call language tower) -> (buffers,
    layout) of :func:`dem_jax.inference.packing.pack`."""
    names = ("vision", "head", "head_fast", "language")
    return pack({k: prepared[k] for k in names if k in prepared}, options.packed_max_elems)
