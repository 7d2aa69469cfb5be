"""Host cost of recording demonstrations: `dem_jax.data.collect_loop.collect_env` on a zero-cost env, no simulator.

The env returns precomputed frames (a moving gradient, both cameras) at once, so what is timed is what the
collector does on the host per control step and world: video encoding (libx264), the per-world recorders,
parquet and commits. ``--tasks`` tasks share one batch, as in the collector's mixed form. Prints the wall
time, ms per frame (one camera image) of wall time, and the batch's `record_s` / `sim_s`.

    python benchmarks/collect_record.py --worlds 64 --resolution 256 --tasks 2 --encoder-threads 1 --encode-threads 2
"""
from __future__ import annotations

import argparse
import functools
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import numpy as np

from dem_jax.data import collect_loop, video, writer
from dem_jax.data.lerobot import FORMATS
from envs.argtypes import int_at_least
from envs.paraphrases import load_paraphrases


class FrameEnv:
    """``worlds`` worlds; world i succeeds after 30 + (i // tasks) mod 20 control steps (each task's worlds as one
    task's alone); images [N, 2, S, S, 3] uint8."""

    control_dt = 0.05

    def __init__(self, worlds: int, resolution: int, tasks: int = 1, horizon: int = 60):
        self.n, self.horizon, self.num_worlds = worlds, horizon, worlds
        base = (np.add.outer(np.arange(resolution), np.arange(resolution)) % 256).astype(np.uint8)
        self.frames = np.stack([np.stack([np.roll(base, t, 0), np.roll(base, 2 * t, 1), base], -1)
                                for t in range(64)])
        self.goal = 30 + (np.arange(worlds) // tasks) % 20

    def _state(self, t: int):
        done = np.full(self.n, t) >= self.goal
        img = np.broadcast_to(self.frames[t % 64], (self.n, 2) + self.frames.shape[1:])
        return SimpleNamespace(obs={"images": img, "state": np.zeros((self.n, 16), np.float32)},
                               reward=done.astype(np.float32), done=done, metrics={"success": done},
                               info={"step": t})

    def reset(self, key, task_ids=None):
        return self._state(0)

    def step(self, state, action):
        return self._state(state.info["step"] + 1)

    def instruction(self, state):
        return ["open the drawer"] * self.n


def frames_recorded(worlds: int, episodes: int) -> int:
    """Camera images encoded for one task: each world until its success, both cameras."""
    return int(2 * (30 + np.arange(worlds) % 20)[:episodes].sum())


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worlds", type=int_at_least(1), default=64, help="worlds per task (one batch, all kept)")
    p.add_argument("--resolution", type=int_at_least(16), default=256, help="camera resolution S (S x S, even)")
    p.add_argument("--tasks", type=int_at_least(1), default=2, help="tasks in the one batch (worlds each)")
    p.add_argument("--encoder-threads", type=int_at_least(0), default=1,
                   help="libx264 threads per encoder (0: libx264's own choice)")
    p.add_argument("--encode-threads", type=int_at_least(1), default=1,
                   help="threads recording a step's worlds in parallel (dem_jax.data.collect --encode-threads; "
                        "1: one world after another)")
    p.add_argument("--preset", default="veryfast", choices=video.PRESETS,
                   help="libx264 speed preset (dem_jax.data.collect --preset)")
    p.add_argument("--format", default="v3.0", choices=FORMATS,
                   help="dataset format (dem_jax.data.collect --format; v3.0 adds the flush that joins the batch's files)")
    a = p.parse_args(argv)
    if a.resolution % 2:
        p.error(f"--resolution must be even (H.264 4:2:0), got {a.resolution}")
    return a


def main(argv=None) -> None:
    a = parse_args(argv)
    writer.VideoEncoder = functools.partial(video.VideoEncoder, threads=a.encoder_threads)
    n = a.worlds * a.tasks
    act = lambda state, key: np.zeros((n, 12), np.float32)  # noqa: E731
    tasks = sorted(load_paraphrases())[:a.tasks]
    pool = ThreadPoolExecutor(a.encode_threads) if a.encode_threads > 1 else None
    t0 = time.perf_counter()
    summaries = collect_loop.collect_env(tasks, FrameEnv(n, a.resolution, a.tasks), act,
                                         tempfile.mkdtemp(prefix="collect_record_"), a.worlds, a.resolution,
                                         mixed=True, progress=False, encode_pool=pool, preset=a.preset,
                                         dataset_format=a.format)
    wall = time.perf_counter() - t0
    if pool is not None:
        pool.shutdown()
    frames = a.tasks * frames_recorded(a.worlds, a.worlds)
    print(f"{a.tasks} task(s) x {a.worlds} worlds at {a.resolution}^2, encoder threads {a.encoder_threads}, "
          f"encode threads {a.encode_threads}, preset {a.preset}, {a.format}: "
          f"wall {wall:.1f} s, {frames} frames, {1e3 * wall / frames:.2f} ms per frame of wall time; "
          f"record_s {summaries[0]['record_s']}, sim_s {summaries[0]['sim_s']}")


if __name__ == "__main__":
    main()
