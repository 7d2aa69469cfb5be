"""libx264 presets on recorded clips: encode and decode time per frame, bytes per frame, PSNR against the clip.

Each clip (an mp4, e.g. one camera of an episode from `python -m dem_jax.data.collect`) is decoded once, then re-encoded
with every preset at `--crf`, alternating presets over `--repeats` rounds (the timings are of this machine, shared
with whatever else runs):

    python benchmarks/video_presets.py data/kitchen/OpenCabinet/videos/chunk-000/*/episode_00000*.mp4
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from envs.argtypes import int_at_least
from dem_jax.data import video


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("clips", nargs="+", help="mp4 files")
    p.add_argument("--presets", default="veryfast,superfast,ultrafast", help="comma-separated libx264 presets")
    p.add_argument("--crf", type=int_at_least(0, 51), default=video.DEFAULT_CRF)
    p.add_argument("--repeats", type=int_at_least(1), default=3)
    a = p.parse_args(argv)
    a.presets = a.presets.split(",")
    bad = [x for x in a.presets if x not in video.PRESETS]
    if bad:
        p.error(f"unknown preset(s) {bad}; choose from {video.PRESETS}")
    return a


def main(argv=None) -> None:
    a = parse_args(argv)
    presets = a.presets
    clips = [video.decode_video(c) for c in a.clips]
    n = sum(len(c) for c in clips)
    print(f"{len(clips)} clip(s), {n} frames of {clips[0].shape[1]}x{clips[0].shape[2]}, crf {a.crf}")
    rows: dict[str, list] = {k: [] for k in presets}
    with tempfile.TemporaryDirectory() as d:
        for _ in range(a.repeats):
            for preset in presets:
                enc = dec = sq = size = 0.0
                for j, frames in enumerate(clips):
                    path = os.path.join(d, f"{preset}_{j}.mp4")
                    t = time.perf_counter()
                    video.encode_video(path, frames, crf=a.crf, preset=preset)
                    enc += time.perf_counter() - t
                    t = time.perf_counter()
                    back = video.decode_video(path, threads=1)
                    dec += time.perf_counter() - t
                    sq += float(((back.astype(np.float64) - frames) ** 2).sum())
                    size += os.path.getsize(path)
                psnr = 10 * np.log10(255 ** 2 / (sq / (n * clips[0][0].size)))
                rows[preset].append((1e3 * enc / n, 1e3 * dec / n, size / n / 1024, psnr))
    for preset, r in rows.items():
        print(f"{preset:10s} encode ms/frame {' '.join(f'{x[0]:.2f}' for x in r)} | decode ms/frame "
              f"{' '.join(f'{x[1]:.2f}' for x in r)} | {r[0][2]:.1f} KiB/frame | {r[0][3]:.2f} dB vs the clip")


if __name__ == "__main__":
    main()
