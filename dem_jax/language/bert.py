"""BERT-family encoder (transformers ``BertModel``: BERT-base, MiniLM) in flax.linen.

Word + absolute position + token-type(0) embeddings, LayerNorm; post-norm blocks (self-attention with
bias, GELU MLP); optional pooler (kept for strict checkpoint round trips; not returned).
``__call__(ids int [B, L], mask bool [B, L]) -> last_hidden_state float32 [B, L, D]``.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from dem_jax.checkpoints.hf import Rule, dense_rules, norm_rules
from dem_jax.language.tokenizer import check_ids

_ACTS = {"gelu": False, "gelu_new": True, "gelu_pytorch_tanh": True}


@dataclasses.dataclass(frozen=True)
class BertConfig:
    """Fields as in transformers' ``BertConfig`` (defaults: bert-base-uncased)."""

    vocab_size: int = 30522
    hidden_size: int = 768
    num_hidden_layers: int = 12
    num_attention_heads: int = 12
    intermediate_size: int = 3072
    max_position_embeddings: int = 512
    type_vocab_size: int = 2
    layer_norm_eps: float = 1e-12
    hidden_act: str = "gelu"
    pad_token_id: int = 0
    add_pooler: bool = True

    def __post_init__(self):
        if self.hidden_size % self.num_attention_heads:
            raise ValueError(f"hidden_size {self.hidden_size} not divisible by {self.num_attention_heads} heads")
        if self.hidden_act not in _ACTS:
            raise ValueError(f"unsupported hidden_act {self.hidden_act!r}; choose from {sorted(_ACTS)}")

    _HUB_FIELDS = ("vocab_size", "hidden_size", "num_hidden_layers", "num_attention_heads",
                   "intermediate_size", "max_position_embeddings", "type_vocab_size", "layer_norm_eps",
                   "hidden_act", "pad_token_id")

    def hub_config(self) -> dict[str, Any]:
        return {f: getattr(self, f) for f in self._HUB_FIELDS} | {
            "model_type": "bert", "architectures": ["BertModel"], "position_embedding_type": "absolute"}

    @classmethod
    def from_hub_config(cls, cfg: dict[str, Any], add_pooler: bool = True) -> "BertConfig":
        if cfg.get("model_type", "bert") != "bert":
            raise ValueError(f"config model_type {cfg.get('model_type')!r} is not bert")
        if cfg.get("position_embedding_type", "absolute") != "absolute":
            raise ValueError("only absolute position embeddings are supported")
        return cls(**{f: cfg[f] for f in cls._HUB_FIELDS if f in cfg}, add_pooler=add_pooler)


class BertLayer(nn.Module):
    """``h = LN(x + attn(x))``; ``LN(h + W2 gelu(W1 h))`` (post-norm)."""

    config: BertConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, mask):
        c = self.config
        b, l, d = x.shape
        nh, hd = c.num_attention_heads, d // c.num_attention_heads
        ln = lambda n: nn.LayerNorm(c.layer_norm_eps, use_fast_variance=False, dtype=self.dtype, name=n)
        dense = lambda n, f: nn.Dense(f, dtype=self.dtype, name=n)
        q, k, v = (dense(n, d)(x).reshape(b, l, nh, hd) for n in ("query", "key", "value"))
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32) / jnp.sqrt(jnp.float32(hd))
        logits = jnp.where(mask[:, None, None, :], logits, jnp.finfo(jnp.float32).min)
        a = jnp.einsum("bhqk,bkhd->bqhd", jax.nn.softmax(logits, -1).astype(self.dtype), v)
        x = ln("attention_norm")(x + dense("attention_out", d)(a.reshape(b, l, d)))
        h = nn.gelu(dense("intermediate", c.intermediate_size)(x), approximate=_ACTS[c.hidden_act])
        return ln("output_norm")(x + dense("output", d)(h))


class Bert(nn.Module):
    """``(ids int [B, L], mask bool [B, L] True = valid) -> float32 [B, L, D]``."""

    config: BertConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, ids, mask=None):
        c = self.config
        mask = check_ids(ids, mask, c.max_position_embeddings)
        emb = lambda n, v: nn.Embed(v, c.hidden_size, embedding_init=nn.initializers.normal(0.02), name=n)
        x = emb("word_embeddings", c.vocab_size)(ids)
        x = x + emb("position_embeddings", c.max_position_embeddings)(jnp.arange(ids.shape[1]))[None]
        x = x + emb("token_type_embeddings", c.type_vocab_size)(jnp.zeros_like(ids))
        x = nn.LayerNorm(c.layer_norm_eps, use_fast_variance=False, dtype=self.dtype,
                         name="embeddings_norm")(x.astype(self.dtype))
        for i in range(c.num_hidden_layers):
            x = BertLayer(c, self.dtype, name=f"layer_{i}")(x, mask)
        if c.add_pooler and self.is_initializing():
            nn.Dense(c.hidden_size, dtype=self.dtype, name="pooler")(x[:, 0])
        return x.astype(jnp.float32)


def bert_rules(config: BertConfig) -> list[Rule]:
    """Hub key <-> flax path rules (``BertModel`` names; ``embeddings.position_ids`` is ignored)."""
    rules: list[Rule] = [(f"embeddings.{n}.weight", (n, "embedding"), "id")
                         for n in ("word_embeddings", "position_embeddings", "token_type_embeddings")]
    rules += norm_rules("embeddings.LayerNorm", ("embeddings_norm",))
    for i in range(config.num_hidden_layers):
        hub, p = f"encoder.layer.{i}", (f"layer_{i}",)
        for n in ("query", "key", "value"):
            rules += dense_rules(f"{hub}.attention.self.{n}", p + (n,))
        rules += dense_rules(f"{hub}.attention.output.dense", p + ("attention_out",))
        rules += norm_rules(f"{hub}.attention.output.LayerNorm", p + ("attention_norm",))
        rules += dense_rules(f"{hub}.intermediate.dense", p + ("intermediate",))
        rules += dense_rules(f"{hub}.output.dense", p + ("output",))
        rules += norm_rules(f"{hub}.output.LayerNorm", p + ("output_norm",))
    if config.add_pooler:
        rules += dense_rules("pooler.dense", ("pooler",))
    return rules
