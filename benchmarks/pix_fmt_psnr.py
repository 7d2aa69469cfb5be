"""yuv420p against yuv444p on real kitchen renders: PSNR (dB) of the decoded frames against the rendered ones, bytes.

The frames are rendered by the env (the scripted expert acting, both cameras of every world; uint8, never encoded
before), then encoded with each pixel format at ``--crf`` by our VideoEncoder and decoded by our loader's decoder:

    python benchmarks/pix_fmt_psnr.py --task OpenDrawer --resolution 64 --worlds 2 --steps 40

``--frames NPZ`` reuses (or, when missing, saves) the rendered frames: uint8 [W, 2, T, S, S, 3] under "frames".
Prints one JSON line per pixel format (PSNR per camera and overall, KiB per frame) and the difference.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile

import numpy as np

from envs.argtypes import int_at_least
from dem_jax.data import video


def render(task: str, resolution: int, worlds: int, steps: int, seed: int) -> np.ndarray:
    """uint8 [worlds, 2, steps, S, S, 3]: both cameras of ``worlds`` worlds of ``task`` while its expert acts."""
    import jax

    import envs
    env = envs.make(task, num_worlds=worlds, resolution=resolution, render=True)
    try:
        expert = envs.expert(env)
    except (TypeError, ValueError, KeyError):
        expert = envs.expert(task)
    act = jax.jit(expert.act)
    key = jax.random.PRNGKey(seed)
    state = env.reset(key)
    out = []
    for t in range(steps):
        out.append(np.asarray(state.obs["images"]))   # [N, 2, S, S, 3]
        state = env.step(state, act(state, jax.random.fold_in(key, t)))
    return np.stack(out, axis=2)


def psnr_of(frames: np.ndarray, pix_fmt: str, crf: int, path: str) -> tuple[float, float]:
    """(mean squared error, bytes) of ``frames`` [T, S, S, 3] encoded with ``pix_fmt`` and decoded."""
    video.encode_video(path, frames, crf=crf, pix_fmt=pix_fmt)
    back = video.decode_video(path, threads=1)
    return float(((back.astype(np.float64) - frames) ** 2).mean()), os.path.getsize(path)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="OpenDrawer")
    p.add_argument("--resolution", type=int_at_least(8), default=64)
    p.add_argument("--worlds", type=int_at_least(1), default=2)
    p.add_argument("--steps", type=int_at_least(1), default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--crf", type=int_at_least(0, 51), default=video.DEFAULT_CRF)
    p.add_argument("--frames", default=None, help="npz of rendered frames to reuse, or to save them to")
    return p.parse_args(argv)


def main(argv=None) -> None:
    a = parse_args(argv)
    if a.frames and os.path.isfile(a.frames):
        frames = np.load(a.frames)["frames"]
    else:
        frames = render(a.task, a.resolution, a.worlds, a.steps, a.seed)
        if a.frames:
            np.savez_compressed(a.frames, frames=frames)
    n = frames.shape[0] * frames.shape[2]
    rows = {}
    with tempfile.TemporaryDirectory() as d:
        for pix_fmt in video.PIX_FMTS:
            cams, total, size = [], 0.0, 0
            for cam in range(frames.shape[1]):
                mses = [psnr_of(frames[w, cam], pix_fmt, a.crf, os.path.join(d, f"{pix_fmt}_{w}_{cam}.mp4"))
                        for w in range(frames.shape[0])]
                mse = float(np.mean([m for m, _ in mses]))
                cams.append(round(10 * np.log10(255 ** 2 / mse), 2))
                total += mse
                size += sum(b for _, b in mses)
            overall = round(10 * np.log10(255 ** 2 / (total / frames.shape[1])), 2)
            rows[pix_fmt] = overall
            print(json.dumps({"pix_fmt": pix_fmt, "crf": a.crf, "frames": int(n), "size": int(frames.shape[-2]),
                              "psnr_db_per_camera": cams, "psnr_db": overall,
                              "kib_per_frame": round(size / (n * frames.shape[1]) / 1024, 2)}))
    print(json.dumps({"psnr_db_yuv444p_minus_yuv420p": round(rows["yuv444p"] - rows["yuv420p"], 2)}))


if __name__ == "__main__":
    main()
