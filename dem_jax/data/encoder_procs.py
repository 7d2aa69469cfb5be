"""Video encoders that run in worker processes: the collector's recording off the GIL.

``pool = EncoderProcesses(4, frame_bytes=256 * 256 * 3)``; ``enc = pool.encoder(path, h, w, ...)`` has
:class:`~dem_jax.data.video.VideoEncoder`'s interface (``write`` / ``write_planes`` / ``close``) and writes the
same file, but the conversion to YUV and libx264 run in one of ``processes`` Python processes (started with
``python -m dem_jax.data.encoder_procs``; they import no jax). ``write`` checks the frame, copies it into a
slot of that process's shared-memory ring (a file in /dev/shm, ``slots`` frames of ``frame_bytes``) and
returns: the caller's thread spends ~a copy per frame instead of the encode. Each encoder lives in one process,
so its frames are encoded in order; ``close`` waits until the process has flushed and closed the file and
raises what the process met on the way (a ``write`` may also raise it early). Thread-safe: several threads may
write to their encoders at once. A process that dies makes every later call raise :class:`EncoderError`.

Why: in threads, 8 or 16 of a collection's encoders on 16 cores recorded a frame no faster than one per
0.84 ms (H200 host, run J): PyAV holds the GIL for part of each frame.
"""
from __future__ import annotations

import mmap
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
from concurrent.futures import Future
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from dem_jax.data.video import DEFAULT_CRF, VideoEncoder, check_encoder_args, check_frame, planes_shape

_POLL_S = 0.5   # how often a writer waiting for a free slot checks that the process is alive


class EncoderError(RuntimeError):
    """An encoder process failed (its error), or died."""


class _Worker:
    """One encoder process, its command pipe, its shared ring of frame slots and the thread reading its replies."""

    def __init__(self, index: int, slots: int, frame_bytes: int):
        shm_dir = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
        fd, ring_path = tempfile.mkstemp(prefix=f"dem_jax_enc{index}_", dir=shm_dir)
        try:
            os.ftruncate(fd, slots * frame_bytes)
            self.ring = _map(fd, slots, frame_bytes)
        finally:
            os.close(fd)
        self.ring[:] = 0   # touch every page now: a first touch in write() costs ~0.3 ms per 256^2 frame
        cmd_r, cmd_w = os.pipe()
        rep_r, rep_w = os.pipe()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "dem_jax.data.encoder_procs", str(cmd_r), str(rep_w), ring_path,
                 str(slots), str(frame_bytes)], pass_fds=(cmd_r, rep_w), stdin=subprocess.DEVNULL)
        finally:
            os.close(cmd_r)
            os.close(rep_w)
        self.cmd, self.rep = Connection(cmd_w, readable=False), Connection(rep_r, writable=False)
        self.send_lock = threading.Lock()
        self.free: queue.SimpleQueue[int] = queue.SimpleQueue()
        self.pending: dict[int, Future] = {}   # encoder id -> its close
        self.errors: dict[int, str] = {}       # encoder id -> the first error the process reported
        self.dead: str | None = None
        self.open = 0                          # encoders open in this process (placement)
        self._open_lock = threading.Lock()
        try:
            if self.rep.recv() != ("ready",):
                raise EncoderError("encoder process did not start")
        except (EOFError, OSError) as e:
            raise EncoderError(f"encoder process {index} did not start (exit code {self.proc.wait()})") from e
        finally:
            os.unlink(ring_path)   # both sides have it mapped; nothing is left behind on a crash
        for s in range(slots):
            self.free.put(s)
        self.reader = threading.Thread(target=self._read, name=f"encoder-procs-{index}", daemon=True)
        self.reader.start()

    def _read(self) -> None:
        try:
            while True:
                msg = self.rep.recv()
                if msg[0] == "free":
                    self.free.put(msg[1])
                elif msg[0] == "error":
                    self.errors.setdefault(msg[1], msg[2])
                elif msg[0] == "closed":
                    fut = self.pending.pop(msg[1], None) or Future()   # (no one waits: nothing to tell)
                    err = self.errors.pop(msg[1], None) or msg[2]
                    if err:
                        fut.set_exception(EncoderError(err))
                    else:
                        fut.set_result(None)
        except (EOFError, OSError):
            pass
        code = self.proc.wait()
        self.dead = f"encoder process {self.proc.pid} exited with code {code}"
        for fut in list(self.pending.values()):
            if not fut.done():
                fut.set_exception(EncoderError(self.dead))

    def count_open(self, d: int) -> None:
        with self._open_lock:
            self.open += d

    def send(self, msg: tuple) -> None:
        if self.dead:
            raise EncoderError(self.dead)
        try:
            with self.send_lock:
                self.cmd.send(msg)
        except (BrokenPipeError, OSError) as e:   # it died; the reader thread may not have seen it yet
            try:
                code = self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                code = "none yet (its pipe is closed)"
            raise EncoderError(self.dead or f"encoder process {self.proc.pid} exited with code {code}") from e

    def take_slot(self) -> int:
        while True:
            try:
                return self.free.get(timeout=_POLL_S)
            except queue.Empty:
                if self.dead:
                    raise EncoderError(self.dead) from None


class RemoteEncoder:
    """A :class:`~dem_jax.data.video.VideoEncoder` run by an encoder process (see the module doc)."""

    def __init__(self, worker: _Worker, eid: int, height: int, width: int, pix_fmt: str):
        self._w, self._id, self.pix_fmt, self.count = worker, eid, pix_fmt, 0
        self.shape = (height, width, 3)
        self._closed = False

    def _put(self, kind: str, arr: np.ndarray) -> None:
        if self._closed:
            raise ValueError("RemoteEncoder: write after close")
        err = self._w.errors.get(self._id)
        if err:
            raise EncoderError(err)
        slot = self._w.take_slot()
        np.copyto(self._w.ring[slot, :arr.size].reshape(arr.shape), arr)
        self._w.send(("frame", self._id, slot, kind))
        self.count += 1

    def write(self, frame: np.ndarray) -> None:
        """Queue one uint8 [H, W, 3] RGB frame (checked here; encoded in the process)."""
        frame = np.asarray(frame)
        check_frame(frame, self.shape, self.pix_fmt, planes=False)
        self._put("rgb", frame)

    def write_planes(self, planes: np.ndarray) -> None:
        """Queue one frame given as the encoder's planes (:func:`~dem_jax.data.video.rgb_to_planes`)."""
        planes = np.asarray(planes)
        check_frame(planes, self.shape, self.pix_fmt, planes=True)
        self._put("planes", planes)

    def close(self) -> None:
        """Wait until the process has flushed and closed the file (idempotent); raises its error if it met one."""
        if self._closed:
            return
        self._closed = True
        fut = Future()
        self._w.pending[self._id] = fut
        try:
            self._w.send(("close", self._id))
        except EncoderError:
            self._w.pending.pop(self._id, None)
            raise
        finally:
            self._w.count_open(-1)
        fut.result()


class EncoderProcesses:
    """``processes`` encoder processes, each with a ring of ``slots`` frames of at most ``frame_bytes`` bytes.

    ``encoder(...)`` takes VideoEncoder's arguments and places the encoder in the process with the fewest open
    ones. Use as a context manager, or call ``close()`` (stops the processes; open encoders' files are lost).
    """

    def __init__(self, processes: int, frame_bytes: int, slots: int = 64):
        if processes < 1 or frame_bytes < 1 or slots < 1:
            raise ValueError(f"EncoderProcesses: processes, frame_bytes and slots must be >= 1, got "
                             f"{processes}, {frame_bytes}, {slots}")
        self.frame_bytes = int(frame_bytes)
        self._workers: list[_Worker] = []
        self._lock = threading.Lock()
        self._next_id = 0
        try:
            for i in range(processes):
                self._workers.append(_Worker(i, slots, self.frame_bytes))
        except BaseException:
            self.close()
            raise

    @property
    def processes(self) -> int:
        return len(self._workers)

    def encoder(self, path: str | os.PathLike, height: int, width: int, fps: float = 20.0,
                crf: int = DEFAULT_CRF, preset: str = "veryfast", pix_fmt: str = "yuv420p",
                threads: int = 1) -> RemoteEncoder:
        """A RemoteEncoder writing ``path`` (VideoEncoder's arguments, checked here)."""
        check_encoder_args(height, width, preset, pix_fmt)
        if height * width * 3 > self.frame_bytes:
            raise ValueError(f"EncoderProcesses: a {height}x{width} RGB frame needs {height * width * 3} bytes, "
                             f"the slots hold {self.frame_bytes}")
        with self._lock:
            if not self._workers:
                raise EncoderError("EncoderProcesses is closed")
            worker = min((w for w in self._workers if not w.dead), key=lambda w: w.open, default=None)
            if worker is None:
                raise EncoderError(self._workers[0].dead)
            eid, self._next_id = self._next_id, self._next_id + 1
            worker.count_open(1)
        try:
            worker.send(("open", eid, str(path), height, width, float(fps), int(crf), preset, pix_fmt, int(threads)))
        except EncoderError:
            worker.count_open(-1)
            raise
        return RemoteEncoder(worker, eid, height, width, pix_fmt)

    def close(self) -> None:
        """Stop the processes (idempotent)."""
        with self._lock:
            workers, self._workers = self._workers, []
        for w in workers:
            try:
                w.send(("stop",))
            except EncoderError:
                pass
        for w in workers:
            try:
                w.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                w.proc.kill()
                w.proc.wait()
            w.reader.join(timeout=5)
            w.cmd.close()

    def __enter__(self) -> "EncoderProcesses":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _serve(cmd: Connection, rep: Connection, ring: np.ndarray) -> None:
    """The process's loop: open / frame / close commands in order, replies for freed slots and closed files."""
    encoders: dict[int, VideoEncoder] = {}
    failed: set[int] = set()
    rep.send(("ready",))
    while True:
        try:
            msg = cmd.recv()
        except EOFError:   # the parent is gone
            break
        op = msg[0]
        if op == "stop":
            break
        eid = msg[1]
        try:
            if op == "open":
                _, _, path, h, w, fps, crf, preset, pix_fmt, threads = msg
                encoders[eid] = VideoEncoder(Path(path), h, w, fps, crf, preset, pix_fmt, threads=threads)
            elif op == "frame":
                slot, kind = msg[2], msg[3]
                try:
                    enc = encoders.get(eid)   # None: its open failed (reported), the frame is dropped
                    if enc is not None:
                        shape = enc.shape if kind == "rgb" else planes_shape(enc.shape[0], enc.shape[1], enc.pix_fmt)
                        frame = ring[slot, :int(np.prod(shape))].reshape(shape)
                        (enc.write if kind == "rgb" else enc.write_planes)(frame)
                finally:
                    rep.send(("free", slot))
            elif op == "close":
                enc = encoders.pop(eid, None)
                if enc is not None:
                    enc.close()
                rep.send(("closed", eid, None if enc is not None or eid in failed else "encoder was not opened"))
                failed.discard(eid)
        except Exception as e:  # noqa: BLE001 - reported to the parent, which raises it at the encoder's close
            enc = encoders.pop(eid, None)
            failed.add(eid)
            if enc is not None:
                try:
                    enc.close()
                except Exception:  # noqa: BLE001 - the first error is the one reported
                    pass
            rep.send(("error", eid, f"{type(e).__name__}: {e}"))
            if op == "close":
                rep.send(("closed", eid, f"{type(e).__name__}: {e}"))
                failed.discard(eid)
    for enc in encoders.values():
        enc.close()


def _map(fd: int, slots: int, frame_bytes: int) -> np.ndarray:
    """The shared ring of an open file as a plain uint8 [slots, frame_bytes] array (no np.memmap overhead)."""
    return np.frombuffer(mmap.mmap(fd, slots * frame_bytes), np.uint8).reshape(slots, frame_bytes)


def main(argv: list[str]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # a Ctrl-C is the parent's to handle; it closes the pipe
    cmd_fd, rep_fd, ring_path, slots, frame_bytes = argv
    fd = os.open(ring_path, os.O_RDWR)
    try:
        ring = _map(fd, int(slots), int(frame_bytes))
    finally:
        os.close(fd)
    _serve(Connection(int(cmd_fd), writable=False), Connection(int(rep_fd), readable=False), ring)


if __name__ == "__main__":
    main(sys.argv[1:])
