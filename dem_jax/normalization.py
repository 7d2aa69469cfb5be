"""Affine normalisers for actions and proprio (reference dem/normalization.py), as JAX pytrees.

``Normalizer`` holds ``offset [D]``, ``scale [D]`` and ``constant bool [D]``:
``normalize(x) = (x - offset) / scale``; ``unnormalize(y) = y * scale + offset`` except that constant
dims return exactly ``offset - scale`` (the quantile map sends them to -1, which unnormalises to q01).
``ChainedNormalizer`` applies stages in order and un-applies them in reverse. Both work on any
``[..., D]`` array (raw units <-> normalised units) and flatten to the reference state-dict keys
(``offset/scale/constant`` or ``stages.{i}.offset/...``).
"""
from __future__ import annotations

from typing import Sequence

import flax.struct
import jax.numpy as jnp
import numpy as np

MIN_STD = 1e-4
QUANTILE_EPS = 1e-6


def _vec(x, name: str) -> np.ndarray:
    a = np.asarray(x, np.float32)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D vector, got shape {a.shape}")
    return a


@flax.struct.dataclass
class Normalizer:
    """Per-dimension affine map. Arrays are float32 [D] (constant: bool [D])."""
    offset: jnp.ndarray
    scale: jnp.ndarray
    constant: jnp.ndarray

    @property
    def dim(self) -> int:
        return int(self.offset.shape[-1])

    @classmethod
    def identity(cls, dim: int) -> "Normalizer":
        return cls(jnp.zeros(dim, jnp.float32), jnp.ones(dim, jnp.float32), jnp.zeros(dim, bool))

    @classmethod
    def from_mean_std(cls, mean, std, min_std: float = MIN_STD) -> "Normalizer":
        """z-scoring with ``scale = max(std, min_std)``."""
        m, s = _vec(mean, "mean"), _vec(std, "std")
        if m.shape != s.shape:
            raise ValueError(f"mean {m.shape} and std {s.shape} differ in shape")
        return cls(jnp.asarray(m), jnp.asarray(np.maximum(s, min_std)), jnp.zeros(m.shape, bool))

    @classmethod
    def fit_mean_std(cls, x, min_std: float = MIN_STD) -> "Normalizer":
        """Fit on data ``x [..., D]`` over all leading dims: mean and unbiased std (ddof = 1)."""
        a = np.asarray(x, np.float64)
        a = a.reshape(-1, a.shape[-1])
        if a.shape[0] < 2:
            raise ValueError("fit_mean_std needs at least 2 samples for ddof=1")
        return cls.from_mean_std(a.mean(0), a.std(0, ddof=1), min_std)

    @classmethod
    def from_quantiles(cls, q01, q99, eps: float = QUANTILE_EPS) -> "Normalizer":
        """Map [q01, q99] -> [-1, 1]; dims with ``q99 - q01 <= eps`` are constant (-> -1 -> q01)."""
        lo, hi = _vec(q01, "q01"), _vec(q99, "q99")
        if lo.shape != hi.shape:
            raise ValueError(f"q01 {lo.shape} and q99 {hi.shape} differ in shape")
        valid = (hi - lo) > eps
        rng = np.where(valid, hi - lo, 1.0).astype(np.float32)
        return cls(jnp.asarray(lo + rng / 2), jnp.asarray(rng / 2), jnp.asarray(~valid))

    def normalize(self, x):
        """Raw units [..., D] -> normalised units (float32)."""
        return (jnp.asarray(x, jnp.float32) - self.offset) / self.scale

    def unnormalize(self, y):
        """Normalised units [..., D] -> raw units (float32); constant dims give ``offset - scale``."""
        y = jnp.asarray(y, jnp.float32)
        return jnp.where(self.constant, self.offset - self.scale, y * self.scale + self.offset)

    @property
    def stages(self) -> tuple["Normalizer", ...]:
        return (self,)

    def state_dict(self, prefix: str = "") -> dict[str, np.ndarray]:
        return {f"{prefix}offset": np.asarray(self.offset), f"{prefix}scale": np.asarray(self.scale),
                f"{prefix}constant": np.asarray(self.constant)}


@flax.struct.dataclass
class ChainedNormalizer:
    """Stages applied in order by ``normalize`` and in reverse by ``unnormalize``."""
    stages: tuple[Normalizer, ...]

    @property
    def dim(self) -> int:
        return self.stages[0].dim

    def normalize(self, x):
        for s in self.stages:
            x = s.normalize(x)
        return x

    def unnormalize(self, y):
        for s in reversed(self.stages):
            y = s.unnormalize(y)
        return y

    def state_dict(self, prefix: str = "") -> dict[str, np.ndarray]:
        out = {}
        for i, s in enumerate(self.stages):
            out.update(s.state_dict(f"{prefix}stages.{i}."))
        return out


def chain(*stages: Normalizer) -> ChainedNormalizer:
    """Chain normalisers (e.g. quantile then mean/std: the research layout)."""
    flat: list[Normalizer] = []
    for s in stages:
        flat.extend(s.stages if isinstance(s, ChainedNormalizer) else [s])
    dims = {s.dim for s in flat}
    if len(dims) != 1:
        raise ValueError(f"chained normalisers have different dims {sorted(dims)}")
    return ChainedNormalizer(tuple(flat))


def from_state_dict(sd: dict, prefix: str = "") -> Normalizer | ChainedNormalizer:
    """Inverse of ``state_dict``: reads ``{prefix}offset/...`` or ``{prefix}stages.{i}.*``.

    Raises KeyError naming missing / unexpected keys under ``prefix``.
    """
    keys = {k[len(prefix):] for k in sd if k.startswith(prefix)}

    def one(p: str) -> Normalizer:
        need = [f"{p}offset", f"{p}scale", f"{p}constant"]
        missing = [prefix + k for k in need if k not in keys]
        if missing:
            raise KeyError(f"normaliser keys missing: {missing}")
        return Normalizer(jnp.asarray(np.asarray(sd[prefix + need[0]], np.float32)),
                          jnp.asarray(np.asarray(sd[prefix + need[1]], np.float32)),
                          jnp.asarray(np.asarray(sd[prefix + need[2]], bool)))

    if any(k.startswith("stages.") for k in keys):
        n = 1 + max(int(k.split(".")[1]) for k in keys if k.startswith("stages."))
        norm = ChainedNormalizer(tuple(one(f"stages.{i}.") for i in range(n)))
    else:
        norm = one("")
    extra = sorted(prefix + k for k in keys - set(k[len(prefix):] for k in norm.state_dict(prefix)))
    if extra:
        raise KeyError(f"unexpected normaliser keys: {extra}")
    return norm


def fit_chain(x, q01: Sequence[float] | None = None, q99: Sequence[float] | None = None,
              min_std: float = MIN_STD) -> Normalizer | ChainedNormalizer:
    """Dataset normaliser: mean/std (ddof = 1) of ``x [..., D]``; with q01/q99 given, the research chain
    quantile -> mean/std, where the mean/std stage is fit on the quantile-normalised data."""
    if q01 is None and q99 is None:
        return Normalizer.fit_mean_std(x, min_std)
    if q01 is None or q99 is None:
        raise ValueError("give both q01 and q99 or neither")
    q = Normalizer.from_quantiles(q01, q99)
    return chain(q, Normalizer.fit_mean_std(np.asarray(q.normalize(x)), min_std))
