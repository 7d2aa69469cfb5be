"""Policies as the compiled rollout sees them: pure ``act(params, env_state, lang, rng) -> [N, H, 12]``.

A :class:`PolicyFn` bundles the pure action function with its chunk length H, whether it reads camera
images (privileged reference policies do not, so the rollout can skip rendering) and, for language-
conditioned policies, ``encode(texts) -> lang`` (a dict of arrays with leading axis N, computed once per
instruction batch on the host before the rollout and passed into the compiled program as arguments).

Reference policies (``reference_policy(name, env)``): ``expert`` (the task's scripted, privileged expert),
``random`` (i.i.d. uniform actions in [-1, 1]^12) and ``zero`` (all-zero actions: arm mode, no motion,
gripper open).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp

ACTION_DIM = 12
REFERENCE_POLICIES = ("expert", "random", "zero")


@dataclasses.dataclass(frozen=True)
class PolicyFn:
    """A batched policy for :class:`dem_jax.evaluation.rollout.Rollout`.

    Attributes:
      name: label used in reports.
      chunk: actions H returned per call.
      act: pure ``act(params, env_state, lang, rng) -> actions float32 [N, H, 12]`` (raw env units); reads
        ``env_state.obs["images"]`` uint8 [N, 2, S, S, 3] and ``env_state.obs["state"]`` [N, 16].
      params: default params pytree (None for parameter-free policies).
      encode: ``encode(texts: list[str]) -> dict of arrays [N, ...]`` or None (no language input).
      needs_images: False for privileged policies (the rollout then renders only for videos).
      default_replan: actions executed per call when the caller does not say (<= chunk).
      prepare: ``prepare(params) -> params`` applied once per evaluation before the params enter the compiled
        program (e.g. the cast to the compute dtype of :func:`dem_jax.evaluation.checkpoint.policy_from_config`),
        or None. ``act`` receives the prepared params.
      obs_only: ``act`` reads nothing of the env state but ``env_state.obs``: the rollout then compiles the call
        once as its own program, shared by every task of the same shapes, and drives the chunks from the host
        (:mod:`dem_jax.evaluation.rollout`); False (privileged policies): the call is part of each task's program.
    """
    name: str
    chunk: int
    act: Callable
    params: Any = None
    encode: Callable[[Sequence[str]], dict] | None = None
    needs_images: bool = True
    default_replan: int | None = None
    prepare: Callable[[Any], Any] | None = None
    obs_only: bool = False

    def program_params(self, params: Any = None) -> Any:
        """What the compiled rollout receives: ``params`` (default :attr:`params`) through :attr:`prepare`."""
        p = self.params if params is None else params
        return self.prepare(p) if self.prepare is not None and p is not None else p

    def replan_steps(self, replan: int | None) -> int:
        """Validated number of actions executed per policy call (1 for single-action policies)."""
        if self.chunk == 1:
            return 1
        r = replan if replan is not None else (self.default_replan or max(1, self.chunk // 2))
        if not 1 <= r <= self.chunk:
            raise ValueError(f"replan={r} must be in [1, chunk={self.chunk}] for policy {self.name!r}")
        return int(r)


def reference_policy(name: str, env) -> PolicyFn:
    """``expert`` | ``random`` | ``zero`` for ``env`` (the expert shares the env's model and world count)."""
    if name == "expert":
        import envs
        expert = envs.expert(env)

        def act(params, state, lang, rng):
            return expert.act(state, rng)[:, None].astype(jnp.float32)
        return PolicyFn("expert", 1, act, needs_images=False)
    n = env.num_worlds
    if name == "random":
        def act(params, state, lang, rng):
            return jax.random.uniform(rng, (n, 1, ACTION_DIM), jnp.float32, -1.0, 1.0)
        return PolicyFn("random", 1, act, needs_images=False)
    if name == "zero":
        def act(params, state, lang, rng):
            return jnp.zeros((n, 1, ACTION_DIM), jnp.float32)
        return PolicyFn("zero", 1, act, needs_images=False)
    raise ValueError(f"unknown reference policy {name!r}; expected one of {REFERENCE_POLICIES}")


def from_policy(policy, name: str = "policy", replan: int | None = None) -> PolicyFn:
    """Wrap a :class:`dem_jax.policy.Policy` (frozen, cached language): params = ``(params, normalizers)``.

    The wrapped ``act`` calls the policy's pure inference function (vision + head sampling + unnormalise)
    with the params as arguments, so it compiles into the rollout program. Its ``prepare`` makes the weights
    of :meth:`Policy.inference_params` from them (cast to ``inference_dtype``, folded with ``vision_fold``,
    ``head_fast`` constants) once per evaluation, so the actions are those of ``Policy.act``.
    """
    if policy.language is None:
        raise ValueError("from_policy needs a Policy with a language encoder (language_kind != 'cached')")
    if policy.config.language_per_step:
        raise ValueError("from_policy supports frozen cached language only (language_per_step=False)")
    nfe = policy.config.nfe

    def act(params, state, lang, rng):
        p, norms = params
        return policy._act_impl(p, norms, state.obs["images"], state.obs["state"].astype(jnp.float32),
                                lang["tokens"], lang["mask"], None, None, None, rng, nfe=nfe)

    def encode(texts):
        tokens, mask = policy.language.encode(list(texts))
        return {"tokens": jnp.asarray(tokens, jnp.float32), "mask": jnp.asarray(mask, bool)}

    def prepare(params):
        from dem_jax import inference_weights
        p, norms = params
        return inference_weights.prepare(p, policy.config, policy.vision.module, policy.head), norms

    return PolicyFn(name, policy.config.chunk, act, (policy.params, policy.normalizers), encode,
                    needs_images=True, default_replan=replan, prepare=prepare, obs_only=True)
