"""The DEM model: vision tower + language encoder + token-transformer head + objective, assembled in one place.

``DEMModel.from_config(config)`` builds the networks that ``config`` (:mod:`dem_jax.config`'s tree; its ``model``
and ``data`` sections) describes. The trainer calls :meth:`DEMModel.compute_loss`, the evaluator and
:class:`dem_jax.policy.Policy` call :meth:`DEMModel.sample_actions`; nothing else assembles the networks, so
a change here (to the loss, the context, the sampler) changes training, evaluation and inference at once.

Pure functions take the arrays they read as arguments:

* ``params``: ``{"vision", "head", ["language"]}`` (``"language"`` only for a fine-tuned language tower);
* ``norms``: ``{"state": Normalizer, "action": Normalizer}`` (or chained normalisers of a dem-v1 import), from
  :func:`normalizers` of the dataset statistics;
* ``lang``: ``{"tokens" [B, T, D] float32, "mask" [B, T] bool}`` of a frozen encoder, or ``{"ids" [B, T] int32,
  "mask"}`` when the language tower runs inside (fine-tuned, or the per-step inference row);
* observations: ``images`` uint8 ``[B, K, S, S, 3]`` (K cameras, 0 scene / 1 wrist; any S, resized to
  ``data.image_size``), ``state`` float32 ``[B, 16]`` raw; actions float32 ``[B, H, 12]`` raw units.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp

from dem_jax import config as config_lib
from dem_jax.heads import Objective, head_apply_fn, make_objective
from dem_jax.heads.transformer import SIZES, TokenTransformer, context_kv, init_head
from dem_jax.normalization import Normalizer
from dem_jax.vision import VisionSpec, build_vision, preprocess_images

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def dtype(name: str):
    """``"float32"`` | ``"bfloat16"`` -> the jnp dtype; a clear ``ValueError`` for another name."""
    if name in DTYPES:
        return DTYPES[name]
    raise ValueError(f"unknown dtype {name!r}; expected one of {sorted(DTYPES)}")


def head_dims(m: Mapping) -> tuple[int, int, int]:
    """(d, depth, heads) of the ``model`` section: ``head_size`` preset or the ``custom`` dims."""
    if m["head_size"] == "custom":
        return int(m["head_dim"]), int(m["head_depth"]), int(m["head_heads"])
    if m["head_size"] not in SIZES:
        raise ValueError(f"unknown model.head_size {m['head_size']!r}; expected one of {sorted(SIZES)} or 'custom'")
    return SIZES[m["head_size"]]


def normalizers(norm_stats: Mapping) -> dict:
    """``{"state", "action"}`` normalisers from statistics ``{name: {"mean", "std"}}`` (train.py checkpoints;
    LeRobot ``stats.json`` keys ``observation.state`` / ``action`` too), or normalisers passed as they are.
    Non-finite or non-positive statistics raise ``ValueError`` naming the entry."""
    out = {}
    for name, keys in (("state", ("state", "observation.state", "proprio")), ("action", ("action", "actions"))):
        key = next((k for k in keys if k in norm_stats), None)
        if key is None:
            raise ValueError(f"normalisation statistics lack {name!r} (have {sorted(norm_stats)})")
        v = norm_stats[key]
        if not isinstance(v, Mapping):
            out[name] = v  # a Normalizer / ChainedNormalizer already
            continue
        mean, std = jnp.asarray(v["mean"], jnp.float32), jnp.asarray(v["std"], jnp.float32)
        if not (bool(jnp.all(jnp.isfinite(mean))) and bool(jnp.all(jnp.isfinite(std)))):
            raise ValueError(f"normalisation statistics of {key!r} are not finite")
        if bool(jnp.any(std < 0)):
            raise ValueError(f"normalisation statistics of {key!r} have a negative std")
        out[name] = Normalizer.from_mean_std(mean, std)
    return out


def norm_stats_of(norms: Mapping) -> dict:
    """JSON statistics ``{"state": {"mean", "std"}, "action": ...}`` of mean/std normalisers (for checkpoints)."""
    import numpy as np
    return {k: {"mean": np.asarray(n.offset).tolist(), "std": np.asarray(n.scale).tolist()} for k, n in norms.items()}


@dataclasses.dataclass(frozen=True)
class DEMModel:
    """The assembled networks of one config (see the module docstring); built by :meth:`from_config`."""
    config: dict                  # the complete config tree (plain dict)
    vision: VisionSpec            # vision tower, in its compute dtype / implementation
    language: Any                 # dem_jax.language.LanguageEncoder
    head: TokenTransformer        # the token transformer, in its compute dtype
    objective: Objective          # loss + sampler (dem_jax.heads.OBJECTIVES)

    @classmethod
    def from_config(cls, config, *, compute_dtype: str | None = None, vision_impl: Mapping | None = None,
                    language=None, task_names: Sequence[str] | None = None) -> "DEMModel":
        """Build the networks of ``config`` (ConfigDict or dict; missing keys take :mod:`dem_jax.config`'s defaults).

        ``compute_dtype``: one compute dtype for vision and head (inference); None = the training dtypes
        ``model.vision_dtype`` / ``model.head_dtype``. ``vision_impl``: ConvNeXt implementation switches
        (``depthwise``, ``downsample``, ``folded``: same params, :func:`dem_jax.vision.build_vision`; None:
        ``model.vision_depthwise``). ``language``: an already built encoder to share (else built from
        ``model.language*``); ``task_names``: the instruction list of a ``one_hot`` encoder.
        """
        cfg = config_lib.complete(config)
        m, d = cfg["model"], cfg["data"]
        vdt = dtype(compute_dtype or m["vision_dtype"])
        hdt = dtype(compute_dtype or m["head_dtype"])
        impl = dict(vision_impl or {"depthwise": m["vision_depthwise"]})
        if not m["vision"].startswith(("dinov3_convnext", "convnext")):  # ConvNeXt switches; folding a ViT raises
            impl = {"folded": True} if impl.get("folded") else {}
        vision = build_vision(m["vision"], d["image_size"], dtype=vdt, out_stage=m["vision_out_stage"], **impl)
        if language is None:
            language = build_language(m, task_names)
        dim, depth, heads = head_dims(m)
        grid = ()
        if m["vision_pos_embed"]:
            grid = (int(d["num_cameras"]), int(round(vision.num_tokens(d["image_size"]) ** 0.5)))
        head = TokenTransformer(vis_dim=vision.dim, lang_dim=language.dim, proprio_dim=int(d["state_dim"]),
                                action_dim=int(d["action_dim"]), chunk=int(d["chunk"]), dim=dim, depth=depth,
                                heads=heads, vis_grid=grid, gate_init=float(m["gate_init"]), dtype=hdt)
        return cls(cfg, vision, language, head, make_objective(m))

    # ------------------------------------------------------------------ shapes and parameters
    @property
    def chunk(self) -> int:
        return self.head.chunk

    @property
    def action_dim(self) -> int:
        return self.head.action_dim

    @property
    def image_size(self) -> int:
        return int(self.config["data"]["image_size"])

    @property
    def num_cameras(self) -> int:
        return int(self.config["data"]["num_cameras"])

    @property
    def language_in_step(self) -> bool:
        """True when the language tower is trained (its params in ``params["language"]``, ids in ``lang``)."""
        m = self.config["model"]
        return not m["freeze_language"] and self.language.kind in ("minilm", "neobert", "bert")

    def init(self, rng: jax.Array) -> dict:
        """Fresh params: vision from ``model.vision_checkpoint`` (local dir) or random, a random head, the
        language tower's own weights when it is fine-tuned."""
        k_vis, k_head = jax.random.split(rng)
        ck = self.config["model"]["vision_checkpoint"]
        vis = self.vision.load(ck) if ck else self.vision.init(k_vis, self.image_size)
        params = {"vision": vis, "head": init_head(self.head, k_head)["params"]}
        if self.language_in_step:
            params["language"] = self.language.params
        return params

    def param_labels(self, params: dict) -> dict:
        """optax group labels (``dem_jax.training.optimizer``): "vision" | "head" | "language" | "frozen"."""
        m = self.config["model"]
        labels = {"vision": jax.tree.map(lambda _: "frozen" if m["freeze_vision"] else "vision", params["vision"]),
                  "head": jax.tree.map(lambda _: "head", params["head"])}
        if "language" in params:
            labels["language"] = jax.tree.map(lambda _: "language", params["language"])
        return labels

    # ------------------------------------------------------------------ language
    def encode_instructions(self, texts: Sequence[str], ids: bool | None = None) -> dict:
        """Instructions -> ``lang`` (see the module docstring): token ids (padded to ``max_tokens``) for an in-step
        tower (``ids``, default :attr:`language_in_step`), else the frozen encoder's tokens (cached per string)."""
        texts = list(texts)
        if self.language_in_step if ids is None else ids:
            ids, mask = self.language.tokenize(texts)
            pad = self.language.max_tokens - ids.shape[1]
            return {"ids": jnp.pad(jnp.asarray(ids, jnp.int32), ((0, 0), (0, pad))),
                    "mask": jnp.pad(jnp.asarray(mask, bool), ((0, 0), (0, pad)))}
        tokens, mask = self.language.encode(texts)
        return {"tokens": jnp.asarray(tokens, jnp.float32), "mask": jnp.asarray(mask, bool)}

    def _lang_tokens(self, params, lang):
        if "ids" in lang:
            return self.language.apply(params["language"] if "language" in params else self.language.params,
                                       lang["ids"], lang["mask"])
        return lang["tokens"], lang["mask"]

    # ------------------------------------------------------------------ the pure functions
    def context(self, params: dict, norms: Mapping, images, state, lang: Mapping):
        """``(ctx [B, N, d], mask [B, N])``: vision tokens of every camera, language tokens, the proprio token."""
        b, k = images.shape[:2]
        x = preprocess_images(images.reshape((b * k,) + images.shape[2:]), self.image_size)
        vis = self.vision.module.apply({"params": params["vision"]}, x).astype(jnp.float32)
        vis = vis.reshape(b, k * vis.shape[1], vis.shape[2])
        ltok, lmask = self._lang_tokens(params, lang)
        proprio = norms["state"].normalize(jnp.asarray(state, jnp.float32))
        return self.head.apply({"params": params["head"]}, vis, ltok.astype(jnp.float32), lmask, proprio,
                               method=TokenTransformer.build_ctx)

    def compute_loss(self, params: dict, consts: Mapping, batch: Mapping, rng: jax.Array, frozen=None):
        """The objective on one batch -> ``(loss, aux)``.

        ``batch``: images uint8 [B,K,S,S,3], state [B,16], actions [B,H,12] raw, action_mask [B,H], task_index [B]
        (row of the instruction table) or its own ``lang``. ``consts``: ``{"norms", "lang"}``, ``lang`` the table
        of every training instruction (:meth:`encode_instructions`), gathered by ``task_index``. ``frozen``: a
        tree of Python bools like ``params`` (static); True leaves get ``stop_gradient``.
        """
        if frozen is not None:
            params = jax.tree.map(lambda p, f: jax.lax.stop_gradient(p) if f else p, params, frozen)
        lang = batch.get("lang")
        if lang is None:
            ti = jnp.asarray(batch["task_index"], jnp.int32)
            lang = {k: v[ti] for k, v in consts["lang"].items()}
        norms = consts["norms"]
        images = batch["images"]
        shift = int(self.config["data"].get("augment_shift", 0))
        if shift > 0:
            rng, k_aug = jax.random.split(rng)
            images = random_shift(images, k_aug, shift)
        ctx = self.context(params, norms, images, batch["state"], lang)
        x = norms["action"].normalize(jnp.asarray(batch["actions"], jnp.float32))
        return self.objective.loss(head_apply_fn(self.head), {"params": params["head"]}, x, ctx, rng,
                                   action_mask=batch.get("action_mask"))

    def sample_actions(self, params: dict, norms: Mapping, images, state, lang: Mapping, rng=None, z0=None,
                       fast: Mapping | None = None) -> jax.Array:
        """One policy call -> raw actions ``[B, H, A]`` float32 (the objective's sampler, then unnormalised).

        ``rng`` draws the noise, or pass ``z0 [B, H, A]``. ``fast``: the MeanFlow sampler's constants of
        :func:`dem_jax.heads.transformer.inference_constants` for this schedule (same actions, fewer kernels).
        """
        ctx = self.context(params, norms, images, state, lang)
        hp = {"params": params["head"]}
        shape = (images.shape[0], self.chunk, self.action_dim)
        if fast is not None:
            if self.objective.name != "meanflow":
                raise ValueError(f"fast sampler constants are for the meanflow head, not {self.objective.name!r}")
            kv = context_kv(fast, ctx[0])

            def velocity(p, z, r, t, cond, step):
                return self.head.apply(p, z, r, t, *cond, mods=fast["mods"][step], kv=kv)
            z = self.objective.sample(velocity, hp, ctx, shape, rng=rng, z0=z0, nfe=fast["mods"].shape[0],
                                      pass_step=True)
        else:
            z = self.objective.sample(head_apply_fn(self.head), hp, ctx, shape, rng=rng, z0=z0)
        return norms["action"].unnormalize(z)


def random_shift(images: jax.Array, rng: jax.Array, pad: int) -> jax.Array:
    """DrQ-style augmentation: each camera image of ``images`` uint8 [B, K, S, S, 3] padded by ``pad`` px (edge
    pixels repeated) and cropped back to S x S at a random offset in [0, 2 * pad] per image and axis."""
    b, k, s = images.shape[:3]
    flat = images.reshape((b * k,) + images.shape[2:])
    padded = jnp.pad(flat, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offsets = jax.random.randint(rng, (b * k, 2), 0, 2 * pad + 1)

    def crop(img, off):
        return jax.lax.dynamic_slice(img, (off[0], off[1], 0), (s, s, img.shape[-1]))
    return jax.vmap(crop)(padded, offsets).reshape(images.shape)


def build_language(m: Mapping, task_names: Sequence[str] | None = None, dtype_=None):
    """The language encoder of a ``model`` section (``language``, ``language_checkpoint``); ``task_names``: the
    instruction list of ``one_hot``."""
    from dem_jax.language import make_language_encoder
    kind = m["language"]
    kw: dict[str, Any] = {} if dtype_ is None else {"dtype": dtype_}
    if kind in ("minilm", "neobert", "bert"):
        kw["max_tokens"] = int(m["max_language_tokens"])
        if m["language_checkpoint"]:
            kw["checkpoint"] = m["language_checkpoint"]
    if kind == "cached":
        if int(m["language_dim"]) < 1:
            raise ValueError("model.language='cached' needs model.language_dim (the width of the tokens passed in)")
        kw["dim"] = int(m["language_dim"])
    if kind == "one_hot":
        if not task_names:
            raise ValueError("a one_hot language model needs task_names (the training instruction list)")
        kw["task_names"] = list(task_names)
    return make_language_encoder(kind, **kw)


__all__ = ["DEMModel", "build_language", "dtype", "head_dims", "normalizers", "norm_stats_of", "random_shift"]
