"""Import / export of the official PyTorch DEM checkpoint format "dem-v1".

A dem-v1 file is ``torch.save({"format": "dem-v1", "config": dict, "state_dict": {key: tensor},
"omitted_prefixes": [str], "normalizers": {"action": n_stages, "proprio": n_stages}})`` with keys

* ``head.*``          -- the MeanFlow head (156 tensors; torch Linear ``[out, in]`` = flax kernel.T),
* ``vision.model.*``  -- the HF DINOv3 ConvNeXt (or timm ViT) state dict,
* ``language.model.*``-- the language model (omitted for a frozen public tower: ``"language."``),
* ``action_norm.*`` / ``proprio_norm.*`` -- ``offset/scale/constant`` or ``stages.{i}.*``.

Loading is strict: any missing key outside ``omitted_prefixes``, unexpected key or shape mismatch
raises :class:`dem_jax.checkpoints.hf.CheckpointError` listing them. PyTorch is an optional
dependency imported only here, lazily.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping

import jax
import numpy as np

from dem_jax.checkpoints import hf
from dem_jax.checkpoints.hf import CheckpointError
from dem_jax.heads import init_head
from dem_jax.normalization import from_state_dict as normalizer_from_state_dict
from dem_jax.policy import Policy, PolicyConfig, build_language

FORMAT = "dem-v1"
PREFIXES = ("head.", "vision.model.", "language.model.", "action_norm.", "proprio_norm.")


def _torch():
    try:
        import torch
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("dem-v1 checkpoints are torch.save files: install PyTorch (`pip install torch`, "
                          "the 'test' extra of dem-jax) to read or write them") from e
    return torch


# ----------------------------------------------------------------------------- head
def head_rules(template: Mapping) -> list[hf.Rule]:
    """Rules (torch key without ``head.``, flax path, kind) for a head param tree / shape template."""
    rules = []
    for path in hf._flat_paths(template):
        if path[-1] == "kernel":
            rules.append((".".join(path[:-1]) + ".weight", path, "linear"))
        else:
            rules.append((".".join(path), path, "id"))
    return rules


def head_to_state_dict(params: Mapping, prefix: str = "") -> dict[str, np.ndarray]:
    """Head params (the ``params`` collection) -> ``{prefix + torch key: float32 array}``."""
    params = jax.device_get(params)
    return hf.export_with_rules(params, head_rules(params), prefix)


def head_from_state_dict(sd: Mapping[str, Any], template: Mapping, prefix: str = "") -> dict:
    """Strict inverse of :func:`head_to_state_dict`; ``template`` = head params or their shapes.

    Keys of ``sd`` must all start with ``prefix``; the prefix is removed before matching.
    """
    bad = sorted(k for k in sd if not k.startswith(prefix))
    if bad:
        raise CheckpointError(f"head state dict keys without the prefix {prefix!r}: {bad}")
    t = {k[len(prefix):]: _np(v) for k, v in sd.items()}
    return hf.load_with_rules(t, head_rules(template), template, prefixes=(), name="head state dict")


def _np(v) -> np.ndarray:
    if hasattr(v, "detach"):  # torch tensor
        v = v.detach().cpu()
        if str(v.dtype) == "torch.bfloat16":
            v = v.float()
        return v.numpy()
    return np.asarray(v)


# ----------------------------------------------------------------------------- towers
def _language_rules(language):
    from dem_jax.language import bert_rules, neobert_rules
    if language.kind == "neobert":
        return neobert_rules(language.config)
    if language.kind in ("bert", "minilm"):
        return bert_rules(language.config)
    return None


def _language_public(policy: Policy) -> bool:
    """A frozen transformer tower that still holds the weights it was built from (not random/replaced)."""
    c = policy.config
    return (c.freeze_language and not c.language_random_init and policy.language is not None
            and not policy.language_replaced)


def policy_state_dict(policy: Policy, include_frozen: bool = False) -> tuple[dict[str, np.ndarray], list[str]]:
    """The dem-v1 ``state_dict`` (numpy) of ``policy`` and its ``omitted_prefixes``."""
    c = policy.config
    sd = head_to_state_dict(policy.params["head"], "head.")
    omitted = []
    if c.freeze_vision and c.vision_checkpoint and not include_frozen:
        omitted.append("vision.")
    else:
        sd.update(hf.export_with_rules(jax.device_get(policy.params["vision"]), policy.vision_train.rules(),
                                       "vision.model."))
    lang = policy.language
    rules = _language_rules(lang) if lang is not None else None
    if rules is None or (_language_public(policy) and not include_frozen):
        if c.resolved_language_kind() not in ("none", "one_hot"):
            omitted.append("language.")
    else:
        sd.update(hf.export_with_rules(jax.device_get(policy.params.get("language", lang.params)), rules,
                                       "language.model."))
    sd.update(policy.normalizers["action"].state_dict("action_norm."))
    sd.update(policy.normalizers["proprio"].state_dict("proprio_norm."))
    return sd, omitted


def save_dem(policy: Policy, path: str | os.PathLike, include_frozen: bool = False) -> None:
    """Write ``policy`` as a dem-v1 ``torch.save`` file loadable by the reference ``DEM.load``."""
    torch = _torch()
    sd, omitted = policy_state_dict(policy, include_frozen)
    tsd = {k: torch.from_numpy(np.array(v, copy=True)) for k, v in sd.items()}
    stages = {name: len(policy.normalizers[name].stages) for name in ("action", "proprio")}
    torch.save({"format": FORMAT, "config": policy.config.to_dict(), "state_dict": tsd,
                "omitted_prefixes": omitted, "normalizers": stages}, os.fspath(path))


def read_dem(path: str | os.PathLike) -> dict:
    """``torch.load`` a dem-v1 file (weights_only) -> dict with numpy ``state_dict``."""
    torch = _torch()
    ck = torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        got = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
        raise CheckpointError(f"{path} is not a {FORMAT} checkpoint (format {got!r})")
    return {**ck, "state_dict": {k: _np(v) for k, v in ck["state_dict"].items()}}


def policy_from_checkpoint(ck: Mapping, language=None, **overrides) -> Policy:
    """Build a :class:`Policy` from a dem-v1 dict (as returned by :func:`read_dem`).

    ``overrides`` are :class:`PolicyConfig` fields (TypeError otherwise), e.g. ``language_kind="cached",
    language_dim=768`` when the omitted NeoBERT is not in the local HF cache, or ``vision_checkpoint``.
    """
    names = {f.name for f in dataclasses.fields(PolicyConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise TypeError(f"unknown PolicyConfig overrides: {unknown}")
    cfg = dataclasses.replace(PolicyConfig.from_dict(dict(ck["config"]), ignore_unknown=True), **overrides)
    sd = dict(ck["state_dict"])
    omitted = tuple(ck.get("omitted_prefixes", []))
    groups = {p: {k: v for k, v in sd.items() if k.startswith(p)} for p in PREFIXES}
    stray = sorted(set(sd) - set().union(*groups.values()))
    if stray:
        raise CheckpointError(f"unexpected keys outside {PREFIXES}: {stray}")
    has_lang = bool(groups["language.model."])
    if language is None:
        if has_lang and not cfg.language_checkpoint and cfg.resolved_language_kind() in ("neobert", "bert"):
            language = build_language(dataclasses.replace(cfg, language_random_init=True))
        else:
            language = build_language(cfg)
    pol = Policy(cfg, {}, None, language)
    head_shapes = jax.eval_shape(lambda k: init_head(pol.head, k), jax.random.key(0))["params"]
    params = {"head": head_from_state_dict(groups["head."], head_shapes, "head.")}
    if groups["vision.model."]:
        params["vision"] = pol.vision_train.from_tensors(groups["vision.model."], prefixes=("vision.model.",))
    elif "vision." in omitted and cfg.vision_checkpoint:
        params["vision"] = pol.vision_train.load(cfg.vision_checkpoint)
    else:
        where = "omitted from the file (pass vision_checkpoint=<local dir>)" if "vision." in omitted else "missing"
        raise CheckpointError(f"vision.model.* weights are {where}")
    if has_lang:
        rules = _language_rules(language) if language is not None else None
        if rules is None:
            raise CheckpointError("the file holds language.model.* weights but the configured language "
                                  f"encoder {cfg.resolved_language_kind()!r} has none")
        shapes = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), np.float32), language.params)
        lang_params = hf.load_with_rules(groups["language.model."], rules, shapes, prefixes=("language.model.",),
                                         name="language.model.* weights")
        language.params = lang_params
        language.clear_cache()
        if not cfg.freeze_language:
            params["language"] = lang_params
        pol.language_replaced = True
    elif "language." not in omitted and cfg.resolved_language_kind() not in ("none", "one_hot", "cached"):
        raise CheckpointError("language.model.* weights are missing and 'language.' is not omitted")
    norms = {}
    for name, prefix in (("action", "action_norm."), ("proprio", "proprio_norm.")):
        try:
            norms[name] = normalizer_from_state_dict(groups[prefix], prefix)
        except KeyError as e:
            raise CheckpointError(str(e)) from e
        expected = int(ck.get("normalizers", {}).get(name, len(norms[name].stages)))
        if len(norms[name].stages) != expected:
            raise CheckpointError(f"{prefix} has {len(norms[name].stages)} stages, file header says {expected}")
    pol.params = params
    pol.set_normalizers(**norms)
    return pol


def load_dem(path: str | os.PathLike, language=None, **overrides) -> Policy:
    """Read a dem-v1 file into a :class:`Policy` (see :func:`policy_from_checkpoint`)."""
    return policy_from_checkpoint(read_dem(path), language=language, **overrides)
