"""AdaLN + gated cross-attention token transformer: the MeanFlow action head of DEM.

Port of the reference ``MeanFlowTokenHead`` (dem/head/meanflow_head.py). The parameter tree maps
one-to-one onto the reference state-dict names under ``head.``: a flax path ``a/b/kernel`` is the
torch key ``a.b.weight`` transposed (see :mod:`dem_jax.checkpoints.torch_io`), e.g.
``blocks/3/ada_block/attn/qkv/kernel [d, 3d]`` <-> ``head.blocks.3.ada_block.attn.qkv.weight [3d, d]``.

Shapes: action chunk ``z [B, H, A]`` (normalised action units), times ``r, t [B]`` in [0, 1],
context ``ctx [B, N, d]`` with key mask ``[B, N]`` (True = valid). Output ``u [B, H, A]`` float32.
"""
from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

#: (d, depth, heads) of the reference presets.
SIZES = {"small": (384, 8, 8), "new100m": (768, 8, 12), "large": (1024, 12, 16)}
LN_EPS = 1e-5
_NEG = -1e30  # masked attention logit (fp32); exp underflows to exactly 0


def _torch_kernel_init(key, shape, dtype=jnp.float32):
    """torch.nn.Linear default weight init U(+-1/sqrt(fan_in)); flax kernel is [in, out]."""
    bound = 1.0 / math.sqrt(shape[0])
    return jax.random.uniform(key, shape, dtype, -bound, bound)


def _torch_bias_init(fan_in: int):
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def linear(features: int, fan_in: int, name: str | None = None, dtype: Any = jnp.float32,
           zero: bool = False) -> nn.Dense:
    """A Dense layer initialised like torch.nn.Linear (or all-zero when ``zero``)."""
    if zero:
        return nn.Dense(features, dtype=dtype, name=name, kernel_init=nn.initializers.zeros,
                        bias_init=nn.initializers.zeros)
    return nn.Dense(features, dtype=dtype, name=name, kernel_init=_torch_kernel_init,
                    bias_init=_torch_bias_init(fan_in))


def layer_norm(x: jax.Array, eps: float = LN_EPS) -> jax.Array:
    """LayerNorm without affine parameters, computed in fp32, returned in ``x.dtype``."""
    xf = x.astype(jnp.float32)
    mean = xf.mean(-1, keepdims=True)
    var = jnp.square(xf - mean).mean(-1, keepdims=True)
    return ((xf - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype)


def timestep_embedding(t: jax.Array, dim: int) -> jax.Array:
    """Sinusoidal embedding ``[sin(t f), cos(t f)]`` of ``t [B]`` (not scaled by 1000) -> [B, dim] fp32."""
    half = dim // 2
    freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t.astype(jnp.float32)[:, None] * freqs[None]
    return jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)


def sincos_2d(grid: int, dim: int) -> jax.Array:
    """2D sine-cosine table ``[grid * grid, dim]`` (row-major tokens, token = y * grid + x): the first half of the
    channels encode y, the second x, each as ``[sin(p f), cos(p f)]`` with ``f_k = 10000^(-k / (dim / 4))``."""
    if dim % 4:
        raise ValueError(f"sincos_2d needs dim divisible by 4, got {dim}")
    q = dim // 4
    f = jnp.exp(-math.log(10000.0) * jnp.arange(q, dtype=jnp.float32) / q)
    ys, xs = jnp.meshgrid(jnp.arange(grid, dtype=jnp.float32), jnp.arange(grid, dtype=jnp.float32), indexing="ij")
    parts = [jnp.sin(ys.reshape(-1, 1) * f), jnp.cos(ys.reshape(-1, 1) * f),
             jnp.sin(xs.reshape(-1, 1) * f), jnp.cos(xs.reshape(-1, 1) * f)]
    return jnp.concatenate(parts, axis=-1)


def attention(q: jax.Array, k: jax.Array, v: jax.Array, heads: int,
              mask: jax.Array | None = None) -> jax.Array:
    """Multi-head attention with explicit matmuls (jvp-able). q [B,T,d], k/v [B,S,d], mask [B,S]."""
    b, t, d = q.shape
    s = k.shape[1]
    dh = d // heads
    q = q.reshape(b, t, heads, dh)
    k = k.reshape(b, s, heads, dh)
    v = v.reshape(b, s, heads, dh)
    logits = jnp.einsum("bthd,bshd->bhts", q, k).astype(jnp.float32) / math.sqrt(dh)
    if mask is not None:
        logits = jnp.where(mask[:, None, None, :], logits, _NEG)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("bhts,bshd->bthd", probs, v).reshape(b, t, d)


class TimeMLP(nn.Module):
    """Sinusoid -> Linear(d, d) -> GELU -> Linear(d, d); keys ``1`` and ``3`` as in the torch Sequential."""
    dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, t: jax.Array) -> jax.Array:
        x = timestep_embedding(t, self.dim).astype(self.dtype)
        x = linear(self.dim, self.dim, "1", self.dtype)(x)
        x = nn.gelu(x, approximate=False)
        return linear(self.dim, self.dim, "3", self.dtype)(x)


class SelfAttention(nn.Module):
    """``qkv`` split into contiguous q | k | v chunks; no mask, no RoPE."""
    dim: int
    heads: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        qkv = linear(3 * self.dim, self.dim, "qkv", self.dtype)(x)
        q, k, v = jnp.split(qkv, 3, axis=-1)
        return linear(self.dim, self.dim, "proj", self.dtype)(attention(q, k, v, self.heads))


class CrossAttention(nn.Module):
    """Queries from the action tokens, keys/values (k first) from the context; masked keys excluded."""
    dim: int
    heads: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, ctx: jax.Array, mask: jax.Array, kv: jax.Array | None = None) -> jax.Array:
        """``kv [B, N, 2d]``: this block's K|V projection of ``ctx``, precomputed (then ``kv`` is not applied)."""
        q = linear(self.dim, self.dim, "q", self.dtype)(x)
        if kv is None:
            kv = linear(2 * self.dim, self.dim, "kv", self.dtype)(ctx)
        k, v = jnp.split(kv, 2, axis=-1)
        return linear(self.dim, self.dim, "proj", self.dtype)(attention(q, k, v, self.heads, mask))


class MLP(nn.Module):
    """Linear(d, 4d) -> exact GELU -> Linear(4d, d); keys ``0`` and ``2``."""
    dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.gelu(linear(4 * self.dim, self.dim, "0", self.dtype)(x), approximate=False)
        return linear(self.dim, 4 * self.dim, "2", self.dtype)(x)


class AdaModulation(nn.Module):
    """SiLU -> zero-initialised Linear(d, 6d) (key ``1``)."""
    dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, c: jax.Array) -> jax.Array:
        return linear(6 * self.dim, self.dim, "1", self.dtype, zero=True)(nn.silu(c))


class AdaBlock(nn.Module):
    """AdaLN self-attention then MLP; modulation order (scale, shift, gate) x 2."""
    dim: int
    heads: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, h: jax.Array, c: jax.Array | None, mod: jax.Array | None = None) -> jax.Array:
        """``mod [B|1, 6d]``: the modulation ``ada(c)``, precomputed (then ``c`` is unused)."""
        if mod is None:
            mod = AdaModulation(self.dim, self.dtype, name="ada")(c)
        mod = mod[:, None, :]
        s1, b1, g1, s2, b2, g2 = jnp.split(mod, 6, axis=-1)
        x = layer_norm(h) * (1 + s1) + b1
        h = h + g1 * SelfAttention(self.dim, self.heads, self.dtype, name="attn")(x)
        x = layer_norm(h) * (1 + s2) + b2
        return h + g2 * MLP(self.dim, self.dtype, name="mlp")(x)


class CrossBlock(nn.Module):
    """AdaBlock, then ``h += gate * CrossAttn(LN(h), ctx, mask)`` (per-channel gate, no tanh; initialised to
    ``gate_init``, 0 in the reference)."""
    dim: int
    heads: int
    dtype: Any = jnp.float32
    gate_init: float = 0.0

    @nn.compact
    def __call__(self, h, c, ctx, mask, mod=None, kv=None):
        h = AdaBlock(self.dim, self.heads, self.dtype, name="ada_block")(h, c, mod)
        gate = self.param("gate", nn.initializers.constant(self.gate_init), (self.dim,), jnp.float32).astype(self.dtype)
        return h + gate * CrossAttention(self.dim, self.heads, self.dtype, name="cross")(
            layer_norm(h), ctx, mask, kv)


class BlockStack(nn.Module):
    """``depth`` CrossBlocks named ``0..depth-1``; also returns h right after block ``depth // 2``.

    Optional precomputed inputs (see :func:`inference_constants`): ``mods [depth, B|1, 6d]`` (AdaLN
    modulations) and ``kv [B, N, depth * 2d]`` (every block's K|V projection of ``ctx``, block-major).
    """
    dim: int
    depth: int
    heads: int
    dtype: Any = jnp.float32
    gate_init: float = 0.0

    @nn.compact
    def __call__(self, h, c, ctx, mask, mods=None, kv=None):
        mid = None
        w = 2 * self.dim
        for i in range(self.depth):
            h = CrossBlock(self.dim, self.heads, self.dtype, self.gate_init, name=str(i))(
                h, c, ctx, mask, None if mods is None else mods[i],
                None if kv is None else kv[..., i * w:(i + 1) * w])
            if i == self.depth // 2:
                mid = h
        return h, mid


class TokenTransformer(nn.Module):
    """The DEM MeanFlow head. ``dtype`` is the compute dtype (params stay float32)."""
    vis_dim: int
    lang_dim: int = 768
    proprio_dim: int = 16
    action_dim: int = 12
    chunk: int = 16
    dim: int = 768
    depth: int = 8
    heads: int = 12
    vis_grid: tuple = ()  # (cameras K, grid g): learned per-token position embeddings ``vis_pos [K*g*g, d]``
    #                       (2D sine-cosine init, + a learned per-camera row ``vis_cam [K, d]``) added to the
    #                       projected vision tokens; () = none (the reference head: tokens carry no position)
    gate_init: float = 0.0  # initial value of every cross-attention gate (the reference: 0, the branch closed)
    dtype: Any = jnp.float32

    def setup(self):
        d, dt = self.dim, self.dtype
        if d % self.heads or d % 2:
            raise ValueError(f"head dim {d} must be even and divisible by heads={self.heads}")
        self.vis_proj = linear(d, self.vis_dim, dtype=dt)
        self.lang_proj = linear(d, self.lang_dim, dtype=dt)
        self.prop_proj = linear(d, self.proprio_dim, dtype=dt)
        self.modality = self.param("modality", nn.initializers.normal(0.02), (3, d), jnp.float32)
        self.pos = self.param("pos", nn.initializers.normal(0.02), (1, self.chunk, d), jnp.float32)
        if self.vis_grid:
            k, g = self.vis_grid
            self.vis_pos = self.param("vis_pos", lambda _, shape: sincos_2d(g, d), (g * g, d))
            self.vis_cam = self.param("vis_cam", nn.initializers.normal(0.02), (k, d), jnp.float32)
        self.a_in = linear(d, self.action_dim, dtype=dt)
        self.r_emb = TimeMLP(d, dt)
        self.t_emb = TimeMLP(d, dt)
        self.blocks = BlockStack(d, self.depth, self.heads, dt, self.gate_init)
        self.out = linear(self.action_dim, d, dtype=dt, zero=True)

    def build_ctx(self, vis_tokens, lang_tokens, lang_mask, proprio):
        """Context ``[V W_v + e_v ; L W_l + e_l ; q W_p + e_p]``.

        vis_tokens [B, Nv, Dv], lang_tokens [B, Nl, Dl], lang_mask bool [B, Nl] (None = all valid),
        proprio [B, P] (normalised). Returns (ctx [B, Nv+Nl+1, d] in ``dtype``, mask bool [B, Nv+Nl+1]).
        """
        b, nv = vis_tokens.shape[:2]
        nl = lang_tokens.shape[1]
        if lang_mask is None:
            lang_mask = jnp.ones((b, nl), bool)
        mod = self.modality.astype(self.dtype)
        v = self.vis_proj(vis_tokens.astype(self.dtype)) + mod[0]
        if self.vis_grid:
            k, g = self.vis_grid
            if nv != k * g * g:
                raise ValueError(f"head built for {k} cameras x {g}x{g} vision tokens, got {nv} tokens")
            pos = (self.vis_pos[None, :, :] + self.vis_cam[:, None, :]).reshape(nv, -1)
            v = v + pos.astype(self.dtype)
        lang = self.lang_proj(lang_tokens.astype(self.dtype)) + mod[1]
        q = self.prop_proj(proprio.astype(self.dtype))[:, None] + mod[2]
        ctx = jnp.concatenate([v, lang, q], axis=1)
        mask = jnp.concatenate([jnp.ones((b, nv), bool), lang_mask.astype(bool),
                                jnp.ones((b, 1), bool)], axis=1)
        return ctx, mask

    def time_condition(self, r, t):
        """c = r_emb(r) + t_emb(t): r, t [B] -> [B, d]."""
        return self.r_emb(r) + self.t_emb(t)

    def __call__(self, z, r, t, ctx, mask, return_hidden: bool = False, mods=None, kv=None):
        """u(z, r, t | ctx): z [B, H, A], r/t [B] -> u [B, H, A] float32 (and mid [B, H, d]).

        ``mods``/``kv``: precomputed modulations / context K|V (see :class:`BlockStack`); with ``mods``
        r and t are not read (the modulations already encode them).
        """
        h = self.a_in(z.astype(self.dtype)) + self.pos.astype(self.dtype)
        c = None if mods is not None else self.time_condition(r, t)
        h, mid = self.blocks(h, c, ctx.astype(self.dtype), mask, mods, kv)
        u = self.out(layer_norm(h)).astype(jnp.float32)
        if return_hidden:
            return u, mid.astype(jnp.float32)
        return u

    def forward(self, z, r, t, vis_tokens, lang_tokens, lang_mask, proprio, return_hidden=False):
        """build_ctx + __call__ in one go (also the init entry point)."""
        ctx, mask = self.build_ctx(vis_tokens, lang_tokens, lang_mask, proprio)
        return self(z, r, t, ctx, mask, return_hidden=return_hidden)


def inference_constants(head: TokenTransformer, params: dict, times: list[tuple[float, float]],
                        dtype: Any = jnp.bfloat16) -> dict:
    """Inputs of the sampler that depend only on the weights, computed once at load (in float32).

    ``params``: the head's param tree; ``times``: the sampler's ``(r, t)`` per step. Returns
    ``mods [steps, depth, 1, 6d]`` (every block's AdaLN modulation ``ada(r_emb(r) + t_emb(t))``, which
    for a fixed schedule never changes) and ``kv_kernel [d, depth * 2d]`` / ``kv_bias [depth * 2d]``
    (the blocks' K|V projections side by side, so one matmul per call projects the context for all
    blocks). Cast to ``dtype``. Use with :func:`context_kv` and ``TokenTransformer(..., mods=, kv=)``.
    """
    p = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
    f32 = head.clone(dtype=jnp.float32)
    blocks = [p["blocks"][str(i)] for i in range(head.depth)]
    mods = []
    for r, t in times:
        c = f32.apply({"params": p}, jnp.full((1,), r, jnp.float32), jnp.full((1,), t, jnp.float32),
                      method=TokenTransformer.time_condition)
        sc = nn.silu(c)
        mods.append(jnp.stack([sc @ b["ada_block"]["ada"]["1"]["kernel"] + b["ada_block"]["ada"]["1"]["bias"]
                               for b in blocks]))
    return {"mods": jnp.stack(mods).astype(dtype),
            "kv_kernel": jnp.concatenate([b["cross"]["kv"]["kernel"] for b in blocks], 1).astype(dtype),
            "kv_bias": jnp.concatenate([b["cross"]["kv"]["bias"] for b in blocks]).astype(dtype)}


def context_kv(consts: dict, ctx: jax.Array) -> jax.Array:
    """Every block's K|V projection of ``ctx [B, N, d]`` in one matmul -> ``[B, N, depth * 2d]``."""
    k = consts["kv_kernel"]
    return jnp.einsum("bnd,de->bne", ctx.astype(k.dtype), k) + consts["kv_bias"]


def make_head(size: str = "new100m", vis_dim: int = 512, lang_dim: int = 768, proprio_dim: int = 16,
              action_dim: int = 12, chunk: int = 16, dtype: Any = jnp.float32) -> TokenTransformer:
    """Build a head from a preset name (``small | new100m | large``)."""
    if size not in SIZES:
        raise ValueError(f"unknown head size {size!r}; expected one of {sorted(SIZES)}")
    d, depth, heads = SIZES[size]
    return TokenTransformer(vis_dim=vis_dim, lang_dim=lang_dim, proprio_dim=proprio_dim,
                            action_dim=action_dim, chunk=chunk, dim=d, depth=depth, heads=heads,
                            dtype=dtype)


def init_head(head: TokenTransformer, rng: jax.Array, num_vis: int = 4, num_lang: int = 2) -> dict:
    """Random params ``{"params": ...}`` for ``head`` (token counts do not affect shapes)."""
    b = 1
    if head.vis_grid:
        num_vis = head.vis_grid[0] * head.vis_grid[1] ** 2
    return head.init(rng, jnp.zeros((b, head.chunk, head.action_dim)), jnp.zeros((b,)), jnp.ones((b,)),
                     jnp.zeros((b, num_vis, head.vis_dim)), jnp.zeros((b, num_lang, head.lang_dim)),
                     None, jnp.zeros((b, head.proprio_dim)), method=TokenTransformer.forward)
