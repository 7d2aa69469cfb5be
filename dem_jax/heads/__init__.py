"""DEM action heads: the AdaLN + gated cross-attention token transformer and the MeanFlow objective."""
from dem_jax.heads.meanflow import (MeanFlowConfig, dispersive_loss, meanflow_loss, meanflow_target,
                                    sample, sample_rt)
from dem_jax.heads.transformer import SIZES, TokenTransformer, init_head, make_head


def head_apply_fn(head: TokenTransformer):
    """``apply_fn(params, z, r, t, cond, return_hidden=False)`` for :mod:`meanflow` with
    ``cond = (ctx [B,N,d], mask [B,N])`` and ``params`` the head's ``{"params": ...}`` variables."""
    def apply_fn(params, z, r, t, cond, return_hidden=False):
        ctx, mask = cond
        return head.apply(params, z, r, t, ctx, mask, return_hidden=return_hidden)
    return apply_fn


__all__ = ["SIZES", "TokenTransformer", "make_head", "init_head", "head_apply_fn", "MeanFlowConfig",
           "meanflow_loss", "meanflow_target", "sample", "sample_rt", "dispersive_loss"]
