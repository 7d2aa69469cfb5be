"""A compiled closed-loop rollout: physics, cameras and policy for all N worlds.

``Rollout(env, policy, replan, max_steps, video_worlds)`` compiles (ahead of time, once per
(env, policy, shapes)) ``run(params, state0, lang, rng)``: an outer ``lax.scan`` over
``ceil(max_steps / replan)`` policy calls; each call predicts a chunk ``[N, H, 12]`` and an inner
``lax.scan`` executes its first ``replan`` actions (H = 1 policies: every step). Episodes end at the
env's ``done`` (success or the env horizon) or after ``max_steps`` control steps; finished worlds keep
stepping (the batch shape is fixed) but their outcome is frozen at their first ``done``. Once every world
is done the remaining chunks are skipped with ``lax.cond``.

Obs-only policies (``PolicyFn.obs_only``, the DEM policies) are split: the policy call is one program shared
by every rollout of the same shapes (``policy_program.PolicyPrograms``: the vision tower and head are compiled
once per evaluation), the rollout compiles only its chunk program (``replan`` control steps; one for all tasks
of the evaluation's shared env), and the host runs the chunks, one policy call and one chunk program each, with
the same key chain and stopping rule. Privileged policies (expert, random, zero) read the env state, so their call
stays inside the single program.

Rendering: image-reading policies get frames rendered on the last step of each chunk (the only frames
they see); with ``video_worlds > 0`` every step is rendered and the first ``video_worlds`` worlds' frames
are returned. Policy latency (``time_policy=True``): split policies, the synced time of each call; in the
single program, ordered host callbacks around the call, on the CPU backend only (on a GPU their timestamps did
not bracket the device work: NVIDIA H200, 2026-12-20, a 0.40 ms median for the full-size DEM on 100 worlds,
whose vision tower alone is ~7 TFLOP, >= 7 ms at that card's bf16 peak; there ``policy_ms`` is empty). Call c
draws its noise key by ``rng, key = split(rng)`` (c + 1 times from the rollout's ``rng``), the key chain of
``envs.expert_eval``.
"""
from __future__ import annotations

import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import io_callback

from dem_jax.evaluation.policies import PolicyFn
from dem_jax.evaluation.policy_program import PolicyPrograms


class NonFiniteActions(ValueError):
    """A policy call returned NaN / inf actions (a closed-loop result of them would be meaningless)."""


class _Clock:
    """Host-side timestamps written by ordered io_callbacks (seconds, perf_counter)."""

    def __init__(self):
        self.starts: list[float] = []
        self.ends: list[float] = []

    def reset(self):
        self.starts.clear()
        self.ends.clear()

    def start(self, x):
        self.starts.append(time.perf_counter())
        return np.zeros((), np.float32)

    def end(self, x):
        self.ends.append(time.perf_counter())
        return np.zeros((), np.float32)

    def latencies_ms(self) -> np.ndarray:
        n = min(len(self.starts), len(self.ends))
        return 1e3 * (np.asarray(self.ends[:n]) - np.asarray(self.starts[:n]))


class Rollout:
    """Compiled batched rollout of ``policy`` in ``env`` (see module docstring).

    Args:
      env: a ``envs.KitchenEnv`` (N = ``env.num_worlds`` worlds, ``env.horizon`` control steps).
      policy: a :class:`PolicyFn`.
      replan: actions executed per policy call (validated against the chunk; H = 1 -> 1).
      max_steps: control steps per episode (default and maximum: ``env.horizon``).
      video_worlds: number of leading worlds whose frames are returned (0: none).
      time_policy: measure policy-call latency: obs-only policies by syncing around each call (any backend),
        the others with host callbacks (CPU backend only; elsewhere ignored).
      programs: where an obs-only policy's compiled call is kept and shared (``EvalCache`` passes one for all
        its rollouts); default: this rollout's own.
    """

    def __init__(self, env, policy: PolicyFn, replan: int | None = None, max_steps: int | None = None,
                 video_worlds: int = 0, time_policy: bool = True, programs: PolicyPrograms | None = None):
        horizon = int(env.horizon)
        self.max_steps = horizon if max_steps is None else int(max_steps)
        if not 1 <= self.max_steps <= horizon:
            raise ValueError(f"max_steps={max_steps} must be in [1, env.horizon={horizon}]")
        if not 0 <= video_worlds <= env.num_worlds:
            raise ValueError(f"video_worlds={video_worlds} must be in [0, num_worlds={env.num_worlds}]")
        if policy.needs_images and not env.render_enabled:
            raise ValueError(f"policy {policy.name!r} reads images but the env was made with render=False")
        if video_worlds and not env.render_enabled:
            raise ValueError("videos need an env made with render=True")
        self.env, self.policy = env, policy
        self.replan = policy.replan_steps(replan)
        self.num_chunks = math.ceil(self.max_steps / self.replan)
        self.video_worlds = int(video_worlds)
        # obs-only policies: the call is its own program (shared), the chunks are driven from the host
        self.split = bool(policy.obs_only)
        self.programs = (programs if programs is not None else PolicyPrograms()) if self.split else None
        self.time_policy = bool(time_policy) and (self.split or jax.default_backend() == "cpu")
        self.clock = _Clock()
        self._jit = jax.jit(self._env_chunk) if self.split else jax.jit(self._run)
        self._policy_compiled = None
        self.policy_compile_s = 0.0  # of compile_s: the shared policy call's compile (the first rollout to need it)
        self._compiled = None
        self._lowered = None
        self.compile_s = 0.0

    # ------------------------------------------------------------------ traced pieces
    def _call_policy(self, params, state, lang, key):
        if not self.time_policy:
            return self.policy.act(params, state, lang, key)
        f32 = jax.ShapeDtypeStruct((), jnp.float32)
        tok = io_callback(self.clock.start, f32, state.obs["state"][0, 0], ordered=True)
        obs, tok = jax.lax.optimization_barrier((state.obs, tok))
        acts = self.policy.act(params, state.replace(obs=obs), lang, key)
        acts = jax.lax.optimization_barrier(acts)
        tok2 = io_callback(self.clock.end, f32, acts[0, 0, 0], ordered=True)
        acts, _ = jax.lax.optimization_barrier((acts, tok2))
        return acts

    def _env_step(self, carry, action, render: bool):
        state, done, succ, length, t = carry
        env = self.env
        state = env.step(state, action) if render else env.step_physics(state, action)
        t = t + 1
        now_done = state.done | (t >= self.max_steps)
        first = now_done & ~done
        length = jnp.where(first, t, length)
        succ = succ | (first & state.metrics["success"])
        carry = (state, done | now_done, succ, length, t)
        frame = state.obs["images"][:self.video_worlds] if self.video_worlds else None
        return carry, frame

    def _chunk(self, params, lang, carry, key):
        return self._env_chunk(carry, self._call_policy(params, carry[0], lang, key))

    def _env_chunk(self, carry, acts):
        """Execute the first ``replan`` actions of a chunk [N, H, 12]: (carry, frames or None)."""
        acts = jnp.swapaxes(acts[:, :self.replan], 0, 1).astype(jnp.float32)  # [replan, N, 12]
        if self.video_worlds or not self.policy.needs_images:
            render = bool(self.video_worlds)
            return jax.lax.scan(lambda c, a: self._env_step(c, a, render), carry, acts)
        # Image policies see only the frame after the chunk's last step: render just that one.
        frames = None
        if self.replan > 1:
            carry, frames = jax.lax.scan(lambda c, a: self._env_step(c, a, False), carry, acts[:-1])
        carry, _ = self._env_step(carry, acts[-1], True)
        return carry, frames

    def _run(self, params, state0, lang, rng):
        carry0 = self._carry0(state0)
        if self.video_worlds:
            img = state0.obs["images"][:self.video_worlds]
            frame_shape = jax.ShapeDtypeStruct((self.replan,) + img.shape, img.dtype)

        def body(c, _):
            carry, executed, rng = c
            rng, key = jax.random.split(rng)  # the key chain of envs.expert_eval (same noise, same seeds)

            def run(carry):
                carry, frames = self._chunk(params, lang, carry, key)
                return carry, frames, jnp.int32(1)

            def skip(carry):
                frames = jnp.zeros(frame_shape.shape, frame_shape.dtype) if self.video_worlds else None
                return carry, frames, jnp.int32(0)

            carry, frames, did = jax.lax.cond(jnp.all(carry[1]), skip, run, carry)
            return (carry, executed + did, rng), frames

        (carry, executed, _), frames = jax.lax.scan(body, (carry0, jnp.int32(0), rng), None,
                                                    length=self.num_chunks)
        out = dict(self._outcome(carry, state0), executed_chunks=executed)
        if self.video_worlds:
            frames = frames.reshape((-1,) + frames.shape[2:])  # [num_chunks * replan, k, 2, S, S, 3]
            out["frames"] = jnp.concatenate([img[None], frames], axis=0)
        return out

    def _carry0(self, state0):
        """The loop's carry at the start: (state, done, success, length, step)."""
        n = self.env.num_worlds
        return (state0, jnp.zeros((n,), bool), jnp.zeros((n,), bool), jnp.zeros((n,), jnp.int32), jnp.int32(0))

    def _outcome(self, carry, state0) -> dict:
        """success [N], length [N] (``max_steps`` for a world never done), seed [N] from the final carry."""
        _, done, succ, length, _ = carry
        return {"success": succ, "length": jnp.where(done, length, self.max_steps), "seed": state0.info["seed"]}

    def _finish(self, out: dict, latencies_ms, wall: float, executed: int) -> dict:
        """Host numpy arrays of ``out`` plus policy_ms, wall_s and world_steps (N x executed control steps)."""
        out = {k: np.asarray(v) for k, v in out.items()}
        out["policy_ms"] = np.asarray(latencies_ms, np.float64)
        out["wall_s"] = wall
        out["world_steps"] = self.env.num_worlds * executed * self.replan
        return out

    # ------------------------------------------------------------------ host API

    @property
    def compiled(self) -> bool:
        """Whether :meth:`compile` has run (a later call compiles nothing and returns the same seconds)."""
        return self._compiled is not None

    def lower(self, params, state0, lang, rng) -> None:
        """Trace and lower for these argument shapes (once; Python work). A later :meth:`compile` then only runs
        the XLA compiler (``benchmarks/eval_split.py`` times the two apart)."""
        if self._compiled is not None or self._lowered is not None:
            return
        if self.split:  # the shared policy call (lowered once for all rollouts), then this task's chunk program
            acts = self.programs.lower(self.policy, params, state0.obs, lang, rng)
            self._lowered = self._jit.lower(self._carry0(state0), acts)
        else:
            self._lowered = self._jit.lower(params, state0, lang, rng)

    def compile(self, params, state0, lang, rng) -> float:
        """AOT-compile for these argument shapes (once); returns the compile time (s) (the XLA
        compile only, when :meth:`lower` ran first; with a shared policy call, its compile counts for the
        first rollout that needs it)."""
        if self._compiled is None:
            t0 = time.perf_counter()
            self.lower(params, state0, lang, rng)
            self._compiled = self._lowered.compile()
            self._lowered = None
            policy_s = 0.0
            if self.split:
                self._policy_compiled, policy_s = self.programs.compile(self.policy, params, state0.obs, lang, rng)
            self.compile_s = time.perf_counter() - t0
            self.policy_compile_s = policy_s
        return self.compile_s

    def __call__(self, params, state0, lang: dict, rng) -> dict[str, Any]:
        """Run one batch of N episodes from ``state0`` (``env.reset``). Returns host numpy arrays:
        ``success`` bool [N], ``length`` int [N] (control steps), ``seed`` int [N], ``frames`` uint8
        [T+1, k, 2, S, S, 3] (with videos), plus ``policy_ms`` (latencies of the policy calls, ms),
        ``wall_s`` (execution, compile excluded) and ``world_steps`` (N x executed control steps)."""
        self.compile(params, state0, lang, rng)
        if self.split:
            return self._call_split(params, state0, lang, rng)
        self.clock.reset()
        t0 = time.perf_counter()
        out = jax.block_until_ready(self._compiled(params, state0, lang, rng))
        wall = time.perf_counter() - t0
        out = jax.device_get(out)
        executed = int(out.pop("executed_chunks"))
        return self._finish(out, self.clock.latencies_ms(), wall, executed)

    def _call_split(self, params, state0, lang, rng) -> dict[str, Any]:
        """The host-driven loop of an obs-only policy: per chunk one policy call and one chunk program, the
        same key chain and stopping rule as the single program (no chunk once every world is done)."""
        carry, lat, frames, executed = self._carry0(state0), [], [], 0
        finite = jnp.bool_(True)  # every action of every call finite (checked once, at the end)
        t0 = time.perf_counter()
        for _ in range(self.num_chunks):
            rng, key = jax.random.split(rng)
            if bool(jnp.all(carry[1])):  # (a host sync per chunk; the previous chunk has finished)
                break
            t1 = time.perf_counter()
            acts = self._policy_compiled(params, carry[0].obs, lang, key)
            finite = finite & jnp.all(jnp.isfinite(acts))
            if self.time_policy:
                acts = jax.block_until_ready(acts)
                lat.append(1e3 * (time.perf_counter() - t1))
            carry, fr = self._compiled(carry, acts)
            executed += 1
            if self.video_worlds:
                frames.append(fr)
        carry = jax.block_until_ready(carry)
        wall = time.perf_counter() - t0
        if not bool(finite):
            raise NonFiniteActions(f"policy {self.policy.name!r} returned non-finite actions (NaN / inf): its "
                                   "weights or normalisation statistics are damaged; no success rate is reported")
        out = self._outcome(carry, state0)
        if self.video_worlds:
            img = np.asarray(state0.obs["images"][:self.video_worlds])
            shape = (self.replan,) + img.shape
            frames = [np.asarray(f) for f in frames] + [np.zeros(shape, img.dtype)] * (self.num_chunks - executed)
            out["frames"] = np.concatenate([img[None]] + frames, axis=0)
        return self._finish(out, lat, wall, executed)
