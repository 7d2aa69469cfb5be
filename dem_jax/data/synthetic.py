"""Synthetic kitchen-like episodes (numpy only) for tests and the loader benchmark.

Frames are flat-shaded coloured boxes on a shaded background that move over time (like low-poly
renders); states and actions are smooth random walks with a constant dimension (the control mode).
"""
from __future__ import annotations

import os

import numpy as np

from dem_jax.data.kitchen_demos import DEFAULT_CAMERAS, video_key
from dem_jax.data.writer import DatasetWriter, kitchen_features


def synthetic_frames(rng: np.random.Generator, length: int, size: int, boxes: int = 6) -> np.ndarray:
    """uint8 [T, S, S, 3]: ``boxes`` coloured rectangles drifting over a vertical gradient."""
    yy, xx = np.mgrid[0:size, 0:size] / size
    base = np.array([0.55, 0.5, 0.45]) * (0.6 + 0.4 * yy[..., None])
    pos = rng.uniform(0.0, 0.7, (boxes, 2))
    vel = rng.uniform(-0.004, 0.004, (boxes, 2))
    dims = rng.uniform(0.1, 0.3, (boxes, 2))
    cols = rng.uniform(0.15, 0.85, (boxes, 3))
    out = np.empty((length, size, size, 3), np.uint8)
    for t in range(length):
        f = base.copy()
        for (x0, y0), (w, h), c in zip(pos + t * vel, dims, cols):
            m = (xx >= x0) & (xx < x0 + w) & (yy >= y0) & (yy < y0 + h)
            f[m] = c * (0.75 + 0.25 * xx[m, None])
        out[t] = np.clip(f * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return out


def synthetic_episode(rng: np.random.Generator, length: int, size: int,
                      cameras=DEFAULT_CAMERAS, dtype=np.float32) -> dict[str, np.ndarray]:
    """{video keys: uint8 [T,S,S,3], "observation.state": [T,16], "action": [T,12]} of one episode."""
    ep = {video_key(c): synthetic_frames(rng, length, size) for c in cameras}
    ep["observation.state"] = np.cumsum(rng.normal(0, 0.05, (length, 16)), 0).astype(dtype)
    action = rng.normal(0, 0.3, (length, 12)).astype(dtype)
    action[:, 4] = 0.0  # control_mode: arm mode throughout -> a constant dimension
    ep["action"] = action
    return ep


def make_synthetic_dataset(root: str | os.PathLike, num_episodes: int = 4, length=(12, 20),
                           size: int = 32, seed: int = 0, tasks=("open the drawer", "close the door"),
                           dtype: str = "float32", finalize: bool = True,
                           pix_fmt: str = "yuv420p", dataset_format: str | None = None) -> DatasetWriter:
    """Write ``num_episodes`` synthetic episodes (lengths uniform in ``length``) to ``root`` (``dataset_format``:
    DatasetWriter's, v3.0 by default; with ``finalize=False`` a v3.0 dataset is still flushed, without stats)."""
    rng = np.random.default_rng(seed)
    w = DatasetWriter(root, kitchen_features(size, dtype=dtype, pix_fmt=pix_fmt), dataset_format=dataset_format)
    for e in range(num_episodes):
        t = int(rng.integers(length[0], length[1] + 1))
        w.add_episode(synthetic_episode(rng, t, size, dtype=np.dtype(dtype)), tasks[e % len(tasks)],
                      {"task_name": f"Task{e % len(tasks)}"})
    if finalize:
        w.finalize()
    else:
        w.flush()
    return w
