"""DEM action heads: the AdaLN + gated cross-attention token transformer and the objectives trained on it.

One registry, :data:`OBJECTIVES`: ``model.head`` names an objective (``meanflow`` - the paper's -,
``flow_matching``, ``diffusion``, ``act``), :func:`make_objective` builds it from the ``model`` config section.
Every objective trains and samples the same :class:`TokenTransformer` through

* ``objective.loss(apply_fn, params, x, cond, rng, action_mask) -> (loss, aux)`` on normalised chunks
  ``x [B, H, A]``, and
* ``objective.sample(apply_fn, params, cond, shape, rng=None, z0=None) -> [B, H, A]`` (normalised),

with ``apply_fn(params, z, r, t, cond, return_hidden=False)`` from :func:`head_apply_fn`. A new head is one file
with a loss and a sampler, plus one entry here.
"""
from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any, Callable

from dem_jax.heads import act, diffusion, flow_matching, meanflow
from dem_jax.heads.transformer import TokenTransformer


def head_apply_fn(head: TokenTransformer):
    """``apply_fn(params, z, r, t, cond, return_hidden=False)`` for the objectives, with
    ``cond = (ctx [B,N,d], mask [B,N])`` and ``params`` the head's ``{"params": ...}`` variables."""
    def apply_fn(params, z, r, t, cond, return_hidden=False):
        ctx, mask = cond
        return head.apply(params, z, r, t, ctx, mask, return_hidden=return_hidden)
    return apply_fn


@dataclasses.dataclass(frozen=True)
class Objective:
    """A training objective and its sampler on the token transformer (see the module docstring).

    ``steps``: network evaluations per sample (MeanFlow 1, flow matching 10, DDIM 16, ACT 1); ``cfg``: the
    objective's own dataclass (``MeanFlowConfig`` ...), e.g. for the inference constants of a fixed schedule.
    """
    name: str
    loss: Callable
    sample: Callable
    steps: int
    cfg: Any


def _meanflow(m) -> Objective:
    cfg = meanflow.MeanFlowConfig(ratio_r_eq_t=m["ratio_r_eq_t"], dispersive_weight=m["dispersive_weight"],
                         dispersive_tau=m["dispersive_tau"], prediction=m["prediction"], mu=m["mf_mu"],
                         sigma=m["mf_sigma"], ratio_sampler=m["ratio_sampler"], sampler_nfe=m["num_sample_steps"],
                         loss_space=m["loss_space"], tangent=m["tangent"], onestep_weight=m["onestep_weight"])
    return Objective("meanflow", partial(meanflow.meanflow_loss, cfg=cfg),
                     partial(meanflow.sample, nfe=m["num_sample_steps"], prediction=cfg.prediction, t_min=cfg.t_min),
                     m["num_sample_steps"], cfg)


def _flow_matching(m) -> Objective:
    cfg = flow_matching.FlowMatchingConfig(num_steps=m["num_sample_steps"])
    return Objective("flow_matching", partial(flow_matching.flow_matching_loss, cfg=cfg),
                     partial(flow_matching.flow_matching_sample, num_steps=cfg.num_steps), cfg.num_steps, cfg)


def _diffusion(m) -> Objective:
    cfg = diffusion.DiffusionConfig(num_train_timesteps=m["diffusion_train_timesteps"], num_steps=m["num_sample_steps"])
    return Objective("diffusion", partial(diffusion.diffusion_loss, cfg=cfg),
                     partial(diffusion.diffusion_sample, num_steps=cfg.num_steps,
                             num_train_timesteps=cfg.num_train_timesteps), cfg.num_steps, cfg)


def _act(m) -> Objective:
    cfg = act.ACTConfig()
    return Objective("act", partial(act.act_loss, cfg=cfg), act.act_sample, 1, cfg)


#: ``model.head`` -> builder of its :class:`Objective` from the ``model`` config section (complete, see
#: :func:`dem_jax.config.complete`).
OBJECTIVES: dict[str, Callable[[Any], Objective]] = {
    "meanflow": _meanflow, "flow_matching": _flow_matching, "diffusion": _diffusion, "act": _act}


def make_objective(model_cfg) -> Objective:
    """The objective named by ``model_cfg["head"]`` (a ``ValueError`` naming the choices otherwise)."""
    kind = model_cfg.get("head", "meanflow")
    if kind not in OBJECTIVES:
        raise ValueError(f"unknown model.head {kind!r}; expected one of {tuple(OBJECTIVES)}")
    return OBJECTIVES[kind](model_cfg)

