"""envs.view's video writer: an H.264 mp4, or a looping GIF at half the frame rate (no simulator)."""
import imageio.v3 as iio
import numpy as np
from PIL import Image

from envs.view import write_frames


def test_view_writes_mp4_and_looping_gif(tmp_path):
    frames = np.zeros((9, 16, 32, 3), np.uint8)
    frames[:, :, :16, 0] = np.arange(9)[:, None, None] * 25  # a changing left half
    write_frames(str(tmp_path / "a.gif"), frames)
    gif = iio.imread(tmp_path / "a.gif", index=None, plugin="pillow")
    assert gif.shape[:3] == (5, 16, 32)  # frames 0, 2, ..., 8
    assert np.abs(gif[:, 0, 0, 0].astype(int) - [0, 50, 100, 150, 200]).max() <= 3
    with Image.open(tmp_path / "a.gif") as im:
        assert im.info.get("loop") == 0 and im.info.get("duration") == 100
    write_frames(str(tmp_path / "a.mp4"), frames)
    assert iio.imread(tmp_path / "a.mp4", plugin="pyav").shape[:3] == (9, 16, 32)
