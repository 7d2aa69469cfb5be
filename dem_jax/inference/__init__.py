"""Inference-only speed work, apart from the model: what ``Policy`` does with its weights before a call, behind
:class:`dem_jax.policy.InferenceOptions` (whose defaults are the measured winners, docs/performance.md).

* :mod:`~dem_jax.inference.options` — ``InferenceOptions``, the switches (dtype, ConvNeXt form, packing, ...).
* :mod:`~dem_jax.inference.weights` — cast, fold and pack the params once per weight version.
* :mod:`~dem_jax.inference.packing` — one flat buffer per dtype for a params tree (fewer call arguments).
* :mod:`~dem_jax.inference.convnext_fold` — ConvNeXt LayerNorm / layer-scale folded into the adjacent linears.
* :mod:`~dem_jax.inference.convnext_pallas` — a Pallas (Triton) depthwise-conv kernel (GPU, no gradients).
"""
