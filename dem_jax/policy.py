"""The DEM policy: a :class:`dem_jax.model.DEMModel` with its weights, normalisers and one jitted ``act``.

``Policy.act(images uint8 [B,K,H,W,3], state [B,P], instruction, rng | z0) -> actions float32 [B,H,A]``
(raw units). The per-call path is ONE ``jax.jit`` function (preprocess + vision + context + the head's sampler +
unnormalise, :meth:`DEMModel.sample_actions`) with static shapes. ``instruction`` is a str / list[str] (encoded
once per string by the frozen language encoder and cached) or pre-encoded ``(tokens [B|1, T, D], mask [B|1, T])``.

Where a policy comes from (the same ``act`` for all three):

* ``Policy.from_checkpoint(workdir_or_checkpoints_dir, step=None)``: a train.py run (params, norm stats and the
  config tree it saved);
* ``Policy.create(config, rng, norm_stats=None)``: random init of any config tree (``configs/*.py``);
* ``dem_jax.checkpoints.torch_io.load_dem(path)``: an official ``dem-v1`` file.

:class:`InferenceOptions` (:mod:`dem_jax.inference.options`) holds the speed switches (compute dtype, ConvNeXt
implementation, precomputed head constants, packed weights, language per step); their defaults are the measured
winners (docs/performance.md).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax import config as config_lib
from dem_jax.inference import weights as inference_weights
from dem_jax.inference.options import InferenceOptions
from dem_jax.inference.packing import unpack
from dem_jax.model import DEMModel, dtype, normalizers
from dem_jax.normalization import ChainedNormalizer, Normalizer

__all__ = ["InferenceOptions", "Policy"]


def _as_input(x, dtype):
    """An argument of the jitted call as ``dtype`` without an eager JAX op (a jax array converted on its device,
    anything else as numpy): ``jnp.asarray`` per argument cost ~0.4 ms of host time per call on a 2-core CPU."""
    if isinstance(x, jax.Array):
        return x if x.dtype == dtype else x.astype(dtype)
    return np.asarray(x, dtype)


class Policy:
    """A config tree + params ``{"vision", "head", ["language"]}`` + normalisers ``{"state", "action"}``."""

    def __init__(self, config, params: dict, norms: dict | None = None, options: InferenceOptions | None = None,
                 instructions: Sequence[str] = (), language=None):
        self.config = config_lib.complete(config)
        # default compute dtype: the training vision dtype (bfloat16 for the paper's model, float32 for the CPU
        # configs, where bfloat16 is emulated)
        self.options = options or InferenceOptions(dtype=self.config["model"]["vision_dtype"])
        self.instructions = list(instructions)  # the training instruction list (a one_hot encoder's vocabulary)
        m = self.config["model"]
        task_names = self.instructions or None
        self.model = DEMModel.from_config(self.config, language=language, task_names=task_names)
        o = self.options
        impl = {"depthwise": o.vision_depthwise, "downsample": o.vision_downsample, "folded": o.vision_fold}
        self.nfe = int(o.nfe or m["num_sample_steps"])
        infer_cfg = {**self.config, "model": {**m, "num_sample_steps": self.nfe}}
        in_call = o.language_per_step or self.model.language_in_step  # the tower runs inside the program
        lang = self.model.language.with_dtype(dtype(o.dtype)) if in_call else self.model.language
        self.infer_model = DEMModel.from_config(infer_cfg, compute_dtype=o.dtype, vision_impl=impl, language=lang)
        self.language = self.model.language
        if self.options.language_per_step and self.language.kind not in ("minilm", "neobert", "bert"):
            raise ValueError(f"language_per_step needs a transformer language encoder, not {self.language.kind!r}")
        self.params = params
        self.normalizers = dict(norms) if norms is not None else {
            "state": Normalizer.identity(int(self.config["data"]["state_dim"])),
            "action": Normalizer.identity(int(self.config["data"]["action_dim"]))}
        self.language_replaced = False  # language params not the ones the encoder was built with (dem-v1 import)
        self.trace_count = 0  # incremented each time the act function is (re)traced
        self._len_tok = None
        self._len_cache: dict[str, int] = {}
        self._tok_cache: dict[tuple, tuple] = {}
        self._infer_cache: tuple | None = None  # (ids of params entries, prepared params)
        self._act_jit = jax.jit(self._act_impl)
        self._packed: tuple | None = None  # (inference_params() it was built from, packed buffers)
        self._layout: tuple | None = None  # the packing layout the program unpacks

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(cls, config, rng: jax.Array, norm_stats=None, options: InferenceOptions | None = None,
               language=None, instructions: Sequence[str] = ()) -> "Policy":
        """Random init of ``config`` (vision from ``model.vision_checkpoint`` when set); identity normalisers
        unless ``norm_stats`` (see :func:`dem_jax.model.normalizers`)."""
        pol = cls(config, {}, None if norm_stats is None else normalizers(norm_stats), options,
                  instructions=instructions, language=language)
        pol.params = pol.model.init(rng)
        return pol

    @classmethod
    def from_checkpoint(cls, path: str | Path, step: int | None = None,
                        options: InferenceOptions | None = None) -> "Policy":
        """The policy of a train.py run: ``<workdir>`` or ``<workdir>/checkpoints`` (latest step unless ``step``).
        Reads params, norm stats and the config tree saved with them; no optimizer state."""
        from dem_jax.training.checkpointing import restore_params
        params, norm_stats, config = restore_params(path, step)
        params = jax.tree.map(jnp.asarray, params)
        instructions = list(norm_stats.get("instructions", ())) if isinstance(norm_stats, dict) else []
        pol = cls(config, params, normalizers(norm_stats), options, instructions=instructions)
        pol.source = str(path)
        return pol

    def set_normalizers(self, action=None, state=None) -> None:
        """Replace the action / state normalisers (Normalizer or ChainedNormalizer)."""
        d = self.config["data"]
        for name, n, dim in (("action", action, int(d["action_dim"])), ("state", state, int(d["state_dim"]))):
            if n is None:
                continue
            if not isinstance(n, (Normalizer, ChainedNormalizer)) or n.dim != dim:
                raise ValueError(f"{name} normaliser must be a Normalizer of dim {dim}")
            self.normalizers[name] = n

    # ------------------------------------------------------------------ prepared weights
    def inference_params(self) -> dict:
        """``params`` prepared for inference (:func:`dem_jax.inference.weights.prepare`: cast to the compute dtype,
        folded, the fast head's constants), cached until ``params`` or one of its top-level entries is replaced."""
        key = (id(self.params),) + tuple(id(v) for v in self.params.values())
        if self._infer_cache is None or self._infer_cache[0] != key:
            self._infer_cache = (key, inference_weights.prepare(self.params, self.options, self.infer_model,
                                                                self.nfe))
        return self._infer_cache[1]

    def call_params(self) -> dict:
        """What ``act`` passes to the jitted function: :meth:`inference_params`, or with ``packed_weights`` its
        per-call weights packed into one buffer per dtype (unpacked inside the program, same numbers)."""
        ip = self.inference_params()
        if not self.options.packed_weights:
            return ip
        if self._packed is None or self._packed[0] is not ip:
            self._packed = (ip, self._pack(ip))
        return self._packed[1]

    def _pack(self, prepared: dict) -> dict:
        bufs, layout = inference_weights.pack_call(prepared, self.options)
        if self._layout is not None and self._layout != layout:
            self._act_jit = jax.jit(self._act_impl)  # another tree: retrace
        self._layout = layout
        return {"packed": bufs}

    def prepare(self, params: dict) -> dict:
        """``params`` -> what :meth:`program` takes (prepared, packed with ``packed_weights``); for params that are
        not :attr:`params` (the evaluator's, once per evaluation). Same layout as :meth:`call_params`."""
        ip = inference_weights.prepare(params, self.options, self.infer_model, self.nfe)
        return self._pack(ip) if self.options.packed_weights else ip

    def program(self, params, norms, images, state, lang, rng=None, z0=None):
        """The pure policy call on :meth:`prepare`-d params: raw actions [B, H, A] (what ``act`` runs, jitted)."""
        if "packed" in params:
            params = unpack(params["packed"], self._layout)
        return self.infer_model.sample_actions(params, norms, images, state, lang, rng=rng, z0=z0,
                                               fast=params.get("head_fast"))

    def _act_impl(self, params, norms, images, state, lang, z0, key):
        self.trace_count += 1
        return self.program(params, norms, images, state, lang, rng=key, z0=z0)

    # ------------------------------------------------------------------ inputs
    def _check_inputs(self, images, state) -> None:
        d = self.config["data"]
        if getattr(images, "ndim", 0) != 5 or images.shape[-1] != 3:
            raise ValueError(f"images must be uint8 [B, K, H, W, 3], got shape {getattr(images, 'shape', None)}")
        if images.dtype != np.uint8:
            raise ValueError(f"images must be uint8, got dtype {images.dtype}")
        if images.shape[1] != int(d["num_cameras"]):
            raise ValueError(f"images have {images.shape[1]} cameras, the model has {d['num_cameras']}")
        p = int(d["state_dim"])
        if getattr(state, "ndim", 0) != 2 or tuple(state.shape) != (images.shape[0], p):
            raise ValueError(f"state must be [{images.shape[0]}, {p}], got {getattr(state, 'shape', None)}")
        if not np.isfinite(np.asarray(state, np.float32)).all():
            raise ValueError("state holds non-finite values (NaN / inf)")

    def _check_length(self, texts: Sequence[str]) -> None:
        if self.language.kind not in ("minilm", "neobert", "bert"):
            return
        for t in texts:
            if t not in self._len_cache:
                if self._len_tok is None:
                    from dem_jax.language import bert_tokenizer
                    self._len_tok = bert_tokenizer()
                self._len_cache[t] = len(self._len_tok(t)["input_ids"])
            if self._len_cache[t] > self.language.max_tokens:
                short = t if len(t) <= 60 else t[:57] + "..."
                raise ValueError(f"instruction {short!r} has {self._len_cache[t]} tokens incl. [CLS]/[SEP], more "
                                 f"than the encoder's {self.language.max_tokens}")

    def language_inputs(self, instruction, batch: int) -> dict:
        """instruction -> the ``lang`` argument of the jitted act function (see the module docstring)."""
        if isinstance(instruction, tuple):
            tokens, mask = _as_input(instruction[0], np.float32), _as_input(instruction[1], np.bool_)
            if tokens.ndim != 3 or tokens.shape[-1] != self.language.dim or mask.shape != tokens.shape[:2]:
                raise ValueError(f"cached instruction must be (tokens [B, T, {self.language.dim}], mask [B, T]), "
                                 f"got {tokens.shape} and {mask.shape}")
            if tokens.shape[0] not in (1, batch):
                raise ValueError(f"cached instruction batch {tokens.shape[0]} != images batch {batch}")
            return self._broadcast({"tokens": tokens, "mask": mask}, batch)
        texts = [instruction] if isinstance(instruction, str) else list(instruction)
        if len(texts) not in (1, batch):
            raise ValueError(f"{len(texts)} instructions for a batch of {batch}")
        self._check_length(texts)
        key = (tuple(texts), self.options.language_per_step)
        if key not in self._tok_cache:  # device arrays per instruction batch (no host work per call)
            if len(self._tok_cache) > 256:
                self._tok_cache.clear()
            ids = self.options.language_per_step or self.model.language_in_step and "language" in self.params
            self._tok_cache[key] = self.model.encode_instructions(texts, ids=ids)
        return self._broadcast(dict(self._tok_cache[key]), batch)

    @staticmethod
    def _broadcast(lang: dict, batch: int) -> dict:
        """A batch-1 instruction is repeated over the batch (so shapes never depend on the instruction)."""
        return {k: jnp.broadcast_to(v, (batch,) + v.shape[1:]) if v.shape[0] != batch else v for k, v in lang.items()}

    # ------------------------------------------------------------------ inference
    @property
    def act_function(self):
        """The jitted function behind :meth:`act` (``act_function(**act_inputs(...))`` returns what ``act``
        returns), for ``.lower(...)`` / ``.compile()`` and HLO dumps. Fetch it after :meth:`call_params`."""
        self.call_params()
        return self._act_jit

    def act_inputs(self, images, state, instruction, rng: jax.Array | None = None, z0=None) -> dict:
        """The checked keyword arguments of :attr:`act_function` for one call (see :meth:`act`)."""
        self._check_inputs(images, state)
        if (rng is None) == (z0 is None):
            raise ValueError("pass exactly one of rng or z0")
        b = images.shape[0]
        lang = self.language_inputs(instruction, b)
        if z0 is not None:
            z0 = _as_input(z0, np.float32)
            h, a = self.model.chunk, self.model.action_dim
            if z0.shape != (b, h, a):
                raise ValueError(f"z0 must be [{b}, {h}, {a}], got {z0.shape}")
        return dict(params=self.call_params(), norms=self.normalizers, images=images,
                    state=_as_input(state, np.float32), lang=lang, z0=z0, key=rng)

    def act(self, images, state, instruction, rng: jax.Array | None = None, z0=None):
        """One policy call: -> actions float32 [B, chunk, action_dim] in raw units (a jax.Array).

        images uint8 [B, K, H, W, 3] (K = the model's cameras; resized to ``data.image_size`` inside), state
        [B, P] raw (finite), instruction str | list[str] | (tokens, mask); ``rng`` draws the noise, or ``z0``.
        """
        return self._act_jit(**self.act_inputs(images, state, instruction, rng=rng, z0=z0))
