"""Pack a pytree of arrays into one flat buffer per dtype, and unpack it inside a jitted function.

A jitted call pays host time per argument array (parsing, PJRT input handling): ~700 weight arrays cost
~0.1-0.3 ms per call before the device starts. ``pack`` turns them into a handful of buffers;
``unpack`` (traced inside the jitted function) slices them back into the original tree, so the compiled
program reads each weight at its offset.

    bufs, layout = pack(tree)        # bufs: {"bfloat16": [N_bf16], "float32": [N_f32], ...}
    tree2 = unpack(bufs, layout)     # same structure, shapes, dtypes and values as tree

``layout`` is hashable (treedef + per-leaf (dtype, offset, shape)); equal trees give equal layouts.
``pack(tree, max_elems=N)`` packs only leaves of <= N elements and passes the larger ones as they are
(``bufs["separate"]``, a list): on the GPU a weight sliced out of a buffer is copied first when a library
call (cuBLAS, cuDNN) consumes it, which large matmul weights are.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

#: offsets are rounded up to this many elements (keeps every weight 16-byte aligned for 1-4 byte dtypes)
ALIGN = 16


def _padded(n: int) -> int:
    """``n`` rounded up to a multiple of :data:`ALIGN`."""
    return -(-n // ALIGN) * ALIGN


SEPARATE = "separate"


def pack(tree: Any, max_elems: int | None = None) -> tuple[dict[str, Any], tuple]:
    """-> (``{dtype name: 1-D buffer}`` [+ ``"separate": [large leaves]``], layout). Leaves must be arrays
    (jax or numpy); ``max_elems``: leaves with more elements stay separate (None: pack every leaf)."""
    leaves, treedef = jax.tree.flatten(tree)
    sizes: dict[str, int] = {}
    spec = []
    separate = []
    for x in leaves:
        n, shape = int(np.prod(x.shape, dtype=np.int64)), tuple(int(d) for d in x.shape)
        if max_elems is not None and n > max_elems:
            spec.append((SEPARATE, len(separate), shape))
            separate.append(jnp.asarray(x))
            continue
        name = jnp.dtype(x.dtype).name
        off = sizes.get(name, 0)
        spec.append((name, off, shape))
        sizes[name] = off + _padded(n)
    bufs = {}
    for name, total in sizes.items():
        parts = []
        for x, (n, off, shape) in zip(leaves, spec):
            if n != name:
                continue
            flat = jnp.ravel(jnp.asarray(x))
            pad = _padded(flat.size) - flat.size
            parts.append(jnp.pad(flat, (0, pad)) if pad else flat)
        bufs[name] = jnp.concatenate(parts) if len(parts) > 1 else parts[0]
        assert bufs[name].size == total
    if separate:
        bufs[SEPARATE] = separate
    return bufs, (treedef, tuple(spec))


def unpack(bufs: dict[str, jax.Array], layout: tuple) -> Any:
    """Inverse of :func:`pack` (works on traced buffers: static slices + reshapes)."""
    treedef, spec = layout
    leaves = []
    for name, off, shape in spec:
        if name == SEPARATE:
            leaves.append(bufs[SEPARATE][off])
            continue
        n = int(np.prod(shape, dtype=np.int64))
        leaves.append(jax.lax.slice(bufs[name], (off,), (off + n,)).reshape(shape))
    return jax.tree.unflatten(treedef, leaves)
