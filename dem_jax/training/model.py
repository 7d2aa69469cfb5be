"""The trainable DEM model as seen by the trainer: params, group labels, constants and a pure loss.

``build_train_model(config, stats, instructions, rng) -> TrainModel`` assembles

* the vision tower (``dem_jax.vision.build_vision``; compute dtype ``model.vision_dtype``),
* the language side: for a frozen encoder the tokens of **every instruction of the dataset** are computed once
  here (``LanguageEncoder.encode``) into a table ``[T, 32, D]`` gathered by ``task_index`` inside the step;
  a fine-tuned encoder keeps its params in the tree and runs on pre-tokenised ids ``[T, 32]``,
* the head (the DEM token transformer, compute dtype ``model.head_dtype``) and its objective
  (``meanflow | flow_matching | diffusion | act``),
* proprio/action normalisers (mean/std from the dataset statistics).

Params: ``{"vision": ..., "head": ..., ["language": ...]}``; labels use the groups of
:mod:`dem_jax.training.optimizer`. Consts (replicated, never trained): normalisers and the language table.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax.heads import act, diffusion, flow_matching, head_apply_fn, meanflow
from dem_jax.heads.transformer import SIZES, TokenTransformer, init_head
from dem_jax.inference_weights import dtype as _dtype
from dem_jax.normalization import Normalizer
from dem_jax.training.optimizer import apply_no_update
from dem_jax.vision import build_vision, preprocess_images

HEADS = ("meanflow", "flow_matching", "diffusion", "act")


@dataclasses.dataclass
class TrainModel:
    """params/labels/consts pytrees and ``loss_fn(params, consts, batch, rng) -> (loss, aux)``."""
    params: Any
    labels: Any
    consts: Any
    loss_fn: Callable
    head: TokenTransformer
    norm_stats: dict


def normalizers_from_stats(stats: dict) -> dict[str, Normalizer]:
    """``{"state", "action"}`` mean/std normalisers from LeRobot ``meta/stats.json``-style statistics."""
    out = {}
    for name, keys in (("state", ("observation.state", "state")), ("action", ("action", "actions"))):
        key = next((k for k in keys if k in stats), None)
        if key is None:
            raise ValueError(f"statistics lack {keys[0]!r} (have {sorted(stats)})")
        out[name] = Normalizer.from_mean_std(stats[key]["mean"], stats[key]["std"])
    return out


def _objective(mcfg):
    """(loss(apply_fn, params, x, cond, rng, action_mask) , objective config) for ``model.head``."""
    kind = mcfg.head
    if kind == "meanflow":
        cfg = meanflow.MeanFlowConfig(ratio_r_eq_t=mcfg.ratio_r_eq_t, dispersive_weight=mcfg.dispersive_weight,
                                      dispersive_tau=mcfg.dispersive_tau)
        return lambda *a, action_mask: meanflow.meanflow_loss(*a, cfg, action_mask=action_mask)
    if kind == "flow_matching":
        cfg = flow_matching.FlowMatchingConfig(num_steps=mcfg.num_sample_steps)
        return lambda *a, action_mask: flow_matching.flow_matching_loss(*a, cfg, action_mask=action_mask)
    if kind == "diffusion":
        cfg = diffusion.DiffusionConfig(num_train_timesteps=mcfg.diffusion_train_timesteps,
                                        num_steps=mcfg.num_sample_steps)
        return lambda *a, action_mask: diffusion.diffusion_loss(*a, cfg, action_mask=action_mask)
    if kind == "act":
        cfg = act.ACTConfig()
        return lambda *a, action_mask: act.act_loss(*a, cfg, action_mask=action_mask)
    raise ValueError(f"unknown model.head {kind!r}; expected one of {HEADS}")


def _language(mcfg, instructions: list[str], task_names: list[str]):
    """Build the language encoder; returns (encoder, params or None, consts dict)."""
    from dem_jax.language import make_language_encoder
    kw = {}
    if mcfg.language in ("minilm", "neobert", "bert") and mcfg.language_checkpoint:
        kw["checkpoint"] = mcfg.language_checkpoint
    if mcfg.language == "one_hot":
        kw["task_names"] = task_names
    enc = make_language_encoder(mcfg.language, **kw)
    if mcfg.freeze_language or mcfg.language in ("one_hot", "none"):
        tokens, mask = enc.encode(list(instructions))
        return enc, None, {"lang_tokens": jnp.asarray(tokens, jnp.float32), "lang_mask": jnp.asarray(mask, bool)}
    ids, mask = enc.tokenize(list(instructions))
    return enc, enc.params, {"lang_ids": jnp.asarray(ids, jnp.int32), "lang_mask": jnp.asarray(mask, bool)}


def head_dims(mcfg) -> tuple[int, int, int]:
    """(d, depth, heads) from ``model.head_size`` or the explicit ``head_dim/head_depth/head_heads``."""
    if mcfg.head_size == "custom":
        return mcfg.head_dim, mcfg.head_depth, mcfg.head_heads
    if mcfg.head_size not in SIZES:
        raise ValueError(f"unknown model.head_size {mcfg.head_size!r}; expected one of {sorted(SIZES)} or 'custom'")
    return SIZES[mcfg.head_size]


def build_train_model(config, stats: dict, instructions: list[str], rng: jax.Array,
                      task_names: list[str] | None = None) -> TrainModel:
    """Assemble the model for ``config`` (see module docstring). ``instructions[i]`` is the text of task_index i."""
    m, d = config.model, config.data
    k_vis, k_head = jax.random.split(rng)
    vision = build_vision(m.vision, d.image_size, dtype=_dtype(m.vision_dtype), out_stage=m.vision_out_stage)
    if m.vision_checkpoint:
        vis_params = vision.load(m.vision_checkpoint)
    else:
        vis_params = vision.init(k_vis, d.image_size)
    enc, lang_params, lang_consts = _language(m, instructions, task_names or list(instructions))
    dim, depth, heads = head_dims(m)
    head = TokenTransformer(vis_dim=vision.dim, lang_dim=enc.dim, proprio_dim=d.state_dim,
                            action_dim=d.action_dim, chunk=d.chunk, dim=dim, depth=depth, heads=heads,
                            dtype=_dtype(m.head_dtype))
    head_params = init_head(head, k_head)["params"]
    params = {"vision": vis_params, "head": head_params}
    labels = {"vision": jax.tree.map(lambda _: "frozen" if m.freeze_vision else "vision", vis_params),
              "head": jax.tree.map(lambda _: "head", head_params)}
    if lang_params is not None:
        params["language"] = lang_params
        labels["language"] = jax.tree.map(lambda _: "language", lang_params)
    labels = apply_no_update(labels, tuple(config.optim.no_update_patterns))
    norms = normalizers_from_stats(stats)
    consts = {"state_norm": norms["state"], "action_norm": norms["action"], **lang_consts}
    objective = _objective(m)
    apply_head = head_apply_fn(head)
    frozen = jax.tree.map(lambda lab: lab == "frozen", labels)
    image_size, vis_module = d.image_size, vision.module

    def loss_fn(params, consts, batch, rng):
        """batch: images uint8 [B,K,S,S,3], state [B,16], actions [B,H,12], action_mask [B,H], task_index [B]."""
        params = jax.tree.map(lambda p, f: jax.lax.stop_gradient(p) if f else p, params, frozen)
        imgs = batch["images"]
        b, k = imgs.shape[:2]
        x = preprocess_images(imgs.reshape((b * k,) + imgs.shape[2:]), image_size)
        vis = vis_module.apply({"params": params["vision"]}, x).astype(jnp.float32)
        vis = vis.reshape(b, k * vis.shape[1], vis.shape[2])
        ti = batch["task_index"].astype(jnp.int32)
        lmask = consts["lang_mask"][ti]
        if "lang_tokens" in consts:
            ltok = consts["lang_tokens"][ti]
        else:
            ltok, lmask = enc.apply(params["language"], consts["lang_ids"][ti], lmask)
        proprio = consts["state_norm"].normalize(batch["state"].astype(jnp.float32))
        actions = consts["action_norm"].normalize(batch["actions"].astype(jnp.float32))
        hp = {"params": params["head"]}
        ctx, cmask = head.apply(hp, vis, ltok.astype(jnp.float32), lmask, proprio,
                                method=TokenTransformer.build_ctx)
        loss, aux = objective(apply_head, hp, actions, (ctx, cmask), rng,
                              action_mask=batch.get("action_mask"))
        return loss, aux

    norm_stats = {k: {"mean": np.asarray(v.offset).tolist(), "std": np.asarray(v.scale).tolist()}
                  for k, v in norms.items()}
    return TrainModel(params, labels, consts, loss_fn, head, norm_stats)
