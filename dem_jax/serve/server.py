"""The websocket policy server: openpi's protocol in front of a :class:`~dem_jax.serve.batching.BatchedPolicy`.

Protocol (what ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` speaks): on connect the server sends
one binary msgpack message, the metadata dict; then, per request, the client sends an observation (binary msgpack)
and gets back ``{"actions": float32 [chunk, action_dim], "server_timing": {...}, "seed": int}``. An observation
the server cannot run gets a text message (``invalid observation: ...``, one line; the client raises it as a
``RuntimeError``) and the connection is closed (1007); a failure inside the policy call sends the traceback as
text and closes with 1011. The server keeps serving other and new connections. ``GET /healthz`` answers 200.

Batching: requests are queued as they arrive; the batcher takes the oldest and waits up to ``batch_wait_ms`` (from
its arrival) for more, but never longer than it takes every open connection to have one queued (each connection
has at most one request in flight, so a lone client never waits), up to ``max_batch``; the batch runs as one call
in a single worker thread (jax calls never overlap) while the event loop keeps reading the next requests.

``server_timing`` (ms unless named): ``infer_ms`` (the batched call: noise draw, policy program, transfer back),
``queue_ms`` (request decoded -> its batch started), ``batch_size`` / ``padded_batch`` (requests in the call and
the size it ran at), ``prev_total_ms`` (from the second request on: the previous request's time from decoded to
reply sent).
"""
from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import http
import logging
import threading
import time
import traceback

import numpy as np
import websockets
from websockets.asyncio.server import serve as ws_serve
from websockets.frames import CloseCode

from dem_jax.serve.batching import BatchedPolicy
from dem_jax.serve.protocol import Observation, ObservationError, ObservationSpec, packb, unpackb

log = logging.getLogger("dem_jax.serve")


@dataclasses.dataclass
class _Job:
    obs: Observation
    future: asyncio.Future
    t_ready: float  # time.monotonic() when the request was decoded and checked


class PolicyServer:
    """Serve ``policy`` (a :class:`dem_jax.policy.Policy`) on ``ws://host:port`` (port 0: a free one, read
    :attr:`port` once started). ``metadata``: extra entries of the metadata dict. ``warmup``: compile every
    padded batch size before listening. Run it with :meth:`serve_forever` (blocking) or :meth:`start` /
    :meth:`stop` (a background thread; also a context manager)."""

    def __init__(self, policy, host: str = "0.0.0.0", port: int = 8000, max_batch: int = 8,
                 batch_wait_ms: float = 2.0, metadata: dict | None = None, warmup: bool = True):
        if batch_wait_ms < 0:
            raise ValueError(f"batch_wait_ms must be >= 0, got {batch_wait_ms}")
        self.runner = BatchedPolicy(policy, max_batch)
        self.spec = ObservationSpec.of(policy)
        self.host, self.port = host, port
        self.batch_wait = batch_wait_ms / 1e3
        self.warmup = warmup
        m = policy.config["model"]
        self.metadata = {
            "server": "dem_jax.serve", "policy": str(getattr(policy, "source", "random init")),
            "cameras": list(self.spec.cameras), "image_size": self.spec.image_size,
            "state_dim": self.spec.state_dim, "chunk": self.spec.chunk, "action_dim": self.spec.action_dim,
            "replan_every": int(m["replan_every"]), "language": policy.language.kind,
            "instructions": list(policy.instructions), "max_batch": max_batch,
            "batch_sizes": list(self.runner.sizes), "observation": self.spec.describe(), **(metadata or {})}
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="dem_jax.serve.policy")
        self._pending: collections.deque[_Job] = collections.deque()
        self._connections = 0
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None

    @property
    def batch_log(self) -> list[tuple[int, int]]:
        """``(requests, padded size)`` of every batched policy call so far."""
        return self.runner.log

    # ------------------------------------------------------------------ running
    def serve_forever(self) -> None:
        asyncio.run(self.serve())

    def start(self, timeout: float = 600.0) -> "PolicyServer":
        """Warm up and listen in a background thread; returns once connections are accepted."""
        ready, failed = threading.Event(), []

        def main():
            try:
                asyncio.run(self.serve(ready.set))
            except BaseException as e:  # noqa: BLE001 - reported to the caller of start()
                failed.append(e)
                ready.set()
        self._thread = threading.Thread(target=main, name="dem_jax.serve", daemon=True)
        self._thread.start()
        if not ready.wait(timeout):
            raise TimeoutError(f"the policy server did not start within {timeout:.0f} s")
        if failed:
            raise failed[0]
        return self

    def stop(self) -> None:
        """Close the listening socket and every connection; wait for the background thread."""
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def __enter__(self) -> "PolicyServer":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    async def serve(self, on_ready=None) -> None:
        """Warm up, listen, serve until :meth:`stop`."""
        self._loop = asyncio.get_running_loop()
        self._stop, self._arrived = asyncio.Event(), asyncio.Event()
        if self.warmup:
            await self._loop.run_in_executor(self._executor, self._warm)
        async with ws_serve(self._handler, self.host, self.port, compression=None, max_size=None,
                            process_request=_health) as server:
            self.port = server.sockets[0].getsockname()[1]
            batcher = asyncio.create_task(self._batcher())
            log.info("serving %s on ws://%s:%d (cameras %s, %d px, state %d, actions [%d, %d], batch sizes %s)",
                     self.metadata["policy"], self.host, self.port, list(self.spec.cameras), self.spec.image_size,
                     self.spec.state_dim, self.spec.chunk, self.spec.action_dim, list(self.runner.sizes))
            if on_ready is not None:
                on_ready()
            await self._stop.wait()
            batcher.cancel()
        self._executor.shutdown(wait=True)

    def _warm(self) -> None:
        s = self.spec
        prompt = self.runner.policy.instructions[0] if self.runner.policy.instructions else "warm up"
        obs = Observation(np.zeros((len(s.cameras), s.image_size, s.image_size, 3), np.uint8),
                          np.zeros((s.state_dim,), np.float32), prompt, 0, None)
        try:
            self.runner.language(prompt)
        except ObservationError as e:
            log.warning("no warm-up (%s): the first call of each batch size compiles", e)
            return
        t = time.perf_counter()
        self.runner.warmup(obs)
        log.info("compiled batch sizes %s in %.1f s", list(self.runner.sizes), time.perf_counter() - t)

    # ------------------------------------------------------------------ connections
    async def _handler(self, ws) -> None:
        self._connections += 1
        log.info("connection from %s opened", ws.remote_address)
        try:
            await self._session(ws)
        except websockets.ConnectionClosed:
            pass
        finally:
            self._connections -= 1
            self._arrived.set()  # the batcher's bound on the batch changed
            log.info("connection from %s closed", ws.remote_address)

    async def _session(self, ws) -> None:
        await ws.send(packb(self.metadata))
        count, prev_total = 0, None
        while True:
            message = await ws.recv()
            t0 = time.monotonic()
            try:
                obs = self._decode(message, count)
                if not self.runner.knows(obs.prompt):  # encode a new prompt in the policy thread
                    await self._loop.run_in_executor(self._executor, self.runner.language, obs.prompt)
            except ObservationError as e:
                log.warning("%s: invalid observation: %s", ws.remote_address, e)
                await _fail(ws, f"invalid observation: {e}", CloseCode.INVALID_DATA, "invalid observation")
                return
            job = _Job(obs, self._loop.create_future(), time.monotonic())
            self._pending.append(job)
            self._arrived.set()
            try:
                actions, timing = await job.future
            except Exception as e:  # noqa: BLE001 - the policy call failed: the traceback goes to the client
                text = "".join(traceback.format_exception(e))
                log.error("%s: policy call failed:\n%s", ws.remote_address, text)
                await _fail(ws, text, CloseCode.INTERNAL_ERROR, "policy call failed; traceback in the last frame")
                return
            if prev_total is not None:
                timing["prev_total_ms"] = prev_total
            reply = {"actions": actions, "server_timing": timing}
            if obs.seed is not None:
                reply["seed"] = obs.seed
            await ws.send(packb(reply))
            prev_total = (time.monotonic() - t0) * 1e3
            count += 1

    def _decode(self, message, count: int) -> Observation:
        if isinstance(message, str):
            raise ObservationError("expected a binary msgpack message (openpi_client's msgpack_numpy), got text")
        try:
            obs = unpackb(message)
        except ValueError as e:
            raise ObservationError(f"not a msgpack message ({e})") from None
        return self.spec.parse(obs, default_seed=count)

    # ------------------------------------------------------------------ batching
    async def _batcher(self) -> None:
        while True:
            while not self._pending:
                self._arrived.clear()
                await self._arrived.wait()
            deadline = self._pending[0].t_ready + self.batch_wait
            while len(self._pending) < min(self.runner.max_batch, self._connections):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._arrived.clear()
                try:
                    await asyncio.wait_for(self._arrived.wait(), left)
                except TimeoutError:
                    break
            jobs = [self._pending.popleft() for _ in range(min(len(self._pending), self.runner.max_batch))]
            started = time.monotonic()
            try:
                actions, timing = await self._loop.run_in_executor(self._executor, self.runner.run,
                                                                   [j.obs for j in jobs])
            except Exception as e:  # noqa: BLE001 - every request of the batch gets the error
                for j in jobs:
                    if not j.future.done():  # (a handler cancelled at shutdown cancels its future)
                        j.future.set_exception(e)
                continue
            for i, j in enumerate(jobs):
                if not j.future.done():
                    j.future.set_result((actions[i], {**timing, "queue_ms": (started - j.t_ready) * 1e3}))


async def _fail(ws, text: str, code: CloseCode, reason: str) -> None:
    """openpi's error convention: the message as a text frame, then close."""
    try:
        await ws.send(text)
        await ws.close(code=code, reason=reason)
    except websockets.ConnectionClosed:
        pass


def _health(connection, request):
    """``GET /healthz`` -> 200 OK (load balancers, start-up scripts); other paths go on to the websocket."""
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None
