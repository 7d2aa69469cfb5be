"""Expert rollout video (scene | wrist side by side) and a PNG grid of 8 random kitchens.

    python -m envs.view --task OpenDrawer --seed 0 --out docs/media/open_drawer.mp4
    python -m envs.view --task OpenDrawer --seed 0 --out docs/media/open_drawer.gif   # loops; shows inline on GitHub
    python -m envs.view --grid docs/media/kitchens.png --seed 0
"""
from __future__ import annotations

import argparse

import envs  # noqa: F401  (configures XLA before jax)
import imageio.v2 as imageio
import imageio.v3 as iio
import jax
import numpy as np

from envs.argtypes import int_at_least, parsed_tasks


def write_frames(out: str, frames: np.ndarray, fps: int = 20) -> None:
    """Frames uint8 ``[T, H, W, 3]`` at ``fps`` as an H.264 mp4, or, for a ``.gif`` path, as a looping GIF at
    ``fps / 2`` (every second frame: half the frames, still smooth at 20 Hz control)."""
    if str(out).lower().endswith(".gif"):
        iio.imwrite(out, frames[::2], duration=round(2000 / fps), loop=0, plugin="pillow")
    else:
        iio.imwrite(out, frames, fps=fps, codec="libx264", plugin="pyav")


def rollout_video(task: str, seed: int, out: str, resolution: int = 128, max_steps: int = 300,
                  tail: int = 10) -> dict:
    """Writes an mp4 (20 fps) or GIF (:func:`write_frames`) of one expert episode; returns {"success", "steps"}."""
    env = envs.make(task, num_worlds=1, resolution=resolution, render=True)
    ex = envs.expert(env)
    s = env.reset(jax.random.PRNGKey(seed))
    rng = jax.random.PRNGKey(seed + 1)
    frames, after = [], 0
    for _ in range(min(max_steps, env.horizon)):
        img = np.asarray(s.obs["images"][0])
        frames.append(np.concatenate([img[0], img[1]], axis=1))
        rng, k = jax.random.split(rng)
        s = env.step(s, ex.act(s, k))
        if bool(s.metrics["success_ever"][0]):
            after += 1
            if after > tail:
                break
    write_frames(out, np.stack(frames))
    return dict(success=bool(s.metrics["success_ever"][0]), steps=len(frames),
                instruction=env.instruction(s)[0])


def kitchen_grid(out: str, seed: int, resolution: int = 128, n: int = 8) -> None:
    """PNG grid (2 rows) of the scene camera over n random kitchens."""
    env = envs.make(list(envs.TASKS), num_worlds=n, resolution=resolution, render=True)
    s = env.reset(jax.random.PRNGKey(seed))
    img = np.asarray(s.obs["images"][:, 0])
    rows = [np.concatenate(list(img[r * (n // 2):(r + 1) * (n // 2)]), axis=1) for r in range(2)]
    imageio.imwrite(out, np.concatenate(rows, axis=0))


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked (a bad value or task name is a usage error, exit 2); nothing is built."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--task")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="episode video: .mp4 (20 fps) or .gif (10 fps, loops)")
    p.add_argument("--grid")
    p.add_argument("--resolution", type=int_at_least(8), default=128, help="camera resolution S (S x S px)")
    a = p.parse_args(argv)
    if not (a.task and a.out) and not a.grid:
        p.error("give --task and --out, and/or --grid")
    if a.task:
        parsed_tasks(p, [a.task], envs.TASKS)
    return a


def main(argv=None):
    a = parse_args(argv)
    if a.task and a.out:
        print(rollout_video(a.task, a.seed, a.out, a.resolution))
    if a.grid:
        kitchen_grid(a.grid, a.seed, a.resolution)
        print("wrote", a.grid)


if __name__ == "__main__":
    main()
