"""Camera frames -> model-resolution images in [0, 1]."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def preprocess_images(frames, size: int = 256) -> jax.Array:
    """uint8 or [0,1]-float frames ``[..., H, W, 3]`` -> float32 ``[..., size, size, 3]`` in [0, 1].

    uint8 is divided by 255; float input must lie in [0, 1] (tolerance 1e-3, checked when concrete)
    else ``ValueError``. Resizes (squashing, no crop) with antialiased bilinear interpolation only if
    the size differs. Channels-last only: OpenGL renders must be flipped vertically by the caller.
    """
    if size <= 0:
        raise ValueError(f"size must be positive, got {size}")
    x = frames if isinstance(frames, jax.Array) else np.asarray(frames)
    if x.ndim < 3 or x.shape[-1] != 3:
        raise ValueError(f"frames must be [..., H, W, 3] (channels last), got shape {x.shape}")
    if x.dtype == np.uint8:
        x = jnp.asarray(x, jnp.float32) / 255.0
    elif jnp.issubdtype(x.dtype, jnp.floating):
        if not isinstance(x, jax.core.Tracer):
            lo, hi = float(jnp.min(x)), float(jnp.max(x))
            if lo < -1e-3 or hi > 1 + 1e-3:
                raise ValueError(f"float frames must lie in [0, 1], got range [{lo:.4g}, {hi:.4g}]")
        x = jnp.asarray(x, jnp.float32)
    else:
        raise ValueError(f"frames must be uint8 or float in [0, 1], got dtype {x.dtype}")
    h, w = x.shape[-3], x.shape[-2]
    if (h, w) != (size, size):
        x = jax.image.resize(x, x.shape[:-3] + (size, size, 3), "linear", antialias=True)
    return x
