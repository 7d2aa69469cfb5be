"""Several clients' observations -> one jitted ``Policy.act_function`` call at a padded batch size -> their actions.

:class:`BatchedPolicy` is synchronous and single-threaded (the server runs it in one worker thread). A batch of
``n`` checked :class:`~dem_jax.serve.protocol.Observation` s is padded to the smallest of :func:`batch_sizes`
``>= n`` (rows repeated from the first), so at most ``len(batch_sizes(max_batch))`` programs are ever compiled.

Noise: a request with ``seed`` s gets ``z0 = jax.random.normal(jax.random.key(s), (1, chunk, action_dim))``, the
draw ``Policy.act(..., rng=jax.random.key(s))`` makes inside its program for a batch of one, so a served request
returns ``Policy.act(images[None], state[None], prompt, rng=jax.random.key(s))[0]`` (same math; batch rows are
independent, float rounding aside); a request with ``noise`` uses it as ``z0``.
"""
from __future__ import annotations

import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax.serve.protocol import Observation, ObservationError


def batch_sizes(max_batch: int) -> tuple[int, ...]:
    """The padded batch sizes: powers of two below ``max_batch``, then ``max_batch`` (8 -> 1, 2, 4, 8; 6 -> 1, 2,
    4, 6)."""
    if max_batch < 1:
        raise ValueError(f"max_batch must be >= 1, got {max_batch}")
    sizes = [1 << i for i in range(max_batch.bit_length()) if 1 << i < max_batch]
    return tuple(sizes + [max_batch])


class BatchedPolicy:
    """A :class:`dem_jax.policy.Policy` called on stacked observations.

    ``log``: ``(requests, padded size)`` of every call, in order (the server's batching, for tests and logs).
    """

    def __init__(self, policy, max_batch: int = 8):
        self.policy = policy
        self.sizes = batch_sizes(max_batch)
        self.max_batch = max_batch
        self.log: list[tuple[int, int]] = []
        self._lang: dict[str, dict] = {}
        shape = (1, int(policy.model.chunk), int(policy.model.action_dim))
        self._draw = jax.jit(jax.vmap(lambda s: jax.random.normal(jax.random.key(s), shape, jnp.float32)))

    def padded(self, n: int) -> int:
        """The batch size ``n`` requests run at."""
        if not 1 <= n <= self.max_batch:
            raise ValueError(f"a batch holds 1 to {self.max_batch} requests, got {n}")
        return next(b for b in self.sizes if b >= n)

    def knows(self, prompt: str) -> bool:
        """True if ``prompt`` is encoded already (:meth:`language` returns at once)."""
        return prompt in self._lang

    def language(self, prompt: str) -> dict:
        """The prompt's ``lang`` rows ``{name: numpy [1, ...]}`` (encoded once, cached); an instruction the
        encoder refuses (unknown to a one_hot model, too long) raises :class:`ObservationError`."""
        lang = self._lang.get(prompt)
        if lang is None:
            try:
                lang = {k: np.asarray(v) for k, v in self.policy.language_inputs(prompt, 1).items()}
            except ValueError as e:
                raise ObservationError(f"prompt: {e}") from None
            if len(self._lang) >= 1024:
                self._lang.clear()
            self._lang[prompt] = lang
        return lang

    def run(self, batch: Sequence[Observation]) -> tuple[np.ndarray, dict]:
        """-> (actions float32 [n, chunk, action_dim] raw units, timing ``{"infer_ms", "batch_size",
        "padded_batch"}``) for ``n = len(batch)`` observations, in one jitted call."""
        t0 = time.perf_counter()
        n = len(batch)
        b = self.padded(n)
        rows = list(batch) + [batch[0]] * (b - n)
        seeds = np.asarray([0 if o.seed is None else o.seed for o in rows], np.uint32)
        z0 = np.array(self._draw(seeds)).reshape(b, self.policy.model.chunk, self.policy.model.action_dim)
        for i, o in enumerate(rows):
            if o.noise is not None:
                z0[i] = o.noise
        langs = [self.language(o.prompt) for o in rows]
        lang = {k: np.concatenate([g[k] for g in langs]) for k in langs[0]}
        fn = self.policy.act_function
        out = fn(params=self.policy.call_params(), norms=self.policy.normalizers,
                 images=np.stack([o.images for o in rows]), state=np.stack([o.state for o in rows]),
                 lang=lang, z0=z0, key=None)
        actions = np.asarray(out, np.float32)[:n]
        self.log.append((n, b))
        return actions, {"infer_ms": (time.perf_counter() - t0) * 1e3, "batch_size": n, "padded_batch": b}

    def warmup(self, observation: Observation) -> None:
        """Compile the program of every padded size (one call each with copies of ``observation``); not logged."""
        for b in self.sizes:
            self.run([observation] * b)
            self.log.pop()
