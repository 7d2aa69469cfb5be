"""Import / export of the official PyTorch DEM checkpoint format "dem-v1".

A dem-v1 file is ``torch.save({"format": "dem-v1", "config": DEMConfig dict, "state_dict": {key: tensor},
"omitted_prefixes": [str], "normalizers": {"action": n_stages, "proprio": n_stages}})`` with keys

* ``head.*``          -- the MeanFlow head (156 tensors for 8 blocks; torch Linear ``[out, in]`` = flax kernel.T),
* ``vision.model.*``  -- the HF DINOv3 ConvNeXt in memory: under transformers >= 5 the stages sit under an inner
  ``model.`` (``vision.model.model.stages.*``, ``vision.model.layer_norm.*``), under older transformers at the
  top (``vision.model.stages.*``); both import, :func:`save_dem` writes the transformers-5 layout. A timm ViT
  tower is ``vision.model.*`` with timm names;
* ``language.model.*``-- the language model (omitted for a frozen public tower: ``"language."``),
* ``action_norm.*`` / ``proprio_norm.*`` -- ``offset/scale/constant`` or ``stages.{i}.*``.

The file's DEMConfig becomes a :mod:`dem_jax.config` tree (:func:`config_from_dem`): head dims are read from the
state dict when ``head_size`` names no preset of those dims, ``vision_model_name`` / ``language_model`` that are
local dirs are read (the architecture from the vision dir's ``config.json``, omitted weights from either dir).
Loading is strict: any missing key outside ``omitted_prefixes``, unexpected key or shape mismatch raises
:class:`dem_jax.checkpoints.hf.CheckpointError` listing them. Reading needs no PyTorch (:mod:`dem_jax.checkpoints.pth`);
:func:`save_dem` imports it, lazily.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import jax
import numpy as np

from dem_jax import config as config_lib
from dem_jax.checkpoints import hf, pth
from dem_jax.checkpoints.hf import CheckpointError
from dem_jax.heads.transformer import SIZES, init_head
from dem_jax.normalization import from_state_dict as normalizer_from_state_dict
from dem_jax.policy import InferenceOptions, Policy

FORMAT = "dem-v1"
PREFIXES = ("head.", "vision.model.", "language.model.", "action_norm.", "proprio_norm.")
#: fields of the reference ``DEMConfig`` (written to dem-v1 files)
DEM_FIELDS = ("vision_encoder", "vision_model_name", "vision_feature_stage", "vision_pretrained",
              "freeze_vision", "image_size", "num_cameras", "language_model", "language_backend",
              "language_pretrained", "freeze_language", "max_language_tokens", "head_size", "proprio_dim",
              "action_dim", "chunk", "ratio_r_eq_t", "dispersive_weight", "dispersive_tau")
CONVNEXT_INNER = "vision.model.model."  # transformers >= 5: DINOv3ConvNextModel keeps its stages under .model
#: DEMConfig fields that are one config field each: (DEMConfig key, section, our key, type)
PLAIN = (("image_size", "data", "image_size", int), ("num_cameras", "data", "num_cameras", int),
         ("proprio_dim", "data", "state_dim", int), ("action_dim", "data", "action_dim", int),
         ("chunk", "data", "chunk", int), ("max_language_tokens", "model", "max_language_tokens", int),
         ("freeze_vision", "model", "freeze_vision", bool), ("freeze_language", "model", "freeze_language", bool),
         ("ratio_r_eq_t", "model", "ratio_r_eq_t", float), ("dispersive_weight", "model", "dispersive_weight", float),
         ("dispersive_tau", "model", "dispersive_tau", float))


def _torch():
    try:
        import torch
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("dem-v1 checkpoints are torch.save files: install PyTorch (`pip install torch`, "
                          "the 'test' extra of dem-jax) to write them") from e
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
    """Strict inverse of :func:`head_to_state_dict`; ``template`` = head params or their shapes."""
    bad = sorted(k for k in sd if not k.startswith(prefix))
    if bad:
        raise CheckpointError(f"head state dict keys without the prefix {prefix!r}: {bad}")
    t = {k[len(prefix):]: _np(v) for k, v in sd.items()}
    return hf.load_with_rules(t, head_rules(template), template, prefixes=(), name="head state dict")


def head_dims_from_state_dict(sd: Mapping[str, Any], size: str | None = None) -> tuple[int, int, int]:
    """(d, depth, heads) of a ``head.*`` state dict: d from ``head.out.weight``, depth from the block indices;
    heads (not in the weights) from the preset ``size`` when its d matches, else d // 64 (the presets' head
    width); a file written by :func:`save_dem` states them in its config (``head_heads``)."""
    if "head.out.weight" not in sd:
        raise CheckpointError("head.out.weight is missing: no MeanFlow head in the file")
    d = int(np.shape(sd["head.out.weight"])[1])
    depth = len({k.split(".")[2] for k in sd if k.startswith("head.blocks.")})
    if size in SIZES and SIZES[size][0] == d and SIZES[size][1] == depth:
        return SIZES[size]
    preset = next((h for dd, _, h in SIZES.values() if dd == d), None)
    return d, depth, preset or max(1, d // 64)


def _np(v) -> np.ndarray:
    if hasattr(v, "detach"):  # torch tensor
        v = v.detach().cpu()
        if str(v.dtype) == "torch.bfloat16":
            v = v.float()
        return v.numpy()
    return np.asarray(v)


# ----------------------------------------------------------------------------- config
def _local_dir(name) -> Path | None:
    return Path(name) if name and Path(str(name)).is_dir() else None


def _vision_name(enc: str, model_name) -> str:
    """Our tower name of a DEMConfig ``vision_encoder`` (+ a local ``vision_model_name`` config dir)."""
    if enc in ("dinov3_vit_base", "efficientnet_lite0"):  # the second only in files dem-jax writes
        return enc
    if enc not in ("dinov3_convnext_base", "convnext_test"):
        raise CheckpointError(f"unsupported vision_encoder {enc!r} (dinov3_convnext_base | dinov3_vit_base)")
    d = _local_dir(model_name)
    if d is None or not (d / "config.json").is_file():
        return enc
    from dem_jax.vision import ConvNeXtConfig, convnext_config
    try:
        arch = ConvNeXtConfig.from_hub_config(hf.read_config(d))
    except ValueError as e:
        raise CheckpointError(f"vision_model_name {d}: {e}") from e
    for size in ("tiny", "small", "base", "large", "test"):
        if convnext_config(size) == arch:
            return "convnext_test" if size == "test" else f"dinov3_convnext_{size}"
    raise CheckpointError(f"vision_model_name {d}: ConvNeXt {arch} is none of tiny/small/base/large")


def config_from_dem(dem: Mapping, state_dict: Mapping | None = None, omitted=()) -> dict:
    """A :mod:`dem_jax.config` tree (plain dict) for a dem-v1 ``config`` (DEMConfig dict) and its state dict."""
    c = config_lib.to_dict(config_lib.base_config())
    m = c["model"]
    dem = {**{"vision_encoder": "dinov3_convnext_base", "vision_feature_stage": "stage3", "image_size": 256,
              "num_cameras": 2, "language_model": "chandar-lab/NeoBERT", "language_backend": "neobert",
              "freeze_vision": False, "freeze_language": True, "max_language_tokens": 32, "head_size": "new100m",
              "proprio_dim": 16, "action_dim": 12, "chunk": 16}, **dict(dem)}
    m["vision"] = _vision_name(dem["vision_encoder"], dem.get("vision_model_name"))
    fs = str(dem["vision_feature_stage"])  # the official package writes "stage3" | "final"; dem-jax "stage<N>" too
    stage = "final" if fs == "final" else int(fs[5:]) if fs[:5] == "stage" and fs[5:].isdigit() else None
    if stage is None:
        raise CheckpointError(f"vision_feature_stage must be 'stage<N>' or 'final', got {fs!r}")
    m["vision_out_stage"] = stage
    if "vision." in omitted and _local_dir(dem.get("vision_model_name")):
        m["vision_checkpoint"] = str(dem["vision_model_name"])
    backend, lm = dem["language_backend"], dem["language_model"]
    if backend not in ("neobert", "hf"):
        raise CheckpointError(f"unsupported language_backend {backend!r} (neobert | hf)")
    m["language"] = "neobert" if backend == "neobert" else "bert"
    if lm and (backend == "hf" or _local_dir(lm) or lm != "chandar-lab/NeoBERT"):
        m["language_checkpoint"] = str(lm)
    for key, sec, ours, typ in PLAIN:
        if key in dem:
            c[sec][ours] = typ(dem[key])
    m["head_size"] = dem["head_size"]
    if state_dict is not None:
        dims = head_dims_from_state_dict(state_dict, dem["head_size"])
        if "head_heads" in dem and dem["head_dim"] == dims[0]:  # written by save_dem for a custom head
            dims = (dims[0], dims[1], int(dem["head_heads"]))
        if dem["head_size"] not in SIZES or SIZES[dem["head_size"]] != dims:
            m["head_size"] = "custom"
            m["head_dim"], m["head_depth"], m["head_heads"] = dims
    m["head"], m["num_sample_steps"] = "meanflow", 1
    return c


def dem_config(config) -> dict:
    """The DEMConfig dict of a config tree (what :func:`save_dem` writes; the reference reads it strictly)."""
    c = config_lib.complete(config)
    m = c["model"]
    lang = m["language"]
    return {"vision_encoder": m["vision"], "vision_model_name": m["vision_checkpoint"] or None,
            "vision_feature_stage": "final" if m["vision_out_stage"] == "final" else f"stage{m['vision_out_stage']}",
            "vision_pretrained": bool(m["vision_checkpoint"]),
            "language_model": m["language_checkpoint"] or ("chandar-lab/NeoBERT" if lang == "neobert" else lang),
            "language_backend": "neobert" if lang == "neobert" else "hf",
            "language_pretrained": m["language_checkpoint"] != "random", "head_size": m["head_size"],
            **{key: typ(c[sec][ours]) for key, sec, ours, typ in PLAIN}} | (
        # a head of no preset size: its dims too (the reference's DEM.load ignores keys it does not know)
        {"head_dim": int(m["head_dim"]), "head_depth": int(m["head_depth"]), "head_heads": int(m["head_heads"])}
        if m["head_size"] == "custom" else {})


# ----------------------------------------------------------------------------- towers
def _language_rules(language):
    from dem_jax.language import bert_rules, neobert_rules
    if language.kind == "neobert":
        return neobert_rules(language.config)
    if language.kind in ("bert", "minilm"):
        return bert_rules(language.config)
    return None


def _vision_state_dict(policy: Policy) -> dict[str, np.ndarray]:
    spec = policy.model.vision
    sd = hf.export_with_rules(jax.device_get(policy.params["vision"]), spec.rules(), "vision.model.")
    if spec.is_vit:
        return sd
    return {(CONVNEXT_INNER + k[len("vision.model."):]) if k.startswith("vision.model.stages.") else k: v
            for k, v in sd.items()}


def policy_state_dict(policy: Policy, include_frozen: bool = False) -> tuple[dict[str, np.ndarray], list[str]]:
    """The dem-v1 ``state_dict`` (numpy) of ``policy`` and its ``omitted_prefixes``."""
    m = policy.config["model"]
    sd = head_to_state_dict(policy.params["head"], "head.")
    omitted = []
    if m["freeze_vision"] and m["vision_checkpoint"] and not include_frozen:
        omitted.append("vision.")
    else:
        sd.update(_vision_state_dict(policy))
    lang = policy.language
    rules = _language_rules(lang)
    public = m["freeze_language"] and m["language_checkpoint"] != "random" and not policy.language_replaced
    if rules is None or (public and not include_frozen):
        if lang.kind not in ("none", "one_hot"):
            omitted.append("language.")
    else:
        sd.update(hf.export_with_rules(jax.device_get(policy.params.get("language", lang.params)), rules,
                                       "language.model."))
    sd.update(policy.normalizers["action"].state_dict("action_norm."))
    sd.update(policy.normalizers["state"].state_dict("proprio_norm."))
    return sd, omitted


def save_dem(policy: Policy, path: str | os.PathLike, include_frozen: bool = False) -> None:
    """Write ``policy`` as a dem-v1 ``torch.save`` file in the key layout the official package writes under
    transformers >= 5 (its ``DEM.load`` reads it strictly)."""
    torch = _torch()
    sd, omitted = policy_state_dict(policy, include_frozen)
    tsd = {k: torch.from_numpy(np.array(v, copy=True)) for k, v in sd.items()}
    stages = {name: len(policy.normalizers[key].stages) for name, key in (("action", "action"), ("proprio", "state"))}
    torch.save({"format": FORMAT, "config": dem_config(policy.config), "state_dict": tsd,
                "omitted_prefixes": omitted, "normalizers": stages}, os.fspath(path))


def read_dem(path: str | os.PathLike) -> dict:
    """A dem-v1 file -> its dict, the ``state_dict`` numpy (:func:`dem_jax.checkpoints.pth.load`: no PyTorch)."""
    ck = pth.load(path)
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        got = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
        raise CheckpointError(f"{path} is not a {FORMAT} checkpoint (format {got!r})")
    return ck


def policy_from_checkpoint(ck: Mapping, encoder=None, options: InferenceOptions | None = None,
                           **overrides) -> Policy:
    """Build a :class:`Policy` from a dem-v1 dict (as returned by :func:`read_dem`); ``encoder``: an already built
    language encoder to use (else the config's).

    ``overrides``: ``model.*`` / ``data.*`` fields of the config tree by their last name (e.g. ``language="cached",
    language_dim=768`` when the omitted NeoBERT is not in the local HF cache, or ``vision_checkpoint=<dir>``);
    an unknown name is a TypeError.
    """
    sd = dict(ck["state_dict"])
    omitted = tuple(ck.get("omitted_prefixes", []))
    cfg = config_from_dem(dict(ck["config"]), sd, omitted)
    for k, v in overrides.items():
        sec = next((s for s in ("model", "data") if k in cfg[s]), None)
        if sec is None:
            raise TypeError(f"unknown override {k!r}: not a model.* or data.* config field")
        cfg[sec][k] = v
    groups = {p: {k: v for k, v in sd.items() if k.startswith(p)} for p in PREFIXES}
    stray = sorted(set(sd) - set().union(*groups.values()))
    if stray:
        raise CheckpointError(f"unexpected keys outside {PREFIXES}: {stray}")
    has_lang = bool(groups["language.model."])
    m = cfg["model"]
    if has_lang and not m["language_checkpoint"] and m["language"] in ("neobert", "bert") and encoder is None:
        m["language_checkpoint"] = "random"  # the weights come from the file
    pol = Policy(cfg, {}, None, options, language=encoder)
    head_shapes = jax.eval_shape(lambda k: init_head(pol.model.head, k)["params"], jax.random.key(0))
    params = {"head": head_from_state_dict(groups["head."], head_shapes, "head.")}
    if groups["vision.model."]:
        params["vision"] = pol.model.vision.from_tensors(groups["vision.model."],
                                                         prefixes=(CONVNEXT_INNER, "vision.model."))
    elif "vision." in omitted and m["vision_checkpoint"]:
        params["vision"] = pol.model.vision.load(m["vision_checkpoint"])
    else:
        where = ("omitted from the file (pass vision_checkpoint=<local dir>, or name one in its vision_model_name)"
                 if "vision." in omitted else "missing")
        raise CheckpointError(f"vision.model.* weights are {where}")
    if has_lang:
        rules = _language_rules(pol.language)
        if rules is None:
            raise CheckpointError("the file holds language.model.* weights but the configured language "
                                  f"encoder {pol.language.kind!r} has none")
        shapes = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), np.float32), pol.language.params)
        lang_params = hf.load_with_rules(groups["language.model."], rules, shapes, prefixes=("language.model.",),
                                         name="language.model.* weights")
        pol.language.params = lang_params
        pol.language.clear_cache()
        if not m["freeze_language"]:
            params["language"] = lang_params
        pol.language_replaced = True
    elif "language." not in omitted and pol.language.kind not in ("none", "one_hot", "cached"):
        raise CheckpointError("language.model.* weights are missing and 'language.' is not omitted")
    norms = {}
    for name, key, prefix in (("action", "action", "action_norm."), ("proprio", "state", "proprio_norm.")):
        try:
            norms[key] = normalizer_from_state_dict(groups[prefix], prefix)
        except KeyError as e:
            raise CheckpointError(str(e)) from e
        expected = int(ck.get("normalizers", {}).get(name, len(norms[key].stages)))
        if len(norms[key].stages) != expected:
            raise CheckpointError(f"{prefix} has {len(norms[key].stages)} stages, file header says {expected}")
    pol.params = params
    pol.set_normalizers(**norms)
    pol.source = "dem-v1"
    return pol


def load_dem(path: str | os.PathLike, encoder=None, options: InferenceOptions | None = None,
             **overrides) -> Policy:
    """Read a dem-v1 file into a :class:`Policy` (see :func:`policy_from_checkpoint`)."""
    return policy_from_checkpoint(read_dem(path), encoder=encoder, options=options, **overrides)
