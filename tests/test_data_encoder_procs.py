"""dem_jax.data.encoder_procs: video encoders in worker processes write VideoEncoder's files, check frames where
they are written, and surface a process's error or death instead of hanging."""
import os
import threading

import numpy as np
import pytest

from dem_jax.data.encoder_procs import EncoderError, EncoderProcesses
from dem_jax.data.video import VideoEncoder, planes_shape


def _frames(n=12, size=32, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def _local(path, frames, pix_fmt="yuv420p", planes=False, size=None):
    size = size or frames.shape[1]
    enc = VideoEncoder(path, size, size, pix_fmt=pix_fmt)
    for f in frames:
        enc.write_planes(f) if planes else enc.write(f)
    enc.close()
    return path.read_bytes()


@pytest.mark.parametrize("pix_fmt", ["yuv420p", "yuv444p"])
def test_files_are_those_of_a_video_encoder_from_several_threads(tmp_path, pix_fmt):
    """6 encoders written from 3 threads at once through 2 processes with 3 slots each (writers wait for slots):
    every file equals VideoEncoder's, byte for byte, for RGB frames and for planes."""
    shape = planes_shape(32, 32, pix_fmt)
    clips = [_frames(seed=i) for i in range(6)]
    planes = np.random.default_rng(9).integers(0, 256, (12, *shape), dtype=np.uint8)
    with EncoderProcesses(2, 32 * 32 * 3, slots=3) as pool:
        encs = [pool.encoder(tmp_path / f"r{i}.mp4", 32, 32, pix_fmt=pix_fmt) for i in range(6)]
        p_enc = pool.encoder(tmp_path / "p.mp4", 32, 32, pix_fmt=pix_fmt)

        def write(i):
            for f in clips[i]:
                encs[i].write(f)
            encs[i].close()
        threads = [threading.Thread(target=lambda j=j: [write(i) for i in range(j, 6, 3)]) for j in range(3)]
        for t in threads:
            t.start()
        for p in planes:
            p_enc.write_planes(p)
        p_enc.close()
        for t in threads:
            t.join()
    for i in range(6):
        assert (tmp_path / f"r{i}.mp4").read_bytes() == _local(tmp_path / f"l{i}.mp4", clips[i], pix_fmt), i
    assert (tmp_path / "p.mp4").read_bytes() == _local(tmp_path / "lp.mp4", planes, pix_fmt, planes=True, size=32)


def test_bad_input_is_refused_where_it_is_written(tmp_path):
    with pytest.raises(ValueError, match="processes, frame_bytes and slots"):
        EncoderProcesses(0, 100)
    with EncoderProcesses(1, 16 * 16 * 3, slots=2) as pool:
        with pytest.raises(ValueError, match="slots hold"):
            pool.encoder(tmp_path / "big.mp4", 32, 32)
        with pytest.raises(ValueError, match="preset"):
            pool.encoder(tmp_path / "x.mp4", 16, 16, preset="fastest")
        enc = pool.encoder(tmp_path / "a.mp4", 16, 16)
        with pytest.raises(ValueError, match=r"uint8 \[16, 16, 3\]"):
            enc.write(np.zeros((16, 16, 3), np.float32))
        with pytest.raises(ValueError, match="planes must be uint8"):
            enc.write_planes(np.zeros((16, 16, 3), np.uint8))
        enc.write(_frames(1, 16)[0])
        enc.close()
        enc.close()   # idempotent
        with pytest.raises(ValueError, match="after close"):
            enc.write(_frames(1, 16)[0])
    with pytest.raises(EncoderError, match="closed"):
        pool.encoder(tmp_path / "b.mp4", 16, 16)


def test_a_process_error_surfaces_at_close_and_others_go_on(tmp_path):
    """An encoder whose file cannot be opened (no such directory) raises its error at close; the process's other
    encoders keep working."""
    frames = _frames(4, 16)
    with EncoderProcesses(1, 16 * 16 * 3, slots=2) as pool:
        bad = pool.encoder(tmp_path / "missing" / "x.mp4", 16, 16)
        good = pool.encoder(tmp_path / "g.mp4", 16, 16)
        for f in frames:
            good.write(f)
        with pytest.raises(EncoderError, match="No such file"):
            for f in frames:
                bad.write(f)
            bad.close()
        good.close()
    assert (tmp_path / "g.mp4").read_bytes() == _local(tmp_path / "l.mp4", frames)


def test_a_dead_process_raises_instead_of_hanging(tmp_path):
    """A killed process (slots all taken, so a writer waits on it) turns every later call into EncoderError naming
    its exit; closing the pool leaves no process and no shared-memory file."""
    shm = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
    pool = EncoderProcesses(1, 16 * 16 * 3, slots=2)
    enc = pool.encoder(tmp_path / "a.mp4", 16, 16)
    enc.write(_frames(1, 16)[0])
    proc = pool._workers[0].proc
    proc.kill()
    proc.wait()
    with pytest.raises(EncoderError, match="exited with code"):
        for f in _frames(8, 16):
            enc.write(f)
        enc.close()
    with pytest.raises(EncoderError, match="exited with code"):
        pool.encoder(tmp_path / "b.mp4", 16, 16)
    pool.close()
    assert proc.poll() is not None
    if shm:
        assert not {n for n in os.listdir("/dev/shm") if n.startswith("dem_jax_enc")} - shm
