"""A deterministic synthetic batch source (``data.source = "synthetic"``) for tests and the benchmark.

Batches have the loader's layout: ``images uint8 [B, K, S, S, 3]``, ``state float32 [B, 16]``,
``actions float32 [B, H, 12]``, ``action_mask bool [B, H]``, ``task_index int32 [B]``, ``instruction`` list[str].
Batch ``i`` depends only on ``(seed, i, process_index)``, so the position ``i`` is the whole loader state
(``state_dict() == {"position": i}``) and a resumed run sees exactly the batches it would have seen.
Actions are a smooth function of state, task and image brightness, so a model can fit them (loss decreases).
"""
from __future__ import annotations

import numpy as np

TASKS = ("open the left drawer", "close the microwave door", "pick the apple and place it in the bowl",
         "turn on the sink faucet")


class SyntheticSource:
    """Infinite iterator of synthetic batches (see module docstring).

    Args: batch_size (per process), chunk H, image_size S, num_cameras K, num_tasks (<= 4 named, more are
    numbered), state_dim, action_dim, seed, process_index (multi-host: distinct data per process).
    """

    NOISE_POOL = 8  # distinct noise textures per camera (fixed at init; one is picked per sample)

    def __init__(self, batch_size: int, chunk: int, image_size: int, num_cameras: int = 2, num_tasks: int = 2,
                 state_dim: int = 16, action_dim: int = 12, seed: int = 0, process_index: int = 0):
        if min(batch_size, chunk, image_size, num_cameras, num_tasks) < 1:
            raise ValueError("synthetic source sizes must all be >= 1")
        self.batch_size, self.chunk, self.image_size, self.num_cameras = batch_size, chunk, image_size, num_cameras
        self.state_dim, self.action_dim = state_dim, action_dim
        self.seed, self.process_index = seed, process_index
        self.instructions = [TASKS[i] if i < len(TASKS) else f"synthetic task {i}" for i in range(num_tasks)]
        self.position = 0
        w = np.random.default_rng(1234)
        self._w_state = w.normal(size=(state_dim, action_dim)).astype(np.float32) * 0.3
        self._w_task = w.normal(size=(num_tasks, action_dim)).astype(np.float32)
        self._freq = np.linspace(0.5, 2.0, action_dim, dtype=np.float32)
        # image noise: a fixed pool of uint8 textures (+-0.1 of full scale) picked per sample, so a 256^2
        # batch of 64 costs ~20 ms instead of ~1 s of float noise (the loader's rate, not a bottleneck)
        self._noise = w.integers(0, 52, size=(self.NOISE_POOL, num_cameras, image_size, image_size, 3), dtype=np.uint8)

    def batch(self, i: int) -> dict:
        """The ``i``-th batch (pure function of i)."""
        rng = np.random.default_rng([self.seed, i, self.process_index])
        b, h, s, k = self.batch_size, self.chunk, self.image_size, self.num_cameras
        task = rng.integers(0, len(self.instructions), size=b).astype(np.int32)
        state = rng.normal(size=(b, self.state_dim)).astype(np.float32)
        level = rng.uniform(0.2, 0.8, size=(b, 1, 1, 1, 1)).astype(np.float32)
        pick = rng.integers(0, self.NOISE_POOL, size=b)
        # level * 255 - 26 in [25, 178] plus noise in [0, 51]: stays in 0..255 without clipping
        images = self._noise[pick] + np.round(level * 255 - 26).astype(np.uint8)
        tt = np.arange(h, dtype=np.float32)[None, :, None] / max(h, 1)
        base = state @ self._w_state + self._w_task[task] + 2.0 * (level[:, 0, 0, 0] - 0.5)
        actions = (base[:, None, :] * np.cos(self._freq[None, None] * tt)).astype(np.float32)
        mask = np.ones((b, h), bool)
        return {"images": images, "state": state, "actions": actions, "action_mask": mask,
                "task_index": task, "instruction": [self.instructions[t] for t in task]}

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        out = self.batch(self.position)
        self.position += 1
        return out

    def state_dict(self) -> dict:
        return {"position": self.position}

    def load_state_dict(self, state: dict) -> None:
        self.position = int(state["position"])

    def stats(self, num_batches: int = 8) -> dict:
        """LeRobot-style ``{"observation.state": {"mean","std"}, "action": {...}}`` over the first batches."""
        bs = [self.batch(i) for i in range(num_batches)]
        st = np.concatenate([x["state"] for x in bs])
        ac = np.concatenate([x["actions"].reshape(-1, self.action_dim) for x in bs])
        return {"observation.state": {"mean": st.mean(0).tolist(), "std": st.std(0, ddof=1).tolist()},
                "action": {"mean": ac.mean(0).tolist(), "std": ac.std(0, ddof=1).tolist()}}
