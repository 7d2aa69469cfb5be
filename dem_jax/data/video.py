"""MP4 (H.264, yuv420p) encode/decode of uint8 RGB frame stacks with PyAV.

Frames are ``uint8 [T, H, W, 3]`` RGB. H and W must be even (4:2:0 chroma has one sample per 2 x 2 pixels; odd
sizes are refused). Encoding uses libx264 with a constant rate factor (``crf``; lower = better) and no B-frames, so
frame ``i`` of the file is frame ``i`` of the input. The default pixel format is ``yuv420p`` (H.264 High profile,
which browsers and every LeRobot decoder play); ``yuv444p`` (High 4:4:4 Predictive) keeps more chroma at 64 px but
browsers often cannot play it (docs/data.md, "Video"). :func:`concat_videos` joins episodes' files into one (LeRobot
v3.0 layout) without re-encoding; :func:`decode_video` decodes a whole file or one episode's time span of it.
"""
from __future__ import annotations

import os
from fractions import Fraction

import av
import numpy as np
from av.video.reformatter import Interpolation


from dem_jax.data.errors import DatasetError

DEFAULT_CRF = 10
PIX_FMTS = ("yuv420p", "yuv444p")
DEFAULT_PIX_FMT = "yuv420p"
#: libx264's speed presets, fastest first. "veryfast" is the default; "ultrafast" records a 256^2 render in 35-50 %
#: less host time and decodes faster, in ~1.9x the bytes at the same crf (docs/data.md, `--preset`).
PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow", "placebo")


def _sws_flag(name: str, value: int):
    """A libswscale flag: PyAV's Interpolation member, or libswscale's value of it where PyAV has no member (PyAV
    < 16, e.g. the 15.x that lerobot 0.4 pins, takes the int as it is)."""
    return getattr(Interpolation, name, value)


_ACCURATE_RND = _sws_flag("ACCURATE_RND", 0x40000)
_TO_YUV = Interpolation.AREA | _ACCURATE_RND | _sws_flag("FULL_CHR_H_INP", 0x4000)
# yuv -> rgb: the fastest conversion that keeps the PSNR of the accurate one (measured).
_TO_RGB = {"yuv420p": Interpolation.FAST_BILINEAR}
_TO_RGB_DEFAULT = Interpolation.BILINEAR | _sws_flag("FULL_CHR_H_INT", 0x2000)


def auto_pix_fmt(resolution: int) -> str:
    """The pixel format of the collector's "auto": ``DEFAULT_PIX_FMT`` (yuv420p) at every size. Raises ValueError
    for an odd ``resolution`` (4:2:0 needs even frame sizes), before any env is built or frame rendered."""
    if int(resolution) % 2:
        raise ValueError(f"resolution {resolution} is odd: H.264 {DEFAULT_PIX_FMT} needs an even frame size")
    return DEFAULT_PIX_FMT


def check_encoder_args(height: int, width: int, preset: str, pix_fmt: str) -> None:
    """Raises ValueError unless a VideoEncoder can take these: a known pix_fmt and preset, even H and W."""
    if pix_fmt not in PIX_FMTS:
        raise ValueError(f"VideoEncoder: pix_fmt must be one of {PIX_FMTS}, got {pix_fmt!r}")
    if preset not in PRESETS:
        raise ValueError(f"VideoEncoder: preset must be one of libx264's {PRESETS}, got {preset!r}")
    if height % 2 or width % 2:
        raise ValueError(f"VideoEncoder: H and W must be even, got {height}x{width}")


def check_frame(frame: np.ndarray, shape: tuple[int, int, int]) -> None:
    """Raises ValueError unless ``frame`` is a uint8 RGB frame of ``shape`` [H, W, 3]."""
    if frame.dtype != np.uint8 or frame.shape != tuple(shape):
        raise ValueError(f"VideoEncoder: frame must be uint8 {list(shape)}, got {frame.dtype} {list(frame.shape)}")


class VideoEncoder:
    """Streaming H.264 MP4 writer: ``enc = VideoEncoder(path, h, w); enc.write(frame); enc.close()``.

    Frames are uint8 [H, W, 3] RGB; ``pix_fmt`` is "yuv420p" (the LeRobot / Kitchen-Demos default)
    or "yuv444p" (no chroma subsampling: higher fidelity on small, saturated renders). ``threads``:
    libx264's threads per encoder; 1 by default, since a collection keeps one encoder per world and
    camera open at once (256 for 128 worlds), where libx264's own choice (0: 1.5 x the cores, each)
    would start thousands of threads.
    """

    def __init__(self, path: str | os.PathLike, height: int, width: int, fps: float = 20.0,
                 crf: int = DEFAULT_CRF, preset: str = "veryfast", pix_fmt: str = "yuv420p",
                 threads: int = 1):
        check_encoder_args(height, width, preset, pix_fmt)
        self.shape, self.pix_fmt, self.count = (height, width, 3), pix_fmt, 0
        rate = Fraction(fps).limit_denominator(1000)
        self._container = av.open(str(path), mode="w", format="mp4")
        self._stream = self._container.add_stream("libx264", rate=rate)
        self._stream.width, self._stream.height, self._stream.pix_fmt = width, height, pix_fmt
        self._stream.options = {"crf": str(crf), "preset": preset, "bf": "0", "g": "30", "threads": str(threads)}
        self._stream.codec_context.time_base = Fraction(1, 1) / rate

    def write(self, frame: np.ndarray) -> None:
        """Append one uint8 [H, W, 3] RGB frame."""
        check_frame(frame, self.shape)
        self._encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24").reformat(
            format=self.pix_fmt, interpolation=_TO_YUV))

    def _encode(self, vf) -> None:
        vf.pts = self.count
        self.count += 1
        for packet in self._stream.encode(vf):
            self._container.mux(packet)

    def close(self) -> None:
        """Flush the encoder and close the file (idempotent)."""
        if self._container is None:
            return
        if self.count:
            for packet in self._stream.encode():
                self._container.mux(packet)
        self._container.close()
        self._container = None


def encode_video(path: str | os.PathLike, frames: np.ndarray, fps: float = 20.0,
                 crf: int = DEFAULT_CRF, preset: str = "veryfast", pix_fmt: str = "yuv420p") -> None:
    """Write ``frames`` (uint8 [T,H,W,3] RGB) to ``path`` as H.264 MP4 at ``fps`` (see VideoEncoder)."""
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or not len(frames):
        raise ValueError(f"encode_video: frames must be uint8 [T>0,H,W,3], got {frames.dtype} "
                         f"{frames.shape}")
    enc = VideoEncoder(path, frames.shape[1], frames.shape[2], fps, crf, preset, pix_fmt)
    try:
        for f in frames:
            enc.write(f)
    finally:
        enc.close()


def decode_video(path: str | os.PathLike, size: int | None = None, threads: int = 0,
                 span: tuple[float, float, float] | None = None) -> np.ndarray:
    """Decode every frame of ``path`` (or of one episode's time span) to uint8 [T, H, W, 3] RGB.

    Args:
        size: if given and different from the stored resolution, frames are resized to size x size by
            libswscale (area interpolation when shrinking, bicubic when enlarging).
        threads: libavcodec decoder threads (0: let FFmpeg choose, 1: single thread).
        span: ``(from_s, to_s, fps)``: only the frames whose presentation time t (s) lies in
            [from_s, to_s) to within half a frame (LeRobot v3.0's videos/<key>/from_timestamp, to_timestamp);
            decoding starts at the keyframe at or before from_s.
    Raises:
        DatasetError: the file is missing or cannot be decoded, or the span holds no frame.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise DatasetError(path, "video file is missing")
    try:
        with av.open(path) as container:
            stream = container.streams.video[0]
            if threads != 1:
                stream.thread_type = "AUTO"
            if threads > 1:
                stream.thread_count = threads
            lo = hi = None
            if span is not None:
                half = 0.5 / float(span[2])
                lo, hi = float(span[0]) - half, float(span[1]) - half
                if span[0] > 0:
                    container.seek(int(max(lo, 0.0) / stream.time_base), stream=stream, backward=True)
            out = []
            for frame in container.decode(stream):
                if lo is not None:
                    t = float(frame.pts * stream.time_base)
                    if t < lo:
                        continue
                    if t >= hi:
                        break
                if size is not None and (frame.width != size or frame.height != size):
                    interp = Interpolation.AREA if size < frame.width else Interpolation.BICUBIC
                    out.append(frame.to_ndarray(width=size, height=size, format="rgb24",
                                                interpolation=interp | _ACCURATE_RND))
                else:
                    out.append(frame.to_ndarray(format="rgb24", interpolation=_TO_RGB.get(
                        frame.format.name, _TO_RGB_DEFAULT)))
    except (av.error.FFmpegError, IndexError) as e:
        raise DatasetError(path, f"cannot decode video: {e}") from e
    if not out:
        raise DatasetError(path, "video has no frames" if span is None else
                           f"no frame in its span {span[0]:.4f}-{span[1]:.4f} s")
    return np.stack(out)


def video_signature(path: str | os.PathLike) -> tuple:
    """What files must share to be joined by :func:`concat_videos` without re-encoding: (codec, width, height,
    pix_fmt, time_base, extradata) of the first video stream (libx264's SPS / PPS differ across presets)."""
    with av.open(str(path)) as c:
        return _signature(c.streams.video[0])


def _signature(stream) -> tuple:
    cc = stream.codec_context
    return cc.name, cc.width, cc.height, cc.pix_fmt, stream.time_base, bytes(cc.extradata or b"")


def concat_videos(inputs: list, output: str | os.PathLike) -> list[tuple[float, float]]:
    """Join mp4 files (one episode each, same :func:`video_signature`) into ``output`` by copying their packets.

    Each file's timestamps are shifted to start where the previous one's last frame ends, so frame i of input k is
    at ``spans[k][0] + i / fps`` in the output and decodes to the same pixels as in its own file. Returns the
    ``(from_s, to_s)`` span of every input in the output, in seconds. Raises ValueError for differing signatures.
    """
    if not inputs:
        raise ValueError("concat_videos: no input files")
    container = av.open(str(output), mode="w", format="mp4", options={"movflags": "faststart"})
    spans, offset, ostream, first = [], 0, None, None
    try:
        for path in inputs:
            with av.open(str(path)) as inp:
                stream = inp.streams.video[0]
                first = first or _signature(stream)
                if _signature(stream) != first:
                    raise ValueError(f"concat_videos: {path} was encoded differently from {inputs[0]}")
                if ostream is None:
                    ostream = container.add_stream_from_template(stream)
                    ostream.time_base = stream.time_base
                packets = [p for p in inp.demux(stream) if p.dts is not None]
                if not packets:
                    raise ValueError(f"concat_videos: {path} has no frames")
                start = min(p.pts for p in packets)
                end = max(p.pts + p.duration for p in packets)
                for p in packets:
                    p.pts, p.dts = p.pts + offset - start, p.dts + offset - start
                    p.stream = ostream
                    container.mux(p)
                tb = stream.time_base
                spans.append((float(offset * tb), float((offset + end - start) * tb)))
                offset += end - start
    finally:
        container.close()
    return spans


def video_info(height: int, width: int, fps: float, pix_fmt: str = "yuv420p") -> dict:
    """The LeRobot (v2.1 and v3.0) ``info`` block of a video feature in meta/info.json."""
    return {"video.height": int(height), "video.width": int(width), "video.codec": "h264",
            "video.pix_fmt": pix_fmt, "video.is_depth_map": False, "video.fps": float(fps),
            "video.channels": 3, "has_audio": False}
