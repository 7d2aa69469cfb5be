"""Host cost of recording demonstrations: `envs.collect.collect_task` on a zero-cost env, no simulator.

The env returns precomputed frames (a moving gradient, both cameras) at once, so what is timed is what the
collector does on the host per control step and world: video encoding (libx264), the per-world recorders,
parquet and commits. Several tasks at once run in threads as `envs.collect --workers` does. Prints the wall
time, ms per frame (one camera image) of wall time, and each task's `record_s` / `sim_s`.

    python benchmarks/collect_record.py --worlds 64 --resolution 256 --tasks 2 --encoder-threads 1 --encode-threads 2
"""
from __future__ import annotations

import argparse
import functools
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import numpy as np

from dem_jax.argtypes import int_at_least
from dem_jax.data import video, writer
from dem_jax.data.encoder_procs import EncoderProcesses
from dem_jax.data.lerobot import FORMATS
from envs import collect


class FrameEnv:
    """``worlds`` worlds; world i succeeds after 30 + i mod 20 control steps; images [N, 2, S, S, 3] uint8."""

    control_dt = 0.05

    def __init__(self, worlds: int, resolution: int, horizon: int = 60, on_device: bool = False):
        self.n, self.horizon, self.on_device = worlds, horizon, on_device
        base = (np.add.outer(np.arange(resolution), np.arange(resolution)) % 256).astype(np.uint8)
        self.frames = np.stack([np.stack([np.roll(base, t, 0), np.roll(base, 2 * t, 1), base], -1)
                                for t in range(64)])
        self.goal = 30 + np.arange(worlds) % 20

    def _state(self, t: int):
        done = np.full(self.n, t) >= self.goal
        img = np.broadcast_to(self.frames[t % 64], (self.n, 2) + self.frames.shape[1:])
        if self.on_device:  # as a simulator's images are: on the default device (--device-planes)
            import jax
            img = jax.device_put(np.ascontiguousarray(img))
        return SimpleNamespace(obs={"images": img, "state": np.zeros((self.n, 16), np.float32)},
                               reward=done.astype(np.float32), done=done, metrics={"success": done},
                               info={"step": t})

    def reset(self, key):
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
    p.add_argument("--tasks", type=int_at_least(1), default=2, help="tasks recorded at once, one thread each")
    p.add_argument("--encoder-threads", type=int_at_least(0), default=1,
                   help="libx264 threads per encoder (0: libx264's own choice)")
    p.add_argument("--encode-threads", type=int_at_least(1), default=1,
                   help="threads recording a step's worlds in parallel, shared by the tasks (envs.collect "
                        "--encode-threads; 1: one world after another)")
    p.add_argument("--encode-procs", type=int_at_least(0), default=0,
                   help="processes running the encoders (envs.collect --encode-procs; 0: in the recording threads)")
    p.add_argument("--device-planes", action="store_true",
                   help="frames on the default device, converted to YUV planes there (envs.collect --device-planes)")
    p.add_argument("--preset", default="veryfast", choices=video.PRESETS,
                   help="libx264 speed preset (envs.collect --preset)")
    p.add_argument("--format", default="v3.0", choices=FORMATS,
                   help="dataset format (envs.collect --format; v3.0 adds the flush that joins the batch's files)")
    a = p.parse_args(argv)
    if a.encode_procs and a.encoder_threads != 1:
        p.error("--encoder-threads applies to encoders in the recording threads, not with --encode-procs")
    if a.resolution % 2:
        p.error(f"--resolution must be even (H.264 4:2:0), got {a.resolution}")
    return a


def main(argv=None) -> None:
    a = parse_args(argv)
    writer.VideoEncoder = functools.partial(video.VideoEncoder, threads=a.encoder_threads)
    act = lambda state, key: np.zeros((a.worlds, 12), np.float32)  # noqa: E731
    out, summaries = tempfile.mkdtemp(prefix="collect_record_"), []
    pool = ThreadPoolExecutor(a.encode_threads) if a.encode_threads > 1 else None
    procs = EncoderProcesses(a.encode_procs, a.resolution * a.resolution * 3) if a.encode_procs else None

    def one(j: int) -> None:
        env = FrameEnv(a.worlds, a.resolution, on_device=a.device_planes)
        summaries.append(collect.collect_task("OpenDrawer", env, act, f"{out}/{j}", episodes=a.worlds,
                                              resolution=a.resolution, progress=False, encode_pool=pool,
                                              preset=a.preset, device_planes=a.device_planes, encoders=procs,
                                              dataset_format=a.format))

    t0 = time.perf_counter()
    threads = [threading.Thread(target=one, args=(j,)) for j in range(a.tasks)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    if pool is not None:
        pool.shutdown()
    if procs is not None:
        procs.close()
    if len(summaries) != a.tasks:
        raise SystemExit(f"{a.tasks - len(summaries)} task(s) failed (see above)")
    frames = a.tasks * frames_recorded(a.worlds, a.worlds)
    print(f"{a.tasks} task(s) x {a.worlds} worlds at {a.resolution}^2, encoder threads {a.encoder_threads}, "
          f"encode threads {a.encode_threads}, encode procs {a.encode_procs}, preset {a.preset}, {a.format}"
          f"{', device planes' if a.device_planes else ''}: "
          f"wall {wall:.1f} s, {frames} frames, {1e3 * wall / frames:.2f} ms per frame of wall time; "
          f"record_s {[s['record_s'] for s in summaries]}, sim_s {[s['sim_s'] for s in summaries]}")


if __name__ == "__main__":
    main()
