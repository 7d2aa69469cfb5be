"""Refilling a recorded batch in place (``envs.collect --mixed --refill``): a world whose episode ended starts the
next one at once, for the task then furthest from its quota, instead of idling until the batch's slowest world
ends.

Without it a batch lasts as long as its longest episode: on an NVIDIA H100 (2026-12-22, 720 worlds of all 18
tasks at 256^2) each batch gave ~640 of its 717 episodes in its first ~43 s and spent as long again on the last
~75 worlds, every finished world stepping and rendering meanwhile (docs/performance.md, run L). With it, a batch
runs until every task's quota is met, and the tail is paid once per collection instead of once per batch.

The env provides ``step_refill(state, action, mask, task_ids, seeds)`` (envs/env.py): the worlds in ``mask``
are reset with those task ids and layout seeds instead of stepped, inside the step's program. A world reset
by the dispatch of step t is recorded from step t + 1 on, its reset frame first, like a batch's first episodes.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

REFILL_STREAM = 7919   # np.random.default_rng([seed, batch, REFILL_STREAM]): a batch's refill layout seeds


@dataclass
class Refill:
    """When and how a batch's finished worlds start new episodes (read by :func:`envs.recording.record_batch`).

    task_index: {task: its index in the env} (the ``task_ids`` of ``step_refill``).
    stop: once set (``--max-minutes``, Ctrl-C of a sibling), no world starts a new episode; the running ones end.
    min_idle: a refill waits until this fraction of the worlds is idle, or until the idle ones cover every
        episode still needed: each refill runs the reset's physics for all worlds once (envs/env.py).
    """
    task_index: dict
    stop: threading.Event | None = None
    min_idle: float = 1 / 32

    def __post_init__(self):
        if not 0.0 <= self.min_idle <= 1.0:
            raise ValueError(f"min_idle must be in [0, 1], got {self.min_idle}")

    def stopped(self) -> bool:
        return self.stop is not None and self.stop.is_set()

    @staticmethod
    def limit(horizon: int, max_keep: dict, n: int) -> int:
        """The batch's step limit: room for every world to run ceil(quota / n) + 1 episodes of ``horizon`` steps
        (a batch whose experts keep failing ends; the next batch, with new keys, takes over)."""
        return int(horizon) * (1 + -(-max(sum(max_keep.values()), 1) // n))

    def assign(self, idle: np.ndarray, n: int, want: dict, rng: np.random.Generator) -> list[tuple[int, str, int]]:
        """[(world, task, layout seed)] for the ``idle`` worlds (ascending ids) of a batch of ``n`` given ``want``
        {task: episodes still needed beyond those running}; [] until the refill is due (``min_idle``). Each world
        goes to the task then wanting most (ties: the first in ``want``'s order), one world per wanted episode."""
        want = {tk: int(w) for tk, w in want.items() if w > 0}
        total = sum(want.values())
        if self.stopped() or not total or not len(idle):
            return []
        if len(idle) < max(1, int(self.min_idle * n)) and len(idle) < total:
            return []
        out = []
        for i in idle[:total]:
            tk = max(want, key=want.get)
            want[tk] -= 1
            out.append((int(i), tk, int(rng.integers(0, 2 ** 30))))
        return out

