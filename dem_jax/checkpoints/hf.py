"""Hugging Face-format checkpoints: read / write ``config.json`` + ``model.safetensors`` and map hub
key names onto flax parameter trees strictly.

Sources are a local directory or the local HF cache (found by ``huggingface_hub.snapshot_download`` with
``local_files_only=True`` under ``$HF_HUB_CACHE`` / ``$HF_HOME/hub``); nothing here ever touches the network.

A network describes its hub layout as a list of :data:`Rule` ``(hub_key, flax_path, kind)`` where
``kind`` is one of

* ``"id"``     -- copied as is (norm weights, biases, embeddings, tokens, layer-scale),
* ``"linear"`` -- torch ``Linear`` weight ``[out, in]`` <-> flax ``Dense`` kernel ``[in, out]`` (``W.T``),
* ``"conv"``   -- torch ``Conv2d`` weight OIHW <-> flax ``Conv`` kernel HWIO. A depthwise torch weight
  ``[C, 1, kh, kw]`` becomes ``[kh, kw, 1, C]``, used with ``feature_group_count=C``.
"""
from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load_file, save_file

Rule = tuple[str, tuple[str, ...], str]
KINDS = ("id", "linear", "conv")
WEIGHTS_NAME = "model.safetensors"
INDEX_NAME = "model.safetensors.index.json"
CONFIG_NAME = "config.json"


class CheckpointError(ValueError):
    """A checkpoint cannot be found or does not match the network (lists every problem)."""


# ----------------------------------------------------------------------------- locating files
def resolve_checkpoint_dir(path_or_hub_id: str | os.PathLike, cache_dir: str | os.PathLike | None = None) -> Path:
    """Return a local directory holding the checkpoint files.

    ``path_or_hub_id`` is a directory, or a hub id ``"owner/name"`` looked up only in the local HF cache by
    ``huggingface_hub.snapshot_download(local_files_only=True)``: the snapshot ``refs/main`` names, under
    ``cache_dir`` (default: huggingface_hub's ``HF_HUB_CACHE``, i.e. ``$HF_HUB_CACHE`` or ``$HF_HOME/hub`` when
    Python started). Never downloads. Raises :class:`CheckpointError` naming the cache searched.
    """
    p = Path(os.path.expanduser(str(path_or_hub_id)))
    if p.is_dir():
        return p
    if p.exists():
        raise CheckpointError(f"{p} is a file; pass the directory holding {CONFIG_NAME} and {WEIGHTS_NAME}")
    hub_id = str(path_or_hub_id)
    if hub_id.count("/") > 1 or not hub_id or hub_id.startswith(("/", ".", "~")):
        raise CheckpointError(f"checkpoint {hub_id!r} is neither a directory nor a hub id 'owner/name'")
    from huggingface_hub import constants, snapshot_download
    from huggingface_hub.errors import HFValidationError, LocalEntryNotFoundError
    cache = Path(cache_dir if cache_dir is not None else constants.HF_HUB_CACHE).expanduser()
    try:
        return Path(snapshot_download(hub_id, cache_dir=cache, local_files_only=True))
    except HFValidationError as e:
        raise CheckpointError(f"checkpoint {hub_id!r} is neither a directory nor a valid hub id: {e}") from e
    except LocalEntryNotFoundError as e:  # absent, or a snapshot its cached file listing calls incomplete
        raise CheckpointError(f"checkpoint {hub_id!r} not found locally (never downloaded); searched the HF cache "
                              f"{cache} (HF_HUB_CACHE / HF_HOME): {e}") from e


def read_config(path_or_hub_id: str | os.PathLike) -> dict[str, Any]:
    """The ``config.json`` of a checkpoint directory / cached hub id as a dict."""
    d = resolve_checkpoint_dir(path_or_hub_id)
    f = d / CONFIG_NAME
    if not f.is_file():
        raise CheckpointError(f"{d} has no {CONFIG_NAME}")
    return json.loads(f.read_text())


def read_safetensors_dir(path_or_hub_id: str | os.PathLike) -> dict[str, np.ndarray]:
    """All tensors of ``model.safetensors`` (or the shards of ``model.safetensors.index.json``).

    Returns ``{hub_key: np.ndarray}`` in the stored dtype and torch layout.
    """
    d = resolve_checkpoint_dir(path_or_hub_id)
    if (d / WEIGHTS_NAME).is_file():
        return dict(load_file(str(d / WEIGHTS_NAME)))
    if (d / INDEX_NAME).is_file():
        shards = sorted(set(json.loads((d / INDEX_NAME).read_text())["weight_map"].values()))
        out: dict[str, np.ndarray] = {}
        for s in shards:
            out.update(load_file(str(d / s)))
        return out
    raise CheckpointError(f"{d} has neither {WEIGHTS_NAME} nor {INDEX_NAME}")


def write_safetensors_dir(path: str | os.PathLike, tensors: Mapping[str, np.ndarray],
                          config: Mapping[str, Any] | None = None) -> Path:
    """Write ``model.safetensors`` (+ ``config.json`` if given) into directory ``path`` (created)."""
    d = Path(path)
    d.mkdir(parents=True, exist_ok=True)
    save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, str(d / WEIGHTS_NAME),
              metadata={"format": "pt"})
    if config is not None:
        (d / CONFIG_NAME).write_text(json.dumps(dict(config), indent=2, sort_keys=True))
    return d


# ----------------------------------------------------------------------------- layout conversions
def to_flax(kind: str, a: np.ndarray) -> np.ndarray:
    """Torch/hub layout -> flax layout."""
    if kind == "id":
        return a
    if kind == "linear":
        return a.T
    if kind == "conv":
        return a.transpose(2, 3, 1, 0)
    raise ValueError(f"unknown conversion kind {kind!r}; expected one of {KINDS}")


def to_hub(kind: str, a: np.ndarray) -> np.ndarray:
    """Flax layout -> torch/hub layout (inverse of :func:`to_flax`)."""
    if kind == "id":
        return a
    if kind == "linear":
        return a.T
    if kind == "conv":
        return a.transpose(3, 2, 0, 1)
    raise ValueError(f"unknown conversion kind {kind!r}; expected one of {KINDS}")


def hub_shape(kind: str, flax_shape: Sequence[int]) -> tuple[int, ...]:
    """Shape a tensor of flax shape ``flax_shape`` has in the hub layout."""
    return tuple(to_hub(kind, np.empty(tuple(flax_shape), np.int8)).shape)


# ----------------------------------------------------------------------------- rule helpers
def dense_rules(hub: str, path: tuple[str, ...], bias: bool = True) -> list[Rule]:
    """Rules of one ``Linear`` <-> ``nn.Dense``."""
    r = [(f"{hub}.weight", path + ("kernel",), "linear")]
    return r + ([(f"{hub}.bias", path + ("bias",), "id")] if bias else [])


def conv_rules(hub: str, path: tuple[str, ...], bias: bool = True) -> list[Rule]:
    """Rules of one ``Conv2d`` <-> ``nn.Conv``."""
    r = [(f"{hub}.weight", path + ("kernel",), "conv")]
    return r + ([(f"{hub}.bias", path + ("bias",), "id")] if bias else [])


def norm_rules(hub: str, path: tuple[str, ...], bias: bool = True) -> list[Rule]:
    """Rules of one ``LayerNorm``/RMSNorm (``weight`` <-> ``scale``)."""
    r = [(f"{hub}.weight", path + ("scale",), "id")]
    return r + ([(f"{hub}.bias", path + ("bias",), "id")] if bias else [])


def _get(tree: Mapping, path: tuple[str, ...]):
    for k in path:
        tree = tree[k]
    return tree


def _set(tree: dict, path: tuple[str, ...], value) -> None:
    for k in path[:-1]:
        tree = tree.setdefault(k, {})
    tree[path[-1]] = value


def _flat_paths(tree: Mapping, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out += _flat_paths(v, prefix + (k,))
        else:
            out.append(prefix + (k,))
    return out


def check_rules_cover(rules: Sequence[Rule], template: Mapping) -> None:
    """Raise ``CheckpointError`` unless ``rules`` map every leaf of ``template`` exactly once."""
    paths = [r[1] for r in rules]
    leaves = set(_flat_paths(template))
    missing = sorted(leaves - set(paths))
    extra = sorted(set(paths) - leaves)
    dup = sorted({p for p in paths if paths.count(p) > 1})
    if missing or extra or dup:
        raise CheckpointError(f"key map does not match the module: unmapped params {missing}, "
                              f"rules without a param {extra}, duplicated {dup}")


def strip_prefixes(tensors: Mapping[str, np.ndarray], prefixes: Iterable[str] = ("model.",)
                   ) -> dict[str, np.ndarray]:
    """Remove the first matching prefix of each key (e.g. transformers' in-memory ``model.``)."""
    out: dict[str, np.ndarray] = {}
    for k, v in tensors.items():
        nk = k
        for p in prefixes:
            if k.startswith(p):
                nk = k[len(p):]
                break
        if nk in out:
            raise CheckpointError(f"key {k!r} collides with another key after stripping prefixes "
                                  f"{tuple(prefixes)}")
        out[nk] = v
    return out


def validate_tensors(tensors: Mapping[str, Any], rules: Sequence[Rule], template: Mapping, *,
                     ignore: Sequence[str] = (), prefixes: Sequence[str] = ("model.",),
                     name: str = "checkpoint") -> dict[str, Any]:
    """Check hub tensors (anything with ``.shape``) against ``rules`` / ``template`` without copying.

    Returns ``{hub_key: tensor}`` with prefixes stripped and ignored keys dropped. Raises
    :class:`CheckpointError` listing every missing key, unexpected key and shape mismatch.
    """
    t = strip_prefixes(tensors, prefixes)
    t = {k: v for k, v in t.items() if not any(k.startswith(i) for i in ignore)}
    expected = {hk: hub_shape(kind, _get(template, path).shape) for hk, path, kind in rules}
    missing = sorted(set(expected) - set(t))
    unexpected = sorted(set(t) - set(expected))
    wrong = sorted(f"{k}: checkpoint {tuple(t[k].shape)} != expected {expected[k]}"
                   for k in set(t) & set(expected) if tuple(t[k].shape) != expected[k])
    if missing or unexpected or wrong:
        parts = [f"{name} does not match the network:"]
        if missing:
            parts.append(f"  missing keys ({len(missing)}): " + ", ".join(missing))
        if unexpected:
            parts.append(f"  unexpected keys ({len(unexpected)}): " + ", ".join(unexpected))
        if wrong:
            parts.append(f"  shape mismatches ({len(wrong)}): " + "; ".join(wrong))
        raise CheckpointError("\n".join(parts))
    return t


def load_with_rules(tensors: Mapping[str, np.ndarray], rules: Sequence[Rule], template: Mapping, *,
                    ignore: Sequence[str] = (), prefixes: Sequence[str] = ("model.",),
                    name: str = "checkpoint", dtype=np.float32) -> dict:
    """Map hub tensors to a flax param tree strictly.

    Args:
      tensors: ``{hub_key: array}`` in torch layout (keys may carry one of ``prefixes``).
      rules: the network's :data:`Rule` list; ``template``: a tree of arrays / ShapeDtypeStructs of
        the flax params (e.g. from ``jax.eval_shape``), used for the expected shapes.
      ignore: hub-key prefixes that are dropped silently (e.g. ``"decoder."``, ``"pooler."``).
    Returns a nested dict of ``np.ndarray`` (``dtype``) with the structure of ``template``.
    Raises :class:`CheckpointError` listing every missing key, unexpected key and shape mismatch.
    """
    t = validate_tensors(tensors, rules, template, ignore=ignore, prefixes=prefixes, name=name)
    params: dict = {}
    for hk, path, kind in rules:
        _set(params, path, np.ascontiguousarray(to_flax(kind, np.asarray(t[hk]))).astype(dtype))
    return params


def export_with_rules(params: Mapping, rules: Sequence[Rule], prefix: str = "") -> dict[str, np.ndarray]:
    """Flax params -> ``{hub_key: float32 array}`` in torch layout (inverse of :func:`load_with_rules`)."""
    check_rules_cover(rules, params)
    return {prefix + hk: np.ascontiguousarray(to_hub(kind, np.asarray(_get(params, path), np.float32)))
            for hk, path, kind in rules}
