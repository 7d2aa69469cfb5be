"""Episode videos: both cameras side by side under a title bar holding the instruction (PIL text), MP4.

Frames come from the rollout as uint8 ``[T, 2, S, S, 3]`` (camera 0 scene, 1 wrist). Small renders are
upscaled (nearest neighbour, integer factor) so the composed frame is at least ``min_width`` px wide and
the caption stays legible. The MP4 is H.264 yuv420p via :class:`dem_jax.data.video.VideoEncoder`.
"""
from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from dem_jax.data.video import VideoEncoder

BAR_COLOR = (24, 24, 24)
TEXT_COLOR = (240, 240, 240)


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has no sized default font
        return ImageFont.load_default()


def title_bar(text: str, width: int, font_size: int = 14) -> np.ndarray:
    """uint8 [h, width, 3] dark bar with ``text`` word-wrapped to the width (h fits the lines, even)."""
    font = _font(font_size)
    chars = max(8, int(width / (0.55 * font_size)))
    lines = textwrap.wrap(text, chars) or [""]
    line_h = font_size + 4
    h = line_h * len(lines) + 6
    h += h % 2
    img = Image.new("RGB", (width, h), BAR_COLOR)
    draw = ImageDraw.Draw(img)
    for i, line in enumerate(lines):
        draw.text((4, 3 + i * line_h), line, fill=TEXT_COLOR, font=font)
    return np.asarray(img)


def compose_frames(frames: np.ndarray, caption: str, min_width: int = 512) -> np.ndarray:
    """``frames`` uint8 [T, C, S, S, 3] -> uint8 [T, bar + S*f, C*S*f, 3] (cameras side by side, caption
    bar on top; f = upscale factor so that the width >= ``min_width``; even height and width)."""
    frames = np.asarray(frames)
    if frames.ndim != 5 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 [T, C, H, W, 3], got {frames.dtype} {frames.shape}")
    t, c, h, w, _ = frames.shape
    f = max(1, -(-min_width // (c * w)))
    side = frames.transpose(0, 2, 1, 3, 4).reshape(t, h, c * w, 3)
    if f > 1:
        side = side.repeat(f, axis=1).repeat(f, axis=2)
    hh, ww = side.shape[1:3]
    if hh % 2 or ww % 2:
        side = np.pad(side, ((0, 0), (0, hh % 2), (0, ww % 2), (0, 0)))
    bar = title_bar(caption, side.shape[2])
    return np.concatenate([np.broadcast_to(bar, (t,) + bar.shape), side], axis=1)


def write_episode_video(path: str | Path, frames: np.ndarray, caption: str, fps: float = 20.0,
                        min_width: int = 512, crf: int = 23) -> Path:
    """Write one episode (``frames`` uint8 [T, C, S, S, 3]) as an MP4 with ``caption``; returns the path."""
    video = compose_frames(frames, caption, min_width)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    enc = VideoEncoder(path, video.shape[1], video.shape[2], fps=fps, crf=crf)
    try:
        for frame in video:
            enc.write(np.ascontiguousarray(frame))
    finally:
        enc.close()
    return path


def write_task_videos(video_dir, task: str, out: dict, worlds, instr, control_dt: float) -> list[str]:
    """MP4 of each world in ``worlds`` (its frames up to its episode end) as ``<task>_ep<j>.mp4``; their paths."""
    paths = []
    for j, w in enumerate(worlds):
        frames = out["frames"][: int(out["length"][w]) + 1, w]
        path = Path(video_dir) / f"{task}_ep{j:03d}.mp4"
        write_episode_video(path, frames, instr[w], fps=1.0 / control_dt)
        paths.append(str(path))
    return paths
