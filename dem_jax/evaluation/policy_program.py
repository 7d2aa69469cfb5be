"""One compiled policy call shared by every rollout of the same shapes (for ``PolicyFn.obs_only`` policies).

A rollout program that contains the policy compiles the policy again for every env (a single task's, the shared
env of several tasks), although its inputs have the same shapes in each: ``obs`` (images uint8 [N, 2, S, S, 3],
state [N, 16]), the instruction tokens [N, L, D] and the key. :class:`PolicyPrograms` lowers and compiles
``act(params, obs, lang, key) -> actions [N, H, 12]`` once per (policy, argument shapes) and hands the same
executable to every :class:`dem_jax.evaluation.rollout.Rollout` that shares it (``EvalCache`` keeps one for
its rollouts).
"""
from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp

from dem_jax.evaluation.policies import PolicyFn


class ObsView:
    """What an obs-only policy's ``act`` is given in place of the env state: ``.obs`` only."""

    def __init__(self, obs: dict):
        self.obs = obs


def _signature(tree) -> str:
    """Shapes, dtypes and tree structure of the call's arguments (the executable's key)."""
    spec = jax.tree.map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), tree)
    return f"{jax.tree.structure(spec)}|{jax.tree.leaves(spec)}"


class PolicyPrograms:
    """Lowered and compiled policy calls keyed by (policy ``act``, argument shapes); at most ``keep`` kept."""

    def __init__(self, keep: int = 4):
        self.keep = keep
        self._entries: dict[tuple, dict] = {}  # key -> {"act", "lowered", "compiled", "out"}

    def _entry(self, policy: PolicyFn, params, obs, lang, key) -> dict:
        if not policy.obs_only:
            raise ValueError(f"policy {policy.name!r} is not obs_only: its call stays inside the rollout program")
        k = (id(policy.act), _signature((params, obs, lang, key)))
        e = self._entries.get(k)
        if e is None or e["act"] is not policy.act:  # (an id reused by a new function is another policy)
            fn = jax.jit(lambda p, o, l, r: policy.act(p, ObsView(o), l, r))
            lowered = fn.lower(params, obs, lang, key)
            e = {"act": policy.act, "lowered": lowered, "compiled": None, "out": lowered.out_info}
            self._entries[k] = e
            while len(self._entries) > self.keep:
                self._entries.pop(next(iter(self._entries)))
        return e

    def lower(self, policy: PolicyFn, params, obs, lang, key) -> Any:
        """Lower the call for these arguments once; returns its output's ShapeDtypeStruct (actions [N, H, A])."""
        return self._entry(policy, params, obs, lang, key)["out"]

    def compile(self, policy: PolicyFn, params, obs, lang, key) -> tuple[Any, float]:
        """The compiled call for these arguments and the seconds this call spent compiling (0 once compiled)."""
        e = self._entry(policy, params, obs, lang, key)
        if e["compiled"] is not None:
            return e["compiled"], 0.0
        t0 = time.perf_counter()
        e["compiled"] = e["lowered"].compile()
        e["lowered"] = None
        return e["compiled"], time.perf_counter() - t0
