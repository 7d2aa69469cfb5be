"""The assembled DEM policy: vision tower + (cached) language tokens + MeanFlow head, one jitted call.

``Policy.act(images uint8 [B,K,H,W,3], state [B,P], instruction, rng | z0) -> actions float32 [B,H,A]``
(raw units). The per-call path is ONE ``jax.jit`` function (preprocess + vision + context + head
sampling + unnormalise) with static shapes; vision and head compute in ``config.inference_dtype``.
``instruction`` is a str / list[str] (encoded once per string by the frozen language encoder and
cached) or pre-encoded ``(tokens [B|1, T, D], mask [B|1, T])``. With ``config.language_per_step`` the
language encoder runs inside the same jitted call on token ids (the paper's "per-step" row).
``Policy.loss_fn(params, batch, rng)`` is the pure training loss (vision in ``train_vision_dtype``,
head / JVP / loss in float32, like the reference).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax import inference_weights
from dem_jax.heads import MeanFlowConfig, TokenTransformer, head_apply_fn, init_head, make_head
from dem_jax.inference_weights import dtype as _dtype
from dem_jax.heads.meanflow import meanflow_loss, sample
from dem_jax.heads.transformer import context_kv
from dem_jax.normalization import ChainedNormalizer, Normalizer, fit_chain
from dem_jax.packing import unpack
from dem_jax.vision import build_vision, preprocess_images

#: fields of the reference ``DEMConfig`` (written to dem-v1 checkpoints).
DEM_FIELDS = ("vision_encoder", "vision_model_name", "vision_feature_stage", "vision_pretrained",
              "freeze_vision", "image_size", "num_cameras", "language_model", "language_backend",
              "language_pretrained", "freeze_language", "max_language_tokens", "head_size", "proprio_dim",
              "action_dim", "chunk", "ratio_r_eq_t", "dispersive_weight", "dispersive_tau")


@dataclasses.dataclass
class PolicyConfig:
    """DEMConfig fields (reference defaults) plus JAX-side options (below the blank line).

    ``language_kind``: a :func:`dem_jax.language.make_language_encoder` kind, or ``"cached"`` (no
    encoder: the caller passes ``(tokens, mask)`` of width ``language_dim``); None derives it from
    ``language_backend`` ("neobert" -> neobert, "hf" -> bert with ``language_model``).
    ``vision_checkpoint``/``language_checkpoint``: local HF dirs (no downloads); without one the tower
    is randomly initialised (``language_random_init`` for bert/neobert).
    """
    vision_encoder: str = "dinov3_convnext_base"
    vision_model_name: str | None = None
    vision_feature_stage: str = "stage3"
    vision_pretrained: bool = True
    freeze_vision: bool = False
    image_size: int = 256
    num_cameras: int = 2
    language_model: str = "chandar-lab/NeoBERT"
    language_backend: str = "neobert"
    language_pretrained: bool = True
    freeze_language: bool = True
    max_language_tokens: int = 32
    head_size: str = "new100m"
    proprio_dim: int = 16
    action_dim: int = 12
    chunk: int = 16
    ratio_r_eq_t: float = 0.5
    dispersive_weight: float = 0.25
    dispersive_tau: float = 0.5

    language_kind: str | None = None
    language_dim: int | None = None
    language_checkpoint: str | None = None
    language_random_init: bool = False
    language_vocab: str | None = None  # WordPiece vocab.txt (default: the one shipped with MiniLM)
    vision_checkpoint: str | None = None
    inference_dtype: str = "bfloat16"
    train_vision_dtype: str = "bfloat16"
    language_per_step: bool = False
    nfe: int = 1
    head_dims: tuple | None = None  # (d, depth, heads) overriding head_size (small test heads)
    vision_depthwise: str = "taps"  # ConvNeXt 7x7 depthwise: "taps" (fused) | "conv" | "mixed" | "pallas" (inference)
    vision_downsample: str = "conv"  # ConvNeXt stem / downsample convs: "conv" (cuDNN on GPU) | "matmul"
    fast_head: bool = True  # inference: AdaLN modulations precomputed at load, one K|V matmul for all blocks
    packed_weights: bool = True  # inference: vision/head weights passed as one buffer per dtype (fewer jit args;
    #   H200 run D: cached call 3.40 -> 2.70 ms, per-step 6.43 -> 4.79 ms, same actions)
    packed_max_elems: int | None = None  # with packed_weights: pack only weights of <= this many elements
    vision_fold: bool = False  # inference: ConvNeXt blocks' LN affine + gamma folded into their matmuls at load

    @classmethod
    def from_dict(cls, d: dict, ignore_unknown: bool = False) -> "PolicyConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown and not ignore_unknown:
            raise TypeError(f"unknown PolicyConfig keys: {unknown}")
        return cls(**{k: v for k, v in d.items() if k in names})

    def to_dict(self, dem_only: bool = False) -> dict:
        d = dataclasses.asdict(self)
        return {k: d[k] for k in DEM_FIELDS} if dem_only else d

    def resolved_language_kind(self) -> str:
        if self.language_kind is not None:
            return self.language_kind
        return {"neobert": "neobert", "hf": "bert"}.get(self.language_backend, self.language_backend)


def build_language(config: PolicyConfig):
    """The language encoder of ``config`` (None for ``language_kind="cached"``)."""
    kind = config.resolved_language_kind()
    if kind == "cached":
        if not config.language_dim:
            raise ValueError("language_kind='cached' needs language_dim (the token width)")
        return None
    from dem_jax.language import make_language_encoder
    kw: dict[str, Any] = {}
    if kind in ("bert", "neobert", "minilm"):
        kw["max_tokens"] = config.max_language_tokens
        kw["vocab_path"] = config.language_vocab
        if config.language_random_init:
            kw["random_init"] = True
        elif config.language_checkpoint or kind == "bert":
            kw["checkpoint"] = config.language_checkpoint or config.language_model
    return make_language_encoder(kind, **kw)


def _as_input(x, dtype):
    """An argument of the jitted call as ``dtype`` without an eager JAX op: a jax array of that dtype as it is,
    another jax array converted on its device, anything else as a numpy array (jit copies it to the device).
    ``jnp.asarray`` per argument cost ~0.4 ms of host time per call on a 2-core CPU (3 of them per cached call)."""
    if isinstance(x, jax.Array):
        return x if x.dtype == dtype else x.astype(dtype)
    return np.asarray(x, dtype)


class Policy:
    """Config + params ``{"vision", "head", ["language"]}`` + normalisers ``{"action", "proprio"}``."""

    def __init__(self, config: PolicyConfig, params: dict, normalizers: dict | None = None,
                 language=None):
        self.config = config
        c = config
        stage = {"stage3": 3, "final": "final"}.get(c.vision_feature_stage)
        if stage is None:
            raise ValueError(f"vision_feature_stage must be 'stage3' or 'final', got {c.vision_feature_stage!r}")
        convnext = c.vision_encoder.startswith(("dinov3_convnext", "convnext"))
        dw = {"depthwise": c.vision_depthwise, "downsample": c.vision_downsample} if convnext else {}
        self.vision = build_vision(c.vision_encoder, c.image_size, dtype=_dtype(c.inference_dtype), out_stage=stage,
                                   **dw, **({"folded": True} if c.vision_fold else {}))
        if convnext and c.vision_depthwise == "pallas":  # the Pallas kernel has no gradients
            dw["depthwise"] = "taps"
        self.vision_train = build_vision(c.vision_encoder, c.image_size, dtype=_dtype(c.train_vision_dtype),
                                         out_stage=stage, **dw)
        self.language = language
        self.lang_dim = language.dim if language is not None else c.language_dim
        if self.lang_dim is None:
            raise ValueError("no language encoder and no config.language_dim")
        kw = dict(size=c.head_size, vis_dim=self.vision.dim, lang_dim=self.lang_dim, proprio_dim=c.proprio_dim,
                  action_dim=c.action_dim, chunk=c.chunk)
        if c.head_dims is not None:
            d, depth, heads = c.head_dims
            kw.pop("size")
            kw.update(dim=d, depth=depth, heads=heads)
            self.head = TokenTransformer(**kw)  # float32: training / JVP
            self.head_infer = TokenTransformer(**kw, dtype=_dtype(c.inference_dtype))
        else:
            self.head = make_head(**kw)
            self.head_infer = make_head(**kw, dtype=_dtype(c.inference_dtype))
        self.objective = MeanFlowConfig(ratio_r_eq_t=c.ratio_r_eq_t, dispersive_weight=c.dispersive_weight,
                                        dispersive_tau=c.dispersive_tau)
        self.params = params
        self.normalizers = normalizers or {"action": Normalizer.identity(c.action_dim),
                                           "proprio": Normalizer.identity(c.proprio_dim)}
        self.language_replaced = False  # language params not the ones the encoder was built with
        self.trace_count = 0  # incremented each time the act function is (re)traced
        self._len_tok = None
        self._len_cache: dict[str, int] = {}
        self._tok_cache: dict[tuple, tuple] = {}
        self._infer_cache: tuple | None = None  # (ids of params entries, params cast to inference_dtype)
        self._act_jit = jax.jit(self._act_impl, static_argnames=("nfe",))
        self._packed: tuple | None = None  # (inference_params() it was built from, buffers, layout)

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(cls, config: PolicyConfig, rng: jax.Array, language=None) -> "Policy":
        """Random head, vision from ``config.vision_checkpoint`` or random, language per config."""
        language = language if language is not None else build_language(config)
        k_vis, k_head = jax.random.split(rng)
        pol = cls(config, {}, None, language)
        if config.vision_checkpoint:
            vis = pol.vision_train.load(config.vision_checkpoint)  # unfolded params
        else:
            vis = pol.vision_train.init(k_vis, config.image_size)  # same params; never the Pallas kernels
        params = {"vision": vis, "head": init_head(pol.head, k_head)["params"]}
        if language is not None and not config.freeze_language and language.params:
            params["language"] = language.params
        pol.params = params
        return pol

    def param_labels(self) -> dict:
        """optax group labels: "vision" | "head" | "language" | "frozen" (frozen towers)."""
        c = self.config
        labels = {"vision": jax.tree.map(lambda _: "frozen" if c.freeze_vision else "vision", self.params["vision"]),
                  "head": jax.tree.map(lambda _: "head", self.params["head"])}
        if "language" in self.params:
            labels["language"] = jax.tree.map(lambda _: "language", self.params["language"])
        return labels

    def set_normalizers(self, action=None, proprio=None) -> None:
        """Replace the action / proprio normalisers (Normalizer or ChainedNormalizer)."""
        for name, n, dim in (("action", action, self.config.action_dim), ("proprio", proprio, self.config.proprio_dim)):
            if n is None:
                continue
            if not isinstance(n, (Normalizer, ChainedNormalizer)) or n.dim != dim:
                raise ValueError(f"{name} normaliser must be a Normalizer of dim {dim}")
            self.normalizers[name] = n

    def fit_normalizers(self, actions, states, action_q=None, state_q=None) -> None:
        """Fit mean/std (ddof = 1) on raw ``actions [..., A]`` / ``states [..., P]``; ``*_q = (q01, q99)``
        first applies the quantile stage (research chain)."""
        self.set_normalizers(fit_chain(actions, *(action_q or (None, None))),
                             fit_chain(states, *(state_q or (None, None))))

    def inference_params(self) -> dict:
        """``params`` prepared for inference by :func:`dem_jax.inference_weights.prepare` (cast to
        ``inference_dtype``, folded with ``vision_fold``, ``head_fast`` constants with ``fast_head``), cached
        until ``params`` is replaced. Replace ``params`` or its top-level entries to update weights; leaves
        mutated in place deeper in the tree are not seen."""
        key = (id(self.params),) + tuple(id(v) for v in self.params.values())
        if self._infer_cache is None or self._infer_cache[0] != key:
            self._infer_cache = (key, inference_weights.prepare(self.params, self.config, self.vision.module,
                                                                self.head, self.language))
        return self._infer_cache[1]

    def call_params(self) -> dict:
        """What ``act`` passes to the jitted function: :meth:`inference_params`, or with ``config.packed_weights``
        its per-call weights packed into one buffer per dtype (:func:`dem_jax.inference_weights.pack_call`;
        unpacked inside the program, same numbers)."""
        ip = self.inference_params()
        if not self.config.packed_weights:
            return ip
        if self._packed is None or self._packed[0] is not ip:
            bufs, layout = inference_weights.pack_call(ip, self.config)
            if self._packed is not None and self._packed[2] != layout:
                self._act_jit = jax.jit(self._act_impl, static_argnames=("nfe",))  # a new tree: retrace
            self._packed = (ip, {"packed": bufs}, layout)
        return self._packed[1]

    # ------------------------------------------------------------------ pure pieces
    def encode_vision(self, vis_params, images, train: bool = False) -> jax.Array:
        """images uint8 [B,K,H,W,3] (or float [0,1]) -> vis tokens float32 [B, K*N, D]."""
        b, k = images.shape[:2]
        x = preprocess_images(images.reshape((b * k,) + images.shape[2:]), self.config.image_size)
        spec = self.vision_train if train else self.vision
        tok = spec.module.apply({"params": vis_params}, x).astype(jnp.float32)
        return tok.reshape(b, k * tok.shape[1], tok.shape[2])

    def _act_impl(self, params, norms, images, state, lang_tokens, lang_mask, lang_ids, lang_params, z0, key,
                  nfe=1):
        self.trace_count += 1
        if "packed" in params:
            params = unpack(params["packed"], self._packed[2])
        if lang_ids is not None:
            if lang_params is None:  # packed with the other weights
                lang_params = params["language"]
            lang_tokens, lang_mask = self.language.apply(lang_params, lang_ids, lang_mask)
        vis = self.encode_vision(params["vision"], images)
        b = images.shape[0]
        proprio = norms["proprio"].normalize(state.astype(jnp.float32))
        hp = {"params": params["head"]}
        ctx = self.head_infer.apply(hp, vis, lang_tokens, lang_mask, proprio, method=TokenTransformer.build_ctx)
        shape = (b, self.config.chunk, self.config.action_dim)
        fast = params.get("head_fast")
        if fast is not None and fast["mods"].shape[0] == nfe:  # constants of this schedule precomputed
            kv = context_kv(fast, ctx[0])

            def velocity(p, z, r, t, cond, step):
                return self.head_infer.apply(p, z, r, t, *cond, mods=fast["mods"][step], kv=kv)
            z = sample(velocity, hp, ctx, shape, rng=key, z0=z0, nfe=nfe, pass_step=True)
        else:
            z = sample(head_apply_fn(self.head_infer), hp, ctx, shape, rng=key, z0=z0, nfe=nfe)
        return norms["action"].unnormalize(z)

    def loss_fn(self, params, batch: dict, rng: jax.Array, normalizers: dict | None = None):
        """Pure MeanFlow training loss -> (loss, aux).

        batch: ``images`` uint8 [B,K,H,W,3] or float [0,1], ``state`` [B,P], ``actions`` [B,H,A] raw,
        ``lang_tokens`` [B,T,D] + ``lang_mask`` [B,T] (or ``lang_ids`` + ``lang_mask`` when the language
        model is trained), optional ``action_mask`` [B,H]. Frozen towers get stop_gradient.
        ``normalizers`` defaults to ``self.normalizers`` (captured at trace time).
        """
        norms = normalizers or self.normalizers
        c = self.config
        vis_p = jax.lax.stop_gradient(params["vision"]) if c.freeze_vision else params["vision"]
        vis = self.encode_vision(vis_p, batch["images"], train=True)
        if "lang_ids" in batch:
            if "language" not in params:
                raise ValueError("batch has lang_ids but the policy has no trainable language params")
            ltok, lmask = self.language.apply(params["language"], batch["lang_ids"], batch["lang_mask"])
        else:
            ltok, lmask = batch["lang_tokens"], batch["lang_mask"]
        proprio = norms["proprio"].normalize(batch["state"])
        x = norms["action"].normalize(batch["actions"])
        hp = {"params": params["head"]}
        ctx = self.head.apply(hp, vis, ltok.astype(jnp.float32), lmask, proprio, method=TokenTransformer.build_ctx)
        return meanflow_loss(head_apply_fn(self.head), hp, x, ctx, rng, self.objective,
                             action_mask=batch.get("action_mask"))

    # ------------------------------------------------------------------ inference
    def _check_inputs(self, images, state) -> None:
        c = self.config
        if getattr(images, "ndim", 0) != 5 or images.shape[-1] != 3:
            raise ValueError(f"images must be uint8 [B, K, H, W, 3], got shape {getattr(images, 'shape', None)}")
        if images.dtype != np.uint8:
            raise ValueError(f"images must be uint8, got dtype {images.dtype}")
        if images.shape[1] != c.num_cameras:
            raise ValueError(f"images have {images.shape[1]} cameras, config.num_cameras = {c.num_cameras}")
        if getattr(state, "ndim", 0) != 2 or state.shape != (images.shape[0], c.proprio_dim):
            raise ValueError(f"state must be [{images.shape[0]}, {c.proprio_dim}], got {getattr(state, 'shape', None)}")

    def _check_length(self, texts: Sequence[str]) -> None:
        if self.language is None or self.language.kind not in ("minilm", "neobert", "bert"):
            return
        for t in texts:
            if t not in self._len_cache:
                if self._len_tok is None:
                    from dem_jax.language import bert_tokenizer
                    self._len_tok = bert_tokenizer(self.config.language_vocab)
                self._len_cache[t] = len(self._len_tok(t)["input_ids"])
            if self._len_cache[t] > self.language.max_tokens:
                raise ValueError(f"instruction {t!r} has {self._len_cache[t]} tokens incl. [CLS]/[SEP], more than "
                                 f"max_language_tokens={self.language.max_tokens}")

    def language_inputs(self, instruction, batch: int) -> dict:
        """instruction -> the language arguments of the jitted act function (see module docstring)."""
        if isinstance(instruction, tuple):
            tokens, mask = _as_input(instruction[0], np.float32), _as_input(instruction[1], np.bool_)
            if tokens.ndim != 3 or tokens.shape[-1] != self.lang_dim or mask.shape != tokens.shape[:2]:
                raise ValueError(f"cached instruction must be (tokens [B, T, {self.lang_dim}], mask [B, T]), "
                                 f"got {tokens.shape} and {mask.shape}")
            if tokens.shape[0] not in (1, batch):
                raise ValueError(f"cached instruction batch {tokens.shape[0]} != images batch {batch}")
            return self._broadcast(dict(lang_tokens=tokens, lang_mask=mask), batch)
        if self.language is None:
            raise ValueError("this policy has no language encoder (language_kind='cached'): pass (tokens, mask)")
        texts = [instruction] if isinstance(instruction, str) else list(instruction)
        if len(texts) not in (1, batch):
            raise ValueError(f"{len(texts)} instructions for a batch of {batch}")
        self._check_length(texts)
        if self.config.language_per_step:
            ids, mask = self.language.tokenize(texts)
            if ids.shape[1] < self.language.max_tokens:  # (np.pad costs ~0.2 ms of host time even for width 0)
                ids = np.pad(ids, ((0, 0), (0, self.language.max_tokens - ids.shape[1])))
                mask = np.pad(mask, ((0, 0), (0, self.language.max_tokens - mask.shape[1])))
            lp = None if self.config.packed_weights else self.inference_params()["language"]
            return self._broadcast(dict(lang_ids=ids, lang_mask=mask, lang_params=lp), batch)
        key = tuple(texts)
        if key not in self._tok_cache:  # device arrays per instruction batch (no host work per call)
            if len(self._tok_cache) > 256:
                self._tok_cache.clear()
            self._tok_cache[key] = self.language.encode(texts)
        tokens, mask = self._tok_cache[key]
        return self._broadcast(dict(lang_tokens=tokens, lang_mask=mask), batch)

    @staticmethod
    def _broadcast(lang: dict, batch: int) -> dict:
        """A batch-1 instruction is repeated over the batch (so shapes never depend on the instruction)."""
        for k in ("lang_tokens", "lang_ids", "lang_mask"):
            if k in lang and lang[k].shape[0] != batch:
                lang[k] = jnp.broadcast_to(lang[k], (batch,) + lang[k].shape[1:])
        return lang

    @property
    def act_function(self):
        """The jitted function behind :meth:`act` (pure: ``act_function(**act_inputs(...))`` returns what ``act``
        returns), for ``.lower(...)`` / ``.compile()``, HLO dumps and calls without ``act``'s input checks.
        Retraced (a new object) when the packed weight layout changes; fetch it after :meth:`call_params`."""
        self.call_params()
        return self._act_jit

    def act_inputs(self, images, state, instruction, rng: jax.Array | None = None, z0=None,
                   nfe: int | None = None) -> dict:
        """The checked keyword arguments of :attr:`act_function` for one call (see :meth:`act`)."""
        self._check_inputs(images, state)
        if (rng is None) == (z0 is None):
            raise ValueError("pass exactly one of rng or z0")
        b = images.shape[0]
        lang = dict(lang_tokens=None, lang_mask=None, lang_ids=None, lang_params=None)
        lang.update(self.language_inputs(instruction, b))
        if z0 is not None:
            z0 = _as_input(z0, np.float32)
            if z0.shape != (b, self.config.chunk, self.config.action_dim):
                raise ValueError(f"z0 must be [{b}, {self.config.chunk}, {self.config.action_dim}], got {z0.shape}")
        return dict(params=self.call_params(), norms=self.normalizers, images=images,
                    state=_as_input(state, np.float32), **lang, z0=z0, key=rng, nfe=nfe or self.config.nfe)

    def act(self, images, state, instruction, rng: jax.Array | None = None, z0=None, nfe: int | None = None):
        """One policy call: -> actions float32 [B, chunk, action_dim] in raw units (a jax.Array).

        images uint8 [B, K, H, W, 3] (K = num_cameras; resized to image_size inside), state [B, P] raw,
        instruction str | list[str] | (tokens, mask); ``rng`` draws the noise, or give ``z0 [B, H, A]``.
        """
        inputs = self.act_inputs(images, state, instruction, rng=rng, z0=z0, nfe=nfe)
        return self._act_jit(**inputs)
