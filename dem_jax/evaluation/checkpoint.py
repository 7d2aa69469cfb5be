"""A :class:`PolicyFn` from a training run: the inference side of ``dem_jax.training.model``.

``load_policy(workdir, step=None) -> PolicyFn`` restores params only (``checkpointing.restore_params``:
``params``, ``norm_stats`` and ``config`` items; no optimizer state) and rebuilds the same vision tower,
language encoder, head and normalisers that the trainer built from the saved config.
``policy_from_config(config, norm_stats, params)`` does the same from in-memory pieces (training hook);
``random_init_policy("dem.py:synthetic", overrides)`` builds a config's policy with fresh random weights
(to time an architecture in the closed loop before any training: ``evaluate.py --random-init``).

The action function is pure: ``act(params, env_state, lang, rng)`` resizes/normalises the camera images
inside (``preprocess_images`` to ``data.image_size``), runs vision + context + the head's sampler
(MeanFlow ``nfe = num_sample_steps``, flow matching / DDIM with ``num_sample_steps``, ACT one pass) and
unnormalises to raw actions ``[N, H, 12]``. ``lang`` is ``{"tokens" [N,T,D], "mask" [N,T]}`` for a frozen
encoder or ``{"ids" [N,T], "mask" [N,T]}`` when the language tower was fine-tuned (then it runs inside).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp

from dem_jax.evaluation.policies import PolicyFn


def plain_config(config) -> dict:
    """ml_collections.ConfigDict or dict -> plain dict."""
    if hasattr(config, "to_dict"):
        return config.to_dict()
    return dict(config)


def _sampler(model: Mapping):
    from dem_jax.heads import act, diffusion, flow_matching, meanflow
    kind = model.get("head", "meanflow")
    steps = int(model.get("num_sample_steps", 1))
    if kind == "meanflow":
        return lambda f, p, c, shape, rng: meanflow.sample(f, p, c, shape, rng=rng, nfe=steps)
    if kind == "flow_matching":
        return lambda f, p, c, shape, rng: flow_matching.flow_matching_sample(f, p, c, shape, rng=rng,
                                                                              num_steps=steps)
    if kind == "diffusion":
        k = int(model.get("diffusion_train_timesteps", 100))
        return lambda f, p, c, shape, rng: diffusion.diffusion_sample(f, p, c, shape, rng=rng, num_steps=steps,
                                                                      num_train_timesteps=k)
    if kind == "act":
        return lambda f, p, c, shape, rng: act.act_sample(f, p, c, shape, rng=rng)
    raise ValueError(f"unknown model.head {kind!r}; expected meanflow | flow_matching | diffusion | act")


def _language(model: Mapping, task_names, dtype=None):
    from dem_jax.language import make_language_encoder
    kind = model.get("language", "neobert")
    kw = {} if dtype is None else {"dtype": dtype}
    if kind in ("minilm", "neobert", "bert") and model.get("language_checkpoint"):
        kw["checkpoint"] = model["language_checkpoint"]
    if kind == "one_hot":
        if not task_names:
            raise ValueError("a one_hot language policy needs task_names (the training instruction list)")
        kw["task_names"] = list(task_names)
    return make_language_encoder(kind, **kw)


def policy_from_config(config, norm_stats: Mapping, params: Any, name: str = "dem",
                       task_names=None, finetuned_language: bool | None = None,
                       compute_dtype: str | None = None) -> PolicyFn:
    """PolicyFn for a training ``config`` (ConfigDict or its JSON dict), ``norm_stats`` (``{"state",
    "action"}: {"mean", "std"}``) and ``params`` (``{"vision", "head", ["language"]}``; None when the
    caller passes params at every call, e.g. the training hook). ``finetuned_language`` (default: whether
    ``params`` has a ``"language"`` entry) selects in-program language on token ids. ``compute_dtype``
    (``"bfloat16"`` | ``"float32"``; default: the config's ``model.vision_dtype`` / ``model.head_dtype``):
    vision and head (and a fine-tuned, in-program language tower) compute in it, and their weights are cast to
    it once per evaluation (``PolicyFn.prepare``) instead of per call inside the program. A frozen language
    tower encodes each instruction once on the host, in float32."""
    from dem_jax.heads import TokenTransformer, head_apply_fn
    from dem_jax.inference_weights import DTYPES, cast_floating, dtype as to_dtype
    from dem_jax.normalization import Normalizer
    from dem_jax.training.model import head_dims
    from dem_jax.vision import build_vision, preprocess_images

    cfg = plain_config(config)
    m, d = cfg.get("model", {}), cfg.get("data", {})
    for key in ("state", "action"):
        if key not in norm_stats or not {"mean", "std"} <= set(norm_stats[key]):
            raise ValueError(f"norm_stats lack {key!r} mean/std (have {sorted(norm_stats)})")
    if compute_dtype is not None and compute_dtype not in DTYPES:
        raise ValueError(f"compute_dtype must be one of {sorted(DTYPES)}, got {compute_dtype!r}")
    dtype = to_dtype(compute_dtype or m.get("vision_dtype", "float32"))
    image_size = int(d.get("image_size", 256))
    vision = build_vision(m.get("vision", "dinov3_convnext_base"), image_size, dtype=dtype,
                          out_stage=m.get("vision_out_stage", 3))
    finetuned_lang = (params is not None and "language" in params) if finetuned_language is None \
        else bool(finetuned_language)
    enc = _language(m, task_names, to_dtype(compute_dtype) if compute_dtype and finetuned_lang else None)
    dim, depth, heads = head_dims(_Attr(m))
    chunk, adim = int(d.get("chunk", 16)), int(d.get("action_dim", 12))
    head = TokenTransformer(vis_dim=vision.dim, lang_dim=enc.dim, proprio_dim=int(d.get("state_dim", 16)),
                            action_dim=adim, chunk=chunk, dim=dim, depth=depth, heads=heads,
                            dtype=to_dtype(compute_dtype or m.get("head_dtype", "float32")))
    apply_head = head_apply_fn(head)
    state_norm = Normalizer.from_mean_std(norm_stats["state"]["mean"], norm_stats["state"]["std"])
    action_norm = Normalizer.from_mean_std(norm_stats["action"]["mean"], norm_stats["action"]["std"])
    sample = _sampler(m)
    vis_module = vision.module

    def act(p, state, lang, rng):
        imgs = state.obs["images"]
        b, k = imgs.shape[:2]
        x = preprocess_images(imgs.reshape((b * k,) + imgs.shape[2:]), image_size)
        vis = vis_module.apply({"params": p["vision"]}, x).astype(jnp.float32)
        vis = vis.reshape(b, k * vis.shape[1], vis.shape[2])
        if finetuned_lang:
            ltok, lmask = enc.apply(p["language"], lang["ids"], lang["mask"])
        else:
            ltok, lmask = lang["tokens"], lang["mask"]
        proprio = state_norm.normalize(state.obs["state"].astype(jnp.float32))
        hp = {"params": p["head"]}
        cond = head.apply(hp, vis, ltok.astype(jnp.float32), lmask, proprio, method=TokenTransformer.build_ctx)
        z = sample(apply_head, hp, cond, (b, chunk, adim), rng)
        return action_norm.unnormalize(z)

    def encode(texts):
        texts = list(texts)
        if finetuned_lang:
            ids, mask = enc.tokenize(texts)
            return {"ids": jnp.asarray(ids, jnp.int32), "mask": jnp.asarray(mask, bool)}
        tokens, mask = enc.encode(texts)
        return {"tokens": jnp.asarray(tokens, jnp.float32), "mask": jnp.asarray(mask, bool)}

    prepare = None
    if compute_dtype is not None:
        cast = ("vision", "head", "language") if finetuned_lang else ("vision", "head")

        def prepare(p):  # the in-program towers' weights in the compute dtype
            return {k: cast_floating(v, dtype) if k in cast else v for k, v in p.items()}
    replan = int(m.get("replan_every", max(1, chunk // 2)))
    return PolicyFn(name, chunk, act, params, encode, needs_images=True,
                    default_replan=min(max(replan, 1), chunk), prepare=prepare, obs_only=True)


class _Attr:
    """Attribute view of a plain dict (``head_dims`` reads ``mcfg.head_size`` etc.)."""

    def __init__(self, d: Mapping):
        self._d = d

    def __getattr__(self, k):
        defaults = {"head_size": "new100m", "head_dim": 64, "head_depth": 2, "head_heads": 4}
        return self._d.get(k, defaults.get(k))


def load_policy(path: str | Path, step: int | None = None, name: str | None = None,
                compute_dtype: str | None = None) -> PolicyFn:
    """PolicyFn from ``<workdir>`` or ``<workdir>/checkpoints`` (latest step unless ``step``); params only.
    ``compute_dtype``: see :func:`policy_from_config`."""
    from dem_jax.training.checkpointing import restore_params
    params, norm_stats, config = restore_params(path, step)
    params = jax.tree.map(jnp.asarray, params)
    return policy_from_config(config, norm_stats, params, name=name or Path(path).name,
                              compute_dtype=compute_dtype)


def random_init_policy(config_spec: str, overrides=(), seed: int = 0, name: str | None = None,
                       compute_dtype: str | None = None):
    """(PolicyFn, TrainModel) of training config ``config_spec`` (``"dem.py:synthetic"``) + ``key=value``
    ``overrides`` with random weights (``build_train_model``'s init) and unit normalisation stats (state
    16-D, action 12-D at std 0.3). Its actions are those of an untrained network: use it for timing."""
    from dem_jax.training.config_loader import config_to_json_dict, load_config
    from dem_jax.training.model import build_train_model
    config = load_config(config_spec, list(overrides))
    d = config.data
    stats = {"observation.state": {"mean": [0.0] * int(d.state_dim), "std": [1.0] * int(d.state_dim)},
             "action": {"mean": [0.0] * int(d.action_dim), "std": [0.3] * int(d.action_dim)}}
    model = build_train_model(config, stats, ["open the drawer"], jax.random.PRNGKey(seed))
    pol = policy_from_config(config_to_json_dict(config), model.norm_stats, model.params,
                             name=name or f"{config_spec} (random init)", compute_dtype=compute_dtype)
    return pol, model


def training_data_kitchen(path: str | Path) -> dict | None:
    """The kitchen provenance the trainer wrote next to a checkpoint (``<workdir>/data_kitchen.json``, see
    ``dem_jax.training.data.kitchen_provenance``; ``path`` is the workdir or its ``checkpoints``), or None (none
    written, or unreadable: a note on stderr; the evaluation goes on)."""
    import json
    import sys
    p = Path(path)
    for d in (p, p.parent) if p.name == "checkpoints" else (p,):
        f = d / "data_kitchen.json"
        if f.is_file():
            try:
                prov = json.loads(f.read_text())
                if isinstance(prov, dict) and isinstance(prov.get("datasets"), dict):
                    return prov
                why = "not a {'kitchen', 'datasets'} record"
            except (OSError, ValueError) as e:
                why = f"{type(e).__name__}: {e}"
            print(f"[eval] note: {f} is unreadable ({why}); the training data's kitchen is not checked",
                  file=sys.stderr)
            return None
    return None


def kitchen_warning(prov: dict | None, kitchen: str) -> str | None:
    """A warning when a checkpoint's training datasets were recorded on another kitchen model than ``kitchen``
    (the one the evaluation runs), else None."""
    from dem_jax.training.data import named_datasets, stale_datasets
    stale = stale_datasets(prov or {}, kitchen)
    if not stale:
        return None
    return (f"the policy was trained on {len(stale)} dataset(s) recorded on another kitchen model than this "
            f"evaluation's ({kitchen}): {named_datasets(prov, stale)}; its success here is measured on scenes it "
            "was not trained on")
