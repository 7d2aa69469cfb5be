"""The evaluator as the trainer's periodic closed-loop hook.

``Evaluator(policy_fn, tasks, episodes, ...)`` keeps one :class:`EvalCache` (envs and compiled rollouts),
so calling it with new params every few thousand steps compiles nothing after the first call and keeps
memory flat. ``evaluator(params, step) -> dict[str, float]`` is the protocol of
``dem_jax.training.logging.make_eval_hook`` (flat scalars: ``success/<task>``, ``success/<category>``,
``success/average``, ``length/<task>``, ``policy_ms``, ``steps_per_s``); ``evaluator.run(params)`` returns
the full results dict of :func:`dem_jax.evaluation.evaluate`.

``make_training_evaluator(eval_config, config=None, norm_stats=None)`` is the ``config.eval.evaluator``
factory (``"dem_jax.evaluation.hook:make_training_evaluator"``); it needs the full training config and the
model's normalisation statistics to rebuild the inference function (see the report of issue 7 for the
trainer-side call).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from dem_jax.evaluation.policies import PolicyFn
from dem_jax.evaluation.runner import EvalCache, evaluate
from dem_jax.evaluation.seeds import EVAL_SEED_OFFSET


def flat_metrics(result: dict) -> dict[str, float]:
    """Scalars of a results dict for TensorBoard / JSONL (rates in [0, 1], lengths in control steps)."""
    out = {f"success/{t}": e["success_rate"] for t, e in result["tasks"].items()}
    out.update({f"length/{t}": e["mean_length"] for t, e in result["tasks"].items()})
    out.update({f"success/{c}": e["success_rate"] for c, e in result["categories"].items()})
    out["success/average"] = result["average"]["success_rate"]
    lat = [e["policy_ms_median"] for e in result["tasks"].values() if e.get("policy_ms_median") is not None]
    if lat:
        out["policy_ms"] = sum(lat) / len(lat)
    if result["totals"].get("steps_per_s"):
        out["steps_per_s"] = result["totals"]["steps_per_s"]
    return {k: float(v) for k, v in out.items()}


class Evaluator:
    """Repeated closed-loop evaluation of one policy function with changing params.

    Args:
      policy: a :class:`PolicyFn` (its ``act`` takes params as an argument) or a reference policy name.
      tasks, episodes, num_envs, resolution, replan, max_steps, seed, seed_offset: as for ``evaluate``;
        the same seed gives the same layouts, instructions and noise at every call (comparable numbers).
      video_dir / video_episodes: per call, videos go to ``video_dir/step_<step>/``.
      time_policy, log: as for ``evaluate``.
    """

    def __init__(self, policy: str | PolicyFn, tasks: str | Sequence[str] = "all", episodes: int = 10,
                 num_envs: int = 16, resolution: int = 64, replan: int | None = None,
                 max_steps: int | None = None, seed: int = 0, seed_offset: int = EVAL_SEED_OFFSET,
                 video_dir: str | Path | None = None, video_episodes: int = 0, time_policy: bool = True,
                 log=None):
        self.policy = policy
        self.kwargs = dict(tasks=tasks, episodes=episodes, num_envs=num_envs, resolution=resolution,
                           replan=replan, max_steps=max_steps, seed=seed, seed_offset=seed_offset,
                           time_policy=time_policy, log=log)
        self.video_dir, self.video_episodes = video_dir, video_episodes
        self.cache = EvalCache()
        self.history: list[tuple[int | None, dict]] = []

    def run(self, params: Any = None, step: int | None = None) -> dict:
        """Full results dict (see :func:`dem_jax.evaluation.evaluate`) for ``params``."""
        vdir = None
        if self.video_dir is not None and self.video_episodes:
            vdir = Path(self.video_dir) / (f"step_{step}" if step is not None else "latest")
        result = evaluate(self.policy, params=params, cache=self.cache, video_dir=vdir,
                          video_episodes=self.video_episodes if vdir else 0, **self.kwargs)
        self.history.append((step, flat_metrics(result)))
        return result

    def __call__(self, params: Any, step: int | None = None) -> dict[str, float]:
        """Training-hook protocol: flat float metrics of one evaluation."""
        return flat_metrics(self.run(params, step))

    @property
    def num_compiled(self) -> int:
        """Compiled rollout programs held (one per env x shape: with several tasks, their shared env's)."""
        return sum(r._compiled is not None for r in self.cache.rollouts.values())


def make_training_evaluator(eval_config, config=None, norm_stats=None, task_names=None) -> Evaluator:
    """``config.eval.evaluator`` factory: an :class:`Evaluator` of the model being trained.

    ``eval_config`` keys: ``episodes_per_task``, ``num_worlds``, optional ``tasks`` (default: the run's
    ``data.tasks``, else every implemented task), ``resolution`` (default ``data.image_size``),
    ``max_steps``, ``replan`` (default ``model.replan_every``), ``seed``, ``video_dir``, ``video_episodes``,
    ``compute_dtype`` (vision + head compute dtype of the evaluation; "" / absent: the model's). Other keys (e.g.
    ``one_program`` in configs saved before it was removed) are ignored.
    """
    if config is None or norm_stats is None:
        raise ValueError("make_training_evaluator needs the full training config and the model's norm_stats "
                         "(call factory(config.eval, config=config, norm_stats=model.norm_stats))")
    from dem_jax import config as config_lib
    from dem_jax.evaluation.policies import from_policy
    from dem_jax.model import normalizers
    from dem_jax.policy import InferenceOptions, Policy

    cfg = config_lib.complete(config)
    ev = config_lib.to_dict(eval_config) if eval_config is not None else {}
    instructions = list(task_names or norm_stats.get("instructions", ()))
    policy = Policy(cfg, {}, normalizers(norm_stats), InferenceOptions.of_dtype(ev.get("compute_dtype")),
                    instructions=instructions)
    policy = from_policy(policy, name="train")
    tasks = ev.get("tasks") or list(cfg.get("data", {}).get("tasks") or ()) or "all"
    return Evaluator(policy, tasks=tasks, episodes=int(ev.get("episodes_per_task", 10)),
                     num_envs=int(ev.get("num_worlds", 16)),
                     resolution=int(ev.get("resolution") or cfg.get("data", {}).get("image_size", 64)),
                     replan=ev.get("replan"), max_steps=ev.get("max_steps"), seed=int(ev.get("seed", 0)),
                     video_dir=ev.get("video_dir"), video_episodes=int(ev.get("video_episodes", 0)))
