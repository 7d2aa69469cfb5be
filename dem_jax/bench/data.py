"""Loader throughput benchmark (prints numbers; no assertions).

    python -m dem_jax.bench.data --size 64 --workers 2
    python -m dem_jax.bench.data --size 256 --workers 2 --episodes 16

Writes a synthetic dataset (two cameras, --episodes x --length frames at --size^2) to a temporary
directory, then times ``DataLoader`` batches of --batch samples (H = --horizon) for --epochs
epochs after a warm-up batch. Each sample decodes two camera frames, so samples/s x 2 is the
decoded frames/s.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from envs.argtypes import float_at_least, int_at_least
from dem_jax.data.loader import DataLoader
from dem_jax.data.synthetic import make_synthetic_dataset
from dem_jax.data.video import auto_pix_fmt


def bench(root: Path, size: int, workers: int, batch: int, horizon: int, epochs: float,
          image_size: int | None, shard_episodes: int | None) -> dict:
    with DataLoader(root, batch_size=batch, horizon=horizon, image_size=image_size, seed=0,
                    num_workers=workers, shard_episodes=shard_episodes, prefetch=1) as dl:
        next(dl)  # warm-up: first shard
        n = max(1, int(epochs * dl.batches_per_epoch))
        t0 = time.perf_counter()
        for _ in range(n):
            next(dl)
        dt = time.perf_counter() - t0
    return {"size": size, "image_size": image_size or size, "workers": workers, "batch": batch,
            "batches": n, "seconds": round(dt, 3), "samples_per_s": round(n * batch / dt, 1)}


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked (a bad value is a usage error, exit 2)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int_at_least(8), default=64, help="stored frame size (px)")
    p.add_argument("--image-size", type=int_at_least(8), default=None, help="loader output size (default: --size)")
    p.add_argument("--workers", type=int_at_least(1), nargs="+", default=[2],
                   help="loader worker counts, timed in turn")
    p.add_argument("--episodes", type=int_at_least(1), default=24)
    p.add_argument("--length", type=int_at_least(1), default=120, help="frames per episode")
    p.add_argument("--batch", type=int_at_least(1), default=64)
    p.add_argument("--horizon", type=int_at_least(1), default=16)
    p.add_argument("--epochs", type=float_at_least(0.0, strict=True), default=1.0)
    p.add_argument("--shard-episodes", type=int_at_least(1), default=None, help="default: sized by cache_gb")
    p.add_argument("--pix-fmt", default="auto", choices=("auto", "yuv420p", "yuv444p"),
                   help="auto: what dem_jax.data.collect writes (yuv420p)")
    return p.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        pix_fmt = args.pix_fmt if args.pix_fmt != "auto" else auto_pix_fmt(args.size)
        make_synthetic_dataset(Path(tmp) / "ds", args.episodes, (args.length, args.length), args.size,
                               pix_fmt=pix_fmt)
        write_s = time.perf_counter() - t0
        print(json.dumps({"wrote_episodes": args.episodes, "pix_fmt": pix_fmt, "frames": args.episodes * args.length,
                          "seconds": round(write_s, 2)}))
        for w in args.workers:
            print(json.dumps(bench(Path(tmp) / "ds", args.size, w, args.batch, args.horizon,
                                   args.epochs, args.image_size, args.shard_episodes)))


if __name__ == "__main__":
    main()
