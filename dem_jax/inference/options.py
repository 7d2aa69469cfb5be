"""The inference speed switches of :class:`dem_jax.policy.Policy`, one frozen dataclass."""
from __future__ import annotations

import dataclasses

from dem_jax.model import DTYPES


@dataclasses.dataclass(frozen=True)
class InferenceOptions:
    """How :meth:`Policy.act` runs (none of it changes the weights; every option gives the same actions up to the
    compute dtype). Defaults: the fastest measured cached call (docs/performance.md, "Inference")."""
    dtype: str = "bfloat16"          # vision + head compute dtype ("bfloat16" | "float32"); weights cast once
    vision_depthwise: str = "taps"   # ConvNeXt 7x7 depthwise: "taps" (fused) | "conv" | "mixed" | "pallas"
    vision_downsample: str = "conv"  # ConvNeXt stem / downsample convs: "conv" (cuDNN on GPU) | "matmul"
    vision_fold: bool = False        # ConvNeXt blocks' LN affine + gamma folded into their matmuls at load
    fast_head: bool = True           # MeanFlow: AdaLN modulations precomputed at load, one K|V matmul for all blocks
    packed_weights: bool = True      # vision/head weights passed as one buffer per dtype (fewer jit arguments;
    #                                  H200 run D: cached call 3.40 -> 2.70 ms, per-step 6.43 -> 4.79 ms)
    packed_max_elems: int | None = None  # with packed_weights: pack only weights of <= this many elements
    language_per_step: bool = False  # the language encoder runs inside the call on token ids (the paper's
    #                                  "per-step" row) instead of cached tokens
    nfe: int | None = None           # sampler steps (None: the config's model.num_sample_steps)

    def __post_init__(self):
        if self.dtype not in DTYPES:
            raise ValueError(f"the compute dtype (compute_dtype) must be one of {sorted(DTYPES)}, got {self.dtype!r}")

    def replace(self, **kw) -> "InferenceOptions":
        return dataclasses.replace(self, **kw)

    @classmethod
    def of_dtype(cls, compute_dtype: str | None) -> "InferenceOptions | None":
        """The fast-path defaults in ``compute_dtype``; None for None / "" (the policy's default: its config's
        ``model.vision_dtype``)."""
        return cls(dtype=compute_dtype) if compute_dtype else None
