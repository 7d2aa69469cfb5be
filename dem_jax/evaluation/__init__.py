"""Batched closed-loop evaluation on the MJX kitchen suite (docs/evaluation.md).

``evaluate(policy, tasks, episodes, ...) -> results`` runs every task's episodes as compiled batched
rollouts (physics, cameras and policy in one ``lax.scan``) and returns per-task / per-category success
with binomial standard errors (the paper's Table I), episode lengths, policy-call latency and throughput;
``Evaluator`` is the same machinery as a reusable training-time hook.
"""

from dem_jax.evaluation.checkpoint import load_policy, random_init_policy
from dem_jax.evaluation.hook import Evaluator, flat_metrics, make_training_evaluator
from dem_jax.evaluation.policies import REFERENCE_POLICIES, PolicyFn, from_policy, reference_policy
from dem_jax.evaluation.plot import write_reports
from dem_jax.evaluation.report import table_markdown, to_markdown
from dem_jax.evaluation.rollout import Rollout
from dem_jax.evaluation.runner import EvalCache, evaluate
from dem_jax.evaluation.seeds import DEMO_SEED_OFFSET, EVAL_SEED_OFFSET

__all__ = ["DEMO_SEED_OFFSET", "EVAL_SEED_OFFSET", "EvalCache", "Evaluator", "PolicyFn", "REFERENCE_POLICIES",
           "Rollout", "evaluate", "flat_metrics", "from_policy", "load_policy", "make_training_evaluator",
           "random_init_policy", "reference_policy", "table_markdown", "to_markdown", "write_reports"]
