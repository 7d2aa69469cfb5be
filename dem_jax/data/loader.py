"""Training batches from one or several LeRobot / Kitchen-Demos datasets.

Sampling (deterministic given ``seed``, independent of worker timing): every epoch visits every
frame of every episode exactly once. Episode order is a permutation drawn from ``(seed, epoch)``;
consecutive groups of ``shard_episodes`` episodes form a *shard*, whose frames are visited in a
permutation drawn from ``(seed, epoch, shard)``. Worker threads decode whole episodes (parquet +
every camera's mp4, resized by libswscale) for the current and the next ``prefetch`` shards, so decoding
overlaps training. Decoded episodes are kept for later epochs up to ``keep_gb`` GB (least recently used
dropped first): a dataset that fits is decoded once, not once per epoch (the README job's 120 episodes
were decoded ~33 times in 5000 steps, a 2-4 s stall at every epoch start). The position (epoch, cursor) is saved
and restored with ``state_dict`` / ``load_state_dict``; the last incomplete batch of an epoch is
dropped.

A batch (numpy)::

    images       uint8   [B, K, S, S, 3]  cameras at frame t (K = len(cameras), 0: scene, 1: wrist)
    state        float32 [B, 16]          state at t (canonical Kitchen-Demos layout)
    actions      float32 [B, H, 12]       actions t..t+H-1, the last action repeated past the end
    action_mask  bool    [B, H]           False where t+h is past the episode end
    task_index   int32   [B]              index into ``loader.instructions``
    instruction  list[str] (B)            the episode's instruction
    task_name    list[str] (B)            the episode's task (its episode row's "task_name" if present)
    episode_index int32  [B]              index into ``loader.episodes``
    frame_index  int32   [B]              t
"""
from __future__ import annotations

import os
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from dem_jax.data.errors import DatasetError
from dem_jax.data.kitchen_demos import DEFAULT_CAMERAS, dataset_task_name, open_dataset
from dem_jax.data.lerobot import ACTION_KEY, STATE_KEY, LeRobotDataset
from dem_jax.data.stats import merge_stats


class DataLoader:
    """Iterator of training batches (see module doc).

    Args:
        datasets: a dataset directory / LeRobotDataset, or a list of them.
        batch_size: B. horizon: H (action chunk length).
        image_size: S (frames resized to S x S); None keeps the stored size (must agree).
        cameras: camera names (modality "video" names or feature keys) in output order.
        seed: sampling seed. num_workers: decode threads.
        shard_episodes: episodes per shard (more = better mixed batches, more memory); None sizes
            shards so that the decoded current + ``prefetch`` shards take about ``cache_gb`` GB.
        prefetch: shards decoded ahead of the current one.
        keep_gb: decoded episodes kept across epochs, in GB of frames (0: decode every epoch anew).
    Raises DatasetError (one line, naming file and field) for missing files or features, an empty dataset, unknown
    cameras, a state / action that is not 16- / 12-D.
    """

    def __init__(self, datasets, batch_size: int, horizon: int = 16, image_size: int | None = None,
                 cameras=DEFAULT_CAMERAS, seed: int = 0, num_workers: int = 2,
                 shard_episodes: int | None = None, prefetch: int = 1, cache_gb: float = 2.0,
                 keep_gb: float = 4.0):
        if isinstance(datasets, (str, os.PathLike, LeRobotDataset)):
            datasets = [datasets]
        self.datasets = [d if isinstance(d, LeRobotDataset) else open_dataset(d) for d in datasets]
        if not self.datasets:
            raise DatasetError("<loader>", "empty dataset: no dataset given")
        if batch_size < 1 or horizon < 1 or (shard_episodes or 1) < 1 or num_workers < 1:
            raise ValueError("DataLoader: batch_size, horizon, shard_episodes, num_workers must be >= 1")
        self.batch_size, self.horizon, self.seed = batch_size, horizon, int(seed)
        self.prefetch = max(0, prefetch)
        self.cameras = list(cameras)
        for d in self.datasets:   # e.g. a dataset lerobot wrote for another robot, without a meta/modality.json
            for key, got, want in zip((STATE_KEY, ACTION_KEY), d.vector_dims(), (16, 12)):
                if got != want:
                    raise DatasetError(d.root / "meta/info.json", f"{got} dims, the loader needs {want} (the "
                                       "PandaOmron layout, docs/kitchen.md; a meta/modality.json can map other "
                                       "vectors onto it)", field=key)
        self._keys = [[d.camera_key(c) for c in self.cameras] for d in self.datasets]
        sizes = {tuple(d.features[k]["shape"][:2]) for d, ks in zip(self.datasets, self._keys) for k in ks}
        if image_size is None:
            if len(sizes) != 1 or len(next(iter(sizes))) != 2 or len(set(next(iter(sizes)))) != 1:
                raise ValueError(f"DataLoader: stored frame sizes {sorted(sizes)} differ or are not "
                                 f"square; pass image_size")
            image_size = next(iter(sizes))[0]
        self.image_size = int(image_size)
        self.instructions: list[str] = []
        index: dict[str, int] = {}
        self._task_maps = []
        for d in self.datasets:
            d.check_files()
            table = np.full(max(d.tasks) + 1 if d.tasks else 1, -1, np.int64)
            for local, text in d.tasks.items():
                table[local] = index.setdefault(text, len(index))
            self._task_maps.append(table)
        self.instructions = sorted(index, key=index.get)
        self.episodes = [(di, i, int(row["length"]), str(row.get("task_name", dataset_task_name(d.root))))
                         for di, d in enumerate(self.datasets) for i, row in enumerate(d.episodes)]
        self._lengths = np.array([e[2] for e in self.episodes], np.int64)
        self.num_frames = int(self._lengths.sum())
        frame_bytes = len(self.cameras) * self.image_size ** 2 * 3
        self._episode_bytes = self._lengths * frame_bytes
        self._keep_bytes = max(0.0, float(keep_gb)) * 1e9
        self._kept: OrderedDict[int, Future] = OrderedDict()  # decoded episodes kept for later epochs (LRU)
        self._kept_total = 0
        self.decoded = 0  # episodes submitted for decoding so far
        if shard_episodes is None:
            per_episode = frame_bytes * self.num_frames / len(self.episodes)
            shard_episodes = max(4, int(cache_gb * 1e9 / ((1 + self.prefetch) * per_episode)))
        self.shard_episodes = int(shard_episodes)
        if self.num_frames < batch_size:
            raise DatasetError(self.datasets[0].root, f"dataset has {self.num_frames} frames, fewer "
                               f"than one batch of {batch_size}")
        self.epoch, self.cursor = 0, 0
        self._pool = ThreadPoolExecutor(num_workers, thread_name_prefix="dem-data")
        self._shards: OrderedDict[tuple[int, int], list[Future]] = OrderedDict()
        self._plan_cache: tuple[int, tuple] | None = None

    # ---- sampling plan ---------------------------------------------------------------------
    @property
    def batches_per_epoch(self) -> int:
        return self.num_frames // self.batch_size

    def _plan(self, epoch: int):
        """(episode order, shard frame offsets [S+1]) of ``epoch``."""
        if self._plan_cache is None or self._plan_cache[0] != epoch:
            order = np.random.default_rng([self.seed, epoch]).permutation(len(self.episodes))
            sizes = [self._lengths[order[s:s + self.shard_episodes]].sum()
                     for s in range(0, len(order), self.shard_episodes)]
            self._plan_cache = (epoch, (order, np.concatenate([[0], np.cumsum(sizes)])))
        return self._plan_cache[1]

    def _shard_frames(self, epoch: int, shard: int) -> tuple[np.ndarray, np.ndarray]:
        """(slot within shard, frame t) of every frame of a shard, in visiting order."""
        order, _ = self._plan(epoch)
        eps = order[shard * self.shard_episodes:(shard + 1) * self.shard_episodes]
        slots = np.concatenate([np.full(self._lengths[e], j) for j, e in enumerate(eps)])
        ts = np.concatenate([np.arange(self._lengths[e]) for e in eps])
        perm = np.random.default_rng([self.seed, epoch, shard]).permutation(len(ts))
        return slots[perm], ts[perm]

    # ---- decoding ----------------------------------------------------------------------------
    def _load_episode(self, e: int) -> dict[str, np.ndarray]:
        di, i, length, _ = self.episodes[e]
        d = self.datasets[di]
        low = d.read_lowdim(i)
        task = self._task_maps[di][low["task_index"]]
        if (task < 0).any():
            raise DatasetError(d.data_path(d.episode_index(i)), "unknown task index", field="task_index")
        frames = [d.read_video(i, k, size=self.image_size) for k in self._keys[di]]
        return {"images": np.stack(frames, axis=1),
                "state": low[STATE_KEY].astype(np.float32),
                "actions": low[ACTION_KEY].astype(np.float32), "task": task.astype(np.int32)}

    def _shard(self, epoch: int, shard: int) -> list[Future]:
        key = (epoch, shard)
        if key not in self._shards:
            order, offsets = self._plan(epoch)
            if shard >= len(offsets) - 1:
                return []
            eps = order[shard * self.shard_episodes:(shard + 1) * self.shard_episodes]
            self._shards[key] = [self._episode(int(e)) for e in eps]
        return self._shards[key]

    def _episode(self, e: int) -> Future:
        """The decode of episode ``e``: a kept one, else a new one (kept while ``keep_gb`` allows)."""
        f = self._kept.get(e)
        if f is not None:
            self._kept.move_to_end(e)
            return f
        f = self._pool.submit(self._load_episode, e)
        self.decoded += 1
        size = int(self._episode_bytes[e])
        if size <= self._keep_bytes:
            self._kept[e] = f
            self._kept_total += size
            while self._kept_total > self._keep_bytes:  # never drops ``e`` itself: it alone fits
                old, _ = self._kept.popitem(last=False)
                self._kept_total -= int(self._episode_bytes[old])
        return f

    def _evict_before(self, key: tuple[int, int]) -> None:
        old = [k for k in self._shards if k < key]
        if not old:  # every step asks; only a shard change has something to drop
            return
        kept = {id(f) for f in self._kept.values()}
        for k in old:
            for f in self._shards.pop(k):
                if id(f) not in kept:
                    f.cancel()

    # ---- iteration ---------------------------------------------------------------------------
    def __iter__(self):
        return self

    def __next__(self) -> dict:
        if self.cursor + self.batch_size > self.num_frames:
            self.epoch, self.cursor = self.epoch + 1, 0
        epoch, start = self.epoch, self.cursor
        order, offsets = self._plan(epoch)
        parts, pos = [], start
        while pos < start + self.batch_size:
            shard = int(np.searchsorted(offsets, pos, side="right") - 1)
            slots, ts = self._shard_frames(epoch, shard)
            take = min(start + self.batch_size, offsets[shard + 1]) - pos
            lo = pos - offsets[shard]
            parts.append((shard, slots[lo:lo + take], ts[lo:lo + take]))
            pos += take
        first = parts[0][0]
        self._evict_before((epoch, first))
        for ahead in range(first, first + len(parts) + self.prefetch):
            self._shard(epoch, ahead)
        batch = self._gather(epoch, order, parts)
        self.cursor = start + self.batch_size
        return batch

    def _gather(self, epoch: int, order: np.ndarray, parts) -> dict:
        b, h, k, s = self.batch_size, self.horizon, len(self.cameras), self.image_size
        out = {"images": np.empty((b, k, s, s, 3), np.uint8), "state": np.empty((b, 16), np.float32),
               "actions": np.empty((b, h, 12), np.float32), "action_mask": np.empty((b, h), bool),
               "task_index": np.empty(b, np.int32), "episode_index": np.empty(b, np.int32),
               "frame_index": np.empty(b, np.int32)}
        names, n = [], 0
        steps = np.arange(h)
        for shard, slots, ts in parts:
            futures = self._shard(epoch, shard)
            for slot, t in zip(slots.tolist(), ts.tolist()):
                ep = futures[slot].result()
                e = int(order[shard * self.shard_episodes + slot])
                length = len(ep["state"])
                idx = t + steps
                out["images"][n] = ep["images"][t]
                out["state"][n] = ep["state"][t]
                out["actions"][n] = ep["actions"][np.minimum(idx, length - 1)]
                out["action_mask"][n] = idx < length
                out["task_index"][n] = ep["task"][t]
                out["episode_index"][n], out["frame_index"][n] = e, t
                names.append(self.episodes[e][3])
                n += 1
        out["instruction"] = [self.instructions[i] for i in out["task_index"].tolist()]
        out["task_name"] = names
        return out

    # ---- checkpointing / stats -------------------------------------------------------------
    def state_dict(self) -> dict:
        """The loader position: {"seed", "epoch", "cursor", "num_frames"} (ints)."""
        return {"seed": self.seed, "epoch": int(self.epoch), "cursor": int(self.cursor),
                "num_frames": self.num_frames}

    def load_state_dict(self, state: dict) -> None:
        """Restore a position saved by ``state_dict`` (same datasets and batch size)."""
        if int(state["num_frames"]) != self.num_frames:
            raise ValueError(f"DataLoader.load_state_dict: saved for {state['num_frames']} frames, "
                             f"these datasets have {self.num_frames}")
        self.seed, self.epoch, self.cursor = int(state["seed"]), int(state["epoch"]), int(state["cursor"])
        self._evict_before((1 << 62, 0))
        self._plan_cache = None

    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        """meta/stats.json of state and action, pooled over the datasets (see stats.merge_stats)."""
        out = {}
        for key in (STATE_KEY, ACTION_KEY):
            parts = []
            for d in self.datasets:
                st = d.stats()
                if st is None or key not in st:
                    raise DatasetError(d.root / "meta/stats.json", "statistics missing (run "
                                       "DatasetWriter.finalize or dem_jax.data.stats)", field=key)
                parts.append(st[key])
            out[key] = merge_stats(parts)
        return out

    def close(self) -> None:
        """Stop the decode threads."""
        self._kept.clear()
        self._evict_before((1 << 62, 0))
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
